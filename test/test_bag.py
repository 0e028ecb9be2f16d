"""carry_follower.io.bag: schema text, writing, reading, and an independent reader.

Every bag written here is read back twice: with our BagReader and with the
``rosbags`` library, which parses the embedded schemas itself and decodes the
CDR with its own deserializer.
"""

from __future__ import annotations

import array
import math
import dataclasses
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

import ros_helpers  # noqa: F401  (silences lark's import-time warning first)
from carry_follower.io import bag
from carry_follower.io.bag import (
    BagError,
    BagReader,
    BagWriter,
    deserialize,
    msg_definition_text,
)

pytestmark = pytest.mark.ros

SEP = "=" * 80


def share_msg(type_name: str) -> str:
    return bag.find_interface_file(type_name).read_text(encoding="utf-8")


# --------------------------------------------------------------------------
# Schema text
# --------------------------------------------------------------------------

ODOMETRY_DEPS = [
    "geometry_msgs/PoseWithCovariance", "geometry_msgs/Pose", "geometry_msgs/Point",
    "geometry_msgs/Quaternion", "geometry_msgs/TwistWithCovariance", "geometry_msgs/Twist",
    "geometry_msgs/Vector3", "std_msgs/Header", "builtin_interfaces/Time",
]


def test_odometry_schema_text_has_every_dependency_once_in_rosbag2_order():
    text = msg_definition_text("nav_msgs/msg/Odometry")
    sections = text.split("\n" + SEP + "\n")
    # The root is the .msg file verbatim.
    assert sections[0] == share_msg("nav_msgs/msg/Odometry")
    headers = [s.split("\n", 1)[0] for s in sections[1:]]
    # Depth first, each dependency list sorted, each type once (rosbag2's
    # message_definition_cache order).
    assert headers == [f"MSG: {d}" for d in ODOMETRY_DEPS]
    assert text.count(SEP) == len(ODOMETRY_DEPS)
    for section in sections[1:]:
        header, body = section.split("\n", 1)
        assert body == share_msg(header[len("MSG: "):])
    # Both spellings of the type name give the same text.
    assert msg_definition_text("nav_msgs/Odometry") == text


def test_schema_text_parses_with_rosbags_for_every_installed_message():
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    share = bag.find_interface_file("std_msgs/msg/Header").parent.parent.parent
    types = sorted(f"{p.parent.parent.name}/msg/{p.stem}" for p in share.glob("*/msg/*.msg"))
    assert len(types) > 100
    for type_name in types:
        store = get_typestore(Stores.EMPTY)
        store.register(get_types_from_msg(msg_definition_text(type_name), type_name))
        assert type_name in store.fielddefs


@pytest.mark.parametrize(("line", "package", "expected"), [
    ("float64[36] covariance", "geometry_msgs", None),
    ("string<=256 node_name", "rmw_dds_common", None),
    ("string<=10[<=5] names", "p", None),
    ("wstring w", "p", None),
    ("byte OK=0", "diagnostic_msgs", None),
    ("float64 w 1", "geometry_msgs", None),
    ("int8 status -2 # STATUS_UNKNOWN", "p", None),
    ("string s \"a # b\"", "p", None),
    ("# geometry_msgs/Point commented_out", "p", None),
    ("   ", "p", None),
    ("Point position", "geometry_msgs", "geometry_msgs/Point"),
    ("FloatingPointRange[<=1] floating_point_range", "rcl_interfaces",
     "rcl_interfaces/FloatingPointRange"),
    ("geometry_msgs/Point[] points", "nav_msgs", "geometry_msgs/Point"),
    ("geometry_msgs/msg/Point[3] points", "nav_msgs", "geometry_msgs/Point"),
    ("builtin_interfaces/Time stamp", "std_msgs", "builtin_interfaces/Time"),
    ("Vector3  linear", "geometry_msgs", "geometry_msgs/Vector3"),
])
def test_field_type_dependency(line, package, expected):
    assert bag._field_type_dependency(line, package) == expected


