"""The torque-driven differential-drive robot (paper eqs. 5, 6, 22).

One model object serves both the controller and the simulator:

* :meth:`DiffDriveModel.discretize` gives the controller's exact
  zero-order-hold model ``z(k+1) = A_d z(k) + B_d u(k)`` (eq. 22);
* :func:`integrate_plant` is the simulator's continuous-time integrator of the
  full state ``[x, y, theta, v, omega]`` (eq. 6 on top of eq. 5), with
  sub-steps inside one control period.

A model mismatch study builds the plant from other :class:`RobotParams`
than the controller's: the difference is then explicit in the caller.

State and input conventions: ``z = [v, omega]`` and ``u = [u_r, u_l]`` (right
wheel first, as in the paper).  Messages to and from ros2_control use the
joint order of the node's ``wheel_joints`` parameter instead; the nodes
convert.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..params import RobotParams


@dataclass(frozen=True)
class DiffDriveModel:
    """Eq. 5: ``z' = A z + B u`` with ``A = diag(a1, a2)``."""

    a1: float
    a2: float
    b1: float
    b2: float

    @classmethod
    def from_params(cls, p: RobotParams) -> "DiffDriveModel":
        m_lin = p.mass * p.wheel_radius ** 2 + 2.0 * p.wheel_inertia
        m_rot = (p.yaw_inertia * p.wheel_radius ** 2
                 + 2.0 * p.wheel_inertia * p.half_track ** 2)
        return cls(
            a1=-2.0 * p.viscous_friction / m_lin,
            a2=-2.0 * p.viscous_friction * p.half_track ** 2 / m_rot,
            b1=p.wheel_radius / m_lin,
            b2=p.wheel_radius * p.half_track / m_rot,
        )

    @property
    def A(self) -> np.ndarray:
        return np.diag([self.a1, self.a2])

    @property
    def B(self) -> np.ndarray:
        return np.array([[self.b1, self.b1], [self.b2, -self.b2]])

    def discretize(self, ts: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact ZOH of eq. 5 at sample time ``ts`` (eq. 22).

        ``A_d = exp(A ts)``; ``B_d = A^-1 (A_d - I) B``, which for a diagonal
        ``A`` is ``diag(phi(a1), phi(a2)) B`` with
        ``phi(a) = (exp(a ts) - 1) / a`` (``= ts`` when ``a = 0``).
        """
        if not ts > 0.0:
            raise ValueError(f"ts = {ts}: must be > 0")
        ad = np.array([math.exp(self.a1 * ts), math.exp(self.a2 * ts)])
        phi = np.array([_phi(self.a1, ts), _phi(self.a2, ts)])
        return np.diag(ad), phi[:, None] * self.B

    def velocity_response(self, z0: np.ndarray, u: np.ndarray,
                          t: float) -> np.ndarray:
        """Closed-form ``z(t)`` under constant ``u`` from ``z0``."""
        ad, bd = self.discretize(t) if t > 0 else (np.eye(2),
                                                   np.zeros((2, 2)))
        return ad @ z0 + bd @ u


def _phi(a: float, ts: float) -> float:
    x = a * ts
    if abs(x) < 1e-8:
        return ts * (1.0 + 0.5 * x)
    return math.expm1(x) / a


def integrate_plant(model: DiffDriveModel, state: np.ndarray, u: np.ndarray,
                    duration: float, substeps: int,
                    on_substep=None) -> np.ndarray:
    """Integrate ``[x, y, theta, v, omega]`` for ``duration`` under constant
    torque ``u = [u_r, u_l]`` with ``substeps`` classic RK4 steps.

    ``on_substep(i, t_offset, state)`` is called after each sub-step, so the
    caller can measure the state between control instants.

    The steps run on Python floats: the same IEEE operations, in the same
    order, as the array form (``state + h / 2 * k1`` ... ``state + h / 6 *
    (k1 + 2 k2 + 2 k3 + k4)``), so the same bits, at a fifth of its cost:
    on five numbers, each array operation cost more than the arithmetic
    (``test_model`` compares the two).
    """
    state = np.asarray(state, dtype=float).copy()
    if substeps < 1:
        raise ValueError(f"substeps = {substeps}: must be >= 1")
    if duration <= 0.0:
        return state
    a1, a2 = float(model.a1), float(model.a2)
    bu = model.B @ np.asarray(u, dtype=float)
    b1, b2 = float(bu[0]), float(bu[1])
    h = duration / substeps
    h2, h6 = 0.5 * h, h / 6.0
    cos, sin = math.cos, math.sin
    x, y, th, v, w = map(float, state)
    for i in range(substeps):
        # k = rhs(state) = [v cos th, v sin th, w, a1 v + b1, a2 w + b2]
        k1x, k1y, k1t, k1v, k1w = (v * cos(th), v * sin(th), w,
                                   a1 * v + b1, a2 * w + b2)
        th2, v2, w2 = th + h2 * k1t, v + h2 * k1v, w + h2 * k1w
        k2x, k2y, k2t, k2v, k2w = (v2 * cos(th2), v2 * sin(th2), w2,
                                   a1 * v2 + b1, a2 * w2 + b2)
        th3, v3, w3 = th + h2 * k2t, v + h2 * k2v, w + h2 * k2w
        k3x, k3y, k3t, k3v, k3w = (v3 * cos(th3), v3 * sin(th3), w3,
                                   a1 * v3 + b1, a2 * w3 + b2)
        th4, v4, w4 = th + h * k3t, v + h * k3v, w + h * k3w
        k4x, k4y, k4t, k4v, k4w = (v4 * cos(th4), v4 * sin(th4), w4,
                                   a1 * v4 + b1, a2 * w4 + b2)
        x = x + h6 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
        y = y + h6 * (k1y + 2.0 * k2y + 2.0 * k3y + k4y)
        th = th + h6 * (k1t + 2.0 * k2t + 2.0 * k3t + k4t)
        v = v + h6 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
        w = w + h6 * (k1w + 2.0 * k2w + 2.0 * k3w + k4w)
        if on_substep is not None:
            on_substep(i, (i + 1) * h, np.array([x, y, th, v, w]))
    return np.array([x, y, th, v, w])


def wheel_speeds(p: RobotParams, v: float, omega: float) -> tuple[float, float]:
    """Wheel angular rates ``(right, left)`` [rad/s] for a body twist."""
    return ((v + p.half_track * omega) / p.wheel_radius,
            (v - p.half_track * omega) / p.wheel_radius)


def deadbeat_brake(ad: np.ndarray, bd: np.ndarray, z: np.ndarray,
                   torque_min: float, torque_max: float) -> np.ndarray:
    """Torque that stops ``z = [v, omega]`` in one step, within the limits.

    The defined braking torque for stale inputs and solver failures:
    ``u = -B_d^-1 A_d z``, scaled down uniformly (not clipped per wheel) when
    it exceeds the limits, so that it keeps opposing both the linear and the
    angular motion.
    """
    u = -np.linalg.solve(bd, ad @ np.asarray(z, dtype=float))
    scale = 1.0
    for ui in u:
        lim = torque_max if ui > 0.0 else torque_min
        if ui != 0.0:
            scale = min(scale, lim / ui)
    return np.clip(u * max(scale, 0.0), torque_min, torque_max)
