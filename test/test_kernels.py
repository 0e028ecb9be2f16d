"""control/kernels: the compiled loops of the step equal the NumPy code they
replace, to rounding, step by step along a drive; and nothing uses them
unless asked."""

from __future__ import annotations

import numpy as np
import pytest

from carry_follower.control import kernels
from carry_follower.control.controller import FollowerController
from carry_follower.params import load_config, overlay
from carry_follower.simulation.scenarios import load_scenario
from carry_follower.simulation.sim import simulate


@pytest.fixture(scope="module")
def drive():
    """The controller inputs of 6 s of the default on the scenario with the
    most turning, as float arrays."""
    cfg = load_config()
    trace = simulate(cfg, load_scenario("s_curve"), duration=6.0)
    states = [tuple(np.asarray(x, float) for x in s) for s in zip(
        trace.leader_pose, trace.leader_twist, trace.follower_pose,
        trace.follower_twist)]
    return cfg, states


@pytest.mark.parametrize("name", [None, "hedge", "20hz"])
def test_the_compiled_step_equals_the_numpy_step_along_a_drive(drive, name):
    """The default; with the hedge (its band rows stay NumPy, the rest is
    compiled); the 20 Hz follower (no blocking: the relinearization check
    alone is compiled)."""
    cfg, states = drive
    if name is not None:
        cfg = load_config(overrides=overlay(name))
    plain = FollowerController.from_config(cfg)
    fast = FollowerController.from_config(cfg)
    fast.use_kernels()
    assert fast.predictor.kernels and not plain.predictor.kernels
    blocked = fast.blocks is not None
    assert getattr(fast.qp, "kernels", False) is blocked
    assert (name == "20hz") is not blocked
    for st in states:
        a, b = plain.step(*st), fast.step(*st)
        assert a.source == b.source and a.linearizations == b.linearizations
        np.testing.assert_allclose(b.torque, a.torque, rtol=0, atol=1e-9)
        np.testing.assert_allclose(b.u_pred, a.u_pred, rtol=0, atol=1e-9)
        np.testing.assert_allclose(b.z_pred, a.z_pred, rtol=0, atol=1e-9)
        np.testing.assert_allclose(b.slack, a.slack, rtol=0, atol=1e-9)
        if a.slack_pos is not None:
            np.testing.assert_allclose(b.slack_pos, a.slack_pos, rtol=0,
                                       atol=1e-9)
        assert b.iterations == a.iterations
        info_a, info_b = a.constraint_info, b.constraint_info
        for field in ("normals", "lower", "upper", "follower_nominal"):
            np.testing.assert_allclose(getattr(info_b, field),
                                       getattr(info_a, field),
                                       rtol=0, atol=1e-12)
        lin_a, lin_b = info_a.linearization, info_b.linearization
        for field in ("positions", "headings", "lengths", "jac_x", "jac_y",
                      "ju_nominal"):
            if getattr(lin_a, field) is not None:
                np.testing.assert_allclose(getattr(lin_b, field),
                                           getattr(lin_a, field),
                                           rtol=0, atol=1e-12)
    # both ran the same drive: not two copies of one computation
    assert len(states) > 500


def test_the_kernels_reproduce_the_numpy_functions_they_replace(drive):
    cfg, states = drive
    ctrl = FollowerController.from_config(cfg)
    pred = ctrl.predictor
    rng = np.random.default_rng(3)
    rows = ctrl.mode.row_index
    for lp, lt, fp, ft in states[::60]:
        u = rng.uniform(-1.5, 1.5, 2 * ctrl.ctrl.horizon)
        u_new = u + rng.normal(0.0, 0.2, u.size)
        w = rng.normal(0.0, 0.5, 2)
        pred.use_kernels(False)
        lin_np = pred.linearize_blocked(fp, ft, u, w, rows)
        pos_np, err_np = pred.relinearization_error(lin_np, fp, ft, u_new, w)
        pred.use_kernels(True)
        lin_k = pred.linearize_blocked(fp, ft, u, w, rows)
        pos_k, err_k = pred.relinearization_error(lin_np, fp, ft, u_new, w)
        for name in ("positions", "headings", "lengths", "jac_x", "jac_y",
                     "ju_nominal"):
            np.testing.assert_allclose(getattr(lin_k, name),
                                       getattr(lin_np, name),
                                       rtol=0, atol=1e-12)
        np.testing.assert_allclose(pos_k, pos_np, rtol=0, atol=1e-12)
        assert err_k == pytest.approx(err_np, abs=1e-12)
        assert err_np > 1e-7      # a real check: the plans differ
    # every instant as rows (rows=None) too
    pred.use_kernels(False)
    full_np = pred.linearize_blocked(fp, ft, u, w, None)
    pred.use_kernels(True)
    full_k = pred.linearize_blocked(fp, ft, u, w, None)
    np.testing.assert_allclose(full_k.jac_x, full_np.jac_x, rtol=0,
                               atol=1e-12)
    assert full_k.jac_x.shape == (pred.n, full_np.jac_x.shape[1])


def test_the_band_rows_kernel_turns_on_top_of_the_leader_as_numpy_does():
    """A prediction instant on top of the leader: the row's normal is the
    follower's heading backwards, in both."""
    cfg = load_config()
    ctrl = FollowerController.from_config(cfg)
    st = ([0.0, 0.0, 0.0], [0.0, 0.0], [0.0, 0.0, 0.3], [0.0, 0.0])
    plain = FollowerController.from_config(cfg).step(*st)
    ctrl.use_kernels()
    fast = ctrl.step(*st)
    np.testing.assert_allclose(fast.constraint_info.normals,
                               plain.constraint_info.normals, atol=1e-12)
    assert np.isfinite(fast.torque).all()


def test_numba_is_installed_and_nothing_uses_the_kernels_unless_asked():
    assert kernels.available()      # requirements.txt pins it
    ctrl = FollowerController.from_config(load_config())
    assert not ctrl.predictor.kernels


def test_without_numba_asking_for_the_kernels_says_so(monkeypatch):
    monkeypatch.setattr(kernels, "numba", None)
    ctrl = FollowerController.from_config(load_config())
    with pytest.raises(RuntimeError, match="numba"):
        ctrl.use_kernels()
    assert not ctrl.predictor.kernels