def test_bounded_same_package_dependency_is_resolved():
    text = msg_definition_text("rcl_interfaces/msg/ParameterDescriptor")
    assert f"\n{SEP}\nMSG: rcl_interfaces/FloatingPointRange\n" in text
    assert f"\n{SEP}\nMSG: rcl_interfaces/IntegerRange\n" in text


def test_msg_files_found_without_ament_prefix_path(monkeypatch):
    monkeypatch.delenv("AMENT_PREFIX_PATH", raising=False)
    path = bag.find_interface_file("nav_msgs/msg/Odometry")
    assert path.is_file()
    assert path.parts[-4:] == ("share", "nav_msgs", "msg", "Odometry.msg")


def test_msg_files_found_through_ament_index(monkeypatch, tmp_path):
    # A package only the ament index knows about, depending on one of its own
    # types and on an installed package (found through the fallback).
    prefix = tmp_path / "install"
    (prefix / "share" / "ament_index" / "resource_index" / "packages").mkdir(parents=True)
    (prefix / "share" / "ament_index" / "resource_index" / "packages" / "fake_msgs").touch()
    msg_dir = prefix / "share" / "fake_msgs" / "msg"
    msg_dir.mkdir(parents=True)
    (msg_dir / "Outer.msg").write_text("Inner[<=2] inner\nbuiltin_interfaces/Time t\n")
    (msg_dir / "Inner.msg").write_text("uint8 A=1\nstring<=8 label \"x\"\n")
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(prefix))
    assert bag.find_interface_file("fake_msgs/msg/Outer") == msg_dir / "Outer.msg"
    text = msg_definition_text("fake_msgs/msg/Outer")
    assert text == ("Inner[<=2] inner\nbuiltin_interfaces/Time t\n"
                    f"\n{SEP}\nMSG: builtin_interfaces/Time\n"
                    + share_msg("builtin_interfaces/msg/Time")
                    + f"\n{SEP}\nMSG: fake_msgs/Inner\nuint8 A=1\nstring<=8 label \"x\"\n")
    with pytest.raises(LookupError, match="no .msg file for fake_msgs/msg/Missing"):
        msg_definition_text("fake_msgs/msg/Missing")


def test_bad_type_names_are_rejected():
    for name in ("Odometry", "nav_msgs/srv/Odometry", "nav_msgs//Odometry", "a/b/c/d"):
        with pytest.raises(ValueError):
            bag.normalize_type_name(name)


def test_type_description_hash_comes_from_rosidl():
    value = bag.type_description_hash("nav_msgs/msg/Odometry")
    assert value.startswith("RIHS01_") and len(value) == len("RIHS01_") + 64


