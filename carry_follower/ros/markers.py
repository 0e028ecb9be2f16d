"""``visualization_msgs/MarkerArray`` from :mod:`carry_follower.io.markers`.

The rings' points depend on the band only: their ``geometry_msgs/Point``
lists are built once per ring array and reused (the message setter still
checks them, which is cheap beside building them).

:meth:`MarkerConverter.to_cdr` writes the same message as CDR bytes
(XCDR1, little endian, as rmw_fastrtps does) for ``Publisher.publish``:
building the ~400 ``Point`` objects and converting them took ~1 ms per
array, more than the controller's QP; the points go out as one numpy
buffer.  ``test/test_markers.py`` holds it against rclpy's serialization
of :meth:`MarkerConverter.to_msg`: the same length, and the same message
read back (rclpy leaves its alignment padding unset, so only those bytes
may differ).
"""

from __future__ import annotations

import struct

import numpy as np

from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from ..io.markers import MarkerSpec
from .cdr import CdrWriter
from .convert import ns_to_stamp

_KIND = {"line_strip": Marker.LINE_STRIP, "text": Marker.TEXT_VIEW_FACING}

_IDS = struct.Struct("<iii")
_POSE_SCALE = struct.Struct("<10d")
#: color (4 float32), lifetime (0 s, 0 ns), frame_locked (false)
_COLOR_LIFE = struct.Struct("<4f2i?")


class MarkerConverter:
    """Converts step markers to messages in ``frame_id``."""

    def __init__(self, frame_id: str):
        self.frame_id = frame_id
        self._points: dict[int, tuple] = {}

    def _point_list(self, pts) -> list:
        if not pts.flags.writeable:
            # A cached ring: the same array object every step.
            hit = self._points.get(id(pts))
            if hit is not None and hit[0] is pts:
                return hit[1]
            out = [Point(x=float(x), y=float(y), z=float(z))
                   for x, y, z in pts]
            self._points[id(pts)] = (pts, out)
            return out
        return [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in pts]

    def marker(self, spec: MarkerSpec, stamp) -> Marker:
        m = Marker(ns=spec.ns, id=spec.id)
        m.header.frame_id = self.frame_id
        m.header.stamp = stamp
        if spec.delete:
            m.action = Marker.DELETE
            return m
        m.type = _KIND[spec.kind]
        m.action = Marker.ADD
        m.pose.position.x, m.pose.position.y, m.pose.position.z = (
            float(v) for v in spec.position)
        m.pose.orientation.w = 1.0
        r, g, b, a = spec.color
        m.color = ColorRGBA(r=float(r), g=float(g), b=float(b), a=float(a))
        if spec.kind == "text":
            m.scale.z = float(spec.width)
            m.text = spec.text
        else:
            m.scale.x = float(spec.width)
            m.points = self._point_list(spec.points)
        return m

    def _marker_cdr(self, w: CdrWriter, spec: MarkerSpec, sec: int,
                    nsec: int) -> None:
        w.stamp(sec, nsec)
        w.string(self.frame_id)
        w.string(spec.ns)
        if spec.delete:
            kind, action = 0, Marker.DELETE
        else:
            kind, action = _KIND[spec.kind], Marker.ADD
        w.put(_IDS.pack(spec.id, kind, action), 4)
        if spec.delete:
            # a Quaternion's w defaults to 1
            pos, scale, color = (0.0, 0.0, 0.0), (0.0,) * 3, (0.0,) * 4
        else:
            pos = spec.position
            width = float(spec.width)
            scale = (0.0, 0.0, width) if spec.kind == "text" else \
                (width, 0.0, 0.0)
            color = spec.color
        w.put(_POSE_SCALE.pack(float(pos[0]), float(pos[1]), float(pos[2]),
                               0.0, 0.0, 0.0, 1.0, *scale), 8)
        w.put(_COLOR_LIFE.pack(*(float(c) for c in color), 0, 0, False), 4)
        pts = None if spec.delete or spec.kind == "text" else spec.points
        if pts is not None and len(pts):
            w.count(len(pts))
            w.put(np.ascontiguousarray(pts, dtype="<f8").tobytes(), 8)
        else:
            w.count(0)
        w.count(0)                   # colors
        w.string("")                 # texture_resource
        w.stamp(0, 0)                # texture: header
        w.string("")
        w.string("")                 # format
        w.count(0)                   # data
        w.count(0)                   # uv_coordinates
        w.string(spec.text if not spec.delete and spec.kind == "text"
                 else "")
        w.string("")                 # mesh_resource
        w.string("")                 # mesh_file: filename
        w.count(0)                   # data
        w.put(b"\x00")               # mesh_use_embedded_materials

    def to_cdr(self, specs, stamp_ns: int) -> bytes:
        """:meth:`to_msg` as the CDR bytes rmw_fastrtps would send."""
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        w = CdrWriter()
        w.count(len(specs))
        for spec in specs:
            self._marker_cdr(w, spec, sec, nsec)
        return w.bytes()

    def to_msg(self, specs, stamp_ns: int) -> MarkerArray:
        stamp = ns_to_stamp(stamp_ns)
        return MarkerArray(markers=[self.marker(s, stamp) for s in specs])

    def delete_all(self, stamp_ns: int) -> MarkerArray:
        m = Marker(action=Marker.DELETEALL)
        m.header.frame_id = self.frame_id
        m.header.stamp = ns_to_stamp(stamp_ns)
        return MarkerArray(markers=[m])
