"""The MuJoCo world: its robots against eq. 5 open loop, wheel slip, the
load and its drop, determinism, and the ``carry_world`` node in lockstep
(equal to the core simulator's world, bit for bit)."""

from __future__ import annotations

import numpy as np
import pytest

from carry_follower.control.model import DiffDriveModel
from carry_follower.analysis.worlds import (OPEN_LOOP, eq5_response,
                                            full_torque_slip, step_response)
from carry_follower.params import ParameterError, load_config
from carry_follower.simulation.scenarios import load_scenario
from carry_follower.simulation.sim import simulate
from carry_follower.simulation.world import CarryWorld

TIGHT = {"controller.d_min": 0.45, "controller.d_max": 0.55}
#: Open loop, the world's robot against eq. 5 (docs/world.md): steady
#: speeds within 1 %, time constants within 3 %.
STEADY_TOL, TAU_TOL = 0.01, 0.03


@pytest.mark.parametrize("motion", list(OPEN_LOOP))
def test_open_loop_robot_matches_eq5(motion):
    cfg = load_config(overrides={"world.load": False})
    u, which = OPEN_LOOP[motion]
    steady, tau, w = step_response(cfg, u, which)
    steady_model, tau_model = eq5_response(cfg, u, which)
    # the figures docs/world.md gives, checked against eq. 5 by hand
    m = DiffDriveModel.from_params(cfg.robot)
    assert tau_model == pytest.approx(-1.0 / (m.a1 if which == 0 else m.a2))
    assert abs(steady / steady_model - 1.0) < STEADY_TOL, (steady,
                                                           steady_model)
    assert abs(tau / tau_model - 1.0) < TAU_TOL, (tau, tau_model)
    # rolling, not slipping
    assert w.slip_max["follower"] < 0.02


def test_full_torque_start_slips_on_a_slippery_floor():
    """About 30 N of the floor at full torque: a friction of 1.0 holds it,
    0.6 does not (the wheels spin up faster than the robot)."""
    assert full_torque_slip(1.0) < 0.03
    assert full_torque_slip(0.6) > 0.1


def test_world_runs_are_deterministic():
    cfg = load_config(overrides=TIGHT)
    sc = load_scenario("circle")
    a = simulate(cfg, sc, duration=1.5, world="mujoco")
    b = simulate(cfg, sc, duration=1.5, world="mujoco")
    assert np.array_equal(a.d_sub, b.d_sub)
    assert np.array_equal(np.array(a.torque), np.array(b.torque))
    assert a.summary()["load_dropped"] == 0


def test_a_stopped_follower_drops_the_load_and_the_guard_keeps_it():
    """The controller dies 1 s into the drive: without the carry guard the
    leader drives on, the follower's wheels are braked once its last torque
    times out, the slide reaches its end and the load is dropped; with the
    guard the leader is held and the load stays on."""
    cfg = load_config(overrides=TIGHT)
    sc = load_scenario("straight")
    alone = simulate(cfg, sc, duration=3.0, controller_dies_at=1.0,
                     world="mujoco")
    s = alone.summary()
    assert s["load_dropped"] == 1
    assert s["load_force_max"] > cfg.world.breakaway_force
    assert s["violations"] > 0
    assert 1.0 < alone.world_stats["load_drop_times_s"][0] < 3.0
    guarded = simulate(cfg, sc, duration=3.0, controller_dies_at=1.0,
                       guard=True, world="mujoco")
    g = guarded.summary()
    assert g["load_dropped"] == 0 and g["load_force_max"] == 0.0
    assert g["violations"] == 0


def test_the_slide_end_counts_as_out_of_band():
    """A run that stays inside the band by D but leans on the slide's end
    counts those samples as out: the union of both."""
    from carry_follower.analysis.metrics import world_summary
    t = [0.0, 0.005, 0.01, 0.015]
    d = [0.50, 0.52, 0.549, 0.56]
    force = [0.0, 0.0, 3.0, 12.0]
    out = world_summary({"load_dropped": 0, "load_force_max": 12.0}, t, d,
                        force, 0.45, 0.55)
    assert out["violations"] == 2 and out["load_end_samples"] == 2
    assert out["time_outside_band_s"] == pytest.approx(0.01)


