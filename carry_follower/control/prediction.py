"""Positions over the horizon: the follower's, linearized in the torques,
and the leader's, on a constant-twist arc.

The QP's decisions are the torques ``U = [u_r(k), u_l(k), ..., u_l(k+H-1)]``.
The follower's velocities ``z = [v, omega]`` are affine in ``U`` (eq. 22,
exact for the zero-order hold), and so are the distance it travels and the
angle it turns within any part of a step: with ``phi(a, t) = (e^{a t} -
1)/a`` and ``psi(a, t) = (phi(a, t) - t)/a``, over ``[0, t]`` of step ``j``

    int v = phi(a1, t) v_j + psi(a1, t) (b1 (u_r + u_l)_j + w_v)
    int w = phi(a2, t) w_j + psi(a2, t) (b2 (u_r - u_l)_j + w_w)

(``w`` is a constant acceleration disturbance, the disturbance observer's
estimate; zero without it).  The horizon is cut into ``points`` segments per
step; the position at the end of segment ``n`` is

    p_n = p_0 + sum_{s <= n} l_s [cos th_s, sin th_s]

with ``l_s`` the segment's length and ``th_s`` the heading at its middle
(midpoint rule: the error is third order in the segment's duration).  Only
the cosines and sines are nonlinear in ``U``; they are linearized about a
nominal torque sequence (the previous plan shifted one step), which gives
``p_n(U) ~ p_n(U_bar) + J_n (U - U_bar)``.  The affine maps from
``(z_0, U, w)`` to ``l`` and ``th`` depend only on the model and ``T_s``
and are computed once.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .model import DiffDriveModel


def _phi(a: float, t: float) -> float:
    x = a * t
    if abs(x) < 1e-8:
        return t * (1.0 + 0.5 * x)
    return math.expm1(x) / a


def _psi(a: float, t: float) -> float:
    """``int_0^t phi(a, s) ds``."""
    x = a * t
    if abs(x) < 1e-5:
        return 0.5 * t * t * (1.0 + x / 3.0)
    return (_phi(a, t) - t) / a


@dataclass(frozen=True)
class Linearization:
    """The follower's positions at the instants, about a nominal ``U``."""

    times: np.ndarray      # (N,) seconds after the current instant
    u_nominal: np.ndarray  # (2H,)
    positions: np.ndarray  # (N, 2) at the nominal U
    headings: np.ndarray   # (N,) heading at the instants, nominal U
    jac_x: np.ndarray      # (N, 2H) d x_n / d U
    jac_y: np.ndarray      # (N, 2H) d y_n / d U
    lengths: np.ndarray | None = None  # (N,) segment lengths, nominal U
    #: with blocking (:meth:`HorizonPredictor.linearize_blocked`): the
    #: instants that carry rows, ``jac_x``/``jac_y`` at those rows per
    #: blocked torque (rows x 2B), and ``J U_nominal`` at them (2, rows)
    rows: np.ndarray | None = None
    ju_nominal: np.ndarray | None = None

    def positions_at(self, u: np.ndarray) -> np.ndarray:
        """The linearized positions for another torque sequence ``u``."""
        du = np.asarray(u, float).reshape(-1) - self.u_nominal
        return self.positions + np.stack([self.jac_x @ du,
                                          self.jac_y @ du], axis=1)


