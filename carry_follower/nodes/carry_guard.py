"""``carry_guard``: the guard on the leader's command.

Sits between the human's command source and the leader's base:
``leader/cmd_vel_in`` -> guard -> ``leader/cmd_vel`` (both remappable;
``geometry_msgs/Twist``, or ``TwistStamped`` with ``stamped: true``).  While
the pair is healthy the human's command passes unchanged, the moment it
arrives; when it is not (controller silent, not active, not engaged, on its
fallback too long, a robot's odometry stale, D outside the band by more than
a margin: :mod:`carry_follower.control.guard`), the guard sends a stop at the
leader's own limits instead, and keeps sending it at ``rate`` while the
human is silent.  It computes D from ``leader/odom`` and ``follower/odom``
itself and reads the controller's status record
(``follower_controller/status``) as its heartbeat.  ``/diagnostics`` shows
the mode, the reasons and their counts, the rejected inputs and the
latency the guard adds.  If the guard itself dies, the leader's own command
timeout stops the leader.
"""

from __future__ import annotations

import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Twist, TwistStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from ..control import status as st
from ..control.guard import (PASS, REASONS, SLOW, STOP, CarryGuard, GuardInputError,
                     parse_status)
from ..params import (ControllerParams, GuardParams, LeaderParams,
                      ParameterError)
from ..ros.cdr import Float64ArrayDecoder, odometry_state
from ..ros.convert import (Rejected, cmd_to_twist, ns_to_stamp,
                           stamp_to_ns, twist_to_cmd)
from ..ros.params import declare_group, declare_plain, declare_value
from ..ros.realtime import declare_realtime_priority
from ..ros.spin import run_node
from ..ros.throttle import LogThrottle

_LEVEL = {PASS: st.OK, SLOW: st.WARN, STOP: st.ERROR}


