"""``carry_world``: both robots and the carried load in a MuJoCo world.

In place of ``leader_sim`` and ``follower_sim``, behind the same topics:
the leader takes ``leader/cmd_vel`` (``geometry_msgs/Twist``, or
``TwistStamped`` with ``stamped``), the follower's wheels
``follower/wheel_torques`` (``std_msgs/Float64MultiArray`` in the order of
``wheel_joints``); both publish ``<robot>/odom`` (``nav_msgs/Odometry``)
and ``<robot>/joint_states`` (``sensor_msgs/JointState``: wheel angles,
rates and applied torques), and the leader the twist it executes on
``leader/twist``, at every integration sub-step (200 Hz by default), in
real time or in lockstep on ``/clock`` (``lockstep: true``;
deterministic: the same run twice gives the same bag).

The load (:mod:`carry_follower.simulation.world`) is published too:
``load/pose`` (``geometry_msgs/PoseStamped``: its leader end and its
heading), ``load/slide`` (``sensor_msgs/JointState`` of the joint
``load_slide``: travel [m], its rate, and the force at its end of travel
[N] as effort), ``load/dropped`` (``std_msgs/Header``, one per drop,
stamped at the instant) and ``/diagnostics`` (drops, the largest end force
and wheel slip; every ``diagnostics_period`` and at once on a drop).

The robots come from ``robot.*``, the slide's travel from
``controller.d_min``/``d_max``, the rest from ``world.*``.  With no torque
command for ``torque_timeout`` the follower's wheels are braked
(``world.brakes``); with no command for ``cmd_timeout`` the leader stops.
Needs the ``mujoco`` package (``make setup`` installs it).
"""

from __future__ import annotations

import math
import sys

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, Twist
from nav_msgs.msg import Odometry
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, Header

from ..params import (Config, ControllerParams, LeaderParams, ParameterError,
                      RobotParams, WorldParams, check_band)
from ..ros.cdr import JointStateEncoder, OdometryEncoder, twist_bytes
from ..ros.convert import Rejected, msg_to_torques, ns_to_stamp
from ..ros.params import declare_group, declare_plain, declare_value
from ..ros.simbase import CommandHold, SimNodeBase, _ro
from ..ros.spin import run_node
from ..simulation.scenarios import PAPER_FOLLOWER_START, PAPER_LEADER_START
from .follower_sim import declare_wheels
from .leader_sim import LeaderCommandInput

#: Joint names of the leader's wheels in its JointState.
LEADER_JOINTS = ["leader_left_wheel_joint", "leader_right_wheel_joint"]