def test_bag_module_does_not_import_rclpy():
    code = ("import sys, carry_follower.io.bag as b; "
            "b.msg_definition_text('nav_msgs/msg/Odometry'); "
            "assert 'rclpy' not in sys.modules, 'rclpy imported'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


# --------------------------------------------------------------------------
# QoS YAML
# --------------------------------------------------------------------------

def test_qos_profile_dict_from_rclpy_policies():
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from carry_follower.nodes.recorder import qos_to_dict

    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=7,
                     reliability=ReliabilityPolicy.BEST_EFFORT,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
    d = qos_to_dict(qos)
    assert d["history"] == "keep_last" and d["depth"] == 7
    assert d["reliability"] == "best_effort" and d["durability"] == "transient_local"
    assert d["deadline"] == {"sec": 0, "nsec": 0}
    inf = bag.qos_profile_dict(deadline_ns=2**63 - 1)
    assert inf["deadline"] == {"sec": 9223372036, "nsec": 854775807}
    assert bag.qos_profile_dict(reliability=2, liveliness=3)["liveliness"] == "manual_by_topic"
    with pytest.raises(ValueError):
        bag.qos_profile_dict(reliability="sometimes")
    text = bag.qos_profiles_yaml([d])
    assert yaml.safe_load(text) == [d]


# --------------------------------------------------------------------------
# Writing and reading
# --------------------------------------------------------------------------

def make_messages():
    """(topic, type, message, log_time_ns) with distinct content, times
    interleaved across topics and not in write order."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import Twist
    from nav_msgs.msg import Odometry
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    base = 1_700_000_000_000_000_000
    out = []
    for i in range(6):
        odom = Odometry()
        odom.header.stamp.sec = 100 + i
        odom.header.stamp.nanosec = 1000 * i + 7
        odom.header.frame_id = "odom"
        odom.child_frame_id = "follower/base_link"
        odom.pose.pose.position.x = 0.25 * i
        odom.pose.pose.position.y = -1.5 + i
        odom.pose.pose.orientation.z = 0.1 * i
        odom.pose.pose.orientation.w = 0.995
        odom.pose.covariance = [float(i + k) for k in range(36)]
        odom.twist.twist.linear.x = 0.5 + i
        odom.twist.twist.angular.z = -0.2 * i
        out.append(("/follower/odom", "nav_msgs/msg/Odometry", odom, base + 10_000_000 * i))

        tw = Twist()
        tw.linear.x = 0.1 * i
        tw.angular.z = 1.0 / (i + 1)
        out.append(("/leader/cmd_vel", "geometry_msgs/msg/Twist", tw,
                    base + 10_000_000 * i + 5_000_000))

        cmd = Float64MultiArray()
        cmd.layout.dim = [MultiArrayDimension(label="wheels", size=2, stride=2)]
        cmd.data = [1.5 * i, -2.5 * i]
        out.append(("/follower/wheel_torque_controller/commands",
                    "std_msgs/msg/Float64MultiArray", cmd, base + 10_000_000 * i + 1))

        js = JointState()
        js.header.frame_id = ""
        js.header.stamp.sec = 5
        js.name = ["left_wheel_joint", "right_wheel_joint"]
        js.position = [0.01 * i, 0.02 * i]
        js.velocity = [1.0, -1.0]
        js.effort = [0.1 * i, -0.1 * i]
        out.append(("/follower/joint_states", "sensor_msgs/msg/JointState", js,
                    base + 10_000_000 * i + 2))

        clk = Clock()
        clk.clock.sec = i
        clk.clock.nanosec = 500_000_000
        out.append(("/clock", "rosgraph_msgs/msg/Clock", clk, base + 10_000_000 * i + 3))

    for i in range(3):
        diag = DiagnosticArray()
        diag.header.stamp.sec = 42 + i
        diag.status = [DiagnosticStatus(
            level=DiagnosticStatus.WARN if i == 1 else DiagnosticStatus.OK,
            name="follower_controller: qp", message=f"solve {i}", hardware_id="sim",
            values=[KeyValue(key="iterations", value=str(10 + i)),
                    KeyValue(key="status", value="solved")])]
        # Written late but stamped early: readers must sort by log time.
        out.append(("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", diag,
                    base + 20_000_000 * i + 4))
    return out


def plain(value):
    """A rclpy message or a rosbags message as nested plain Python values."""
    if hasattr(value, "get_fields_and_field_types"):
        return {k: plain(getattr(value, k)) for k in value.get_fields_and_field_types()}
    if dataclasses.is_dataclass(value):
        # rosbags keeps constants (DiagnosticStatus.OK, ...) as upper-case fields.
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)
                if f.name != "__msgtype__" and not f.name.isupper()}
    if isinstance(value, bytes):
        # rclpy: a 'byte' field is bytes of length 1; rosbags: an int.
        return value[0] if len(value) == 1 else list(value)
    if isinstance(value, (np.ndarray, array.array, list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


@pytest.fixture
def written(request, tmp_path):
    from rclpy.serialization import serialize_message

    target = tmp_path / request.param
    msgs = make_messages()
    with BagWriter(target) as writer:
        for topic, type_name, _, _ in msgs:
            writer.add_topic(topic, type_name)
        writer.add_topic("/never_published", "std_msgs/msg/String")
        for topic, _, msg, t in msgs:
            writer.write(topic, serialize_message(msg), t)
    return target, msgs


STORAGES = ["run.mcap", "run_dir"]


@pytest.mark.parametrize("written", STORAGES, indirect=True)
def test_our_reader_returns_what_was_written(written):
    path, msgs = written
    reader = BagReader(path)
    assert reader.complete
    assert reader.profile == "ros2"
    assert "carry_follower" in reader.library
    expected_topics = {t: ty for t, ty, _, _ in msgs} | {"/never_published": "std_msgs/msg/String"}
    assert reader.topics() == expected_topics
    counts = reader.topic_counts()
    assert counts["/never_published"] == 0
    assert counts["/diagnostics"] == 3 and counts["/follower/odom"] == 6
    assert reader.message_count == len(msgs)
    assert reader.start_time_ns == min(m[3] for m in msgs)
    assert reader.end_time_ns == max(m[3] for m in msgs)

    got = list(reader.messages())
    assert [g[2] for g in got] == sorted(m[3] for m in msgs)
    by_time = {(m[0], m[3]): m for m in msgs}
    for topic, type_name, log_time, cdr in got:
        _, want_type, want_msg, _ = by_time[(topic, log_time)]
        assert type_name == want_type
        assert deserialize(type_name, cdr) == want_msg

    only = list(reader.messages(topics=["/diagnostics"]))
    assert [o[0] for o in only] == ["/diagnostics"] * 3


@pytest.mark.parametrize("written", STORAGES, indirect=True)
def test_rosbags_reads_every_topic_type_count_time_and_value(written):
    from rosbags.highlevel import AnyReader

    path, msgs = written
    with AnyReader([path]) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert set(conns) == {m[0] for m in msgs} | {"/never_published"}
        for topic, type_name, _, _ in msgs:
            assert conns[topic].msgtype == type_name
            assert conns[topic].msgcount == sum(1 for m in msgs if m[0] == topic)
        assert conns["/never_published"].msgcount == 0
        assert reader.message_count == len(msgs)
        seen = []
        for conn, timestamp, raw in reader.messages():
            decoded = reader.deserialize(raw, conn.msgtype)
            seen.append((conn.topic, timestamp, plain(decoded)))
    want = sorted(((t, ts, plain(m)) for t, _, m, ts in msgs), key=lambda x: x[1])
    assert seen == want
    # Spot-check a few values directly, not just through plain().
    odom = next(s for s in seen
                if s[0] == "/follower/odom" and s[2]["header"]["stamp"]["sec"] == 103)
    assert odom[2]["pose"]["pose"]["position"]["x"] == 0.75
    assert odom[2]["child_frame_id"] == "follower/base_link"
    diag = [s for s in seen if s[0] == "/diagnostics"]
    assert diag[1][2]["status"][0]["level"] == 1
    assert diag[1][2]["status"][0]["values"][0] == {"key": "iterations", "value": "11"}


@pytest.mark.parametrize("written", STORAGES, indirect=True)
def test_mcap_records_follow_the_ros2_profile(written):
    from mcap.reader import make_reader

    path, msgs = written
    mcap_path = path if path.suffix == ".mcap" else path / f"{path.name}_0.mcap"
    with open(mcap_path, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
        records = list(reader.iter_metadata())
    assert header.profile == "ros2"
    assert header.library.startswith("carry_follower")
    assert summary.statistics is not None
    assert summary.statistics.message_count == len(msgs)
    assert summary.statistics.channel_count == len({m[0] for m in msgs}) + 1
    assert summary.chunk_indexes and all(c.compression == "zstd" for c in summary.chunk_indexes)
    for schema in summary.schemas.values():
        assert schema.encoding == "ros2msg"
        assert schema.data.decode() == msg_definition_text(schema.name)
    assert {s.name for s in summary.schemas.values()} == {m[1] for m in msgs} | {
        "std_msgs/msg/String"}
    for channel in summary.channels.values():
        assert channel.message_encoding == "cdr"
        profiles = yaml.safe_load(channel.metadata["offered_qos_profiles"])
        assert profiles[0]["reliability"] == "reliable"
        assert channel.metadata["topic_type_hash"].startswith("RIHS01_")
    (record,) = [r for r in records if r.name == "rosbag2"]
    info = yaml.safe_load(record.metadata["serialized_metadata"])
    assert info["version"] == 9 and info["message_count"] == len(msgs)


@pytest.mark.parametrize("written", ["run_dir"], indirect=True)
def test_metadata_yaml_matches_the_bag(written):
    path, msgs = written
    info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9
    assert info["storage_identifier"] == "mcap"
    assert info["relative_file_paths"] == ["run_dir_0.mcap"]
    assert info["message_count"] == len(msgs)
    t0, t1 = min(m[3] for m in msgs), max(m[3] for m in msgs)
    assert info["starting_time"] == {"nanoseconds_since_epoch": t0}
    assert info["duration"] == {"nanoseconds": t1 - t0}
    assert info["files"] == [{"path": "run_dir_0.mcap",
                              "starting_time": {"nanoseconds_since_epoch": t0},
                              "duration": {"nanoseconds": t1 - t0},
                              "message_count": len(msgs)}]
    topics = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    for topic in {m[0] for m in msgs}:
        meta = topics[topic]["topic_metadata"]
        assert topics[topic]["message_count"] == sum(1 for m in msgs if m[0] == topic)
        assert meta["serialization_format"] == "cdr"
        assert meta["type"] == next(m[1] for m in msgs if m[0] == topic)
        assert isinstance(meta["offered_qos_profiles"], list)
        assert meta["offered_qos_profiles"][0]["history"] == "keep_last"
        assert meta["type_description_hash"] == bag.type_description_hash(meta["type"])
    assert topics["/never_published"]["message_count"] == 0
    assert (path / "run_dir_0.mcap").is_file()
    assert not list(path.glob("*.tmp"))


def test_rosbags_reads_offered_qos(tmp_path):
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import QosDurability, QosReliability

    profiles = bag.qos_profiles_yaml([bag.qos_profile_dict(
        reliability="best_effort", durability="transient_local", depth=1)])
    with BagWriter(tmp_path / "q") as writer:
        writer.add_topic("/clock", "rosgraph_msgs/msg/Clock", profiles)
        writer.add_topic("/unknown_qos", "std_msgs/msg/String", "")
    with AnyReader([tmp_path / "q"]) as reader:
        conns = {c.topic: c for c in reader.connections}
        (qos,) = conns["/clock"].ext.offered_qos_profiles
        assert qos.reliability == QosReliability.BEST_EFFORT
        assert qos.durability == QosDurability.TRANSIENT_LOCAL
        assert qos.depth == 1
        assert conns["/unknown_qos"].ext.offered_qos_profiles == []
    info = yaml.safe_load((tmp_path / "q" / "metadata.yaml").read_text())
    meta = {t["topic_metadata"]["name"]: t["topic_metadata"]
            for t in info["rosbag2_bagfile_information"]["topics_with_message_count"]}
    assert meta["/unknown_qos"]["offered_qos_profiles"] == []
    assert BagReader(tmp_path / "q").qos_profiles("/clock") == profiles


def test_lz4_chunks_read_by_both_readers(tmp_path):
    from rclpy.serialization import serialize_message
    from rosbags.highlevel import AnyReader
    from std_msgs.msg import String

    with BagWriter(tmp_path / "l.mcap", compression="lz4") as writer:
        writer.add_topic("/s", "std_msgs/msg/String")
        for i in range(4):
            writer.write("/s", serialize_message(String(data=f"m{i}")), i)
    assert [deserialize(t, c).data for _, t, _, c in BagReader(tmp_path / "l.mcap").messages()] \
        == ["m0", "m1", "m2", "m3"]
    with AnyReader([tmp_path / "l.mcap"]) as reader:
        assert [reader.deserialize(r, c.msgtype).data for c, _, r in reader.messages()] \
            == ["m0", "m1", "m2", "m3"]


# --------------------------------------------------------------------------
# Robustness
# --------------------------------------------------------------------------

def test_cdr_bytes_are_stored_verbatim(tmp_path):
    """No re-serialization: the stored bytes are the given bytes.

    rclpy's serialize_message() ends a message whose last field is an empty
    float64 sequence (JointState with no efforts) with 4 alignment bytes that
    DDS does not send; rosbags refuses more than 3 trailing bytes, so such
    in-process bytes decode with rclpy (here) but not with rosbags, while the
    same message recorded from DDS decodes with both (test_recorder.py).
    """
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    js = JointState(name=["a", "b"], position=[1.0, 2.0], velocity=[3.0, 4.0])
    cdr = serialize_message(js)
    with BagWriter(tmp_path / "v.mcap") as writer:
        writer.add_topic("/js", "sensor_msgs/msg/JointState")
        writer.write("/js", cdr, 1)
    ((_, type_name, _, stored),) = BagReader(tmp_path / "v.mcap").messages()
    assert stored == cdr
    assert deserialize(type_name, stored) == js


def test_close_is_idempotent_and_writes_after_close_fail(tmp_path):
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    writer = BagWriter(tmp_path / "c.mcap")
    writer.add_topic("/s", "std_msgs/msg/String")
    writer.write("/s", serialize_message(String(data="x")), 5)
    writer.close()
    size = (tmp_path / "c.mcap").stat().st_size
    writer.close()
    assert (tmp_path / "c.mcap").stat().st_size == size
    assert writer.closed
    with pytest.raises(BagError, match="closed"):
        writer.write("/s", b"\x00\x01\x00\x00", 6)
    with BagWriter(tmp_path / "d.mcap") as other, pytest.raises(BagError, match="not added"):
        other.write("/nope", b"", 0)
    assert BagReader(tmp_path / "c.mcap").message_count == 1


def test_existing_targets_are_not_overwritten(tmp_path):
    (tmp_path / "x.mcap").write_bytes(b"keep")
    with pytest.raises(FileExistsError):
        BagWriter(tmp_path / "x.mcap")
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "other").write_text("keep")
    with pytest.raises(FileExistsError):
        BagWriter(tmp_path / "d")
    assert (tmp_path / "x.mcap").read_bytes() == b"keep"
    with BagWriter(tmp_path / "x.mcap", overwrite=True) as writer:
        writer.add_topic("/s", "std_msgs/msg/String")
    assert BagReader(tmp_path / "x.mcap").topics() == {"/s": "std_msgs/msg/String"}


def test_topic_type_conflict_is_an_error(tmp_path):
    with BagWriter(tmp_path / "t.mcap") as writer:
        writer.add_topic("/a", "std_msgs/msg/String")
        writer.add_topic("/a", "std_msgs/String")  # same type, other spelling: no-op
        with pytest.raises(BagError, match="std_msgs/msg/String"):
            writer.add_topic("/a", "geometry_msgs/msg/Twist")
        with pytest.raises(ValueError, match="YAML list"):
            writer.add_topic("/b", "std_msgs/msg/String", "reliability: reliable")


def test_unfinished_bag_is_recovered_up_to_the_last_flush(tmp_path):
    """A writer killed before close() leaves chunks flushed so far; they stay
    readable (ours: linear scan; the tail of a cut chunk is dropped)."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    writer = BagWriter(tmp_path / "live", flush_interval_s=None)
    writer.add_topic("/s", "std_msgs/msg/String")
    for i in range(5):
        writer.write("/s", serialize_message(String(data=f"a{i}")), 100 + i)
    writer.flush()
    for i in range(3):   # still in the open chunk when the "kill" happens
        writer.write("/s", serialize_message(String(data=f"b{i}")), 200 + i)
    live = tmp_path / "live" / "live_0.mcap"
    killed = tmp_path / "killed"
    killed.mkdir()
    shutil.copy(live, killed / "killed_0.mcap")
    cut = tmp_path / "cut.mcap"
    data = live.read_bytes()
    writer.flush()
    cut.write_bytes(live.read_bytes()[: len(data) + 20])   # second chunk cut short
    writer.close()

    for path in (killed, cut):
        reader = BagReader(path)
        assert not reader.complete
        assert reader.topics() == {"/s": "std_msgs/msg/String"}
        got = [(t, deserialize(ty, c).data) for _, ty, t, c in reader.messages()]
        assert got == [(100 + i, f"a{i}") for i in range(5)]
    final = BagReader(tmp_path / "live")
    assert final.complete and final.message_count == 8


def test_time_based_flush_reaches_the_file(tmp_path):
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    writer = BagWriter(tmp_path / "f.mcap", flush_interval_s=0.05)
    writer.add_topic("/s", "std_msgs/msg/String")
    writer.write("/s", serialize_message(String(data="first")), 1)
    size_before = (tmp_path / "f.mcap").stat().st_size
    import time
    time.sleep(0.06)
    writer.write("/s", serialize_message(String(data="second")), 2)
    assert (tmp_path / "f.mcap").stat().st_size > size_before
    assert [deserialize(t, c).data for _, t, _, c in BagReader(tmp_path / "f.mcap").messages()] \
        == ["first", "second"]
    writer.close()


def test_writer_left_open_is_finished_at_interpreter_exit(tmp_path):
    code = (
        "from carry_follower.io.bag import BagWriter\n"
        f"w = BagWriter({str(tmp_path / 'exit.mcap')!r})\n"
        "w.add_topic('/s', 'std_msgs/msg/String')\n"
        "w.write('/s', b'\\x00\\x01\\x00\\x00\\x02\\x00\\x00\\x00x\\x00', 3)\n"
        "raise SystemExit(0)\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60,
                   env={**os.environ})
    reader = BagReader(tmp_path / "exit.mcap")
    assert reader.complete
    assert [deserialize(t, c).data for _, t, _, c in reader.messages()] == ["x"]


def test_writer_dropped_without_close_is_finished(tmp_path):
    import gc

    writer = BagWriter(tmp_path / "dropped")
    writer.add_topic("/s", "std_msgs/msg/String")
    writer.write("/s", b"\x00\x01\x00\x00\x02\x00\x00\x00z\x00", 4)
    del writer
    gc.collect()
    reader = BagReader(tmp_path / "dropped")
    assert reader.complete and reader.metadata["message_count"] == 1
    assert [deserialize(t, c).data for _, t, _, c in reader.messages()] == ["z"]


def test_reader_rejects_non_bags(tmp_path):
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(BagError, match="not an MCAP"):
        BagReader(tmp_path / "junk.mcap")
    with pytest.raises(FileNotFoundError):
        BagReader(tmp_path / "missing")
    (tmp_path / "empty_dir").mkdir()
    with pytest.raises(BagError, match="no MCAP files"):
        BagReader(tmp_path / "empty_dir")


def test_directory_without_metadata_yaml_is_read(tmp_path):
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    with BagWriter(tmp_path / "b") as writer:
        writer.add_topic("/s", "std_msgs/msg/String")
        writer.write("/s", serialize_message(String(data="y")), 9)
    (tmp_path / "b" / "metadata.yaml").unlink()
    assert [deserialize(t, c).data for _, t, _, c in BagReader(tmp_path / "b").messages()] == ["y"]


def test_path_is_str_or_pathlike(tmp_path):
    with BagWriter(str(tmp_path / "s.mcap"), storage="mcap") as writer:
        assert isinstance(writer.path, Path)
    with pytest.raises(ValueError, match="storage"):
        BagWriter(tmp_path / "z", storage="sqlite3")


@pytest.mark.parametrize("chunk_size", [300, 4096, 768 * 1024])
def test_fast_message_path_writes_the_library_s_bytes(tmp_path, monkeypatch,
                                                      chunk_size):
    """BagWriter appends messages to the mcap chunk itself (no per-message
    objects); the file is byte for byte the one mcap's own add_message
    writes, across chunk boundaries, flushes and out-of-order log times."""
    rng = np.random.default_rng(7)
    plan = []
    for i in range(400):
        topic = ["/a", "/b", "/c"][int(rng.integers(3))]
        log = 1_000_000 + i * 1000 - int(rng.integers(0, 3000))
        data = bytes(rng.integers(0, 256, int(rng.integers(4, 120)),
                                  dtype=np.uint8))
        plan.append((topic, data, log, log + int(rng.integers(0, 50))))

    def write(path, fast):
        if not fast:
            monkeypatch.setattr(bag._FastMessages, "attach",
                                classmethod(lambda cls, w, c: None))
        w = BagWriter(path, chunk_size=chunk_size, flush_interval_s=None)
        assert (w._fast is not None) == fast
        for name, type_name in (("/a", "std_msgs/msg/String"),
                                ("/b", "geometry_msgs/msg/Twist"),
                                ("/c", "std_msgs/msg/String")):
            w.add_topic(name, type_name)
        for i, (topic, data, log, pub) in enumerate(plan):
            w.write(topic, data, log, publish_time_ns=pub)
            if i == 150:
                w.flush()
        w.close()
        monkeypatch.undo()
        return (path / f"{path.name}_0.mcap").read_bytes()

    # same bag name in both (the metadata names the file)
    assert write(tmp_path / "fast" / "bag", True) \
        == write(tmp_path / "slow" / "bag", False)


def _odometry(i: int):
    from nav_msgs.msg import Odometry
    m = Odometry()
    m.header.frame_id, m.child_frame_id = "odom", "base_link"
    m.header.stamp.sec, m.header.stamp.nanosec = i // 10, (i % 10) * 10**8
    m.pose.pose.position.x, m.pose.pose.position.y = 0.1 * i, -0.02 * i
    m.pose.pose.orientation.z = math.sin(0.01 * i)
    m.pose.pose.orientation.w = math.cos(0.01 * i)
    m.twist.twist.linear.x, m.twist.twist.angular.z = 0.3, -0.1 * i
    return m


def test_load_run_reads_the_odometry_as_its_messages_say(tmp_path):
    """analyze_bag's loader decodes the odometry from its CDR bytes: the
    same states as odometry_to_state on the deserialized messages, and the
    same rejections (a zero quaternion, NaN) skipped."""
    from rclpy.serialization import serialize_message
    from carry_follower.ros.convert import Rejected, odometry_to_state
    from carry_follower.analysis.rundata import RunData
    from carry_follower.tools.analyze_bag import load_run
    path = tmp_path / "o.mcap"
    msgs = {"/leader/odom": [_odometry(i) for i in range(30)],
            "/follower/odom": [_odometry(i) for i in range(30)]}
    msgs["/follower/odom"][7].pose.pose.orientation.z = 0.0
    msgs["/follower/odom"][7].pose.pose.orientation.w = 0.0
    msgs["/leader/odom"][9].pose.pose.position.x = math.nan
    with BagWriter(path) as w:
        for topic, seq in msgs.items():
            w.add_topic(topic, "nav_msgs/msg/Odometry")
            for i, m in enumerate(seq):
                w.write(topic, serialize_message(m), i * 10**8)
    got, want = load_run(path), RunData()
    for who in ("leader", "follower"):
        for m in msgs[f"/{who}/odom"]:
            try:
                want.add_odom(who, *odometry_to_state(m))
            except Rejected:
                pass
    assert len(want.leader) == len(want.follower) == 29
    assert got.leader == want.leader and got.follower == want.follower


def test_load_run_refuses_odometry_topics_of_another_type(tmp_path):
    from geometry_msgs.msg import Twist
    from rclpy.serialization import serialize_message
    from carry_follower.tools.analyze_bag import load_run
    path = tmp_path / "t.mcap"
    with BagWriter(path) as w:
        w.add_topic("/leader/odom", "geometry_msgs/msg/Twist")
        w.add_topic("/follower/odom", "nav_msgs/msg/Odometry")
        w.write("/leader/odom", serialize_message(Twist()), 1)
        w.write("/follower/odom", serialize_message(_odometry(1)), 1)
    with pytest.raises(BagError, match="/leader/odom.*expected nav_msgs/msg/Odometry"):
        load_run(path)
