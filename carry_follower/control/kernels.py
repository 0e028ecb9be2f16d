"""The controller step's array work as compiled loops, for the realtime
node.

Free-running, the controller node steps once per period and sleeps in
between, and a step that follows a pause runs several times slower than
one of a back-to-back replay (docs/rate.md: 1.0 ms against 0.24 ms at
the default).  The step is Python around a QP: some 150 small NumPy
operations, each paying the interpreter's and NumPy's dispatch, which is
what a pause makes slow.  These functions do the largest parts of that
work, the blocked linearization of the follower's positions, the band's
rows, the relinearization check and the blocked QP's data and result, as
loops that `Numba
<https://numba.pydata.org>`_ compiles, one call each.

They compute what :mod:`~carry_follower.control.prediction` and
:mod:`~carry_follower.control.predictive` compute with NumPy, in another
order of summation: equal to rounding (``test/test_kernels.py`` holds
the torques to 1e-9 and the rows to 1e-12 along a drive), not bit for
bit.  So the core simulator,
lockstep runs and every figure of the package use the NumPy code, and
only the free-running controller node uses these
(``follower_controller``'s ``compiled_step``); without Numba installed
it runs the NumPy code and says so.

Numba is optional (``requirements.txt`` pins it; nothing else imports
it).  The functions compile on first use and are cached on disk
(``cache=True``: beside this file in ``__pycache__``, or under
``NUMBA_CACHE_DIR``); :func:`warm_up` compiles them, so a node does it
while it configures, not in its first step.
"""

from __future__ import annotations

import math

import numpy as np

try:  # optional: the NumPy code runs without it
    import numba
except ImportError:  # pragma: no cover - exercised where numba is absent
    numba = None


def available() -> bool:
    """Whether Numba is installed (the compiled functions can be used)."""
    return numba is not None


def require() -> None:
    """For a caller about to use the compiled functions: ``RuntimeError``
    when Numba is not installed."""
    if not available():
        raise RuntimeError("compiled kernels need numba, which is not "
                           "installed")


def _jit(fn):
    if numba is None:
        return fn
    return numba.njit(cache=True, nogil=True)(fn)


@_jit
def _lengths_headings(pose, z0, w, len_z, len_w, th_z, th_w, lus, thus):
    """The segments' lengths and headings from their torque parts ``lus``
    and ``thus`` (``len_u @ u``, ``th_u @ u``)."""
    n = lus.shape[0]
    lengths = np.empty(n)
    heads = np.empty(n)
    for i in range(n):
        lengths[i] = len_z[i] * z0[0] + lus[i] + len_w[i] * w[0]
        heads[i] = pose[2] + th_z[i] * z0[1] + thus[i] + th_w[i] * w[1]
    return lengths, heads


@_jit
def linearize_blocked(pose, z0, un, w, len_z, len_w, th_z, th_w, len_u,
                      th_u, len_ub, th_ub, rows):
    """:meth:`HorizonPredictor.linearize_blocked` at the instants ``rows``
    (sorted, every instant: ``arange(N)``): ``(lengths, headings,
    positions, jac_x, jac_y, ju_nominal)``."""
    n = len_u.shape[0]
    nb = len_ub.shape[1]
    nr = rows.shape[0]
    pos = np.empty((n, 2))
    jx = np.empty((nr, nb))
    jy = np.empty((nr, nb))
    ju = np.empty((2, nr))
    acc_x = np.zeros(nb)
    acc_y = np.zeros(nb)
    lus = np.dot(len_u, un)
    thus = np.dot(th_u, un)
    lengths, heads = _lengths_headings(pose, z0, w, len_z, len_w, th_z, th_w,
                                       lus, thus)
    px, py, ux, uy = pose[0], pose[1], 0.0, 0.0
    k = 0
    for i in range(n):
        lu = lus[i]
        thu = thus[i]
        li = lengths[i]
        hi = heads[i]
        c = math.cos(hi)
        s = math.sin(hi)
        lc = li * c
        ls = li * s
        px += lc
        py += ls
        pos[i, 0] = px
        pos[i, 1] = py
        # [c; s] len_ub - [l s; -l c] th_ub, summed over the segments
        for b in range(nb):
            acc_x[b] += c * len_ub[i, b] - ls * th_ub[i, b]
            acc_y[b] += s * len_ub[i, b] + lc * th_ub[i, b]
        ux += c * lu - ls * thu
        uy += s * lu + lc * thu
        if k < nr and rows[k] == i:
            for b in range(nb):
                jx[k, b] = acc_x[b]
                jy[k, b] = acc_y[b]
            ju[0, k] = ux
            ju[1, k] = uy
            k += 1
    return lengths, heads, pos, jx, jy, ju


@_jit
def blocked_band_rows(fol, lead, f_pose, l_pose, lo, hi, margin, rho, jx,
                      jy, ju):
    """The blocked position rows of :meth:`PredictiveBand._rows_at` without
    a hedge: ``(normals, lower, upper, g, pos_lower, pos_upper)``."""
    nr, nb = jx.shape
    nu = np.empty((nr, 2))
    lower = np.empty(nr)
    upper = np.empty(nr)
    g = np.empty((nr, nb))
    pl = np.empty(nr)
    pu = np.empty(nr)
    d0 = math.hypot(f_pose[0] - l_pose[0], f_pose[1] - l_pose[1])
    a = lo + margin
    bb = hi - margin
    for k in range(nr):
        rx = fol[k, 0] - lead[k, 0]
        ry = fol[k, 1] - lead[k, 1]
        dist = math.hypot(rx, ry)
        if dist > 1e-9:
            nx = rx / dist
            ny = ry / dist
        else:
            # on top of the leader: push back along the follower's heading
            nx = -math.cos(f_pose[2])
            ny = -math.sin(f_pose[2])
        nu[k, 0] = nx
        nu[k, 1] = ny
        lower[k] = a + rho[k] * (d0 - a)
        upper[k] = bb + rho[k] * (d0 - bb)
        for b in range(nb):
            g[k, b] = nx * jx[k, b] + ny * jy[k, b]
        const = nx * rx + ny * ry - (nx * ju[0, k] + ny * ju[1, k])
        pl[k] = lower[k] - const
        pu[k] = upper[k] - const
    return nu, lower, upper, g, pl, pu


