"""Input blocking, the band's time grid and rate independence."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carry_follower.control.blocking import (BlockedQp, band_rows, block_ends,
                                     block_lengths, blocking_matrix)
from carry_follower.control.controller import FollowerController
from carry_follower.analysis.feasibility import radial_step_excursion
from carry_follower.control.model import DiffDriveModel
from carry_follower.params import (Config, LeaderParams, ParameterError,
                                   RobotParams, load_config, overlay)
from carry_follower.control.qp import RhcQp
from carry_follower.simulation.scenarios import load_scenario
from carry_follower.simulation.sim import simulate

HZ100 = {"controller.ts": 0.01, "controller.horizon": 50,
         "controller.move_blocks": 10, "controller.band_points": 1,
         "controller.band_spacing": 0.02, "controller.q_omega": 2.0,
         "sim.substeps": 2}
# the 20 Hz follower (config/20hz.yaml), without the leader's command: the
# rate comparisons below compare the rate alone
C20 = Config().with_overrides(overlay("20hz"))


def test_block_lengths_first_sample_free_and_cover_the_horizon():
    for h in range(2, 90):
        for b in range(1, h):
            ln = block_lengths(h, b)
            assert sum(ln) == h and len(ln) == b
            if b > 1:
                assert ln[0] == 1
                rest = ln[1:]
                assert max(rest) - min(rest) <= 1
                assert list(rest) == sorted(rest)
    assert block_lengths(10, 0) is None
    assert block_lengths(10, 10) is None
    assert block_lengths(10, 12) is None


def test_blocking_matrix_holds_each_blocks_torques():
    ln = (1, 2, 3)
    t = blocking_matrix(ln)
    assert t.shape == (12, 6)
    ub = np.arange(1.0, 7.0)
    u = (t @ ub).reshape(6, 2)
    np.testing.assert_array_equal(u[:, 0], [1, 3, 3, 5, 5, 5])
    np.testing.assert_array_equal(u[:, 1], [2, 4, 4, 6, 6, 6])
    np.testing.assert_array_equal(block_ends(ln), [0, 2, 5])


def test_band_rows_on_their_own_grid():
    times = np.arange(1, 51) * 0.01
    idx = band_rows(times, 0.02)
    np.testing.assert_allclose(times[idx], np.arange(1, 26) * 0.02)
    assert band_rows(times, 0.0) is None
    # a spacing that is no multiple of the grid: the instant at or after
    idx = band_rows(times, 0.025)
    np.testing.assert_allclose(times[idx], [0.03, 0.05, 0.08, 0.1, 0.13,
                                            0.15, 0.18, 0.2, 0.23, 0.25,
                                            0.28, 0.3, 0.33, 0.35, 0.38, 0.4,
                                            0.43, 0.45, 0.48, 0.5])
    # the horizon's end is always a row
    assert band_rows(times, 0.3)[-1] == 49


def _model():
    cfg = Config()
    m = DiffDriveModel.from_params(cfg.robot)
    ad, bd = m.discretize(0.05)
    return cfg, ad, bd


@pytest.mark.parametrize("seed", range(6))
def test_one_block_per_sample_is_the_full_problem(seed):
    """With every block one sample long the blocked QP is the condensed
    one: the same torques (DAQP both), rows met or not."""
    cfg, ad, bd = _model()
    rng = np.random.default_rng(seed)
    h = 8
    # one row per sample: each row its own slack in both problems
    steps = np.arange(h)
    npos = steps.size
    args = ((100.0, 10.0), (0.1, 0.1), -1.5, 1.5, 1e3, 1e2)
    full = RhcQp(ad, bd, h, *args, pos_row_steps=steps, solver="daqp")
    blk = BlockedQp(ad, bd, h, (1,) * h, *args, pos_row_steps=steps)
    for _ in range(5):
        z0 = rng.uniform(-0.5, 0.5, 2)
        zref = np.tile(rng.uniform(-0.5, 0.5, 2), (h, 1))
        lo = np.full((h, 2), -1.0)
        hi = np.full((h, 2), 1.0)
        g = np.zeros((npos, 2 * h))
        for n, j in enumerate(steps):
            g[n, :2 * (j + 1)] = rng.normal(0, 0.01, 2 * (j + 1))
        gl = np.full(npos, -0.002)
        gu = np.full(npos, 0.002)
        a = full.solve(z0, zref, lo, hi, g, gl, gu)
        b = blk.solve(z0, zref, lo, hi, g, gl, gu)
        assert a.success and b.success
        np.testing.assert_allclose(b.u, a.u, atol=1e-6)
        np.testing.assert_allclose(b.z, a.z, atol=1e-6)
        np.testing.assert_allclose(b.slack_pos, a.slack_pos, atol=1e-6)


def test_blocked_qp_rejects_bad_data_and_recovers():
    cfg, ad, bd = _model()
    blk = BlockedQp(ad, bd, 10, block_lengths(10, 4), (100.0, 10.0),
                    (0.1, 0.1), -1.5, 1.5, 1e3, 1e2,
                    pos_row_steps=np.arange(10))
    g = np.zeros((10, 8))
    with pytest.raises(ValueError):
        blk.solve([0, 0], np.zeros((10, 2)), np.full((10, 2), -1.0),
                  np.full((10, 2), 1.0), g * np.nan, np.zeros(10),
                  np.ones(10))
    with pytest.raises(ValueError):
        blk.solve([0, 0], np.zeros((10, 2)), np.full((10, 2), -1.0),
                  np.full((10, 2), 1.0), np.zeros((10, 20)), np.zeros(10),
                  np.ones(10))
    sol = blk.solve([0.2, 0.0], np.zeros((10, 2)), np.full((10, 2), -1.0),
                    np.full((10, 2), 1.0), g, np.full(10, -1.0),
                    np.ones(10))
    assert sol.success and np.isfinite(sol.u).all()
    # the applied torques are held over each block
    u = sol.u
    assert np.all(u[1:4] == u[1]) or np.allclose(u[1:4], u[1])


def test_blocking_needs_daqp():
    cfg = Config().with_overrides({**HZ100, "controller.solver": "osqp"})
    with pytest.raises(ParameterError, match="move_blocks"):
        FollowerController.from_config(cfg)


def test_band_spacing_is_refused_with_the_sparse_form():
    cfg = C20.with_overrides({"controller.band_spacing": 0.05,
                                   "controller.solver": "osqp",
                                   "controller.qp_form": "sparse"})
    with pytest.raises(ParameterError, match="band_spacing"):
        FollowerController.from_config(cfg)


def test_the_shipped_100hz_overlay_is_what_the_tests_use():
    from carry_follower.params import config_dir, read_params_file
    cfg = load_config()
    flat = read_params_file(config_dir() / "100hz.yaml")
    assert flat == HZ100
    c = cfg.with_overrides(flat).controller
    assert math.isclose(c.ts * c.horizon, 0.5)


def _short(cfg, name, duration):
    return simulate(cfg, load_scenario(name), duration=duration)


def test_blocked_100hz_stays_close_to_the_full_100hz_problem():
    """The same drive at 100 Hz with the full problem (one torque pair per
    sample, every instant a row) and with blocking and the 20 ms grid:
    both hold the tight band, and D differs by a few millimetres only."""
    band = {"controller.d_min": 0.45, "controller.d_max": 0.55}
    full = Config().with_overrides({**band, "controller.ts": 0.01,
                                    "controller.horizon": 50,
                                    "controller.move_blocks": 0,
                                    "controller.band_points": 1,
                                    "sim.substeps": 2})
    blk = Config().with_overrides({**band, **HZ100})
    a = _short(full, "reverse", 4.0)
    b = _short(blk, "reverse", 4.0)
    assert a.summary()["violations"] == 0
    assert b.summary()["violations"] == 0
    da, db = np.asarray(a.d_sub), np.asarray(b.d_sub)
    assert da.shape == db.shape
    assert np.max(np.abs(da - db)) < 0.004
    # and the blocked step's QP is small: 5 B variables
    ctrl = FollowerController.from_config(blk)
    assert ctrl.qp.n_var <= 5 * 10


def test_rate_independent_constants():
    """band_decay and observer_gain are per gain_period: the barrier's
    envelope at the same instant and the observer's time constant are the
    same at 20 and 100 Hz."""
    c20 = FollowerController.from_config(C20)
    c100 = FollowerController.from_config(C20.with_overrides(HZ100))
    t20, r20 = c20.predictor.times, c20.mode._rho
    t100 = c100.predictor.times[c100.mode.row_index]
    r100 = c100.mode._rho
    common = np.intersect1d(np.round(t20, 9), np.round(t100, 9))
    assert common.size >= 5
    for t in common:
        np.testing.assert_allclose(r20[np.isclose(t20, t)],
                                   r100[np.isclose(t100, t)], rtol=1e-12)
    # the observer: the same decay over 50 ms (5 samples at 100 Hz)
    assert c20._observer_gain == 0.5
    assert math.isclose((1 - c100._observer_gain) ** 5, 0.5, rel_tol=1e-12)


def test_the_same_drive_at_20_and_100_hz_behaves_alike():
    """One drive, both rates: both in the wide band, D alike at the common
    instants (the faster loop only reacts sooner), and 100 Hz tracks D^d
    at least as closely."""
    base = {"controller.d_min": 0.40, "controller.d_max": 0.60}
    a = _short(C20.with_overrides(base), "s_curve", 6.0)
    b = _short(C20.with_overrides({**base, **HZ100}), "s_curve", 6.0)
    sa, sb = a.summary(), b.summary()
    assert sa["violations"] == 0 and sb["violations"] == 0
    ta, da = np.asarray(a.t_sub), np.asarray(a.d_sub)
    tb, db = np.asarray(b.t_sub), np.asarray(b.d_sub)
    d_on_a = np.interp(ta, tb, db)
    assert np.max(np.abs(d_on_a - da)) < 0.03
    assert sb["d_rms_error"] <= sa["d_rms_error"] * 1.05


def test_feasibility_with_delay_and_known_command():
    r, ld = RobotParams(), LeaderParams()

    def e(ts, a, b, **kw):
        return radial_step_excursion(r, ld, ts, a, b, dt=1e-5, **kw)
    # the table of the rate's design: one 50 ms sample vs 10 ms (+ delay)
    assert e(0.05, 0.5, -0.5) == pytest.approx(-0.0614, abs=5e-4)
    assert e(0.01, 0.5, -0.5) == pytest.approx(-0.0214, abs=5e-4)
    assert e(0.01, 0.5, -0.5, delay=0.05) == pytest.approx(
        e(0.06, 0.5, -0.5), abs=1e-4)
    # a known command removes the sample's share, not the delay's
    assert abs(e(0.05, 0.5, -0.5, command_known=True)) < abs(
        e(0.01, 0.5, -0.5))
    assert e(0.01, 0.5, -0.5, delay=0.05, command_known=True) == \
        pytest.approx(e(0.05, 0.5, -0.5), abs=1e-4)
    with pytest.raises(ValueError):
        e(0.01, 0.5, -0.5, delay=-0.1)
    with pytest.raises(ValueError):
        e(0.0, 0.5, -0.5)
