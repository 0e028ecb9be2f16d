"""The predictive band, the feed-forward reference, the disturbance observer
and the DAQP solver: the shipped modes."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from carry_follower.control.band import StepInputs
from carry_follower.control.modes import make_mode
from carry_follower.control.controller import FollowerController
from carry_follower.analysis.feasibility import radial_step_excursion
from carry_follower.control.model import DiffDriveModel, integrate_plant
from carry_follower.params import (Config, LeaderParams, RobotParams,
                                   load_config, overlay,
                                   paper_faithful_overrides)
from carry_follower.control.prediction import HorizonPredictor, leader_arc
from carry_follower.simulation.scenarios import (HARD_SET, PAPER_SCENARIOS,
                                      load_scenario, random_drive)
from carry_follower.simulation.sim import simulate

ROBOT = RobotParams()
MODEL = DiffDriveModel.from_params(ROBOT)
WIDE, TIGHT = (0.4, 0.6), (0.45, 0.55)
# The structural tests (rows, solvers, QP forms, re-linearization) run the
# 20 Hz follower: the same code on a fifth of the steps, on the unblocked
# H_p = 10 problem that OSQP and the sparse form take; the band's quality
# tests run the shipped default.
HZ20 = overlay("20hz")


@functools.lru_cache(maxsize=None)
def _simulated(cfg: Config, name: str, plant=None):
    """The core simulator's run of ``cfg`` on scenario ``name``, once per
    module for every test that drives the same configuration (the band
    tests' default runs are the solver test's DAQP runs)."""
    sc = random_drive(int(name[7:])) if name.startswith("random_") \
        else load_scenario(name)
    return simulate(cfg, sc, plant=plant)


def run(name: str, band, plant_key=None, factor=1.0, base=None, **over):
    cfg = load_config(overrides={**(base or {}),
                                 "controller.d_min": band[0],
                                 "controller.d_max": band[1],
                                 **{f"controller.{k}": v
                                    for k, v in over.items()}})
    plant = None
    if plant_key is not None:
        plant = cfg.robot.replace(
            **{plant_key: getattr(cfg.robot, plant_key) * factor})
    return _simulated(cfg, name, plant)


# -- the linearized prediction ------------------------------------------------

def _rollout(pose, z0, u, points, substeps=40):
    """Positions at the predictor's instants from the simulator's own RK4."""
    st_ = np.array([*pose, *z0], float)
    out = []
    u = np.asarray(u).reshape(-1, 2)
    for j in range(u.shape[0]):
        for _ in range(points):
            st_ = integrate_plant(MODEL, st_, u[j], 0.05 / points, substeps)
            out.append(st_[:2].copy())
    return np.array(out)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1))
def test_prediction_matches_the_simulator_open_loop(seed):
    rng = np.random.default_rng(seed)
    pred = HorizonPredictor(MODEL, 0.05, 10, 2)
    pose = rng.uniform([-2, -2, -math.pi], [2, 2, math.pi])
    z0 = rng.uniform([-1.0, -3.0], [1.0, 3.0])
    u = rng.uniform(-1.5, 1.5, 20)
    # Over the 0.5 s horizon, with torques jumping across the full range
    # every step: within 0.2 mm of the RK4 integration (midpoint rule).
    assert np.max(np.abs(pred.positions(pose, z0, u)
                         - _rollout(pose, z0, u, 2))) < 2e-4


def test_prediction_jacobian_against_finite_differences():
    rng = np.random.default_rng(1)
    pred = HorizonPredictor(MODEL, 0.05, 10, 3)
    for _ in range(5):
        pose = rng.uniform(-1, 1, 3)
        z0 = rng.uniform([-0.8, -2], [0.8, 2])
        u = rng.uniform(-1.5, 1.5, 20)
        w = rng.uniform(-1, 1, 2)
        lin = pred.linearize(pose, z0, u, w)
        assert_allclose(lin.positions, pred.positions(pose, z0, u, w),
                        atol=1e-14)
        for i in range(20):
            d = np.zeros(20)
            d[i] = 1e-6
            fd = (pred.positions(pose, z0, u + d, w)
                  - pred.positions(pose, z0, u - d, w)) / 2e-6
            assert_allclose(fd[:, 0], lin.jac_x[:, i], atol=1e-8)
            assert_allclose(fd[:, 1], lin.jac_y[:, i], atol=1e-8)


def test_linearization_error_is_second_order():
    pred = HorizonPredictor(MODEL, 0.05, 10, 2)
    pose, z0 = np.array([0.0, 0.0, 0.3]), np.array([0.4, 0.5])
    u0 = np.full(20, 0.2)
    lin = pred.linearize(pose, z0, u0)
    rng = np.random.default_rng(2)
    direction = rng.uniform(-1, 1, 20)
    errs = []
    for eps in (0.1, 0.05, 0.025):
        u = u0 + eps * direction
        errs.append(np.max(np.abs(lin.positions_at(u)
                                  - pred.positions(pose, z0, u))))
    # halving the step quarters the error
    assert errs[1] / errs[0] == pytest.approx(0.25, abs=0.03)
    assert errs[2] / errs[1] == pytest.approx(0.25, abs=0.03)


def test_leader_arc_is_the_leader_model():
    from carry_follower.control.leader import LeaderModel
    lm = LeaderModel(LeaderParams(), np.array([1.0, 2.0, 0.4]),
                     np.array([0.5, 0.7]))
    times = np.arange(1, 21) * 0.025
    arc = leader_arc(lm.pose, lm.twist, times)
    pts = []
    for _ in range(20):
        lm.advance((0.5, 0.7), 0.025, 5)
        pts.append(lm.pose[:2].copy())
    assert_allclose(arc, np.array(pts), atol=1e-12)


# -- the rows ---------------------------------------------------------------

def _mode(points=2):
    cfg = load_config(overrides=HZ20)
    pred = HorizonPredictor(MODEL, cfg.controller.ts, cfg.controller.horizon,
                            points)
    return make_mode("predictive", cfg.controller.replace(band_points=points),
                     cfg.robot, pred), pred


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1),
       px=st.floats(-3, 3), py=st.floats(-3, 3))
def test_min_half_plane_never_admits_a_point_inside_c1(seed, px, py):
    rng = np.random.default_rng(seed)
    mode, pred = _mode()
    lp = rng.uniform([-1, -1, -math.pi], [1, 1, math.pi])
    lt = rng.uniform([-0.5, -1], [0.5, 1])
    fp = lp + np.r_[rng.uniform(0.3, 0.7) * np.array(
        [math.cos(a := rng.uniform(-math.pi, math.pi)), math.sin(a)]), 0.0]
    ft = rng.uniform([-0.5, -1], [0.5, 1])
    rows = mode.rows(StepInputs(lp, lt, fp, ft, 0.4, 0.6,
                                rng.uniform(-1.5, 1.5, 20), np.zeros(2)))
    info = rows.info
    p = np.array([px, py])
    for n in range(pred.n):
        # the half-plane of instant n, on any point of the plane
        if info.normals[n] @ (p - info.leader[n]) >= info.lower[n]:
            assert np.hypot(*(p - info.leader[n])) >= info.lower[n] - 1e-12
            assert info.lower[n] >= 0.4 - 1e-12 or \
                np.hypot(*(fp[:2] - lp[:2])) < 0.4 + 0.002


def test_rows_are_the_linearized_distance():
    mode, pred = _mode()
    lp, lt = np.array([0.0, 0.0, 0.2]), np.array([0.5, 0.3])
    fp, ft = np.array([-0.5, 0.0, 0.0]), np.array([0.45, 0.1])
    un = np.tile([0.3, 0.25], 10)
    rows = mode.rows(StepInputs(lp, lt, fp, ft, 0.4, 0.6, un, np.zeros(2)))
    # at the nominal plan, G U + const equals nu . (p - l) = D exactly
    d_nom = np.hypot(*(rows.info.follower_nominal - rows.info.leader).T)
    const = rows.pos_lower - rows.info.lower
    assert_allclose(rows.pos_matrix @ un - const, d_nom, atol=1e-12)
    # the barrier envelope: the band widens from D0 towards its edges
    d0 = 0.5
    lo, hi = rows.info.lower, rows.info.upper
    assert np.all(np.diff(lo) < 0) and np.all(np.diff(hi) > 0)
    assert np.all(lo > 0.4) and np.all(hi < 0.6) and np.all(lo < d0)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1))
def test_step_is_finite_and_within_limits_for_any_state(seed):
    rng = np.random.default_rng(seed)
    c = FollowerController.from_config(Config())
    for _ in range(4):
        lp = rng.uniform([-5, -5, -4], [5, 5, 4])
        fp = lp + np.r_[rng.uniform(-1.5, 1.5, 2), rng.uniform(-4, 4)]
        lt = rng.uniform([-1, -2], [1, 2])
        ft = rng.uniform([-1.5, -4], [1.5, 4])
        r = c.step(lp, lt, fp, ft)
        assert np.all(np.isfinite(r.torque))
        assert np.all(r.torque >= ROBOT.torque_min)
        assert np.all(r.torque <= ROBOT.torque_max)
        assert r.source in ("qp", "previous_plan", "brake")
        if r.success:
            assert np.all(np.isfinite(r.d_pred))


# -- closed loop ---------------------------------------------------------------

#: (drive, band) the physics forbids (test_impossible_cases_are_impossible)
IMPOSSIBLE = {("reverse", TIGHT)}


@pytest.mark.slow
@pytest.mark.parametrize("band", [WIDE, TIGHT], ids=["wide", "tight"])
@pytest.mark.parametrize("name", PAPER_SCENARIOS + HARD_SET)
def test_default_mode_holds_the_band(name, band):
    s = run(name, band).summary()
    assert s["solver_failures"] == 0
    if (name, band) in IMPOSSIBLE:
        # as close to the edge as the physics lets it
        assert s["d_min"] > 0.4 and s["d_max"] < 0.6
        return
    assert s["violations"] == 0, s


@pytest.mark.slow
@pytest.mark.parametrize("band", [WIDE, TIGHT], ids=["wide", "tight"])
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_default_mode_holds_the_band_on_random_drives(seed, band):
    assert run(f"random_{seed}", band).summary()["violations"] == 0


def test_impossible_cases_are_impossible():
    """The leader's 1 m/s reversal, seen one sample late, closes the gap by
    more than the 0.05 m from D^d to the tight band's D_min."""
    e = radial_step_excursion(ROBOT, LeaderParams(), 0.05, 0.5, -0.5)
    assert e < -0.05
    # ... while every smaller step in the hard set leaves room
    assert radial_step_excursion(ROBOT, LeaderParams(), 0.05, 0.5, 0.0) \
        > -0.05
    assert radial_step_excursion(ROBOT, LeaderParams(), 0.05, 0.0, 0.5) \
        < 0.05


