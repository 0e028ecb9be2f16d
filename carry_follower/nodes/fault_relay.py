"""``fault_relay``: faults between the simulators and the controller.

Sits on the three streams a carrying robot depends on and passes them on
through the core's fault channels (:mod:`carry_follower.simulation.faults`, the spec
file of the ``faults_file`` parameter):

* ``leader/odom`` -> ``faults/leader/odom`` and ``follower/odom`` ->
  ``faults/follower/odom`` (remap the controller's inputs there);
* ``follower/wheel_torques`` -> ``faults/follower/wheel_torques`` (remap
  the plant's input there);
* ``leader/cmd_vel`` -> ``faults/leader/cmd_vel`` (the leader's command as
  the controller hears it: remap its ``intent_topic`` there).  It leaves as
  ``TwistStamped`` stamped with the time it was sent (its own stamp when it
  came stamped, ``stamped: true``, else the time the relay took it), so the
  controller (``intent_stamped: true``) knows its age however late it is.

Messages are taken and passed on as CDR bytes (``raw=True``): one that is
not perturbed leaves as it came; a perturbed one is re-encoded with the
same stamp and frames (:mod:`carry_follower.ros.cdr`).  Odometry the relay
cannot read (malformed, non-finite, bad quaternion) passes unperturbed:
rejecting it is the controller's job.

``lockstep: false``: the send time is the node's clock at receipt; what is
due is published on every arrival and by a timer every ``release_period``
(5 ms: idle, 4 % of a core here, against 11 % with a 1 ms timer), so a
delivery is late by at most that period, and by about 2.5 ms with both
odometries at 200 Hz.  ``lockstep: true``: the send time of a state is its
stamp, a torque's is the current tick, and the lockstep runner calls
:meth:`FaultRelayNode.release` at each tick: the same deliveries, in the
same order, as the core simulator's.
"""

from __future__ import annotations

import sys

import numpy as np

from geometry_msgs.msg import Twist, TwistStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from ..simulation.faults import (CMD_STREAM, TORQUE_STREAM, Command,
                                 DeliveryQueue, FaultChannels, FaultSpec,
                                 FaultSpecError, State, load_faults)
from ..params import ParameterError
from ..ros.cdr import OdometryEncoder, odometry_view
from ..ros.convert import (Rejected, ns_to_stamp, odometry_to_state,
                           stamp_to_ns)
from ..ros.params import declare_plain
from ..ros.realtime import declare_realtime_priority
from ..ros.spin import run_node

#: Stream -> (input topic, output topic, message type).
TOPICS = {
    "leader_odom": ("leader/odom", "faults/leader/odom", Odometry),
    "follower_odom": ("follower/odom", "faults/follower/odom", Odometry),
    TORQUE_STREAM: ("follower/wheel_torques",
                    "faults/follower/wheel_torques", Float64MultiArray),
    CMD_STREAM: ("leader/cmd_vel", "faults/leader/cmd_vel", TwistStamped),
}

#: Remaps that put the relay between the nodes: controller, plant.
CONTROLLER_REMAPS = ("leader/odom:=faults/leader/odom",
                     "follower/odom:=faults/follower/odom")
#: The controller's parameters that take the command from the relay.
CONTROLLER_INTENT = {"intent_topic": "faults/leader/cmd_vel",
                     "intent_stamped": True}
PLANT_REMAPS = ("follower/wheel_torques:=faults/follower/wheel_torques",)


