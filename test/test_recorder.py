"""The recorder node, in-process and as a separate process.

Bags are checked with the independent ``rosbags`` reader: every published
message must be there with its topic, type and content.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ros_helpers import ros, ros_domain  # noqa: F401  (fixtures)

import rclpy  # noqa: E402  (after ros_helpers, which imports it quietly)
from rclpy.duration import Duration  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402

from carry_follower.io.bag import BagReader, deserialize  # noqa: E402
from carry_follower.nodes.recorder import Recorder, RecorderSettings  # noqa: E402
from carry_follower.params import ParameterError  # noqa: E402

pytestmark = pytest.mark.ros

N = 25


def odometry(i: int):
    from nav_msgs.msg import Odometry

    msg = Odometry()
    msg.header.stamp.sec = 1000 + i
    msg.header.frame_id = "odom"
    msg.child_frame_id = "follower/base_link"
    msg.pose.pose.position.x = 0.1 * i
    msg.pose.pose.position.y = -0.05 * i
    msg.pose.pose.orientation.w = 1.0
    msg.twist.twist.linear.x = 0.3 + i
    msg.pose.covariance[0] = float(i)
    return msg


def twist(i: int):
    from geometry_msgs.msg import Twist

    msg = Twist()
    msg.linear.x = 0.02 * i
    msg.angular.z = -0.01 * i
    return msg


def diagnostics(i: int):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    msg = DiagnosticArray()
    msg.header.stamp.sec = i
    msg.status = [DiagnosticStatus(level=DiagnosticStatus.OK, name="follower_controller",
                                   message=f"step {i}", hardware_id="sim",
                                   values=[KeyValue(key="k", value=str(i))])]
    return msg


THREE_TOPICS = {
    "/follower/odom": ("nav_msgs/msg/Odometry", odometry),
    "/leader/cmd_vel": ("geometry_msgs/msg/Twist", twist),
    "/diagnostics": ("diagnostic_msgs/msg/DiagnosticArray", diagnostics),
}


def rosbags_messages(path: Path):
    """{topic: (type, [decoded messages in log-time order], [log times])} via rosbags."""
    from rosbags.highlevel import AnyReader

    out: dict[str, tuple[str, list, list]] = {}
    with AnyReader([path]) as reader:
        for conn in reader.connections:
            out.setdefault(conn.topic, (conn.msgtype, [], []))
        for conn, timestamp, raw in reader.messages():
            out[conn.topic][1].append(reader.deserialize(raw, conn.msgtype))
            out[conn.topic][2].append(timestamp)
    return out


def check_three_topics(path: Path) -> None:
    got = rosbags_messages(path)
    for topic, (type_name, make) in THREE_TOPICS.items():
        msgtype, decoded, _ = got[topic]
        assert msgtype == type_name
        assert len(decoded) == N, f"{topic}: {len(decoded)} of {N} messages"
        for i, msg in enumerate(decoded):
            want = make(i)
            if topic == "/follower/odom":
                assert msg.header.stamp.sec == want.header.stamp.sec
                assert msg.child_frame_id == want.child_frame_id
                assert msg.pose.pose.position.x == want.pose.pose.position.x
                assert msg.pose.pose.position.y == want.pose.pose.position.y
                assert msg.twist.twist.linear.x == want.twist.twist.linear.x
                assert msg.pose.covariance[0] == want.pose.covariance[0]
            elif topic == "/leader/cmd_vel":
                assert (msg.linear.x, msg.angular.z) == (want.linear.x, want.angular.z)
            else:
                (status,) = msg.status
                assert status.message == want.status[0].message
                assert status.values[0].value == want.status[0].values[0].value
    # Our reader agrees, decoding with rclpy.
    reader = BagReader(path)
    assert reader.complete
    for topic, (type_name, make) in THREE_TOPICS.items():
        msgs = [deserialize(t, c) for _, t, _, c in reader.messages([topic])]
        assert msgs == [make(i) for i in range(N)]


def publish_three_topics(ros, pubs, *, acked: bool = True,
                         burst: bool = False) -> None:
    for i in range(N):
        for topic, (_, make) in THREE_TOPICS.items():
            pubs[topic].publish(make(i))
        if not burst:
            ros.spin_for(0.002)
    if acked:
        for pub in pubs.values():
            assert pub.wait_for_all_acked(Duration(seconds=5.0))


# --------------------------------------------------------------------------
# In-process
# --------------------------------------------------------------------------

@pytest.mark.parametrize("take_period", [0.02, 0.0], ids=["batched", "per-message"])
def test_records_three_named_topics_subscribed_before_publishers(ros, tmp_path,
                                                                 take_period):
    out = tmp_path / "named"
    recorder = ros.add(Recorder(context=ros.context, parameter_overrides=[
        Parameter("output", value=str(out)),
        Parameter("topics", value=list(THREE_TOPICS)),
        Parameter("types", value=[t for t, _ in THREE_TOPICS.values()]),
        Parameter("take_period", value=take_period),
    ]))
    # Subscribed at construction, before any publisher exists.
    assert set(recorder.recorded_topics) == set(THREE_TOPICS)
    # Batched: the executor does not wait on the subscriptions (the
    # recorder's timer takes their messages), nor has any QoS event handler
    # of theirs to wait on; one callback per message: both, as rclpy makes them.
    subs = [s for s in recorder.subscriptions if s.topic_name in THREE_TOPICS]
    assert len(subs) == len(THREE_TOPICS)
    assert all(ros.executor.can_execute(s) == (take_period == 0) for s in subs)
    assert all(bool(s.event_handlers) == (take_period == 0) for s in subs)

    talker = ros.add(Node("talker", context=ros.context))
    pubs = {topic: talker.create_publisher(get_type(type_name), topic, 10)
            for topic, (type_name, _) in THREE_TOPICS.items()}
    assert ros.spin_until(lambda: all(p.get_subscription_count() == 1 for p in pubs.values()))
    publish_three_topics(ros, pubs)
    assert ros.spin_until(lambda: all(recorder.message_counts[t] == N for t in THREE_TOPICS))
    ros.remove(recorder)   # destroy_node closes the bag

    check_three_topics(out)
    # Only the named topics were recorded, each with the publisher's offer.
    reader = BagReader(out)
    assert set(reader.topics()) == set(THREE_TOPICS)
    import yaml
    offered = yaml.safe_load(reader.qos_profiles("/leader/cmd_vel"))
    assert [p["reliability"] for p in offered] == ["reliable"]
    times = [t for _, _, t, _ in reader.messages()]
    assert times == sorted(times) and times[0] > 0


def test_drain_takes_what_the_readers_hold_before_the_bag_closes(ros, tmp_path):
    """What arrived and was acknowledged but not yet taken (the recorder
    was not spun) goes into the bag by drain(), which the node's spin runs
    after a stop signal; a cut drain takes nothing."""
    from rclpy.executors import SingleThreadedExecutor
    out = tmp_path / "drained"
    recorder = Recorder(context=ros.context, parameter_overrides=[
        Parameter("output", value=str(out)),
        Parameter("topics", value=list(THREE_TOPICS)),
        Parameter("types", value=[t for t, _ in THREE_TOPICS.values()]),
    ])
    ex = SingleThreadedExecutor(context=ros.context)
    ex.add_node(recorder)
    try:
        talker = ros.add(Node("talker", context=ros.context))
        pubs = {topic: talker.create_publisher(get_type(type_name), topic, N)
                for topic, (type_name, _) in THREE_TOPICS.items()}
        assert ros.spin_until(lambda: all(p.get_subscription_count() == 1
                                          for p in pubs.values()))
        publish_three_topics(ros, pubs, burst=True)   # acked, none taken
        assert sum(recorder.message_counts.values()) == 0
        assert recorder.drain(lambda: ex.spin_once(timeout_sec=0.05),
                              cut=lambda: True) == 0
        t0 = time.monotonic()
        taken = recorder.drain(lambda: ex.spin_once(timeout_sec=0.05))
        assert taken == N * len(THREE_TOPICS)
        assert time.monotonic() - t0 < 3.0
    finally:
        ex.remove_node(recorder)
        ex.shutdown()
        recorder.destroy_node()
    check_three_topics(out)


def test_spin_drains_a_node_after_the_stop_signal(ros):
    """run_node's spin calls a node's drain() once a signal stopped it,
    with a cut that a second signal trips."""
    import threading
    from carry_follower.ros import spin

    class Draining(Node):
        calls: list = []

        def drain(self, spin_once, cut):
            spin_once()
            self.calls.append(cut())
            os.kill(os.getpid(), signal.SIGINT)   # the second signal
            self.calls.append(cut())

    node = Draining("draining", context=ros.context)
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    timer = threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT))
    try:
        timer.start()
        spin._spin(node, "single")
    finally:
        timer.cancel()
        for sig, handler in saved.items():
            signal.signal(sig, handler)
        node.destroy_node()
    assert Draining.calls == [False, True]


SIGNAL_WHILE_BUILT = r"""
import os, signal, sys
from rclpy.node import Node
from carry_follower.ros.spin import run_node

