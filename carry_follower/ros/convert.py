"""Messages <-> arrays, with the input checks every node applies.

A message that fails a check raises :class:`Rejected` with a short reason;
the node logs a throttled warning, counts it by reason, and never passes it
to the core.
"""

from __future__ import annotations

import math

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from std_msgs.msg import Float64MultiArray

from ..control.geometry import quaternion_to_yaw, yaw_to_quaternion

#: A quaternion whose norm differs from 1 by more than this is rejected.
QUAT_NORM_TOL = 1e-3

#: Odometry beyond these magnitudes is no robot's state but a corrupted
#: message: rejected (``out_of_range``).  Far larger than any drive here
#: (a 1000 km frame, 100 m/s, 100 rad/s), and far below where the QP's
#: data stops being representable (near 1e20, OSQP refuses the update).
MAX_ABS_POSITION = 1e6   # [m]
MAX_ABS_SPEED = 1e2      # [m/s]
MAX_ABS_RATE = 1e2       # [rad/s]


class Rejected(ValueError):
    """An input message failed a check; ``reason`` is a counter key."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def stamp_to_ns(stamp: Time) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def _finite(*values) -> bool:
    return all(math.isfinite(v) for v in values)


def odometry_to_state(msg: Odometry, frame_id: str | None = None):
    """``(stamp_ns, pose [x, y, yaw], twist [v, omega])`` of a checked
    Odometry; the twist is read in the child frame (``linear.x``,
    ``angular.z``), as diff_drive_controller publishes it."""
    p = msg.pose.pose.position
    q = msg.pose.pose.orientation
    tw = msg.twist.twist
    return checked_state(msg.header.frame_id, msg.header.stamp.sec,
                         msg.header.stamp.nanosec, p.x, p.y, p.z,
                         q.x, q.y, q.z, q.w, tw.linear.x, tw.linear.y,
                         tw.angular.z, frame_id)


def checked_state(frame: str, sec: int, nanosec: int, px: float, py: float,
                  pz: float, qx: float, qy: float, qz: float, qw: float,
                  vx: float, vy: float, wz: float,
                  frame_id: str | None = None):
    """The checks of :func:`odometry_to_state` on the fields it reads
    (the one set of input checks, whatever decoded the message)."""
    if frame_id is not None and frame != frame_id:
        raise Rejected("wrong_frame", f"frame_id '{frame}', "
                                      f"expected '{frame_id}'")
    if nanosec >= 1_000_000_000:
        raise Rejected("bad_stamp", f"nanosec {nanosec} >= 1e9")
    # A finite sum means every term is finite (a NaN or an Inf makes it
    # NaN or Inf); only a sum that is not (NaN/Inf, or finite values
    # overflowing) needs the check value by value.
    if not math.isfinite(px + py + pz + qx + qy + qz + qw + vx + vy + wz) \
            and not _finite(px, py, pz, qx, qy, qz, qw, vx, vy, wz):
        raise Rejected("non_finite", "pose or twist has NaN/Inf")
    norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if abs(norm - 1.0) > QUAT_NORM_TOL:
        raise Rejected("bad_quaternion", f"|q| = {norm:.6g}")
    if max(abs(px), abs(py), abs(pz)) > MAX_ABS_POSITION:
        raise Rejected("out_of_range", f"position ({px:.3g}, {py:.3g}, "
                                       f"{pz:.3g}) beyond "
                                       f"{MAX_ABS_POSITION:g} m")
    if max(abs(vx), abs(vy)) > MAX_ABS_SPEED or abs(wz) > MAX_ABS_RATE:
        raise Rejected("out_of_range", f"twist ({vx:.3g}, {vy:.3g}, "
                                       f"{wz:.3g}) beyond "
                                       f"{MAX_ABS_SPEED:g} m/s, "
                                       f"{MAX_ABS_RATE:g} rad/s")
    yaw = quaternion_to_yaw(qx, qy, qz, qw)
    return (int(sec) * 1_000_000_000 + int(nanosec), np.array([px, py, yaw]),
            np.array([vx, wz]))


def state_to_odometry(stamp_ns: int, frame_id: str, child_frame_id: str,
                      pose, twist) -> Odometry:
    msg = Odometry()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    msg.pose.pose.position.x = float(pose[0])
    msg.pose.pose.position.y = float(pose[1])
    qx, qy, qz, qw = yaw_to_quaternion(float(pose[2]))
    o = msg.pose.pose.orientation
    o.x, o.y, o.z, o.w = qx, qy, qz, qw
    msg.twist.twist.linear.x = float(twist[0])
    msg.twist.twist.angular.z = float(twist[1])
    return msg


def twist_to_cmd(msg: Twist) -> tuple[float, float]:
    if not _finite(msg.linear.x, msg.linear.y, msg.linear.z, msg.angular.x,
                   msg.angular.y, msg.angular.z):
        raise Rejected("non_finite", "Twist has NaN/Inf")
    return float(msg.linear.x), float(msg.angular.z)


def cmd_to_twist(v: float, omega: float) -> Twist:
    t = Twist()
    t.linear.x = float(v)
    t.angular.z = float(omega)
    return t


def wheel_order(wheel_joints, left: str, right: str) -> tuple[int, int]:
    """Indices of the right and left wheel in ``wheel_joints``."""
    joints = list(wheel_joints)
    for name in (left, right):
        if joints.count(name) != 1:
            raise ValueError(f"wheel_joints = {joints}: must name "
                             f"'{name}' exactly once")
    if len(joints) != 2:
        raise ValueError(f"wheel_joints = {joints}: must have 2 joints")
    return joints.index(right), joints.index(left)


def msg_to_torques(msg: Float64MultiArray, order: tuple[int, int]):
    data = list(msg.data)
    if len(data) != 2:
        raise Rejected("wrong_length", f"{len(data)} values, expected 2")
    if not _finite(*data):
        raise Rejected("non_finite", "torque has NaN/Inf")
    return np.array([data[order[0]], data[order[1]]])
