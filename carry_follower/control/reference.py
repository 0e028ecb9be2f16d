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


def feedforward_reference(leader_pose: np.ndarray, leader_twist: np.ndarray,
                          follower_pose: np.ndarray, d_des: float,
                          k_rho: float, k_alpha: float, k_phi: float,
                          cos_min: float, phi_axis: bool = False
                          ) -> Reference:
    """The reference with the leader's motion fed forward.

    With ``psi`` the bearing from the follower to the leader,
    ``alpha = psi - theta_f`` (eq. 11's alpha') and ``phi = theta_l -
    theta_f`` (eq. 11's phi'), the distance and the bearing move as

        dD/dt   = v_l cos(theta_l - psi) - v_f cos(alpha)
        dpsi/dt = (v_l sin(theta_l - psi) + v_f sin(alpha)) / D.

    ``v_f`` is chosen so that ``dD/dt = -K_rho (D - D^d)``: ``v_f cos(alpha)
    = s`` with ``s = v_l cos(theta_l - psi) + K_rho (D - D^d)``, i.e.
    ``v_f = s cos(alpha) / max(cos^2(alpha), cos_min^2)`` (the division
    fades out smoothly where the leader is nearly abeam).  The paper's
    eq. 12 is the special case ``alpha = 0``, ``theta_l = psi``; it adds
    ``+v_l`` even when the leader drives towards the follower.  ``omega_f``
    adds the bearing's own rate to eq. 13, so that ``alpha`` is held, not
    chased: ``omega_f = dpsi/dt + K_alpha alpha + K_phi phi``.  On a circle
    the distance then converges to ``D^d`` (the paper's law leaves an
    offset, fig. 20).

    ``phi_axis``: ``phi`` is taken modulo ``pi`` (wrapped to ``[-pi/2,
    pi/2]``), so the heading term aligns the follower with the leader's
    *line* of motion, whichever way the leader faces: a leader that drives
    backward toward the follower (``|phi| > pi/2``) then does not turn the
    follower away from the line it has to back along.
    """
    xl, yl, thl = (float(a) for a in leader_pose)
    xf, yf, thf = (float(a) for a in follower_pose)
    vl = float(leader_twist[0])
    dx, dy = xl - xf, yl - yf
    rho = math.hypot(dx, dy)
    if rho < RHO_EPS:
        psi, alpha = thf, 0.0
    else:
        psi = math.atan2(dy, dx)
        alpha = wrap_angle(psi - thf)
    phi = wrap_angle(thl - thf)
    if phi_axis and abs(phi) > 0.5 * math.pi:
        phi -= math.copysign(math.pi, phi)
    ca = math.cos(alpha)
    s = vl * math.cos(thl - psi) + k_rho * (rho - d_des)
    v = s * ca / max(ca * ca, cos_min * cos_min)
    psi_dot = 0.0 if rho < RHO_EPS else (
        vl * math.sin(thl - psi) + v * math.sin(alpha)) / rho
    w = psi_dot + k_alpha * alpha + k_phi * phi
    return Reference(v=v, omega=w, rho=rho, alpha=alpha, phi=phi)