def test_world_parameters_are_checked():
    with pytest.raises(ParameterError, match="world.wheel_friction"):
        load_config(overrides={"world.wheel_friction": 0.0})
    with pytest.raises(ParameterError, match="world.breakaway_force"):
        load_config(overrides={"world.breakaway_force": -1.0})
    with pytest.raises(ParameterError, match="plant-params"):
        simulate(load_config(), load_scenario("straight"), duration=0.1,
                 plant=load_config().robot, world="mujoco")


# -- through the nodes -------------------------------------------------------

@pytest.mark.ros
def test_lockstep_world_node_equals_the_core_and_holds_the_band(ros_context):
    """``carry_world`` in lockstep with the real controller, a whole drive
    of the hard set (the leader's hardest start): the core simulator's
    world, bit for bit (distances and torques), the tight band held and the
    load never dropped nor against its slide's end."""
    from conftest import lockstep_run
    cfg = load_config(overrides=TIGHT)
    sc = load_scenario("start_full_accel")

    def world_stats(runner):
        assert runner.nodes.leader is runner.nodes.follower
        return runner.nodes.leader.world.stats()
    n, col, torque, stats = lockstep_run(ros_context, cfg, sc,
                                         world="mujoco", inspect=world_stats)
    core = simulate(cfg, sc, world="mujoco")
    assert n == len(core.distance) == 800
    assert np.array_equal(col["distance"], np.array(core.distance))
    assert np.array_equal(torque[:, ::-1], np.array(core.torque))
    s = core.summary()
    assert s["violations"] == 0 and s["load_dropped"] == 0
    assert s["load_end_samples"] == 0
    assert stats["load_dropped"] == 0 and stats["load_force_max"] == 0.0


def test_world_node_executes_a_command_from_its_arrival(ros_context):
    """Free-running, ``carry_world``'s leader takes a command from its
    arrival, as ``leader_sim`` does: a command 2 ms into a 5 ms sub-step
    splits it there (the same physics as two advances of 2 and 3 ms), not
    the whole sub-step under it.  In lockstep it arrives at the sub-step's
    start: one advance."""
    from geometry_msgs.msg import Twist
    from rclpy.parameter import Parameter
    from carry_follower.nodes.carry_world import CarryWorldNode
    ms = 1_000_000

    def node():
        n = CarryWorldNode(context=ros_context, parameter_overrides=[
            Parameter("lockstep", value=True)])
        n.last_ns = 100 * ms
        return n

    sim, split, whole = node(), node(), node()
    try:
        tw = Twist()
        tw.linear.x = 0.5
        for n in (sim, split, whole):
            assert n._accept(tw) == 100 * ms    # lockstep: from the state
        sim.integrate(100 * ms, 0.005)
        for n in (split, whole):
            n.world.advance((0.5, 0.0), None, 0.005)
        assert sim.world.pose("leader") == pytest.approx(
            split.world.pose("leader"), abs=0.0)
        sim.lockstep = False
        sim.arrival_clock_ns = lambda: 107 * ms
        sim.last_ns = 105 * ms
        tw.linear.x = -0.5
        assert sim._accept(tw) == 107 * ms
        sim.integrate(105 * ms, 0.005)
        split.world.advance((0.5, 0.0), None, 0.002)
        split.world.advance((-0.5, 0.0), None, 0.003)
        whole.world.advance((-0.5, 0.0), None, 0.005)
        got = np.asarray(sim.world.pose("leader"))
        np.testing.assert_array_equal(got, split.world.pose("leader"))
        np.testing.assert_array_equal(sim.world.twist("leader"),
                                      split.world.twist("leader"))
        assert np.abs(got - np.asarray(whole.world.pose("leader"))).max() \
            > 1e-7
    finally:
        for n in (sim, split, whole):
            n.destroy_node()


