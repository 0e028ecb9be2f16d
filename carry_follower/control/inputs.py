"""Input conditioning: from stamped odometry to the states a control step
takes (ROS-free; the ``follower_controller`` node and the core simulator
both use it).

For each robot the :class:`InputConditioner`

1. ingests stamped states and discards (and counts) any that is not newer
   than the newest accepted one: a duplicate (same stamp) or out of order
   (older stamp);
2. filters noise where noise is declared (``inputs.pose_noise`` ...): the
   new measurement is blended with the model's prediction of the previous
   estimate to the measurement's stamp, ``x = x_pred + K (x_meas - x_pred)``
   with ``K = 1 - exp(-dt / inputs.filter_time)``, per quantity that has a
   declared noise.  The prediction follows the motion the model knows (the
   follower under its torques, the leader on a constant-twist arc), so the
   filter lags only what the model does not know (leader accelerations);
3. predicts the newest estimate forward to the control instant: leader on a
   constant-twist arc (:func:`carry_follower.control.leader.arc_step`), or,
   where the leader's commands are known (:meth:`InputConditioner.command`),
   executing each from the time it was sent, as the leader model does
   (:class:`carry_follower.control.leader.LeaderModel`); follower with the
   torque model (:mod:`carry_follower.control.model`) under the torques the
   controller applied since;
4. computes a band margin: ``margin_sigmas`` standard deviations of the
   filtered position error of both robots (tracked from the declared noise
   and the filter gains), plus ``0.5 leader_accel age^2`` for what the
   leader may have done unseen (what a constant-twist prediction over that
   age may miss): the age of the newest leader state, or of the newest
   command heard where that is younger (the command says what the leader
   did since its state), capped at ``max_margin_fraction`` of the band
   width.

A command is used for what it is at its age: the leader has executed it
since it was sent, and a state stamped after that already shows part of
it, so a command as late as the odometry changes the prediction only by
what it adds, and never makes the margin larger than without it.

A state aged 0 with no declared noise passes through untouched (the same
arrays), so without faults the controller sees exactly what it saw before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .geometry import wrap_angle
from .leader import arc_step, toward
from .model import DiffDriveModel, integrate_plant
from ..params import Config, InputParams, LeaderParams, RobotParams

#: The controller node's default ``stale_timeout`` [s]: older states brake.
STALE_TIMEOUT_S = 0.5
#: The controller node's default ``intent_timeout`` [s]: an older command
#: is not used (the prediction falls back to the leader's seen motion).
INTENT_TIMEOUT_S = 0.5

ROBOTS = ("leader", "follower")


def _in_force(history: list, t_ns: int):
    """The entry of ``history`` (``(from_ns, value)`` in time order) in
    force at ``t_ns``: the last from at or before it, or None."""
    out = None
    for entry in history:
        if entry[0] > t_ns:
            break
        out = entry
    return out


def _keep_from(history: list, t_ns: int) -> None:
    """Drop the entries of ``history`` superseded by ``t_ns``: keep the one
    in force then and those after (the history of three or more only)."""
    if len(history) > 2:
        i = 0
        while i + 1 < len(history) and history[i + 1][0] <= t_ns:
            i += 1
        if i:
            del history[:i]


def command_changed(old, new, arm_m: float, threshold: float) -> bool:
    """Whether the leader's command ``new`` ``[v, omega]`` tells more than
    ``old`` did (None: no command): ``v`` or ``omega * arm_m`` (a speed at
    the carrying distance) differs by more than ``threshold`` [m/s]."""
    if old is None:
        return True
    return (abs(float(new[0]) - float(old[0])) > threshold
            or abs(float(new[1]) - float(old[1])) * arm_m > threshold)


@dataclass
class Estimate:
    stamp_ns: int
    pose: np.ndarray     # [x, y, yaw]
    twist: np.ndarray    # [v, omega]
    pos_var: float = 0.0  # variance of x (and of y) of this estimate [m^2]


@dataclass
class Decision:
    """What one control instant decided (node and core simulator alike)."""

    torque: np.ndarray
    source: str
    result: object | None          # StepResult when the QP step ran
    leader: tuple | None           # (pose, twist) the step used
    follower: tuple | None
    margin: float
    ages_s: tuple = (math.nan, math.nan)


class InputConditioner:
    """See the module docstring.  ``substep_s`` is the integration step of
    the follower prediction (the simulator's sub-step by default)."""

    def __init__(self, robot: RobotParams, inputs: InputParams,
                 substep_s: float, leader: LeaderParams | None = None,
                 intent: bool = True):
        self.inputs = inputs
        #: the leader's commands are used (``controller.leader_intent``);
        #: without, :meth:`command` ignores them and nothing depends on them
        self.intent = intent
        self.leader = leader if leader is not None else LeaderParams()
        self.model = DiffDriveModel.from_params(robot)
        self.substep_ns = max(1, int(round(substep_s * 1e9)))
        self.est: dict[str, Estimate | None] = {r: None for r in ROBOTS}
        self.discarded: dict[str, int] = {}
        self.accepted = {r: 0 for r in ROBOTS}
        #: (t_ns, [u_r, u_l]): torques applied from t_ns on
        self.torques: list[tuple[int, np.ndarray]] = []
        #: (sent_ns, [v, omega]): the leader's commands heard, by send time
        self.commands: list[tuple[int, np.ndarray]] = []
        #: control instants with intent on and no fresh command
        self.intent_fallbacks = 0
        p = inputs
        self._noisy = bool(p.pose_noise or p.yaw_noise or p.v_noise
                           or p.omega_noise)

    @classmethod
    def from_config(cls, cfg: Config) -> "InputConditioner":
        return cls(cfg.robot, cfg.inputs,
                   cfg.controller.ts / cfg.sim.substeps, cfg.leader,
                   cfg.controller.leader_intent)

    # -- ingest ---------------------------------------------------------------
    @property
    def discarded_total(self) -> int:
        return sum(self.discarded.values())

    def _discard(self, which: str, why: str) -> bool:
        key = f"{which}_{why}"
        self.discarded[key] = self.discarded.get(key, 0) + 1
        return False

    def ingest(self, which: str, stamp_ns: int, pose, twist) -> bool:
        """Take a checked state; False (and counted) when discarded."""
        old = self.est[which]
        if old is not None and stamp_ns <= old.stamp_ns:
            return self._discard(which, "duplicate" if stamp_ns ==
                                 old.stamp_ns else "out_of_order")
        self.accepted[which] += 1
        p = self.inputs
        if old is None or not self._noisy:
            self.est[which] = Estimate(stamp_ns, pose, twist,
                                       p.pose_noise ** 2)
            return True
        # (the leader on its twist held, whatever commands were heard: the
        # filter then does not depend on whether a command came before or
        # after this state, which a relay may deliver either way)
        pred_pose, pred_twist = self._predict(which, old, stamp_ns,
                                              commands=False)
        dt = (stamp_ns - old.stamp_ns) * 1e-9
        k = (1.0 - math.exp(-dt / p.filter_time) if p.filter_time > 0.0
             else 1.0)
        pose = np.array(pose, dtype=float)
        twist = np.array(twist, dtype=float)
        if p.pose_noise:
            pose[:2] = pred_pose[:2] + k * (pose[:2] - pred_pose[:2])
            var = (1.0 - k) ** 2 * old.pos_var + k ** 2 * p.pose_noise ** 2
        else:
            var = 0.0
        if p.yaw_noise:
            pose[2] = pred_pose[2] + k * wrap_angle(pose[2] - pred_pose[2])
        if p.v_noise:
            twist[0] = pred_twist[0] + k * (twist[0] - pred_twist[0])
        if p.omega_noise:
            twist[1] = pred_twist[1] + k * (twist[1] - pred_twist[1])
        self.est[which] = Estimate(stamp_ns, pose, twist, var)
        return True

    def reset(self, which: str) -> None:
        """Forget ``which``'s estimate (its stream restarted)."""
        self.est[which] = None

    def applied(self, t_ns: int, torque) -> None:
        """The controller applies ``torque`` from ``t_ns`` on."""
        self.torques.append((t_ns, np.asarray(torque, dtype=float).copy()))
        f = self.est["follower"]
        # Keep the torque in force at the follower's newest stamp and later.
        if f is not None:
            _keep_from(self.torques, f.stamp_ns)

    def command(self, sent_ns: int, cmd) -> bool:
        """The leader's command ``[v, omega]``, sent (and executed by the
        leader from) ``sent_ns``.  One not newer than the newest heard is
        discarded and counted (a duplicate or out of order).  Without
        intent it is ignored: False, not counted."""
        if not self.intent:
            return False
        if self.commands and sent_ns <= self.commands[-1][0]:
            return self._discard("command", "duplicate" if sent_ns ==
                                 self.commands[-1][0] else "out_of_order")
        self.commands.append((int(sent_ns),
                              np.asarray(cmd, dtype=float).copy()))
        lead = self.est["leader"]
        # Keep the command in force at the leader's newest stamp and later.
        if lead is not None:
            _keep_from(self.commands, lead.stamp_ns)
        return True

    def command_at(self, t_ns: int):
        """``(sent_ns, cmd)`` of the command in force at ``t_ns``, or None."""
        return _in_force(self.commands, t_ns)

    def fresh_command(self, t_ns: int, timeout_s: float = INTENT_TIMEOUT_S):
        """The command to predict the leader with at ``t_ns``: the newest
        heard, if sent at most ``timeout_s`` before; else None."""
        c = self.command_at(t_ns)
        if c is None or t_ns - c[0] > timeout_s * 1e9:
            return None
        return c

    # -- prediction -----------------------------------------------------------
    def newest_stamp(self, which: str) -> int | None:
        e = self.est[which]
        return None if e is None else e.stamp_ns

    def _torque_at(self, t_ns: int) -> np.ndarray:
        c = _in_force(self.torques, t_ns)
        return np.zeros(2) if c is None else c[1]

    def _predict(self, which: str, e: Estimate, t_ns: int,
                 commands: bool = True):
        dt_ns = t_ns - e.stamp_ns
        if dt_ns <= 0:
            return e.pose, e.twist
        if which == "leader":
            if not commands or self.command_at(t_ns) is None:
                return (arc_step(e.pose, e.twist[0], e.twist[1],
                                 dt_ns * 1e-9), e.twist)
            return self._predict_leader(e, t_ns)
        state = np.array([*e.pose, *e.twist], dtype=float)
        cuts = [t for t, _ in self.torques if e.stamp_ns < t < t_ns]
        edges = [e.stamp_ns, *cuts, t_ns]
        for a, b in zip(edges[:-1], edges[1:]):
            n = max(1, -(-(b - a) // self.substep_ns))
            state = integrate_plant(self.model, state, self._torque_at(a),
                                    (b - a) * 1e-9, n)
        return state[:3], state[3:]

    def _predict_leader(self, e: Estimate, t_ns: int):
        """The leader from its estimate to ``t_ns`` executing the commands
        in force (from each one's send time), at its speed and acceleration
        limits, in sub-steps; its twist held where no command is known."""
        lp = self.leader
        pose = np.asarray(e.pose, float)
        v, w = float(e.twist[0]), float(e.twist[1])
        cuts = [t for t, _ in self.commands if e.stamp_ns < t < t_ns]
        edges = [e.stamp_ns, *cuts, t_ns]
        for a, b in zip(edges[:-1], edges[1:]):
            c = self.command_at(a)
            if c is None:
                pose = arc_step(pose, v, w, (b - a) * 1e-9)
                continue
            vt = min(max(float(c[1][0]), -lp.v_max), lp.v_max)
            wt = min(max(float(c[1][1]), -lp.omega_max), lp.omega_max)
            n = max(1, -(-(b - a) // self.substep_ns))
            h = (b - a) * 1e-9 / n
            for _ in range(n):
                # the sub-step on its mean twist: exact along a ramp
                v1 = toward(v, vt, lp.accel_max * h)
                w1 = toward(w, wt, lp.alpha_max * h)
                pose = arc_step(pose, 0.5 * (v + v1), 0.5 * (w + w1), h)
                v, w = v1, w1
        return pose, np.array([v, w])

    def state_at(self, which: str, t_ns: int):
        """``(pose, twist)`` of ``which`` at ``t_ns`` (predicted forward when
        ``inputs.predict``), or None before its first state."""
        e = self.est[which]
        if e is None:
            return None
        if not self.inputs.predict or t_ns <= e.stamp_ns:
            return e.pose, e.twist
        return self._predict(which, e, t_ns)

    def age_s(self, which: str, t_ns: int) -> float:
        e = self.est[which]
        return math.nan if e is None else (t_ns - e.stamp_ns) * 1e-9

    def band_margin(self, t_ns: int, d_min: float, d_max: float) -> float:
        """The band tightening [m] for a step at ``t_ns``."""
        p = self.inputs
        var = sum(e.pos_var for e in self.est.values() if e is not None)
        m = p.margin_sigmas * math.sqrt(var) if var > 0.0 else 0.0
        lead = self.est["leader"]
        if lead is not None and t_ns > lead.stamp_ns:
            seen_ns = lead.stamp_ns
            c = self.command_at(t_ns)
            if c is not None and c[0] > seen_ns:
                seen_ns = c[0]
            age = (t_ns - seen_ns) * 1e-9
            m += 0.5 * p.leader_accel * age * age
        return min(m, p.max_margin_fraction * (d_max - d_min))

    # -- one control instant --------------------------------------------------
    def decide(self, ctrl, t_ns: int,
               stale_timeout_s: float = STALE_TIMEOUT_S,
               fresh: tuple[bool, bool] | None = None,
               leader_command=None,
               intent_timeout_s: float = INTENT_TIMEOUT_S,
               again: bool = False) -> Decision:
        """The control step at ``t_ns``: the conditioned states through
        ``ctrl`` (a :class:`~carry_follower.control.controller.FollowerController`),
        or the defined brake when a state is stale or missing (stale
        follower: zero torque; stale leader: deadbeat brake on the
        follower's measured twist).  Records the torque as applied.
        ``fresh`` = ``(leader, follower)`` overrides the staleness test
        (the node adds its own rules to it).  ``leader_command``: the
        leader's commanded twist, fresh (intent), or None; without it, with
        ``controller.leader_intent`` on, the newest command heard
        (:meth:`command`) if fresh, else none (counted in
        ``intent_fallbacks``).  ``again``: the last control instant's step
        taken anew at ``t_ns`` with newer inputs (the controller's
        ``step(again=True)``)."""
        limit_ns = stale_timeout_s * 1e9
        ages = (self.age_s("leader", t_ns), self.age_s("follower", t_ns))
        if fresh is None:
            fresh = {r: self.est[r] is not None
                     and t_ns - self.est[r].stamp_ns <= limit_ns
                     for r in ROBOTS}
        else:
            fresh = dict(zip(ROBOTS, fresh))
        foll = self.state_at("follower", t_ns) if fresh["follower"] else None
        if foll is None:
            ctrl.brake(np.zeros(2))
            dec = Decision(np.zeros(2), "stale_zero", None, None, None, 0.0,
                           ages)
        elif not fresh["leader"]:
            # The brake acts on the measured twist (the newest estimate),
            # as the node always did.
            e = self.est["follower"]
            dec = Decision(ctrl.brake(e.twist), "stale_brake", None, None,
                           (e.pose, e.twist), 0.0, ages)
        else:
            lead = self.state_at("leader", t_ns)
            c = ctrl.ctrl
            margin = self.band_margin(t_ns, c.d_min, c.d_max)
            if margin != ctrl.band_margin:
                ctrl.set_band_margin(margin)
            if leader_command is None and c.leader_intent:
                fc = self.fresh_command(t_ns, intent_timeout_s)
                if fc is None:
                    self.intent_fallbacks += 1
                else:
                    leader_command = fc[1]
            res = ctrl.step(lead[0], lead[1], foll[0], foll[1],
                            leader_command, again=again)
            dec = Decision(res.torque, res.source, res, lead, foll, margin,
                           ages)
        self.applied(t_ns, dec.torque)
        return dec
