"""The carry guard on the leader's command (ROS-free).

The guard sits between the human's command source (teleop, twist_mux) and
the leader's base.  While the pair is healthy it passes the human's command
through unchanged; when it is not, it replaces the command by a stop at the
leader's own limits (``leader.accel_max``, ``leader.alpha_max``), and holds
the leader at rest until the pair has been healthy for
``guard.release_time``.  The pair is unhealthy, for these reasons (each
counted), when

* ``controller_silent``: the controller's newest status record (its
  heartbeat, :mod:`carry_follower.control.status`) is older than
  ``status_timeout``, or none came yet;
* ``controller_inactive``: the record carries a ``lifecycle_state`` field
  (lifecycle_msgs primary-state ids) and it is not 3 (active);
* ``controller_not_engaged``: its ``readiness`` is not ``engaged``;
* ``controller_fallback``: its torques have come from anything but the QP
  (previous plan, brake, stale brake) for longer than ``fallback_time``;
* ``leader_stale`` / ``follower_stale``: the newest odometry the guard
  holds of either robot is older than ``state_timeout`` (the guard computes
  D itself: the controller may be dead);
* ``band_exceeded``: D is outside [D_min, D_max] by more than
  ``band_margin``.

With ``slowdown`` on, the guard also slows the leader near the band's edges
(measured D, and the controller's predicted D extremes while it is on its
QP): the part of the leader's speed that moves D toward the near edge is
scaled by the remaining room over ``slowdown_zone``, and inside the zone the
commanded speed changes at most at ``slowdown_accel``.

Times are integer nanoseconds on the node's clock (wall time, or simulated
time in a lockstep run); the core simulator (:func:`carry_follower.simulation.sim.
simulate`) runs this same class, so a lockstep run with the ``carry_guard``
node equals it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from . import status as st
from .leader import toward
from ..params import GuardParams, LeaderParams

#: Reasons, in the order they are reported.
REASONS = ("controller_silent", "controller_inactive",
           "controller_not_engaged", "controller_fallback", "leader_stale",
           "follower_stale", "band_exceeded")

#: lifecycle_msgs/msg/State primary-state id of an active node.
LIFECYCLE_ACTIVE = 3
LIFECYCLE_STATES = {0: "unknown", 1: "unconfigured", 2: "inactive",
                    3: "active", 4: "finalized"}

#: Guard modes in ``/diagnostics``.
PASS, SLOW, STOP = "pass", "slow", "stop"


class GuardInputError(ValueError):
    """An input the guard refuses; ``reason`` is a counter key."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


@dataclass(frozen=True)
class ControllerStatus:
    """What the guard reads of one status record."""

    stamp_ns: int
    readiness: int
    source: int
    d_pred_min: float
    d_pred_max: float
    d_min: float | None = None
    d_max: float | None = None
    #: lifecycle_msgs primary-state id, or None when the record has none.
    lifecycle_state: int | None = None


_NEEDED = ("stamp_s", "readiness", "source")


def parse_status(label: str, data) -> ControllerStatus:
    """A :class:`ControllerStatus` from a record published under ``label``
    (comma-separated field names); raises :class:`GuardInputError`."""
    names = st.label_fields(label)
    missing = [n for n in _NEEDED if n not in names]
    if missing:
        raise GuardInputError("bad_label", f"fields {missing} missing")
    values = list(data)
    if len(values) != len(names):
        raise GuardInputError("wrong_length", f"{len(values)} values for "
                                              f"{len(names)} fields")
    if not all(isinstance(v, (int, float)) and math.isfinite(v)
               for v in values):
        raise GuardInputError("non_finite", "status has NaN/Inf")
    rec = dict(zip(names, values))
    if rec["stamp_s"] < 0:
        raise GuardInputError("bad_stamp", f"stamp_s = {rec['stamp_s']}")
    readiness = int(round(rec["readiness"]))
    source = int(round(rec["source"]))
    if readiness not in (st.WAITING_FOR_LEADER, st.WAITING_FOR_FOLLOWER,
                         st.ENGAGED):
        raise GuardInputError("bad_value", f"readiness = {rec['readiness']}")
    if not 0 <= source < len(st.SOURCES):
        raise GuardInputError("bad_value", f"source = {rec['source']}")
    life = None
    # 0 is what the record holds when its publisher did not set the field
    # (status.encode fills missing fields with 0): not reported
    if "lifecycle_state" in rec and rec["lifecycle_state"] != 0:
        life = int(round(rec["lifecycle_state"]))
        if life not in LIFECYCLE_STATES:
            raise GuardInputError(
                "bad_value", f"lifecycle_state = {rec['lifecycle_state']}")
    d_min, d_max = rec.get("d_min"), rec.get("d_max")
    if d_min is not None and d_max is not None and not 0 < d_min < d_max:
        d_min = d_max = None  # no usable band in this record
    return ControllerStatus(
        stamp_ns=int(round(rec["stamp_s"] * 1e9)), readiness=readiness,
        source=source, d_pred_min=float(rec.get("d_pred_min", 0.0)),
        d_pred_max=float(rec.get("d_pred_max", 0.0)), d_min=d_min,
        d_max=d_max, lifecycle_state=life)


