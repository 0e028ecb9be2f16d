"""The fast CDR codec against rclpy's own (de)serialization."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs

from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState

from carry_follower.ros.cdr import (Float64ArrayDecoder, Float64ArrayEncoder,
                                    JointStateEncoder, OdometryEncoder,
                                    odometry_view, twist_bytes)
from carry_follower.ros.convert import (Rejected, odometry_to_state,
                                        state_to_odometry)

finite = hs.floats(-1e6, 1e6, allow_nan=False)
frame = hs.text(hs.characters(min_codepoint=33, max_codepoint=0x2FF),
                max_size=12)


@settings(max_examples=150, deadline=None)
@given(stamp=hs.integers(0, 2**31 * 10**9 - 1), frame_id=frame, child=frame,
       x=finite, y=finite, yaw=hs.floats(-10, 10), v=finite, w=finite)
def test_odometry_bytes_are_the_message_rclpy_builds(stamp, frame_id, child,
                                                     x, y, yaw, v, w):
    data = OdometryEncoder(frame_id, child).encode(stamp, [x, y, yaw],
                                                   [v, w])
    ref = state_to_odometry(stamp, frame_id, child, [x, y, yaw], [v, w])
    assert deserialize_message(data, Odometry) == ref
    # and the view of rclpy's bytes reads every field back exactly
    view = odometry_view(serialize_message(ref))
    assert view.header.stamp.sec == ref.header.stamp.sec
    assert view.header.stamp.nanosec == ref.header.stamp.nanosec
    assert (view.header.frame_id, view.child_frame_id) == (frame_id, child)
    p, q = ref.pose.pose.position, ref.pose.pose.orientation
    assert tuple(view.pose.pose.position) == (p.x, p.y, p.z)
    assert tuple(view.pose.pose.orientation) == (q.x, q.y, q.z, q.w)
    assert tuple(view.twist.twist.linear) == (v, 0.0, 0.0)
    assert tuple(view.twist.twist.angular) == (0.0, 0.0, w)
    assert view.pose.covariance == tuple(ref.pose.covariance)
    assert view.twist.covariance == tuple(ref.twist.covariance)


def test_view_passes_the_same_checks_as_the_message():
    msg = state_to_odometry(1_500_000_000, "odom", "base_link",
                            [1.0, 2.0, 0.3], [0.4, -0.2])
    a = odometry_to_state(odometry_view(serialize_message(msg)), "odom")
    b = odometry_to_state(msg, "odom")
    assert a[0] == b[0]
    assert np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2])
    with pytest.raises(Rejected) as err:
        odometry_to_state(odometry_view(serialize_message(msg)), "map")
    assert err.value.reason == "wrong_frame"
    msg.pose.pose.position.x = math.nan
    with pytest.raises(Rejected) as err:
        odometry_to_state(odometry_view(serialize_message(msg)), "odom")
    assert err.value.reason == "non_finite"
    msg.pose.pose.position.x = 0.0
    msg.pose.pose.orientation.w = 2.0
    with pytest.raises(Rejected) as err:
        odometry_to_state(odometry_view(serialize_message(msg)), "odom")
    assert err.value.reason == "bad_quaternion"


@pytest.mark.parametrize("cut", [0, 3, 20, 100, 700])
def test_truncated_or_foreign_bytes_are_rejected(cut):
    data = serialize_message(state_to_odometry(
        5, "odom", "base_link", [0.0, 0.0, 0.0], [0.0, 0.0]))
    with pytest.raises(Rejected) as err:
        odometry_view(data[:cut])
    assert err.value.reason == "malformed"
    with pytest.raises(Rejected):
        odometry_view(b"\x01\x00" + data[2:])   # big-endian header


@pytest.mark.parametrize("names", [["left_wheel_joint", "right_wheel_joint"],
                                   ["a", "bb"], ["abc"], []])
def test_joint_state_bytes(names):
    n = len(names)
    pos, vel, eff = ([1.5, -2.0][:n], [3.25, 4.0][:n], [-0.5, 0.125][:n])
    msg = deserialize_message(
        JointStateEncoder(names).encode(12_000_000_007, pos, vel, eff),
        JointState)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (12, 7)
    assert msg.header.frame_id == ""
    assert list(msg.name) == names
    assert (list(msg.position), list(msg.velocity), list(msg.effort)) \
        == (pos, vel, eff)


def test_twist_bytes():
    msg = deserialize_message(twist_bytes(0.5, -0.25), Twist)
    assert (msg.linear.x, msg.linear.y, msg.linear.z) == (0.5, 0.0, 0.0)
    assert (msg.angular.x, msg.angular.y, msg.angular.z) == (0.0, 0.0, -0.25)


@settings(max_examples=100, deadline=None)
@given(values=hs.lists(finite, min_size=1, max_size=45),
       label=hs.one_of(hs.none(), frame))
def test_float64_array_bytes_are_the_message_rclpy_reads(values, label):
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension
    n = len(values)
    data = Float64ArrayEncoder(n, label).encode(values)
    msg = deserialize_message(data, Float64MultiArray)
    assert list(msg.data) == values
    assert msg.layout.data_offset == 0
    if label is None:
        assert list(msg.layout.dim) == []
    else:
        (dim,) = msg.layout.dim
        assert (dim.label, dim.size, dim.stride) == (label, n, n)
    # rclpy's bytes are the same but for what it leaves in the padding
    ref = Float64MultiArray(data=values)
    if label is not None:
        ref.layout.dim = [MultiArrayDimension(label=label, size=n, stride=n)]
    assert len(serialize_message(ref)) == len(data)


def test_float64_array_encoder_checks_its_length():
    enc = Float64ArrayEncoder(2)
    with pytest.raises(ValueError, match="3 values, expected 2"):
        enc.encode([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="must be >= 1"):
        Float64ArrayEncoder(0)


# -- Float64ArrayDecoder: the status's readers ----------------------------------

def _multiarray(values, dims, offset=0):
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension
    msg = Float64MultiArray(data=list(values))
    msg.layout.dim = [MultiArrayDimension(label=lab, size=n, stride=k)
                      for lab, n, k in dims]
    msg.layout.data_offset = offset
    return msg


dims = hs.lists(hs.tuples(frame, hs.integers(0, 2**32 - 1),
                          hs.integers(0, 2**32 - 1)), max_size=3)


@settings(max_examples=150, deadline=None)
@given(values=hs.lists(finite, max_size=45), dims=dims,
       offset=hs.integers(0, 2**32 - 1), more=hs.lists(finite, max_size=45))
def test_float64_array_decoder_reads_what_rclpy_writes(values, dims, offset,
                                                       more):
    dec = Float64ArrayDecoder()
    label = dims[0][0] if dims else ""
    assert dec.decode(serialize_message(_multiarray(values, dims, offset))) \
        == (label, tuple(values))
    # the same layout again, other values of the same length: the cached
    # head; then another length: parsed in full
    again = [v + 1.0 for v in values]
    assert dec.decode(serialize_message(_multiarray(again, dims, offset))) \
        == (label, tuple(again))
    assert dec.decode(serialize_message(_multiarray(more, dims, offset))) \
        == (label, tuple(more))


@settings(max_examples=60, deadline=None)
@given(values=hs.lists(finite, min_size=1, max_size=45),
       label=hs.one_of(hs.none(), frame))
def test_float64_array_decoder_reads_the_encoder_s_bytes(values, label):
    data = Float64ArrayEncoder(len(values), label).encode(values)
    dec = Float64ArrayDecoder()
    assert dec.decode(data) == (label or "", tuple(values))
    assert dec.decode(memoryview(data)) == (label or "", tuple(values))


def test_float64_array_decoder_reads_big_endian_cdr():
    import struct
    label = b"stamp_s,distance\x00"
    body = (struct.pack(">I", 1) + struct.pack(">I", len(label)) + label)
    body += bytes((-len(body)) % 4) + struct.pack(">III", 2, 2, 0)
    body += struct.pack(">I", 2)
    body += bytes((-len(body)) % 8) + struct.pack(">2d", 1.5, -0.25)
    assert Float64ArrayDecoder().decode(b"\x00\x00\x00\x00" + body) == (
        "stamp_s,distance", (1.5, -0.25))


def test_float64_array_decoder_rejects_malformed_bytes():
    good = serialize_message(_multiarray([1.0, 2.0, 3.0],
                                         [("a,b,c", 3, 3)]))
    dec = Float64ArrayDecoder()
    for cut in range(len(good)):
        # every truncation is refused as malformed, never mistaken for a
        # shorter record, the cached layout's or not
        with pytest.raises(Rejected) as exc:
            dec.decode(good[:cut])
        assert exc.value.reason == "malformed"
        dec.decode(good)
    for bad in (b"", b"\x01\x07\x00\x00" + good[4:],
                good[:4] + b"\xff\xff\xff\xff" + good[8:]):
        with pytest.raises(Rejected):
            Float64ArrayDecoder().decode(bad)


# -- odometry_state: the raw-bytes path of the controller and the collector ---

def _odometry(stamp, x, y, yaw, v, w, frame="odom"):
    return state_to_odometry(stamp, frame, "base_link", [x, y, yaw], [v, w])


def _big_endian(msg: Odometry) -> bytes:
    """The CDR big-endian bytes of an Odometry (written here by hand: the
    layout of the little-endian one, every field byte-swapped)."""
    import struct as s

    def string(text, off):
        raw = text.encode() + b"\0"
        pad = (-(off - 4)) % 4
        return b"\0" * pad + s.pack(">I", len(raw)) + raw, off + pad + 4 + len(raw)

    out = b"\x00\x00\x00\x00" + s.pack(">iI", msg.header.stamp.sec,
                                       msg.header.stamp.nanosec)
    part, off = string(msg.header.frame_id, len(out))
    out += part
    part, off = string(msg.child_frame_id, off)
    out += part + b"\0" * ((-(off - 4)) % 8)
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    t = msg.twist.twist
    out += s.pack(">7d", p.x, p.y, p.z, q.x, q.y, q.z, q.w)
    out += s.pack(">36d", *msg.pose.covariance)
    out += s.pack(">6d", t.linear.x, t.linear.y, t.linear.z, t.angular.x,
                  t.angular.y, t.angular.z)
    out += s.pack(">36d", *msg.twist.covariance)
    return out


@settings(max_examples=150, deadline=None)
@given(stamp=hs.integers(0, 2**31 * 10**9 - 1), frame_id=frame,
       x=hs.floats(-2e6, 2e6, allow_nan=False),
       y=hs.floats(allow_nan=True, allow_infinity=True),
       yaw=hs.floats(-10, 10), v=hs.floats(-200, 200, allow_nan=False),
       w=finite)
def test_odometry_state_of_bytes_is_odometry_to_state(stamp, frame_id, x, y,
                                                      yaw, v, w):
    """Same state, or the same rejection reason, from rclpy's bytes (and
    their big-endian form) as from the message object."""
    from carry_follower.ros.cdr import odometry_state
    msg = _odometry(stamp, x, y, yaw, v, w, frame_id)

    def outcome(f):
        try:
            stamp_ns, pose, twist = f()
        except Rejected as exc:
            return exc.reason
        return stamp_ns, tuple(pose), tuple(twist)

    ref = outcome(lambda: odometry_to_state(msg, "odom"))
    assert outcome(lambda: odometry_state(serialize_message(msg), "odom")) \
        == ref
    assert outcome(lambda: odometry_state(_big_endian(msg), "odom")) == ref
    assert outcome(lambda: odometry_state(msg, "odom")) == ref
    # the view and the bytes agree too
    assert outcome(lambda: odometry_to_state(
        odometry_view(serialize_message(msg)), "odom")) == ref


def test_odometry_state_rejection_reasons():
    from carry_follower.ros.cdr import odometry_state
    msg = _odometry(1_500_000_000, 1.0, 2.0, 0.3, 0.4, -0.2)
    assert odometry_state(serialize_message(msg), "odom")[0] == 1_500_000_000
    cases = {"wrong_frame": lambda m: setattr(m.header, "frame_id", "map"),
             "non_finite": lambda m: setattr(m.twist.twist.linear, "y",
                                             math.inf),
             "bad_quaternion": lambda m: setattr(m.pose.pose.orientation,
                                                 "w", 2.0),
             "out_of_range": lambda m: setattr(m.twist.twist.angular, "z",
                                               1e3)}
    for reason, mutate in cases.items():
        m = _odometry(1_500_000_000, 1.0, 2.0, 0.3, 0.4, -0.2)
        mutate(m)
        with pytest.raises(Rejected) as err:
            odometry_state(serialize_message(m), "odom")
        assert err.value.reason == reason
    # finite values whose sum overflows are out of range, not non-finite
    m = _odometry(5, 1.5e308, 1.5e308, 0.0, 0.0, 0.0)
    with pytest.raises(Rejected) as err:
        odometry_state(serialize_message(m), "odom")
    assert err.value.reason == "out_of_range"


@pytest.mark.parametrize("cut", [0, 1, 3, 12, 20, 100, 400, 700])
def test_odometry_state_rejects_truncated_or_foreign_bytes(cut):
    from carry_follower.ros.cdr import odometry_state
    data = serialize_message(_odometry(5, 0.0, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(Rejected) as err:
        odometry_state(data[:cut])
    assert err.value.reason == "malformed"
    with pytest.raises(Rejected) as err:
        odometry_state(b"\x00\x03" + data[2:])   # a PL_CDR encapsulation
    assert err.value.reason == "malformed"


@pytest.mark.parametrize("names", [["left_wheel_joint", "right_wheel_joint"],
                                   ["a", "bb"], ["abc"], ["abcd", "e", "fg"],
                                   []])
def test_joint_state_one_struct_equals_array_by_array(names):
    enc = JointStateEncoder(names)
    n = len(names)
    vals = [[0.5 * i - k for i in range(n)] for k in range(3)]
    assert enc.encode(3_000_000_001, *vals) \
        == enc.encode_generic(3_000_000_001, *vals)
    with pytest.raises(ValueError):
        enc.encode(0, [0.0] * (n + 1), vals[1], vals[2])
