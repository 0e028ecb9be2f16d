"""Parameter objects: paper defaults, the config file, validation messages."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import yaml

from carry_follower.params import (
    Config,
    ControllerParams,
    ParameterError,
    RobotParams,
    default_config_path,
    load_config,
    paper_faithful_overrides,
    read_params_file,
)

CONFIG_FILE = Path(__file__).resolve().parent.parent / "config" / \
    "carry_follower.yaml"


# --------------------------------------------------------------- defaults

def test_robot_defaults_are_table_one():
    r = RobotParams()
    # Paper section V: I_w = 0.005, I_v = 0.05, l = 0.1, c = 0.05, r = 0.05.
    assert r.wheel_inertia == 0.005
    assert r.yaw_inertia == 0.05
    assert r.half_track == 0.1
    assert r.viscous_friction == 0.05
    assert r.wheel_radius == 0.05


def test_controller_defaults_are_the_papers_gains_and_the_improved_modes():
    c = ControllerParams()
    assert (c.constraint_mode, c.reference_mode, c.disturbance_observer,
            c.solver) == ("predictive", "feedforward", True, "daqp")
    # K_phi = -0.3, K_rho = 1.5, K_alpha = 1.5.
    assert c.k_rho == 1.5
    assert c.k_alpha == 1.5
    assert c.k_phi == -0.3
    # Q = diag(100, 10) in the paper's mode, R = diag(0.1, 0.1); the
    # 100 Hz default weighs the omega error 10 x T_s / 50 ms
    assert (c.q_v, c.q_omega) == (100.0, 10.0 * c.ts / 0.05)
    assert paper_faithful_overrides()["controller.q_omega"] == 10.0
    assert (c.r_right, c.r_left) == (0.1, 0.1)
    # D^d = 0.5; first band of section V-A: [0.4, 0.6].
    assert c.d_des == 0.5
    assert (c.d_min, c.d_max) == (0.4, 0.6)


def test_paper_mode_file_equals_the_paper_faithful_overrides():
    from carry_follower.params import (paper_faithful_overrides,
                                       read_params_file)
    flat = read_params_file(CONFIG_FILE.with_name("paper_mode.yaml"))
    assert flat == paper_faithful_overrides()
    cfg = load_config(overrides=flat).controller
    assert (cfg.constraint_mode, cfg.reference_mode, cfg.solver) == (
        "paper", "paper", "osqp")
    assert cfg.disturbance_observer is False


# ------------------------------------------------------------ config file

def test_default_config_path_is_the_source_tree_file():
    assert default_config_path().resolve() == CONFIG_FILE


def test_load_config_matches_file_and_defaults():
    raw = yaml.safe_load(CONFIG_FILE.read_text())
    groups = raw["/**"]["ros__parameters"]
    cfg = load_config()
    flat = cfg.flat()
    defaults = Config().flat()
    seen = set()
    for group, values in groups.items():
        for key, value in values.items():
            name = f"{group}.{key}"
            assert name in flat, name
            # What the file says is what the config holds ...
            assert flat[name] == value, name
            # ... and the file states the defaults (paper values).
            assert flat[name] == defaults[name], name
            seen.add(name)
    # The file lists every core parameter (it is the one source of truth).
    assert set(defaults) - seen == set()


def test_load_config_really_reads_the_file(tmp_path):
    text = CONFIG_FILE.read_text().replace("d_min: 0.4 ", "d_min: 0.45")
    assert "d_min: 0.45" in text
    p = tmp_path / "p.yaml"
    p.write_text(text)
    cfg = load_config(p)
    assert cfg.controller.d_min == 0.45
    assert cfg.controller.d_max == 0.6


def test_load_config_overrides_and_int_to_float(tmp_path):
    p = tmp_path / "p.yaml"
    p.write_text(yaml.safe_dump({"/**": {"ros__parameters": {
        "robot": {"mass": 5}}}}))
    cfg = load_config(p, {"controller.d_max": 0.7})
    assert cfg.robot.mass == 5.0 and isinstance(cfg.robot.mass, float)
    assert cfg.controller.d_max == 0.7
    assert cfg.controller.d_min == 0.4  # untouched default


def test_load_config_ignores_node_options(tmp_path):
    p = tmp_path / "p.yaml"
    p.write_text(yaml.safe_dump({"follower_controller": {"ros__parameters": {
        "stale_timeout": 0.5, "controller": {"horizon": 12}}}}))
    cfg = load_config(p)
    assert cfg.controller.horizon == 12
    assert read_params_file(p)["stale_timeout"] == 0.5


# ------------------------------------------------------ read_params_file

def test_read_params_file_merges_wildcard_then_named_nodes(tmp_path):
    # The named section comes first in the file, yet '/**' is applied first
    # and the named sections on top of it, in file order.
    p = tmp_path / "p.yaml"
    p.write_text(
        "node_a:\n"
        "  ros__parameters:\n"
        "    controller: {d_min: 0.42, horizon: 7}\n"
        "/**:\n"
        "  ros__parameters:\n"
        "    controller: {d_min: 0.3, d_max: 0.65, horizon: 5}\n"
        "    robot: {mass: 3.0}\n"
        "node_b:\n"
        "  ros__parameters:\n"
        "    controller: {horizon: 9}\n")
    flat = read_params_file(p)
    assert flat["controller.d_min"] == 0.42      # node_a over '/**'
    assert flat["controller.d_max"] == 0.65      # only in '/**'
    assert flat["controller.horizon"] == 9       # node_b last in file
    assert flat["robot.mass"] == 3.0


def test_read_params_file_rejects_missing_ros_parameters(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("node_a:\n  controller: {d_min: 0.4}\n")
    with pytest.raises(ParameterError, match="node_a"):
        read_params_file(p)


# -------------------------------------------------------------- validation

def _err(fn) -> str:
    with pytest.raises(ParameterError) as ei:
        fn()
    return str(ei.value)


@pytest.mark.parametrize("d_min,d_max", [(0.6, 0.6), (0.7, 0.6)])
def test_d_min_not_below_d_max(d_min, d_max):
    msg = _err(lambda: ControllerParams(d_min=d_min, d_max=d_max,
                                        d_des=0.6))
    assert "controller.d_min" in msg
    assert str(d_min) in msg and str(d_max) in msg
    assert "d_min must be < d_max" in msg


@pytest.mark.parametrize("d_des", [0.39, 0.61])
def test_d_des_outside_band(d_des):
    msg = _err(lambda: ControllerParams(d_des=d_des))
    assert "controller.d_des" in msg
    assert str(d_des) in msg
    assert "[0.4, 0.6]" in msg


@pytest.mark.parametrize("ts", [0.0, -0.05])
def test_ts_must_be_positive(ts):
    msg = _err(lambda: ControllerParams(ts=ts))
    assert "controller.ts" in msg and str(ts) in msg and "> 0" in msg


@pytest.mark.parametrize("h", [0, -3])
def test_horizon_at_least_one(h):
    msg = _err(lambda: ControllerParams(horizon=h))
    assert "controller.horizon" in msg and str(h) in msg and ">= 1" in msg


def test_negative_weight():
    msg = _err(lambda: ControllerParams(q_v=-1.0))
    assert "controller.q_v" in msg and "-1.0" in msg and ">= 0" in msg


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_weight(value):
    msg = _err(lambda: ControllerParams(r_left=value))
    assert "controller.r_left" in msg
    assert repr(value) in msg
    assert "finite" in msg


def test_zero_r_weight_rejected():
    # R must be positive definite (the QP Hessian relies on it).
    msg = _err(lambda: ControllerParams(r_right=0.0))
    assert "controller.r_right" in msg and "> 0" in msg


@pytest.mark.parametrize("lo,hi", [(1.0, 1.0), (2.0, -2.0)])
def test_torque_min_below_torque_max(lo, hi):
    msg = _err(lambda: RobotParams(torque_min=lo, torque_max=hi))
    assert "robot.torque_min" in msg and "robot.torque_max" in msg
    assert str(lo) in msg and str(hi) in msg
    assert "torque_min must be < torque_max" in msg


def test_unknown_key_in_group():
    msg = _err(lambda: ControllerParams.from_mapping({"d_minn": 0.4}))
    assert "controller.d_minn" in msg and "unknown" in msg


def test_unknown_key_in_override():
    msg = _err(lambda: Config().with_overrides({"controler.d_min": 0.4}))
    assert "controler.d_min" in msg and "unknown" in msg


def test_unknown_key_in_file(tmp_path):
    p = tmp_path / "p.yaml"
    p.write_text(yaml.safe_dump({"/**": {"ros__parameters": {
        "controller": {"horizn": 10}}}}))
    msg = _err(lambda: load_config(p))
    assert "controller.horizn" in msg


def test_unknown_constraint_mode():
    msg = _err(lambda: ControllerParams(constraint_mode="improved"))
    assert "controller.constraint_mode" in msg
    assert "'improved'" in msg
    assert "paper" in msg and "none" in msg


def test_override_validated_as_a_whole():
    # Moving the whole band up in one override is fine even though d_min
    # alone would be above the old d_max.
    cfg = Config().with_overrides({"controller.d_min": 0.7,
                                   "controller.d_des": 0.8,
                                   "controller.d_max": 0.9})
    assert (cfg.controller.d_min, cfg.controller.d_des,
            cfg.controller.d_max) == (0.7, 0.8, 0.9)
    with pytest.raises(ParameterError, match="controller.d_min"):
        Config().with_overrides({"controller.d_min": 0.7})


@pytest.mark.parametrize("override,name", [
    ({"sim.substeps": 0}, "sim.substeps"),
    ({"leader.v_max": -1.0}, "leader.v_max"),
    ({"leader.accel_max": math.nan}, "leader.accel_max"),
])
def test_leader_and_sim_groups_validated(override, name):
    msg = _err(lambda: Config().with_overrides(override))
    assert name in msg


# ------------------------------------------------------------- types

@pytest.mark.parametrize("field,value", [
    ("eps_abs", "1e-6"),     # PyYAML (YAML 1.1) parses 1e-6 as a string
    ("ts", "0.05"),
    ("horizon", 10.5),
    ("q_v", True),
])
def test_wrongly_typed_values_rejected(field, value):
    with pytest.raises(ParameterError, match=f"controller.{field}"):
        ControllerParams(**{field: value})



# ------------------------------------------------------------- YAML

def test_safe_load_gives_what_yaml_safe_load_gives():
    """The C parser where PyYAML has it (this machine's has), and the same
    values as PyYAML's own on every shipped YAML file and on the YAML 1.1
    corners the parameter files meet."""
    from carry_follower import params
    assert yaml.__with_libyaml__
    assert params._SAFE_LOADER is yaml.CSafeLoader
    root = Path(params.default_config_path()).parent
    files = sorted(root.rglob("*.yaml"))
    assert len(files) >= 6
    for f in files:
        text = f.read_text()
        assert params.safe_load(text) == yaml.safe_load(text), f
    corners = "a: 1e-6\nb: 1.0e-6\nc: .inf\nd: ~\ne: on\nf: 0x1f\ng: 1_000\n"
    assert params.safe_load(corners) == yaml.safe_load(corners)
    with pytest.raises(yaml.YAMLError):
        params.safe_load("a: [1, 2\n")
