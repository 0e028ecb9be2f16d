"""carry_follower.analysis.reproduce: the section V table and its verdict."""

import contextlib
import io
import json
import re

import pytest

from carry_follower.analysis import reproduce
from carry_follower.params import default_config_path

CASES = {(s, tuple(b), m) for s in reproduce.SCENARIOS
         for b in reproduce.BANDS for m in reproduce.MODES}


def _main(argv):
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = reproduce.main(argv)
    return rc, buf.getvalue()


@pytest.fixture(scope="module")
def reproduction(tmp_path_factory):
    """``make reproduce``'s run, with its plots: (exit code, stdout, output
    directory, reproduction.json).  Once per module: ``make test`` sends a
    module's tests to one xdist worker (``--dist loadfile``)."""
    out = tmp_path_factory.mktemp("reproduction")
    rc, stdout = _main(["--out", str(out), "--quiet"])
    data = json.loads((out / "reproduction.json").read_text())
    return rc, stdout, out, data


def _row(data, scenario, band, mode):
    (r,) = [r for r in data["rows"] if r["scenario"] == scenario
            and tuple(r["band"]) == band and r["constraint_mode"] == mode]
    return r


@pytest.mark.slow
def test_json_has_the_twelve_runs(reproduction):
    rc, _, _, data = reproduction
    assert len(data["rows"]) == 12
    assert {(r["scenario"], tuple(r["band"]), r["constraint_mode"])
            for r in data["rows"]} == CASES
    for r in data["rows"]:
        for k in ("d_min", "d_max", "violations", "time_outside_band_s",
                  "d_rms_error", "solver_failures"):
            assert k in r, k


@pytest.mark.slow
def test_paper_mode_keeps_every_band(reproduction):
    rc, stdout, _, data = reproduction
    for r in data["rows"]:
        if r["constraint_mode"] != "paper":
            continue
        assert r["violations"] == 0, r
        assert r["solver_failures"] == 0, r
        assert r["band"][0] <= r["d_min"] <= r["d_max"] <= r["band"][1], r
    assert rc == 0
    assert data["passed"] is True and data["failures"] == []
    assert "all four paper-mode runs stay inside their band" in stdout


@pytest.mark.slow
@pytest.mark.parametrize("scenario", reproduce.SCENARIOS)
def test_baseline_leaves_the_narrow_band(reproduction, scenario):
    _, _, _, data = reproduction
    base = _row(data, scenario, (0.45, 0.55), "none")
    paper = _row(data, scenario, (0.45, 0.55), "paper")
    assert base["violations"] > 0
    assert base["time_outside_band_s"] > 0.0
    assert base["d_max"] > 0.55
    assert paper["d_max"] < base["d_max"]


@pytest.mark.slow
def test_paper_figures_beside_the_table(reproduction):
    _, stdout, out, data = reproduction
    wide = _row(data, "straight", (0.4, 0.6), "paper")
    narrow = _row(data, "straight", (0.45, 0.55), "paper")
    assert wide["paper_d_range"] == [0.401, 0.554]
    assert narrow["paper_d_range"] == [0.450, 0.545]
    assert _row(data, "circle", (0.4, 0.6), "paper")["paper_d_range"] is None
    assert _row(data, "straight", (0.4, 0.6), "none")["paper_d_range"] is None
    lines = stdout.splitlines()
    assert re.match(r"scenario\s+band \[m\]\s+mode\s+min D", lines[0])
    body = [ln for ln in lines if re.match(r"(straight|circle)\s", ln)]
    assert len(body) == 12
    assert "[0.401, 0.554]" in body[0]
    md = (out / "reproduction.md").read_text()
    assert md.count("\n| straight |") == 6 and md.count("\n| circle |") == 6


@pytest.mark.slow
def test_plots_and_links(reproduction):
    rc, _, out, _ = reproduction
    assert rc == 0
    pngs = sorted((out / "plots").glob("*.png"))
    # 4 scenario+band cases x (5 figures of the paper run + 1 comparison)
    assert len(pngs) == 24
    for p in pngs:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "reproduction.md").read_text()
    links = re.findall(r"\]\((plots/[^)]+\.png)\)", md)
    assert len(links) == 24
    assert all((out / link).is_file() for link in links)


@pytest.mark.slow
def test_failing_paper_mode_exits_1_and_names_the_runs(tmp_path):
    # Wheels too weak (0.2 N m) to keep up with the leader: the band cannot
    # be kept whatever the constraints say.
    text = default_config_path().read_text()
    weak = re.sub(r"torque_min: -1\.5", "torque_min: -0.2", text)
    weak = re.sub(r"torque_max: 1\.5", "torque_max: 0.2", weak)
    assert weak != text
    params = tmp_path / "weak.yaml"
    params.write_text(weak)
    rc, stdout = _main(["--out", str(tmp_path / "out"), "--no-plots",
                        "--quiet", "--params-file", str(params)])
    assert rc == 1
    assert "NOT REPRODUCED" in stdout
    assert "straight [0.40, 0.60] paper:" in stdout
    data = json.loads((tmp_path / "out" / "reproduction.json").read_text())
    assert data["passed"] is False and len(data["failures"]) >= 1
    # --no-plots: the table and its files, no plots.
    assert not (tmp_path / "out" / "plots").exists()


def test_check_names_only_failing_paper_runs():
    rows = [
        {"scenario": "straight", "band": [0.45, 0.55],
         "constraint_mode": "paper", "violations": 0, "solver_failures": 2},
        {"scenario": "circle", "band": [0.45, 0.55],
         "constraint_mode": "paper", "violations": 0, "solver_failures": 0},
        {"scenario": "circle", "band": [0.45, 0.55],
         "constraint_mode": "none", "violations": 50, "solver_failures": 0},
    ]
    assert reproduce.check(rows) == [
        "straight [0.45, 0.55] paper: 0 samples outside the band, "
        "2 QP failures"]


def test_bad_params_file_is_a_usage_error(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("/**:\n  ros__parameters:\n    controller:\n"
                   "      d_min: 0.7\n")
    assert reproduce.main(["--out", str(tmp_path / "o"), "--params-file",
                           str(bad), "--quiet"]) == 2
    assert "controller.d" in capsys.readouterr().err


@pytest.mark.slow
def test_default_mode_beats_the_paper_on_its_own_scenarios(reproduction):
    """The shipped mode holds every band and its RMS(D - D^d) after 2 s is
    no larger than paper mode's on each of the paper's four scenarios."""
    _, _, _, data = reproduction
    for s in ("straight", "circle"):
        for b in ((0.4, 0.6), (0.45, 0.55)):
            new = _row(data, s, b, "predictive")
            old = _row(data, s, b, "paper")
            assert new["violations"] == 0 and new["solver_failures"] == 0
            assert new["d_rms_error"] <= old["d_rms_error"]
