"""Input blocking: a QP whose size does not grow with the horizon.

At a high control rate a 0.5 s look-ahead is many samples (50 at 100 Hz).
With one torque pair per sample, the condensed QP of ``qp.py`` has ``2 H_p``
torques, ``2 H_p`` velocity slacks and one slack per position row, and a
dense solver's cost grows like the cube of that.  Here the torques are
*held over blocks of samples*: the first sample is free (it is the torque
that is applied, so the controller can react to every sample), and the rest
of the horizon is split into ``B - 1`` blocks, ``U = T U_b`` with ``T`` the
``(2 H_p, 2 B)`` blocking matrix.  The prediction still runs at the control
rate over the whole horizon; only the decision is coarser.

The problem is the one of ``qp.py`` in the blocked decision:

    min  (Z - Z^d)' Qbar (Z - Z^d) + U' Rbar U + w1 1'(S + S_p)
         + w2 (S'S + S_p'S_p),      Z = free + Gamma T U_b,  U = T U_b
    s.t. Z_K + S >= zmin_K,   Z_K - S <= zmax_K        (K: block ends)
         lo_p <= G_b U_b + S_p,   G_b U_b - S_p <= hi_p
         umin <= U_b <= umax,  S >= 0,  S_p >= 0

The velocity bounds are kept at the block ends only: under a torque held
constant the first-order velocity response is monotone, so its extremes
over a block are at the block's ends (the first block's start is the
measured state).  Its Hessian depends on the model alone and is factored
once by DAQP; each sample writes the gradient, the bounds and the position
rows ``G_b`` (``N x 2B``).  With ``B = H_p`` every block is one sample and
the problem is the full one (the test compares both).
"""

from __future__ import annotations

import math
import time

import numpy as np

from .qp import QpSolution, prediction_matrices

#: DAQP's infinity (its DAQP_INF): bounds beyond are treated as absent.
_DAQP_INF = 1e30


def block_lengths(horizon: int, move_blocks: int) -> tuple[int, ...] | None:
    """The blocks' lengths in samples (sum ``horizon``): the first sample
    alone, the rest split as evenly as possible into ``move_blocks - 1``
    blocks, the longer ones last.  ``None`` when ``move_blocks`` is 0 or at
    least ``horizon`` (one block per sample: no blocking)."""
    h, b = int(horizon), int(move_blocks)
    if b <= 0 or b >= h:
        return None
    if b == 1:
        return (h,)
    rest, n = h - 1, b - 1
    base, extra = divmod(rest, n)
    return (1,) + tuple(base + (1 if i >= n - extra else 0)
                        for i in range(n))


def blocking_matrix(lengths) -> np.ndarray:
    """``T`` (2H x 2B): sample ``j``'s torques are block ``b``'s."""
    lengths = [int(x) for x in lengths]
    h, b = sum(lengths), len(lengths)
    t = np.zeros((2 * h, 2 * b))
    j = 0
    for k, n in enumerate(lengths):
        for _ in range(n):
            t[2 * j, 2 * k] = 1.0
            t[2 * j + 1, 2 * k + 1] = 1.0
            j += 1
    return t


def block_ends(lengths) -> np.ndarray:
    """Indices into ``Z = z(k+1) .. z(k+H)`` of each block's last sample."""
    return np.cumsum(np.asarray(lengths, int)) - 1


def band_rows(times: np.ndarray, spacing: float) -> np.ndarray | None:
    """Which prediction instants carry a band row when the rows are
    ``spacing`` seconds apart: for each multiple of ``spacing`` up to the
    horizon's end, the first instant at or after it (within a
    microsecond), and always the last instant.  ``None`` for
    ``spacing == 0`` (every instant)."""
    if spacing <= 0.0:
        return None
    times = np.asarray(times, float)
    end = float(times[-1])
    marks = np.arange(1, int(math.floor(end / spacing + 1e-9)) + 1) * spacing
    idx = np.searchsorted(times, marks - 1e-6)
    idx = np.unique(np.concatenate([idx[idx < times.size],
                                    [times.size - 1]]))
    return idx


