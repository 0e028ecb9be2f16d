"""What the controller shows in RViz / Foxglove each step (ROS-free).

:func:`step_markers` turns one control step into plain marker
descriptions (:class:`MarkerSpec`); ``follower_controller`` converts them
to a ``visualization_msgs/MarkerArray`` (:mod:`carry_follower.ros.markers`).
Three kinds, one namespace each:

* ``band``: rings of radius ``D_min``, ``D^d`` and ``D_max`` around the
  leader (ids 0, 1, 2), drawn as closed line strips whose points are
  relative to the ring's pose (the leader's position), so the points of a
  ring only change with the band;
* ``predicted``: the follower's (id 0) and the leader's (id 1) predicted
  positions over the horizon, each starting at the robot's current
  position; the follower's is deleted when the step has no plan (QP
  failed);
* ``distance``: the current D as text above the midpoint between the
  robots (id 0), coloured by its margin to the nearer band edge.

:func:`MarkerThrottle` decides which steps publish (a rate in Hz on the
node's clock, so a lockstep run marks the same steps every time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

#: Namespaces of the three kinds.
NS_BAND, NS_PREDICTED, NS_DISTANCE = "band", "predicted", "distance"
KINDS = (NS_BAND, NS_PREDICTED, NS_DISTANCE)

#: RGBA colours.
RING_COLORS = {"d_min": (0.9, 0.2, 0.2, 0.8), "d_des": (0.2, 0.8, 0.2, 0.8),
               "d_max": (0.9, 0.2, 0.2, 0.8)}
FOLLOWER_PATH_COLOR = (0.2, 0.5, 1.0, 1.0)
LEADER_PATH_COLOR = (1.0, 0.6, 0.1, 1.0)
GOOD, TIGHT, OUTSIDE = (0.1, 0.8, 0.1, 1.0), (1.0, 0.75, 0.0, 1.0), \
    (0.95, 0.1, 0.1, 1.0)

#: Line widths and text height [m].
RING_WIDTH, PATH_WIDTH, TEXT_HEIGHT = 0.01, 0.02, 0.06
#: Height of the text above the ground [m].
TEXT_Z = 0.25


@dataclass(frozen=True)
class MarkerSpec:
    """One marker: ``kind`` is ``line_strip`` or ``text``; ``delete``
    removes the marker ``(ns, id)``.  ``points`` (N, 3) are relative to
    ``position``."""

    ns: str
    id: int
    kind: str
    position: tuple = (0.0, 0.0, 0.0)
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    color: tuple = (1.0, 1.0, 1.0, 1.0)
    width: float = 0.01
    text: str = ""
    delete: bool = False


@lru_cache(maxsize=16)
def ring_points(radius: float, segments: int = 64) -> np.ndarray:
    """A closed circle of ``radius`` about the origin, (segments + 1, 3);
    the same array object for the same arguments (nodes cache its
    message form by identity)."""
    a = np.linspace(0.0, 2.0 * math.pi, segments + 1)
    pts = np.column_stack((radius * np.cos(a), radius * np.sin(a),
                           np.zeros_like(a)))
    pts[-1] = pts[0]  # exactly closed
    pts.flags.writeable = False
    return pts


def margin_color(distance: float, d_min: float, d_max: float) -> tuple:
    """Green with at least half the half-band to spare, amber inside the
    band with less, red outside (or D unknown)."""
    if not math.isfinite(distance):
        return OUTSIDE
    m = min(distance - d_min, d_max - distance)
    half = 0.5 * (d_max - d_min)
    if m < 0.0:
        return OUTSIDE
    return GOOD if m >= 0.5 * half else TIGHT


def distance_text(distance: float, d_min: float, d_max: float) -> str:
    if not math.isfinite(distance):
        return "D = ?"
    m = min(distance - d_min, d_max - distance)
    return f"D = {distance:.3f} m ({m * 1e3:+.0f} mm)"


def _path(start_xy, pred) -> np.ndarray | None:
    pred = np.asarray(pred, dtype=float).reshape(-1, 2)
    pts = np.vstack((np.asarray(start_xy, dtype=float)[:2], pred))
    if not np.all(np.isfinite(pts)):
        return None
    return np.column_stack((pts, np.zeros(len(pts))))


def step_markers(leader_xy, follower_xy, band: tuple[float, float, float],
                 distance: float, follower_pred=None, leader_pred=None,
                 segments: int = 64) -> list[MarkerSpec]:
    """The markers of one step.  ``band`` is ``(D_min, D^d, D_max)``;
    ``follower_pred`` / ``leader_pred`` (N, 2) are the step result's
    predictions (None or NaN: that path is deleted)."""
    d_min, d_des, d_max = (float(x) for x in band)
    lx, ly = float(leader_xy[0]), float(leader_xy[1])
    fx, fy = float(follower_xy[0]), float(follower_xy[1])
    out = [MarkerSpec(NS_BAND, i, "line_strip", position=(lx, ly, 0.0),
                      points=ring_points(r, segments), color=RING_COLORS[k],
                      width=RING_WIDTH)
           for i, (k, r) in enumerate((("d_min", d_min), ("d_des", d_des),
                                       ("d_max", d_max)))]
    for i, (start, pred, color) in enumerate((
            ((fx, fy), follower_pred, FOLLOWER_PATH_COLOR),
            ((lx, ly), leader_pred, LEADER_PATH_COLOR))):
        pts = None if pred is None else _path(start, pred)
        if pts is None:
            out.append(MarkerSpec(NS_PREDICTED, i, "line_strip",
                                  delete=True))
        else:
            out.append(MarkerSpec(NS_PREDICTED, i, "line_strip",
                                  points=pts, color=color,
                                  width=PATH_WIDTH))
    out.append(MarkerSpec(
        NS_DISTANCE, 0, "text",
        position=(0.5 * (lx + fx), 0.5 * (ly + fy), TEXT_Z),
        color=margin_color(distance, d_min, d_max), width=TEXT_HEIGHT,
        text=distance_text(distance, d_min, d_max)))
    return out


class MarkerThrottle:
    """Publish markers at most ``rate_hz`` (0: never) on the node's clock:
    a step is marked when at least one period (less half a control
    period, so 10 Hz at 20 Hz control marks every second step exactly)
    has passed since the last marked one."""

    def __init__(self, rate_hz: float, ts: float):
        if not (math.isfinite(rate_hz) and rate_hz >= 0.0):
            raise ValueError(f"markers_rate = {rate_hz!r}: must be >= 0")
        self.period_ns = (int(round(1e9 / rate_hz - 0.5e9 * ts))
                          if rate_hz > 0.0 else None)
        self.last_ns: int | None = None

    def due(self, now_ns: int) -> bool:
        if self.period_ns is None:
            return False
        if self.last_ns is None or now_ns - self.last_ns >= self.period_ns \
                or now_ns < self.last_ns:
            self.last_ns = now_ns
            return True
        return False
