"""Leader drives: piecewise-constant Twist profiles, CSV files, scenarios."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from carry_follower.simulation.scenarios import (
    TwistProfile,
    csv_scenario,
    load_scenario,
    scenario_names,
)

PI = math.pi
TS = 0.05


def _profile(t, v, w, end=None):
    t = np.asarray(t, float)
    return TwistProfile(t, np.asarray(v, float), np.asarray(w, float),
                        end=float(t[-1] + 1.0 if end is None else end))


# ------------------------------------------------------------- at()

def test_at_piecewise_constant_and_zero_before_first_row():
    p = _profile([1.0, 2.0, 4.5], [0.1, 0.2, 0.3], [-1.0, 0.0, 1.0])
    assert p.at(0.0) == (0.0, 0.0)
    assert p.at(0.5) == (0.0, 0.0)
    assert p.at(1.0 - 1e-6) == (0.0, 0.0)
    assert p.at(1.0) == (0.1, -1.0)            # exactly at a breakpoint
    assert p.at(1.7) == (0.1, -1.0)
    assert p.at(2.0) == (0.2, 0.0)
    assert p.at(2.0 - 1e-6) == (0.1, -1.0)     # well before: previous row
    assert p.at(4.5) == (0.3, 1.0)
    assert p.at(5.5 - 1e-6) == (0.3, 1.0)      # last row holds until end
    assert p.at(5.5) == (0.0, 0.0)             # the drive is over: stop
    assert p.at(100.0) == (0.0, 0.0)
    assert p.at(-3.0) == (0.0, 0.0)


def test_at_tolerates_round_off_just_below_a_breakpoint():
    p = _profile([0.0, 0.3], [1.0, 2.0], [0.0, 0.0], end=0.6)
    # 0.1 + 0.2 = 0.30000000000000004 and 3 * 0.1 agree with 0.3; a time
    # a hair below 0.3 (as k * Ts can be) is taken as past the breakpoint.
    assert p.at(0.1 + 0.2) == (2.0, 0.0)
    assert p.at(0.3 - 1e-12) == (2.0, 0.0)
    assert p.at(np.nextafter(0.3, 0.0)) == (2.0, 0.0)


def test_at_float_and_nanosecond_clocks_agree():
    # Breakpoints on the control grid, written as decimals; the row in force
    # at step k is the number of breakpoints whose grid index is <= k.
    bps = [0.0, 0.15, 0.3, 0.35, 0.7, 1.15, 2.45, 4.0, 5.5, 9.5, 11.0]
    p = _profile(bps, np.arange(len(bps)) + 1.0, np.zeros(len(bps)))
    idx = [round(b / TS) for b in bps]
    k_end = round(p.end / TS)                     # 12.0 s: step 240
    for k in range(0, 260):
        expect = float(sum(1 for i in idx if i <= k)) if k < k_end else 0.0
        t_float = k * TS
        t_ns = round(k * TS * 1e9) / 1e9
        assert p.at(t_float)[0] == expect, (k, t_float)
        assert p.at(t_ns)[0] == expect, (k, t_ns)


def test_profile_validation():
    with pytest.raises(ValueError, match="increase"):
        _profile([0.0, 1.0, 1.0], [0, 0, 0], [0, 0, 0])
    with pytest.raises(ValueError, match="non-finite"):
        _profile([0.0, 1.0], [0.0, math.nan], [0, 0])
    with pytest.raises(ValueError, match=">= 0"):
        _profile([-1.0, 1.0], [0, 0], [0, 0])
    with pytest.raises(ValueError, match="same length"):
        TwistProfile(np.array([0.0, 1.0]), np.array([0.0]),
                     np.array([0.0, 0.0]), end=2.0)
    with pytest.raises(ValueError, match="at least one"):
        TwistProfile(np.array([]), np.array([]), np.array([]), end=1.0)


def test_from_segments():
    p = TwistProfile.from_segments([
        {"duration": 1.5, "v": 0.5, "omega": 0.0},
        {"duration": 2, "v": 0.1, "omega": -0.3},
        {"duration": 0.25, "v": 0.0, "omega": 0.0}])
    assert_allclose(p.t, [0.0, 1.5, 3.5], rtol=0)
    assert p.end == 3.75
    assert p.at(1.49) == (0.5, 0.0) and p.at(1.5) == (0.1, -0.3)
    with pytest.raises(ValueError, match="segment 1"):
        TwistProfile.from_segments([{"duration": 1, "v": 0, "omega": 0},
                                    {"duration": 0, "v": 0, "omega": 0}])


# --------------------------------------------------------------- CSV

def test_csv_round_trip(tmp_path):
    t = np.array([0.0, 0.1, 0.35, 2.0 / 3.0, 7.25])
    v = np.array([0.5, -0.123456789012345, 0.0, 1e-17, 0.3])
    w = np.array([PI / 4, -PI / 4, 0.0, 2.5, -1.0 / 3.0])
    p = _profile(t, v, w)
    path = tmp_path / "drive.csv"
    p.to_csv(path)
    assert path.read_text().splitlines()[0] == "t,v,omega"
    q = TwistProfile.from_csv(path)
    # repr() of floats round-trips exactly.
    assert np.array_equal(q.t, t) and np.array_equal(q.v, v)
    assert np.array_equal(q.omega, w)
    assert q.end == t[-1] + 1.0      # last row holds one more second
    s = csv_scenario(path)
    assert s.name == "drive"
    assert s.duration == q.end


def test_csv_extra_columns_and_spaces(tmp_path):
    path = tmp_path / "x.csv"
    path.write_text("t, v, omega, note\n0, 0.5, 0, a\n1.5, 0.2, 0.1, b\n")
    q = TwistProfile.from_csv(path)
    assert_allclose(q.v, [0.5, 0.2], rtol=0)
    assert q.at(1.5) == (0.2, 0.1)


@pytest.mark.parametrize("text,match", [
    ("time,v,omega\n0,0.5,0\n", "header"),
    ("t,omega,v\n0,0.5,0\n", "header"),
    ("", "header"),
    ("t,v,omega\n", "no rows"),
    ("t,v,omega\n0,0.5,0\n1,fast,0\n", ":3"),        # line number
    ("t,v,omega\n0,0.5\n", ":2"),                     # missing value
])
def test_bad_csv_names_the_file(tmp_path, text, match):
    path = tmp_path / "leader_drive.csv"
    path.write_text(text)
    with pytest.raises(ValueError) as ei:
        TwistProfile.from_csv(path)
    msg = str(ei.value)
    assert "leader_drive.csv" in msg
    assert match in msg


def test_non_increasing_csv_times_rejected(tmp_path):
    path = tmp_path / "leader_drive.csv"
    path.write_text("t,v,omega\n0,0.5,0\n2,0.5,0\n1,0.2,0\n")
    with pytest.raises(ValueError, match="increase"):
        TwistProfile.from_csv(path)


@pytest.mark.parametrize("rows", ["0,0.5,0\n2,0.5,0\n1,0.2,0\n",
                                  "0,0.5,0\n1,nan,0\n"])
def test_csv_value_errors_name_the_file(tmp_path, rows):
    path = tmp_path / "leader_drive.csv"
    path.write_text("t,v,omega\n" + rows)
    with pytest.raises(ValueError, match="leader_drive.csv"):
        TwistProfile.from_csv(path)


# -------------------------------------------------------------- scenarios

def test_scenario_names():
    names = scenario_names()
    for n in ("straight", "circle", "straight_90"):
        assert n in names


def _check_paper_start(s):
    assert_allclose(s.leader_start, [1.0, 1.0, PI / 2], rtol=1e-15)
    assert_allclose(s.follower_start, [1.0, 0.5, PI / 2], rtol=1e-15)


def _turn(p, i):
    """Heading change and length of segment i."""
    seg_end = p.t[i + 1] if i + 1 < len(p.t) else p.end
    dur = seg_end - p.t[i]
    return p.omega[i] * dur, dur


def test_straight_scenario_follows_the_paper():
    s = load_scenario("straight")
    _check_paper_start(s)
    p = s.profile
    assert p.t[0] == 0.0
    # Straights at 0.5 m/s; corners at 0.05 m/s with omega = -+pi/4.
    assert_allclose(p.v[[0, 2, 4]], 0.5, rtol=0)
    assert_allclose(p.omega[[0, 2, 4]], 0.0, atol=0)
    assert_allclose(p.v[[1, 3]], 0.05, rtol=0)
    assert_allclose(p.omega[[1, 3]], [-PI / 4, PI / 4], rtol=1e-15)
    # The two corners cancel: the leader ends heading as it started.
    assert_allclose(_turn(p, 1)[0] + _turn(p, 3)[0], 0.0, atol=1e-12)
    # Ends at rest.
    assert p.at(p.end - 1e-3) == (0.0, 0.0)
    assert_allclose(s.duration, p.end, rtol=0)


def test_straight_90_has_quarter_turn_corners():
    s = load_scenario("straight_90")
    _check_paper_start(s)
    p = s.profile
    assert_allclose(_turn(p, 1)[0], -PI / 2, rtol=1e-12)
    assert_allclose(_turn(p, 3)[0], PI / 2, rtol=1e-12)
    # Harder than 'straight' only in the corners.
    st = load_scenario("straight").profile
    assert abs(_turn(p, 1)[0]) > abs(_turn(st, 1)[0])
    assert_allclose(p.v, st.v, rtol=0)


def test_circle_scenario_two_unit_semicircles():
    s = load_scenario("circle")
    _check_paper_start(s)
    p = s.profile
    for i, sense in ((0, 1.0), (1, -1.0)):
        turn, _ = _turn(p, i)
        assert_allclose(turn, sense * PI, rtol=1e-12)   # a semicircle
        assert_allclose(p.v[i] / abs(p.omega[i]), 1.0, rtol=1e-12)  # r = 1
        assert_allclose(p.v[i], 0.5, rtol=0)
    assert p.at(p.end - 1e-3) == (0.0, 0.0)


def test_unknown_scenario_lists_known_ones():
    with pytest.raises(ValueError) as ei:
        load_scenario("zigzag")
    msg = str(ei.value)
    assert "zigzag" in msg
    for n in ("straight", "circle", "straight_90"):
        assert repr(n) in msg


# -- the hard set and random drives ------------------------------------------

def test_hard_set_loads_with_reasons():
    from carry_follower.simulation.scenarios import HARD_SET, PAPER_SCENARIOS
    assert HARD_SET[0] == "straight_90" and len(set(HARD_SET)) == 7
    for name in PAPER_SCENARIOS + HARD_SET:
        s = load_scenario(name)
        assert s.duration > 5.0, name
        assert len(s.description) > 40, name


def test_random_drive_is_seeded_and_within_the_paper_speeds():
    import math
    from carry_follower.simulation.scenarios import random_drive
    a, b, c = random_drive(7), random_drive(7), random_drive(8)
    assert np.array_equal(a.profile.v, b.profile.v)
    assert np.array_equal(a.profile.t, b.profile.t)
    assert not np.array_equal(a.profile.v, c.profile.v)
    for seed in range(50):
        p = random_drive(seed).profile
        assert np.all(np.abs(p.v) <= 0.5) and np.all(
            np.abs(p.omega) <= math.pi / 4)
        seg = np.diff(np.append(p.t, p.end))
        # every segment 0.5-4 s except the last drive segment (cut at the
        # duration) and the final 1 s at rest
        assert np.all(seg[:-2] >= 0.5) and np.all(seg[:-1] <= 4.0)
        assert p.v[-1] == 0.0 and p.omega[-1] == 0.0
        assert p.end == pytest.approx(21.0)


def test_random_drive_rejects_a_negative_seed():
    from carry_follower.simulation.scenarios import random_drive
    with pytest.raises(ValueError, match="seed"):
        random_drive(-1)


def test_sim_cli_random_drive_and_plant_params(tmp_path):
    import json
    from carry_follower.simulation import sim
    plant = tmp_path / "plant.yaml"
    plant.write_text("/**:\n  ros__parameters:\n    robot:\n"
                     "      viscous_friction: 0.065\n")
    out = tmp_path / "s.json"
    assert sim.main(["--random-drive", "3", "--duration", "2", "--quiet",
                     "--summary-json", str(out)]) == 0
    assert json.loads(out.read_text())["scenario"] == "random_3"
    assert sim.main(["--scenario", "circle", "--duration", "2", "--quiet",
                     "--plant-params", str(plant), "--summary-json",
                     str(out)]) == 0
    nominal = tmp_path / "n.json"
    assert sim.main(["--scenario", "circle", "--duration", "2", "--quiet",
                     "--summary-json", str(nominal)]) == 0
    assert json.loads(out.read_text())["d_max"] != json.loads(
        nominal.read_text())["d_max"]
    bad = tmp_path / "bad.yaml"
    bad.write_text("/**:\n  ros__parameters:\n    robot:\n      mass: -1.0\n")
    assert sim.main(["--scenario", "circle", "--plant-params", str(bad),
                     "--quiet"]) == 2
