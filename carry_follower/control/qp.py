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
solution.  With ``solver="daqp"`` the same problem is built dense, entry for
entry, without importing OSQP or scipy.  After any status other than SOLVED
the solution is discarded and the warm start reset.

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

_INF = np.inf
#: DAQP's infinity (its DAQP_INF): bounds beyond are treated as absent.
_DAQP_INF = 1e30
SOLVERS = ("osqp", "daqp")
FORMS = ("condensed", "sparse")


def _osqp():
    """``(osqp, scipy.sparse)``, imported by the first OSQP problem: the
    DAQP problems, the default, are built dense and need neither (their
    import was 0.2 s of CPU at every controller's start)."""
    import osqp
    import scipy.sparse as sp
    return osqp, sp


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
    """Set up once, then :meth:`solve` every sample.

    ``form``: ``condensed`` (decisions ``U, S, S_p``; dense ``Gamma``: the
    cost of a solve grows like ``H_p^2`` or faster) or ``sparse`` (OSQP only:
    the velocities are variables too, tied by the dynamics as equality rows;
    the position rows by LTV position states, see :meth:`_sparse_setup`;
    every row has a handful of entries, so the cost grows like ``H_p``).
    Both forms are the same problem and give the same solution to the
    solver's tolerance."""

    def __init__(self, ad: np.ndarray, bd: np.ndarray, horizon: int,
                 q_diag, r_diag, torque_min: float, torque_max: float,
                 slack_l1: float, slack_l2: float, eps_abs: float = 1e-6,
                 eps_rel: float = 1e-6, max_iter: int = 4000,
                 polish: bool = True, pos_row_steps=None,
                 solver: str = "osqp", form: str = "condensed",
                 predictor=None):
        """``pos_row_steps`` (N,): for each position row, the step its
        instant lies in (it may use the torques of steps 0..that step);
        ``None`` for no position rows.  ``predictor``: the
        :class:`~carry_follower.control.prediction.HorizonPredictor` the position
        rows come from (needed by the sparse form's LTV rows)."""
        self.horizon = h = int(horizon)
        self.ad, self.bd = np.asarray(ad, float), np.asarray(bd, float)
        self.phi, self.gamma = prediction_matrices(ad, bd, h)
        nz = 2 * h
        self._qbar = np.tile(np.asarray(q_diag, float), h)
        self._rbar = rbar = np.tile(np.asarray(r_diag, float), h)
        self.torque_min, self.torque_max = float(torque_min), float(torque_max)
        self.slack_l1 = float(slack_l1)
        self._slack_l2 = float(slack_l2)
        if solver not in SOLVERS:
            raise ValueError(f"solver {solver!r} unknown; known: "
                             f"{list(SOLVERS)}")
        if form not in FORMS:
            raise ValueError(f"QP form {form!r} unknown; known: "
                             f"{list(FORMS)}")
        if form == "sparse" and solver != "osqp":
            raise ValueError(
                f"QP form 'sparse' needs solver 'osqp', not {solver!r}: "
                "DAQP is a dense solver and needs a positive definite "
                "Hessian, which the sparse form's state variables lack")
        self.solver, self.form = solver, form
        self.n_pos = 0 if pos_row_steps is None else len(pos_row_steps)
        self._eps = (eps_abs, eps_rel, int(max_iter))
        self._ulo = np.full(nz, self.torque_min)
        self._uhi = np.full(nz, self.torque_max)
        # Hessian of 1/2 x'Px: P = 2 (Gamma' Qbar Gamma + Rbar), 2 w2 I.
        h_u = 2.0 * (self.gamma.T @ (self._qbar[:, None] * self.gamma)
                     + np.diag(rbar))
        if solver == "daqp":
            self._daqp_setup(h_u, slack_l2, pos_row_steps)
            return
        osqp, sp = _osqp()
        self._osqp_solved = osqp.SolverStatus.OSQP_SOLVED
        self._solver = osqp.OSQP()
        settings = dict(verbose=False, eps_abs=eps_abs, eps_rel=eps_rel,
                        max_iter=int(max_iter), polishing=bool(polish),
                        warm_starting=True)
        if form == "sparse":
            if self.n_pos and predictor is None:
                raise ValueError("the sparse form's position rows need the "
                                 "predictor")
            self._sparse_setup(predictor, settings)
            return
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
        if self.n_pos:
            self._add_position_rows(np.asarray(pos_row_steps, int), slack_l2)
        q0, l0, u0 = self._first_vectors()
        self._solver.setup(P=self._p, q=q0, A=self._a, l=l0, u=u0,
                           **settings)
        self._buffers(q0, l0, u0)

    def _first_vectors(self):
        """The condensed form's ``q, l, u`` at set-up: zero state and
        reference, bounds -1..1."""
        h = self.horizon
        q0, l0, u0 = self._vectors(np.zeros(2), np.zeros((h, 2)),
                                   np.full((h, 2), -1.0), np.full((h, 2), 1.0))
        if self.n_pos:
            npos = self.n_pos
            q0 = np.concatenate([q0, np.full(npos, self.slack_l1)])
            l0 = np.concatenate([l0, np.full(npos, -1.0),
                                 np.full(npos, -_INF), np.zeros(npos)])
            u0 = np.concatenate([u0, np.full(npos, _INF), np.full(npos, 1.0),
                                 np.full(npos, _INF)])
        return q0, l0, u0

    def _buffers(self, q0, l0, u0) -> None:
        """The per-step buffers: only the parts that change are written."""
        h, npos = self.horizon, self.n_pos
        nz = 2 * h
        self._g2t = 2.0 * self.gamma.T
        self._q, self._l, self._u = q0.copy(), l0.copy(), u0.copy()
        self._q[2 * h:] = self.slack_l1
        if npos:
            self._l[4 * nz + npos:4 * nz + 2 * npos] = -_INF
            self._u[4 * nz:4 * nz + npos] = _INF

    # -- DAQP: the same problem, dense, box rows as simple bounds -------------
    def _daqp_setup(self, h_u, slack_l2, pos_row_steps) -> None:
        """The condensed problem for DAQP, built dense.  DAQP takes bounds
        on the variables apart from the general rows: the rows of OSQP's
        ``A`` that are the torque box and ``S >= 0`` (identity rows, in
        variable order) become those bounds; every other row stays a
        general row.  The problem is the one OSQP solves, entry for entry
        (the Hessian is the upper triangle of ``P`` mirrored, as OSQP reads
        it), so both give the same solution to their tolerances."""
        import daqp
        h = self.horizon
        nz = 2 * h
        if self.n_pos:
            self._position_pattern(np.asarray(pos_row_steps, int))
            # the entries of G whose values solve() checks
            self._g_ax_flat = self._g_rows * nz + self._g_cols
        npos = self.n_pos
        q0, l0, u0 = self._first_vectors()
        self._buffers(q0, l0, u0)
        box = list(range(2 * nz, 4 * nz))
        gen = list(range(0, 2 * nz))
        if npos:
            box += list(range(4 * nz + 2 * npos, 4 * nz + 3 * npos))
            gen += list(range(4 * nz, 4 * nz + 2 * npos))
        self._d_box, self._d_gen = np.array(box), np.array(gen)
        nvar = 2 * nz + npos
        p_up = np.zeros((nvar, nvar))
        p_up[:nz, :nz] = np.triu(h_u)
        idx = np.arange(nz, nvar)
        p_up[idx, idx] = 2.0 * slack_l2
        self._d_h = p_up + np.triu(p_up, 1).T
        # the general rows: [G I 0; G -I 0], and with position rows
        # [M 0 I; M 0 -I], M the pattern of G (1.0 until the first solve)
        a = np.zeros((2 * nz + 2 * npos, nvar))
        eye = np.eye(nz)
        a[:nz, :nz], a[:nz, nz:2 * nz] = self.gamma, eye
        a[nz:2 * nz, :nz], a[nz:2 * nz, nz:2 * nz] = self.gamma, -eye
        if npos:
            marker = np.zeros((npos, nz))
            marker[self._g_rows, self._g_cols] = 1.0
            eye_p = np.eye(npos)
            a[2 * nz:2 * nz + npos, :nz] = marker
            a[2 * nz:2 * nz + npos, 2 * nz:] = eye_p
            a[2 * nz + npos:, :nz] = marker
            a[2 * nz + npos:, 2 * nz:] = -eye_p
        self._d_a = a
        self._d_model = daqp.Model()
        self._d_first = (q0, l0, u0)
        self._daqp_reset()
        # per-step buffers in DAQP's order: [box (variables) | general]
        nb = len(box)
        # (the constant entries are those of the set-up vectors)
        self._d_bu, self._d_bl = self._daqp_bounds(l0, u0)
        self._d_nb = nb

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

    def _daqp_solve(self, q, lo_z, hi_z, g, gl, gu):
        """Write this step's data into DAQP's buffers (the values
        :meth:`_daqp_bounds` gives for the OSQP vectors) and solve."""
        nz, npos, nb = 2 * self.horizon, self.n_pos, self._d_nb
        bu, bl = self._d_bu, self._d_bl
        np.maximum(lo_z, -_DAQP_INF, out=bl[nb:nb + nz])
        np.minimum(hi_z, _DAQP_INF, out=bu[nb + nz:nb + 2 * nz])
        if npos:
            np.maximum(gl, -_DAQP_INF, out=bl[nb + 2 * nz:nb + 2 * nz + npos])
            np.minimum(gu, _DAQP_INF, out=bu[nb + 2 * nz + npos:])
            a = self._d_a
            a[2 * nz:2 * nz + npos, :nz] = g
            a[2 * nz + npos:2 * nz + 2 * npos, :nz] = g
            self._d_model.update(A=a, f=q, bupper=bu, blower=bl)
        else:
            self._d_model.update(f=q, bupper=bu, blower=bl)
        x, fval, flag, info = self._d_model.solve()
        ok = flag == 1
        return (ok, np.asarray(x, float) if ok else None,
                "solved" if ok else f"daqp exitflag {flag}", int(flag),
                int(info["iterations"]), float(fval))

    def _position_pattern(self, steps: np.ndarray) -> None:
        """The pattern of ``G``: row ``n`` uses the torques of steps
        ``0..steps[n]``."""
        h = self.horizon
        if np.any(steps < 0) or np.any(steps >= h):
            raise ValueError("position rows must lie within the horizon")
        rows, cols = [], []
        for n_, j in enumerate(steps):
            for c in range(2 * (j + 1)):
                rows.append(n_)
                cols.append(c)
        self._g_rows, self._g_cols = np.array(rows), np.array(cols)

    def _add_position_rows(self, steps: np.ndarray, slack_l2: float) -> None:
        """Append the ``N`` soft position rows and their slacks."""
        _, sp = _osqp()
        h, npos = self.horizon, self.n_pos
        nz = 2 * h
        self._position_pattern(steps)
        self._p = sp.block_diag([self._p, 2.0 * slack_l2 * sp.identity(
            npos)], format="csc")
        ids = np.arange(1, len(self._g_rows) + 1, dtype=float)
        marker = sp.csc_matrix((ids, (self._g_rows, self._g_cols)),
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
        # the same, as flat indices into G (N, 2H)
        self._g_ax_flat = (self._g_rows * nz + self._g_cols)[marks]
        a.data[idx] = 1.0  # placeholder: every solve writes G first
        self._a = a
        self._n = 2 * nz + npos

    def _vectors(self, z0, zref, lower, upper, free=None):
        """The OSQP vectors ``q, l, u`` of the condensed form without
        position rows (fresh arrays; :meth:`solve` writes the same values
        into its buffers)."""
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
              pos_upper=None, free=None, pos_ltv=None) -> QpSolution:
        """Solve for the current state ``z0`` (2,), references ``zref`` and
        bounds ``lower``/``upper`` (each ``(H_p, 2)``; ``+-inf`` allowed).

        With position rows: ``pos_matrix`` (N, 2H) and ``pos_lower`` /
        ``pos_upper`` (N,), bounds on ``G U`` (condensed form); or, for the
        sparse form, ``pos_ltv`` (:class:`~carry_follower.control.predictive.
        LtvRows`) with ``pos_lower``/``pos_upper`` bounding ``G (U -
        U_nominal)``.  ``free`` (2H,) replaces the free response ``Phi z0``
        of the velocities (a disturbance estimate adds to it)."""
        if self.form == "sparse":
            return self._sparse_solve(z0, zref, lower, upper, pos_lower,
                                      pos_upper, free, pos_ltv)
        h = self.horizon
        nz = 2 * h
        z0 = np.asarray(z0, float)
        if free is None:
            free = self.phi @ z0
        else:
            free = np.asarray(free, float)
        zd = np.asarray(zref, float).reshape(nz)
        q, lvec, uvec = self._q, self._l, self._u
        q[:nz] = self._g2t @ (self._qbar * (free - zd))
        lo_z = np.subtract(np.asarray(lower, float).reshape(nz), free,
                           out=lvec[:nz])
        hi_z = np.subtract(np.asarray(upper, float).reshape(nz), free,
                           out=uvec[nz:2 * nz])
        # OSQP's update() silently keeps old data on bad input: check first.
        # (The other entries are constants; a row with one infinite side
        # cannot have l > u unless a value is NaN.)
        bad = (not np.isfinite(q[:nz]).all() or np.isnan(lo_z).any()
               or np.isnan(hi_z).any())
        ax = g = gl = gu = None
        npos = self.n_pos
        if npos:
            if pos_matrix is None:
                raise ValueError("the condensed form needs pos_matrix")
            g = np.asarray(pos_matrix, float)
            gl = lvec[4 * nz:4 * nz + npos]
            gu = uvec[4 * nz + npos:4 * nz + 2 * npos]
            gl[:] = pos_lower
            gu[:] = pos_upper
            ax = g.reshape(-1)[self._g_ax_flat]
            if not np.isfinite(ax).all():
                raise ValueError("position rows not finite; refusing to "
                                 "update")
            bad = bad or np.isnan(gl).any() or np.isnan(gu).any()
        if bad:
            raise ValueError("QP data not finite or l > u; refusing to update")
        t0 = time.perf_counter()
        if self.solver == "daqp":
            ok, x, status, status_val, iters, obj_val = self._daqp_solve(
                q, lo_z, hi_z, g, gl, gu)
            dt = time.perf_counter() - t0
        else:
            res = self._osqp_solve(q, lvec, uvec, ax, None if ax is None
                                   else self._g_ax_idx)
            dt = time.perf_counter() - t0
            info = res.info
            ok = info.status_val == self._osqp_solved
            x = res.x if ok else None
            status, status_val = str(info.status), int(info.status_val)
            iters, obj_val = int(info.iter), float(info.obj_val)
        if ok and not np.isfinite(x).all():
            ok = False
        if not ok:
            return self._failed(status, status_val, iters, dt)
        u_flat = x[:nz]
        return QpSolution(
            success=True, status=status, status_val=status_val,
            iterations=iters, solve_time_s=dt, u=u_flat.reshape(h, 2),
            z=(free + self.gamma @ u_flat).reshape(h, 2),
            slack=np.maximum(x[nz:2 * nz], 0.0).reshape(h, 2),
            objective=obj_val,
            slack_pos=np.maximum(x[2 * nz:], 0.0) if npos else None)

    def _osqp_solve(self, q, lvec, uvec, ax, ax_idx):
        """OSQP's update and solve, for either form: the vectors, and the
        changing matrix entries ``ax`` at ``ax_idx`` when there are any
        (the data were checked before: OSQP keeps old data silently)."""
        if ax is not None:
            self._solver.update(q=q, l=lvec, u=uvec, Ax=ax, Ax_idx=ax_idx)
        else:
            self._solver.update(q=q, l=lvec, u=uvec)
        return self._solver.solve(raise_error=False)

    def _failed(self, status, status_val, iters, dt) -> QpSolution:
        self.reset_warm_start()
        h = self.horizon
        nan = np.full((h, 2), math.nan)
        return QpSolution(
            success=False, status=status, status_val=status_val,
            iterations=iters, solve_time_s=dt, u=nan, z=nan.copy(),
            slack=nan.copy(), objective=math.nan,
            slack_pos=(np.full(self.n_pos, math.nan) if self.n_pos
                       else None))

    # -- the sparse form (OSQP) ---------------------------------------------
    def _sparse_setup(self, predictor, settings) -> None:
        """Variables ``x = [U (2H), Z (2H), S (2H), S_p (N), dTh (H-1),
        dP (2N)]``; ``Z`` the velocities ``z(k+1) .. z(k+H)``.

        Rows: the dynamics ``z(j+1) - Ad z(j) - Bd u(j) = e(j)`` (equality,
        ``e`` from the free response, so that ``Z = free + Gamma U``
        exactly), ``Z + S >= lo``, ``Z - S <= hi``, the torque box,
        ``S >= 0``.  With position rows, the linearization of
        ``prediction.py`` as LTV states (deviations from the nominal plan):
        the heading at the start of each step ``dTh``, and the position at
        each instant ``dP``,

            dTh(j+1) = dTh(j) + a_we dw(j) + a_ue b2 ddelta(j)
            dP(s)    = dP(s-1) + [c_s, s_s] dl_s + l_s [-s_s, c_s] dth_s

        with ``dl_s``, ``dth_s`` the segment's length and mid heading, affine
        in ``dv(j), dw(j), dsigma(j), ddelta(j)`` (``sigma = u_r + u_l``,
        ``delta = u_r - u_l``); then ``lo' <= nu_n . dP(n) + S_p``,
        ``nu_n . dP(n) - S_p <= hi'``, ``S_p >= 0``.  Each row has at most
        nine entries; the ones that depend on the linearization (``c_s, s_s,
        l_s, nu_n``) are rewritten every step in place.
        """
        _, sp = _osqp()
        h, npos = self.horizon, self.n_pos
        nz = 2 * h
        ad, bd = self.ad, self.bd
        iu, iz, isl = 0, nz, 2 * nz
        isp = 3 * nz
        ith = isp + npos
        nth = (h - 1) if npos else 0
        ip = ith + nth
        nvar = ip + 2 * npos
        self._sp_idx = (iu, iz, isl, isp, ith, ip, nvar)
        rows, cols, vals, dyn = [], [], [], []   # dyn: slot or -1

        def add(r, c, v, slot=-1):
            if slot < 0 and v == 0.0:
                return
            rows.append(r)
            cols.append(c)
            vals.append(v)
            dyn.append(slot)

        r = 0
        # dynamics: Z(j) - Ad Z(j-1) - Bd u(j) = e(j)
        for j in range(h):
            for a in range(2):
                add(r + a, iz + 2 * j + a, 1.0)
                for b in range(2):
                    add(r + a, iu + 2 * j + b, -bd[a, b])
                    if j > 0:
                        add(r + a, iz + 2 * (j - 1) + b, -ad[a, b])
            r += 2
        r_dyn = (0, r)
        for k in range(nz):               # Z + S >= lo
            add(r + k, iz + k, 1.0)
            add(r + k, isl + k, 1.0)
        r += nz
        for k in range(nz):               # Z - S <= hi
            add(r + k, iz + k, 1.0)
            add(r + k, isl + k, -1.0)
        r += nz
        for k in range(nz):               # torque box
            add(r + k, iu + k, 1.0)
        r += nz
        for k in range(nz):               # S >= 0
            add(r + k, isl + k, 1.0)
        r += nz
        n_slots = 0
        if npos:
            pr = predictor
            p = pr.points
            if pr.n != npos or pr.horizon != h:
                raise ValueError("predictor does not match the position "
                                 "rows")
            b2 = pr.b2
            # heading: dTh(j+1) - dTh(j) - a_we w(j) - a_ue b2 delta(j) = rhs
            self._r_head = r
            for j in range(h - 1):
                add(r + j, ith + j, 1.0)
                if j > 0:
                    add(r + j, ith + j - 1, -1.0)
                    add(r + j, iz + 2 * (j - 1) + 1, -pr.ang_w_end)
                add(r + j, iu + 2 * j, -pr.ang_u_end * b2)
                add(r + j, iu + 2 * j + 1, pr.ang_u_end * b2)
            r += h - 1
            # positions: x rows then y rows, kinds of dynamic entries:
            # 0 v(j), 1 u_r(j), 2 u_l(j), 3 dTh(j), 4 w(j)  (x: +0, y: +5)
            self._r_pos = r
            slots = []   # (kind, segment) per dynamic entry, in add order
            for axis in range(2):
                for s_ in range(npos):
                    j = s_ // p
                    rr = r + axis * npos + s_
                    add(rr, ip + 2 * s_ + axis, 1.0)
                    if s_ > 0:
                        add(rr, ip + 2 * (s_ - 1) + axis, -1.0)
                    k0 = 5 * axis
                    ent = [(k0 + 1, iu + 2 * j), (k0 + 2, iu + 2 * j + 1)]
                    if j > 0:
                        ent += [(k0 + 0, iz + 2 * (j - 1)),
                                (k0 + 3, ith + j - 1),
                                (k0 + 4, iz + 2 * (j - 1) + 1)]
                    for kind, col in ent:
                        add(rr, col, 0.0, len(slots))
                        slots.append((kind, s_))
            r += 2 * npos
            # soft rows on nu . dP: kinds 10 nu_x, 11 nu_y
            self._r_soft = r
            for half, sgn in ((0, 1.0), (1, -1.0)):
                for n_ in range(npos):
                    rr = r + half * npos + n_
                    for axis in range(2):
                        add(rr, ip + 2 * n_ + axis, 0.0, len(slots))
                        slots.append((10 + axis, n_))
                    add(rr, isp + n_, sgn)
            r += 2 * npos
            for n_ in range(npos):        # S_p >= 0
                add(r + n_, isp + n_, 1.0)
            r += npos
            n_slots = len(slots)
            kinds = np.array([k for k, _ in slots])
            segs = np.array([s_ for _, s_ in slots])
            # each step: the dynamic values are K.ravel()[flat], K (12, N)
            self._sp_flat = kinds * npos + segs
            self._sp_k = np.empty((12, npos))
            mm = np.tile(np.arange(p), h)
            jj = np.repeat(np.arange(h), p)
            self._sp_seg = (pr.seg_v[mm], pr.seg_u[mm] * pr.b1,
                            pr.ang_w_mid[mm], pr.ang_u_mid[mm] * b2)
            self._sp_jj = jj
            self._head_consts = (pr.ang_w_end, pr.ang_u_end * b2)
        nrow = r
        ids = np.arange(1, len(rows) + 1, dtype=float)
        marker = sp.csc_matrix((ids, (rows, cols)), shape=(nrow, nvar))
        marker.sort_indices()
        order = marker.data.astype(int) - 1      # entry id per data slot
        vals = np.asarray(vals, float)[order]
        dyn = np.asarray(dyn)[order]
        a = sp.csc_matrix((vals, marker.indices.copy(),
                           marker.indptr.copy()), shape=(nrow, nvar))
        pos = np.flatnonzero(dyn >= 0)
        self._sp_ax_idx = pos
        self._sp_ax_slot = dyn[pos]
        if n_slots:
            self._sp_ax_flat = self._sp_flat[self._sp_ax_slot]
        # cost: 1/2 x'Px + q'x with P = 2 diag(R, Q, w2, w2)
        pdiag = np.concatenate([2.0 * self._rbar, 2.0 * self._qbar,
                                np.full(nz + npos, 2.0 * self._slack_l2),
                                np.zeros(nth + 2 * npos)])
        self._p = sp.diags(pdiag, format="csc")
        self._a = a
        self._n = nvar
        q = np.zeros(nvar)
        q[isl:isp + npos] = self.slack_l1
        lvec = np.zeros(nrow)
        uvec = np.zeros(nrow)
        r0 = r_dyn[1]
        lvec[r0:r0 + nz], uvec[r0:r0 + nz] = -1.0, _INF
        lvec[r0 + nz:r0 + 2 * nz], uvec[r0 + nz:r0 + 2 * nz] = -_INF, 1.0
        lvec[r0 + 2 * nz:r0 + 3 * nz] = self._ulo
        uvec[r0 + 2 * nz:r0 + 3 * nz] = self._uhi
        lvec[r0 + 3 * nz:r0 + 4 * nz], uvec[r0 + 3 * nz:r0 + 4 * nz] = 0, _INF
        if npos:
            rs = self._r_soft
            lvec[rs:rs + npos], uvec[rs:rs + npos] = -1.0, _INF
            lvec[rs + npos:rs + 2 * npos] = -_INF
            uvec[rs + npos:rs + 2 * npos] = 1.0
            lvec[rs + 2 * npos:], uvec[rs + 2 * npos:] = 0.0, _INF
            a.data[pos] = 1.0  # placeholder: every solve writes them first
        self._q, self._l, self._u = q, lvec, uvec
        self._r_vel = r0
        self._solver.setup(P=self._p, q=q, A=a, l=lvec, u=uvec, **settings)

    def _sparse_solve(self, z0, zref, lower, upper, pos_lower, pos_upper,
                      free, ltv) -> QpSolution:
        h, npos = self.horizon, self.n_pos
        nz = 2 * h
        iu, iz, isl, isp, ith, ip, nvar = self._sp_idx
        z0 = np.asarray(z0, float)
        q, lvec, uvec = self._q, self._l, self._u
        zd = np.asarray(zref, float).reshape(nz)
        np.multiply(-2.0 * self._qbar, zd, out=q[iz:iz + nz])
        # dynamics right-hand side: e(0) = free(1), e(j) = free(j+1) - Ad
        # free(j); without a free response given, e = [Ad z0, 0, ...]
        e = lvec[:nz]
        if free is None:
            e[:2] = self.ad @ z0
            e[2:] = 0.0
        else:
            f = np.asarray(free, float).reshape(h, 2)
            e[:2] = f[0]
            e[2:] = (f[1:] - f[:-1] @ self.ad.T).reshape(-1)
        uvec[:nz] = e
        r0 = self._r_vel
        lo = lvec[r0:r0 + nz]
        hi = uvec[r0 + nz:r0 + 2 * nz]
        lo[:] = np.asarray(lower, float).reshape(nz)
        hi[:] = np.asarray(upper, float).reshape(nz)
        bad = (not np.isfinite(q[iz:iz + nz]).all()
               or not np.isfinite(e).all() or np.isnan(lo).any()
               or np.isnan(hi).any())
        ax = None
        if npos:
            if ltv is None:
                raise ValueError("the sparse form needs pos_ltv")
            ax = self._ltv_values(z0, free, ltv, lvec, uvec)
            rs = self._r_soft
            gl = lvec[rs:rs + npos]
            gu = uvec[rs + npos:rs + 2 * npos]
            gl[:] = pos_lower
            gu[:] = pos_upper
            if not np.isfinite(ax).all():
                raise ValueError("position rows not finite; refusing to "
                                 "update")
            bad = bad or np.isnan(gl).any() or np.isnan(gu).any()
        if bad:
            raise ValueError("QP data not finite or l > u; refusing to update")
        t0 = time.perf_counter()
        res = self._osqp_solve(q, lvec, uvec, ax, None if ax is None
                               else self._sp_ax_idx)
        dt = time.perf_counter() - t0
        info = res.info
        ok = info.status_val == self._osqp_solved
        status, status_val = str(info.status), int(info.status_val)
        iters = int(info.iter)
        x = res.x
        if not ok or not np.isfinite(x).all():
            return self._failed(status, status_val, iters, dt)
        # the objective as the condensed form counts it (without the
        # constant (free - Z^d)' Q (free - Z^d)): the two forms differ by
        # constants only
        fr = self.phi @ z0 if free is None else np.asarray(free, float)
        qb = self._qbar
        obj = float(info.obj_val) + float(zd @ (qb * zd)) - float(
            (fr - zd) @ (qb * (fr - zd)))
        return QpSolution(
            success=True, status=status, status_val=status_val,
            iterations=iters, solve_time_s=dt,
            u=x[iu:iu + nz].reshape(h, 2), z=x[iz:iz + nz].reshape(h, 2),
            slack=np.maximum(x[isl:isl + nz], 0.0).reshape(h, 2),
            objective=obj,
            slack_pos=np.maximum(x[isp:isp + npos], 0.0) if npos else None)

    def _ltv_values(self, z0, free, ltv, lvec, uvec) -> np.ndarray:
        """This step's entries of the LTV rows (into ``A``) and their
        right-hand sides (into ``lvec``/``uvec``, equality rows)."""
        h, npos = self.horizon, self.n_pos
        ub = np.asarray(ltv.u_nominal, float).reshape(-1)
        fr = self.phi @ z0 if free is None else np.asarray(free, float)
        zb = (fr + self.gamma @ ub).reshape(h, 2)   # nominal z(1..H)
        # nominal velocities at the start of step j (j = 0: the measured
        # state, not a variable: its deviation is zero)
        vb = np.empty(h)
        wb = np.empty(h)
        vb[0] = wb[0] = 0.0
        vb[1:], wb[1:] = zb[:-1, 0], zb[:-1, 1]
        ubr = ub.reshape(h, 2)
        sig = ubr[:, 0] + ubr[:, 1]
        dlt = ubr[:, 0] - ubr[:, 1]
        seg_v, seg_u, awm, aum = self._sp_seg
        jj = self._sp_jj
        c = np.cos(ltv.headings)
        s = np.sin(ltv.headings)
        ln = np.asarray(ltv.lengths, float)
        ls, lc = ln * s, ln * c
        k = self._sp_k
        # x row: dP_x - dP_x(prev) - c dl + l s dth = 0
        k[0] = -c * seg_v
        k[1] = -c * seg_u + ls * aum
        k[2] = -c * seg_u - ls * aum
        k[3] = ls
        k[4] = ls * awm
        # y row: dP_y - dP_y(prev) - s dl - l c dth = 0
        k[5] = -s * seg_v
        k[6] = -s * seg_u - lc * aum
        k[7] = -s * seg_u + lc * aum
        k[8] = -lc
        k[9] = -lc * awm
        nu = np.asarray(ltv.normals, float)
        k[10] = nu[:, 0]
        k[11] = nu[:, 1]
        # right-hand sides: the nominal parts of dl and dth
        dl_b = seg_v * vb[jj] + seg_u * sig[jj]
        dth_b = awm * wb[jj] + aum * dlt[jj]
        rp = self._r_pos
        rx = lvec[rp:rp + npos]
        np.subtract(ls * dth_b, c * dl_b, out=rx)
        uvec[rp:rp + npos] = rx
        ry = lvec[rp + npos:rp + 2 * npos]
        np.negative(s * dl_b + lc * dth_b, out=ry)
        uvec[rp + npos:rp + 2 * npos] = ry
        pr_e, pr_u = self._head_consts
        rh = lvec[self._r_head:self._r_head + h - 1]
        np.negative(pr_e * wb[:-1] + pr_u * dlt[:-1], out=rh)
        uvec[self._r_head:self._r_head + h - 1] = rh
        return k.reshape(-1)[self._sp_ax_flat]

    def reset_warm_start(self) -> None:
        if self.solver == "daqp":
            self._daqp_reset()
            return
        self._solver.warm_start(x=np.zeros(self._n),
                                y=np.zeros(self._a.shape[0]))
