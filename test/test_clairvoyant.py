"""The clairvoyant bound: a known answer, the shipped follower as a
feasible point, and what the one-step bound says beside it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from carry_follower.analysis import clairvoyant as cv
from carry_follower.analysis.feasibility import (forced_excursions, forced_out_of_band,
                                       radial_step_excursion)
from carry_follower.control.model import DiffDriveModel
from carry_follower.params import load_config, overlay
from carry_follower.simulation.scenarios import csv_scenario
from carry_follower.simulation.sim import simulate


def _drive(tmp_path, rows, name="drive"):
    p = tmp_path / f"{name}.csv"
    p.write_text("t,v,omega\n" + "".join(f"{t},{v},{w}\n"
                                         for t, v, w in rows))
    return csv_scenario(p)


def _band(lo, hi, base=None):
    return load_config(overrides={**(base or {}), "controller.d_min": lo,
                                  "controller.d_max": hi})


def test_the_leader_and_the_plant_are_the_simulators(tmp_path):
    """The problem's leader track and its re-simulation of the shipped
    follower's torques are the simulator's run, to the last bit."""
    cfg = _band(0.45, 0.55)
    sc = _drive(tmp_path, [(0, 0.5, 0.3), (0.6, -0.4, -0.78), (1.2, 0, 0)])
    tr = simulate(cfg, sc)
    lxy = cv.leader_track(cfg, sc)
    assert np.array_equal(lxy.reshape(-1, 2),
                          np.asarray(tr.leader_xy_sub)[1:])
    _, d = cv.rollout(cfg, sc, np.asarray(tr.torque), lxy)
    assert np.array_equal(d, np.asarray(tr.d_sub))


def _lp_answer(cfg, sc):
    """The same problem on a straight line as a linear program: both wheels
    at the same torque, the follower's (y, v) through the RK4 sub-steps of
    the linear eq. 5, D = y_leader - y_follower (an independent
    formulation, solved by HiGHS)."""
    n, m, h = cv._grid(cfg, sc)
    mod = DiffDriveModel.from_params(cfg.robot)
    a = np.array([[0.0, 1.0], [0.0, mod.a1]])
    b = np.array([0.0, 2.0 * mod.b1])
    ly = cv.leader_track(cfg, sc)[:, :, 1].reshape(-1)
    z, gz, y0, g = np.zeros(2), np.zeros((2, n)), [], []
    for k in range(n):
        for i in range(m):
            M = h[k, i] * a
            phi = np.eye(2) + M + M @ M / 2 + M @ M @ M / 6 \
                + M @ M @ M @ M / 24
            gam = h[k, i] * (np.eye(2) + M / 2 + M @ M / 6
                             + M @ M @ M / 24) @ b
            z, gz = phi @ z, phi @ gz
            gz[:, k] += gam
            y0.append(z[0])
            g.append(gz[0].copy())
    g = np.array(g)
    y0 = np.array(y0) + sc.follower_start[1]
    c = cfg.controller
    nd = len(ly)
    a_ub = np.vstack([np.hstack([g, np.ones((nd, 1))]),
                      np.hstack([-g, np.ones((nd, 1))])])
    b_ub = np.concatenate([ly - y0 - c.d_min, c.d_max - ly + y0])
    d0 = sc.leader_start[1] - sc.follower_start[1]
    r = cfg.robot
    from scipy.optimize import linprog  # (0.3 s: not at every collection)
    res = linprog(np.r_[np.zeros(n), -1.0], A_ub=a_ub, b_ub=b_ub,
                  bounds=[(r.torque_min, r.torque_max)] * n
                  + [(None, min(d0 - c.d_min, c.d_max - d0))],
                  method="highs")
    assert res.status == 0
    return res.x[-1]


def test_a_straight_start_against_a_linear_program(tmp_path):
    cfg = _band(0.45, 0.55)
    sc = _drive(tmp_path, [(0, 0.5, 0), (0.5, 0, 0)])
    res = cv.clairvoyant_bound(cfg, sc)
    assert res.status == "Solve_Succeeded"
    lp = _lp_answer(cfg, sc)
    assert res.nlp_margin_m == pytest.approx(lp, abs=1e-6)
    # IPOPT's own objective and the re-simulated margin agree as well
    assert res.nlp_objective_m == pytest.approx(res.nlp_margin_m, abs=1e-7)
    # and the start from rest is what bounds it: ~7.7 mm of growth
    assert 0.040 < res.margin_m < 0.045


def test_never_below_the_shipped_follower(tmp_path):
    """The shipped follower's run is a feasible point: IPOPT's solution
    (before taking the better of the two) keeps at least its margin."""
    for mode_file in (None, "config/paper_mode.yaml"):
        cfg = load_config(mode_file, {"controller.d_min": 0.45,
                                      "controller.d_max": 0.55})
        sc = _drive(tmp_path, [(0, 0.5, 0), (0.6, -0.5, 0.785),
                               (1.1, 0.5, -0.785), (1.9, 0, 0)])
        res = cv.clairvoyant_bound(cfg, sc)
        assert res.status == "Solve_Succeeded"
        assert res.nlp_margin_m >= res.causal_margin_m - 1e-7
        assert res.margin_m == max(res.nlp_margin_m, res.causal_margin_m)


def test_beside_the_one_step_bound(tmp_path):
    """Where the one-step bound's step comes at the start (no follower can
    prepare for it), a drive it calls impossible has a negative clairvoyant
    margin; a reversal later in the drive, which it also calls impossible
    for a follower at D^d, is not impossible for one that knows it is
    coming: the bound is a causal one, looser than the clairvoyant."""
    narrow = _band(0.495, 0.505)
    start = _drive(tmp_path, [(0, 0.5, 0), (0.4, 0.5, 0)], "start")
    e = radial_step_excursion(narrow.robot, narrow.leader,
                              narrow.controller.ts, 0.0, 0.5)
    assert forced_out_of_band([(0.0, e)], 0.5, 0.495, 0.505)
    res = cv.clairvoyant_bound(narrow, start)
    assert res.status == "Solve_Succeeded"
    assert res.margin_m < 0.0
    # knowing the start, it still loses less than the causal bound says
    assert res.margin_m > 0.005 - e
    # (at 20 Hz: at the default 100 Hz the one-step bound allows this
    # reversal, docs/adversary.md)
    tight = _band(0.45, 0.55, overlay("20hz"))
    rev = _drive(tmp_path, [(0, 0.5, 0), (2.0, -0.5, 0), (3.0, 0, 0)],
                 "reverse")
    tr = simulate(tight, rev)
    exc = forced_excursions(tr, tight.robot, tight.leader, rev.profile, 0.5)
    assert forced_out_of_band(exc, 0.5, 0.45, 0.55)
    assert cv.clairvoyant_bound(tight, rev).margin_m > 0.0


def test_cli(tmp_path, capsys):
    sc = tmp_path / "d.csv"
    sc.write_text("t,v,omega\n0,0.3,0\n0.3,0,0\n")
    out = tmp_path / "s.json"
    assert cv.main(["--leader-twist", str(sc), "--dmin", "0.45", "--dmax",
                    "0.55", "--summary-json", str(out), "--plot",
                    str(tmp_path / "d.png")]) == 0
    assert (tmp_path / "d.png").stat().st_size > 1000
    s = json.loads(out.read_text())
    assert s["band"] == [0.45, 0.55] and s["margin_m"] > 0.0
    assert s["margin_m"] >= s["causal_margin_m"]
    assert "clairvoyant margin" in capsys.readouterr().out
    assert cv.main(["--leader-twist", str(tmp_path / "none.csv")]) == 2
