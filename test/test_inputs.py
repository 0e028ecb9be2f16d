"""Input conditioning: discards, forward prediction, filter, band margin."""

import math

import numpy as np
import pytest

from carry_follower.control.controller import FollowerController
from carry_follower.control.inputs import InputConditioner
from carry_follower.control.leader import arc_step
from carry_follower.control.model import DiffDriveModel, integrate_plant
from carry_follower.params import ParameterError, load_config

MS = 1_000_000


def _cond(**inputs):
    cfg = load_config(overrides={f"inputs.{k}": v for k, v in inputs.items()})
    return cfg, InputConditioner.from_config(cfg)


def test_parameters_validated():
    with pytest.raises(ParameterError, match="inputs.pose_noise = -0.1"):
        load_config(overrides={"inputs.pose_noise": -0.1})
    with pytest.raises(ParameterError, match="inputs.max_margin_fraction"):
        load_config(overrides={"inputs.max_margin_fraction": 0.6})


def test_state_aged_zero_passes_through_untouched():
    _, cond = _cond()
    pose, twist = np.array([1.0, 2.0, 0.3]), np.array([0.4, 0.1])
    assert cond.ingest("leader", 50 * MS, pose, twist)
    p, t = cond.state_at("leader", 50 * MS)
    assert p is pose and t is twist
    assert cond.band_margin(50 * MS, 0.45, 0.55) == 0.0


def test_discards_counted():
    _, cond = _cond()
    z = np.zeros(3), np.zeros(2)
    assert cond.ingest("follower", 10 * MS, *z)
    assert not cond.ingest("follower", 10 * MS, *z)
    assert not cond.ingest("follower", 5 * MS, *z)
    assert cond.ingest("follower", 15 * MS, *z)
    assert not cond.ingest("follower", 15 * MS, *z)
    assert cond.discarded == {"follower_duplicate": 2,
                              "follower_out_of_order": 1}
    assert cond.discarded_total == 3 and cond.newest_stamp("follower") == \
        15 * MS
    assert cond.state_at("leader", 20 * MS) is None


def test_leader_predicted_on_constant_twist_arc():
    _, cond = _cond()
    pose, twist = np.array([1.0, 1.0, 0.5]), np.array([0.5, 0.8])
    cond.ingest("leader", 0, pose, twist)
    p, t = cond.state_at("leader", 70 * MS)
    np.testing.assert_allclose(p, arc_step(pose, 0.5, 0.8, 0.07), atol=1e-15)
    np.testing.assert_array_equal(t, twist)
    _, off = _cond(predict=False)
    off.ingest("leader", 0, pose, twist)
    assert off.state_at("leader", 70 * MS)[0] is pose


def test_follower_predicted_with_the_torques_applied_since():
    """Against the plant integrated as the simulator does, under a torque
    that changes between the state's stamp and the control instant."""
    cfg, cond = _cond()
    model = DiffDriveModel.from_params(cfg.robot)
    x0 = np.array([1.0, 0.5, 1.2, 0.3, -0.2])
    u1, u2 = np.array([0.8, 0.2]), np.array([-0.5, 0.4])
    cond.applied(0, u1)
    cond.ingest("follower", 20 * MS, x0[:3], x0[3:])
    cond.applied(50 * MS, u2)
    p, t = cond.state_at("follower", 100 * MS)
    # The truth: u1 until 50 ms, then u2, in 5 ms sub-steps.
    x = integrate_plant(model, x0, u1, 0.03, 6)
    x = integrate_plant(model, x, u2, 0.05, 10)
    np.testing.assert_allclose(np.r_[p, t], x, rtol=0, atol=1e-12)
    # Ignoring the torques would be far off.
    coast = integrate_plant(model, x0, np.zeros(2), 0.08, 16)
    assert np.abs(coast[3:] - x[3:]).max() > 0.05


