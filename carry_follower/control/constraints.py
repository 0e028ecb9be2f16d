"""The distance band turned into bounds on the follower's (v, omega).

Mode ``paper`` follows eqs. 14-21 of the paper.  The text leaves choices
open; each is made here explicitly, in the direction the paper's own sentences
state, and listed in docs/paper.md ("Paper mode: the choices made"):

1. *D* in eqs. 16-19 is the distance from the follower to the **predicted**
   leader position (eq. 14), as eq. 16's first line writes it.
2. ``P1`` is the point of the segment follower -> predicted leader at distance
   ``D - D_min`` from the follower (the smaller root of eq. 16); the length is
   signed, so inside C1 ``v_fmax = (D - D_min)/T_s < 0``: the follower must
   back away.
3. ``P'`` / ``P''`` are the tangent points of the lines from the follower to
   C1, ``P'`` counter-clockwise (left) of the leader direction.  ``P2`` /
   ``P3`` are where those lines meet C2.  Eq. 18 has two roots; ``v_fmin``
   uses the root that makes the paper's sentence true along that line:
   the **signed** distance ``L - sqrt(D_max^2 - D_min^2)`` with
   ``L = sqrt(D^2 - D_min^2)`` the tangent length.  It is negative inside C2
   (the follower may reverse that far) and positive outside (it must advance).
   Read unsigned, eq. 19 gives ``v_fmin > v_fmax`` for every in-band state.
4. Eq. 21's ``arctan`` of a slope is the angle of a *line* (mod pi); the
   representative taken is the one pointing towards C1.  The angles are
   measured from the wrapped leader bearing ``delta``, i.e.
   ``theta_max = delta + gamma`` and ``theta_min = delta - gamma`` with
   ``gamma = asin(D_min/D)`` the half-angle of the cone the tangents bound, so
   that ``omega_fmin <= omega_fmax`` always holds.
5. Inside or on C1 no tangent exists: ``gamma = pi/2`` (the limit of the
   cone) and ``v_fmin = (D - D_max)/T_s`` (the radial form of the sentence).
   At ``D = 0`` the bearing is undefined and the follower's heading is used.
6. The bounds are intersected with the motor limits ``|v| <= v_max``,
   ``|omega| <= omega_max`` (the "physical constraints" of section IV-B).
   Where the result is empty the QP's slack decides (see ``qp.py``).

What the construction cannot promise is shown in ``test/test_constraints.py``
(``test_paper_vmin_breaks_its_promise``): with the follower facing the
leader, reversing at ``v_fmin`` ends outside C2.

Mode ``none`` keeps the motor limits only: the unconstrained baseline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .geometry import tangent_points, wrap_angle

_NAN2 = (math.nan, math.nan)


@dataclass(frozen=True)
class Bounds:
    """Bounds on ``z = [v, omega]`` for every predicted step of the horizon.

    ``lower`` and ``upper`` have shape ``(H_p, 2)``.  ``geometry`` holds the
    construction that produced them (``None`` in mode ``none``).
    """

    lower: np.ndarray
    upper: np.ndarray
    geometry: "PaperGeometry | None" = None

    @property
    def v_min(self) -> float:
        return float(self.lower[0, 0])

    @property
    def v_max(self) -> float:
        return float(self.upper[0, 0])

    @property
    def omega_min(self) -> float:
        return float(self.lower[0, 1])

    @property
    def omega_max(self) -> float:
        return float(self.upper[0, 1])

    @property
    def contradictory(self) -> bool:
        return bool(np.any(self.lower > self.upper))


@dataclass(frozen=True)
class PaperGeometry:
    """The points and values of eqs. 14-21 (NaN where undefined)."""

    leader_pred: tuple[float, float, float]
    d_pred: float
    case: str  # 'inside_c1', 'band', 'outside_c2'
    p1: tuple[float, float]
    p_left: tuple[float, float] = _NAN2    # P'
    p_right: tuple[float, float] = _NAN2   # P''
    p2: tuple[float, float] = _NAN2
    p3: tuple[float, float] = _NAN2
    gamma: float = math.nan
    delta: float = math.nan
    v_fmin: float = math.nan
    v_fmax: float = math.nan
    omega_fmin: float = math.nan
    omega_fmax: float = math.nan
    extras: dict = field(default_factory=dict)


def predict_leader(leader_pose: np.ndarray, leader_twist: np.ndarray,
                   ts: float) -> tuple[float, float, float]:
    """Eq. 14: the leader pose one sample ahead (Euler step)."""
    xl, yl, thl = (float(a) for a in leader_pose)
    vl, wl = float(leader_twist[0]), float(leader_twist[1])
    return (xl + vl * math.cos(thl) * ts, yl + vl * math.sin(thl) * ts,
            thl + wl * ts)


def paper_geometry(leader_pose: np.ndarray, leader_twist: np.ndarray,
                   follower_pose: np.ndarray, d_min: float, d_max: float,
                   ts: float) -> PaperGeometry:
    """Eqs. 14-21 with the choices listed in the module docstring."""
    lp = predict_leader(leader_pose, leader_twist, ts)
    c = np.array(lp[:2])
    pf = np.array([float(follower_pose[0]), float(follower_pose[1])])
    thf = float(follower_pose[2])
    to_c = c - pf
    d = math.hypot(to_c[0], to_c[1])
    if d > 0.0:
        u_hat = to_c / d
        psi = math.atan2(to_c[1], to_c[0])
    else:
        u_hat = np.array([math.cos(thf), math.sin(thf)])
        psi = thf
    delta = wrap_angle(psi - thf)
    p1 = pf + (d - d_min) * u_hat
    v_fmax = (d - d_min) / ts
    tang = tangent_points(pf, c, d_min)
    if tang is None:
        case = "inside_c1"
        gamma = math.pi / 2.0
        v_fmin = (d - d_max) / ts
        p_left = p_right = p2 = p3 = _NAN2
    else:
        case = "band" if d <= d_max else "outside_c2"
        p_l, p_r = tang
        gamma = math.asin(d_min / d)
        tan_len = math.sqrt(max(d * d - d_min * d_min, 0.0))
        s_near = tan_len - math.sqrt(d_max * d_max - d_min * d_min)
        t_l = (p_l - pf) / tan_len
        t_r = (p_r - pf) / tan_len
        p2v = pf + s_near * t_l
        p3v = pf + s_near * t_r
        v_fmin = s_near / ts
        p_left, p_right = tuple(p_l), tuple(p_r)
        p2, p3 = tuple(p2v), tuple(p3v)
    return PaperGeometry(
        leader_pred=lp, d_pred=d, case=case, p1=tuple(p1), p_left=p_left,
        p_right=p_right, p2=p2, p3=p3, gamma=gamma, delta=delta,
        v_fmin=v_fmin, v_fmax=v_fmax,
        omega_fmin=(delta - gamma) / ts, omega_fmax=(delta + gamma) / ts)


def motor_bounds(v_max: float, omega_max: float, horizon: int) -> Bounds:
    """Mode ``none``: the motor limits alone."""
    lo = np.tile([-v_max, -omega_max], (horizon, 1)).astype(float)
    return Bounds(lower=lo, upper=-lo)


def compute_bounds(mode: str, leader_pose, leader_twist, follower_pose,
                   d_min: float, d_max: float, ts: float, horizon: int,
                   v_max: float, omega_max: float) -> Bounds:
    """Bounds for the whole horizon in the given constraint mode."""
    if mode == "none":
        return motor_bounds(v_max, omega_max, horizon)
    if mode != "paper":
        raise ValueError(f"constraint mode {mode!r} unknown")
    g = paper_geometry(leader_pose, leader_twist, follower_pose, d_min,
                       d_max, ts)
    lo = np.array([max(g.v_fmin, -v_max), max(g.omega_fmin, -omega_max)])
    hi = np.array([min(g.v_fmax, v_max), min(g.omega_fmax, omega_max)])
    # The paper applies the same one-step bounds to every predicted step.
    return Bounds(lower=np.tile(lo, (horizon, 1)),
                  upper=np.tile(hi, (horizon, 1)), geometry=g)
