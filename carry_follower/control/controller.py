"""The RHC follower controller: reference, bounds and QP in one step.

:class:`FollowerController` is what the ``follower_controller`` node wraps
and what the core simulator calls; it never imports rclpy.  One call of
:meth:`FollowerController.step` is the paper's Steps 2-4 (fig. 10).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .band import StepInputs
from .blocking import BlockedQp, block_lengths, blocking_matrix
from .constraints import Bounds
from .hedge import HedgedTarget
from .model import DiffDriveModel, deadbeat_brake
from .modes import make_mode
from ..params import (Config, ControllerParams, LeaderParams, ParameterError,
                      RobotParams, check_band)
from .prediction import HorizonPredictor, leader_arc, leader_command_arc
from .qp import QpSolution, RhcQp
from .reference import Reference, feedforward_reference, paper_reference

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
    disturbance: np.ndarray     # (2,) estimated acceleration on [v, omega]
    slack_pos: np.ndarray | None  # (N,) slack of the position rows
    constraint_info: object     # the constraint mode's own diagnostics
    # what the predictions below are computed from (on demand)
    _predictor: HorizonPredictor
    _poses: tuple               # (leader_pose, leader_twist, fp, ft)
    linearizations: int = 1     # QP solves this sample (predictive band)
    #: the leader's command the prediction used, with the leader's limits
    _leader_command: tuple | None = None
    #: the (nonlinear) follower positions along ``u_pred`` if the step
    #: already computed them (its relinearization check), else None
    _follower_positions: np.ndarray | None = None

    @property
    def slack_max(self) -> float:
        # the common case, every slack finite: two reductions
        m = float(self.slack.max())
        if self.slack_pos is not None and self.slack_pos.size:
            m = max(m, float(self.slack_pos.max()))
        if math.isfinite(m):
            return m
        sl = self.slack if self.slack_pos is None else np.concatenate(
            [self.slack.reshape(-1), self.slack_pos])
        return float(np.nanmax(sl)) if np.any(np.isfinite(sl)) else math.nan

    @property
    def pred_times(self) -> np.ndarray:
        """Instants of the predictions [s after this step], (N,)."""
        return self._predictor.times

    @cached_property
    def follower_pred(self) -> np.ndarray:
        """Follower positions (N, 2) predicted along the applied plan (the
        torque-driven model, not linearized); NaN if the QP failed."""
        if not self.success:
            return np.full((self._predictor.n, 2), math.nan)
        if self._follower_positions is not None:
            return self._follower_positions
        _, _, fp, ft = self._poses
        return self._predictor.positions(fp, ft, self.u_pred,
                                         self.disturbance)

    @cached_property
    def leader_pred(self) -> np.ndarray:
        """Leader positions (N, 2) predicted with its twist held, or toward
        its command when the step had one."""
        lp, lt, _, _ = self._poses
        if self._leader_command is not None:
            cmd, limits = self._leader_command
            return leader_command_arc(lp, lt, cmd, limits,
                                      self._predictor.times)
        return leader_arc(lp, lt, self._predictor.times)

    @cached_property
    def d_pred(self) -> np.ndarray:
        """Predicted D (N,) along the plan."""
        r = self.follower_pred - self.leader_pred
        return np.hypot(r[:, 0], r[:, 1])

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


#: With ``qp_form: auto``, OSQP takes the sparse form from this horizon on
#: (``benchmarks/bench_step.py``: below it the condensed form is faster).
SPARSE_FROM_HORIZON = 20


def qp_form(solver: str, form: str, horizon: int) -> str:
    """The QP form ``auto`` stands for: condensed for DAQP (a dense
    solver), for OSQP sparse from :data:`SPARSE_FROM_HORIZON` on."""
    if form != "auto":
        if form == "sparse" and solver != "osqp":
            raise ValueError(f"controller.qp_form = 'sparse' and "
                             f"controller.solver = {solver!r}: the sparse "
                             f"form needs osqp")
        return form
    if solver == "osqp" and horizon >= SPARSE_FROM_HORIZON:
        return "sparse"
    return "condensed"


def _as_vec(name: str, value, n: int, check_finite: bool = True
            ) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.shape != (n,):
        a = a.reshape(-1)
        if a.shape != (n,):
            raise ValueError(f"{name}: expected {n} values, got "
                             f"{a.shape[0]}")
    if check_finite and not np.isfinite(a).all():
        raise ValueError(f"{name}: non-finite value in {a.tolist()}")
    return a


_STATE_NAMES = (("leader_pose", 3), ("leader_twist", 2),
                ("follower_pose", 3), ("follower_twist", 2))


def _as_state(values) -> tuple[np.ndarray, ...]:
    """The four step inputs as float vectors, shapes and finiteness
    checked (one finiteness test for all; the message names the first
    offending input)."""
    out = tuple(_as_vec(name, v, n, False)
                for (name, n), v in zip(_STATE_NAMES, values))
    if not np.isfinite(np.concatenate(out)).all():
        for (name, n), a in zip(_STATE_NAMES, out):
            _as_vec(name, a, n)
    return out


class FollowerController:
    """Receding-horizon follower (paper section IV)."""

    #: Bound on the leader acceleration the ramp prediction believes
    #: (above: an odometry glitch, not a leader).
    _leader_accel_max = 20.0

    def __init__(self, robot: RobotParams, ctrl: ControllerParams,
                 leader: LeaderParams | None = None):
        self.robot = robot
        self.ctrl = ctrl
        lp = leader or LeaderParams()
        #: the leader model's limits, for the prediction toward a command
        self.leader_limits = (lp.v_max, lp.omega_max, lp.accel_max,
                              lp.alpha_max)
        #: commands given to :meth:`step` and not used: absurd values
        self.intent_rejected = 0
        #: steps whose leader prediction followed the command
        self.intent_used = 0
        self.model = DiffDriveModel.from_params(robot)
        self.ad, self.bd = self.model.discretize(ctrl.ts)
        #: the distance target hedged against the leader's next command
        #: (``controller.hedge_speed``), None: the target is D^d
        self.hedge = (HedgedTarget(
            self.model, ctrl.ts, min(ctrl.hedge_speed, lp.v_max),
            ctrl.hedge_margin, lp.accel_max, robot.torque_min,
            robot.torque_max) if ctrl.hedge_speed > 0.0 else None)
        #: the distance target of the last step [m]
        self.d_target = ctrl.d_des
        h = ctrl.horizon
        self.predictor = HorizonPredictor(self.model, ctrl.ts, h,
                                          ctrl.band_points)
        self.mode = make_mode(ctrl.constraint_mode, ctrl, robot,
                              self.predictor)
        #: the torque blocks (input blocking), None: one per sample
        self.blocks = block_lengths(h, ctrl.move_blocks)
        row_index = getattr(self.mode, "row_index", None)
        if self.blocks is not None:
            if ctrl.solver != "daqp":
                raise ParameterError(
                    f"controller.move_blocks = {ctrl.move_blocks} with "
                    f"controller.solver = {ctrl.solver!r}: the blocked QP "
                    f"is solved with daqp")
        steps = (np.repeat(np.arange(h), ctrl.band_points)
                 if self.mode.position_rows else None)
        if steps is not None and row_index is not None:
            steps = steps[row_index]
        if self.blocks is not None:
            self.qp_form = "blocked"
            if self.mode.position_rows:
                self.predictor.set_blocking(blocking_matrix(self.blocks))
                self.mode.blocked = True
            self.qp = BlockedQp(
                self.ad, self.bd, h, self.blocks, (ctrl.q_v, ctrl.q_omega),
                (ctrl.r_right, ctrl.r_left), robot.torque_min,
                robot.torque_max, ctrl.slack_weight_l1,
                ctrl.slack_weight_l2, pos_row_steps=steps,
                max_iter=ctrl.max_iter)
        else:
            self.qp_form = qp_form(ctrl.solver, ctrl.qp_form, h)
            if self.mode.position_rows:
                if row_index is not None and self.qp_form == "sparse":
                    raise ParameterError(
                        f"controller.band_spacing = {ctrl.band_spacing} "
                        f"needs the condensed QP form (qp_form "
                        f"{self.qp_form!r})")
                self.mode.dense = self.qp_form == "condensed"
            self.qp = RhcQp(
                self.ad, self.bd, h, (ctrl.q_v, ctrl.q_omega),
                (ctrl.r_right, ctrl.r_left), robot.torque_min,
                robot.torque_max, ctrl.slack_weight_l1,
                ctrl.slack_weight_l2, ctrl.eps_abs, ctrl.eps_rel,
                ctrl.max_iter, ctrl.polish, pos_row_steps=steps,
                solver=ctrl.solver, form=self.qp_form,
                predictor=self.predictor)
        # the observer's per-sample gain: observer_gain is per gain_period
        g = ctrl.observer_gain
        self._observer_gain = g if ctrl.ts == ctrl.gain_period else \
            1.0 - (1.0 - g) ** (ctrl.ts / ctrl.gain_period)
        self._plan: np.ndarray | None = None  # last good torque sequence
        # Disturbance observer: w is a constant acceleration on [v, omega];
        # over one step it adds phi(a, T_s) w to z (like a torque would).
        ad = np.diag(self.ad)
        self._w_gain = np.array([
            (self.bd[0, 0] / self.model.b1) if self.model.b1 else ctrl.ts,
            (self.bd[1, 0] / self.model.b2) if self.model.b2 else ctrl.ts])
        self._xi = np.zeros((2 * h, 2))
        acc = np.zeros(2)
        for j in range(h):
            acc = ad * acc + 1.0
            self._xi[2 * j:2 * j + 2] = np.diag(acc * self._w_gain)
        tmax = max(abs(robot.torque_min), abs(robot.torque_max))
        self._w_max = np.array([2.0 * tmax * self.model.b1,
                                2.0 * tmax * self.model.b2])
        self.disturbance = np.zeros(2)
        self._zref = np.empty((h, 2))   # the reference over the horizon
        self._last_leader_twist: np.ndarray | None = None
        self._last_applied: tuple | None = None  # (z, u) of the last step
        #: what :meth:`step` held before the last step (``again``)
        self._before: tuple | None = None
        #: Tightening of the band on both sides [m] (from the configured
        #: input noise and delay); 0 leaves the band as configured.
        self.band_margin = 0.0

    @classmethod
    def from_config(cls, cfg: Config) -> "FollowerController":
        return cls(cfg.robot, cfg.controller, cfg.leader)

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
        self._last_applied = None
        self._before = None
        self.qp.reset_warm_start()
        return deadbeat_brake(self.ad, self.bd,
                              _as_vec("follower_twist", follower_twist, 2),
                              self.robot.torque_min, self.robot.torque_max)

    def _update_disturbance(self, ft: np.ndarray) -> None:
        """Offset-free tracking: the part of the measured velocity change
        the model does not explain, as a constant acceleration ``w``,
        low-pass filtered with ``observer_gain`` and bounded by the
        acceleration the motors themselves could give."""
        if self._last_applied is None:
            return
        z_prev, u_prev = self._last_applied
        resid = ft - (self.ad @ z_prev + self.bd @ u_prev)
        w_meas = resid / self._w_gain
        w = self.disturbance + self._observer_gain * (
            w_meas - self.disturbance)
        self.disturbance = np.minimum(np.maximum(w, -self._w_max),
                                      self._w_max)

    def _nominal_plan(self, ft: np.ndarray) -> np.ndarray:
        """The previous plan shifted one step (its last input held); without
        one, the torque that holds the current velocities."""
        h = self.ctrl.horizon
        r = self.robot
        if self._plan is not None and self._plan.shape[0] > 1:
            plan = self._plan[1:]
            if plan.shape[0] == h - 1:
                return np.concatenate((plan.reshape(-1), plan[-1]))
            pad = np.repeat(plan[-1:], h - plan.shape[0], axis=0)
            return np.vstack([plan, pad]).reshape(-1)
        hold = np.linalg.solve(self.bd, (np.eye(2) - self.ad) @ ft
                               - self._w_gain * self.disturbance)
        return np.tile(np.clip(hold, r.torque_min, r.torque_max), h)

    def _command(self, leader_command) -> np.ndarray | None:
        """The leader's command as the prediction takes it, or None: not
        given, intent off, or absurd (not two finite values within twice
        the leader's limits; counted in ``intent_rejected``)."""
        if leader_command is None or not self.ctrl.leader_intent:
            return None
        try:
            cmd = np.asarray(leader_command, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            cmd = np.zeros(0)
        v_max, w_max = self.leader_limits[:2]
        if cmd.shape != (2,) or not np.isfinite(cmd).all() \
                or abs(cmd[0]) > 2.0 * v_max or abs(cmd[1]) > 2.0 * w_max:
            self.intent_rejected += 1
            return None
        self.intent_used += 1
        return cmd

    def use_kernels(self, on: bool = True) -> None:
        """Run the step's blocked linearization, band rows,
        relinearization check and blocked QP data as compiled loops
        (:mod:`~carry_follower.control.kernels`: equal to the NumPy code to
        rounding, not bit for bit; the free-running controller node's
        ``compiled_step``).  Needs Numba; compiles them now (or loads them
        from the cache), not in the next step."""
        self.predictor.use_kernels(on)
        if hasattr(self.qp, "use_kernels"):
            self.qp.use_kernels(on)
        if on:
            from .kernels import warm_up
            warm_up()

    def step(self, leader_pose, leader_twist, follower_pose,
             follower_twist, leader_command=None,
             again: bool = False) -> StepResult:
        """One sample: poses ``[x, y, theta]``, twists ``[v, omega]``;
        ``leader_command``: the leader's commanded twist, fresh (the
        caller judges its age), used with ``controller.leader_intent``.
        ``again``: this sample's step taken anew with newer inputs (news
        heard within the sample): it starts from what the controller held
        before the last step (plan, disturbance estimate, the leader's
        last twist), so a sample stays one step; after a brake it is a
        step like any other."""
        t0 = time.perf_counter()
        if again and self._before is not None:
            (self._plan, self._last_applied, self.disturbance,
             self._last_leader_twist, self.intent_used,
             self.intent_rejected) = self._before
        else:
            self._before = (self._plan, self._last_applied,
                            self.disturbance, self._last_leader_twist,
                            self.intent_used, self.intent_rejected)
        lp, lt, fp, ft = _as_state((leader_pose, leader_twist,
                                    follower_pose, follower_twist))
        c, r = self.ctrl, self.robot
        cmd = self._command(leader_command)
        h = c.horizon
        d_lo, d_hi = (c.d_min, c.d_max) if self.band_margin == 0.0 \
            else self.effective_band()
        d_des = c.d_des
        hedge = None
        if self.hedge is not None:
            h_lo, h_hi = self.hedge.band(d_lo, d_hi, lp, lt, fp)
            if c.hedge_target:
                d_des = min(max(d_des, h_lo), h_hi)
            if c.hedge_rows and self.mode.position_rows:
                # the rows narrow the band per instant, along the prediction
                hedge = self.hedge
            elif c.hedge_rows:
                d_lo, d_hi = h_lo, h_hi
        self.d_target = d_des
        if c.reference_mode == "feedforward":
            ref = feedforward_reference(lp, lt, fp, d_des, c.k_rho,
                                        c.k_alpha, c.k_phi, c.ff_cos_min,
                                        c.ff_phi_axis)
        else:
            ref = paper_reference(lp, lt, fp, d_des, c.k_rho, c.k_alpha,
                                  c.k_phi)
        free = None
        if c.disturbance_observer:
            self._update_disturbance(ft)
            free = self.qp.phi @ ft + self._xi @ self.disturbance
        w = self.disturbance
        la = None
        if c.leader_ramp_s > 0.0 and self._last_leader_twist is not None:
            # the speed's change only: carrying omega's on made random
            # drives worse (README, "Leader prediction")
            dv = (lt[0] - self._last_leader_twist[0]) / c.ts
            la = np.array([min(max(dv, -self._leader_accel_max),
                               self._leader_accel_max), 0.0])
        self._last_leader_twist = lt
        zref = self._zref
        zref[:, 0] = ref.v
        zref[:, 1] = ref.omega
        u_nom = (self._nominal_plan(ft) if self.mode.position_rows else None)
        self.linearizations = 0
        good = None
        checked = (None, None)    # (solution, its nonlinear positions)
        while True:
            rows = self.mode.rows(StepInputs(
                leader_pose=lp, leader_twist=lt, follower_pose=fp,
                follower_twist=ft, d_min=d_lo, d_max=d_hi,
                u_nominal=u_nom, disturbance=w, leader_accel=la,
                leader_command=cmd, leader_limits=self.leader_limits,
                hedge=hedge))
            bounds = rows.bounds
            sol: QpSolution = self.qp.solve(
                ft, zref, bounds.lower, bounds.upper, rows.pos_matrix,
                rows.pos_lower, rows.pos_upper, free=free,
                pos_ltv=rows.pos_ltv)
            self.linearizations += 1
            if not sol.success and good is not None:
                # a refinement pass failed: the last pass that solved stands
                rows, sol = good
                break
            if not (self.mode.position_rows and sol.success) \
                    or self.linearizations >= c.band_iterations:
                break
            good = (rows, sol)
            # The plan moved far from the one the rows were linearized
            # about: linearize again about the new plan (one more SQP
            # iteration within the sample).
            lin = rows.info.linearization
            u_new = sol.u.reshape(-1)
            pos, err = self.predictor.relinearization_error(lin, fp, ft,
                                                            u_new, w)
            checked = (sol, pos)
            if err <= c.band_relinearize_tol:
                break
            u_nom = u_new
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
        torque = np.minimum(np.maximum(np.asarray(torque, float),
                                       r.torque_min), r.torque_max)
        if not np.isfinite(torque).all():  # defensive: never publish NaN
            torque = np.zeros(2)
            source = "brake"
        distance = math.hypot(lp[0] - fp[0], lp[1] - fp[1])
        if c.disturbance_observer:
            self._last_applied = (ft, torque)
        return StepResult(
            torque=torque, source=source, status=sol.status,
            status_val=sol.status_val, success=sol.success,
            iterations=sol.iterations, solve_time_s=sol.solve_time_s,
            step_time_s=time.perf_counter() - t0, reference=ref,
            bounds=bounds, slack=sol.slack, z_pred=sol.z, u_pred=sol.u,
            distance=distance, disturbance=w.copy(), slack_pos=sol.slack_pos,
            constraint_info=rows.info, _predictor=self.predictor,
            _poses=(lp, lt, fp, ft), linearizations=self.linearizations,
            _leader_command=(None if cmd is None
                             else (cmd, self.leader_limits)),
            _follower_positions=(checked[1] if checked[0] is sol
                                 and sol.success else None))