class HorizonPredictor:
    """Follower positions at ``points`` instants per step over ``H`` steps."""

    def __init__(self, model: DiffDriveModel, ts: float, horizon: int,
                 points: int):
        self.model = model
        self.ts = float(ts)
        self.horizon = h = int(horizon)
        self.points = p = int(points)
        self.n = n = h * p
        a1, a2, b1, b2 = model.a1, model.a2, model.b1, model.b2
        ad = np.array([math.exp(a1 * ts), math.exp(a2 * ts)])
        bd_v = _phi(a1, ts) * b1        # v(k+1) per (u_r + u_l)
        bd_w = _phi(a2, ts) * b2        # omega(k+1) per (u_r - u_l)
        # Velocities at the start of each step j = 0..H-1, affine in
        # (z0, U, w): v_j = cv0[j] v0 + sum_i gv[j, i] (u_r + u_l)_i + cvw[j] w_v
        jj = np.arange(h)
        cv0 = ad[0] ** jj
        cw0 = ad[1] ** jj
        gv = np.zeros((h, h))
        gw = np.zeros((h, h))
        for j in range(h):
            for i in range(j):
                gv[j, i] = ad[0] ** (j - 1 - i) * bd_v
                gw[j, i] = ad[1] ** (j - 1 - i) * bd_w
        # w enters like an input: phi(a, Ts) w per step
        cvw = np.array([sum(ad[0] ** m for m in range(j)) for j in jj]) \
            * _phi(a1, ts)
        cww = np.array([sum(ad[1] ** m for m in range(j)) for j in jj]) \
            * _phi(a2, ts)
        # Within step j at time t: travelled distance and turned angle.
        tau = np.arange(1, p + 1) * ts / p            # segment ends
        tmid = (np.arange(p) + 0.5) * ts / p          # segment middles
        dist_v = np.array([_phi(a1, t) for t in tau])
        dist_u = np.array([_psi(a1, t) for t in tau])
        ang_w_end = _phi(a2, ts)
        ang_u_end = _psi(a2, ts)
        ang_w_mid = np.array([_phi(a2, t) for t in tmid])
        ang_u_mid = np.array([_psi(a2, t) for t in tmid])
        # Segment lengths l_s (s = j p + m) = D(tau_m) - D(tau_{m-1}).
        seg_v = np.diff(np.concatenate([[0.0], dist_v]))   # per v_j
        seg_u = np.diff(np.concatenate([[0.0], dist_u]))   # per b1 sum_j
        # Maps on the sum/difference torques sigma = u_r + u_l and
        # delta = u_r - u_l per step (H each), then to U.
        len_z = np.zeros(n)       # per v0
        len_s = np.zeros((n, h))  # per sigma
        len_w = np.zeros(n)       # per w_v
        th_z = np.zeros(n)        # per omega0
        th_d = np.zeros((n, h))   # per delta
        th_w = np.zeros(n)        # per w_w
        for j in range(h):
            for m in range(p):
                s = j * p + m
                len_z[s] = seg_v[m] * cv0[j]
                len_s[s] = seg_v[m] * gv[j]
                len_s[s, j] += seg_u[m] * b1
                len_w[s] = seg_v[m] * cvw[j] + seg_u[m]
                # heading at the middle of segment s: the turns of the
                # whole steps before j, then part of step j
                for i in range(j):
                    th_z[s] += ang_w_end * cw0[i]
                    th_d[s] += ang_w_end * gw[i]
                    th_d[s, i] += ang_u_end * b2
                    th_w[s] += ang_w_end * cww[i] + ang_u_end
                th_z[s] += ang_w_mid[m] * cw0[j]
                th_d[s] += ang_w_mid[m] * gw[j]
                th_d[s, j] += ang_u_mid[m] * b2
                th_w[s] += ang_w_mid[m] * cww[j] + ang_u_mid[m]
        # sigma_i = U[2i] + U[2i+1], delta_i = U[2i] - U[2i+1]
        to_sigma = np.zeros((h, 2 * h))
        to_delta = np.zeros((h, 2 * h))
        for i in range(h):
            to_sigma[i, 2 * i] = to_sigma[i, 2 * i + 1] = 1.0
            to_delta[i, 2 * i] = 1.0
            to_delta[i, 2 * i + 1] = -1.0
        # per-segment constants for an LTV form of the same prediction (the
        # sparse QP, ``qp.py``): segment s = j p + m of step j
        self.seg_v, self.seg_u = seg_v, seg_u
        self.ang_w_mid, self.ang_u_mid = ang_w_mid, ang_u_mid
        self.ang_w_end, self.ang_u_end = ang_w_end, ang_u_end
        self.b1, self.b2 = b1, b2
        self._len_z, self._len_w = len_z, len_w
        self._len_u = len_s @ to_sigma       # (N, 2H)
        self._th_z, self._th_w = th_z, th_w
        self._th_u = th_d @ to_delta         # (N, 2H)
        self.times = (np.repeat(jj, p) * ts
                      + np.tile(tau, h))     # (N,) segment ends

    def _lengths_headings(self, pose, z0, u, w):
        u = np.asarray(u, float).reshape(-1)
        lengths = self._len_z * z0[0] + self._len_u @ u + self._len_w * w[0]
        heads = (pose[2] + self._th_z * z0[1] + self._th_u @ u
                 + self._th_w * w[1])
        return lengths, heads

    def linearize(self, pose, z0, u_nominal, w=(0.0, 0.0),
                  jacobians: bool = True) -> Linearization:
        """Positions and their Jacobians about ``u_nominal`` (2H,).

        ``jacobians=False`` leaves ``jac_x``/``jac_y`` out (``None``): the
        sparse QP builds the same linearization from ``lengths`` and the
        headings, segment by segment."""
        pose = np.asarray(pose, float)
        z0 = np.asarray(z0, float)
        w = np.asarray(w, float)
        un = np.asarray(u_nominal, float).reshape(-1)
        lengths, heads = self._lengths_headings(pose, z0, un, w)
        cs = np.empty((2, self.n))
        np.cos(heads, out=cs[0])
        np.sin(heads, out=cs[1])
        lcs = lengths * cs                   # [l cos th, l sin th]
        pos = np.empty((self.n, 2))
        pos[:, 0] = pose[0] + np.cumsum(lcs[0])
        pos[:, 1] = pose[1] + np.cumsum(lcs[1])
        jx = jy = None
        if jacobians:
            # both at once: [c; s] len_u - [l s; -l c] th_u, summed over s
            lsm = np.empty((2, self.n))
            lsm[0] = lcs[1]
            np.negative(lcs[0], out=lsm[1])
            j2 = np.cumsum(cs[:, :, None] * self._len_u
                           - lsm[:, :, None] * self._th_u, axis=1)
            jx, jy = j2[0], j2[1]
        return Linearization(times=self.times, u_nominal=un, positions=pos,
                             headings=heads, jac_x=jx, jac_y=jy,
                             lengths=lengths)

    def set_blocking(self, t: np.ndarray) -> None:
        """Also keep the maps per *blocked* torque ``U_b`` (``U = T U_b``,
        ``T`` from :func:`~carry_follower.control.blocking.blocking_matrix`), for
        :meth:`linearize_blocked`."""
        self._len_ub = self._len_u @ t       # (N, 2B)
        self._th_ub = self._th_u @ t

    #: ``True``: :meth:`linearize_blocked` and
    #: :meth:`relinearization_error` run the compiled loops of
    #: :mod:`~carry_follower.control.kernels` (:meth:`use_kernels`).
    kernels = False

    def use_kernels(self, on: bool = True) -> None:
        """Run the blocked linearization and the relinearization check as
        compiled loops (``kernels``), equal to the NumPy code to rounding;
        needs Numba (:func:`~carry_follower.control.kernels.available`)."""
        if on:
            from . import kernels
            kernels.require()
            self._kernels_mod = kernels
            for name in ("_len_z", "_len_w", "_th_z", "_th_w", "_len_u",
                         "_th_u", "_len_ub", "_th_ub"):
                if hasattr(self, name):
                    setattr(self, name, np.ascontiguousarray(
                        getattr(self, name), float))
            self._all_rows = np.arange(self.n, dtype=np.int64)
        self.kernels = bool(on)

    def linearize_blocked(self, pose, z0, u_nominal, w, rows=None
                          ) -> Linearization:
        """:meth:`linearize` with the Jacobians per blocked torque, at the
        instants ``rows`` only (all if ``None``): ``p_n(T U_b) ~ p_n(U_bar)
        + J_n T U_b - J_n U_bar``, ``jac_x``/``jac_y`` being ``J T`` and
        ``ju_nominal`` ``J U_bar``.  The nominal ``U_bar`` (the previous
        plan shifted one sample) need not be blocked.  Cost ``O(N B)``
        besides the nominal prediction."""
        pose = np.asarray(pose, float)
        z0 = np.asarray(z0, float)
        w = np.asarray(w, float)
        un = np.asarray(u_nominal, float).reshape(-1)
        if self.kernels:
            at = (self._all_rows if rows is None
                  else np.asarray(rows, np.int64))
            lengths, heads, pos, jx, jy, ju = \
                self._kernels_mod.linearize_blocked(
                    pose, z0, np.ascontiguousarray(un), w, self._len_z,
                    self._len_w, self._th_z, self._th_w, self._len_u,
                    self._th_u, self._len_ub, self._th_ub, at)
            return Linearization(times=self.times, u_nominal=un,
                                 positions=pos, headings=heads, jac_x=jx,
                                 jac_y=jy, lengths=lengths, rows=rows,
                                 ju_nominal=ju)
        lu = self._len_u @ un
        thu = self._th_u @ un
        lengths = self._len_z * z0[0] + lu + self._len_w * w[0]
        heads = pose[2] + self._th_z * z0[1] + thu + self._th_w * w[1]
        cs = np.empty((2, self.n))
        np.cos(heads, out=cs[0])
        np.sin(heads, out=cs[1])
        lcs = lengths * cs
        pos = np.empty((self.n, 2))
        pos[:, 0] = pose[0] + np.cumsum(lcs[0])
        pos[:, 1] = pose[1] + np.cumsum(lcs[1])
        lsm = np.empty((2, self.n))
        lsm[0] = lcs[1]
        np.negative(lcs[0], out=lsm[1])
        j2 = np.cumsum(cs[:, :, None] * self._len_ub
                       - lsm[:, :, None] * self._th_ub, axis=1)
        ju = np.cumsum(cs * lu - lsm * thu, axis=1)
        if rows is not None:
            j2 = j2[:, rows]
            ju = ju[:, rows]
        return Linearization(times=self.times, u_nominal=un, positions=pos,
                             headings=heads, jac_x=j2[0], jac_y=j2[1],
                             lengths=lengths, rows=rows, ju_nominal=ju)

    def linearized_positions(self, lin: Linearization, u) -> np.ndarray:
        """``lin``'s first-order positions for torques ``u`` (the same as
        ``lin.positions_at(u)``, without needing its Jacobians)."""
        du = np.asarray(u, float).reshape(-1) - lin.u_nominal
        dl = self._len_u @ du
        dth = self._th_u @ du
        c, s = np.cos(lin.headings), np.sin(lin.headings)
        ld = lin.lengths * dth
        return lin.positions + np.stack([np.cumsum(c * dl - s * ld),
                                         np.cumsum(s * dl + c * ld)], axis=1)

    def relinearization_error(self, lin: Linearization, pose, z0, u,
                              w=(0.0, 0.0)) -> tuple[np.ndarray, float]:
        """The (nonlinear) positions for torques ``u`` (:meth:`positions`)
        and their largest coordinate difference from ``lin``'s
        first-order ones (:meth:`linearized_positions`)."""
        if self.kernels:
            return self._kernels_mod.relinearization_check(
                np.asarray(pose, float), np.asarray(z0, float),
                np.ascontiguousarray(u, float), np.asarray(w, float),
                self._len_z, self._len_w, self._th_z, self._th_w,
                self._len_u, self._th_u, lin.positions, lin.headings,
                lin.lengths, np.ascontiguousarray(lin.u_nominal))
        pos = self.positions(pose, z0, u, w)
        err = np.max(np.abs(self.linearized_positions(lin, u) - pos))
        return pos, err

    def positions(self, pose, z0, u, w=(0.0, 0.0)) -> np.ndarray:
        """The (nonlinear) predicted positions for torques ``u``."""
        pose = np.asarray(pose, float)
        lengths, heads = self._lengths_headings(
            pose, np.asarray(z0, float), u, np.asarray(w, float))
        return np.stack([pose[0] + np.cumsum(lengths * np.cos(heads)),
                         pose[1] + np.cumsum(lengths * np.sin(heads))],
                        axis=1)


