"""Constraint mode ``predictive``: the band on the predicted positions.

Where the paper bounds the follower's (v, omega) one step ahead, this mode
constrains the distance itself at ``N = H_p * band_points`` instants over
the horizon, between the follower's predicted positions (torque-driven
model, linearized about the previous plan: ``prediction.py``) and the
leader's (its current twist held: ``prediction.leader_arc``).

At each instant ``t_n`` with nominal follower position ``p_n`` and predicted
leader position ``l_n``, ``nu_n = (p_n - l_n) / |p_n - l_n|`` and the row is

    lo_n <= nu_n . (p(t_n) - l_n) <= hi_n.

* ``D >= D_min`` (outside the keep-out disc C1, not convex) as the half-plane
  ``nu_n . (p - l_n) >= lo_n``: since ``|p - l_n| >= nu_n . (p - l_n)``, every
  point it admits is at least ``lo_n`` from the leader, whatever the
  linearization error.
* ``D <= D_max`` (inside the disc C2, convex) as the tangent
  ``nu_n . (p - l_n) <= hi_n``: it admits ``|p - l_n|`` up to
  ``hi_n / cos(e)`` for a point at angle ``e`` from ``nu_n``, an error of
  second order in the plan's change between samples; the geometric margin
  covers it and the motion between instants (``band_points`` instants per
  step; the D_max disc is convex, so between two instants inside it only
  the curvature of the relative path can leave it).
* Barrier decay: ``h_n >= (1 - gamma)^(t_n / T_s) h_0`` for
  ``h = D - D_min`` and ``h = D_max - D`` (``h_0`` from the measured
  distance), the discrete-time control-barrier condition
  ``h(t + T_s) >= (1 - gamma) h(t)`` unrolled from the measured state.  It
  limits how fast the follower may approach an edge by how far away the edge
  is, so the follower turns or brakes while still well inside; with
  ``h_0 < 0`` (outside) it asks for a recovery at the same rate.

Both edges use the band tightened by ``band_geometric_margin`` (and by the
controller's input margin, through ``d_min``/``d_max``).  The rows are
soft (exact penalty in the QP); the velocity bounds are the motor limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .band import ConstraintRows, StepInputs
from .blocking import band_rows
from .constraints import motor_bounds
from .prediction import (Linearization, leader_arc, leader_command_arc,
                         leader_ramp_arc)


@dataclass(frozen=True)
class PredictiveInfo:
    """What the rows were built from (for status, plots and tests)."""

    times: np.ndarray            # (N,)
    leader: np.ndarray           # (N, 2) predicted leader positions
    follower_nominal: np.ndarray  # (N, 2) follower positions, nominal plan
    normals: np.ndarray          # (N, 2)
    lower: np.ndarray            # (N,) bounds on the distance
    upper: np.ndarray            # (N,)
    linearization: Linearization


class PredictiveMode:
    name = "predictive"

    def __init__(self, ctrl, robot, predictor):
        self.ctrl, self.robot = ctrl, robot
        self.predictor = predictor
        # the instants that carry rows (band_spacing), None: all of them
        self.row_index = band_rows(predictor.times, ctrl.band_spacing)
        times = (predictor.times if self.row_index is None
                 else predictor.times[self.row_index])
        self.position_rows = times.size
        # decay factor of the barrier envelope at each instant: band_decay
        # is per gain_period, whatever T_s is
        self._rho = (1.0 - ctrl.band_decay) ** (times / ctrl.gain_period)
        self._motor = motor_bounds(robot.v_max, robot.omega_max,
                                   ctrl.horizon)

    #: ``True``: the rows as ``G U`` (condensed QP); ``False``: as
    #: :class:`LtvRows` for the sparse QP, without forming ``G``.
    dense = True
    #: ``True``: the rows as ``G_b U_b`` per blocked torque (``blocking``;
    #: the predictor has had :meth:`~HorizonPredictor.set_blocking`).
    blocked = False

    def _leader(self, s: StepInputs, times: np.ndarray) -> np.ndarray:
        """The leader's predicted positions at ``times``: toward its
        command (intent), on its seen ramp, or its twist held."""
        c = self.ctrl
        if s.leader_command is not None:
            return leader_command_arc(s.leader_pose, s.leader_twist,
                                      s.leader_command, s.leader_limits,
                                      times)
        if s.leader_accel is not None and c.leader_ramp_s > 0.0:
            return leader_ramp_arc(s.leader_pose, s.leader_twist,
                                   s.leader_accel, times, c.leader_ramp_s)
        return leader_arc(s.leader_pose, s.leader_twist, times)

    def _band(self, s: StepInputs, rel: np.ndarray, times=None, lead=None,
              fol=None, headings=None):
        """Unit normals of the rows (``rel`` = follower - leader) and the
        band's envelope at them: ``(nu, lower, upper)``."""
        c = self.ctrl
        dist = np.hypot(rel[:, 0], rel[:, 1])
        ok = dist > 1e-9
        if ok.all():
            nu = rel / dist[:, None]
        else:
            nu = np.empty_like(rel)
            nu[ok] = rel[ok] / dist[ok, None]
            # on top of the leader: push back along the follower's heading
            th = float(s.follower_pose[2])
            nu[~ok] = (-math.cos(th), -math.sin(th))
        d0 = math.hypot(s.follower_pose[0] - s.leader_pose[0],
                        s.follower_pose[1] - s.leader_pose[1])
        if s.hedge is not None:
            lo, hi = s.hedge.band_ahead(s.d_min, s.d_max, s.leader_pose,
                                        s.leader_twist, times, lead, fol,
                                        headings)
        else:
            lo, hi = s.d_min, s.d_max
        a = lo + c.band_geometric_margin
        b = hi - c.band_geometric_margin
        rho = self._rho
        return nu, a + rho * (d0 - a), b + rho * (d0 - b)

    def rows(self, s: StepInputs) -> ConstraintRows:
        if self.blocked or self.row_index is not None:
            return self._rows_at(s)
        dense = self.dense
        lin = self.predictor.linearize(s.follower_pose, s.follower_twist,
                                       s.u_nominal, s.disturbance,
                                       jacobians=dense)
        lead = self._leader(s, lin.times)
        rel = lin.positions - lead
        nu, lower, upper = self._band(s, rel, lin.times, lead, lin.positions,
                                      lin.headings)
        info = PredictiveInfo(times=lin.times, leader=lead,
                              follower_nominal=lin.positions, normals=nu,
                              lower=lower, upper=upper, linearization=lin)
        nu_rel = np.einsum("ij,ij->i", nu, rel)
        if not dense:
            # nu . (p - l) ~ nu . rel + nu . J (U - U_bar)
            return ConstraintRows(
                bounds=self._motor, pos_lower=lower - nu_rel,
                pos_upper=upper - nu_rel, info=info,
                pos_ltv=LtvRows(normals=nu, lengths=lin.lengths,
                                headings=lin.headings,
                                u_nominal=lin.u_nominal))
        g = nu[:, :1] * lin.jac_x + nu[:, 1:] * lin.jac_y
        # nu . (p - l) ~ g U + const
        const = nu_rel - g @ lin.u_nominal
        return ConstraintRows(bounds=self._motor, pos_matrix=g,
                              pos_lower=lower - const,
                              pos_upper=upper - const, info=info)


    def _rows_at(self, s: StepInputs) -> ConstraintRows:
        """The rows at the instants ``row_index`` (all if ``None``), as
        ``G U`` or, blocked, as ``G_b U_b``: the same construction as
        :meth:`rows` on a subset of the instants."""
        idx = self.row_index
        if self.blocked:
            lin = self.predictor.linearize_blocked(
                s.follower_pose, s.follower_twist, s.u_nominal,
                s.disturbance, idx)
        else:
            lin = self.predictor.linearize(s.follower_pose, s.follower_twist,
                                           s.u_nominal, s.disturbance)
        times = lin.times if idx is None else lin.times[idx]
        lead = self._leader(s, times)
        fol = lin.positions if idx is None else lin.positions[idx]
        if self.blocked and s.hedge is None and self.predictor.kernels:
            k = self.predictor._kernels_mod
            nu, lower, upper, g, pl, pu = k.blocked_band_rows(
                fol, np.ascontiguousarray(lead, float), s.follower_pose,
                s.leader_pose, float(s.d_min), float(s.d_max),
                float(self.ctrl.band_geometric_margin), self._rho,
                lin.jac_x, lin.jac_y, lin.ju_nominal)
            info = PredictiveInfo(times=times, leader=lead,
                                  follower_nominal=fol, normals=nu,
                                  lower=lower, upper=upper, linearization=lin)
            return ConstraintRows(bounds=self._motor, pos_matrix=g,
                                  pos_lower=pl, pos_upper=pu, info=info)
        rel = fol - lead
        nu, lower, upper = self._band(
            s, rel, times, lead, fol,
            lin.headings if idx is None else lin.headings[idx])
        info = PredictiveInfo(times=times, leader=lead, follower_nominal=fol,
                              normals=nu, lower=lower, upper=upper,
                              linearization=lin)
        nu_rel = np.einsum("ij,ij->i", nu, rel)
        if self.blocked:
            g = nu[:, :1] * lin.jac_x + nu[:, 1:] * lin.jac_y
            const = nu_rel - (nu[:, 0] * lin.ju_nominal[0]
                              + nu[:, 1] * lin.ju_nominal[1])
        else:
            jx = lin.jac_x if idx is None else lin.jac_x[idx]
            jy = lin.jac_y if idx is None else lin.jac_y[idx]
            g = nu[:, :1] * jx + nu[:, 1:] * jy
            const = nu_rel - g @ lin.u_nominal
        return ConstraintRows(bounds=self._motor, pos_matrix=g,
                              pos_lower=lower - const,
                              pos_upper=upper - const, info=info)


@dataclass(frozen=True)
class LtvRows:
    """The position rows as the linearization's segments: row ``n`` is
    ``normals[n] . dp_n`` with ``dp`` the position change from the nominal
    plan, ``dp_n = sum_{s <= n} [cos th_s, sin th_s] dl_s + l_s [-sin th_s,
    cos th_s] dth_s`` (``prediction.py``)."""

    normals: np.ndarray     # (N, 2)
    lengths: np.ndarray     # (N,) nominal segment lengths
    headings: np.ndarray    # (N,) nominal mid-segment headings
    u_nominal: np.ndarray   # (2H,)
