"""A leader that replays recorded odometry ("drive once, tune many times").

In a lockstep run it takes the place of ``leader_sim``: on each ``/clock``
tick it publishes, unchanged (the recorded CDR bytes), every recorded
``leader/odom`` and ``leader/twist`` message stamped up to that time.  A
fresh plant and controller, possibly with other parameters, then follow
exactly the leader of the recorded run.
"""

from __future__ import annotations

from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from ..io.bag import BagReader, deserialize
from ..ros.convert import stamp_to_ns
from ..ros.simbase import CLOCK_QOS

LEADER_TOPICS = ("/leader/odom", "/leader/twist")


def recorded_leader(bag_path) -> list[tuple[int, str, bytes]]:
    """``(stamp_ns, topic, cdr)`` of the leader's odometry and twist, in
    stamp order; each twist takes the stamp of the odometry before it."""
    reader = BagReader(bag_path)
    topics = reader.topics()
    if "/leader/odom" not in topics:
        raise ValueError(f"{bag_path}: no /leader/odom recorded "
                         f"(topics: {sorted(topics)})")
    out, last = [], None
    for topic, type_name, _, cdr in reader.messages(LEADER_TOPICS):
        if topic == "/leader/odom":
            last = stamp_to_ns(deserialize(type_name, cdr).header.stamp)
            out.append((last, topic, cdr))
        elif last is not None:
            out.append((last, topic, cdr))
    out.sort(key=lambda r: r[0])
    return out


class BagLeader(Node):
    """Publishes the recorded leader in step with ``/clock``."""

    def __init__(self, records, **kwargs):
        super().__init__("leader_sim", **kwargs)
        self.records = records
        self.index = 0
        self.last_ns: int | None = None
        self.cmd_count = 0  # no commands: the recording is the leader
        self.pubs = {
            "/leader/odom": self.create_publisher(Odometry, "leader/odom",
                                                  100),
            "/leader/twist": self.create_publisher(Twist, "leader/twist",
                                                   100),
        }
        self.create_subscription(Clock, "/clock", self._on_clock, CLOCK_QOS)

    @property
    def end_ns(self) -> int:
        return self.records[-1][0] if self.records else 0

    def _on_clock(self, msg: Clock) -> None:
        t = stamp_to_ns(msg.clock)
        while self.index < len(self.records) and \
                self.records[self.index][0] <= t:
            _, topic, cdr = self.records[self.index]
            self.pubs[topic].publish(cdr)
            self.index += 1
        self.last_ns = t