def leader_arc(pose, twist, times) -> np.ndarray:
    """Leader positions ``(N, 2)`` at ``times`` after now, holding its twist
    (the exact unicycle arc for constant ``(v, omega)``)."""
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    v, w = float(twist[0]), float(twist[1])
    t = np.asarray(times, float)
    out = np.empty((t.shape[0], 2))
    if abs(w) < 1e-9:
        ang = th + 0.5 * w * t
        vt = v * t
        out[:, 0] = x + vt * np.cos(ang)
        out[:, 1] = y + vt * np.sin(ang)
        return out
    th1 = th + w * t
    r = v / w
    out[:, 0] = x + r * (np.sin(th1) - math.sin(th))
    out[:, 1] = y - r * (np.cos(th1) - math.cos(th))
    return out


def leader_ramp_arc(pose, twist, accel, times, ramp_s: float,
                    steps: int = 8) -> np.ndarray:
    """Leader positions ``(N, 2)`` at ``times`` when its twist keeps
    changing at ``accel = [dv/dt, domega/dt]`` for ``ramp_s`` more seconds
    and is held after that (a command step seen mid-ramp); with zero
    ``accel`` this is :func:`leader_arc`.  The ramp is integrated in
    ``steps`` exact constant-twist pieces, the hold on one arc."""
    accel = np.asarray(accel, float)
    if not np.any(accel) or ramp_s <= 0.0:
        return leader_arc(pose, twist, times)
    x = np.asarray(pose, float).copy()
    tw = np.asarray(twist, float).copy()
    h = ramp_s / steps
    t = np.asarray(times, float)
    out = np.empty((t.size, 2))
    done = np.zeros(t.size, bool)
    t0 = 0.0
    for _ in range(steps):
        mid = tw + 0.5 * h * accel
        inside = (~done) & (t <= t0 + h)
        if np.any(inside):
            out[inside] = leader_arc(x, mid, t[inside] - t0)
            done |= inside
        x = np.array([*leader_arc(x, mid, [h])[0], x[2] + mid[1] * h])
        tw = tw + h * accel
        t0 += h
    rest = ~done
    if np.any(rest):
        out[rest] = leader_arc(x, tw, t[rest] - t0)
    return out


