"""The receding-horizon QP of eqs. 23-24, solved with OSQP.

Condensed form: with ``Z = Phi z0 + Gamma U`` the predicted velocities
``z(k+1) .. z(k+H_p)`` and ``U = u(k) .. u(k+H_p-1)`` the torques,

    min_{U,S}  (Z - Z^d)' Qbar (Z - Z^d) + U' Rbar U + w1 1'S + w2 S'S
    s.t.       Gamma U + S >= zmin - Phi z0
               Gamma U - S <= zmax - Phi z0
               umin <= U <= umax,   S >= 0

The velocity bounds are soft: ``S`` is a per-step, per-variable slack with
a large linear (exact-penalty) weight ``w1``, so that when the bounds are
feasible the slack is zero, and when they contradict each other (for example
``v_fmin > v_fmax``) the problem stays feasible and the violation is the least
the torque limits allow.  Torque limits are hard.

The paper's eq. 24 writes the bounds on ``z(k+i)``, ``i = 0..H_p-1``; ``z(k)``
is the measured state and no decision can change it, so a bound on it makes
the QP infeasible whenever the state is already outside.  The bounds are put
on the predicted ``z(k+1) .. z(k+H_p)`` instead.

``P`` and ``A`` are built once (their sparsity pattern never changes); each
step updates ``q``, ``l`` and ``u`` only, and OSQP warm-starts from the last
solution.  After any status other than SOLVED the solution is discarded and
the warm start reset.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

_INF = np.inf


@dataclass(frozen=True)
class QpSolution:
    success: bool
    status: str
    status_val: int
    iterations: int
    solve_time_s: float      # OSQP's own update + solve wall time
    u: np.ndarray            # (H_p, 2) torques [u_r, u_l]
    z: np.ndarray            # (H_p, 2) predicted [v, omega] at k+1..k+H_p
    slack: np.ndarray        # (H_p, 2)
    objective: float


def prediction_matrices(ad: np.ndarray, bd: np.ndarray,
                        horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """``Phi`` (2H x 2) and ``Gamma`` (2H x 2H) with ``Z = Phi z0 + Gamma U``."""
    n = ad.shape[0]
    m = bd.shape[1]
    phi = np.zeros((n * horizon, n))
    gamma = np.zeros((n * horizon, m * horizon))
    a_pow = np.eye(n)
    powers = []
    for i in range(horizon):
        powers.append(a_pow)
        a_pow = ad @ a_pow
        phi[i * n:(i + 1) * n] = a_pow
    for i in range(horizon):
        for j in range(i + 1):
            gamma[i * n:(i + 1) * n, j * m:(j + 1) * m] = powers[i - j] @ bd
    return phi, gamma


class RhcQp:
    """Set up once, then :meth:`solve` every sample."""

    def __init__(self, ad: np.ndarray, bd: np.ndarray, horizon: int,
                 q_diag, r_diag, torque_min: float, torque_max: float,
                 slack_l1: float, slack_l2: float, eps_abs: float = 1e-6,
                 eps_rel: float = 1e-6, max_iter: int = 4000,
                 polish: bool = True):
        self.horizon = h = int(horizon)
        self.phi, self.gamma = prediction_matrices(ad, bd, h)
        nz = 2 * h
        self._qbar = np.tile(np.asarray(q_diag, float), h)
        rbar = np.tile(np.asarray(r_diag, float), h)
        self.torque_min, self.torque_max = float(torque_min), float(torque_max)
        self.slack_l1 = float(slack_l1)
        # Hessian of 1/2 x'Px: P = 2 (Gamma' Qbar Gamma + Rbar), 2 w2 I.
        h_u = 2.0 * (self.gamma.T @ (self._qbar[:, None] * self.gamma)
                     + np.diag(rbar))
        p_mat = sp.block_diag([sp.csc_matrix(h_u),
                               2.0 * slack_l2 * sp.identity(nz)],
                              format="csc")
        self._p = sp.triu(p_mat, format="csc")
        g = sp.csc_matrix(self.gamma)
        eye = sp.identity(nz, format="csc")
        zero = sp.csc_matrix((nz, nz))
        self._a = sp.vstack([
            sp.hstack([g, eye]),
            sp.hstack([g, -eye]),
            sp.hstack([eye, zero]),
            sp.hstack([zero, eye]),
        ], format="csc")
        self._n = 2 * nz
        self._ulo = np.full(nz, self.torque_min)
        self._uhi = np.full(nz, self.torque_max)
        self._solver = osqp.OSQP()
        q0, l0, u0 = self._vectors(np.zeros(2), np.zeros((h, 2)),
                                   np.full((h, 2), -1.0), np.full((h, 2), 1.0))
        self._solver.setup(
            P=self._p, q=q0, A=self._a, l=l0, u=u0, verbose=False,
            eps_abs=eps_abs, eps_rel=eps_rel, max_iter=int(max_iter),
            polishing=bool(polish), warm_starting=True)

    def _vectors(self, z0, zref, lower, upper):
        h = self.horizon
        free = self.phi @ np.asarray(z0, float)
        zd = np.asarray(zref, float).reshape(2 * h)
        q_u = 2.0 * self.gamma.T @ (self._qbar * (free - zd))
        q = np.concatenate([q_u, np.full(2 * h, self.slack_l1)])
        lo_z = np.asarray(lower, float).reshape(2 * h) - free
        hi_z = np.asarray(upper, float).reshape(2 * h) - free
        inf = np.full(2 * h, _INF)
        lvec = np.concatenate([lo_z, -inf, self._ulo, np.zeros(2 * h)])
        uvec = np.concatenate([inf, hi_z, self._uhi, inf])
        return q, lvec, uvec

    def solve(self, z0, zref, lower, upper) -> QpSolution:
        """Solve for the current state ``z0`` (2,), references ``zref`` and
        bounds ``lower``/``upper`` (each ``(H_p, 2)``; ``+-inf`` allowed)."""
        q, lvec, uvec = self._vectors(z0, zref, lower, upper)
        # OSQP's update() silently keeps old data on bad input: check first.
        if not (np.all(np.isfinite(q)) and not np.any(np.isnan(lvec))
                and not np.any(np.isnan(uvec)) and np.all(lvec <= uvec)):
            raise ValueError("QP data not finite or l > u; refusing to update")
        t0 = time.perf_counter()
        self._solver.update(q=q, l=lvec, u=uvec)
        res = self._solver.solve(raise_error=False)
        dt = time.perf_counter() - t0
        info = res.info
        ok = info.status_val == osqp.SolverStatus.OSQP_SOLVED
        x = res.x if ok else None
        if ok and (x is None or not np.all(np.isfinite(x))):
            ok = False
        h = self.horizon
        if ok:
            u = x[:2 * h].reshape(h, 2)
            s = np.maximum(x[2 * h:], 0.0).reshape(h, 2)
            z = (self.phi @ np.asarray(z0, float)
                 + self.gamma @ x[:2 * h]).reshape(h, 2)
            obj = float(info.obj_val)
        else:
            self.reset_warm_start()
            u = np.full((h, 2), math.nan)
            s = np.full((h, 2), math.nan)
            z = np.full((h, 2), math.nan)
            obj = math.nan
        return QpSolution(success=ok, status=str(info.status),
                          status_val=int(info.status_val),
                          iterations=int(info.iter), solve_time_s=dt,
                          u=u, z=z, slack=s, objective=obj)

    def reset_warm_start(self) -> None:
        self._solver.warm_start(x=np.zeros(self._n),
                                y=np.zeros(self._a.shape[0]))
