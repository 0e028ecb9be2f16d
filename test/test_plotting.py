"""carry_follower.analysis.plotting: files written, valid PNGs, missing keys skipped."""

import subprocess
import sys

import matplotlib.image as mpimg
import numpy as np
import pytest

from carry_follower.params import load_config, paper_faithful_overrides
from carry_follower.analysis import plotting
from carry_follower.analysis.plotting import FIGURES, plot_comparison, plot_trace
from carry_follower.simulation.scenarios import load_scenario
from carry_follower.simulation.sim import simulate

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
SUB_KEYS = ("t_sub", "leader_xy_sub", "follower_xy_sub", "d_sub")


def assert_png(path, min_w_in=10 / 3, min_h_in=2.5):
    """A PNG of at least ``min_w_in`` x ``min_h_in`` inches at the figures'
    DPI (400 x 300 px at the default 120; the suite draws at 40, conftest)
    that is not blank."""
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, f"{path} is not a PNG"
    img = mpimg.imread(path)
    h, w = img.shape[:2]
    dpi = plotting.DPI
    assert w >= min_w_in * dpi and h >= min_h_in * dpi, (
        f"{path}: only {w}x{h} px at {dpi} dpi")
    assert np.ptp(img[..., :3]) > 0.1, f"{path} is blank"


def _run(mode, duration):
    cfg = load_config(overrides={**paper_faithful_overrides(),
                                 "controller.d_min": 0.45,
                                 "controller.d_max": 0.55,
                                 "controller.constraint_mode": mode})
    trace = simulate(cfg, load_scenario("straight"), duration=duration)
    return trace.arrays(), trace.summary()


@pytest.fixture(scope="module")
def baseline_run():
    # The baseline leaves the [0.45, 0.55] band after the first corner
    # (about 6.8 s): the plots then have violations to highlight.
    arrays, summary = _run("none", 8.0)
    assert summary["violations"] > 0
    return arrays, summary


@pytest.fixture(scope="module")
def paper_run():
    return _run("paper", 8.0)


@pytest.fixture(scope="module")
def baseline_plots(baseline_run, tmp_path_factory):
    """The baseline run's figures, into a directory plot_trace creates:
    (that directory, the paths it returned)."""
    arrays, summary = baseline_run
    out = tmp_path_factory.mktemp("plots") / "new" / "dir"
    return out, plot_trace(arrays, summary, out, prefix="straight_")


def test_plot_trace_writes_every_figure(baseline_plots):
    out, paths = baseline_plots
    assert paths == [out / f"straight_{n}.png" for n in FIGURES]
    for p in paths:
        assert_png(p)


def test_plot_trace_with_torque_limits_and_paper_mode(tmp_path, paper_run):
    arrays, summary = paper_run
    summary = dict(summary, torque_limits=[-1.5, 1.5])
    paths = plot_trace(arrays, summary, tmp_path)
    assert [p.name for p in paths] == [f"{n}.png" for n in FIGURES]
    for p in paths:
        assert_png(p)


@pytest.mark.parametrize("drop, expected", [
    (("step_time_s",), FIGURES),
    (("step_time_s", "solve_time_s", "iterations"),
     ("path", "distance", "velocity", "torque")),
    (("torque",), ("path", "distance", "velocity", "solver")),
    (("follower_twist",), ("path", "distance", "torque", "solver")),
    (("v_ref", "omega_ref", "v_min", "v_max", "omega_min", "omega_max",
      "leader_twist", "success", "source"), FIGURES),
    # No sub-step arrays: path from the poses, D from 'distance'.
    (SUB_KEYS, FIGURES),
    (SUB_KEYS + ("leader_pose",), ("distance", "velocity", "torque",
                                   "solver")),
    (SUB_KEYS + ("distance",), ("path", "velocity", "torque", "solver")),
])
def test_plot_trace_skips_figures_whose_keys_are_missing(
        tmp_path, baseline_run, drop, expected):
    arrays, summary = baseline_run
    arrays = {k: v for k, v in arrays.items() if k not in drop}
    paths = plot_trace(arrays, summary, tmp_path, prefix="p_")
    assert [p.name for p in paths] == [f"p_{n}.png" for n in expected]
    for p in paths:
        assert_png(p)


