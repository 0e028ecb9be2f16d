"""Reference velocities: the modified Astolfi law (paper eqs. 11-13)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .geometry import wrap_angle

#: Below this distance the bearing to the leader is undefined; alpha' := 0.
RHO_EPS = 1e-9


@dataclass(frozen=True)
class Reference:
    v: float
    omega: float
    rho: float
    alpha: float
    phi: float


def leader_frame(leader_pose: np.ndarray,
                 follower_pose: np.ndarray) -> tuple[float, float, float]:
    """The follower pose after moving the leader to the origin facing pi/2.

    Rotation by ``pi/2 - theta_l`` about the leader (the conversion of
    fig. 5): returns ``(x'_f, y'_f, theta'_f)`` with ``theta'_f`` wrapped.
    """
    xl, yl, thl = leader_pose
    xf, yf, thf = follower_pose
    rot = math.pi / 2.0 - thl
    c, s = math.cos(rot), math.sin(rot)
    dx, dy = xf - xl, yf - yl
    return (c * dx - s * dy, s * dx + c * dy, wrap_angle(thf + rot))


def polar(leader_pose: np.ndarray,
          follower_pose: np.ndarray) -> tuple[float, float, float]:
    """Eq. 11: ``(rho', alpha', phi')``, angles wrapped to [-pi, pi).

    ``alpha'`` is the bearing of the leader seen from the follower, relative
    to its heading (``atan2(-y', -x')`` is the quadrant-correct form of the
    paper's ``arctan(-y'/-x')``); when ``rho' < RHO_EPS`` the bearing is
    undefined and ``alpha'`` is taken as 0.
    """
    xp, yp, thp = leader_frame(leader_pose, follower_pose)
    rho = math.hypot(xp, yp)
    alpha = 0.0 if rho < RHO_EPS else wrap_angle(-thp + math.atan2(-yp, -xp))
    phi = wrap_angle(math.pi / 2.0 - thp)
    return rho, alpha, phi


def paper_reference(leader_pose: np.ndarray, leader_twist: np.ndarray,
                    follower_pose: np.ndarray, d_des: float, k_rho: float,
                    k_alpha: float, k_phi: float) -> Reference:
    """Eqs. 12-13: ``v^d = K_rho (rho' - D^d) + v_l``,
    ``omega^d = K_alpha alpha' + K_phi phi'``."""
    rho, alpha, phi = polar(leader_pose, follower_pose)
    v = k_rho * (rho - d_des) + float(leader_twist[0])
    w = k_alpha * alpha + k_phi * phi
    return Reference(v=v, omega=w, rho=rho, alpha=alpha, phi=phi)
