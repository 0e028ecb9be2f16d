"""Closed loop: the paper's four scenarios, the unconstrained baseline, the
simulator's measurements and its command line."""

from __future__ import annotations

import functools
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from carry_follower.analysis.metrics import TIMING_KEYS
from carry_follower.params import load_config, paper_faithful_overrides
from carry_follower.simulation.scenarios import load_scenario
from carry_follower.simulation.sim import simulate

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parent.parent
WIDE, TIGHT = (0.4, 0.6), (0.45, 0.55)
SUMMARY_KEYS = {"d_min", "d_max", "violations", "time_outside_band_s",
                "d_rms_error", "steps", "solver_failures",
                "step_time_median_us", "step_time_p99_us"}


@functools.lru_cache(maxsize=None)
def run(scenario: str, band: tuple[float, float], mode: str = "paper",
        guard: bool = False):
    """The paper's method (``paper``, or its baseline ``none``) or another
    constraint mode with the shipped settings."""
    over = dict(paper_faithful_overrides()) if mode in ("paper", "none") \
        else {}
    cfg = load_config(overrides={**over, "controller.d_min": band[0],
                                 "controller.d_max": band[1],
                                 "controller.constraint_mode": mode})
    return simulate(cfg, load_scenario(scenario), guard=guard)


def _outside(trace):
    d = np.asarray(trace.d_sub)
    return int(np.sum((d < trace.d_min) | (d > trace.d_max)))


# -------------------------------------------------------- paper scenarios

@pytest.mark.parametrize("band", [WIDE, TIGHT], ids=["wide", "tight"])
@pytest.mark.parametrize("scenario", ["straight", "circle"])
def test_paper_scenarios_stay_in_band(scenario, band):
    tr = run(scenario, band)
    s = tr.summary()
    assert s["solver_failures"] == 0
    assert s["violations"] == 0
    assert _outside(tr) == 0          # recount from the raw samples
    assert band[0] <= s["d_min"] and s["d_max"] <= band[1]
    assert s["time_outside_band_s"] == 0.0
    # The follower really followed: the leader travelled several metres
    # and D stayed near D^d on average.
    lp = np.asarray(tr.leader_pose)
    assert np.hypot(*(lp[-1, :2] - lp[0, :2])) > 3.0
    assert s["d_rms_error"] < 0.05
    assert s["steps"] == round(load_scenario(scenario).duration / 0.05)


@pytest.mark.parametrize("scenario", ["straight", "circle"])
def test_unconstrained_baseline_leaves_tight_band(scenario):
    base = run(scenario, TIGHT, "none")
    s = base.summary()
    assert s["solver_failures"] == 0
    assert s["violations"] > 0
    assert s["violations"] == _outside(base)
    assert s["d_max"] > TIGHT[1] or s["d_min"] < TIGHT[0]
    assert_allclose(s["time_outside_band_s"],
                    s["violations"] * 0.05 / 10, rtol=1e-9)
    # Same run with the constraints on stays in: that is what they buy.
    assert run(scenario, TIGHT, "paper").summary()["violations"] == 0


@pytest.mark.parametrize("scenario", ["straight", "circle"])
def test_baseline_ignores_the_band(scenario):
    # Without constraints the band enters nowhere but the metrics, so the
    # trajectories for both bands must be the same numbers.
    a, b = run(scenario, TIGHT, "none"), run(scenario, WIDE, "none")
    assert np.array_equal(np.asarray(a.d_sub), np.asarray(b.d_sub))
    # ... whereas with constraints on, the tight band changes the run.
    p1, p2 = run(scenario, TIGHT), run(scenario, WIDE)
    assert not np.array_equal(np.asarray(p1.d_sub), np.asarray(p2.d_sub))


# ------------------------------------------------------------ measurements

def test_summary_keys():
    s = run("straight", WIDE).summary()
    assert SUMMARY_KEYS <= set(s)
    for k in SUMMARY_KEYS:
        assert isinstance(s[k], (int, float)) and math.isfinite(s[k]), k
    assert s["step_time_median_us"] > 0
    assert s["step_time_p99_us"] >= s["step_time_median_us"]