def test_bag_like_dict(tmp_path, baseline_run):
    """What a bag gives: poses, twists and torques at control rate only,
    plain lists, no solver data, a summary without mode or scenario."""
    arrays, summary = baseline_run
    bag = {k: arrays[k].tolist() for k in
           ("t", "leader_pose", "leader_twist", "follower_pose",
            "follower_twist", "torque", "distance")}
    summ = {"band": summary["band"], "d_des": summary["d_des"]}
    paths = plot_trace(bag, summ, tmp_path)
    assert [p.stem for p in paths] == ["path", "distance", "velocity",
                                       "torque"]
    for p in paths:
        assert_png(p)


def test_summary_without_band(tmp_path, baseline_run):
    arrays, _ = baseline_run
    paths = plot_trace(arrays, {}, tmp_path)
    assert [p.stem for p in paths] == list(FIGURES)


def test_nothing_to_plot(tmp_path):
    assert plot_trace({}, {}, tmp_path) == []
    empty = {"t": np.zeros(0), "distance": np.zeros(0),
             "leader_pose": np.zeros((0, 3))}
    assert plot_trace(empty, {"band": [0.4, 0.6]}, tmp_path) == []
    assert list(tmp_path.iterdir()) == []


def test_mismatched_lengths_skip_rather_than_crash(tmp_path, baseline_run):
    arrays, summary = baseline_run
    arrays = dict(arrays, torque=arrays["torque"][:-3],
                  d_sub=arrays["d_sub"][:-1])
    names = [p.stem for p in plot_trace(arrays, summary, tmp_path)]
    assert "torque" not in names
    assert "distance" in names  # falls back to the control-rate distance


def test_plot_comparison(tmp_path, baseline_run, paper_run):
    runs = [("paper", *paper_run), ("baseline", *baseline_run)]
    p = plot_comparison(runs, tmp_path, "cmp")
    assert p == tmp_path / "cmp.png"
    assert_png(p)


def test_plot_comparison_different_bands_and_unusable_runs(
        tmp_path, baseline_run):
    arrays, summary = baseline_run
    wide = dict(summary, band=[0.4, 0.6])
    runs = [("tight", arrays, summary), ("wide", arrays, wide),
            ("no distance", {"t": arrays["t"]}, summary)]
    p = plot_comparison(runs, tmp_path, "bands", title="two bands")
    assert_png(p)
    assert plot_comparison([("x", {}, {})], tmp_path, "none") is None
    assert not (tmp_path / "none.png").exists()


def test_import_pulls_in_neither_ros_nor_pyplot():
    code = ("import sys, carry_follower.analysis.plotting; "
            "bad = [m for m in sys.modules if m.split('.')[0] in "
            "('rclpy', 'std_msgs', 'geometry_msgs') "
            "or m == 'matplotlib.pyplot']; "
            "assert not bad, bad; "
            "import matplotlib; assert matplotlib.get_backend().lower() == "
            "'agg', matplotlib.get_backend()")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_dpi_comes_from_the_environment():
    env = {"CARRY_FOLLOWER_PLOT_DPI": " 75 "}
    assert plotting.dpi_from_env({}) == plotting.DEFAULT_DPI == 120
    assert plotting.dpi_from_env({"CARRY_FOLLOWER_PLOT_DPI": ""}) == 120
    assert plotting.dpi_from_env(env) == 75
    for bad in ("abc", "1.5", "19", "601", "-40"):
        with pytest.raises(ValueError, match="CARRY_FOLLOWER_PLOT_DPI"):
            plotting.dpi_from_env({"CARRY_FOLLOWER_PLOT_DPI": bad})
    # This suite's figures are drawn at its DPI (conftest), here 40.
    import os
    assert plotting.DPI == int(os.environ["CARRY_FOLLOWER_PLOT_DPI"])
    # In another process: the variable is read at import; a bad one is
    # named by check_dpi_env and by the plotting functions, not at import.
    code = ("import carry_follower.analysis.plotting as p; print(p.DPI); "
            "p.check_dpi_env()")
    run = lambda v: subprocess.run(  # noqa: E731
        [sys.executable, "-c", code], capture_output=True, text=True,
        env={**os.environ, "CARRY_FOLLOWER_PLOT_DPI": v})
    good = run("200")
    assert good.returncode == 0 and good.stdout.strip() == "200"
    bad = run("many")
    assert bad.returncode != 0 and bad.stdout.strip() == "120"
    assert "CARRY_FOLLOWER_PLOT_DPI='many'" in bad.stderr


