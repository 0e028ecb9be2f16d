"""Fast CDR encoding and decoding of the high-rate messages.

rclpy turns every message into a tree of Python objects (an Odometry is 13
of them, two 36-element covariance arrays among them) on both publish and
take; for the simulators' sub-step states that costs more than the physics.
These functions write and read the same bytes (XCDR1, little endian, the
encapsulation rmw_fastrtps uses) with :mod:`struct`, for
``Publisher.publish(bytes)`` and ``raw=True`` subscriptions.  Only the
fields the package sets are written; covariances are zero, as in the
messages it built before.

Decoding returns light read-only views that have the attribute paths of
the message (``msg.pose.pose.position.x``), so the one set of input checks,
:func:`carry_follower.ros.convert.odometry_to_state`, applies unchanged.
Malformed bytes raise :class:`~carry_follower.ros.convert.Rejected`
(``malformed``).
"""

from __future__ import annotations

import struct
from collections import namedtuple

from ..control.geometry import yaw_to_quaternion
from .convert import Rejected, checked_state, odometry_to_state

#: CDR little-endian encapsulation header (representation id 0x0001).
_ENCAP_LE = b"\x00\x01\x00\x00"
_STAMP = struct.Struct("<iI")
_U32 = struct.Struct("<I")
_POSE = struct.Struct("<7d")
_TWIST = struct.Struct("<6d")
_ZERO36 = bytes(36 * 8)
_COV = struct.Struct("<36d")


def _pad(n: int, align: int) -> int:
    return (-n) % align


def _cdr_string(text: str) -> bytes:
    raw = text.encode("utf-8") + b"\x00"
    return _U32.pack(len(raw)) + raw


class CdrWriter:
    """A message's CDR bytes built part by part, each aligned as CDR wants
    it (offsets counted from after the encapsulation header), for messages
    whose layout varies from one to the next (``MarkerArray``)."""

    def __init__(self) -> None:
        self.parts: list[bytes] = [_ENCAP_LE]
        self.n = 0

    def put(self, data: bytes, align: int = 1) -> None:
        pad = _pad(self.n, align)
        if pad:
            self.parts.append(bytes(pad))
            self.n += pad
        self.parts.append(data)
        self.n += len(data)

    def string(self, text: str) -> None:
        self.put(_cdr_string(text), 4)

    def count(self, n: int) -> None:
        """A sequence's length."""
        self.put(_U32.pack(n), 4)

    def stamp(self, sec: int, nsec: int) -> None:
        self.put(_STAMP.pack(sec, nsec), 4)

    def bytes(self) -> bytes:
        return b"".join(self.parts)


class OdometryEncoder:
    """``nav_msgs/msg/Odometry`` bytes for fixed frame names."""

    def __init__(self, frame_id: str, child_frame_id: str) -> None:
        head = _cdr_string(frame_id)
        head += bytes(_pad(8 + len(head), 4))
        head += _cdr_string(child_frame_id)
        head += bytes(_pad(8 + len(head), 8))
        self._names = head   # follows the 8-byte stamp

    def encode(self, stamp_ns: int, pose, twist) -> bytes:
        """``pose`` = ``[x, y, yaw]``, ``twist`` = ``[v, omega]`` (child
        frame), as :func:`~carry_follower.ros.convert.state_to_odometry`."""
        qx, qy, qz, qw = yaw_to_quaternion(float(pose[2]))
        return b"".join((
            _ENCAP_LE,
            _STAMP.pack(stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000),
            self._names,
            _POSE.pack(float(pose[0]), float(pose[1]), 0.0, qx, qy, qz, qw),
            _ZERO36,
            _TWIST.pack(float(twist[0]), 0.0, 0.0, 0.0, 0.0, float(twist[1])),
            _ZERO36,
        ))


def twist_bytes(v: float, omega: float) -> bytes:
    """``geometry_msgs/msg/Twist`` with ``linear.x`` and ``angular.z``."""
    return _ENCAP_LE + _TWIST.pack(float(v), 0.0, 0.0, 0.0, 0.0, float(omega))