@pytest.mark.slow
@pytest.mark.parametrize("band", [WIDE, TIGHT], ids=["wide", "tight"])
def test_circle_converges_to_d_des(band):
    tr = run("circle", band)
    t, d = np.asarray(tr.t_sub), np.asarray(tr.d_sub)
    driving = (t >= 5.0) & (t < 4 * math.pi)   # until the final stop
    assert np.max(np.abs(d[driving] - 0.5)) <= 0.005
    # the paper's law does not (fig. 20): an offset of 3 cm and more
    paper = run("circle", band, base=paper_faithful_overrides())
    tp, dp = np.asarray(paper.t_sub), np.asarray(paper.d_sub)
    assert np.max(np.abs(dp[(tp >= 5.0) & (tp < 4 * math.pi)] - 0.5)) > 0.02


@pytest.mark.slow
@pytest.mark.parametrize("factor", [0.7, 1.3])
@pytest.mark.parametrize("key", ["mass", "viscous_friction", "yaw_inertia"])
def test_model_mismatch_circle(key, factor):
    tr = run("circle", TIGHT, key, factor)
    assert tr.summary()["violations"] == 0
    t, d = np.asarray(tr.t_sub), np.asarray(tr.d_sub)
    settled = (t >= 8.0) & (t < 4 * math.pi)
    assert np.max(np.abs(d[settled] - 0.5)) <= 0.010


