"""Timing shared by the two simulator nodes (leader and follower plant).

Two ways to advance simulated physics:

* ``lockstep: false`` (default): a timer every sub-step period on the node's
  clock (wall time, or ``/clock`` under ``use_sim_time``); each tick
  integrates the time elapsed since the last one.
* ``lockstep: true``: the node follows ``/clock`` messages directly; on each
  new time it integrates the interval since the previous one in sub-steps of
  ``controller.ts / sim.substeps`` and publishes the state at every
  sub-step, stamped with its exact simulated time.  Nothing depends on
  callback order or wall time, so a run is reproducible bit for bit.

Free-running, the state is integrated up to the clock and published at
``state_rate`` (200 Hz by default), in sub-steps no longer than
``controller.ts / sim.substeps``: the publishing rate is a parameter of its
own, so a faster control loop does not multiply the messages.

``publish_substeps`` (default true) publishes a state at every sub-step, so
bags and the summary see D at the sub-step rate (5 ms by default).  False
publishes only the states at the control instants ``k T_s`` (in lockstep)
or at the tick that first reaches a new control instant (free-running):
a tenth of the messages by default, what the controller needs and no more.

The sub-step period comes from the same parameters the core simulator uses
(``controller.ts``, ``sim.substeps``), read from the shared params file.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from ..params import ControllerParams, ParameterError, SimParams
from .convert import stamp_to_ns
from .params import declare_plain, declare_value
from .throttle import LogThrottle
from .realtime import declare_realtime_priority

#: QoS of the lockstep /clock: every tick must arrive.
CLOCK_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)

#: In free-running mode a gap longer than this many sub-steps is integrated
#: with that many sub-steps at most (e.g. after the process was paused).
MAX_CATCHUP_SUBSTEPS = 100


class CommandHold:
    """A simulated robot's input driver: the newest command (a wheel torque,
    a velocity), held for ``timeout_s`` from the time it applies from, then
    none.

    A command applies from the simulated time the plant had reached when it
    arrived, as a plant integrating in step with its clock receives it,
    unless the clock's time of arrival (``clock_ns``) is more than
    ``grace_ns`` later: then from that arrival.  With a ``grace_ns`` of two
    sub-steps that is a plant that was not running (its process paused,
    e.g. SIGSTOP): a command that waited in its queue then applies from
    its arrival, not from the start of the pause, so the catch-up
    integrates the paused interval under what the driver held during it
    (the command before the pause, until its timeout).  With ``grace_ns =
    0`` every command applies from its arrival on the clock.
    """

    def __init__(self, timeout_s: float, grace_ns: int):
        self.timeout_ns = int(round(timeout_s * 1e9))
        self.grace_ns = int(grace_ns)
        self._times: list[int] = []
        self._commands: list = []

    def record(self, u, sim_ns: int, clock_ns: int | None = None) -> int:
        """Take command ``u``; returns the time it applies from."""
        t = sim_ns
        if clock_ns is not None and clock_ns - sim_ns > self.grace_ns:
            t = clock_ns
        if self._times and t < self._times[-1]:
            t = self._times[-1]
        self._times.append(t)
        self._commands.append(u)
        return t

    def applied(self, at_ns: int):
        """The command in force at ``at_ns`` (None: none, or timed out).
        The plant asks in time order: commands superseded before ``at_ns``
        are forgotten."""
        i = bisect.bisect_right(self._times, at_ns) - 1
        if i < 0:
            return None
        if i > 0:
            del self._times[:i], self._commands[:i]
        if at_ns - self._times[0] > self.timeout_ns:
            return None
        return self._commands[0]

    def changes(self, start_ns: int, end_ns: int) -> list[int]:
        """The times strictly between ``start_ns`` and ``end_ns`` from which
        a newer command applies (where a sub-step is to be split)."""
        lo = bisect.bisect_right(self._times, start_ns)
        hi = bisect.bisect_left(self._times, end_ns)
        return self._times[lo:hi]


class SimNodeBase(Node):
    """Subclasses implement :meth:`integrate` and :meth:`publish_state`."""

    def __init__(self, name: str, **kwargs):
        super().__init__(name, **kwargs)
        self.throttled = LogThrottle(self.get_logger())
        ts = declare_value(self, "controller.ts", ControllerParams().ts,
                           _ro("control period T_s; with sim.substeps it "
                               "sets the integration sub-step [s]"))
        substeps = declare_value(self, "sim.substeps", SimParams().substeps,
                                 _ro("integration sub-steps per T_s"))
        if not ts > 0.0:
            raise ParameterError(f"controller.ts = {ts}: must be > 0")
        if substeps < 1:
            raise ParameterError(f"sim.substeps = {substeps}: must be >= 1")
        self.substep_ns = int(round(ts * 1e9 / substeps))
        self.lockstep = declare_plain(
            self, "lockstep", False,
            "follow /clock messages exactly (deterministic simulation)")
        self.frame_id = declare_plain(self, "frame_id", "odom",
                                      "fixed world frame of the odometry")
        self.publish_substeps = declare_plain(
            self, "publish_substeps", True,
            "publish the state at every integration sub-step; false: only "
            "at the control instants k*controller.ts")
        self.state_rate = declare_plain(
            self, "state_rate", 200.0,
            "free-running: rate at which the state is integrated up to the "
            "clock and published [Hz], whatever T_s and sim.substeps are "
            "(integration stays in sub-steps of controller.ts / "
            "sim.substeps); 0: every sub-step.  Lockstep ignores it "
            "(publish_substeps decides)", lo=0.0)
        declare_realtime_priority(self)
        self.ts_ns = int(round(ts * 1e9))
        self._published_period: int | None = None
        self.last_ns: int | None = None
        if self.lockstep:
            self.create_subscription(Clock, "/clock", self._on_clock,
                                     CLOCK_QOS)
        else:
            period = (1.0 / self.state_rate if self.state_rate > 0.0
                      else self.substep_ns * 1e-9)
            self._state_period_s = period
            # start on the clock's grid of that period, so that simulators
            # of the same rate publish at the same instants (and a
            # controller locked to their states sees both fresh)
            self._aligner = GridAligner(int(round(period * 1e9)))
            self._timer = None
            self._align()

    def declare_body(self, child_frame_id: str, initial_pose) -> list:
        """``child_frame_id`` and ``initial_pose`` of the simulated robot;
        returns the validated initial ``[x, y, yaw]``."""
        self.child_frame_id = declare_plain(
            self, "child_frame_id", child_frame_id,
            "child frame of the published odometry")
        start = declare_plain(self, "initial_pose", list(initial_pose),
                              "initial [x, y, yaw] in frame_id [m, m, rad]")
        if len(start) != 3 or not all(math.isfinite(x) for x in start):
            raise ParameterError(
                f"initial_pose = {list(start)}: must be 3 finite values")
        return list(start)

    @property
    def now_ns(self) -> int:
        """Simulated time of the current state (clock time if not begun)."""
        if self.last_ns is not None:
            return self.last_ns
        return self.get_clock().now().nanoseconds

    def arrival_clock_ns(self) -> int | None:
        """The clock's time now, for dating an input that arrives while
        the state may lag the clock (free-running, once begun); None in
        lockstep or before the first state, where the state's time
        (:attr:`now_ns`) is the input's time."""
        if self.lockstep or self.last_ns is None:
            return None
        return self.get_clock().now().nanoseconds

    # -- subclass interface -------------------------------------------------
    def integrate(self, start_ns: int, duration_s: float) -> None:
        """Advance the state by one sub-step starting at ``start_ns``."""
        raise NotImplementedError

    def publish_state(self, stamp_ns: int) -> None:
        raise NotImplementedError

    # -- timing ---------------------------------------------------------------
    def _advance_to(self, t_ns: int, publish_each: bool) -> None:
        """Integrate up to ``t_ns``; publish every sub-step state
        (``publish_each``) or the last one only, in either case only if
        ``publish_substeps`` or the state is the first of a new control
        period."""
        if self.last_ns is None:
            self.last_ns = t_ns
            self._publish(t_ns)
            return
        span = t_ns - self.last_ns
        if span <= 0:
            return
        n = max(1, min(MAX_CATCHUP_SUBSTEPS,
                       int(math.ceil(span / self.substep_ns - 1e-6))))
        start = self.last_ns
        every = self.publish_substeps
        for i in range(n):
            t0 = start + (i * span) // n
            t1 = start + ((i + 1) * span) // n
            self.integrate(t0, (t1 - t0) * 1e-9)
            self.last_ns = t1
            if not (publish_each or i == n - 1):
                continue
            if every or t1 // self.ts_ns != self._published_period:
                self._publish(t1)

    def _publish(self, t_ns: int) -> None:
        self._published_period = t_ns // self.ts_ns
        self.publish_state(t_ns)

    def _on_clock(self, msg: Clock) -> None:
        self._advance_to(stamp_to_ns(msg.clock), publish_each=True)

    def _align(self) -> None:
        now = self.get_clock().now().nanoseconds
        self._align_timer = self.create_timer(
            self._aligner.wait_ns(now) * 1e-9, self._start_grid)

    def _start_grid(self) -> None:
        self.destroy_timer(self._align_timer)
        self._align_timer = None
        self._timer = self.create_timer(self._state_period_s, self._on_timer)
        self._on_timer()

    def _on_timer(self) -> None:
        now = self.get_clock().now().nanoseconds
        a = self._aligner
        was_aligned = a.aligned
        if a.observe(now):
            # the firings drifted off the grid (the timer's phase is the
            # instant it was created, late by the alignment's own wake-up):
            # start it again, that much earlier
            self.get_logger().info(
                f"state timer {a.last_offset_ns * 1e-3:.0f} us off the "
                f"{a.period_ns * 1e-6:g} ms grid: re-aligned "
                f"(attempt {a.attempts} of {a.max_attempts})")
            self.destroy_timer(self._timer)
            self._timer = None
            self._align()
        elif a.aligned and not was_aligned:
            self.get_logger().info(
                f"state timer on the {a.period_ns * 1e-6:g} ms grid "
                f"({a.last_offset_ns * 1e-3:+.0f} us) after {a.attempts} "
                f"re-alignment(s)")
        self._advance_to(now, publish_each=False)