class JointStateEncoder:
    """``sensor_msgs/msg/JointState`` bytes for fixed joint names (empty
    ``frame_id``)."""

    def __init__(self, names) -> None:
        self.n = len(names)
        head = _cdr_string("")
        head += bytes(_pad(8 + len(head), 4))
        head += _U32.pack(self.n)
        for name in names:
            head += bytes(_pad(8 + len(head), 4))
            head += _cdr_string(name)
        self._names = head
        self._count = _U32.pack(self.n)
        self._arr = struct.Struct(f"<{self.n}d")
        # The names are fixed, so is every padding after them: the three
        # arrays (each a count, then its doubles) are one struct.
        fmt, offset = "<", 8 + len(head)
        for _ in range(3):
            pad = _pad(offset, 4)
            fmt += "x" * pad + "I"
            offset += pad + 4
            if self.n:
                pad = _pad(offset, 8)
                fmt += "x" * pad + f"{self.n}d"
                offset += pad + 8 * self.n
        self._arrays = struct.Struct(fmt)

    def _array(self, offset: int, values) -> tuple[bytes, int]:
        pre = bytes(_pad(offset, 4)) + self._count
        offset += len(pre)
        pad8 = bytes(_pad(offset, 8)) if self.n else b""
        body = pre + pad8 + self._arr.pack(*values)
        return body, offset + len(pad8) + 8 * self.n

    def encode(self, stamp_ns: int, position, velocity, effort) -> bytes:
        n = self.n
        if len(position) != n or len(velocity) != n or len(effort) != n:
            raise ValueError(f"JointState of {n} joints: got "
                             f"{len(position)}, {len(velocity)} and "
                             f"{len(effort)} values")
        return b"".join((
            _ENCAP_LE,
            _STAMP.pack(stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000),
            self._names,
            self._arrays.pack(n, *position, n, *velocity, n, *effort)))

    def encode_generic(self, stamp_ns: int, position, velocity,
                       effort) -> bytes:
        """:meth:`encode` array by array (the reference it is tested
        against)."""
        parts = [_ENCAP_LE,
                 _STAMP.pack(stamp_ns // 1_000_000_000,
                             stamp_ns % 1_000_000_000),
                 self._names]
        offset = 8 + len(self._names)
        for values in (position, velocity, effort):
            body, offset = self._array(offset, values)
            parts.append(body)
        return b"".join(parts)


class Float64ArrayEncoder:
    """``std_msgs/msg/Float64MultiArray`` bytes of ``n`` values with a
    fixed layout: one dimension labelled ``label`` (size and stride ``n``),
    or none (``label`` None), ``data_offset`` 0: the controller's torque
    and status at every step (the typed status took 29 us to publish,
    its bytes 6.4 us)."""

    def __init__(self, n: int, label: str | None = None) -> None:
        if n < 1:
            raise ValueError(f"n = {n}: must be >= 1")
        self.n = int(n)
        head = _U32.pack(0 if label is None else 1)
        if label is not None:
            head += _cdr_string(label)
            head += bytes(_pad(len(head), 4))
            head += _U32.pack(self.n) + _U32.pack(self.n)
        head += _U32.pack(0)            # data_offset
        head += _U32.pack(self.n)       # the data's length
        head += bytes(_pad(len(head), 8))
        self._head = _ENCAP_LE + head
        self._data = struct.Struct(f"<{self.n}d")

    def encode(self, values) -> bytes:
        if len(values) != self.n:
            raise ValueError(f"{len(values)} values, expected {self.n}")
        return self._head + self._data.pack(*values)


# -- decoding -----------------------------------------------------------------

class Float64ArrayDecoder:
    """``(label, values)`` from ``std_msgs/msg/Float64MultiArray`` bytes:
    the first dimension's label ("" without one) and the data as a tuple
    of floats; both CDR byte orders.  The readers of the controller's
    status at every step (the carry guard, ``run_scenario``'s collector)
    take it this way instead of as a message object (rclpy's took longer
    to build than the whole record to use).  A message whose bytes up to
    its data equal the last one's (the same publisher, the same layout)
    is read with one ``unpack``; any other is parsed in full.  Malformed
    bytes raise :class:`~carry_follower.ros.convert.Rejected`
    (``malformed``)."""

    def __init__(self) -> None:
        self._head: bytes | None = None
        self._label = ""
        self._data: struct.Struct | None = None

    def decode(self, data) -> tuple[str, tuple]:
        head = self._head
        if head is not None and data[:len(head)] == head:
            fmt = self._data
            if len(data) >= len(head) + fmt.size:
                return self._label, fmt.unpack_from(data, len(head))
        return self._parse(bytes(data))

    def _parse(self, data: bytes) -> tuple[str, tuple]:
        order = {b"\x00\x01": "<", b"\x00\x00": ">"}.get(data[:2])
        if order is None:
            raise Rejected("malformed", "not a CDR encapsulation")
        u32 = struct.Struct(order + "I")
        try:
            (ndim,) = u32.unpack_from(data, 4)
            off = 8
            label = ""
            if ndim > len(data):
                raise Rejected("malformed", "bad dimension count")
            for i in range(ndim):
                off += _pad(off - 4, 4)
                (n,) = u32.unpack_from(data, off)
                end = off + 4 + n
                if n < 1 or end > len(data) or data[end - 1] != 0:
                    raise Rejected("malformed", "bad CDR string")
                if i == 0:
                    label = data[off + 4:end - 1].decode("utf-8")
                off = end + _pad(end - 4, 4) + 8      # size, stride
            off += _pad(off - 4, 4) + 4               # data_offset
            (n,) = u32.unpack_from(data, off)
            off += 4
            off += _pad(off - 4, 8) if n else 0
            fmt = struct.Struct(f"{order}{n}d")
            if off + fmt.size > len(data):
                raise Rejected("malformed", "Float64MultiArray truncated")
            values = fmt.unpack_from(data, off)
        except (struct.error, UnicodeDecodeError) as exc:
            raise Rejected("malformed", str(exc)) from None
        self._head, self._label, self._data = data[:off], label, fmt
        return label, values