@dataclass
class GuardOutput:
    """One decision: the command to send and why."""

    v: float
    omega: float
    mode: str
    reasons: tuple = ()
    #: The slow-down's speed scale (1: untouched).
    scale: float = 1.0


@dataclass
class CarryGuard:
    params: GuardParams
    leader: LeaderParams
    d_min: float
    d_max: float
    status: ControllerStatus | None = None
    #: (stamp_ns, x, y, yaw, v) of each robot's newest odometry.
    states: dict = field(default_factory=lambda: {"leader": None,
                                                  "follower": None})
    #: Commands replaced, per reason that held at the time.
    counts: dict = field(default_factory=lambda: {r: 0 for r in REASONS})
    #: Healthy -> stopped transitions, per reason that started them.
    trips: dict = field(default_factory=lambda: {r: 0 for r in REASONS})
    rejected: dict = field(default_factory=dict)
    decisions: int = 0
    slowed: int = 0
    #: The leader is held (a decision found a reason, and the pair has not
    #: been healthy for ``release_time`` since).  A guard that has decided
    #: nothing yet holds nothing: its first decision judges the pair.
    stopped: bool = False
    _fallback_since: int | None = None
    _healthy_since: int | None = None
    _last: tuple | None = None      # (t_ns, v, omega) of the last output
    #: (d_pred_min, d_pred_max) of the last two QP records in a row.
    _pred: list = field(default_factory=list)

    def __post_init__(self):
        if not 0 < self.d_min < self.d_max:
            raise ValueError(f"band [{self.d_min}, {self.d_max}]: must have "
                             f"0 < d_min < d_max")

    # -- inputs ---------------------------------------------------------------
    def reject(self, stream: str, reason: str) -> None:
        key = f"{stream}_{reason}"
        self.rejected[key] = self.rejected.get(key, 0) + 1

    def on_status(self, now_ns: int, rec: ControllerStatus,
                  check_future: bool = True) -> bool:
        """Hold a status record; False (counted) if refused."""
        tol = self.params.future_tolerance * 1e9
        if check_future and rec.stamp_ns - now_ns > tol:
            self.reject("status", "future_stamp")
            return False
        held = self.status
        if held is not None and rec.stamp_ns < held.stamp_ns \
                and now_ns - held.stamp_ns <= \
                self.params.status_timeout * 1e9:
            self.reject("status", "out_of_order")
            return False
        self.status = rec
        if rec.source == st.SOURCE_CODE["qp"] and rec.d_pred_max > 0.0:
            self._pred = (self._pred + [(rec.d_pred_min, rec.d_pred_max)]
                          )[-2:]
        else:
            self._pred = []
        if rec.source == st.SOURCE_CODE["qp"]:
            self._fallback_since = None
        elif self._fallback_since is None:
            self._fallback_since = rec.stamp_ns
        if rec.d_min is not None and rec.d_max is not None:
            # The controller's band follows run-time changes: so does this.
            self.d_min, self.d_max = rec.d_min, rec.d_max
        return True

    def on_state(self, which: str, now_ns: int, stamp_ns: int, x: float,
                 y: float, yaw: float, v: float = 0.0,
                 check_future: bool = True) -> bool:
        """Hold a robot's odometry (pose and forward speed); False
        (counted) if refused."""
        if not all(math.isfinite(a) for a in (x, y, yaw, v)):
            self.reject(which, "non_finite")
            return False
        tol = self.params.future_tolerance * 1e9
        if check_future and stamp_ns - now_ns > tol:
            self.reject(which, "future_stamp")
            return False
        held = self.states[which]
        if held is not None and stamp_ns < held[0] \
                and now_ns - held[0] <= self.params.state_timeout * 1e9:
            self.reject(which, "out_of_order")
            return False
        self.states[which] = (stamp_ns, x, y, yaw, v)
        return True

    # -- health ---------------------------------------------------------------
    def distance(self) -> float | None:
        lead, foll = self.states["leader"], self.states["follower"]
        if lead is None or foll is None:
            return None
        return math.hypot(lead[1] - foll[1], lead[2] - foll[2])

    def reasons(self, now_ns: int) -> tuple:
        """The reasons that hold at ``now_ns`` (empty: healthy)."""
        p = self.params
        out = []
        s = self.status
        if s is None or now_ns - s.stamp_ns > p.status_timeout * 1e9:
            out.append("controller_silent")
        if s is not None:
            if s.lifecycle_state is not None \
                    and s.lifecycle_state != LIFECYCLE_ACTIVE:
                out.append("controller_inactive")
            if s.readiness != st.ENGAGED:
                out.append("controller_not_engaged")
            if self._fallback_since is not None \
                    and s.stamp_ns - self._fallback_since \
                    >= p.fallback_time * 1e9:
                out.append("controller_fallback")
        for which in ("leader", "follower"):
            h = self.states[which]
            if h is None or now_ns - h[0] > p.state_timeout * 1e9:
                out.append(f"{which}_stale")
        d = self.distance()
        if d is not None and not (self.d_min - p.band_margin <= d
                                  <= self.d_max + p.band_margin):
            out.append("band_exceeded")
        return tuple(out)

    # -- the decision -----------------------------------------------------------
    def command(self, now_ns: int, v: float, omega: float) -> GuardOutput:
        """The command to send at ``now_ns`` for the human's ``(v, omega)``
        (finite; the node checks)."""
        self.decisions += 1
        reasons = self.reasons(now_ns)
        p = self.params
        if reasons:
            if not self.stopped:
                for r in reasons:
                    self.trips[r] += 1
            self.stopped = True
            self._healthy_since = None
        elif self.stopped:
            if self._healthy_since is None:
                self._healthy_since = now_ns
            if now_ns - self._healthy_since >= p.release_time * 1e9:
                self.stopped = False
        if self.stopped:
            for r in reasons:
                self.counts[r] += 1
            out = self._stop(now_ns, v, omega, reasons)
        elif p.slowdown:
            out = self._slow(now_ns, v, omega)
        else:
            out = GuardOutput(v, omega, PASS)
        self._last = (now_ns, out.v, out.omega)
        return out

    def idle(self, now_ns: int) -> GuardOutput | None:
        """With no human command: the stop profile's next command while
        the leader is held, else None (nothing to send)."""
        reasons = self.reasons(now_ns)
        if not (self.stopped or reasons):
            return None
        # The last command sent stands for the human's: the stop profile
        # ramps from it (a zero here would be an instant stop).
        last_v, last_w = (self._last[1], self._last[2]) if self._last \
            else (0.0, 0.0)
        return self.command(now_ns, last_v, last_w)

    def _stop(self, now_ns, v, omega, reasons) -> GuardOutput:
        """Toward rest at the leader's limits from the last command sent
        (a human command nearer to zero in the same sense is taken); with
        ``match_follower`` and both odometries fresh, toward the speed that
        keeps D where it is while the follower moves (a follower rolling on
        after its controller died is not run into)."""
        if self._last is None:
            return GuardOutput(0.0, 0.0, STOP, reasons)
        t0, v0, w0 = self._last
        dt = max(0, now_ns - t0) * 1e-9
        rw = toward(w0, 0.0, self.leader.alpha_max * dt)
        target = None
        if self.params.match_follower and not (
                "leader_stale" in reasons or "follower_stale" in reasons):
            target = self._matching_speed()
        if target is None:
            rv = toward(v0, 0.0, self.leader.accel_max * dt)
            return GuardOutput(_nearer_zero(rv, v), _nearer_zero(rw, omega),
                               STOP, reasons)
        rv = toward(v0, target, self.leader.accel_max * dt)
        return GuardOutput(rv, _nearer_zero(rw, omega), STOP, reasons)

    def _matching_speed(self) -> float | None:
        """The leader speed for which D changes only to come back inside
        the band's inner half: the follower's radial speed over the
        leader's, plus ``match_gain`` times the distance outside
        [D_min + w/4, D_max - w/4] (w the band's width); None when the
        leader faces across the line between the two (its speed hardly
        changes D)."""
        p = self.params
        lead, foll = self.states["leader"], self.states["follower"]
        d = self.distance()
        if d is None or d <= 1e-9:
            return None
        bearing = math.atan2(lead[2] - foll[2], lead[1] - foll[1])
        c_l = math.cos(lead[3] - bearing)
        if abs(c_l) < 0.3:
            return None
        quarter = 0.25 * (self.d_max - self.d_min)
        lo, hi = self.d_min + quarter, self.d_max - quarter
        err = d - hi if d > hi else (d - lo if d < lo else 0.0)
        radial = foll[4] * math.cos(foll[3] - bearing) - p.match_gain * err
        v = radial / c_l
        return max(-p.match_speed_max, min(p.match_speed_max, v))

    def _slow(self, now_ns, v, omega) -> GuardOutput:
        """Near an edge, or when the controller predicts D to leave the
        band: the leader's speed component that moves D toward that edge
        scaled by the room left over ``slowdown_zone``; in the zone, the
        commanded speed changes at most at ``slowdown_accel``."""
        p = self.params
        lead, foll = self.states["leader"], self.states["follower"]
        d = self.distance()
        if d is None or d <= 1e-9:
            return GuardOutput(v, omega, PASS)
        zone = p.slowdown_zone
        room_hi, room_lo = self.d_max - d, d - self.d_min
        pred = self._pred
        if p.slowdown_predicted and len(pred) == 2:
            # A prediction inside the band leaves the room as it is; one
            # beyond an edge by the zone's width leaves none.  Only what two
            # records in a row predict: at a change of the leader's
            # command one prediction may overshoot (the seen rate of change
            # is extrapolated) while D stays well inside.
            hi = min(r[1] for r in pred)
            lo = max(r[0] for r in pred)
            room_hi = min(room_hi, self.d_max - hi + zone)
            room_lo = min(room_lo, lo - self.d_min + zone)
        # dD/dt from the leader's own motion: v cos(heading - bearing).
        bearing = math.atan2(lead[2] - foll[2], lead[1] - foll[1])
        radial = v * math.cos(lead[3] - bearing)
        room = room_hi if radial > 0.0 else room_lo if radial < 0.0 \
            else zone
        scale = min(1.0, max(0.0, room / zone))
        out_v = v * scale if scale < 1.0 else v
        if min(room_hi, room_lo) < zone and self._last is not None:
            t0, v0, _ = self._last
            dt = max(0, now_ns - t0) * 1e-9
            out_v = toward(v0, out_v, p.slowdown_accel * dt)
        if out_v != v:
            self.slowed += 1
            return GuardOutput(out_v, omega, SLOW, (), scale)
        return GuardOutput(v, omega, PASS)

    # -- reporting --------------------------------------------------------------
    def summary(self) -> dict:
        return {"decisions": self.decisions, "slowed": self.slowed,
                "stopped": self.stopped, "counts": dict(self.counts),
                "trips": dict(self.trips), "rejected": dict(self.rejected)}


def _nearer_zero(ramp: float, human: float) -> float:
    if ramp > 0.0 and 0.0 <= human < ramp:
        return human
    if ramp < 0.0 and ramp < human <= 0.0:
        return human
    return ramp


def guard_from_config(cfg) -> CarryGuard:
    """A guard with the parameters and band of a :class:`~carry_follower.
    params.Config`."""
    return CarryGuard(cfg.guard, cfg.leader, cfg.controller.d_min,
                      cfg.controller.d_max)


def removed_fraction(human, sent, dt: float) -> float:
    """How much of the human's speed command the guard took away:
    ``sum |v_h - v_s| / sum |v_h|`` over samples of the two commands (0 if
    the human never moved)."""
    num = sum(abs(h - s) for h, s in zip(human, sent)) * dt
    den = sum(abs(h) for h in human) * dt
    return num / den if den > 0 else 0.0
