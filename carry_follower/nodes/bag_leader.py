"""A leader that replays recorded odometry ("drive once, tune many times").

In a lockstep run it takes the place of ``leader_sim``: on each ``/clock``
tick it publishes, unchanged (the recorded CDR bytes), every recorded
``leader/odom`` and ``leader/twist`` message stamped up to that time.  A
fresh plant and controller, possibly with other parameters, then follow
exactly the leader of the recorded run.

The leader's recorded command (``/leader/cmd_vel``, what it executed) is
replayed too, on the same topic, for a controller that takes it as intent:
the lockstep runner calls :meth:`BagLeader.publish_commands` at the point
of each tick where the recorded run delivered it (after the controller's
step when the carry guard sent it, ``/leader/cmd_vel_in`` in the bag;
before it otherwise).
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


COMMAND_TOPIC = "/leader/cmd_vel"


class LeaderRecords(list):
    """The records of :func:`recorded_leader`, with what the replay of
    the leader's command needs: ``commands`` (``(log_time_ns, cdr)`` of
    its Twist commands) and ``guarded`` (a carry guard sent them)."""

    commands: list
    guarded: bool


def recorded_leader(bag_path) -> LeaderRecords:
    """``(stamp_ns, topic, cdr)`` of the leader's odometry and twist, in
    stamp order; each twist takes the stamp of the odometry before it."""
    reader = BagReader(bag_path)
    topics = reader.topics()
    if "/leader/odom" not in topics:
        raise ValueError(f"{bag_path}: no /leader/odom recorded "
                         f"(topics: {sorted(topics)})")
    out, last = LeaderRecords(), None
    for topic, type_name, _, cdr in reader.messages(LEADER_TOPICS):
        if topic == "/leader/odom":
            last = stamp_to_ns(deserialize(type_name, cdr).header.stamp)
            out.append((last, topic, cdr))
        elif last is not None:
            out.append((last, topic, cdr))
    out.sort(key=lambda r: r[0])
    out.commands = []
    if topics.get(COMMAND_TOPIC) == "geometry_msgs/msg/Twist":
        out.commands = [(t, cdr) for _, _, t, cdr
                        in reader.messages([COMMAND_TOPIC])]
    out.guarded = "/leader/cmd_vel_in" in topics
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
        self.commands = list(getattr(records, "commands", ()))
        self.command_index = 0
        self.cmd_pub = self.create_publisher(Twist, "leader/cmd_vel", 100)

    def publish_commands(self, t_ns: int) -> int:
        """Publish the recorded commands logged up to ``t_ns``; returns how
        many."""
        n = 0
        while self.command_index < len(self.commands) and \
                self.commands[self.command_index][0] <= t_ns:
            self.cmd_pub.publish(self.commands[self.command_index][1])
            self.command_index += 1
            n += 1
        return n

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