@pytest.mark.slow
def test_disturbance_observer_removes_the_friction_offset():
    with_obs = run("circle", WIDE, "viscous_friction", 1.3)
    without = run("circle", WIDE, "viscous_friction", 1.3,
                  disturbance_observer=False)
    t = np.asarray(with_obs.t_sub)
    settled = (t >= 8.0) & (t < 4 * math.pi)
    e_with = np.max(np.abs(np.asarray(with_obs.d_sub)[settled] - 0.5))
    e_without = np.max(np.abs(np.asarray(without.d_sub)[settled] - 0.5))
    assert e_with < 0.002 < e_without


# -- solvers ------------------------------------------------------------------

def _drive_torques(cfg: Config, name: str) -> tuple[int, np.ndarray]:
    """``(solver failures, torques)`` of the core simulator's (cached) run
    on ``name``; the solver test and the QP-form test share OSQP's
    condensed run, the solver test and the band test the default (DAQP)
    one."""
    tr = _simulated(cfg, name)
    return tr.summary()["solver_failures"], np.asarray(tr.torque)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["paper", "predictive"])
@pytest.mark.parametrize("name", PAPER_SCENARIOS + HARD_SET)
def test_daqp_and_osqp_give_the_same_torques(name, mode):
    over = paper_faithful_overrides() if mode == "paper" else HZ20
    torques = {}
    for solver in ("osqp", "daqp"):
        # (OSQP's form pinned to the one "auto" takes at this horizon,
        # so the run is the QP-form test's condensed one)
        cfg = load_config(overrides={**over, "controller.solver": solver,
                                     "controller.constraint_mode": mode,
                                     "controller.d_min": 0.45,
                                     "controller.d_max": 0.55,
                                     **({"controller.qp_form": "condensed"}
                                        if solver == "osqp" else {})})
        failures, torques[solver] = _drive_torques(cfg, name)
        assert failures == 0
    assert np.max(np.abs(torques["osqp"] - torques["daqp"])) <= 1e-6