class Slow(Node):
    def __init__(self):
        super().__init__("built_while_signalled")
        os.kill(os.getpid(), signal.SIGINT)    # lands inside the constructor
        print("built", flush=True)

    def drain(self, spin_once, cut):
        print("drained", flush=True)

    def destroy_node(self):
        print("destroyed", flush=True)
        super().destroy_node()

sys.exit(run_node(Slow, "slow"))
"""


def test_a_signal_while_the_node_is_built_stops_it_once_built(ros_domain):  # noqa: F811
    """SIGINT inside the node's constructor: the node is built, drained and
    destroyed (the recorder closes its bag with what its readers hold),
    and the process exits 0; before, the signal raised inside the
    constructor and the node was never destroyed."""
    res = subprocess.run([sys.executable, "-c", SIGNAL_WHILE_BUILT],
                         capture_output=True, text=True, timeout=60,
                         env=dict(os.environ))
    assert res.returncode == 0, res.stdout + res.stderr
    assert res.stdout.split() == ["built", "drained", "destroyed"], res.stdout + res.stderr


def get_type(type_name: str):
    from carry_follower.io.bag import get_message_class

    return get_message_class(type_name)


def test_discovers_topics_and_matches_publisher_qos(ros, tmp_path):
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    talker = ros.add(Node("talker", context=ros.context))
    clock_pub = talker.create_publisher(
        Clock, "/clock", QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
    latched_pub = talker.create_publisher(
        String, "/scenario/name", QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    joints_pub = talker.create_publisher(JointState, "/follower/joint_states", 10)
    hidden_pub = talker.create_publisher(String, "/_internal/debug", 10)
    latched_pub.publish(String(data="straight_line"))   # before the recorder exists

    out = tmp_path / "all.mcap"
    recorder = ros.add(Recorder(context=ros.context, parameter_overrides=[
        Parameter("output", value=str(out)),
        Parameter("discovery_period", value=0.1),
    ]))
    wanted = {"/clock", "/scenario/name", "/follower/joint_states"}
    assert ros.spin_until(lambda: wanted <= set(recorder.recorded_topics))
    assert ros.spin_until(lambda: all(p.get_subscription_count() == 1
                                      for p in (clock_pub, latched_pub, joints_pub)))
    for i in range(N):
        clock_pub.publish(Clock(clock=rclpy.time.Time(seconds=i).to_msg()))
        # Empty effort: the case whose in-process serialization rosbags rejects.
        joints_pub.publish(JointState(name=["left_wheel_joint", "right_wheel_joint"],
                                      position=[0.1 * i, 0.2 * i], velocity=[1.0, 2.0]))
        hidden_pub.publish(String(data="not recorded"))
        ros.spin_for(0.002)
    counts = lambda: recorder.message_counts  # noqa: E731
    assert ros.spin_until(lambda: counts().get("/follower/joint_states") == N
                          and counts().get("/clock") == N
                          and counts().get("/scenario/name") == 1)
    assert "/_internal/debug" not in recorder.recorded_topics
    ros.remove(recorder)

    got = rosbags_messages(out)
    assert got["/scenario/name"][0] == "std_msgs/msg/String"
    assert [m.data for m in got["/scenario/name"][1]] == ["straight_line"]
    assert [m.clock.sec for m in got["/clock"][1]] == list(range(N))
    joints = got["/follower/joint_states"][1]
    assert [list(m.position) for m in joints] == [[0.1 * i, 0.2 * i] for i in range(N)]
    assert all(list(m.effort) == [] for m in joints)
    assert "/_internal/debug" not in got

    import yaml
    reader = BagReader(out)
    (clock_qos,) = yaml.safe_load(reader.qos_profiles("/clock"))
    assert clock_qos["reliability"] == "best_effort"
    (latched_qos,) = yaml.safe_load(reader.qos_profiles("/scenario/name"))
    assert latched_qos["durability"] == "transient_local"


def test_late_best_effort_publisher_is_matched(ros, tmp_path):
    """A topic named with its type is subscribed reliable before anyone
    publishes; when a best-effort publisher shows up the recorder switches."""
    from std_msgs.msg import Float64MultiArray

    out = tmp_path / "late"
    topic = "/follower/wheel_torque_controller/commands"
    recorder = ros.add(Recorder(context=ros.context, parameter_overrides=[
        Parameter("output", value=str(out)),
        Parameter("topics", value=[topic]),
        Parameter("types", value=["std_msgs/msg/Float64MultiArray"]),
        Parameter("discovery_period", value=0.1),
    ]))
    talker = ros.add(Node("talker", context=ros.context))
    pub = talker.create_publisher(Float64MultiArray, topic,
                                  QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
    assert ros.spin_until(lambda: pub.get_subscription_count() == 1)
    for i in range(N):
        pub.publish(Float64MultiArray(data=[float(i), -float(i)]))
        ros.spin_for(0.005)
    assert ros.spin_until(lambda: recorder.message_counts[topic] == N)
    ros.remove(recorder)
    got = rosbags_messages(out)
    assert [list(m.data) for m in got[topic][1]] == [[float(i), -float(i)] for i in range(N)]


def test_log_time_is_the_reception_time_not_the_take_time(ros, tmp_path):
    """On the wall clock the log time is when the message reached the
    process, whenever it was taken: messages held 0.3 s before the recorder
    is spun again keep log times within a few ms of their publish times."""
    from geometry_msgs.msg import Twist

    out = tmp_path / "received.mcap"
    recorder = ros.add(Recorder(context=ros.context, parameter_overrides=[
        Parameter("output", value=str(out)),
        Parameter("topics", value=["/leader/cmd_vel"]),
        Parameter("types", value=["geometry_msgs/msg/Twist"]),
    ]))
    talker = ros.add(Node("talker", context=ros.context))
    pub = talker.create_publisher(Twist, "/leader/cmd_vel", 10)
    assert ros.spin_until(lambda: pub.get_subscription_count() == 1)
    sent = []
    for i in range(5):
        sent.append(time.time_ns())
        pub.publish(twist(i))
    assert pub.wait_for_all_acked(Duration(seconds=5.0))
    time.sleep(0.3)              # nothing spins: the messages wait to be taken
    taken_after = time.time_ns()
    assert ros.spin_until(lambda: recorder.message_counts["/leader/cmd_vel"] == 5)
    ros.remove(recorder)
    reader = BagReader(out)
    logs = [t for _, _, t, _ in reader.messages(["/leader/cmd_vel"])]
    assert len(logs) == 5
    for sent_ns, log_ns in zip(sent, logs):
        assert sent_ns <= log_ns < taken_after - 200_000_000


def test_a_best_effort_publisher_on_a_reliable_topic_is_reported(ros, tmp_path):
    """A topic subscribed reliable (its first publisher offered reliable)
    cannot match a later best-effort publisher; the batched subscriptions
    have no QoS event handler, so the discovery reports it, once."""
    from std_msgs.msg import String

    recorder = ros.add(Recorder(context=ros.context, parameter_overrides=[
        Parameter("output", value=str(tmp_path / "mixed")),
        Parameter("topics", value=["/scenario/name"]),
        Parameter("discovery_period", value=0.1),
    ]))
    talker = ros.add(Node("talker", context=ros.context))
    reliable = talker.create_publisher(String, "/scenario/name", 10)
    assert ros.spin_until(lambda: reliable.get_subscription_count() == 1)
    ros.spin_for(0.3)
    assert recorder.unmatched_topics == set()
    talker.create_publisher(
        String, "/scenario/name",
        QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
    assert ros.spin_until(lambda: recorder.unmatched_topics == {"/scenario/name"})
    ros.remove(recorder)


def test_log_time_is_sim_time_under_use_sim_time(ros, tmp_path):
    from geometry_msgs.msg import Twist
    from rosgraph_msgs.msg import Clock

    out = tmp_path / "sim.mcap"
    recorder = ros.add(Recorder(context=ros.context, parameter_overrides=[
        Parameter("use_sim_time", value=True),
        Parameter("output", value=str(out)),
        Parameter("topics", value=["/clock", "/leader/cmd_vel"]),
        Parameter("types", value=["rosgraph_msgs/msg/Clock", "geometry_msgs/msg/Twist"]),
    ]))
    talker = ros.add(Node("talker", context=ros.context))
    clock_pub = talker.create_publisher(
        Clock, "/clock", QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
    cmd_pub = talker.create_publisher(Twist, "/leader/cmd_vel", 10)
    sim_ns = 123_456_789_000
    stamp = rclpy.time.Time(nanoseconds=sim_ns).to_msg()
    assert ros.spin_until(lambda: clock_pub.get_subscription_count() >= 2
                          and cmd_pub.get_subscription_count() == 1)

    def clock_reached() -> bool:
        clock_pub.publish(Clock(clock=stamp))
        return recorder.get_clock().now().nanoseconds == sim_ns

    assert ros.spin_until(clock_reached)
    for i in range(5):
        cmd_pub.publish(twist(i))
    assert ros.spin_until(lambda: recorder.message_counts["/leader/cmd_vel"] == 5)
    ros.remove(recorder)
    times = rosbags_messages(out)["/leader/cmd_vel"][2]
    assert times == [sim_ns] * 5


def test_taken_by_owner_records_what_its_readers_hold_at_its_clock(ros,
                                                                  tmp_path):
    """``taken_by_owner``: the node is spun by nobody; each
    ``take_pending`` takes what every subscription holds, logged at the
    node's clock (sim time here), and closing takes the rest."""
    from geometry_msgs.msg import Twist
    from rosgraph_msgs.msg import Clock
    from rclpy.clock import ClockType
    from rclpy.time import Time

    out = tmp_path / "owned.mcap"
    recorder = Recorder(context=ros.context, taken_by_owner=True,
                        parameter_overrides=[
        Parameter("use_sim_time", value=True),
        Parameter("output", value=str(out)),
        Parameter("topics", value=["/clock", "/leader/cmd_vel"]),
        Parameter("types", value=["rosgraph_msgs/msg/Clock",
                                  "geometry_msgs/msg/Twist"])])
    try:
        assert recorder.taken_by_owner
        talker = ros.add(Node("talker", context=ros.context))
        clock_pub = talker.create_publisher(Clock, "/clock", 10)
        cmd_pub = talker.create_publisher(Twist, "/leader/cmd_vel", 10)
        assert ros.spin_until(lambda: cmd_pub.get_subscription_count() == 1
                              and clock_pub.get_subscription_count() >= 1)
        assert recorder.take_pending() == 0
        clock = recorder.get_clock()
        assert clock.clock_type == ClockType.ROS_TIME
        for k, sim_ns in enumerate((5_000_000_000, 5_010_000_000)):
            clock.set_ros_time_override(Time(nanoseconds=sim_ns))
            clock_pub.publish(Clock(clock=Time(nanoseconds=sim_ns).to_msg()))
            for i in range(3):
                cmd_pub.publish(twist(3 * k + i))
            deadline = time.monotonic() + 5.0
            taken = 0
            while taken < 4 and time.monotonic() < deadline:
                taken += recorder.take_pending()
            assert taken == 4
        cmd_pub.publish(twist(6))     # taken when the bag closes
        time.sleep(0.2)
    finally:
        recorder.destroy_node()
    got = rosbags_messages(out)
    assert got["/leader/cmd_vel"][2] == [5_000_000_000] * 3 \
        + [5_010_000_000] * 4
    assert [m.linear.x for m in got["/leader/cmd_vel"][1]] == \
        [twist(i).linear.x for i in range(7)]
    assert got["/clock"][2] == [5_000_000_000, 5_010_000_000]