def test_a_bad_dpi_stops_the_tools_before_they_run(tmp_path, baseline_run,
                                                   monkeypatch, capsys):
    """Every command line that plots refuses a bad CARRY_FOLLOWER_PLOT_DPI
    with its other arguments (exit 2), before a drive or a bag is read;
    the plotting functions refuse it too."""
    from carry_follower.analysis import reproduce
    from carry_follower.simulation import sim
    from carry_follower.tools import analyze_bag, doc_figures, run_scenario
    with pytest.raises(ValueError) as refused:
        plotting.dpi_from_env({"CARRY_FOLLOWER_PLOT_DPI": "many"})
    monkeypatch.setattr(plotting, "_DPI_ERROR", refused.value)
    out = tmp_path / "plots"
    calls = {
        "sim": lambda: sim.main(["--scenario", "straight", "--plots",
                                 str(out)]),
        "run_scenario": lambda: run_scenario.main([
            "--mode", "lockstep", "--scenario", "straight", "--plots",
            str(out)]),
        "analyze_bag": lambda: analyze_bag.main([
            str(tmp_path / "no.mcap"), "--plots", str(out)]),
        "reproduce": lambda: reproduce.main(["--out", str(tmp_path / "r"),
                                             "--quiet"]),
    }
    for name, call in calls.items():
        assert call() == 2, name
        err = capsys.readouterr().err
        assert "error: CARRY_FOLLOWER_PLOT_DPI='many'" in err, (name, err)
    with pytest.raises(SystemExit) as exc:   # argparse's usage error
        doc_figures.main(["--drives", "spin", "--out", str(out)])
    assert exc.value.code == 2
    assert "CARRY_FOLLOWER_PLOT_DPI='many'" in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "r").exists()
    arrays, summary = baseline_run
    with pytest.raises(ValueError, match="CARRY_FOLLOWER_PLOT_DPI"):
        plot_trace(arrays, summary, out)
    with pytest.raises(ValueError, match="CARRY_FOLLOWER_PLOT_DPI"):
        plot_comparison([("a", arrays, summary)], out, "c")
    assert not out.exists()


def test_figures_have_their_size_at_the_default_dpi(tmp_path, baseline_run,
                                                    monkeypatch):
    """At the default 120 dpi, the distance figure (9 x 4.8 in) is 1080 x
    576 px; at this suite's DPI, its size in inches is the same."""
    arrays, summary = baseline_run
    keep = {k: arrays[k] for k in ("t", "distance")}
    sizes = {}
    for dpi in (plotting.DPI, plotting.DEFAULT_DPI):
        monkeypatch.setattr(plotting, "DPI", dpi)
        (p,) = plot_trace(keep, summary, tmp_path / str(dpi))
        assert p.stem == "distance"
        assert_png(p)
        sizes[dpi] = mpimg.imread(p).shape[:2]
    assert sizes[120] == (576, 1080)
    assert all(s == (round(4.8 * d), round(9.0 * d)) for d, s in sizes.items())