class CarryWorldNode(LeaderCommandInput, SimNodeBase):

    def __init__(self, **kwargs):
        super().__init__("carry_world", **kwargs)
        from ..simulation.world import CarryWorld
        robot = declare_group(self, RobotParams)
        leader = declare_group(self, LeaderParams)
        self.params = declare_group(self, WorldParams)
        band = ControllerParams()
        d_min = declare_value(self, "controller.d_min", band.d_min, _ro(
            "the load's slide: shortest travel (D_min) [m]"))
        d_max = declare_value(self, "controller.d_max", band.d_max, _ro(
            "the load's slide: longest travel (D_max) [m]"))
        check_band(d_min, min(max(band.d_des, d_min), d_max), d_max)
        self.joints, self.order = declare_wheels(self)
        self.stamped = declare_plain(
            self, "stamped", False,
            "take geometry_msgs/TwistStamped instead of Twist on "
            "leader/cmd_vel")
        self.cmd_timeout = declare_plain(
            self, "cmd_timeout", 0.5,
            "the leader stops when no command arrived for this long [s]",
            lo=0.0)
        self.torque_timeout = declare_plain(
            self, "torque_timeout", 0.5,
            "the follower's wheels are braked (world.brakes) when no torque "
            "command arrived for this long [s]", lo=0.0)
        self.diag_period_ns = int(declare_plain(
            self, "diagnostics_period", 0.5,
            "period of /diagnostics [s] (also sent on a drop)", lo=0.01)
            * 1e9)
        starts = {}
        for name, default in (("leader", PAPER_LEADER_START),
                              ("follower", PAPER_FOLLOWER_START)):
            start = declare_plain(
                self, f"{name}_initial_pose", list(default),
                f"the {name}'s initial [x, y, yaw] in frame_id "
                f"[m, m, rad]")
            if len(start) != 3 or not all(math.isfinite(x) for x in start):
                raise ParameterError(
                    f"{name}_initial_pose = {list(start)}: must be 3 finite "
                    f"values")
            starts[name] = list(start)
        cfg = Config(robot=robot, leader=leader, world=self.params,
                     controller=ControllerParams().replace(
                         d_min=d_min, d_max=d_max,
                         d_des=min(max(band.d_des, d_min), d_max)))
        self.world = CarryWorld(cfg, starts["leader"], starts["follower"])
        self.robot = robot
        self._odom = {k: OdometryEncoder(self.frame_id, f"{k}/base_link")
                      for k in ("leader", "follower")}
        self._joints = {"leader": JointStateEncoder(LEADER_JOINTS),
                        "follower": JointStateEncoder(self.joints)}
        self._leader_order = (1, 0)    # right, left -> LEADER_JOINTS
        self._slide_enc = JointStateEncoder(["load_slide"])
        # the follower's motor driver, as follower_sim's (a command queued
        # while the world was paused applies from its arrival)
        self.hold = CommandHold(self.torque_timeout, 2 * self.substep_ns)
        self.torque_count = 0
        #: torque messages rejected, by reason (the lockstep runner counts
        #: them with the accepted ones)
        self.rejected: dict[str, int] = {}
        self.cmd_rejected: dict[str, int] = {}
        self.drops_sent = 0
        self._drop_stamps: list[int] = []
        self._last_diag_ns: int | None = None
        self._diag_drops = 0
        pub = self.create_publisher
        self.odom_pub = {k: pub(Odometry, f"{k}/odom", 100)
                         for k in ("leader", "follower")}
        self.joint_pub = {k: pub(JointState, f"{k}/joint_states", 100)
                          for k in ("leader", "follower")}
        self.twist_pub = pub(Twist, "leader/twist", 100)
        self.load_pose_pub = pub(PoseStamped, "load/pose", 100)
        self.slide_pub = pub(JointState, "load/slide", 100)
        self.drop_pub = pub(Header, "load/dropped", 10)
        self.diag_pub = pub(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(Float64MultiArray, "follower/wheel_torques",
                                 self._on_torque, 100)
        self._subscribe_command(self.cmd_rejected)

    # -- inputs ---------------------------------------------------------------
    def _on_torque(self, msg: Float64MultiArray) -> None:
        try:
            u = msg_to_torques(msg, self.order)
        except Rejected as exc:
            self.rejected[exc.reason] = self.rejected.get(exc.reason, 0) + 1
            self.throttled.warning("wheel_torques_rejected",
                                   f"wheel_torques rejected: {exc}")
            return
        self.hold.record(u, self.now_ns, self.arrival_clock_ns())
        self.torque_count += 1

    def applied_torque(self, at_ns: int):
        """The follower's torque command, or None when there is none (the
        world saturates it, or brakes the wheels)."""
        return self.hold.applied(at_ns)

    # -- simulation -----------------------------------------------------------
    def integrate(self, start_ns: int, duration_s: float) -> None:
        w = self.world
        drops, t0 = w.drops, w.t
        for at_ns, seconds, cmd in self.command_spans(start_ns, duration_s):
            w.advance(cmd, self.applied_torque(at_ns), seconds)
        for t in w.drop_times[drops:]:
            stamp = start_ns + int(round((t - t0) * 1e9))
            self._drop_stamps.append(stamp)
            self.get_logger().error(
                f"load dropped at t={stamp * 1e-9:.3f} s: more than "
                f"world.breakaway_force = {self.params.breakaway_force:g} N "
                f"at the slide's end")

    def publish_state(self, stamp_ns: int) -> None:
        w = self.world
        for k in ("leader", "follower"):
            twist = w.twist(k)
            self.odom_pub[k].publish(self._odom[k].encode(
                stamp_ns, w.pose(k), twist))
            angle, rate = w.wheels(k)
            u = w.applied[k]
            pos, vel, eff = [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]
            order = self.order if k == "follower" else self._leader_order
            for i, idx in enumerate(order):     # i = 0 right, 1 left
                pos[idx] = float(angle[i])
                vel[idx] = float(rate[i])
                eff[idx] = float(u[i])
            self.joint_pub[k].publish(self._joints[k].encode(
                stamp_ns, pos, vel, eff))
            if k == "leader":
                self.twist_pub.publish(twist_bytes(*twist))
        load = w.load()
        if load is not None:
            self._publish_load(stamp_ns, load)
        if (self._last_diag_ns is None or self._diag_drops < w.drops
                or stamp_ns - self._last_diag_ns >= self.diag_period_ns):
            self.publish_diagnostics(stamp_ns)

    def _publish_load(self, stamp_ns: int, load) -> None:
        w = self.world
        pos, quat = w.load_pose()
        msg = PoseStamped()
        msg.header.stamp = ns_to_stamp(stamp_ns)
        msg.header.frame_id = self.frame_id
        p, q = msg.pose.position, msg.pose.orientation
        p.x, p.y, p.z = (float(v) for v in pos)
        q.w, q.x, q.y, q.z = (float(v) for v in quat)
        self.load_pose_pub.publish(msg)
        self.slide_pub.publish(self._slide_enc.encode(
            stamp_ns, [load.travel], [w.slide_rate()], [load.force]))
        while self.drops_sent < len(self._drop_stamps):
            stamp = self._drop_stamps[self.drops_sent]
            self.drops_sent += 1
            self.drop_pub.publish(Header(stamp=ns_to_stamp(stamp),
                                         frame_id="load"))

    def publish_diagnostics(self, stamp_ns: int) -> None:
        self._last_diag_ns = stamp_ns
        w = self.world
        self._diag_drops = w.drops
        st = w.stats()
        load = w.load()
        if load is None:
            level, message = DiagnosticStatus.OK, "no load"
        elif not load.attached:
            level, message = DiagnosticStatus.ERROR, (
                f"load dropped ({st['load_dropped']} time(s))")
        elif load.at_end:
            level, message = DiagnosticStatus.WARN, (
                f"load at its end of travel: {load.force:.1f} N")
        else:
            level, message = DiagnosticStatus.OK, "carrying the load"
        kv = {"load_dropped": str(st["load_dropped"]),
              "load_force_max": f"{st['load_force_max']:.3f}",
              "wheel_slip_max": f"{st['wheel_slip_max']:.4f}",
              "leader_wheel_slip_max": f"{st['leader_wheel_slip_max']:.4f}",
              "load_end_steps": str(st["load_end_steps"]),
              "follower_braked": str(w.braked).lower(),
              "torque_received": str(self.torque_count),
              "cmd_received": str(self.cmd_count),
              "rejected_total": str(sum(self.rejected.values())
                                    + sum(self.cmd_rejected.values()))}
        if load is not None:
            kv["load_travel"] = f"{load.travel:.4f}"
            kv["load_force"] = f"{load.force:.3f}"
        status = DiagnosticStatus(
            level=level, name=f"{self.get_name()}: load",
            message=message, hardware_id=self.get_fully_qualified_name(),
            values=[KeyValue(key=k, value=v) for k, v in kv.items()])
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = ns_to_stamp(stamp_ns)
        self.diag_pub.publish(arr)


def main(args=None) -> int:
    return run_node(CarryWorldNode, "carry_world", args, executor="events",
                    startup_errors=(ParameterError, ImportError))


if __name__ == "__main__":
    sys.exit(main())
