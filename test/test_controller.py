"""FollowerController: one RHC step (paper Steps 2-4) without ROS."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from carry_follower.control.controller import FollowerController, StepResult
from carry_follower.control.model import deadbeat_brake
from carry_follower.params import paper_faithful_overrides
from carry_follower.params import Config, ParameterError

PI = math.pi
# The paper's method: this file tests it (test_predictive.py the new mode).
CFG = Config().with_overrides(paper_faithful_overrides())
TMIN, TMAX = CFG.robot.torque_min, CFG.robot.torque_max
H = CFG.controller.horizon

LEADER = np.array([1.0, 1.0, PI / 2])
FOLLOWER = np.array([1.0, 0.5, PI / 2])


def _ctrl(**ctrl_changes) -> FollowerController:
    cfg = Config(controller=CFG.controller.replace(**ctrl_changes))
    return FollowerController.from_config(cfg)


def test_step_result_fields():
    c = _ctrl()
    r = c.step(LEADER, [0.5, 0.0], FOLLOWER, [0.0, 0.0])
    assert isinstance(r, StepResult)
    assert r.success and r.source == "qp"
    assert r.torque.shape == (2,)
    for a in (r.slack, r.z_pred, r.u_pred, r.bounds.lower, r.bounds.upper):
        assert a.shape == (H, 2)
        assert np.all(np.isfinite(a))
    for x in (r.solve_time_s, r.step_time_s, r.distance, r.slack_max,
              r.reference.v, r.reference.omega):
        assert math.isfinite(x)
    assert r.iterations >= 1
    assert 0.0 < r.solve_time_s <= r.step_time_s
    assert_allclose(r.distance, 0.5, rtol=1e-12)
    # Paper start: D = D^d, so v^d = v_l and omega^d = 0.
    assert_allclose([r.reference.v, r.reference.omega], [0.5, 0.0],
                    atol=1e-12)
    # The applied torque is the first of the plan; at rest and asked for
    # 0.5 m/s straight ahead, both wheels push forward equally.
    assert_allclose(r.torque, r.u_pred[0], atol=1e-9)
    assert r.torque[0] > 0 and r.torque[1] > 0
    assert_allclose(r.torque[0], r.torque[1], atol=1e-5)
    # z_pred is the model's prediction of the plan.
    z1 = c.ad @ np.zeros(2) + c.bd @ r.u_pred[0]
    assert_allclose(r.z_pred[0], z1, atol=1e-9)
    assert set(r.active) == {"v_min", "v_max", "omega_min", "omega_max"}


def test_active_reports_bound_at_first_step():
    # Paper start, leader at 0.5 m/s: v^d = v_l = 0.5.  The band allows
    # that (v_fmax = (0.525 - 0.4)/0.05 = 2.5, v_fmin < 0), but a motor
    # limit |v| <= 0.2 does not: v_max must bind, v_min must not.
    cfg = Config(robot=CFG.robot.replace(v_max=0.2))
    c = FollowerController.from_config(cfg)
    r = c.step(LEADER, [0.5, 0.0], FOLLOWER, [0.2, 0.0])
    assert r.success
    assert not r.bounds.contradictory
    assert_allclose([r.bounds.v_min, r.bounds.v_max], [-0.2, 0.2])
    assert r.active["v_max"]
    assert not r.active["v_min"]
    assert np.max(r.slack) < 1e-6
    assert np.all(r.z_pred[:, 0] <= 0.2 + 1e-5)


# ------------------------------------------------------ property test

pose = st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-PI, PI))
twist = st.tuples(st.floats(-1.5, 1.5), st.floats(-3, 3))


@st.composite
def band(draw):
    d_min = draw(st.floats(0.05, 1.0))
    d_max = d_min + draw(st.floats(0.01, 1.0))
    d_des = d_min + draw(st.floats(0.0, 1.0)) * (d_max - d_min)
    return d_min, d_des, d_max


# One controller per mode, shared across examples: successive steps from
# unrelated states also exercise the warm start and the fallbacks.
_SHARED = {"paper": _ctrl(), "none": _ctrl(constraint_mode="none")}


@settings(max_examples=300, deadline=None)
@given(lp=pose, lt=twist, fp=pose, ft=twist, b=band(),
       mode=st.sampled_from(["paper", "none"]))
def test_torque_always_finite_and_within_limits(lp, lt, fp, ft, b, mode):
    c = _SHARED[mode]
    c.set_band(*b)
    r = c.step(np.array(lp), np.array(lt), np.array(fp), np.array(ft))
    assert np.all(np.isfinite(r.torque))
    assert np.all(r.torque >= TMIN) and np.all(r.torque <= TMAX)
    assert r.source in ("qp", "previous_plan", "brake")
    assert_allclose(r.distance, math.hypot(lp[0] - fp[0], lp[1] - fp[1]),
                    rtol=1e-12)
    if r.success:
        assert np.all(np.isfinite(r.slack)) and np.all(r.slack >= 0.0)


# ------------------------------------------------------------ bad input

@pytest.mark.parametrize("arg,value", [
    ("leader_pose", [math.nan, 1.0, 0.0]),
    ("leader_twist", [0.5, math.inf]),
    ("follower_pose", [1.0, 0.5, -math.inf]),
    ("follower_twist", [math.nan, 0.0]),
    ("leader_pose", [1.0, 1.0]),            # wrong length
])
def test_non_finite_or_malformed_input_raises(arg, value):
    c = _ctrl()
    args = dict(leader_pose=LEADER, leader_twist=[0.5, 0.0],
                follower_pose=FOLLOWER, follower_twist=[0.0, 0.0])
    good = c.step(**args)
    args[arg] = value
    with pytest.raises(ValueError, match=arg):
        c.step(**args)
    # The failed call left the controller usable.
    args[arg] = dict(leader_pose=LEADER, leader_twist=[0.5, 0.0],
                     follower_pose=FOLLOWER,
                     follower_twist=[0.0, 0.0])[arg]
    again = c.step(**args)
    assert again.success
    assert_allclose(again.torque, good.torque, atol=1e-4)


# ------------------------------------------------------------- set_band

def test_set_band_validates_as_a_whole():
    c = _ctrl()
    # Whole band moved above the old d_max in one call: fine.
    c.set_band(0.7, 0.8, 0.9)
    assert (c.ctrl.d_min, c.ctrl.d_des, c.ctrl.d_max) == (0.7, 0.8, 0.9)
    # The new band is the one the step uses.
    r = c.step([0.0, 0.0, 0.0], [0.0, 0.0], [-0.8, 0.0, 0.0], [0.0, 0.0])
    assert_allclose(r.reference.v, 0.0, atol=1e-12)   # rho' = D^d
    assert_allclose(r.bounds.geometry.v_fmax * 0.05, 0.8 - 0.7, rtol=1e-12)


@pytest.mark.parametrize("b,name", [
    ((0.6, 0.6, 0.6), "controller.d_min"),
    ((0.5, 0.45, 0.6), "controller.d_des"),
    ((math.nan, 0.5, 0.6), "controller.d_min"),
    ((-0.1, 0.3, 0.6), "controller.d_min"),
])
def test_set_band_rejects_bad_band_and_keeps_old(b, name):
    c = _ctrl()
    before = c.ctrl
    with pytest.raises(ParameterError, match=name):
        c.set_band(*b)
    assert c.ctrl == before


# ---------------------------------------------------------------- brake

@pytest.mark.parametrize("ft", [[0.0, 0.0], [0.02, -0.05], [1.0, 3.0],
                                [-0.8, 2.0]])
def test_brake_within_limits_and_opposes(ft):
    c = _ctrl()
    c.step(LEADER, [0.5, 0.0], FOLLOWER, [0.0, 0.0])
    u = c.brake(ft)
    assert u.shape == (2,) and np.all(np.isfinite(u))
    assert np.all(u >= TMIN) and np.all(u <= TMAX)
    assert_allclose(u, deadbeat_brake(c.ad, c.bd, np.array(ft), TMIN, TMAX),
                    rtol=0, atol=0)
    dz = c.bd @ u
    for i in range(2):
        if ft[i] != 0.0:
            assert dz[i] * ft[i] < 0.0
    # After a brake the controller still steps normally.
    r = c.step(LEADER, [0.5, 0.0], FOLLOWER, [0.0, 0.0])
    assert r.success and r.source == "qp"


def test_brake_rejects_non_finite():
    with pytest.raises(ValueError):
        _ctrl().brake([math.nan, 0.0])


# ------------------------------------------------------------- fallbacks

def test_solver_failure_without_plan_brakes():
    # One OSQP iteration cannot converge: the step must brake, not apply
    # OSQP's unconverged x.
    c = _ctrl(max_iter=1)
    ft = np.array([0.4, -0.6])
    r = c.step(LEADER, [0.5, 0.0], FOLLOWER, ft)
    assert not r.success
    assert r.source == "brake"
    assert np.all(np.isnan(r.u_pred)) and np.all(np.isnan(r.slack))
    assert math.isnan(r.slack_max)
    assert not any(r.active.values())
    assert_allclose(r.torque, deadbeat_brake(c.ad, c.bd, ft, TMIN, TMAX),
                    rtol=0, atol=0)


def test_solver_failure_walks_the_last_plan_then_brakes():
    c = _ctrl()
    ok = c.step(LEADER, [0.5, 0.0], FOLLOWER, [0.0, 0.0])
    plan = ok.u_pred.copy()
    real_solve = c.qp.solve

    def failing(*args, **kw):
        sol = real_solve(*args, **kw)
        return dataclasses.replace(sol, success=False,
                                   u=np.full_like(sol.u, np.nan))

    c.qp.solve = failing
    ft = np.array([0.1, 0.0])
    for k in range(1, H):
        r = c.step(LEADER, [0.5, 0.0], FOLLOWER, ft)
        assert r.source == "previous_plan"
        assert_allclose(r.torque, np.clip(plan[k], TMIN, TMAX), rtol=0,
                        atol=0)
    r = c.step(LEADER, [0.5, 0.0], FOLLOWER, ft)
    assert r.source == "brake"
    assert_allclose(r.torque, deadbeat_brake(c.ad, c.bd, ft, TMIN, TMAX),
                    rtol=0, atol=0)
    c.qp.solve = real_solve
    r = c.step(LEADER, [0.5, 0.0], FOLLOWER, ft)
    assert r.success and r.source == "qp"