# -- QP forms ------------------------------------------------------------------

def _controllers(**over):
    out = {}
    for form in ("condensed", "sparse"):
        cfg = load_config(overrides={**HZ20, "controller.solver": "osqp",
                                     "controller.qp_form": form,
                                     **{f"controller.{k}": v
                                        for k, v in over.items()}})
        out[form] = FollowerController.from_config(cfg)
    return out


@pytest.mark.parametrize("seed", range(6))
def test_sparse_ltv_rows_equal_the_condensed_rows(seed):
    """The sparse form's LTV position states are the same linearization as
    the condensed form's G: same torques, plans, velocities and position
    slack, step after step (warm starts, nominal plans, observer), on the
    states of a closed-loop random drive, tight band, several horizons."""
    rng = np.random.default_rng(seed)
    h = int(rng.choice([1, 3, 10, 17]))
    # one linearization per sample and OSQP's 4000-iteration limit: this
    # compares the two forms of the same rows where ADMM converges well on
    # both (past the limit the comparison stops, below); extra passes and
    # slow ADMM solves leave plan tails apart at its tolerance while the
    # torques agree (the closed-loop test below holds those)
    over = dict(horizon=h, band_points=int(rng.integers(1, 4)), d_min=0.45,
                d_max=0.55, band_iterations=1, max_iter=4000, move_blocks=0)
    ctl = _controllers(**over)
    cfg = load_config(overrides={**HZ20, **{f"controller.{k}": v
                                            for k, v in over.items()}})
    tr = simulate(cfg, random_drive(seed), duration=3.0)
    states = list(zip(tr.leader_pose, tr.leader_twist, tr.follower_pose,
                      tr.follower_twist))
    compared = 0
    for lp, lt, fp, ft in states:
        a = ctl["condensed"].step(lp, lt, fp, ft)
        b = ctl["sparse"].step(lp, lt, fp, ft)
        if not (a.success and b.success):
            # OSQP hit its iteration limit (ADMM: the two forms converge
            # differently); the fallbacks then make the histories differ
            break
        assert_allclose(b.torque, a.torque, atol=1e-6)
        assert_allclose(b.u_pred, a.u_pred, atol=1e-6)
        assert_allclose(b.z_pred, a.z_pred, atol=1e-6)
        assert_allclose(b.slack_pos, a.slack_pos, atol=1e-6)
        compared += 1
    assert len(states) == 60 and compared >= 20