def test_one_sample_and_nan_values(tmp_path, baseline_run):
    """A bag cut to one message, and one with gaps (NaN): no warning (the
    suite turns warnings into errors), no crash."""
    arrays, summary = baseline_run
    one = {k: v[:1] for k, v in arrays.items()}
    assert [p.stem for p in plot_trace(one, summary, tmp_path / "one")] \
        == list(FIGURES)
    gaps = {k: (v.astype(float) if v.dtype.kind == "f" else v)
            for k, v in arrays.items()}
    for k in ("d_sub", "distance", "v_min", "omega_max", "solve_time_s"):
        gaps[k] = gaps[k].copy()
        gaps[k][5:40] = np.nan
    gaps["leader_xy_sub"] = gaps["leader_xy_sub"].copy()
    gaps["leader_xy_sub"][:50] = np.nan  # the first band mark has no centre
    paths = plot_trace(gaps, summary, tmp_path / "gaps")
    assert [p.stem for p in paths] == list(FIGURES)
    for p in paths:
        assert_png(p)
    all_nan = dict(gaps, d_sub=np.full_like(gaps["d_sub"], np.nan))
    assert "distance" in [p.stem for p in
                          plot_trace(all_nan, summary, tmp_path / "nan")]


def test_one_render_gives_the_pixels_of_savefig(tmp_path, baseline_run,
                                                baseline_plots, monkeypatch):
    """The figures are rendered once and their pixels written
    (plotting._save); matplotlib's savefig, which lays a figure out in a
    first draw and renders it in a second, gives the same pixels."""
    from carry_follower.analysis import plotting
    arrays, summary = baseline_run
    _, ours = baseline_plots
    monkeypatch.setattr(plotting, "_save", lambda fig, path: (
        fig.savefig(path, dpi=plotting.DPI), path)[1])
    theirs = plot_trace(arrays, summary, tmp_path / "savefig",
                        prefix="straight_")
    assert [p.name for p in ours] == [p.name for p in theirs] \
        == [f"straight_{n}.png" for n in FIGURES]
    for a, b in zip(ours, theirs):
        ia, ib = mpimg.imread(a), mpimg.imread(b)
        assert ia.shape == ib.shape and np.array_equal(ia, ib), a.name


def _with_latency(arrays, ages_s):
    """``arrays`` with a realtime run's latency records: the first 5
    steps waiting for the leader, then engaged; ``ages_s`` per step."""
    n = len(arrays["t"])
    out = dict(arrays)
    out["readiness"] = np.where(np.arange(n) < 5, 1.0, 2.0)
    out["state_age_leader_s"] = np.asarray(ages_s, float)
    out["state_age_follower_s"] = 0.5 * np.asarray(ages_s, float)
    out["cycle_latency_s"] = 0.4 * np.asarray(ages_s, float)
    out["late_cycles"] = np.cumsum(np.arange(n) % 50 == 49).astype(float)
    return out


def test_latency_figure_of_a_realtime_run_only(tmp_path, baseline_run):
    """The latency budget is drawn when time passed during the steps (a
    realtime run), and left out where it did not (lockstep: all ages 0)
    or the records are not there (the core simulator's trace)."""
    from carry_follower.analysis.plotting import LATENCY_FIGURE
    arrays, summary = baseline_run
    n = len(arrays["t"])
    rng = np.random.default_rng(1)
    ages = 0.002 + 0.001 * rng.random(n)
    paths = plot_trace(_with_latency(arrays, ages), summary, tmp_path,
                       prefix="rt_")
    assert [p.name for p in paths] == [
        f"rt_{f}.png" for f in FIGURES + (LATENCY_FIGURE,)]
    assert_png(paths[-1])
    lock = plot_trace(_with_latency(arrays, np.zeros(n)), summary,
                      tmp_path / "lockstep")
    assert [p.stem for p in lock] == list(FIGURES)
    # never engaged: nothing to draw either
    never = _with_latency(arrays, ages)
    never["readiness"] = np.ones(n)
    assert [p.stem for p in plot_trace(never, summary, tmp_path / "n")] \
        == list(FIGURES)
