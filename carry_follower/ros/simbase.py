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
from dataclasses import dataclass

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
            self._period_shifted = False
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
        self._on_timer(fired=False)

    def _on_timer(self, fired: bool = True) -> None:
        """``fired``: called by the timer (its next call is then set), not
        at its creation."""
        now = self.get_clock().now().nanoseconds
        a = self._aligner
        if self._period_shifted:
            # the changed period ran once: the phase moved, back to it
            self._timer.timer_period_ns = a.period_ns
            self._period_shifted = False
        was_aligned = a.aligned
        next_call = self._next_call_ns() if fired else None
        if next_call is not None and a.observe(next_call):
            # the timer's phase is off the grid (it is the instant the
            # timer was created, late by the one-shot's wake-up): rcl's
            # next call is the last one plus the period, so the period
            # after the next call that much shorter (or longer) moves it
            # onto the grid
            self.get_logger().info(
                f"state timer {a.shift_ns * 1e-3:.0f} us off the "
                f"{a.period_ns * 1e-6:g} ms grid: phase moved "
                f"(attempt {a.attempts} of {a.max_attempts})")
            self._timer.timer_period_ns = a.period_ns - a.shift_ns
            self._period_shifted = True
        elif a.aligned and not was_aligned:
            self.get_logger().info(
                f"state timer on the {a.period_ns * 1e-6:g} ms grid "
                f"({a.last_offset_ns * 1e-3:+.0f} us) after {a.attempts} "
                f"phase move(s)")
        self._advance_to(now, publish_each=False)

    def _next_call_ns(self) -> int | None:
        """The instant of the state timer's next call on its clock (rclpy
        gives only the time until it); None when the two clock readings
        around it are more than ``_NEXT_CALL_WINDOW_NS`` apart (the process
        was preempted there: the instant is not known well enough to move
        the phase by)."""
        clock = self.get_clock()
        t0 = clock.now().nanoseconds
        until = self._timer.time_until_next_call()
        t1 = clock.now().nanoseconds
        if until is None or t1 - t0 > _NEXT_CALL_WINDOW_NS:
            return None
        return (t0 + t1) // 2 + until


#: :meth:`SimNodeBase._next_call_ns`: the most the two clock readings around
#: the timer's time-until-next-call may be apart [ns]
_NEXT_CALL_WINDOW_NS = 20_000


@dataclass
class GridAligner:
    """Keeps a periodic timer's phase on the clock's grid of its period
    (ROS-free; integer nanoseconds on any clock).

    A timer's phase is the instant it was created; created from a one-shot
    timer aimed at a grid instant, it is late by that timer's wake-up
    (0.1-1 ms seen here, several ms in a loaded start-up), and two
    simulators started so differ by as much.  :meth:`observe` takes, at
    each firing, the instant of the timer's next call (rcl's: the last one
    plus the period, whatever the wake-ups, so it is the phase exactly,
    also under load): off the nearest grid instant by more than
    ``tolerance_ns``, it returns True and :attr:`shift_ns` says how far to
    move the phase earlier.  The node gives the timer's next period that
    much less, and the one after it the period again (at most
    ``max_attempts`` times: a clock that keeps stepping is left alone).

    (This replaced re-creating the timer from a new one-shot, judged on the
    firings' own times, which a loaded start-up led astray: firings late
    by more than half a period read as early.  Once, one simulator kept a
    phase 1.4 ms off the other's for a whole drive.)"""

    period_ns: int
    tolerance_ns: int = 20_000
    max_attempts: int = 50
    attempts: int = 0
    #: the shift asked for by the last True of :meth:`observe` [ns]
    shift_ns: int = 0
    #: the next call's offset from the grid at the last :meth:`observe`
    last_offset_ns: int = 0
    #: the last observed phase was within the tolerance
    aligned: bool = False

    def __post_init__(self):
        if self.period_ns <= 0:
            raise ValueError(f"period_ns = {self.period_ns}: must be > 0")

    def offset_ns(self, t_ns: int) -> int:
        """Signed offset of ``t_ns`` from the nearest grid instant."""
        half = self.period_ns // 2
        return (t_ns + half) % self.period_ns - half

    def wait_ns(self, now_ns: int) -> int:
        """Time from ``now_ns`` to the next grid instant (at least a
        quarter period, so the aim is never in the past): the one-shot that
        starts the timer."""
        wait = self.period_ns - now_ns % self.period_ns
        while wait < self.period_ns // 4:
            wait += self.period_ns
        return wait

    def observe(self, next_call_ns: int) -> bool:
        """The timer's next call is at ``next_call_ns``; True: move the
        phase earlier by :attr:`shift_ns` now."""
        off = self.offset_ns(next_call_ns)
        self.last_offset_ns = off
        self.aligned = abs(off) <= self.tolerance_ns
        if self.aligned or self.attempts >= self.max_attempts:
            return False
        self.shift_ns = off
        self.attempts += 1
        return True


def _ro(description: str):
    from rcl_interfaces.msg import ParameterDescriptor
    return ParameterDescriptor(description=description, read_only=True)
