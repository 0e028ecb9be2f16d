"""The distance target and band hedged against the leader's next command
(``controller.hedge_*``, ``control/hedge.py``; the baselines here turn
it off explicitly)."""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pytest

from carry_follower.analysis.feasibility import radial_step_excursion
from carry_follower.control.controller import FollowerController
from carry_follower.control.hedge import HedgedTarget
from carry_follower.control.model import DiffDriveModel
from carry_follower.params import (LeaderParams, RobotParams, load_config,
                                   overlay, read_params_file)
from carry_follower.simulation.scenarios import (Scenario, TwistProfile,
                                                 load_scenario)
from carry_follower.simulation.sim import simulate

ROBOT, LEADER = RobotParams(), LeaderParams()
WIDE, TIGHT = (0.4, 0.6), (0.45, 0.55)
ROOT = Path(__file__).resolve().parents[1]
#: config/hedge.yaml's controller settings, read from the file itself
HEDGE_YAML = {k.partition(".")[2]: v for k, v in
              read_params_file(ROOT / "config" / "hedge.yaml").items()
              if k.startswith("controller.")}
DRIVES = ROOT / "docs" / "adversary_drives"
# the follower behind the leader, both facing +y, 0.5 m apart
LEADER_POSE, FOLLOWER_POSE = [1.0, 1.0, math.pi / 2], [1.0, 0.5, math.pi / 2]


def hedge(speed=0.5, margin=0.005):
    return HedgedTarget(DiffDriveModel.from_params(ROBOT), 0.05, speed,
                        margin, LEADER.accel_max, ROBOT.torque_min,
                        ROBOT.torque_max)


def config(band, **ctrl):
    # the hedge was built on the 20 Hz follower without the leader's
    # command (config/20hz.yaml), whose reach it extends; the default
    # holds these drives without it (docs/adversary.md)
    return load_config(overrides={
        **overlay("20hz"),
        "controller.d_min": band[0], "controller.d_max": band[1],
        **{f"controller.{k}": v for k, v in ctrl.items()}})


@functools.lru_cache(maxsize=None)
def run(drive: str, band, **ctrl):
    cfg = config(band, **ctrl)
    if drive.endswith(".csv"):
        sc = Scenario(name=drive,
                      profile=TwistProfile.from_csv(DRIVES / drive))
    else:
        sc = load_scenario(drive)
    return simulate(cfg, sc)


@pytest.mark.parametrize("v0,v1,along", [(0.5, -0.5, 1.0), (0.5, 0.0, 1.0),
                                         (0.0, 0.5, 1.0), (0.4, -0.4, 0.8),
                                         (-0.3, 0.5, 0.6)])
def test_excursion_is_the_feasibility_bound(v0, v1, along):
    e = hedge().excursion(v0, v1, along)
    ref = radial_step_excursion(ROBOT, LEADER, 0.05, v0, v1, dt=1e-5,
                                along=along)
    assert e == pytest.approx(ref, abs=1e-4)
    assert math.copysign(1.0, e) == math.copysign(1.0, v1 - v0)


def test_target_moves_only_as_far_as_a_reversal_needs():
    h = hedge()
    rev = -h.excursion(0.5, -0.5, 1.0)          # ~61 mm
    away = h.target(0.5, *TIGHT, LEADER_POSE, [0.5, 0.0], FOLLOWER_POSE)
    toward = h.target(0.5, *TIGHT, LEADER_POSE, [-0.5, 0.0], FOLLOWER_POSE)
    # leader driving away: room below for its reversal
    assert away == pytest.approx(0.45 + 0.005 + rev, abs=1e-12)
    # driving toward the follower: room above, symmetric
    assert toward == pytest.approx(1.0 - away, abs=1e-9)
    # at rest a start (31 mm) fits from D^d either way: no shift
    assert h.target(0.5, *TIGHT, LEADER_POSE, [0.0, 0.0],
                    FOLLOWER_POSE) == 0.5
    # on the wide band every step fits from D^d
    assert h.target(0.5, *WIDE, LEADER_POSE, [0.5, 0.0], FOLLOWER_POSE) \
        == 0.5
    # a band too tight for both steps: the middle of what is left
    t = h.target(0.5, 0.47, 0.53, LEADER_POSE, [0.5, 0.0], FOLLOWER_POSE)
    assert 0.47 <= t <= 0.53 and t > 0.5


def test_off_is_unchanged_bit_for_bit():
    # hedge_speed 0: the margin, target and rows settings do nothing
    a = run("circle", TIGHT, hedge_speed=0.0)
    b = run("circle", TIGHT, hedge_speed=0.0, hedge_margin=0.05,
            hedge_target=False, hedge_rows=False)
    assert np.array_equal(np.array(a.torque), np.array(b.torque))
    assert np.array_equal(np.array(a.d_sub), np.array(b.d_sub))


