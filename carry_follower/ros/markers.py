"""``visualization_msgs/MarkerArray`` from :mod:`carry_follower.io.markers`.

The rings' points depend on the band only: their ``geometry_msgs/Point``
lists are built once per ring array and reused (the message setter still
checks them, which is cheap beside building them).
"""

from __future__ import annotations

from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from ..io.markers import MarkerSpec
from .convert import ns_to_stamp

_KIND = {"line_strip": Marker.LINE_STRIP, "text": Marker.TEXT_VIEW_FACING}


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

    def to_msg(self, specs, stamp_ns: int) -> MarkerArray:
        stamp = ns_to_stamp(stamp_ns)
        return MarkerArray(markers=[self.marker(s, stamp) for s in specs])

    def delete_all(self, stamp_ns: int) -> MarkerArray:
        m = Marker(action=Marker.DELETEALL)
        m.header.frame_id = self.frame_id
        m.header.stamp = ns_to_stamp(stamp_ns)
        return MarkerArray(markers=[m])