def test_qp_form_auto_and_refusals():
    from carry_follower.control.controller import SPARSE_FROM_HORIZON, qp_form
    assert qp_form("daqp", "auto", 80) == "condensed"
    assert qp_form("osqp", "auto", SPARSE_FROM_HORIZON - 1) == "condensed"
    assert qp_form("osqp", "auto", SPARSE_FROM_HORIZON) == "sparse"
    assert qp_form("osqp", "condensed", 80) == "condensed"
    with pytest.raises(ValueError, match="qp_form"):
        qp_form("daqp", "sparse", 10)
    # paper mode's settings pin the condensed form (bit-for-bit golden)
    assert paper_faithful_overrides()["controller.qp_form"] == "condensed"


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["paper", "none", "predictive"])
@pytest.mark.parametrize("name", PAPER_SCENARIOS + HARD_SET)
def test_sparse_and_condensed_give_the_same_torques(name, mode):
    if (name, TIGHT) in IMPOSSIBLE and mode == "predictive":
        # the rows fight the physics all the way; ADMM on the sparse form
        # then needs up to 4450 iterations once (limit 4000): one fallback
        # step, after which the runs differ.  The wide band instead:
        band = WIDE
    else:
        band = TIGHT
    over = paper_faithful_overrides() if mode == "paper" else HZ20
    torques = {}
    for form in ("condensed", "sparse"):
        cfg = load_config(overrides={**over, "controller.solver": "osqp",
                                     "controller.qp_form": form,
                                     "controller.constraint_mode": mode,
                                     "controller.d_min": band[0],
                                     "controller.d_max": band[1]})
        failures, torques[form] = _drive_torques(cfg, name)
        assert failures == 0
    assert np.max(np.abs(torques["condensed"] - torques["sparse"])) <= 1e-6


# -- leader ramp and re-linearization ------------------------------------------

def test_leader_ramp_arc():
    from carry_follower.control.leader import LeaderModel
    from carry_follower.control.prediction import leader_ramp_arc
    times = np.arange(1, 21) * 0.025
    pose, tw = np.array([0.5, -0.2, 1.0]), np.array([0.1, 0.2])
    # no acceleration: the constant-twist arc
    assert_allclose(leader_ramp_arc(pose, tw, [0.0, 0.0], times, 0.05),
                    leader_arc(pose, tw, times), atol=1e-15)
    # a leader still ramping at its limit towards a command, one sample on
    lm = LeaderModel(LeaderParams(), pose.copy(), tw.copy())
    pts = []
    for _ in range(20):
        lm.advance((0.6, 0.2), 0.025, 50)   # reaches 0.6 after 0.05 s
        pts.append(lm.pose[:2].copy())
    ramp = leader_ramp_arc(pose, tw, [10.0, 0.0], times, 0.05, steps=50)
    # (the leader model's own sub-steps are first order: 1e-4 m here)
    assert_allclose(ramp, np.array(pts), atol=3e-4)
    held = leader_arc(pose, tw, times)
    assert np.max(np.abs(held - np.array(pts))) > 0.1   # 0.5 m/s short


def test_relinearization_when_the_plan_changes_course():
    """When the leader changes course (the end of the U-turn, the stop),
    the plan moves far from the previous one; the rows are then linearized
    again about the new plan, until the linearized prediction of the
    applied plan is within tolerance.  On straight motion the positions are
    linear in the torques and one linearization is exact."""
    cfg = load_config(overrides={**HZ20, "controller.d_min": 0.45,
                                 "controller.d_max": 0.55})
    c = cfg.controller
    seen = []

    def grab(k, n, t, res):
        seen.append(res)
    simulate(cfg, load_scenario("u_turn"), progress=grab)
    counts = np.array([r.linearizations for r in seen])
    assert counts.max() >= 2           # 3 such samples here
    assert np.mean(counts == 1) > 0.9  # one real-time iteration otherwise
    for r in seen:
        if not r.success or r.linearizations == c.band_iterations:
            continue
        lin = r.constraint_info.linearization
        u = r.u_pred.reshape(-1)
        _, _, fp, ft = r._poses
        err = np.max(np.abs(r._predictor.linearized_positions(lin, u)
                            - r._predictor.positions(fp, ft, u,
                                                     r.disturbance)))
        assert err <= c.band_relinearize_tol