def leader_command_arc(pose, twist, command, limits, times,
                       grid_s: float = 0.0025) -> np.ndarray:
    """Leader positions ``(N, 2)`` at ``times`` when it executes
    ``command = [v, omega]`` from now on, as the leader model does
    (``leader.py``): the command clipped to ``limits = (v_max, omega_max,
    accel_max, alpha_max)``, each speed ramping toward it at its
    acceleration limit, then held.  The twist is exact (piecewise linear),
    the heading its exact integral, the position integrated with the
    midpoint rule on a ``grid_s`` grid and interpolated (errors of order
    ``v omega grid_s^2``)."""
    v_max, w_max, a_max, al_max = (float(x) for x in limits)
    x0, y0, th0 = (float(p) for p in pose)
    v0, w0 = float(twist[0]), float(twist[1])
    vc = min(max(float(command[0]), -v_max), v_max)
    wc = min(max(float(command[1]), -w_max), w_max)
    t = np.asarray(times, float)
    end = float(t[-1]) if t.size else 0.0
    # A step asks twice, at the band's instants and at the horizon's, both
    # ending at the horizon: one integration serves both (the same grid).
    key = (x0, y0, th0, v0, w0, vc, wc, a_max, al_max, end, float(grid_s))
    global _COMMAND_ARC_LAST
    last_key, grid = _COMMAND_ARC_LAST   # (one tuple: read and set whole)
    if last_key != key:
        grid = _command_arc_grid(x0, y0, th0, v0, w0, vc, wc, a_max,
                                 al_max, end, grid_s)
        _COMMAND_ARC_LAST = (key, grid)
    tg, xs, ys = grid
    out = np.empty((t.shape[0], 2))
    out[:, 0] = np.interp(t, tg, xs)
    out[:, 1] = np.interp(t, tg, ys)
    return out