def test_bad_parameters_fail_at_start_up(ros, tmp_path):
    with pytest.raises(ParameterError, match="types"):
        Recorder(context=ros.context, parameter_overrides=[
            Parameter("output", value=str(tmp_path / "x")),
            Parameter("topics", value=["/a", "/b"]),
            Parameter("types", value=["std_msgs/msg/String"]),
        ])
    with pytest.raises(ParameterError, match="types"):
        Recorder(context=ros.context, parameter_overrides=[
            Parameter("output", value=str(tmp_path / "y")),
            Parameter("topics", value=["/a"]),
            Parameter("types", value=["String"]),
        ])
    with pytest.raises(ParameterError, match="take_period"):
        Recorder(context=ros.context, message_info=False, parameter_overrides=[
            Parameter("output", value=str(tmp_path / "w")),
        ])
    with pytest.raises(ParameterError, match="take_period"):
        RecorderSettings(output=str(tmp_path / "v"), take_period=-0.01)
    with pytest.raises(ParameterError, match="array of strings"):
        Recorder(context=ros.context, parameter_overrides=[
            Parameter("output", value=str(tmp_path / "z")),
            Parameter("topics", value=[1, 2]),
        ])
    assert not (tmp_path / "x").exists()


# --------------------------------------------------------------------------
# As a separate process
# --------------------------------------------------------------------------