class BlockedQp:
    """The blocked problem, solved with DAQP (dense, dual active set):
    set up once, then :meth:`solve` every sample, with the interface of
    :class:`~carry_follower.control.qp.RhcQp` (the condensed form)."""

    solver = "daqp"
    form = "blocked"

    def __init__(self, ad, bd, horizon: int, lengths, q_diag, r_diag,
                 torque_min: float, torque_max: float, slack_l1: float,
                 slack_l2: float, pos_row_steps=None, max_iter: int = 10000):
        """``pos_row_steps`` (N,): the sample each position row's instant
        lies in (``None``: no position rows).  The position rows of one
        block share one slack (an exact penalty on their largest
        violation), the velocity rows have one each, so the QP has ``5 B``
        variables however many rows the horizon holds; while the rows can
        be met the slacks are zero and the solution is that of one slack
        per row.  (One slack for all position rows would not do: a far
        instant that cannot be met would then excuse every near one.)"""
        import daqp
        self.horizon = h = int(horizon)
        self.lengths = tuple(int(x) for x in lengths)
        if sum(self.lengths) != h:
            raise ValueError(f"blocks {self.lengths} do not sum to the "
                             f"horizon {h}")
        self.ad, self.bd = np.asarray(ad, float), np.asarray(bd, float)
        self.phi, self.gamma = prediction_matrices(self.ad, self.bd, h)
        self.t = blocking_matrix(self.lengths)
        nb = len(self.lengths)
        steps = (np.zeros(0, int) if pos_row_steps is None
                 else np.asarray(pos_row_steps, int))
        if np.any(steps < 0) or np.any(steps >= h):
            raise ValueError("position rows must lie within the horizon")
        self.n_pos = npos = steps.size
        nu = 2 * nb                       # torques
        nr = 2 * nb                       # velocity rows (block ends)
        # which slack variable each row has: velocity rows their own, the
        # position rows their block's (only blocks that have rows)
        ev = np.eye(nr)
        block_of = np.repeat(np.arange(nb), self.lengths)[steps]
        groups = np.unique(block_of)
        ep = (block_of[:, None] == groups[None, :]).astype(float)
        self._ev, self._ep = ev, ep
        nsv, nsp = ev.shape[1], ep.shape[1]
        self._nu, self._nr, self._nsv = nu, nr, nsv
        self.n_var = nv = nu + nsv + nsp
        self.ends = block_ends(self.lengths)
        kz = np.stack([2 * self.ends, 2 * self.ends + 1], 1).reshape(-1)
        self._kz = kz                     # rows of Z that are bounded
        self._gb = self.gamma @ self.t    # (2H, 2B)
        qbar = np.tile(np.asarray(q_diag, float), h)
        rbar = np.tile(np.asarray(r_diag, float), h)
        self.slack_l1 = float(slack_l1)
        self.torque_min, self.torque_max = float(torque_min), float(torque_max)
        hess = np.zeros((nv, nv))
        hess[:nu, :nu] = 2.0 * (self._gb.T @ (qbar[:, None] * self._gb)
                                + self.t.T @ (rbar[:, None] * self.t))
        idx = np.arange(nu, nv)
        hess[idx, idx] = 2.0 * float(slack_l2)
        self._hess = hess
        # gradient: 2 Gb' Qbar (free - zd) on U_b, w1 on the slacks
        self._g2t = 2.0 * self._gb.T * qbar[None, :]   # (2B, 2H)
        self._f = np.empty(nv)
        self._f[nu:] = self.slack_l1
        # general rows: [Gk +Ev 0; Gk -Ev 0; Gp 0 +Ep; Gp 0 -Ep]
        m = 2 * nr + 2 * npos
        self._r0 = r0 = 2 * nr            # first position row
        a = np.zeros((m, nv))
        gk = self._gb[kz]                                  # (2B, 2B)
        a[:nr, :nu] = gk
        a[:nr, nu:nu + nsv] = ev
        a[nr:r0, :nu] = gk
        a[nr:r0, nu:nu + nsv] = -ev
        if npos:
            a[r0:r0 + npos, nu + nsv:] = ep
            a[r0 + npos:, nu + nsv:] = -ep
        self._a = a
        # bounds, DAQP order: simple bounds on every variable, then rows
        self._bu = np.empty(nv + m)
        self._bl = np.empty(nv + m)
        self._bu[:nu] = self.torque_max
        self._bl[:nu] = self.torque_min
        self._bu[nu:nv] = _DAQP_INF
        self._bl[nu:nv] = 0.0
        self._bu[nv:nv + nr] = _DAQP_INF             # Gk U + S >= lo
        self._bl[nv + nr:nv + r0] = -_DAQP_INF       # Gk U - S <= hi
        if npos:
            self._bu[nv + r0:nv + r0 + npos] = _DAQP_INF
            self._bl[nv + r0 + npos:] = -_DAQP_INF
        self._daqp = daqp
        self._max_iter = int(max_iter)
        self._model = daqp.Model()
        self._setup()

    def _setup(self) -> None:
        nv, nr, r0, npos = self.n_var, self._nr, self._r0, self.n_pos
        bu, bl = self._bu.copy(), self._bl.copy()
        # a feasible placeholder until the first solve writes real data
        bl[nv:nv + nr] = -1.0
        bu[nv + nr:nv + r0] = 1.0
        if npos:
            bl[nv + r0:nv + r0 + npos] = -1.0
            bu[nv + r0 + npos:] = 1.0
        self._model.setup(self._hess, self._f.copy(), self._a.copy(), bu, bl)
        st = self._model.settings
        st["iter_limit"] = self._max_iter
        self._model.settings = st

    #: ``True``: :meth:`solve` writes the QP's data and reads its result
    #: with the compiled loops of :mod:`~carry_follower.control.kernels`
    kernels = False

    def use_kernels(self, on: bool = True) -> None:
        """Compiled loops for the data and the result (``kernels``); equal
        to the NumPy code to rounding.  Needs Numba."""
        if on:
            from . import kernels
            kernels.require()
            self._k = kernels
            c = np.ascontiguousarray
            self._kz64 = c(self._kz, np.int64)
            self._g2t_c = c(self._g2t, float)
            self._t_c, self._gb_c = c(self.t, float), c(self._gb, float)
            self._ev_c, self._ep_c = c(self._ev, float), c(self._ep, float)
        self.kernels = bool(on)

    def reset_warm_start(self) -> None:
        self._model = self._daqp.Model()
        self._setup()

    def solve(self, z0, zref, lower, upper, pos_matrix=None, pos_lower=None,
              pos_upper=None, free=None, pos_ltv=None) -> QpSolution:
        """As :meth:`RhcQp.solve`; ``pos_matrix`` is ``G_b`` (N x 2B)."""
        if pos_ltv is not None:
            raise ValueError("the blocked QP takes the position rows as "
                             "G_b, not as LTV rows")
        h = self.horizon
        nz = 2 * h
        nu, nr, r0 = self._nu, self._nr, self._r0
        nv, npos, nsv = self.n_var, self.n_pos, self._nsv
        free = (self.phi @ np.asarray(z0, float) if free is None
                else np.asarray(free, float))
        zd = np.asarray(zref, float).reshape(nz)
        if self.kernels and npos:
            return self._solve_compiled(free, zd, lower, upper, pos_matrix,
                                        pos_lower, pos_upper)
        f = self._f
        f[:nu] = self._g2t @ (free - zd)
        kz = self._kz
        lo = np.asarray(lower, float).reshape(nz)[kz] - free[kz]
        hi = np.asarray(upper, float).reshape(nz)[kz] - free[kz]
        bu, bl = self._bu, self._bl
        np.maximum(lo, -_DAQP_INF, out=bl[nv:nv + nr])
        np.minimum(hi, _DAQP_INF, out=bu[nv + nr:nv + r0])
        bad = (not np.isfinite(f).all() or np.isnan(lo).any()
               or np.isnan(hi).any())
        if npos:
            g = self._position_matrix(pos_matrix)
            a = self._a
            a[r0:r0 + npos, :nu] = g
            a[r0 + npos:, :nu] = g
            gl = np.asarray(pos_lower, float)
            gu = np.asarray(pos_upper, float)
            bad = bad or np.isnan(gl).any() or np.isnan(gu).any()
            np.maximum(gl, -_DAQP_INF, out=bl[nv + r0:nv + r0 + npos])
            np.minimum(gu, _DAQP_INF, out=bu[nv + r0 + npos:])
        if bad:
            raise ValueError("QP data not finite; refusing to update")
        x, fval, flag, info, dt, failed = self._update_and_solve(bool(npos))
        if failed is not None:
            return failed
        ub = x[:nu]
        u = self.t @ ub
        slack = np.zeros(nz)
        slack[kz] = self._ev @ np.maximum(x[nu:nu + nsv], 0.0)
        return QpSolution(
            success=True, status="solved", status_val=int(flag),
            iterations=int(info["iterations"]), solve_time_s=dt,
            u=u.reshape(h, 2), z=(free + self._gb @ ub).reshape(h, 2),
            slack=slack.reshape(h, 2), objective=float(fval),
            slack_pos=(self._ep @ np.maximum(x[nu + nsv:], 0.0) if npos
                       else None))

    def _position_matrix(self, pos_matrix) -> np.ndarray:
        """``G_b`` as given to :meth:`solve`, checked: present, of its
        shape, finite."""
        if pos_matrix is None:
            raise ValueError("position rows need pos_matrix (G_b)")
        g = np.asarray(pos_matrix, float)
        if g.shape != (self.n_pos, self._nu):
            raise ValueError(f"pos_matrix shape {g.shape}, expected "
                             f"{(self.n_pos, self._nu)}")
        if not np.isfinite(g).all():
            raise ValueError("position rows not finite; refusing to "
                             "update")
        return g

    def _update_and_solve(self, rows: bool):
        """DAQP's update (the position rows of ``A`` too if ``rows``) and
        solve on the data as written: ``(x, fval, flag, info, dt,
        failed)``; ``failed`` is the failed solution to return (warm start
        reset) when DAQP did not solve or gave a non-finite ``x``, else
        None."""
        t0 = time.perf_counter()
        if rows:
            self._model.update(A=self._a, f=self._f, bupper=self._bu,
                               blower=self._bl)
        else:
            self._model.update(f=self._f, bupper=self._bu, blower=self._bl)
        x, fval, flag, info = self._model.solve()
        dt = time.perf_counter() - t0
        ok = flag == 1
        x = np.asarray(x, float) if ok else None
        if ok and not np.isfinite(x).all():
            ok = False
        if ok:
            return x, fval, flag, info, dt, None
        self.reset_warm_start()
        nan = np.full((self.horizon, 2), math.nan)
        npos = self.n_pos
        return None, fval, flag, info, dt, QpSolution(
            success=False, status=f"daqp exitflag {flag}",
            status_val=int(flag), iterations=int(info["iterations"]),
            solve_time_s=dt, u=nan, z=nan.copy(), slack=nan.copy(),
            objective=math.nan,
            slack_pos=np.full(npos, math.nan) if npos else None)

    def _solve_compiled(self, free, zd, lower, upper, pos_matrix, pos_lower,
                        pos_upper) -> QpSolution:
        """:meth:`solve` with position rows, its data and result through
        the compiled loops (``kernels``); the same checks and outcomes."""
        h = self.horizon
        nu, nv = self._nu, self.n_var
        g = np.ascontiguousarray(self._position_matrix(pos_matrix))
        c = np.ascontiguousarray
        free = c(free, float)
        bad = self._k.blocked_qp_data(
            free, c(zd, float), c(lower, float).reshape(-1),
            c(upper, float).reshape(-1), self._kz64, self._g2t_c, g,
            c(pos_lower, float), c(pos_upper, float), self._f, self._bl,
            self._bu, self._a, nu, nv, self._nr, self._r0, _DAQP_INF)
        if bad:
            raise ValueError("QP data not finite; refusing to update")
        x, fval, flag, info, dt, failed = self._update_and_solve(True)
        if failed is not None:
            return failed
        u, z, slack, slack_pos = self._k.blocked_qp_result(
            x, self._t_c, self._gb_c, self._ev_c, self._ep_c, free,
            self._kz64, nu, self._nsv)
        return QpSolution(
            success=True, status="solved", status_val=int(flag),
            iterations=int(info["iterations"]), solve_time_s=dt,
            u=u.reshape(h, 2), z=z.reshape(h, 2), slack=slack.reshape(h, 2),
            objective=float(fval), slack_pos=slack_pos)