def test_margin_from_declared_noise_and_age():
    cfg, cond = _cond(pose_noise=0.005, margin_sigmas=2.0, leader_accel=10.0)
    z = np.zeros(2)
    cond.ingest("leader", 0, np.zeros(3), z)
    cond.ingest("follower", 0, np.zeros(3), z)
    # First measurement of each: variance r = 0.005^2 each.
    m0 = cond.band_margin(0, 0.4, 0.6)
    assert m0 == pytest.approx(2.0 * math.sqrt(2 * 0.005 ** 2))
    m1 = cond.band_margin(30 * MS, 0.4, 0.6)
    assert m1 == pytest.approx(m0 + 0.5 * 10.0 * 0.03 ** 2)
    # Filtering shrinks the estimate's variance towards K/(2-K) r.
    for k in range(1, 400):
        cond.ingest("follower", k * 5 * MS, np.zeros(3), z)
    k_gain = 1.0 - math.exp(-0.005 / cfg.inputs.filter_time)
    var_f = cond.est["follower"].pos_var
    assert var_f == pytest.approx(k_gain / (2 - k_gain) * 0.005 ** 2,
                                  rel=1e-6)
    # Capped at the fraction of the band.
    assert cond.band_margin(10 ** 9, 0.45, 0.55) == pytest.approx(
        cfg.inputs.max_margin_fraction * 0.1)


def test_filter_reduces_noise_without_lag_on_modelled_motion():
    """A follower driving under known torques, measured at 200 Hz with
    5 mm noise: the filtered estimate is several times closer to the truth
    than the measurements, because the model predicts the motion."""
    cfg, cond = _cond(pose_noise=0.005)
    model = DiffDriveModel.from_params(cfg.robot)
    rng = np.random.default_rng(0)
    x = np.array([0.0, 0.0, 0.0, 0.0, 0.0])
    err_raw, err_f = [], []
    for k in range(2000):
        t_ns = k * 5 * MS
        if k % 10 == 0:
            cond.applied(t_ns, np.array([0.6, 0.4]) * math.sin(k / 200))
        meas = x[:3] + rng.normal(0, 0.005, 3) * [1, 1, 0]
        cond.ingest("follower", t_ns, meas, x[3:])
        if k > 200:
            err_raw.append(meas[:2] - x[:2])
            err_f.append(cond.est["follower"].pose[:2] - x[:2])
        u = cond._torque_at(t_ns)
        x = integrate_plant(model, x, u, 0.005, 1)
    rms = lambda e: float(np.sqrt(np.mean(np.square(e))))  # noqa: E731
    assert rms(err_f) < 0.35 * rms(err_raw)
    assert x[3] != 0.0  # it did drive


def test_decide_brakes_on_stale_or_missing_states():
    cfg, cond = _cond()
    ctrl = FollowerController.from_config(cfg)
    d = cond.decide(ctrl, 0)
    assert d.source == "stale_zero" and not d.torque.any()
    cond.ingest("follower", 0, np.array([1.0, 0.5, 1.57]),
                np.array([0.3, 0.0]))
    d = cond.decide(ctrl, 50 * MS)
    assert d.source == "stale_brake" and d.torque[0] < 0 and d.torque[1] < 0
    cond.ingest("leader", 50 * MS, np.array([1.0, 1.0, 1.57]),
                np.array([0.3, 0.0]))
    d = cond.decide(ctrl, 100 * MS)
    assert d.source == "qp" and d.result is not None
    assert d.margin == pytest.approx(0.5 * 10.0 * 0.05 ** 2)
    assert ctrl.band_margin == d.margin
    cond.ingest("follower", 600 * MS, np.array([1.0, 0.6, 1.57]),
                np.array([0.3, 0.0]))
    d = cond.decide(ctrl, 600 * MS)  # leader 0.55 s old > stale_timeout
    assert d.source == "stale_brake"
    d = cond.decide(ctrl, 1200 * MS)  # both stale
    assert d.source == "stale_zero"
