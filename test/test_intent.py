"""The leader's command as intent: prediction, fallback, closed loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carry_follower.control.controller import FollowerController
from carry_follower.control.leader import LeaderModel
from carry_follower.params import Config, LeaderParams, overlay
from carry_follower.control.prediction import leader_arc, leader_command_arc
from carry_follower.simulation.scenarios import load_scenario
from carry_follower.simulation.sim import simulate

LIMITS = (1.0, 2.0, 10.0, 20.0)
TIGHT = {"controller.d_min": 0.45, "controller.d_max": 0.55}


def test_command_equal_to_the_twist_is_the_held_arc():
    times = np.arange(1, 21) * 0.025
    pose, tw = [0.3, -0.2, 0.7], [0.4, 0.6]
    a = leader_command_arc(pose, tw, tw, LIMITS, times)
    np.testing.assert_allclose(a, leader_arc(pose, tw, times), atol=2e-6)


@pytest.mark.parametrize("cmd", [(-0.5, 0.785), (0.5, -0.785), (0.0, 0.0),
                                 (3.0, 9.0)])
def test_command_arc_is_what_the_leader_model_does(cmd):
    """Against the leader model itself (clip, ramp at the limits, hold)
    integrated in 0.1 ms sub-steps: within that model's own discretization
    (it takes each sub-step's speed change at the sub-step's start, so its
    ramps lead the continuous ones by half a sub-step: ~5e-5 m here)."""
    p = LeaderParams()
    leader = LeaderModel.at(p, [1.0, 2.0, 0.3])
    leader.twist = np.array([0.5, 0.2])
    times = np.arange(1, 21) * 0.025
    pred = leader_command_arc(leader.pose, leader.twist, cmd,
                              (p.v_max, p.omega_max, p.accel_max,
                               p.alpha_max), times)
    got = []
    for _ in times:
        leader.advance(cmd, 0.025, 250)
        got.append(leader.pose[:2].copy())
    np.testing.assert_allclose(pred, np.array(got), atol=1e-4)


def test_absurd_commands_fall_back_and_are_counted():
    cfg = Config().with_overrides({"controller.leader_intent": True})
    ctrl = FollowerController.from_config(cfg)
    state = ([0.0, 0.5, 0.0], [0.3, 0.0], [0.0, 0.0, 0.0], [0.3, 0.0])
    plain = FollowerController.from_config(
        Config().with_overrides({"controller.leader_intent": False}))
    ref = plain.step(*state)
    for bad in ([math.nan, 0.0], [50.0, 0.0], [0.0, -1e9], [1.0]):
        res = ctrl.step(*state, leader_command=bad)
        assert res.success
    assert ctrl.intent_rejected == 4 and ctrl.intent_used == 0
    # with intent off a command is ignored (not counted)
    res = plain.step(*state, leader_command=[-0.5, 0.0])
    assert plain.intent_rejected == 0 and plain.intent_used == 0
    ok = ctrl.step(*state, leader_command=[-0.5, 0.0])
    assert ctrl.intent_used == 1
    # the prediction follows the command: the leader predicted to reverse
    assert ok.leader_pred[-1, 0] < ref.leader_pred[-1, 0] - 0.05


def test_intent_holds_the_reversal_the_held_twist_cannot():
    """`reverse` on the tight band at 20 Hz: physically out of reach when
    the follower learns of the step from the leader's odometry (one sample
    late); with the command heard when the leader hears it, held."""
    # the hedged band holds it too (test_hedge): judged here without it
    base = Config().with_overrides({**overlay("20hz"), **TIGHT,
                                    "controller.hedge_speed": 0.0})
    without = simulate(base, load_scenario("reverse")).summary()
    with_ = simulate(base.with_overrides({"controller.leader_intent": True}),
                     load_scenario("reverse")).summary()
    assert without["violations"] > 0
    assert with_["violations"] == 0
    assert with_["d_rms_error"] < without["d_rms_error"]


# -- the command at its age, and no command -------------------------------------

def _conditioner():
    from carry_follower.control.inputs import InputConditioner
    cfg = Config()
    return cfg, InputConditioner.from_config(cfg)


def test_a_command_is_predicted_from_the_time_it_was_sent():
    """The leader's odometry of t0 (0.3 m/s), a command to 0.6 m/s sent
    20 ms earlier: the leader has been executing it since, so the state at
    t0 + 30 ms is the leader model ramping from the odometry's twist for
    30 ms, and the band's margin counts the age from the command, not from
    the odometry; a command sent after t0 takes effect from its send time."""
    cfg, cond = _conditioner()
    ms = 1_000_000
    t0 = 1_000 * ms
    pose, tw = np.array([0.0, 0.0, 0.0]), np.array([0.3, 0.0])
    cond.ingest("leader", t0, pose, tw)
    assert cond.command(t0 - 20 * ms, [0.6, 0.0])
    got_pose, got_tw = cond.state_at("leader", t0 + 30 * ms)
    ref = LeaderModel(cfg.leader, pose.copy(), tw.copy())
    ref.advance((0.6, 0.0), 0.030, 3000)
    np.testing.assert_allclose(got_pose, ref.pose, atol=1e-5)
    np.testing.assert_allclose(got_tw, ref.twist, atol=1e-9)
    held = t0 + 30 * ms
    assert got_pose[0] > 0.3 * 0.030 + 1e-3   # ahead of the held twist
    # the margin's age: from the command (20 ms before the odometry) is no
    # younger than the odometry; a newer command resets it
    m_odom = cond.band_margin(held, 0.4, 0.6)
    assert cond.command(t0 + 25 * ms, [0.0, 0.0])
    assert cond.band_margin(held, 0.4, 0.6) < m_odom
    # the newer command acts from its send time: 25 ms of the ramp to 0.6,
    # then 5 ms of braking towards 0
    ref = LeaderModel(cfg.leader, pose.copy(), tw.copy())
    ref.advance((0.6, 0.0), 0.025, 2500)
    ref.advance((0.0, 0.0), 0.005, 500)
    np.testing.assert_allclose(cond.state_at("leader", held)[0], ref.pose,
                               atol=1e-5)
    # an older or repeated one is discarded and counted
    assert not cond.command(t0 + 25 * ms, [0.5, 0.0])
    assert not cond.command(t0, [0.5, 0.0])
    assert cond.discarded == {"command_duplicate": 1,
                              "command_out_of_order": 1}


def test_without_intent_the_commands_change_nothing():
    from carry_follower.control.inputs import InputConditioner
    cfg = Config().with_overrides({"controller.leader_intent": False})
    cond = InputConditioner.from_config(cfg)
    ms = 1_000_000
    cond.ingest("leader", 1000 * ms, [0.0, 0.0, 0.0], [0.3, 0.0])
    assert not cond.command(990 * ms, [0.6, 0.0])
    assert cond.commands == [] and cond.discarded == {}
    pose, tw = cond.state_at("leader", 1030 * ms)
    np.testing.assert_allclose(pose, [0.3 * 0.030, 0.0, 0.0], atol=1e-12)


def test_no_command_is_the_follower_without_intent_counted():
    """Intent on, and every command lost: the follower without intent,
    step for step, with each step counted as a fallback."""
    from carry_follower.simulation.faults import spec_from_mapping
    cfg = Config().with_overrides(TIGHT)
    sc = load_scenario("s_curve")
    lost = spec_from_mapping({"leader_cmd": {"drop": 1.0}})
    a = simulate(cfg, sc, 2.0, faults=lost)
    b = simulate(cfg.with_overrides({"controller.leader_intent": False}),
                 sc, 2.0, faults=lost)
    assert np.array_equal(np.asarray(a.torque), np.asarray(b.torque))
    assert a.intent_fallbacks == len(a.t) == round(2.0 / cfg.controller.ts)
    assert a.summary()["intent_fallbacks"] == a.intent_fallbacks


def test_a_command_as_late_as_the_odometry_is_never_worse_than_none():
    """`reverse` on the tight band with the leader's odometry 50 ms late:
    its command, 50 ms late as well, still holds D closer to the band than
    no command (the step is out of reach for any causal follower at that
    delay, docs/rate.md, so both leave the band, the command less)."""
    from carry_follower.simulation.faults import spec_from_mapping
    cfg = Config().with_overrides(TIGHT)
    sc = load_scenario("reverse")
    late = spec_from_mapping({"leader_odom": {"delay": 0.05},
                              "leader_cmd": {"delay": 0.05}})
    with_ = simulate(cfg, sc, faults=late).summary()
    without = simulate(cfg.with_overrides({"controller.leader_intent":
                                           False}), sc,
                       faults=late).summary()
    assert with_["intent_fallbacks"] <= 5   # the first 50 ms
    assert with_["violations"] < without["violations"]
    assert with_["d_min"] > without["d_min"]
    assert with_["d_max"] < without["d_max"]
    assert with_["d_rms_error"] < without["d_rms_error"]


# -- a command heard within a sample: the sample's step taken again -------------

def test_a_step_taken_again_is_the_same_sample():
    """``step(again=True)`` re-takes the last sample with newer inputs: it
    starts from what the controller held before that step, so with the same
    inputs it gives the same torque, and the samples after it are those of
    a controller that took each sample once.  Taken twice as two samples
    instead, the disturbance observer and the shifted plan see one more
    sample and the next torque differs."""
    cfg = Config().with_overrides(TIGHT)
    s1 = ([1.0, 1.0, math.pi / 2], [0.5, 0.0], [1.0, 0.5, math.pi / 2],
          [0.45, 0.02])
    s2 = ([1.0, 1.005, math.pi / 2], [0.5, 0.0], [1.0, 0.504, math.pi / 2],
          [0.47, 0.01])
    once = FollowerController.from_config(cfg)
    again = FollowerController.from_config(cfg)
    twice = FollowerController.from_config(cfg)
    r1 = once.step(*s1, leader_command=[0.5, 0.0])
    for c in (again, twice):
        c.step(*s1, leader_command=[-0.5, 0.0])    # the old news
    ra = again.step(*s1, leader_command=[0.5, 0.0], again=True)
    twice.step(*s1, leader_command=[0.5, 0.0])
    np.testing.assert_allclose(ra.torque, r1.torque, atol=1e-4)
    np.testing.assert_allclose(again.disturbance, once.disturbance,
                               atol=1e-9)
    assert again.intent_used == once.intent_used == 1
    n1 = once.step(*s2, leader_command=[0.5, 0.0])
    na = again.step(*s2, leader_command=[0.5, 0.0])
    nt = twice.step(*s2, leader_command=[0.5, 0.0])
    np.testing.assert_allclose(na.torque, n1.torque, atol=1e-4)
    np.testing.assert_allclose(again.disturbance, once.disturbance,
                               atol=1e-6)
    assert np.abs(twice.disturbance - once.disturbance).max() > 1e-3
    assert np.abs(nt.torque - n1.torque).max() > 1e-3
    # after a brake there is no sample to take again: a plain step
    b = FollowerController.from_config(cfg)
    b.brake(np.array([0.45, 0.02]))
    rb = b.step(*s1, leader_command=[0.5, 0.0], again=True)
    np.testing.assert_allclose(rb.torque, r1.torque, atol=1e-4)


def test_command_changed_compares_v_and_omega_at_the_arm():
    from carry_follower.control.inputs import command_changed
    assert command_changed(None, (0.0, 0.0), 0.5, 0.05)
    assert not command_changed((0.5, 0.0), (0.5, 0.0), 0.5, 0.05)
    assert not command_changed((0.5, 0.0), (0.54, 0.09), 0.5, 0.05)
    assert command_changed((0.5, 0.0), (0.56, 0.0), 0.5, 0.05)
    assert command_changed((0.5, 0.0), (0.5, 0.11), 0.5, 0.05)
    assert command_changed((0.5, 0.0), (-0.5, 0.0), 0.5, 0.05)
