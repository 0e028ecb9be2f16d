"""``leader_sim``: the simulated leader robot.

Takes ``leader/cmd_vel`` (``geometry_msgs/Twist``, or ``TwistStamped`` when
``stamped`` is true), applies the velocity and acceleration limits of the
``leader.*`` parameters and a command timeout (brakes to zero, within the
limits, when commands stop, like diff_drive_controller's
``cmd_vel_timeout``), integrates its pose, and publishes ``leader/odom``
(``nav_msgs/Odometry``) and the Twist it is executing on ``leader/twist``.
"""

from __future__ import annotations

import sys

from geometry_msgs.msg import Twist, TwistStamped
from nav_msgs.msg import Odometry

from ..control.leader import LeaderModel
from ..params import LeaderParams
from ..ros.cdr import OdometryEncoder, twist_bytes
from ..ros.convert import Rejected, stamp_to_ns, twist_to_cmd
from ..ros.spin import run_node
from ..ros.params import declare_group, declare_plain
from ..ros.simbase import CommandHold, SimNodeBase
from ..simulation.scenarios import PAPER_LEADER_START


class LeaderCommandInput:
    """The leader's velocity command, for a simulator node that moves the
    leader: ``leader/cmd_vel`` as Twist, or TwistStamped with ``stamped``
    (a stamp older than ``cmd_timeout`` rejected as stale), validated,
    counted, and held for ``cmd_timeout``, zero after (as
    diff_drive_controller's ``cmd_vel_timeout``), in a
    :class:`~carry_follower.ros.simbase.CommandHold`."""

    def _subscribe_command(self, rejected: dict[str, int]) -> None:
        """Subscribe (after ``stamped`` and ``cmd_timeout`` are declared);
        rejected commands are counted by reason in ``rejected``."""
        self.cmd_hold = CommandHold(self.cmd_timeout, 0)
        self.cmd_count = 0
        self._cmd_rejected = rejected
        if self.stamped:
            self.create_subscription(TwistStamped, "leader/cmd_vel",
                                     self._on_cmd_stamped, 100)
        else:
            self.create_subscription(Twist, "leader/cmd_vel", self._on_cmd,
                                     100)

    def _accept(self, twist: Twist) -> int | None:
        """Take the command; the time it applies from (None: rejected)."""
        try:
            cmd = twist_to_cmd(twist)
        except Rejected as exc:
            counts = self._cmd_rejected
            counts[exc.reason] = counts.get(exc.reason, 0) + 1
            self.throttled.warning("cmd_rejected", f"cmd_vel rejected: {exc}")
            return None
        self.cmd_count += 1
        # free-running, from its arrival on the clock (the sub-step it came
        # in is split there, :meth:`command_spans`); in lockstep from the
        # state's time
        return self.cmd_hold.record(cmd, self.now_ns, self.arrival_clock_ns())

    def _on_cmd(self, msg: Twist) -> None:
        self._accept(msg)

    def _on_cmd_stamped(self, msg: TwistStamped) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        if stamp and self.now_ns - stamp > self.cmd_timeout * 1e9:
            counts = self._cmd_rejected
            counts["stale"] = counts.get("stale", 0) + 1
            self.throttled.warning("cmd_stale", "cmd_vel rejected: stale stamp")
            return
        self._accept(msg.twist)

    def active_cmd(self, at_ns: int) -> tuple[float, float]:
        cmd = self.cmd_hold.applied(at_ns)
        return (0.0, 0.0) if cmd is None else cmd

    def command_spans(self, start_ns: int, duration_s: float) -> list:
        """The sub-step from ``start_ns`` as ``(from_ns, seconds, command)``
        parts: split where a newer command applies from, so a command
        executes from its arrival, not from the start of the sub-step it
        came in (free-running; in lockstep a command arrives at the
        sub-step's start, one part)."""
        end_ns = start_ns + int(round(duration_s * 1e9))
        cuts = self.cmd_hold.changes(start_ns, end_ns)
        if not cuts:
            return [(start_ns, duration_s, self.active_cmd(start_ns))]
        edges = [start_ns, *cuts, end_ns]
        return [(a, (b - a) * 1e-9, self.active_cmd(a))
                for a, b in zip(edges[:-1], edges[1:])]


class LeaderSim(LeaderCommandInput, SimNodeBase):

    def __init__(self, **kwargs):
        super().__init__("leader_sim", **kwargs)
        self.params = declare_group(self, LeaderParams)
        self.stamped = declare_plain(
            self, "stamped", False,
            "take geometry_msgs/TwistStamped instead of Twist on cmd_vel")
        self.cmd_timeout = declare_plain(
            self, "cmd_timeout", 0.5,
            "brake to zero when no command arrived for this long [s]",
            lo=0.0)
        start = self.declare_body("leader/base_link", PAPER_LEADER_START)
        self._odom_enc = OdometryEncoder(self.frame_id, self.child_frame_id)
        self.model = LeaderModel.at(self.params, start)
        self.rejected: dict[str, int] = {}
        self.odom_pub = self.create_publisher(Odometry, "leader/odom", 100)
        self.twist_pub = self.create_publisher(Twist, "leader/twist", 100)
        self._subscribe_command(self.rejected)

    def integrate(self, start_ns: int, duration_s: float) -> None:
        for _, seconds, cmd in self.command_spans(start_ns, duration_s):
            self.model.advance(cmd, seconds, 1)

    def publish_state(self, stamp_ns: int) -> None:
        # Serialized here (carry_follower.ros.cdr): building the message
        # objects cost more than the physics at the sub-step rate.
        self.odom_pub.publish(self._odom_enc.encode(
            stamp_ns, self.model.pose, self.model.twist))
        self.twist_pub.publish(twist_bytes(*self.model.twist))


def main(args=None) -> int:
    return run_node(LeaderSim, "leader_sim", args, executor="events")


if __name__ == "__main__":
    sys.exit(main())
