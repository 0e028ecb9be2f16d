"""Faults through the ROS nodes: the fault_relay in lockstep against the
core simulator, in real time, and run_scenario --faults in both modes."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

pytestmark = pytest.mark.ros

from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402

from carry_follower.control import status as st  # noqa: E402
from carry_follower.simulation.faults import FaultSpec, spec_from_mapping  # noqa: E402
from carry_follower.nodes.fault_relay import FaultRelayNode  # noqa: E402
from carry_follower.params import load_config  # noqa: E402
from carry_follower.ros.convert import (odometry_to_state,  # noqa: E402
                                        state_to_odometry)
from carry_follower.simulation.scenarios import load_scenario  # noqa: E402
from carry_follower.simulation.sim import simulate  # noqa: E402

from conftest import lockstep_run, wait_for  # noqa: E402
from test_orchestrator import run_tool  # noqa: E402

#: Every fault at once, torques included.
EVERYTHING = {
    "seed": 4,
    "leader_odom": {"rate": 20.0, "rate_offset": 0.025, "drop": 0.1,
                    "delay": 0.05, "pose_noise": 0.005, "yaw_noise": 0.01,
                    "reorder": 0.05, "duplicate": 0.05},
    "follower_odom": {"drop": 0.1, "delay": 0.05, "delay_jitter": 0.01,
                      "pose_noise": 0.005, "v_noise": 0.01,
                      "duplicate": 0.05, "pose_bias": [0.002, 0.0, 0.0]},
    "wheel_torques": {"drop": 0.1, "delay": 0.05},
    "leader_cmd": {"drop": 0.1, "delay": 0.05, "delay_jitter": 0.01,
                   "v_noise": 0.01},
}


def _lockstep(ctx, cfg, scenario, duration, faults):
    def counts(runner):
        relay = runner.relay
        return (relay.counts() if relay is not None else None,
                dict(runner.nodes.controller.rejected))
    n, col, torques, (relayed, discarded) = lockstep_run(
        ctx, cfg, scenario, duration, faults=faults, inspect=counts)
    return n, col, torques, relayed, discarded


def test_lockstep_nodes_equal_core_simulator_under_faults(ros_context):
    cfg = load_config(overrides={"controller.d_min": 0.45,
                                 "controller.d_max": 0.55,
                                 "inputs.pose_noise": 0.005,
                                 "inputs.v_noise": 0.01})
    scenario = load_scenario("circle")
    spec = spec_from_mapping(EVERYTHING)
    n, col, u_ros, counts, discarded = _lockstep(ros_context, cfg, scenario,
                                                 4.0, spec)
    trace = simulate(cfg, scenario, 4.0, faults=spec)
    assert n == len(trace.t) == round(4.0 / cfg.controller.ts)
    # The same torques to the last bit (message order [left, right]), so
    # the same trajectories.
    assert np.array_equal(u_ros[:, ::-1], np.array(trace.torque))
    assert np.array_equal(col["band_margin"], np.array(trace.band_margin))
    assert np.array_equal(col["discarded_states"],
                          np.array(trace.discarded_states))
    qp = np.array(trace.source) == "qp"
    assert np.array_equal(col["distance"][qp], np.array(trace.distance)[qp])
    for stream in ("leader_odom", "follower_odom"):
        assert counts[stream] == trace.fault_counts[stream]
    # The lockstep run also steps at the final instant: one torque more,
    # and one command more.
    assert counts["wheel_torques"]["sent"] == n + 1
    assert counts["leader_cmd"]["sent"] == \
        trace.fault_counts["leader_cmd"]["sent"] + 1 == n + 1
    assert counts["leader_cmd"]["dropped"] > 0
    # a command 50-60 ms late, one in ten lost, is never older than the
    # intent timeout (0.5 s): no step fell back to the seen motion
    assert trace.intent_fallbacks == 0
    # The faults were there: thinned, dropped, duplicated, reordered.
    assert counts["leader_odom"]["thinned"] > 600
    assert counts["wheel_torques"]["dropped"] > 0
    assert discarded.get("follower_duplicate", 0) > 0
    assert col["source"][0] == st.SOURCE_CODE["stale_zero"]
    assert col["band_margin"].max() > 0.0


def test_lockstep_empty_fault_spec_equals_plain_lockstep(ros_context):
    cfg = load_config()
    scenario = load_scenario("straight")
    _, a, ua, _, _ = _lockstep(ros_context, cfg, scenario, 2.0, None)
    _, b, ub, _, _ = _lockstep(ros_context, cfg, scenario, 2.0, FaultSpec())
    assert np.array_equal(ua, ub)
    assert np.array_equal(a["distance"], b["distance"])


def test_relay_in_real_time_delays_drops_and_perturbs(ros_context):
    spec = spec_from_mapping({"seed": 1, "leader_odom": {
        "delay": 0.05, "drop": 0.5, "pose_noise": 0.01}})
    relay = FaultRelayNode(spec=spec, context=ros_context)
    io = Node("io", context=ros_context)
    pub = io.create_publisher(Odometry, "leader/odom", 100)
    got = []
    io.create_subscription(Odometry, "faults/leader/odom",
                           lambda m: got.append((time.monotonic(), m)), 100)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(relay)
    ex.add_node(io)
    try:
        assert wait_for(lambda: pub.get_subscription_count() > 0
                        and io.count_publishers("faults/leader/odom") > 0,
                        ex)
        sent = {}
        for k in range(40):
            msg = state_to_odometry(k * 10**7, "odom", "leader/base_link",
                                    [1.0, 2.0, 0.5], [0.5, 0.1])
            sent[k * 10**7] = time.monotonic()
            pub.publish(msg)
            ex.spin_once(timeout_sec=0.005)
        assert wait_for(lambda: relay.received["leader_odom"] == 40, ex)
        wait_for(lambda: len(got) == relay.published["leader_odom"]
                 and not len(relay.queue), ex)
        time.sleep(0.1)
        for _ in range(20):
            ex.spin_once(timeout_sec=0.01)
    finally:
        ex.remove_node(io)
        ex.remove_node(relay)
        io.destroy_node()
        relay.destroy_node()
        ex.shutdown()
    c = relay.counts()["leader_odom"]
    assert 5 < c["dropped"] < 35 and len(got) == 40 - c["dropped"]
    for t_recv, m in got:
        stamp, pose, twist = odometry_to_state(m, "odom")
        assert t_recv - sent[stamp] >= 0.05          # held 50 ms at least
        assert m.child_frame_id == "leader/base_link"
        assert 0.0 < abs(pose[0] - 1.0) < 0.06        # noise, 1 cm sd
    assert len({odometry_to_state(m)[1][0] for _, m in got}) == len(got)


def _run_tool(args, env, timeout):
    return run_tool("run_scenario", args, env, timeout)


def _status_of(bag):
    from carry_follower.io.bag import BagReader, deserialize
    rows = []
    label = None
    for _, typ, _, data in BagReader(bag).messages(
            ["/follower_controller/status"]):
        m = deserialize(typ, data)
        label = m.layout.dim[0].label
        rows.append(list(m.data))
    return st.decode_many(label, rows)


@pytest.mark.slow
@pytest.mark.timing_independent
def test_run_scenario_faults_lockstep_equals_core(tmp_path, ws_env):
    f = tmp_path / "f.yaml"
    f.write_text(json.dumps(EVERYTHING))  # JSON is YAML
    out = tmp_path / "s.json"
    res = _run_tool(["--mode", "lockstep", "--scenario", "straight",
                     "--duration", "3", "--faults", f, "--quiet",
                     "--summary-json", out], ws_env, 120)
    assert res.returncode == 0, res.stdout + res.stderr
    s = json.loads(out.read_text())
    core = tmp_path / "core.json"
    from carry_follower.simulation import sim
    assert sim.main(["--scenario", "straight", "--duration", "3",
                     "--faults", str(f), "--quiet",
                     "--summary-json", str(core)]) == 0
    c = json.loads(core.read_text())
    # D of the run at every sub-step, from the odometry the nodes published.
    for k in ("d_min", "d_max", "violations", "d_rms_error"):
        assert s[k] == c[k], k


# In the wall-clock pass: the band margin it asserts under 50 ms delays
# holds only while the controller keeps up with wall time.
@pytest.mark.slow
def test_run_scenario_faults_realtime(tmp_path, ws_env):
    f = tmp_path / "f.yaml"
    f.write_text("seed: 1\nleader_odom: {drop: 0.1, delay: 0.05, "
                 "pose_noise: 0.005, duplicate: 0.2}\n"
                 "follower_odom: {delay: 0.05}\n")
    bag = tmp_path / "rt"
    res = _run_tool(["--mode", "realtime", "--scenario", "straight",
                     "--duration", "4", "--faults", f, "--quiet",
                     "--record", bag], ws_env, 120)
    assert res.returncode == 0, res.stdout + res.stderr
    s = _status_of(bag)
    qp = s["source"] == st.SOURCE_CODE["qp"]
    assert qp.sum() > 10, s["source"]
    # Declared noise and a 50 ms delay: a margin; duplicates discarded.
    assert s["band_margin"][qp].min() > 0.0, s["band_margin"]
    assert s["discarded_states"].max() > 0
