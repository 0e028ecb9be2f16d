"""The leader's command as intent: prediction, fallback, closed loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carry_follower.control.controller import FollowerController
from carry_follower.control.leader import LeaderModel
from carry_follower.params import Config, LeaderParams
from carry_follower.control.prediction import leader_arc, leader_command_arc
from carry_follower.simulation.scenarios import load_scenario
from carry_follower.simulation.sim import leader_command_at, simulate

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


def test_leader_command_at_respects_the_delay():
    sc = load_scenario("reverse")
    assert leader_command_at(sc, 0.01, 0.05) is None
    t = 3.0
    np.testing.assert_array_equal(leader_command_at(sc, t, 0.05),
                                  sc.profile.at(t - 0.05))


def test_intent_holds_the_reversal_the_held_twist_cannot():
    """`reverse` on the tight band at 20 Hz: physically out of reach when
    the follower learns of the step from the leader's odometry (one sample
    late); with the command heard when the leader hears it, held."""
    # the hedged band holds it too (test_hedge): judged here without it
    base = Config().with_overrides({**TIGHT, "controller.hedge_speed": 0.0})
    without = simulate(base, load_scenario("reverse")).summary()
    with_ = simulate(base.with_overrides({"controller.leader_intent": True}),
                     load_scenario("reverse")).summary()
    assert without["violations"] > 0
    assert with_["violations"] == 0
    assert with_["d_rms_error"] < without["d_rms_error"]
