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

import math

from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from ..params import ControllerParams, ParameterError, SimParams
from .convert import stamp_to_ns
from .params import declare_plain, declare_value

#: QoS of the lockstep /clock: every tick must arrive.
CLOCK_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)

#: In free-running mode a gap longer than this many sub-steps is integrated
#: with that many sub-steps at most (e.g. after the process was paused).
MAX_CATCHUP_SUBSTEPS = 100


class SimNodeBase(Node):
    """Subclasses implement :meth:`integrate` and :meth:`publish_state`."""

    def __init__(self, name: str, **kwargs):
        super().__init__(name, **kwargs)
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
            period_ns = int(round(period * 1e9))
            now = self.get_clock().now().nanoseconds
            wait = (period_ns - now % period_ns) * 1e-9
            self._align_timer = self.create_timer(wait, self._start_grid)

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

    def _start_grid(self) -> None:
        self.destroy_timer(self._align_timer)
        self._align_timer = None
        self.create_timer(self._state_period_s, self._on_timer)
        self._on_timer()

    def _on_timer(self) -> None:
        self._advance_to(self.get_clock().now().nanoseconds,
                         publish_each=False)


def _ro(description: str):
    from rcl_interfaces.msg import ParameterDescriptor
    return ParameterDescriptor(description=description, read_only=True)
