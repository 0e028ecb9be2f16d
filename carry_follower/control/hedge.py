"""A distance target that hedges against the leader's next command.

The predictive band predicts the leader holding (or ramping) its twist; it
cannot see a reversal coming.  What a causal follower can do against one is
to stand, before it, where the distance the reversal forces still fits in
the band.  Along the line between the robots, a step of the leader's speed
from ``v0`` to ``v1`` (ramped at the leader's acceleration limit, seen one
sample late, answered at full torque) changes ``D`` by at least
``e(v0, v1)`` (``analysis/feasibility.py`` derives it; the same physics
here, on a time grid).  With the leader's speed along its heading ``v_l``
and ``c = cos(theta_l - psi)`` (``psi`` the bearing from the follower to
the leader), the extreme commands ``v = +-V`` (``V``:
``controller.hedge_speed``) change the speed along the line from ``v_l c``
to ``+-V c``; every command in between forces less.  So ``D`` absorbs every
admissible step when

    D_min + margin - e_low <= D <= D_max - margin - e_high,

``e_low <= 0 <= e_high`` the extremes of the two steps.  The target is
``D^d`` clipped into that interval (the midpoint if it is empty), and clipped
into the band: on the wide band, or with the leader slow, it is ``D^d``
itself; on the tight band with the leader driving away at 0.5 m/s it moves
up by what a full reversal would take.
"""

from __future__ import annotations

import math

import numpy as np

from .model import DiffDriveModel

#: the time grid of the excursion integral: step and length [s]
GRID_DT = 5e-4
GRID_END = 1.5
#: the narrowest hedged band [m]: where no distance absorbs both steps, the
#: band of this width about the middle of the two requirements
MIN_WIDTH = 0.01
#: the least |cos| of the follower's heading to the line it is credited with
#: (sideways it turns first; the excursion does not model the turn)
FACING_MIN = 0.5


class HedgedTarget:
    """The distance target for one controller's model and limits."""

    def __init__(self, model: DiffDriveModel, ts: float, speed: float,
                 margin: float, leader_accel: float, torque_min: float,
                 torque_max: float):
        self.speed = float(speed)
        self.margin = float(margin)
        self.accel = float(leader_accel)
        self.a1, self.b1 = model.a1, model.b1
        self.sigma = (2.0 * torque_min, 2.0 * torque_max)
        self.ts = float(ts)
        n = int(round(GRID_END / GRID_DT))
        self.t = np.arange(1, n + 1) * GRID_DT
        # the follower's speed after it reacts (one sample late), per unit
        # of (v0 - v_inf): e^{a1 (t - ts)}
        late = self.t - self.ts
        self._react = late > 0.0
        self._decay = np.where(self._react, np.exp(self.a1 * np.maximum(
            late, 0.0)), 1.0)

    def excursion(self, v0: float, v1: float, along: float,
                  facing: float = 1.0) -> float:
        """The least change of D [m] (signed) when the leader's speed along
        the line steps ``v0 -> v1`` at ``|along| * accel`` and the follower,
        matched at ``v0``, answers one sample later at full torque.
        ``facing``: |cos| of the follower's heading to the line (its speed
        and acceleration along the line are that fraction of its own; at
        least :data:`FACING_MIN`)."""
        if v1 == v0:
            return 0.0
        up = v1 > v0
        sigma = self.sigma[1] if up else self.sigma[0]
        v_inf = -self.b1 * sigma / self.a1 if self.a1 != 0.0 else math.copysign(
            math.inf, sigma)
        v_inf *= max(abs(facing), FACING_MIN)
        rate = self.accel * max(abs(along), 1e-6)
        sg = 1.0 if up else -1.0
        vl = v0 + sg * np.minimum(rate * self.t, abs(v1 - v0))
        vf = np.where(self._react, v_inf + (v0 - v_inf) * self._decay, v0)
        gap = np.cumsum(vl - vf) * GRID_DT
        return float(gap.max() if up else gap.min())

    def band(self, d_min: float, d_max: float, leader_pose, leader_twist,
             follower_pose) -> tuple[float, float]:
        """The distances from which every step of the leader's speed to
        ``+-speed`` is absorbable: ``[D_min + margin - e_low, D_max - margin
        - e_high]``; where that is narrower than :data:`MIN_WIDTH` (or
        empty), that width about its middle, within the band."""
        return self.band_at(d_min, d_max, leader_pose[0], leader_pose[1],
                            leader_pose[2], leader_twist[0],
                            follower_pose[0], follower_pose[1],
                            follower_pose[2])

    def band_at(self, d_min, d_max, lx, ly, lth, lv, fx, fy, fth
                ) -> tuple[float, float]:
        """:meth:`band` for the leader at ``(lx, ly)`` heading ``lth`` at
        speed ``lv`` and the follower at ``(fx, fy)`` heading ``fth``."""
        dx = float(lx) - float(fx)
        dy = float(ly) - float(fy)
        if math.hypot(dx, dy) < 1e-9:
            return d_min, d_max
        psi = math.atan2(dy, dx)
        c = math.cos(float(lth) - psi)
        f = math.cos(psi - float(fth))
        v0 = float(lv) * c
        e = (self.excursion(v0, self.speed * c, c, f),
             self.excursion(v0, -self.speed * c, c, f))
        lo = d_min + self.margin - min(0.0, *e)
        hi = d_max - self.margin - max(0.0, *e)
        if hi - lo < MIN_WIDTH:
            mid = min(max(0.5 * (lo + hi), d_min), d_max)
            lo, hi = mid - 0.5 * MIN_WIDTH, mid + 0.5 * MIN_WIDTH
        return max(lo, d_min), min(hi, d_max)

    def band_ahead(self, d_min: float, d_max: float, leader_pose,
                   leader_twist, times, leader_xy, follower_xy,
                   follower_heading, probes: int = 3):
        """:meth:`band` along a prediction: at ``probes`` of the instants
        ``times`` (the first, the last, evenly between), with the leader at
        ``leader_xy`` heading ``theta_l + omega_l t`` (its twist held) and
        the follower at ``follower_xy`` heading ``follower_heading``;
        linear in time between them.  ``(lo, hi)``, each ``(N,)``."""
        n = len(times)
        idx = np.unique(np.linspace(0, n - 1, probes).round().astype(int))
        lo = np.empty(idx.size)
        hi = np.empty(idx.size)
        th0, v, w = (float(leader_pose[2]), float(leader_twist[0]),
                     float(leader_twist[1]))
        for j, k in enumerate(idx):
            lo[j], hi[j] = self.band_at(
                d_min, d_max, leader_xy[k, 0], leader_xy[k, 1],
                th0 + w * times[k], v, follower_xy[k, 0], follower_xy[k, 1],
                follower_heading[k])
        t = np.asarray(times)[idx]
        return np.interp(times, t, lo), np.interp(times, t, hi)

    def target(self, d_des: float, d_min: float, d_max: float,
               leader_pose, leader_twist, follower_pose) -> float:
        """``D^d`` moved (as little as it takes) to where every step of the
        leader's speed to ``+-speed`` is absorbable, within the band."""
        lo, hi = self.band(d_min, d_max, leader_pose, leader_twist,
                           follower_pose)
        return min(max(d_des, lo), hi)
