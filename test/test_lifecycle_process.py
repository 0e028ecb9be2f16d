"""The managed controller in its own process, driven over its lifecycle
services while the simulated pair drives on wall time: configure,
activate, deactivate (the follower comes to rest, torques go to zero and
stop), activate (engaged again within 0.5 s; back in the band it left while
paused and holding it), cleanup.
A transition the state lacks is refused and the process lives on."""

from __future__ import annotations

import time

import numpy as np
import pytest

from carry_follower.control import status as st
from carry_follower.params import config_dir

pytestmark = [pytest.mark.ros, pytest.mark.wallclock]

#: The 20 Hz follower: these tests check the lifecycle, not the control.
HZ20_FILE = config_dir() / "20hz.yaml"

#: The leader's drive: 0.3 m/s, at rest from 2 s to 6 s, then an arc.
DRIVE = "t,v,omega\n0,0.3,0\n2.0,0,0\n6.0,0.3,0.2\n8.0,0,0\n"


def test_transitions_on_a_running_controller_process(tmp_path, ws_env):
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from std_msgs.msg import Float64MultiArray

    from carry_follower.nodes.follower_controller import (ACTIVE, INACTIVE,
                                                          UNCONFIGURED)
    from carry_follower.params import load_config, overlay
    from carry_follower.ros.lifecycle import LifecycleClient
    from carry_follower.ros.processes import (NodeProcess, check_alive,
                                              set_parameters_of, stop_all,
                                              wait_until)
    from carry_follower.tools.run_scenario import write_params_file

    # Lifecycle plumbing, not control quality: the 20 Hz follower, a fifth
    # of the default's steps (docs/testing.md).
    cfg = load_config(overrides=overlay("20hz"))
    c = cfg.controller
    params = write_params_file(cfg, tmp_path / "params.yaml")
    csv = tmp_path / "drive.csv"
    csv.write_text(DRIVE)
    logs = tmp_path / "logs"
    ros_args = ["--params-file", str(params)]
    procs = [
        NodeProcess("leader_sim", "leader_sim", ros_args + [
            "-p", "initial_pose:=[0.5,0.0,0.0]"], ws_env, logs),
        NodeProcess("follower_sim", "follower_sim", ros_args + [
            "-p", "initial_pose:=[0.0,0.0,0.0]"], ws_env, logs),
        NodeProcess("follower_controller", "follower_controller",
                    ros_args + ["-p", "autostart:=false"], ws_env, logs),
        NodeProcess("twist_player", "twist_player", [
            "-p", f"csv:={csv}", "-p", "enabled:=false"], ws_env, logs),
    ]
    ctx = Context()
    rclpy.init(context=ctx)
    node = Node("lifecycle_driver", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    status, torques, follower, leader = [], [], [], []

    def on_status(m):
        row = st.decode_many(m.layout.dim[0].label, [m.data])
        status.append((time.monotonic(), {k: float(v[0])
                                          for k, v in row.items()}))
    node.create_subscription(Float64MultiArray, "follower_controller/status",
                             on_status, 1000)
    node.create_subscription(Float64MultiArray, "follower/wheel_torques",
                             lambda m: torques.append(
                                 (time.monotonic(), list(m.data))), 1000)

    def odom(store):
        def cb(m):
            p, t = m.pose.pose.position, m.twist.twist
            store.append((time.monotonic(), p.x, p.y, t.linear.x,
                          t.angular.z))
        return cb
    node.create_subscription(Odometry, "follower/odom", odom(follower), 1000)
    node.create_subscription(Odometry, "leader/odom", odom(leader), 1000)
    spin = lambda: ex.spin_once(timeout_sec=0.01)  # noqa: E731

    def spin_for(s):
        end = time.monotonic() + s
        while time.monotonic() < end:
            check_alive(procs)
            spin()
    lc = LifecycleClient(node, "follower_controller", spin)
    try:
        assert wait_until(lambda: lc.ready() and {p.name for p in procs}
                          <= set(node.get_node_names()), 30.0, spin=spin,
                          procs=procs)
        assert lc.state() == (UNCONFIGURED, "unconfigured")
        # Unconfigured: nothing commanded; a transition it lacks is
        # refused and the process lives on.
        assert lc.change("activate") is False
        spin_for(0.5)
        assert torques == [] and status == []
        assert lc.change("configure")
        assert lc.state()[0] == INACTIVE
        spin_for(0.5)
        assert torques == []
        assert lc.change("activate")
        assert wait_until(lambda: status and status[-1][1]["readiness"]
                          == st.ENGAGED, 10.0, spin=spin, procs=procs)
        set_parameters_of(node, "twist_player", {"enabled": True}, spin)
        t_drive = time.monotonic()
        # Deactivate while both drive at 0.3 m/s.
        spin_for(1.5)
        assert follower[-1][3] > 0.2
        assert lc.change("deactivate")
        t_off = time.monotonic()
        assert lc.state()[0] == INACTIVE
        assert wait_until(lambda: status[-1][1]["source"]
                          == st.SOURCE_CODE["lifecycle_zero"], 5.0,
                          spin=spin, procs=procs)
        off = [r for t, r in status if t >= t_off]
        assert all(r["lifecycle_state"] == INACTIVE for r in off)
        braking = [r for r in off
                   if r["source"] == st.SOURCE_CODE["lifecycle_brake"]]
        assert braking, "the follower was moving: it must have braked"
        spin_for(0.3)
        # At rest, zero torque last, and quiet since.
        assert torques[-1][1] == [0.0, 0.0]
        n_torques = len(torques)
        spin_for(1.2)
        assert abs(follower[-1][3]) < 0.01 and abs(follower[-1][4]) < 0.02
        assert len(torques) == n_torques
        # Re-activated: engaged within 0.5 s, then holds the band while
        # the leader drives again.
        t_on = time.monotonic()
        assert lc.change("activate")
        assert wait_until(lambda: status[-1][0] >= t_on and status[-1][1][
            "lifecycle_state"] == ACTIVE and status[-1][1]["readiness"]
            == st.ENGAGED and status[-1][1]["source"] == st.SOURCE_CODE["qp"],
            5.0, spin=spin, procs=procs)
        first = next(t for t, r in status if t >= t_on
                     and r["source"] == st.SOURCE_CODE["qp"])
        engage_s = first - t_on
        assert engage_s <= 0.5, engage_s
        spin_for(max(0.0, 8.5 - (time.monotonic() - t_drive)))
        assert leader[-1][1] > 1.0  # the leader drove on
        lead = np.array([(t, x, y) for t, x, y, _, _ in leader])
        t_d, d = [], []
        for t, x, y, _, _ in follower:
            if t < t_on:
                continue
            i = min(np.searchsorted(lead[:, 0], t), len(lead) - 1)
            t_d.append(t - t_on)
            d.append(np.hypot(lead[i, 1] - x, lead[i, 2] - y))
        t_d, d = np.array(t_d), np.array(d)
        # The leader drove on for 0.5 s after the follower was paused: D
        # starts beyond D_max, the follower closes up once active, and
        # holds the band from then on, while the leader drives again.
        assert d[0] > c.d_max
        back = t_d[np.argmax(d <= c.d_max)]
        assert back < 1.5, back
        held = d[t_d >= back]
        assert len(held) > 100
        assert np.all((held >= c.d_min) & (held <= c.d_max)), (
            held.min(), held.max())
        # Deactivate, then cleanup: unconfigured and quiet.
        assert lc.change("deactivate")
        assert wait_until(lambda: status[-1][1]["source"]
                          == st.SOURCE_CODE["lifecycle_zero"], 5.0,
                          spin=spin, procs=procs)
        assert lc.change("cleanup")
        assert lc.state() == (UNCONFIGURED, "unconfigured")
        n_torques, n_status = len(torques), len(status)
        spin_for(0.5)
        assert (len(torques), len(status)) == (n_torques, n_status)
        assert lc.change("deactivate") is False
        check_alive(procs)
    finally:
        stop_all(procs)
        node.destroy_node()
        ex.shutdown()
        rclpy.try_shutdown(context=ctx)
    for p in procs:
        assert p.returncode == 0, (p.name, p.tail())


def test_run_scenario_pauses_and_resumes_the_follower(tmp_path, ws_env):
    import subprocess
    import sys

    from carry_follower.io.bag import BagReader, deserialize

    csv = tmp_path / "drive.csv"
    csv.write_text(DRIVE)
    bag = tmp_path / "bag"
    res = subprocess.run(
        [sys.executable, "-m", "carry_follower.tools.run_scenario",
         "--mode", "realtime", "--leader-twist", str(csv), "--duration",
         "5", "--pause-at", "1.5", "--resume-at", "3.5", "--record",
         str(bag), "--quiet", "--params-file", str(HZ20_FILE)],
        env=ws_env, capture_output=True, text=True,
        timeout=120)
    assert res.returncode == 0, res.stderr
    assert "deactivate the controller: done" in res.stderr
    assert "activate the controller: done" in res.stderr
    rows, torques = [], []
    for topic, typ, t, cdr in BagReader(bag).messages(
            ["/follower_controller/status", "/follower/wheel_torques"]):
        m = deserialize(typ, cdr)
        if topic == "/follower/wheel_torques":
            torques.append((t, list(m.data)))
        else:
            r = st.decode_many(m.layout.dim[0].label, [m.data])
            rows.append((t, {k: float(v[0]) for k, v in r.items()}))
    src = [r["source"] for _, r in rows]
    life = [r["lifecycle_state"] for _, r in rows]
    zero = src.index(st.SOURCE_CODE["lifecycle_zero"])
    first_off = life.index(2)
    assert all(s == st.SOURCE_CODE["lifecycle_brake"]
               for s in src[first_off:zero])
    resumed = next(i for i in range(zero + 1, len(rows)) if life[i] == 3)
    # Quiet while paused: about 2 s without a record, zero torque
    # meanwhile.
    gap_s = (rows[resumed][0] - rows[zero][0]) * 1e-9
    assert 1.5 < gap_s < 2.5, gap_s
    t_zero, t_resumed = rows[zero][0], rows[resumed][0]
    # (each step's torque is logged just before its record: the window
    # opens half-way from the record before the zero one)
    margin = (t_zero - rows[zero - 1][0]) // 2
    paused = [u for t, u in torques
              if t_zero - margin <= t < t_resumed - margin]
    assert paused == [[0.0, 0.0]]  # the final zero, then nothing
    assert src[resumed] == st.SOURCE_CODE["qp"]
    assert rows[resumed][1]["readiness"] == st.ENGAGED
