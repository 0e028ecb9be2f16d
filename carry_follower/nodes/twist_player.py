"""``twist_player``: publishes a leader drive on ``leader/cmd_vel``.

The drive is a scenario of ``config/scenarios.yaml`` (``scenario``) or a
CSV file with header ``t,v,omega`` (``csv``).  It stands in for a human with
a joystick: ``teleop_twist_keyboard`` or any other Twist source can take its
place.  Free-running it publishes at ``rate`` on the node clock; the drive
starts at the first tick at which it is ``enabled`` and ``leader/cmd_vel``
has a subscriber; in a lockstep run the orchestrator calls
:meth:`TwistPlayer.publish_at` once per control instant.
"""

from __future__ import annotations

import sys

import rclpy
from geometry_msgs.msg import Twist, TwistStamped
from rclpy.node import Node

from ..params import ParameterError
from ..ros.convert import cmd_to_twist, ns_to_stamp
from ..ros.spin import run_node
from ..ros.params import declare_plain
from ..simulation.scenarios import TwistProfile, csv_scenario, load_scenario


class TwistPlayer(Node):

    def __init__(self, profile: TwistProfile | None = None, **kwargs):
        super().__init__("twist_player", **kwargs)
        name = declare_plain(self, "scenario", "straight",
                             "scenario of config/scenarios.yaml to play")
        csv = declare_plain(self, "csv", "",
                            "CSV file t,v,omega to play instead")
        self.stamped = declare_plain(self, "stamped", False,
                                     "publish TwistStamped instead of Twist")
        rate = declare_plain(self, "rate", 20.0,
                             "publish rate when free-running [Hz]", lo=0.1)
        self.lockstep = declare_plain(
            self, "lockstep", False, "publish only when the orchestrator "
            "calls publish_at (deterministic simulation)")
        self.enabled = declare_plain(
            self, "enabled", True, "play the drive; when set false->true "
            "at run time, the drive starts then", read_only=False)
        self.add_on_set_parameters_callback(self._on_set)
        if profile is None:
            try:
                profile = (csv_scenario(csv) if csv
                           else load_scenario(name)).profile
            except (ValueError, OSError) as exc:
                raise ParameterError(f"scenario/csv: {exc}") from None
        self.profile = profile
        self.t0_ns: int | None = None
        self.published = 0
        self.pub = self.create_publisher(
            TwistStamped if self.stamped else Twist, "leader/cmd_vel", 100)
        if not self.lockstep:
            self.create_timer(1.0 / rate, self._on_timer)

    @property
    def finished(self) -> bool:
        if self.t0_ns is None:
            return False
        elapsed = (self.get_clock().now().nanoseconds - self.t0_ns) * 1e-9
        return elapsed >= self.profile.end

    def publish_at(self, t_s: float, stamp_ns: int | None = None) -> None:
        v, w = self.profile.at(t_s)
        tw = cmd_to_twist(v, w)
        if self.stamped:
            msg = TwistStamped(twist=tw)
            msg.header.stamp = ns_to_stamp(
                stamp_ns if stamp_ns is not None
                else self.get_clock().now().nanoseconds)
            self.pub.publish(msg)
        else:
            self.pub.publish(tw)
        self.published += 1

    def destroy_node(self):
        """Leave the leader with a stop command."""
        try:
            if rclpy.ok(context=self.context):
                self.pub.publish(TwistStamped() if self.stamped else Twist())
        finally:
            return super().destroy_node()

    def _on_set(self, params):
        from rcl_interfaces.msg import SetParametersResult
        for p in params:
            if p.name == "enabled":
                if not isinstance(p.value, bool):
                    return SetParametersResult(
                        successful=False, reason="enabled: must be a bool")
                self.enabled = p.value
        return SetParametersResult(successful=True)

    def _on_timer(self) -> None:
        if not self.enabled:
            return
        now = self.get_clock().now().nanoseconds
        if self.t0_ns is None:
            if self.pub.get_subscription_count() == 0:
                return  # nobody listens yet: the drive would be lost
            self.t0_ns = now
        self.publish_at((now - self.t0_ns) * 1e-9, now)


def main(args=None) -> int:
    return run_node(TwistPlayer, "twist_player", args, executor="events")


if __name__ == "__main__":
    sys.exit(main())