@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_recorder_process_stopped_by_signal_leaves_a_finished_bag(ros, tmp_path, sig):
    out = tmp_path / "proc"
    topics = list(THREE_TOPICS)
    types = [t for t, _ in THREE_TOPICS.values()]
    cmd = [sys.executable, "-m", "carry_follower.nodes.recorder", "--ros-args",
           "-p", f"output:={out}",
           "-p", f"topics:=[{','.join(topics)}]",
           "-p", f"types:=[{','.join(types)}]"]
    log = open(tmp_path / "recorder.log", "w+")
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ))
    try:
        talker = ros.add(Node("talker", context=ros.context))
        # Keep-last N: a reliable writer with a shorter history may drop a
        # sample the (slower, separate) recorder has not yet acknowledged.
        pubs = {topic: talker.create_publisher(get_type(type_name), topic, N)
                for topic, (type_name, _) in THREE_TOPICS.items()}
        matched = ros.spin_until(
            lambda: all(p.get_subscription_count() == 1 for p in pubs.values()),
            timeout_s=30.0)
        if not matched:
            log.seek(0)
            counts = {t: p.get_subscription_count() for t, p in pubs.items()}
            pytest.fail(f"recorder process never subscribed (matched: {counts}, "
                        f"running: {proc.poll() is None}); its output:\n{log.read()}")
        # Returns once the recorder's readers acked all; the signal follows
        # at once, and what the recorder had not yet taken it takes then.
        publish_three_topics(ros, pubs, burst=True)
        proc.send_signal(sig)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.seek(0)
        output = log.read()
        log.close()
    assert "closed: " in output, output
    assert (out / "metadata.yaml").is_file()
    check_three_topics(out)
