"""Small planar-geometry helpers shared by the core and the nodes."""

from __future__ import annotations

import math

import numpy as np


def wrap_angle(a: float) -> float:
    """Wrap to ``[-pi, pi)``."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def yaw_to_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """``(x, y, z, w)`` of a rotation by ``yaw`` about +z (REP-103)."""
    return (0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw))


def quaternion_to_yaw(x: float, y: float, z: float, w: float) -> float:
    """Yaw of a unit quaternion (its rotation projected on the plane)."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def odometry_roundtrip(pose: np.ndarray) -> np.ndarray:
    """The pose as a consumer of ``nav_msgs/Odometry`` sees it.

    Odometry carries the heading as a quaternion; the core simulator passes
    its measured poses through the same conversion as the controller node,
    so that the in-process ROS run and the core run see identical numbers.
    """
    x, y, th = pose
    return np.array([x, y, quaternion_to_yaw(*yaw_to_quaternion(th))])


def tangent_points(p: np.ndarray, c: np.ndarray, r: float):
    """The two points where lines from ``p`` touch the circle (``c``, ``r``).

    Returns ``(left, right)`` as seen from ``p`` looking at ``c`` (``left`` is
    counter-clockwise of the direction to ``c``), or ``None`` when ``p`` is
    inside or on the circle (no tangent exists).
    """
    d_vec = np.asarray(p, float) - np.asarray(c, float)
    d = math.hypot(d_vec[0], d_vec[1])
    if not d > r:
        return None
    u = d_vec / d
    beta = math.acos(r / d)
    out = []
    for sgn in (1.0, -1.0):
        cb, sb = math.cos(sgn * beta), math.sin(sgn * beta)
        rot = np.array([cb * u[0] - sb * u[1], sb * u[0] + cb * u[1]])
        out.append(np.asarray(c, float) + r * rot)
    to_c = -d_vec
    a, b = out

    def cross(q):
        w = q - np.asarray(p, float)
        return to_c[0] * w[1] - to_c[1] * w[0]
    return (a, b) if cross(a) > 0 else (b, a)
