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

Position rows.  A constraint mode may add ``N`` rows ``G U`` on the
predicted follower positions (``predictive``: the band over the horizon),
each soft with its own slack ``S_p`` under the same penalty:

    lo_p <= G U + S_p,   G U - S_p <= hi_p,   S_p >= 0.

``G`` changes every sample (it is a linearization); its entries are written
into ``A`` in place (``update(Ax=..., Ax_idx=...)``), with the sparsity
pattern fixed at set-up: row ``n`` may use the torques of the steps up to and
including the one its instant lies in.  With ``N = 0`` the problem is the
one above, entry for entry.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

_INF = np.inf
#: DAQP's infinity (its DAQP_INF): bounds beyond are treated as absent.
_DAQP_INF = 1e30
SOLVERS = ("osqp", "daqp")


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
    slack_pos: np.ndarray | None = None   # (N,) slack of the position rows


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
                 polish: bool = True, pos_row_steps=None,
                 solver: str = "osqp"):
        """``pos_row_steps`` (N,): for each position row, the step its
        instant lies in (it may use the torques of steps 0..that step);
        ``None`` for no position rows."""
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
        self.n_pos = 0 if pos_row_steps is None else len(pos_row_steps)
        if self.n_pos:
            self._add_position_rows(np.asarray(pos_row_steps, int), slack_l2)
        self._ulo = np.full(nz, self.torque_min)
        self._uhi = np.full(nz, self.torque_max)
        if solver not in SOLVERS:
            raise ValueError(f"solver {solver!r} unknown; known: "
                             f"{list(SOLVERS)}")
        self.solver = solver
        self._eps = (eps_abs, eps_rel, int(max_iter))
        self._solver = osqp.OSQP()
        q0, l0, u0 = self._vectors(np.zeros(2), np.zeros((h, 2)),
                                   np.full((h, 2), -1.0), np.full((h, 2), 1.0))
        if self.n_pos:
            npos = self.n_pos
            q0 = np.concatenate([q0, np.full(npos, self.slack_l1)])
            l0 = np.concatenate([l0, np.full(npos, -1.0),
                                 np.full(npos, -_INF), np.zeros(npos)])
            u0 = np.concatenate([u0, np.full(npos, _INF), np.full(npos, 1.0),
                                 np.full(npos, _INF)])
        self._solver.setup(
            P=self._p, q=q0, A=self._a, l=l0, u=u0, verbose=False,
            eps_abs=eps_abs, eps_rel=eps_rel, max_iter=int(max_iter),
            polishing=bool(polish), warm_starting=True)
        if solver == "daqp":
            self._daqp_setup(q0, l0, u0)

    # -- DAQP: the same problem, dense, box rows as simple bounds -------------
    def _daqp_setup(self, q0, l0, u0) -> None:
        """DAQP takes bounds on the variables apart from the general rows:
        the rows of ``A`` that are the torque box and ``S >= 0`` (identity
        rows, in variable order) become those bounds; every other row stays
        a general row.  The problem is the one OSQP solves, entry for
        entry, so both give the same solution to their tolerances."""
        import daqp
        nz, npos = 2 * self.horizon, self.n_pos
        box = list(range(2 * nz, 4 * nz))
        gen = list(range(0, 2 * nz))
        if npos:
            box += list(range(4 * nz + 2 * npos, 4 * nz + 3 * npos))
            gen += list(range(4 * nz, 4 * nz + 2 * npos))
        self._d_box, self._d_gen = np.array(box), np.array(gen)
        p_up = self._p.toarray()
        self._d_h = p_up + np.triu(p_up, 1).T
        self._d_a = np.ascontiguousarray(self._a[self._d_gen].toarray())
        self._d_model = daqp.Model()
        self._d_first = (q0, l0, u0)
        self._daqp_reset()

    def _daqp_bounds(self, lvec, uvec):
        bu = np.concatenate([uvec[self._d_box], uvec[self._d_gen]])
        bl = np.concatenate([lvec[self._d_box], lvec[self._d_gen]])
        return (np.minimum(bu, _DAQP_INF), np.maximum(bl, -_DAQP_INF))

    def _daqp_reset(self) -> None:
        q0, l0, u0 = self._d_first
        bu, bl = self._daqp_bounds(l0, u0)
        self._d_model.setup(self._d_h, q0, self._d_a, bu, bl)
        eps_abs, _, max_iter = self._eps
        st = self._d_model.settings
        st["iter_limit"] = max_iter
        self._d_model.settings = st

    def _daqp_solve(self, q, lvec, uvec, ax):
        bu, bl = self._daqp_bounds(lvec, uvec)
        if ax is not None:
            nz, npos = 2 * self.horizon, self.n_pos
            g = self._d_g
            self._d_a[nz * 2:nz * 2 + npos, :nz] = g
            self._d_a[nz * 2 + npos:nz * 2 + 2 * npos, :nz] = g
            self._d_model.update(A=self._d_a, f=q, bupper=bu, blower=bl)
        else:
            self._d_model.update(f=q, bupper=bu, blower=bl)
        x, fval, flag, info = self._d_model.solve()
        ok = flag == 1
        return (ok, np.asarray(x, float) if ok else None,
                "solved" if ok else f"daqp exitflag {flag}", int(flag),
                int(info["iterations"]), float(fval))

    def _add_position_rows(self, steps: np.ndarray, slack_l2: float) -> None:
        """Append the ``N`` soft position rows and their slacks."""
        h, npos = self.horizon, self.n_pos
        nz = 2 * h
        if np.any(steps < 0) or np.any(steps >= h):
            raise ValueError("position rows must lie within the horizon")
        self._p = sp.block_diag([self._p, 2.0 * slack_l2 * sp.identity(
            npos)], format="csc")
        # pattern of G: row n uses the torques of steps 0..steps[n]
        rows, cols = [], []
        for n_, j in enumerate(steps):
            for c in range(2 * (j + 1)):
                rows.append(n_)
                cols.append(c)
        self._g_rows, self._g_cols = np.array(rows), np.array(cols)
        marker = sp.csc_matrix((np.arange(1, len(rows) + 1, dtype=float),
                                (self._g_rows, self._g_cols)),
                               shape=(npos, nz))
        old = self._a.shape[0]
        eye_p = sp.identity(npos, format="csc")
        zero_zp = sp.csc_matrix((old, npos))
        top = sp.hstack([self._a, zero_zp])
        a_u = sp.hstack([marker, sp.csc_matrix((npos, nz)), eye_p])
        a_l = sp.hstack([marker, sp.csc_matrix((npos, nz)), -eye_p])
        a_s = sp.hstack([sp.csc_matrix((npos, 2 * nz)), eye_p])
        a = sp.vstack([top, a_u, a_l, a_s], format="csc")
        a.sort_indices()
        # where the marker entries landed in A.data (CSC order): both the
        # lower and the upper copy of each G entry
        col_of = np.repeat(np.arange(a.shape[1]), np.diff(a.indptr))
        row_of = a.indices
        in_g = (col_of < nz) & (row_of >= old) & (row_of < old + 2 * npos)
        idx = np.flatnonzero(in_g)
        marks = a.data[idx].astype(int) - 1
        self._g_ax_idx = idx
        self._g_ax_src = marks           # which (row, col) pair each is
        a.data[idx] = 1.0  # placeholder: every solve writes G first
        self._a = a
        self._n = 2 * nz + npos

    def _vectors(self, z0, zref, lower, upper, free=None):
        h = self.horizon
        if free is None:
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

    def solve(self, z0, zref, lower, upper, pos_matrix=None, pos_lower=None,
              pos_upper=None, free=None) -> QpSolution:
        """Solve for the current state ``z0`` (2,), references ``zref`` and
        bounds ``lower``/``upper`` (each ``(H_p, 2)``; ``+-inf`` allowed).

        With position rows: ``pos_matrix`` (N, 2H) and ``pos_lower`` /
        ``pos_upper`` (N,).  ``free`` (2H,) replaces the free response
        ``Phi z0`` of the velocities (a disturbance estimate adds to it)."""
        q, lvec, uvec = self._vectors(z0, zref, lower, upper, free)
        ax = None
        if self.n_pos:
            g = np.asarray(pos_matrix, float)
            gl, gu = np.asarray(pos_lower, float), np.asarray(pos_upper,
                                                              float)
            npos = self.n_pos
            vals = g[self._g_rows, self._g_cols]
            ax = vals[self._g_ax_src]
            inf = np.full(npos, _INF)
            lvec = np.concatenate([lvec, gl, -inf, np.zeros(npos)])
            uvec = np.concatenate([uvec, inf, gu, inf])
            q = np.concatenate([q, np.full(npos, self.slack_l1)])
            if not np.all(np.isfinite(ax)):
                raise ValueError("position rows not finite; refusing to "
                                 "update")
        # OSQP's update() silently keeps old data on bad input: check first.
        if not (np.all(np.isfinite(q)) and not np.any(np.isnan(lvec))
                and not np.any(np.isnan(uvec)) and np.all(lvec <= uvec)):
            raise ValueError("QP data not finite or l > u; refusing to update")
        t0 = time.perf_counter()
        if self.solver == "daqp":
            self._d_g = g if self.n_pos else None
            ok, x, status, status_val, iters, obj_val = self._daqp_solve(
                q, lvec, uvec, ax)
            dt = time.perf_counter() - t0
        else:
            if ax is not None:
                self._solver.update(q=q, l=lvec, u=uvec, Ax=ax,
                                    Ax_idx=self._g_ax_idx)
            else:
                self._solver.update(q=q, l=lvec, u=uvec)
            res = self._solver.solve(raise_error=False)
            dt = time.perf_counter() - t0
            info = res.info
            ok = info.status_val == osqp.SolverStatus.OSQP_SOLVED
            x = res.x if ok else None
            status, status_val = str(info.status), int(info.status_val)
            iters, obj_val = int(info.iter), float(info.obj_val)
        if ok and (x is None or not np.all(np.isfinite(x))):
            ok = False
        h = self.horizon
        s_pos = None
        if ok:
            u = x[:2 * h].reshape(h, 2)
            s = np.maximum(x[2 * h:4 * h], 0.0).reshape(h, 2)
            base = (self.phi @ np.asarray(z0, float) if free is None
                    else np.asarray(free, float))
            z = (base + self.gamma @ x[:2 * h]).reshape(h, 2)
            obj = obj_val
            if self.n_pos:
                s_pos = np.maximum(x[4 * h:], 0.0)
        else:
            self.reset_warm_start()
            u = np.full((h, 2), math.nan)
            s = np.full((h, 2), math.nan)
            z = np.full((h, 2), math.nan)
            obj = math.nan
            if self.n_pos:
                s_pos = np.full(self.n_pos, math.nan)
        return QpSolution(success=ok, status=status,
                          status_val=status_val,
                          iterations=iters, solve_time_s=dt,
                          u=u, z=z, slack=s, objective=obj, slack_pos=s_pos)

    def reset_warm_start(self) -> None:
        if self.solver == "daqp":
            self._daqp_reset()
            return
        self._solver.warm_start(x=np.zeros(self._n),
                                y=np.zeros(self._a.shape[0]))
