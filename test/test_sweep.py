"""The sweep tool: grid x drives, parallel runs equal to serial ones."""

from __future__ import annotations

import csv
import math

import pytest

from carry_follower.analysis import sweep
from carry_follower.params import load_config, overlay
from carry_follower.simulation.scenarios import HARD_SET, PAPER_SCENARIOS
from carry_follower.simulation.sim import simulate
from carry_follower.simulation.scenarios import load_scenario, random_drive


def _grid(tmp_path, text):
    p = tmp_path / "grid.yaml"
    p.write_text(text)
    return p


def _short_drive(tmp_path):
    f = tmp_path / "short.csv"
    f.write_text("t,v,omega\n0,0.4,0\n1,0.3,0.5\n2,0,0\n")
    return f


def _read_csv(path):
    with path.open() as f:
        return list(csv.DictReader(f))


#: Parallel against serial runs, on the 20 Hz follower: a fifth of the
#: default's steps through the same code.
HZ20_FILE = "config/20hz.yaml"


def test_grid_points_are_the_cartesian_product(tmp_path):
    grid, extra = sweep.read_grid(_grid(
        tmp_path, "controller.horizon: [5, 10, 20]\n"
                  "controller.d_min: [0.40, 0.45]\n"))
    pts = sweep.grid_points(grid)
    assert len(pts) == 6 and extra == {}
    assert pts[0] == {"controller.horizon": 5, "controller.d_min": 0.40}
    assert pts[-1] == {"controller.horizon": 20, "controller.d_min": 0.45}
    grid, extra = sweep.read_grid(_grid(
        tmp_path, "grid: {controller.q_v: [1.0]}\ndrives: [circle]\n"
                  "seeds: [3]\n"))
    assert grid == {"controller.q_v": [1.0]}
    assert extra == {"drives": ["circle"], "seeds": [3]}


def test_drives_expand_named_sets_csvs_and_seeds(tmp_path):
    f = tmp_path / "mine.csv"
    f.write_text("t,v,omega\n0,0.2,0\n2,0,0\n")
    drives = sweep.expand_drives(["paper", "hard", "circle"], [str(f)],
                                 [4, 4])
    labels = [d.label for d in drives]
    assert labels == [*PAPER_SCENARIOS, *HARD_SET, "mine", "random_4"]
    assert drives[-1].load().profile.end == random_drive(4).profile.end
    with pytest.raises(ValueError, match="nope"):
        sweep.expand_drives(["nope"])
    with pytest.raises(ValueError, match="no drives"):
        sweep.expand_drives()


def test_one_run_is_the_core_simulator():
    base = load_config(overrides=overlay("20hz"))
    job = sweep.make_jobs([{"controller.d_min": 0.45}],
                          sweep.expand_drives(["straight"]))[0]
    row = sweep.run_job(job, base)
    ref = simulate(base.with_overrides({"controller.d_min": 0.45}),
                   load_scenario("straight")).summary()
    for k in sweep.RESULT_KEYS:
        if k not in ("step_time_median_us", "step_time_p99_us"):
            assert row[k] == ref[k], k
    assert row["controller.d_min"] == 0.45 and row["drive"] == "straight"


def test_two_workers_give_the_numbers_of_one(tmp_path):
    base = load_config(overrides=overlay("20hz"))
    points = sweep.grid_points({"controller.d_min": [0.40, 0.45]})
    jobs = sweep.make_jobs(points, sweep.expand_drives(
        (), [str(_short_drive(tmp_path))], [1]))
    one = sweep.run_sweep(base, jobs, 1)
    two = sweep.run_sweep(base, jobs, 2)
    assert len(one) == len(two) == 4
    assert [r["job"] for r in two] == list(range(4))
    assert sweep.numbers(one) == sweep.numbers(two)
    # the band does change the numbers (so the comparison can fail):
    # random drive 1 at d_min 0.40 (job 1) against 0.45 (job 3)
    assert one[1]["drive"] == one[3]["drive"] == "random_1"
    assert one[1]["d_min"] != one[3]["d_min"]


def test_point_summary_aggregates_over_drives():
    rows = [
        {"point": 0, "a": 1, "violations": 0, "d_min": 0.45, "d_max": 0.55,
         "d_rms_error": 0.03, "step_time_p99_us": 100.0},
        {"point": 0, "a": 1, "violations": 7, "d_min": 0.38, "d_max": 0.52,
         "d_rms_error": 0.04, "step_time_p99_us": 300.0},
        {"point": 1, "a": 2, "violations": 0, "d_min": 0.47, "d_max": 0.51,
         "d_rms_error": math.nan, "step_time_p99_us": 90.0},
    ]
    s = sweep.summarize_points(rows, ["a"])
    assert s[0]["violations"] == 7 and s[0]["drives_violated"] == 1
    assert (s[0]["d_min"], s[0]["d_max"]) == (0.38, 0.55)
    assert s[0]["d_rms_error"] == pytest.approx(math.sqrt((0.03**2 + 0.04**2) / 2))
    assert s[0]["step_time_p99_us"] == 300.0
    assert math.isnan(s[1]["d_rms_error"]) and s[1]["drives"] == 1


def test_cli_writes_table_summary_and_plot(tmp_path, capsys):
    grid = _grid(tmp_path, "controller.d_min: [0.40, 0.45]\n")
    out = tmp_path / "out"
    code = sweep.main(["--grid", str(grid), "--drive", "stop",
                       "--csv", str(_short_drive(tmp_path)), "--workers", "2",
                       "--params-file", HZ20_FILE,
                       "--out", str(out), "--quiet", "--speedup"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "speed-up" in printed and "numbers identical: yes" in printed
    assert "violations" in printed
    rows = _read_csv(out / "sweep.csv")
    assert [(r["controller.d_min"], r["drive"]) for r in rows] == [
        ("0.4", "stop"), ("0.4", "short"),
        ("0.45", "stop"), ("0.45", "short")]
    assert (out / "sweep.png").stat().st_size > 10_000
    assert len(_read_csv(out / "sweep_points.csv")) == 2


@pytest.mark.parametrize("text, args, needle", [
    ("controller.d_min: [0.7]\n", ["--drive", "straight"],
     "controller.d_min"),
    ("controller.nope: [1]\n", ["--drive", "straight"], "controller.nope"),
    ("controller.d_min: 0.4\n", ["--drive", "straight"], "list"),
    ("controller.d_min: [0.4]\n", ["--drive", "nowhere"], "nowhere"),
    ("controller.d_min: [0.4]\n", [], "no drives"),
])
def test_bad_input_exits_2_naming_it(tmp_path, capsys, text, args, needle):
    code = sweep.main(["--grid", str(_grid(tmp_path, text)), "--out",
                       str(tmp_path / "o"), "--quiet", *args])
    assert code == 2
    assert needle in capsys.readouterr().err