def test_distance_measured_at_substeps():
    tr = run("circle", WIDE)
    cfg = load_config(overrides=paper_faithful_overrides())
    n_sub = cfg.sim.substeps
    ts = cfg.controller.ts
    steps = len(tr.t)
    assert len(tr.d_sub) == steps * n_sub + 1
    assert len(tr.t_sub) == steps * n_sub + 1
    t = np.asarray(tr.t_sub)
    assert t[0] == 0.0
    assert tr.ts == ts
    assert_allclose(np.diff(t), ts / n_sub, rtol=1e-6)
    assert_allclose(t[-1], steps * ts, rtol=1e-12)
    # d_sub is |leader - follower| of the recorded sub-step positions ...
    lxy, fxy = np.asarray(tr.leader_xy_sub), np.asarray(tr.follower_xy_sub)
    assert_allclose(tr.d_sub, np.hypot(*(lxy - fxy).T), rtol=1e-12)
    # ... and at every control instant it is the distance the controller saw.
    assert_allclose(np.asarray(tr.d_sub)[::n_sub][:steps], tr.distance,
                    rtol=1e-9, atol=1e-12)


def test_deterministic():
    cfg = load_config(overrides={"controller.d_min": 0.45,
                                 "controller.d_max": 0.55})
    a = simulate(cfg, load_scenario("straight"))
    b = simulate(cfg, load_scenario("straight"))
    assert np.array_equal(np.asarray(a.d_sub), np.asarray(b.d_sub))
    assert np.array_equal(np.asarray(a.torque), np.asarray(b.torque))


# ---------------------------------------------------------------- CLI

def _cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "carry_follower.sim", *args],
                          cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


def test_cli_writes_summary_json(tmp_path):
    out = tmp_path / "sub" / "summary.json"
    p = _cli("--scenario", "straight", "--dmin", "0.4", "--dmax", "0.6",
             "--summary-json", str(out), "--quiet")
    assert p.returncode == 0, p.stderr
    s = json.loads(out.read_text())
    assert SUMMARY_KEYS <= set(s)
    # The same numbers as the in-process run (timings aside), with the
    # shipped (default) modes and the carry guard, as the CLI runs it.
    ref = run("straight", WIDE, "predictive", guard=True).summary()
    for k in SUMMARY_KEYS - set(TIMING_KEYS):
        assert s[k] == pytest.approx(ref[k], rel=1e-12, abs=1e-15), k
    assert s["violations"] == 0


def test_cli_leader_twist_csv(tmp_path):
    csv = tmp_path / "drive.csv"
    csv.write_text("t,v,omega\n0.0,0.4,0.0\n1.0,0.3,0.5\n")
    out = tmp_path / "s.json"
    p = _cli("--leader-twist", str(csv), "--dmin", "0.4", "--dmax", "0.6",
             "--summary-json", str(out), "--quiet")
    assert p.returncode == 0, p.stderr
    s = json.loads(out.read_text())
    assert s["scenario"] == "drive"
    # The CSV's last row holds for one more second: 2 s = 200 steps.
    assert s["steps"] == round(2.0 / load_config().controller.ts) == 200
    assert s["solver_failures"] == 0
    assert s["violations"] == 0


def test_cli_bad_band_exits_2():
    p = _cli("--scenario", "straight", "--dmin", "0.6", "--dmax", "0.6",
             "--quiet")
    assert p.returncode == 2
    assert "controller.d_min" in p.stderr
    assert "0.6" in p.stderr


def test_cli_bad_csv_exits_2(tmp_path):
    csv = tmp_path / "broken.csv"
    csv.write_text("time,v,omega\n0,1,0\n")
    p = _cli("--leader-twist", str(csv), "--quiet")
    assert p.returncode == 2
    assert "broken.csv" in p.stderr


def test_command_lines_that_run_no_qp_load_no_qp_solver():
    """run_scenario (its realtime mode drives node processes) and
    analyze_bag share this module's options and summaries; importing them
    loads neither the controller nor OSQP and scipy (0.2 s of CPU per
    process), which simulate() imports when it runs."""
    code = ("import sys, carry_follower.tools.run_scenario, "
            "carry_follower.tools.analyze_bag; "
            "bad = [m for m in ('osqp', 'scipy', 'daqp', "
            "'carry_follower.control.controller') if m in sys.modules]; "
            "assert not bad, bad; "
            "from carry_follower.simulation.sim import simulate; "
            "from carry_follower.params import load_config; "
            "from carry_follower.simulation.scenarios import load_scenario; "
            "simulate(load_config(), load_scenario('straight'), duration=0.2); "
            "assert 'carry_follower.control.controller' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
