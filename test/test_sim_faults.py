"""The core simulator under faults, its ``--faults`` option and the
robustness tool."""

import json

import numpy as np
import pytest

from carry_follower.simulation import sim
from carry_follower.simulation.faults import FaultSpec, spec_from_mapping
from carry_follower.params import load_config
from carry_follower.simulation.scenarios import load_scenario
from carry_follower.tools import robustness

ALL = {"seed": 2,
       "leader_odom": {"rate": 20.0, "rate_offset": 0.025, "drop": 0.1,
                       "delay": 0.05, "pose_noise": 0.005, "yaw_noise": 0.01,
                       "reorder": 0.05, "duplicate": 0.05},
       "follower_odom": {"drop": 0.1, "delay": 0.05, "delay_jitter": 0.02,
                         "pose_noise": 0.005, "v_noise": 0.01},
       "wheel_torques": {"drop": 0.1, "delay": 0.05}}


def test_empty_fault_spec_is_bit_identical_to_the_plain_run():
    cfg = load_config(overrides={"controller.d_min": 0.45,
                                 "controller.d_max": 0.55})
    scenario = load_scenario("circle")
    a = sim.simulate(cfg, scenario, 4.0)
    b = sim.simulate(cfg, scenario, 4.0, faults=FaultSpec())
    assert np.array_equal(a.d_sub, b.d_sub)
    assert np.array_equal(np.array(a.torque), np.array(b.torque))
    assert b.band_margin == [0.0] * len(b.t)


def test_fault_run_deterministic_and_faults_visible():
    cfg = load_config(overrides={"inputs.pose_noise": 0.005})
    scenario = load_scenario("straight")
    spec = spec_from_mapping(ALL)
    a = sim.simulate(cfg, scenario, 5.0, faults=spec)
    b = sim.simulate(cfg, scenario, 5.0, faults=spec)
    assert np.array_equal(a.d_sub, b.d_sub)
    assert np.array_equal(np.array(a.torque), np.array(b.torque))
    c = sim.simulate(cfg, scenario, 5.0, faults=spec.replace(seed=3))
    assert not np.array_equal(a.d_sub, c.d_sub)
    counts = a.fault_counts
    assert counts["leader_odom"]["thinned"] > 0.85 * counts[
        "leader_odom"]["sent"]
    assert counts["wheel_torques"]["dropped"] > 0
    # Discards seen by the conditioner: the duplicates and reorders that
    # survived the other faults.
    assert a.discarded_states[-1] > 0
    assert max(a.band_margin) > 0.0
    # The first step has no state yet (50 ms delay): zero torque.
    assert a.source[0] == "stale_zero" and not np.any(a.torque[0])
    plain = sim.simulate(cfg, scenario, 5.0)
    assert not np.array_equal(plain.d_sub, a.d_sub)


def test_cli_faults_option(tmp_path, capsys):
    f = tmp_path / "f.yaml"
    f.write_text("seed: 1\nleader_odom: {drop: 0.1, delay: 0.05, "
                 "pose_noise: 0.005}\n")
    out = tmp_path / "s.json"
    assert sim.main(["--scenario", "straight", "--duration", "3",
                     "--faults", str(f), "--quiet",
                     "--summary-json", str(out)]) == 0
    text = capsys.readouterr().out
    # 3 s: 300 control steps, the leader's odometry at every sub-step
    cfg = load_config()
    steps = round(3.0 / cfg.controller.ts)
    assert f"faults leader_odom: sent {steps * cfg.sim.substeps + 1}" in text
    s = json.loads(out.read_text())
    assert s["band_margin_max"] > 0.0 and s["steps"] == steps


def test_cli_bad_fault_file_exit_2(tmp_path, capsys):
    f = tmp_path / "bad.yaml"
    f.write_text("leader_odom: {delay: -1}\n")
    assert sim.main(["--faults", str(f), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "leader_odom.delay = -1: must be >= 0" in err


def test_cli_declares_the_noise_unless_told_not_to(tmp_path):
    f = tmp_path / "f.yaml"
    f.write_text("follower_odom: {pose_noise: 0.004}\n")
    ap = sim.build_arg_parser()
    cfg = sim.config_from_args(ap.parse_args(["--faults", str(f)]))
    assert cfg.inputs.pose_noise == 0.004
    cfg = sim.config_from_args(ap.parse_args(["--faults", str(f),
                                              "--undeclared-noise"]))
    assert cfg.inputs.pose_noise == 0.0


def test_robustness_cases_are_each_fault_alone_and_all_together():
    c = robustness.cases()
    assert {"drop", "delay", "noise", "rate", "mass+", "mass-", "friction+",
            "friction-", "inertia+", "inertia-", "all+", "all-"} <= set(c)
    faults, plant = c["all-"]
    assert faults["leader_odom"]["rate"] == 20.0
    assert faults["leader_odom"]["drop"] == 0.1
    assert faults["follower_odom"]["delay"] == 0.05
    assert plant == {"mass": 0.7, "viscous_friction": 0.7,
                     "yaw_inertia": 0.7}


def test_robustness_tool_runs_and_reports(tmp_path, capsys):
    out = tmp_path / "r.json"
    assert robustness.main(["--scenarios", "straight", "--cases", "nominal",
                            "mass+", "--band", "0.45", "0.55", "--jobs", "1",
                            "--json", str(out)]) == 0
    text = capsys.readouterr().out
    rows = json.loads(out.read_text())
    assert [r["case"] for r in rows] == ["nominal", "mass+"]
    nominal = sim.simulate(load_config(overrides={
        "controller.d_min": 0.45, "controller.d_max": 0.55}),
        load_scenario("straight")).summary()
    assert rows[0]["d_max"] == nominal["d_max"]
    assert rows[1]["d_max"] != nominal["d_max"]
    assert "nominal    [0.45,0.55]   1/1" in text


def test_robustness_unknown_case_exit_2(capsys):
    assert robustness.main(["--cases", "meteor"]) == 2
    assert "meteor" in capsys.readouterr().err


@pytest.mark.parametrize("stream", ["leader_odom", "follower_odom"])
def test_duplicates_alone_change_nothing(stream):
    """Duplicates are discarded: the run equals the plain one."""
    cfg = load_config()
    scenario = load_scenario("straight")
    spec = spec_from_mapping({stream: {"duplicate": 0.3}})
    a = sim.simulate(cfg, scenario, 3.0, faults=spec)
    b = sim.simulate(cfg, scenario, 3.0)
    assert a.discarded_states[-1] > 100
    assert np.array_equal(a.d_sub, b.d_sub)
