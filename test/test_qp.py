"""The condensed RHC QP (eqs. 23-24) and its OSQP solver wrapper."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from carry_follower.control.model import DiffDriveModel
from carry_follower.params import RobotParams
from carry_follower.control.qp import RhcQp, prediction_matrices

TS = 0.05
H = 10
Q = (100.0, 10.0)
R = (0.1, 0.1)
AD, BD = DiffDriveModel.from_params(RobotParams()).discretize(TS)
INF = np.inf


def _qp(h=H, tmin=-1.5, tmax=1.5, **kw):
    return RhcQp(AD, BD, h, Q, R, tmin, tmax, slack_l1=1e4, slack_l2=1e2,
                 **kw)


def _full(v, w, h=H):
    return np.tile([v, w], (h, 1)).astype(float)


# ------------------------------------------------------- prediction matrices

@pytest.mark.parametrize("n,m,h", [(2, 2, 1), (2, 2, 7), (3, 2, 5),
                                   (1, 3, 4)])
def test_prediction_matrices_match_simulation(n, m, h):
    rng = np.random.default_rng(100 * n + 10 * m + h)
    ad = rng.normal(size=(n, n)) * 0.6
    bd = rng.normal(size=(n, m))
    phi, gamma = prediction_matrices(ad, bd, h)
    assert phi.shape == (n * h, n) and gamma.shape == (n * h, m * h)
    for _ in range(3):
        z0 = rng.normal(size=n)
        us = rng.normal(size=(h, m))
        z, traj = z0, []
        for k in range(h):
            z = ad @ z + bd @ us[k]
            traj.append(z)
        assert_allclose(phi @ z0 + gamma @ us.reshape(-1),
                        np.concatenate(traj), rtol=1e-12, atol=1e-12)
    # Causality: input k never affects earlier predicted states.
    for i in range(h):
        for j in range(i + 1, h):
            assert not np.any(gamma[i * n:(i + 1) * n, j * m:(j + 1) * m])


# ------------------------------------------------- unconstrained optimum

@pytest.mark.parametrize("z0,zref", [
    ([0.0, 0.0], [0.5, 0.0]),
    ([0.3, -0.4], [0.6, 0.8]),
    ([1.2, 2.0], [-0.2, -1.0]),
])
def test_unconstrained_equals_analytic_minimizer(z0, zref):
    qp = _qp(tmin=-1e6, tmax=1e6, eps_abs=1e-10, eps_rel=1e-10,
             max_iter=100000)
    z0 = np.array(z0)
    zd = _full(*zref)
    sol = qp.solve(z0, zd, np.full((H, 2), -INF), np.full((H, 2), INF))
    assert sol.success, sol.status
    phi, gam = prediction_matrices(AD, BD, H)
    qbar = np.diag(np.tile(Q, H))
    rbar = np.diag(np.tile(R, H))
    u_star = -np.linalg.solve(gam.T @ qbar @ gam + rbar,
                              gam.T @ qbar @ (phi @ z0 - zd.reshape(-1)))
    assert_allclose(sol.u.reshape(-1), u_star, rtol=1e-6, atol=1e-6)
    assert_allclose(sol.z.reshape(-1), phi @ z0 + gam @ u_star, rtol=1e-6,
                    atol=1e-6)
    assert np.all(sol.slack < 1e-6)
    assert sol.u.shape == (H, 2) and sol.z.shape == (H, 2)
    assert sol.slack.shape == (H, 2)


# ----------------------------------------------------------- torque limits

def test_active_torque_limit():
    qp = _qp()
    # Asking for 3 m/s from rest needs far more than 1.5 N m per wheel.
    sol = qp.solve([0.0, 0.0], _full(3.0, 0.0), np.full((H, 2), -INF),
                   np.full((H, 2), INF))
    assert sol.success
    assert np.all(sol.u >= -1.5 - 1e-6) and np.all(sol.u <= 1.5 + 1e-6)
    assert np.max(sol.u) > 1.5 - 1e-6   # the limit is really active
    # Both wheels push forward (no yaw demand).
    assert_allclose(sol.u[0], [1.5, 1.5], atol=1e-6)


def test_asymmetric_torque_limits():
    qp = _qp(tmin=-0.2, tmax=1.0)
    sol = qp.solve([1.0, 0.0], _full(-1.0, 0.0), np.full((H, 2), -INF),
                   np.full((H, 2), INF))
    assert sol.success
    assert np.all(sol.u >= -0.2 - 1e-6) and np.all(sol.u <= 1.0 + 1e-6)
    assert np.min(sol.u) < -0.2 + 1e-6


# ----------------------------------------------------------- soft bounds

def test_feasible_bounds_have_zero_slack():
    qp = _qp()
    lo = _full(-1.0, -3.0)
    hi = _full(0.3, 3.0)
    # The reference (0.5 m/s) lies above the v bound: the bound is active.
    sol = qp.solve([0.2, 0.0], _full(0.5, 0.0), lo, hi)
    assert sol.success
    assert np.max(sol.slack) < 1e-6
    assert np.all(sol.z >= lo - 1e-5) and np.all(sol.z <= hi + 1e-5)
    assert np.max(sol.z[:, 0]) > 0.3 - 1e-4   # presses against the bound
    phi, gam = prediction_matrices(AD, BD, H)
    assert_allclose(sol.z.reshape(-1),
                    phi @ np.array([0.2, 0.0]) + gam @ sol.u.reshape(-1),
                    atol=1e-12)


def test_contradictory_bounds_still_solve():
    qp = _qp()
    lo = _full(0.5, -1.0)
    hi = _full(0.2, 1.0)          # v_min > v_max
    sol = qp.solve([0.35, 0.0], _full(0.35, 0.0), lo, hi)
    assert sol.success, sol.status
    assert np.all(np.isfinite(sol.u))
    assert np.all(sol.u >= -1.5 - 1e-6) and np.all(sol.u <= 1.5 + 1e-6)
    # One slack per step serves both sides: S >= max(lo - z, z - hi) >=
    # (lo - hi) / 2 = 0.15 on v; omega's bounds are consistent.
    assert np.all(sol.slack[:, 0] >= 0.15 - 1e-5)
    assert np.all(sol.slack[:, 1] < 1e-6)
    assert np.max(sol.slack) > 0.0


def test_bounds_infinite_on_one_side():
    qp = _qp()
    lo = np.full((H, 2), -INF)
    hi = _full(0.1, INF)
    sol = qp.solve([0.0, 0.0], _full(0.5, 0.2), lo, hi)
    assert sol.success
    assert np.all(sol.z[:, 0] <= 0.1 + 1e-5)
    assert np.max(sol.slack) < 1e-6


# -------------------------------------------------------------- warm start

def test_warm_start_needs_no_more_iterations():
    qp = _qp()
    args = ([0.1, 0.2], _full(0.6, -0.4), _full(-1.0, -3.0), _full(0.5, 3.0))
    first = qp.solve(*args)
    second = qp.solve(*args)
    assert first.success and second.success
    assert second.iterations <= first.iterations
    assert_allclose(second.u, first.u, atol=1e-4)


# ------------------------------------------------------------- bad input

@pytest.mark.parametrize("bad", ["z0", "zref", "lower", "upper"])
def test_non_finite_input_rejected_and_harmless(bad):
    qp, fresh = _qp(), _qp()
    good = dict(z0=np.array([0.1, -0.1]), zref=_full(0.4, 0.3),
                lower=_full(-1.0, -3.0), upper=_full(1.0, 3.0))
    qp.solve(**good)                               # some history
    broken = dict(good)
    arr = np.array(broken[bad], dtype=float)
    arr.flat[0] = math.nan
    broken[bad] = arr
    with pytest.raises(ValueError):
        qp.solve(**broken)
    other = dict(z0=np.array([0.5, 1.0]), zref=_full(0.2, -0.5),
                 lower=_full(-0.8, -2.0), upper=_full(0.45, 2.0))
    after = qp.solve(**other)
    ref = fresh.solve(**other)
    assert after.success and ref.success
    assert_allclose(after.u, ref.u, atol=1e-5)
    assert_allclose(after.z, ref.z, atol=1e-5)


def test_infinite_reference_rejected():
    qp = _qp()
    # qp.py checks after forming q, and inf * 0 in Gamma' Q (free - Zd)
    # raises numpy's 'invalid value' warning on the way (an error under this
    # suite's filterwarnings): silence it, the ValueError is what counts.
    with np.errstate(invalid="ignore"), pytest.raises(ValueError):
        qp.solve([0.0, 0.0], _full(INF, 0.0), _full(-1.0, -3.0),
                 _full(1.0, 3.0))


def test_reset_warm_start_keeps_solving():
    qp = _qp()
    args = ([0.1, 0.2], _full(0.6, -0.4), _full(-1.0, -3.0), _full(0.5, 3.0))
    a = qp.solve(*args)
    qp.reset_warm_start()
    b = qp.solve(*args)
    assert a.success and b.success
    assert_allclose(a.u, b.u, atol=1e-4)


# ------------------------------------------------------ sparse form (OSQP)

@pytest.mark.parametrize("seed", range(12))
def test_sparse_form_equals_condensed(seed):
    """The sparse form (velocities as variables, dynamics as equality rows)
    is the same problem: same torques, velocities, slack and objective,
    with and without a free response, on feasible and contradictory
    bounds, over a warm-started sequence."""
    rng = np.random.default_rng(seed)
    h = int(rng.integers(1, 25))
    dense = _qp(h=h)
    sparse = _qp(h=h, form="sparse")
    for _ in range(4):
        z0 = rng.uniform([-1.0, -3.0], [1.0, 3.0])
        zref = rng.uniform([-1.0, -3.0], [1.0, 3.0], size=(h, 2))
        lo = rng.uniform([-1.0, -3.0], [0.5, 1.0], size=(h, 2))
        hi = lo + rng.uniform(-0.2, 1.5, size=(h, 2))   # some lo > hi
        lo[rng.random((h, 2)) < 0.2] = -INF
        hi[rng.random((h, 2)) < 0.2] = INF
        free = None
        if rng.random() < 0.5:
            phi, _ = prediction_matrices(AD, BD, h)
            free = phi @ z0 + rng.normal(0.0, 0.05, 2 * h)
        a = dense.solve(z0, zref, lo, hi, free=free)
        b = sparse.solve(z0, zref, lo, hi, free=free)
        assert a.success and b.success, (a.status, b.status)
        assert_allclose(b.u, a.u, atol=1e-6)
        assert_allclose(b.z, a.z, atol=1e-6)
        assert_allclose(b.slack, a.slack, atol=1e-6)
        assert_allclose(b.objective, a.objective, rtol=1e-6, atol=1e-6)


def test_sparse_form_grows_linearly():
    """Entries of the constraint matrix: the condensed form has the dense
    Gamma (~H^2), the sparse one a fixed number per step (~H)."""
    nnz = {h: (_qp(h=h)._a.nnz, _qp(h=h, form="sparse")._a.nnz)
           for h in (10, 20, 40)}
    assert nnz[40][1] - nnz[20][1] == 2 * (nnz[20][1] - nnz[10][1])
    assert nnz[40][0] - nnz[20][0] > 3 * (nnz[20][0] - nnz[10][0])


@pytest.mark.parametrize("bad", ["z0", "zref", "lower", "upper"])
def test_sparse_form_rejects_non_finite_input(bad):
    qp, fresh = _qp(form="sparse"), _qp(form="sparse")
    good = dict(z0=np.array([0.1, -0.1]), zref=_full(0.4, 0.3),
                lower=_full(-1.0, -3.0), upper=_full(1.0, 3.0))
    qp.solve(**good)
    broken = dict(good)
    arr = np.array(broken[bad], dtype=float)
    arr.flat[0] = math.nan
    broken[bad] = arr
    with pytest.raises(ValueError):
        qp.solve(**broken)
    after = qp.solve(**good)
    ref = fresh.solve(**good)
    assert after.success and ref.success
    assert_allclose(after.u, ref.u, atol=1e-5)


def test_sparse_form_needs_osqp():
    with pytest.raises(ValueError, match="osqp"):
        _qp(form="sparse", solver="daqp")
    with pytest.raises(ValueError, match="form"):
        _qp(form="banded")


# ------------------------------------------------- DAQP's dense problem

@pytest.mark.parametrize("h, points", [(1, 0), (3, 1), (10, 2), (17, 3)])
def test_daqp_problem_is_osqp_problem_entry_for_entry(h, points):
    """DAQP's problem is built dense, without OSQP or scipy: its Hessian
    is OSQP's upper triangle of P mirrored, its general rows OSQP's rows
    other than the torque box and S >= 0 (the position rows' G entries at
    the set-up placeholder 1.0), its bounds those of OSQP's vectors."""
    steps = None if points == 0 else np.repeat(np.arange(h), points)
    o = _qp(h=h, pos_row_steps=steps)
    d = _qp(h=h, pos_row_steps=steps, solver="daqp")
    p_up = o._p.toarray()
    assert np.array_equal(d._d_h, p_up + np.triu(p_up, 1).T)
    assert np.array_equal(d._d_a, o._a[d._d_gen].toarray())
    assert np.array_equal(d._d_box, np.setdiff1d(np.arange(o._a.shape[0]),
                                                 d._d_gen))
    bu, bl = d._daqp_bounds(o._l, o._u)
    assert np.array_equal(d._d_bu, bu) and np.array_equal(d._d_bl, bl)
    if points:
        assert sorted(d._g_ax_flat.tolist()) == \
            sorted(set(o._g_ax_flat.tolist()))
    else:
        assert not hasattr(d, "_g_ax_flat")


def test_the_default_controller_loads_neither_osqp_nor_scipy():
    import subprocess
    import sys
    code = ("import sys\n"
            "from carry_follower.params import load_config, "
            "paper_faithful_overrides\n"
            "from carry_follower.control.controller import "
            "FollowerController\n"
            "import carry_follower.nodes.follower_controller\n"
            "c = FollowerController.from_config(load_config())\n"
            "assert c.qp.solver == 'daqp'\n"
            "assert not {'osqp', 'scipy'} & set(sys.modules), "
            "sorted({'osqp', 'scipy'} & set(sys.modules))\n"
            "FollowerController.from_config(load_config(overrides={"
            "**paper_faithful_overrides(), 'controller.solver': 'osqp'}))\n"
            "assert {'osqp', 'scipy'} <= set(sys.modules)\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