def _read_string(data: bytes, offset: int) -> tuple[str, int]:
    offset += _pad(offset - 4, 4)
    (n,) = _U32.unpack_from(data, offset)
    start = offset + 4
    end = start + n
    if n < 1 or end > len(data) or data[end - 1] != 0:
        raise Rejected("malformed", "bad CDR string")
    return data[start:end - 1].decode("utf-8"), end


# Read-only records with the field names of the messages.
_Xyz = namedtuple("Vector3", "x y z")
_Quat = namedtuple("Quaternion", "x y z w")
_Stamp = namedtuple("Time", "sec nanosec")
_Header = namedtuple("Header", "stamp frame_id")
_Pose = namedtuple("Pose", "position orientation")
_Twist = namedtuple("Twist", "linear angular")
_PoseCov = namedtuple("PoseWithCovariance", "pose covariance")
_TwistCov = namedtuple("TwistWithCovariance", "twist covariance")
_Odometry = namedtuple("Odometry", "header child_frame_id pose twist")


def odometry_view(data: bytes):
    """A read-only stand-in for ``nav_msgs/msg/Odometry`` decoded from its
    CDR bytes (every field)."""
    try:
        if data[:2] != b"\x00\x01":
            raise Rejected("malformed", "not little-endian CDR")
        sec, nanosec = _STAMP.unpack_from(data, 4)
        frame_id, off = _read_string(data, 12)
        child, off = _read_string(data, off)
        off += _pad(off - 4, 8)
        px, py, pz, qx, qy, qz, qw = _POSE.unpack_from(data, off)
        t_off = off + 56 + 288
        lx, ly, lz, ax, ay, az = _TWIST.unpack_from(data, t_off)
        pose_cov = _COV.unpack_from(data, off + 56)
        twist_cov = _COV.unpack_from(data, t_off + 48)
    except (struct.error, UnicodeDecodeError, IndexError) as exc:
        raise Rejected("malformed", str(exc)) from None
    return _Odometry(
        _Header(_Stamp(sec, nanosec), frame_id), child,
        _PoseCov(_Pose(_Xyz(px, py, pz), _Quat(qx, qy, qz, qw)), pose_cov),
        _TwistCov(_Twist(_Xyz(lx, ly, lz), _Xyz(ax, ay, az)), twist_cov))


# The little- and big-endian forms of what odometry_state reads: the stamp
# and the first string's length; a string's length; pose (7 d); twist (6 d).
_ODOM_FORMATS = {
    b"\x00\x01": (struct.Struct("<iII"), _U32, _POSE,
                  struct.Struct("<6d")),
    b"\x00\x00": (struct.Struct(">iII"), struct.Struct(">I"),
                  struct.Struct(">7d"), struct.Struct(">6d")),
}
#: Bytes after the pose: its covariance, then the twist and its covariance.
_POSE_COV = 36 * 8
_TWIST_END = 6 * 8 + 36 * 8


def odometry_state(msg, frame_id: str | None = None):
    """:func:`~carry_follower.ros.convert.odometry_to_state` of an Odometry
    given as its CDR bytes (a ``raw=True`` subscription's message) or as a
    message object.

    The bytes are decoded straight into the checked fields (the stamp, the
    frame, the pose and the twist; the covariances are skipped but must be
    there), without the per-message objects a typed subscription or
    :func:`odometry_view` builds: the same result and the same
    :class:`~carry_follower.ros.convert.Rejected` reasons, several times
    faster.  Both CDR byte orders are read."""
    if not isinstance(msg, (bytes, bytearray, memoryview)):
        return odometry_to_state(msg, frame_id)
    data = msg
    try:
        head, u32, pose, twist = _ODOM_FORMATS[bytes(data[:2])]
    except KeyError:
        raise Rejected("malformed", "not a CDR encapsulation") from None
    try:
        sec, nanosec, n = head.unpack_from(data, 4)
        end = 16 + n
        if n < 1 or end > len(data) or data[end - 1] != 0:
            raise Rejected("malformed", "bad CDR string")
        frame = bytes(data[16:end - 1]).decode("utf-8")
        off = end + (-(end - 4)) % 4
        (n,) = u32.unpack_from(data, off)
        end = off + 4 + n
        if n < 1 or end > len(data) or data[end - 1] != 0:
            raise Rejected("malformed", "bad CDR string")
        off = end + (-(end - 4)) % 8
        px, py, pz, qx, qy, qz, qw = pose.unpack_from(data, off)
        off += 56 + _POSE_COV
        vx, vy, _, _, _, wz = twist.unpack_from(data, off)
        if off + _TWIST_END > len(data):
            raise Rejected("malformed", "Odometry truncated")
    except (struct.error, UnicodeDecodeError) as exc:
        raise Rejected("malformed", str(exc)) from None
    return checked_state(frame, sec, nanosec, px, py, pz, qx, qy, qz, qw,
                         vx, vy, wz, frame_id)


__all__ = ["OdometryEncoder", "JointStateEncoder", "Float64ArrayEncoder",
           "Float64ArrayDecoder", "twist_bytes", "odometry_state",
           "odometry_view"]