@dataclass
class GridAligner:
    """Keeps a periodic timer's firings on the clock's grid of its period
    (ROS-free; integer nanoseconds on any clock).

    A timer's phase is the instant it was created; created from a one-shot
    timer aimed at a grid instant, it is late by that timer's wake-up
    (0.1-1 ms seen here), and two simulators aligned so differ by as much.
    :meth:`observe` takes each firing's time: once the smallest offset from
    the nearest grid instant over ``window`` firings exceeds ``tolerance_ns``
    it returns True, and the next :meth:`wait_ns` aims that much earlier
    (``lead_ns``), at most ``max_attempts`` times.  The offset taken is the
    window's smallest: a firing comes late by its wake-up, never early, so
    a loaded start-up (every node starting at once) does not skew it.
    Once a window was within the tolerance, it takes ``confirm_windows``
    windows in a row off the grid by the same offset, more than
    ``realign_ns``, to re-align: a burst of load makes every firing of a
    window late, and re-creating the timer then would cost a state and
    move the phase off the grid."""

    period_ns: int
    tolerance_ns: int = 150_000
    window: int = 16
    max_attempts: int = 20
    lead_ns: int = 0
    attempts: int = 0
    #: once aligned: windows in a row off by more than realign_ns before
    #: a re-alignment
    confirm_windows: int = 4
    realign_ns: int = 500_000
    #: the smallest offset of the last full window [ns]
    last_offset_ns: int = 0
    #: a window has been within the tolerance (since the last re-alignment)
    aligned: bool = False
    offsets: list = field(default_factory=list)
    pending: list = field(default_factory=list)

    def __post_init__(self):
        if self.period_ns <= 0:
            raise ValueError(f"period_ns = {self.period_ns}: must be > 0")

    def offset_ns(self, now_ns: int) -> int:
        """Signed offset of ``now_ns`` from the nearest grid instant."""
        half = self.period_ns // 2
        return (now_ns + half) % self.period_ns - half

    def wait_ns(self, now_ns: int) -> int:
        """Time from ``now_ns`` to the next grid instant, less the lead
        (at least a quarter period, so the aim is never in the past)."""
        wait = self.period_ns - now_ns % self.period_ns - self.lead_ns
        while wait < self.period_ns // 4:
            wait += self.period_ns
        return wait

    def observe(self, now_ns: int) -> bool:
        """Record a firing at ``now_ns``; True: re-align now."""
        if self.attempts >= self.max_attempts:
            return False
        self.offsets.append(self.offset_ns(now_ns))
        if len(self.offsets) < self.window:
            return False
        # a firing is late by the wake-up, never early: the earliest of
        # the window is the timer's phase
        off = min(self.offsets)
        self.offsets.clear()
        self.last_offset_ns = off
        if abs(off) <= self.tolerance_ns:
            self.aligned = True
            self.pending.clear()
            return False
        if self.aligned:
            # Once on the grid, a timer's phase does not drift on its own
            # clock: a window off it is load (every firing of it late)
            # far more often than a phase that moved.  Re-align only on
            # ``confirm_windows`` windows in a row, off by more than
            # ``realign_ns``, that agree.
            if abs(off) <= self.realign_ns:
                self.pending.clear()
                return False
            self.pending.append(off)
            if len(self.pending) < self.confirm_windows:
                return False
            if max(self.pending) - min(self.pending) > 2 * self.tolerance_ns:
                self.pending.pop(0)
                return False
            off = min(self.pending, key=abs)
            self.pending.clear()
            self.aligned = False
        self.lead_ns += off
        self.attempts += 1
        return True


def _ro(description: str):
    from rcl_interfaces.msg import ParameterDescriptor
    return ParameterDescriptor(description=description, read_only=True)