class FaultRelayNode(Node):

    def __init__(self, spec: FaultSpec | None = None, **kwargs):
        super().__init__("fault_relay", **kwargs)
        path = declare_plain(self, "faults_file", "",
                             "fault spec YAML (empty: pass everything on)")
        self.lockstep = declare_plain(
            self, "lockstep", False,
            "send times from stamps and ticks, release() per tick")
        self.stamped = declare_plain(
            self, "stamped", False,
            "leader/cmd_vel carries geometry_msgs/TwistStamped, not Twist")
        declare_realtime_priority(self)
        if spec is None:
            try:
                spec = load_faults(path) if path else FaultSpec()
            except (FaultSpecError, OSError) as exc:
                raise ParameterError(f"faults_file = {path!r}: {exc}") \
                    from None
        self.spec = spec
        self.channels = FaultChannels(spec)
        self.queue = DeliveryQueue()
        self.tick_ns = 0
        self.received = {s: 0 for s in TOPICS}
        self.published = {s: 0 for s in TOPICS}
        self.last_stamp_ns: dict[str, int | None] = {s: None for s in TOPICS}
        self.pubs = {}
        self._encoders: dict[tuple[str, str], OdometryEncoder] = {}
        for stream, (src, dst, typ) in TOPICS.items():
            self.pubs[stream] = self.create_publisher(typ, dst, 100)
            if stream == CMD_STREAM:
                continue
            self.create_subscription(
                typ, src, lambda m, s=stream: self._on_msg(s, m), 100,
                raw=True)
        src = TOPICS[CMD_STREAM][0]
        if self.stamped:
            self.create_subscription(
                TwistStamped, src,
                lambda m: self._on_cmd(m.twist, stamp_to_ns(m.header.stamp)),
                100)
        else:
            self.create_subscription(Twist, src, self._on_cmd, 100)
        period = declare_plain(
            self, "release_period", 0.005,
            "(not lockstep) longest wait for a due message [s]", lo=0.0005)
        if not self.lockstep:
            self.create_timer(period, self._on_timer)

    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def _on_msg(self, stream: str, data: bytes) -> None:
        self.received[stream] += 1
        ch = self.channels[stream]
        if stream == TORQUE_STREAM:
            t = self.tick_ns if self.lockstep else self._now_ns()
            out = ch.send(t, data)
        else:
            frames = None
            try:
                view = odometry_view(data)
                frames = (view.header.frame_id, view.child_frame_id)
                stamp, pose, twist = odometry_to_state(view)
            except Rejected:
                stamp = (view.header.stamp.sec * 1_000_000_000
                         + view.header.stamp.nanosec) if frames else 0
                pose = twist = None
            self.last_stamp_ns[stream] = stamp
            t = stamp if self.lockstep else self._now_ns()
            out = ch.send(t, State(stamp, pose, twist, raw=(data, frames)),
                          stamp)
        self.queue.push([(d, (stream, m)) for d, m in out])
        if not self.lockstep:
            self.release(self._now_ns())

    def _on_cmd(self, twist: Twist, stamp_ns: int = 0) -> None:
        """The leader's command: sent at its stamp, or now (lockstep: the
        tick); passed on whatever it holds (the controller judges it)."""
        self.received[CMD_STREAM] += 1
        t = self.tick_ns if self.lockstep else self._now_ns()
        sent = stamp_ns if stamp_ns > 0 else t
        cmd = Command(sent, np.array([twist.linear.x, twist.angular.z]))
        out = self.channels[CMD_STREAM].send(t, cmd)
        self.queue.push([(d, (CMD_STREAM, m)) for d, m in out])
        if not self.lockstep:
            self.release(self._now_ns())

    def _publish(self, stream: str, m) -> None:
        if stream == CMD_STREAM:
            out = TwistStamped()
            out.header.stamp = ns_to_stamp(m.stamp_ns)
            out.twist.linear.x = float(m.cmd[0])
            out.twist.angular.z = float(m.cmd[1])
        elif stream == TORQUE_STREAM:
            out = m
        elif not m.perturbed:
            out = m.raw[0]
        else:
            frames = m.raw[1]
            enc = self._encoders.get(frames)
            if enc is None:
                enc = self._encoders[frames] = OdometryEncoder(*frames)
            out = enc.encode(m.stamp_ns, m.pose, m.twist)
        self.pubs[stream].publish(out)
        self.published[stream] += 1

    def release(self, t_ns: int) -> int:
        """Publish everything due by ``t_ns``; returns how many."""
        self.tick_ns = t_ns
        due = self.queue.pop_due(t_ns)
        for _, (stream, m) in due:
            self._publish(stream, m)
        return len(due)

    def _on_timer(self) -> None:
        if len(self.queue):
            self.release(self._now_ns())

    def counts(self) -> dict:
        return self.channels.counts()


def main(args=None) -> int:
    return run_node(FaultRelayNode, "fault_relay", args, executor="events")


if __name__ == "__main__":
    sys.exit(main())