@_jit
def relinearization_check(pose, z0, u, w, len_z, len_w, th_z, th_w, len_u,
                          th_u, lin_pos, lin_heads, lin_lengths, u_nominal):
    """The follower's (nonlinear) positions for torques ``u`` and their
    largest distance, per coordinate, from the linearization's first-order
    positions: :meth:`HorizonPredictor.positions` and the error the step
    judges with :meth:`HorizonPredictor.linearized_positions`."""
    n = len_u.shape[0]
    pos = np.empty((n, 2))
    du = u - u_nominal
    lengths, heads = _lengths_headings(pose, z0, w, len_z, len_w, th_z, th_w,
                                       np.dot(len_u, u), np.dot(th_u, u))
    dls = np.dot(len_u, du)
    dths = np.dot(th_u, du)
    px, py, qx, qy = pose[0], pose[1], 0.0, 0.0
    err = 0.0
    for i in range(n):
        dl = dls[i]
        dth = dths[i]
        li = lengths[i]
        hi = heads[i]
        px += li * math.cos(hi)
        py += li * math.sin(hi)
        pos[i, 0] = px
        pos[i, 1] = py
        c = math.cos(lin_heads[i])
        s = math.sin(lin_heads[i])
        ld = lin_lengths[i] * dth
        qx += c * dl - s * ld
        qy += s * dl + c * ld
        e = max(abs(lin_pos[i, 0] + qx - px), abs(lin_pos[i, 1] + qy - py))
        if e > err:
            err = e
    return pos, err


@_jit
def blocked_qp_data(free, zd, lower, upper, kz, g2t, g, gl, gu, f, bl, bu,
                    a, nu, nv, nr, r0, inf):
    """:meth:`BlockedQp.solve`'s data, written into its arrays: the
    gradient ``f[:nu]``, the velocity rows' bounds, the position rows
    ``g`` (both signs) and their bounds, clipped to DAQP's infinity.
    True if a value is not finite where it must be (nothing is solved)."""
    d = free - zd
    fu = np.dot(g2t, d)
    bad = False
    for i in range(nu):
        f[i] = fu[i]
    for i in range(f.shape[0]):
        if not math.isfinite(f[i]):
            bad = True
    for k in range(kz.shape[0]):
        j = kz[k]
        lo = lower[j] - free[j]
        hi = upper[j] - free[j]
        if math.isnan(lo) or math.isnan(hi):
            bad = True
        bl[nv + k] = max(lo, -inf)
        bu[nv + nr + k] = min(hi, inf)
    npos = g.shape[0]
    for r in range(npos):
        for b in range(g.shape[1]):
            a[r0 + r, b] = g[r, b]
            a[r0 + npos + r, b] = g[r, b]
        if math.isnan(gl[r]) or math.isnan(gu[r]):
            bad = True
        bl[nv + r0 + r] = max(gl[r], -inf)
        bu[nv + r0 + npos + r] = min(gu[r], inf)
    return bad


@_jit
def blocked_qp_result(x, t, gb, ev, ep, free, kz, nu, nsv):
    """The torques, velocities and slacks of a solved blocked QP:
    ``(u, z, slack, slack_pos)`` (flat; ``slack_pos`` empty without
    position rows)."""
    ub = x[:nu]
    u = np.dot(t, ub)
    z = free + np.dot(gb, ub)
    sv = np.maximum(x[nu:nu + nsv], 0.0)
    slack = np.zeros(free.shape[0])
    sk = np.dot(ev, sv)
    for k in range(kz.shape[0]):
        slack[kz[k]] = sk[k]
    if ep.shape[0]:
        slack_pos = np.dot(ep, np.maximum(x[nu + nsv:], 0.0))
    else:
        slack_pos = np.zeros(0)
    return u, z, slack, slack_pos


def warm_up() -> None:
    """Compile (or load from the cache) every function here, on small
    arrays of the types a step passes."""
    n, m, nb = 4, 4, 2
    f = np.zeros
    rows = np.arange(n, dtype=np.int64)
    lengths, heads, pos, jx, jy, ju = linearize_blocked(
        f(3), f(2), f(m), f(2), f(n), f(n), f(n), f(n), f((n, m)), f((n, m)),
        f((n, nb)), f((n, nb)), rows)
    blocked_band_rows(pos, pos + 1.0, f(3), f(3), 0.4, 0.6, 0.0, f(n), jx, jy,
                      ju)
    relinearization_check(f(3), f(2), f(m), f(2), f(n), f(n), f(n), f(n),
                          f((n, m)), f((n, m)), pos, heads, lengths, f(m))
    kz = np.arange(2, dtype=np.int64)
    nv = 3 * nb
    blocked_qp_data(f(m), f(m), f(m), f(m), kz, f((nb, m)), f((n, nb)),
                    f(n), f(n), f(nv), f(nv + 2 + 2 * n), f(nv + 2 + 2 * n),
                    f((2 + 2 * n, nv)), nb, nv, 1, 2, 1e30)
    blocked_qp_result(f(nv), f((m, nb)), f((m, nb)), f((2, 2)), f((n, 2)),
                      f(m), kz, nb, 2)