def test_changes_the_torques_only_where_a_step_would_not_fit():
    # wide band: the target stays D^d, so the torques are the same bits
    a = run("straight", WIDE, hedge_speed=0.0)
    b = run("straight", WIDE, hedge_speed=0.5, hedge_rows=False)
    assert np.array_equal(np.array(a.torque), np.array(b.torque))
    # tight band at 0.5 m/s away: the follower keeps more room below
    a = run("straight", TIGHT, hedge_speed=0.0)
    b = run("straight", TIGHT, hedge_speed=0.5, hedge_rows=False)
    assert not np.array_equal(np.array(a.torque), np.array(b.torque))
    t, da, db = (np.array(x) for x in (a.t, a.distance, b.distance))
    cruise = (t > 3.0) & (t < 8.0)
    assert np.mean(db[cruise]) > np.mean(da[cruise]) + 0.005
    assert db[cruise].max() > 0.515 > da[cruise].max()


def test_controller_reports_the_target():
    c = FollowerController.from_config(config(TIGHT, hedge_speed=0.5))
    c.step(LEADER_POSE, [0.5, 0.0], FOLLOWER_POSE, [0.5, 0.0])
    assert c.d_target > 0.51
    c = FollowerController.from_config(config(TIGHT, hedge_speed=0.0))
    c.step(LEADER_POSE, [0.5, 0.0], FOLLOWER_POSE, [0.5, 0.0])
    assert c.d_target == 0.5


def test_a_planted_reversal_is_held():
    # the hard set's reverse (0.5 -> -0.5 m/s at 3 s, back at 7 s) is
    # impossible from D^d on the tight band; hedged, it is held
    assert min(run("reverse", TIGHT, hedge_speed=0.0).d_sub) < 0.45
    d = np.array(run("reverse", TIGHT, hedge_speed=0.5,
                     hedge_rows=False).d_sub)
    assert d.min() >= 0.45 and d.max() <= 0.55


def test_the_falsifiers_worst_drive_is_held_better():
    def margin(tr):
        d = np.array(tr.d_sub)
        return min(d.min() - TIGHT[0], TIGHT[1] - d.max())
    base = margin(run("tight_default_worst_01.csv", TIGHT, hedge_speed=0.0,
                      ff_phi_axis=False))
    target = margin(run("tight_default_worst_01.csv", TIGHT,
                        hedge_speed=0.5, hedge_rows=False,
                        ff_phi_axis=False))
    full = margin(run("tight_default_worst_01.csv", TIGHT, **HEDGE_YAML))
    assert base < -0.013
    assert target > base + 0.012
    # config/hedge.yaml (rows along the prediction, phi modulo pi) holds it
    assert full > 0.003


def test_hedged_band_rows_hold_the_reversal_and_change_the_rows():
    c = FollowerController.from_config(config(TIGHT, hedge_speed=0.5,
                                              hedge_rows=True))
    res = c.step(LEADER_POSE, [0.5, 0.0], FOLLOWER_POSE, [0.5, 0.0])
    # the rows' lower envelope starts from the hedged edge, not D_min
    assert res.constraint_info.lower.min() > 0.50
    c = FollowerController.from_config(config(TIGHT, hedge_speed=0.5,
                                              hedge_rows=False))
    res = c.step(LEADER_POSE, [0.5, 0.0], FOLLOWER_POSE, [0.5, 0.0])
    assert res.constraint_info.lower.min() < 0.46
    d = np.array(run("reverse", TIGHT, hedge_speed=0.5, hedge_rows=True)
                 .d_sub)
    assert d.min() >= 0.45 and d.max() <= 0.55


def test_facing_away_from_the_line_asks_for_more_room():
    h = hedge()
    assert h.excursion(0.4, -0.4, 0.8, 0.8) < h.excursion(0.4, -0.4, 0.8) \
        - 0.005
    # a follower 40 deg off the line keeps more room below
    turned = [1.0, 0.5, math.pi / 2 + math.radians(40)]
    assert h.target(0.5, *TIGHT, LEADER_POSE, [0.5, 0.0], turned) > \
        h.target(0.5, *TIGHT, LEADER_POSE, [0.5, 0.0], FOLLOWER_POSE) + 0.005


def test_rows_narrow_the_band_along_the_prediction():
    # the leader crosses the follower's front (moving sideways) and turns
    # away from it: a reversal costs more the further it has turned, so
    # the rows' lower edge rises over the horizon
    c = FollowerController.from_config(config(TIGHT, hedge_speed=0.5,
                                              hedge_rows=True))
    lp = [1.0, 1.0, 0.0]
    res = c.step(lp, [0.5, math.pi / 4], FOLLOWER_POSE, [0.0, 0.0])
    lower = res.constraint_info.lower
    d0 = res.distance
    h = c.hedge
    now = h.band(0.45, 0.55, lp, [0.5, math.pi / 4], FOLLOWER_POSE)[0]
    assert now < 0.46
    # the envelope decays from d0 toward each instant's edge: at the end
    # of the horizon it is well above the edge the current geometry gives
    rho = (1 - 0.4) ** 10
    edge_end = (lower[-1] - rho * d0) / (1 - rho) - 0.002
    assert edge_end > now + 0.01
