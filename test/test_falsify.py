"""The falsifier: its search space, reproducibility, a planted weakness,
and drives that replay to the margin it reports."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from carry_follower.analysis import falsify
from carry_follower.simulation import sim
from carry_follower.analysis.backends import LocalBackend
from carry_follower.params import load_config, overlay
from carry_follower.simulation.scenarios import csv_scenario

TIGHT = {"controller.d_min": 0.45, "controller.d_max": 0.55}
#: The search's own machinery (seeds, workers, sampling) on the 20 Hz
#: follower: a fifth of the default's steps, the same code.
TIGHT_20HZ = {**overlay("20hz"), **TIGHT}
#: Short drives keep the tests fast: 3 commands of 0.2-2 s, then the stop.
SHORT = falsify.Envelope(segments=3)


def test_the_drive_of_a_search_vector_stays_in_the_envelope():
    cfg = load_config(overrides={"leader.v_max": 0.3})
    env = falsify.Envelope(segments=5)
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = rng.uniform(-2.0, 2.0, env.dim)
        p = env.profile(x, cfg)
        lengths = np.diff(p.t)
        steps = lengths / cfg.controller.ts
        assert np.allclose(steps, np.round(steps), atol=1e-9)
        assert np.all(lengths >= 0.2 - 1e-9) and np.all(lengths <= 2.0 + 1e-9)
        assert np.all(np.abs(p.v) <= 0.3 + 1e-12)        # the leader's limit
        assert np.all(np.abs(p.omega) <= math.pi / 4 + 1e-12)
        assert p.v[-1] == 0.0 and p.omega[-1] == 0.0
        assert p.end == pytest.approx(p.t[-1] + falsify.FINAL_STOP_S)
    # The box's corners are the envelope's corners.
    p = env.profile(np.ones(env.dim), cfg)
    assert np.all(p.v[:-1] == 0.3)
    assert np.all(p.omega[:-1] == pytest.approx(math.pi / 4))
    assert np.allclose(np.diff(p.t), 2.0)
    with pytest.raises(ValueError, match="v_max"):
        falsify.Envelope(v_max=-0.1)
    with pytest.raises(ValueError, match="segment_max_s"):
        falsify.Envelope(segment_min_s=1.0, segment_max_s=0.5)


def _margins(search):
    return [e.margin_m for e in search.evals]


@pytest.mark.slow
def test_a_seed_gives_the_same_search_on_any_number_of_workers():
    cfg = load_config(overrides=TIGHT_20HZ)
    a = falsify.falsify(cfg, SHORT, 14, seed=3, popsize=5)
    with LocalBackend(2) as backend:
        b = falsify.falsify(cfg, SHORT, 14, seed=3, popsize=5,
                            backend=backend)
    assert len(a.evals) == 14
    assert _margins(a) == _margins(b)
    assert [e.x.tolist() for e in a.evals] == [e.x.tolist() for e in b.evals]
    c = falsify.falsify(cfg, SHORT, 5, seed=4, popsize=5)
    assert _margins(c) != _margins(a)[:5]
    # best-so-far is the running minimum
    assert a.best_so_far == list(np.minimum.accumulate(_margins(a)))


@pytest.mark.slow
def test_it_finds_a_planted_weakness_quickly():
    """Paper mode on the tight band leaves it by centimetres on drives at
    the paper's speeds: a small budget finds it."""
    cfg = load_config("config/paper_mode.yaml", TIGHT)
    s = falsify.falsify(cfg, SHORT, 12, seed=0, popsize=6)
    assert s.best_so_far[-1] < -0.01
    # ... and the shipped default keeps the wide band on the same drives.
    wide = load_config()
    for e in s.evals[:6]:
        m = falsify.evaluate_job((wide, SHORT, e.x))["margin_m"]
        assert m > 0.0


def test_random_sampling_is_uniform_in_the_box():
    cfg = load_config(overrides=TIGHT_20HZ)
    s = falsify.falsify(cfg, SHORT, 10, seed=1, method="random")
    xs = np.array([e.x for e in s.evals])
    assert xs.shape == (10, SHORT.dim)
    assert np.all(np.abs(xs) <= 1.0)
    again = falsify.falsify(cfg, SHORT, 10, seed=1, method="random")
    assert _margins(again) == _margins(s)




@pytest.mark.slow
def test_written_drives_replay_to_the_same_margin(tmp_path):
    out = tmp_path / "f"
    summary = tmp_path / "s.json"
    rc = falsify.main([
        "--params-file", "config/paper_mode.yaml", "--dmin", "0.45",
        "--dmax", "0.55", "--budget", "10", "--segments", "3",
        "--popsize", "5", "--write", "2", "--seed", "2", "--jobs", "2",
        "--out", str(out), "--summary-json", str(summary), "--quiet"])
    assert rc == 0
    s = json.loads(summary.read_text())
    assert s["budget"] == 10 and s["evaluations"] == 10
    assert len(s["best_so_far_m"]) == 10
    assert s["worst_margin_m"] == min(w["margin_m"] for w in s["worst"])
    assert s["worst_margin_m"] < 0.0 and s["violating_drives"] >= 1
    assert len(s["worst"]) == 2
    margins = [w["margin_m"] for w in s["worst"]]
    assert margins == sorted(margins)
    for w in s["worst"]:
        js = tmp_path / "replay.json"
        assert sim.main(["--leader-twist", w["csv"], "--dmin", "0.45",
                         "--dmax", "0.55", "--params-file",
                         "config/paper_mode.yaml", "--no-guard",
                         "--summary-json",
                         str(js), "--quiet"]) == 0
        r = json.loads(js.read_text())
        assert falsify.band_margin(r["d_min"], r["d_max"], 0.45,
                                   0.55) == w["margin_m"]
        assert w["replay_margin_m"] == w["margin_m"]
        # the clairvoyant bound beside each drive that left the band
        if w["margin_m"] < 0:
            assert w["clairvoyant_margin_m"] >= w["margin_m"]
            assert w["clairvoyant_status"] == "Solve_Succeeded"
        assert csv_scenario(w["csv"]).profile.end <= 3 * 2.0 + 1.0 + 1e-9


@pytest.mark.parametrize("args, msg", [
    (["--budget", "0"], "budget"),
    (["--v-max", "-1"], "v_max"),
    (["--set", "controller.nope=1"], "nope"),
    (["--set", "controller.d_min"], "KEY=VALUE"),
])
def test_bad_arguments_exit_2(args, msg, capsys, tmp_path):
    assert falsify.main(args + ["--out", str(tmp_path)]) == 2
    assert msg in capsys.readouterr().err