#: The last grid :func:`leader_command_arc` integrated, and its key.
_COMMAND_ARC_LAST: tuple = (None, None)


@functools.lru_cache(maxsize=8)
def _arc_times(end: float, grid_s: float):
    """The grid's instants, their midpoints and steps up to ``end``
    (read-only: shared by every call with the same horizon)."""
    m = max(1, int(math.ceil(end / grid_s - 1e-9)))
    tg = np.linspace(0.0, end, m + 1)
    tm = 0.5 * (tg[1:] + tg[:-1])
    dt = np.diff(tg)
    for a in (tg, tm, dt):
        a.flags.writeable = False
    return tg, tm, dt


def _command_arc_grid(x0, y0, th0, v0, w0, vc, wc, a_max, al_max, end,
                      grid_s):
    """The leader's positions on the ``grid_s`` grid up to ``end``:
    ``(tg, xs, ys)`` (:func:`leader_command_arc`)."""
    tg, tm, dt = _arc_times(end, grid_s)

    def ramp(t_, s0, s1, rate):
        """Speed and its integral for a ramp s0 -> s1 at ``rate``."""
        d = s1 - s0
        if d == 0.0 or rate <= 0.0:
            return np.full_like(t_, s0), s0 * t_
        tr = abs(d) / rate
        sg = math.copysign(rate, d)
        on = t_ < tr
        speed = np.where(on, s0 + sg * t_, s1)
        integ = np.where(on, s0 * t_ + 0.5 * sg * t_ * t_,
                         s0 * tr + 0.5 * sg * tr * tr + s1 * (t_ - tr))
        return speed, integ
    v_mid, _ = ramp(tm, v0, vc, a_max)
    _, th_int = ramp(tm, w0, wc, al_max)
    th = th0 + th_int
    xs = np.concatenate([[x0], x0 + np.cumsum(v_mid * np.cos(th) * dt)])
    ys = np.concatenate([[y0], y0 + np.cumsum(v_mid * np.sin(th) * dt)])
    return tg, xs, ys