class CarryGuardNode(Node):

    def __init__(self, **kwargs):
        super().__init__("carry_guard", **kwargs)
        self.throttled = LogThrottle(self.get_logger())
        params = declare_group(self, GuardParams)
        leader = declare_group(self, LeaderParams)
        from rcl_interfaces.msg import ParameterDescriptor
        band = {}
        for name in ("d_min", "d_max"):
            band[name] = declare_value(
                self, f"controller.{name}", getattr(ControllerParams(), name),
                ParameterDescriptor(
                    description=f"the band's {name} until the controller's "
                                f"status says otherwise [m]", read_only=True))
        ts = declare_value(self, "controller.ts", ControllerParams().ts,
                           ParameterDescriptor(
                               description="control period T_s [s]: in "
                               "lockstep only the states of k T_s are read",
                               read_only=True))
        self.ts_ns = int(round(ts * 1e9))
        self.stamped = declare_plain(
            self, "stamped", False,
            "take and send geometry_msgs/TwistStamped instead of Twist")
        self.lockstep = declare_plain(
            self, "lockstep", False,
            "simulation in lockstep: time is the newest odometry stamp, no "
            "timer")
        self.frame_id = declare_plain(
            self, "frame_id", "odom", "fixed frame both odometries must use")
        declare_realtime_priority(self)
        self.input_timeout = declare_plain(
            self, "input_timeout", 0.5,
            "reject TwistStamped commands stamped older than this [s]",
            lo=0.0)
        rate = declare_plain(
            self, "rate", 50.0, "judge the pair at this rate, and while "
            "the leader is held send the stop when the human is silent "
            "[Hz]", lo=0.1)
        diag_period = declare_plain(
            self, "diagnostics_period", 0.5,
            "period of /diagnostics [s] (also sent on a mode change)",
            lo=0.01)
        try:
            self.guard = CarryGuard(params, leader, band["d_min"],
                                    band["d_max"])
        except ValueError as exc:
            raise ParameterError(f"controller.d_min, controller.d_max: "
                                 f"{exc}") from None
        self.diag_period_ns = int(diag_period * 1e9)
        self.received = {"leader": 0, "follower": 0, "status": 0, "cmd": 0}
        self.sent = 0
        self.status_stamp_ns: int | None = None
        self.state_stamp_ns = {"leader": None, "follower": None}
        self.mode = PASS
        self.last_output = None
        self._latency_ns: list[int] = []
        self._latency_max_ns = 0
        self._latency_sum_ns = 0
        self._latency_n = 0
        self._last_diag_ns: int | None = None
        self._last_mode_sent = None
        msg_type = TwistStamped if self.stamped else Twist
        self.cmd_pub = self.create_publisher(msg_type, "leader/cmd_vel", 100)
        self.diag_pub = self.create_publisher(DiagnosticArray,
                                              "/diagnostics", 10)
        for which in ("leader", "follower"):
            self.create_subscription(
                Odometry, f"{which}/odom",
                lambda data, w=which: self._on_odom(w, data), 100, raw=True)
        # the status as bytes (cdr.Float64ArrayDecoder): a record every
        # control step, whose message object cost more than its use
        self._status_dec = Float64ArrayDecoder()
        self.create_subscription(Float64MultiArray,
                                 "follower_controller/status",
                                 self._on_status, 100, raw=True)
        self.create_subscription(
            msg_type, "leader/cmd_vel_in",
            self._on_cmd_stamped if self.stamped else self._on_cmd, 100)
        if not self.lockstep:
            self.create_timer(1.0 / rate, self._on_timer)

    # -- time -------------------------------------------------------------------
    def now_ns(self) -> int:
        if self.lockstep:
            stamps = [s for s in self.state_stamp_ns.values() if s is not None]
            return max(stamps) if stamps else 0
        return self.get_clock().now().nanoseconds

    # -- inputs -----------------------------------------------------------------
    def _warn(self, what: str, exc) -> None:
        self.throttled.warning(f"{what}_rejected", f"{what} rejected: {exc}")

    def _on_odom(self, which: str, data: bytes) -> None:
        self.received[which] += 1
        if self.lockstep and self.ts_ns > 0:
            # In lockstep the guard judges at the control instants only (as
            # the core simulator does): the sub-step states in between are
            # not decoded.
            stamp = _peek_stamp(data)
            if stamp is not None and stamp % self.ts_ns != 0:
                return
        try:
            stamp, pose, twist = odometry_state(data, self.frame_id)
        except Rejected as exc:
            self.guard.reject(which, exc.reason)
            self._warn(f"{which}/odom", exc)
            return
        now = self.now_ns() if not self.lockstep else max(
            stamp, self.now_ns())
        if self.guard.on_state(which, now, stamp, float(pose[0]),
                               float(pose[1]), float(pose[2]),
                               float(twist[0]),
                               check_future=not self.lockstep):
            self.state_stamp_ns[which] = stamp
        else:
            self._warn(f"{which}/odom", "stamp")

    def _on_status(self, data: bytes) -> None:
        self.received["status"] += 1
        try:
            rec = parse_status(*self._status_dec.decode(data))
        except (GuardInputError, Rejected) as exc:
            self.guard.reject("status", exc.reason)
            self._warn("controller status", exc)
            return
        if self.guard.on_status(self.now_ns(), rec,
                                check_future=not self.lockstep):
            self.status_stamp_ns = rec.stamp_ns
        else:
            self._warn("controller status", "stamp")

    def _on_cmd(self, msg: Twist) -> None:
        self._command(msg, None)

    def _on_cmd_stamped(self, msg: TwistStamped) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        now = self.now_ns()
        if stamp and now - stamp > self.input_timeout * 1e9:
            self.received["cmd"] += 1
            self.guard.reject("cmd", "stale")
            self._warn("leader/cmd_vel_in", "stale stamp")
            return
        self._command(msg.twist, msg.header)

    def _command(self, twist: Twist, header) -> None:
        t_in = time.perf_counter_ns()
        self.received["cmd"] += 1
        try:
            v, w = twist_to_cmd(twist)
        except Rejected as exc:
            self.guard.reject("cmd", exc.reason)
            self._warn("leader/cmd_vel_in", exc)
            return
        now = self.now_ns()
        out = self.guard.command(now, v, w)
        self._send(out, now, header)
        dt = time.perf_counter_ns() - t_in
        self._latency_n += 1
        self._latency_sum_ns += dt
        self._latency_max_ns = max(self._latency_max_ns, dt)

    def _on_timer(self) -> None:
        now = self.now_ns()
        out = self.guard.idle(now)
        if out is not None:
            self._send(out, now, None)
        self._maybe_diagnostics(now)

    # -- output -----------------------------------------------------------------
    def _send(self, out, now_ns: int, header) -> None:
        if out.v == out.v and out.omega == out.omega:  # never NaN
            tw = cmd_to_twist(out.v, out.omega)
        else:
            tw = Twist()
        if self.stamped:
            msg = TwistStamped(twist=tw)
            if header is not None:
                msg.header = header
            else:
                msg.header.stamp = ns_to_stamp(now_ns)
            self.cmd_pub.publish(msg)
        else:
            self.cmd_pub.publish(tw)
        self.sent += 1
        self.last_output = out
        if out.mode != self.mode:
            if out.mode == STOP:
                self.throttled.warning(
                    "stopping", "stopping the leader: " + ", ".join(out.reasons))
            elif self.mode == STOP:
                self.get_logger().info("releasing the leader")
            self.mode = out.mode
        self._maybe_diagnostics(now_ns)

    def _maybe_diagnostics(self, now_ns: int) -> None:
        if (self._last_diag_ns is None or self.mode != self._last_mode_sent
                or now_ns - self._last_diag_ns >= self.diag_period_ns):
            self.publish_diagnostics(now_ns)

    def publish_diagnostics(self, now_ns: int) -> None:
        self._last_diag_ns = now_ns
        self._last_mode_sent = self.mode
        g = self.guard
        reasons = g.reasons(now_ns) if now_ns else ()
        out = self.last_output
        held = out.reasons if out is not None and out.mode == STOP else ()
        msg = {PASS: "passing the human's command",
               SLOW: "slowing the leader near the band's edge",
               STOP: "leader held: " + (", ".join(held or reasons)
                                        or "waiting for release")}[self.mode]
        s = DiagnosticStatus(level=bytes([_LEVEL[self.mode]]),
                             name=f"{self.get_name()}: carry guard",
                             message=msg,
                             hardware_id=self.get_fully_qualified_name())
        kv = {"mode": self.mode, "reasons": ",".join(reasons) or "-",
              "band": f"[{g.d_min}, {g.d_max}]",
              "decisions": str(g.decisions), "slowed": str(g.slowed),
              "sent": str(self.sent)}
        d = g.distance()
        if d is not None:
            kv["distance"] = f"{d:.4f}"
        for r in REASONS:
            kv[f"stopped_{r}"] = str(g.counts[r])
            kv[f"trips_{r}"] = str(g.trips[r])
        for k, v in sorted(g.rejected.items()):
            kv[f"rejected_{k}"] = str(v)
        kv["rejected_total"] = str(sum(g.rejected.values()))
        for k, v in self.received.items():
            kv[f"received_{k}"] = str(v)
        if self._latency_n:
            kv["latency_us_mean"] = \
                f"{self._latency_sum_ns / self._latency_n / 1e3:.1f}"
            kv["latency_us_max"] = f"{self._latency_max_ns / 1e3:.1f}"
        s.values = [KeyValue(key=k, value=v) for k, v in kv.items()]
        arr = DiagnosticArray(status=[s])
        arr.header.stamp = ns_to_stamp(now_ns)
        self.diag_pub.publish(arr)

    def destroy_node(self):
        """Leave the leader with a stop command."""
        try:
            if rclpy.ok(context=self.context):
                self.cmd_pub.publish(TwistStamped() if self.stamped
                                     else Twist())
        finally:
            return super().destroy_node()


def _peek_stamp(data: bytes) -> int | None:
    """The header stamp of CDR Odometry bytes [ns], or None."""
    import struct
    try:
        sec, nanosec = struct.unpack_from("<iI", data, 4)
    except struct.error:
        return None
    return sec * 1_000_000_000 + nanosec


def main(args=None) -> int:
    return run_node(CarryGuardNode, "carry_guard", args, executor="events")


if __name__ == "__main__":
    sys.exit(main())
