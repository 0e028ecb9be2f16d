"""The RHC follower controller: reference, bounds and QP in one step.

:class:`FollowerController` is what the ``follower_controller`` node wraps
and what the core simulator calls; it never imports rclpy.  One call of
:meth:`FollowerController.step` is the paper's Steps 2-4 (fig. 10).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from .constraints import Bounds, compute_bounds
from .model import DiffDriveModel, deadbeat_brake
from .params import Config, ControllerParams, RobotParams, check_band
from .qp import QpSolution, RhcQp
from .reference import Reference, paper_reference

#: Tolerance for reporting a bound as active at the first predicted step.
ACTIVE_TOL = 1e-6


@dataclass(frozen=True)
class StepResult:
    """Everything one controller step decided, for nodes and tests."""

    torque: np.ndarray          # (2,) [u_r, u_l], finite, within limits
    source: str                 # 'qp', 'previous_plan', 'brake'
    status: str                 # OSQP status text
    status_val: int
    success: bool               # the QP solved
    iterations: int
    solve_time_s: float         # OSQP update + solve
    step_time_s: float          # the whole step
    reference: Reference
    bounds: Bounds
    slack: np.ndarray           # (H_p, 2); NaN when the QP failed
    z_pred: np.ndarray          # (H_p, 2) predicted [v, omega]
    u_pred: np.ndarray          # (H_p, 2)
    distance: float             # current leader-follower distance D

    @property
    def slack_max(self) -> float:
        return float(np.nanmax(self.slack)) if np.any(
            np.isfinite(self.slack)) else math.nan

    @property
    def active(self) -> dict[str, bool]:
        """Which velocity bounds bind at the first predicted step."""
        if not self.success:
            return {k: False for k in ("v_min", "v_max", "omega_min",
                                       "omega_max")}
        z = self.z_pred[0]
        b = self.bounds
        return {
            "v_min": bool(z[0] <= b.v_min + ACTIVE_TOL),
            "v_max": bool(z[0] >= b.v_max - ACTIVE_TOL),
            "omega_min": bool(z[1] <= b.omega_min + ACTIVE_TOL),
            "omega_max": bool(z[1] >= b.omega_max - ACTIVE_TOL),
        }


def _as_vec(name: str, value, n: int) -> np.ndarray:
    a = np.asarray(value, dtype=float).reshape(-1)
    if a.shape != (n,):
        raise ValueError(f"{name}: expected {n} values, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: non-finite value in {a.tolist()}")
    return a


class FollowerController:
    """Receding-horizon follower (paper section IV)."""

    def __init__(self, robot: RobotParams, ctrl: ControllerParams):
        self.robot = robot
        self.ctrl = ctrl
        self.model = DiffDriveModel.from_params(robot)
        self.ad, self.bd = self.model.discretize(ctrl.ts)
        self.qp = RhcQp(
            self.ad, self.bd, ctrl.horizon, (ctrl.q_v, ctrl.q_omega),
            (ctrl.r_right, ctrl.r_left), robot.torque_min, robot.torque_max,
            ctrl.slack_weight_l1, ctrl.slack_weight_l2, ctrl.eps_abs,
            ctrl.eps_rel, ctrl.max_iter, ctrl.polish)
        self._plan: np.ndarray | None = None  # last good torque sequence
        #: Tightening of the band on both sides [m] (from the configured
        #: input noise and delay); 0 leaves the band as configured.
        self.band_margin = 0.0

    @classmethod
    def from_config(cls, cfg: Config) -> "FollowerController":
        return cls(cfg.robot, cfg.controller)

    def set_band(self, d_min: float, d_des: float, d_max: float) -> None:
        """Run-time change of the band, validated as a whole."""
        check_band(d_min, d_des, d_max)
        self.ctrl = self.ctrl.replace(d_min=d_min, d_des=d_des, d_max=d_max)

    def set_band_margin(self, margin: float) -> None:
        """Tighten the band to ``[d_min + margin, d_max - margin]``."""
        margin = float(margin)
        c = self.ctrl
        if not (math.isfinite(margin) and margin >= 0.0
                and c.d_min + margin < c.d_max - margin):
            raise ValueError(
                f"band margin {margin!r}: must be finite, >= 0 and leave a "
                f"non-empty band [{c.d_min} + m, {c.d_max} - m]")
        self.band_margin = margin

    def effective_band(self) -> tuple[float, float]:
        """The band the constraints enforce: configured, tightened."""
        m = self.band_margin
        return self.ctrl.d_min + m, self.ctrl.d_max - m

    def brake(self, follower_twist) -> np.ndarray:
        """The defined braking torque for the measured follower twist."""
        self._plan = None
        self.qp.reset_warm_start()
        return deadbeat_brake(self.ad, self.bd,
                              _as_vec("follower_twist", follower_twist, 2),
                              self.robot.torque_min, self.robot.torque_max)

    def step(self, leader_pose, leader_twist, follower_pose,
             follower_twist) -> StepResult:
        """One sample: poses ``[x, y, theta]``, twists ``[v, omega]``."""
        t0 = time.perf_counter()
        lp = _as_vec("leader_pose", leader_pose, 3)
        lt = _as_vec("leader_twist", leader_twist, 2)
        fp = _as_vec("follower_pose", follower_pose, 3)
        ft = _as_vec("follower_twist", follower_twist, 2)
        c, r = self.ctrl, self.robot
        h = c.horizon
        ref = paper_reference(lp, lt, fp, c.d_des, c.k_rho, c.k_alpha,
                              c.k_phi)
        d_lo, d_hi = (c.d_min, c.d_max) if self.band_margin == 0.0 \
            else self.effective_band()
        bounds = compute_bounds(c.constraint_mode, lp, lt, fp, d_lo, d_hi,
                                c.ts, h, r.v_max, r.omega_max)
        zref = np.tile([ref.v, ref.omega], (h, 1))
        sol: QpSolution = self.qp.solve(ft, zref, bounds.lower, bounds.upper)
        if sol.success:
            torque = sol.u[0]
            source = "qp"
            self._plan = sol.u
        elif self._plan is not None and self._plan.shape[0] > 1:
            # One failed solve: apply the next input of the last good plan.
            torque = self._plan[1]
            self._plan = self._plan[1:]
            source = "previous_plan"
        else:
            torque = deadbeat_brake(self.ad, self.bd, ft, r.torque_min,
                                    r.torque_max)
            self._plan = None
            source = "brake"
        # OSQP meets bounds to its tolerance only: project onto the limits.
        torque = np.clip(np.asarray(torque, float), r.torque_min,
                         r.torque_max)
        if not np.all(np.isfinite(torque)):  # defensive: never publish NaN
            torque = np.zeros(2)
            source = "brake"
        distance = math.hypot(lp[0] - fp[0], lp[1] - fp[1])
        return StepResult(
            torque=torque, source=source, status=sol.status,
            status_val=sol.status_val, success=sol.success,
            iterations=sol.iterations, solve_time_s=sol.solve_time_s,
            step_time_s=time.perf_counter() - t0, reference=ref,
            bounds=bounds, slack=sol.slack, z_pred=sol.z, u_pred=sol.u,
            distance=distance)