@pytest.mark.ros
@pytest.mark.parametrize("guard", [False, True], ids=["no_guard", "guard"])
def test_deactivated_follower_drops_the_load_into_the_bag(tmp_path, guard,
                                                          domain_id):
    """``run_scenario --world mujoco --pause-at``: the controller is
    deactivated mid-drive (it brakes the follower to rest).  Without the
    carry guard the world drops the load, and the drop is in the bag
    (``/load/dropped``, ``/diagnostics`` at ERROR) and in its analysis;
    with the guard it is not dropped."""
    from carry_follower.io.bag import BagReader, deserialize
    from carry_follower.tools import analyze_bag, run_scenario
    bag = tmp_path / "bag"
    argv = ["--mode", "lockstep", "--world", "mujoco", "--scenario",
            "straight", "--dmin", "0.45", "--dmax", "0.55", "--duration",
            "3.0", "--pause-at", "1.5", "--resume-at", "100", "--record",
            str(bag), "--summary-json", str(tmp_path / "s.json"), "--quiet"]
    if not guard:
        argv.append("--no-guard")
    assert run_scenario.main(argv) == 0
    reader = BagReader(bag)
    drops = list(reader.messages(["/load/dropped"]))
    levels = []
    for _, type_name, _, cdr in reader.messages(["/diagnostics"]):
        for status in deserialize(type_name, cdr).status:
            if status.name == "carry_world: load":
                levels.append((int.from_bytes(status.level, "little")
                               if isinstance(status.level, bytes)
                               else int(status.level),
                               {kv.key: kv.value for kv in status.values}))
    _, summary = analyze_bag.bag_summary(bag)
    assert levels
    if guard:
        assert drops == []
        assert summary["load_dropped"] == 0
        assert all(lv < 2 for lv, _ in levels)
    else:
        assert len(drops) == 1
        assert summary["load_dropped"] == 1
        assert summary["load_force_max"] > 40.0
        assert levels[-1][0] == 2 and levels[-1][1]["load_dropped"] == "1"
        stamp = deserialize(drops[0][1], drops[0][3]).stamp
        assert 1.5 < stamp.sec + stamp.nanosec * 1e-9 < 3.0


@pytest.mark.ros
def test_the_same_world_run_twice_gives_the_same_bag(tmp_path, domain_id):
    """Lockstep in the world is deterministic down to the bag: every
    message of the robots, the load, the commands and the torques the same
    bytes, in the same order (the controller's status and /diagnostics
    carry its step times, which are the machine's)."""
    from carry_follower.io.bag import BagReader
    from carry_follower.tools import run_scenario
    TIMED = {"/diagnostics", "/follower_controller/status",
             "/follower_controller/markers"}
    bags = []
    for i in range(2):
        bag = tmp_path / f"bag{i}"
        assert run_scenario.main([
            "--mode", "lockstep", "--world", "mujoco", "--scenario",
            "u_turn", "--duration", "1.5", "--record", str(bag),
            "--quiet"]) == 0
        per_topic: dict = {}
        for topic, _, log_ns, cdr in BagReader(bag).messages():
            if topic in TIMED:
                continue
            per_topic.setdefault(topic, []).append((log_ns, bytes(cdr)))
        bags.append(per_topic)
    assert bags[0].keys() == bags[1].keys()
    assert {"/load/slide", "/load/pose", "/leader/joint_states",
            "/follower/odom", "/follower/wheel_torques"} <= bags[0].keys()
    for topic in bags[0]:
        assert bags[0][topic] == bags[1][topic], topic


def test_compare_worlds_table_counts_drives_out_and_drops():
    from carry_follower.analysis.worlds import table
    row = {"variant": "mujoco", "set": "hard", "band": [0.45, 0.55],
           "violations": 0, "d_min": 0.49, "d_max": 0.51, "rms": 0.001,
           "load_force_max": 0.0, "load_dropped": 0, "wheel_slip_max": 0.1}
    bad = dict(row, drive="stop", violations=12, d_max=0.58,
               load_force_max=55.0, load_dropped=1)
    lines = table([dict(row, drive="spin"), bad]).splitlines()
    assert len(lines) == 2
    line = lines[1]
    assert "1 of 2" in line and "[0.490, 0.580]" in line
    assert " 55.0 " in line and line.split()[-3] == "1"


def test_world_picture_draws_a_drop(tmp_path):
    from carry_follower.tools import world_picture
    res = world_picture.draw(duration=2.6, stop_at=0.5,
                             out=tmp_path / "w.png", render="none")
    assert (tmp_path / "w.png").stat().st_size > 10_000
    assert res["no_guard"]["load_dropped"] == 1
    assert res["guard"]["load_dropped"] == 0
    t0, t_end, t_drop = res["instants"]
    assert t0 < t_end < t_drop
