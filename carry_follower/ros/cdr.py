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

from ..geometry import yaw_to_quaternion
from .convert import Rejected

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

    def _array(self, offset: int, values) -> tuple[bytes, int]:
        pre = bytes(_pad(offset, 4)) + self._count
        offset += len(pre)
        pad8 = bytes(_pad(offset, 8)) if self.n else b""
        body = pre + pad8 + self._arr.pack(*values)
        return body, offset + len(pad8) + 8 * self.n

    def encode(self, stamp_ns: int, position, velocity, effort) -> bytes:
        parts = [_ENCAP_LE,
                 _STAMP.pack(stamp_ns // 1_000_000_000,
                             stamp_ns % 1_000_000_000),
                 self._names]
        offset = 8 + len(self._names)
        for values in (position, velocity, effort):
            body, offset = self._array(offset, values)
            parts.append(body)
        return b"".join(parts)


# -- decoding -----------------------------------------------------------------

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


__all__ = ["OdometryEncoder", "JointStateEncoder", "twist_bytes",
           "odometry_view"]
