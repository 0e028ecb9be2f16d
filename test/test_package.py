"""The ament package: colcon build into a temporary workspace, executables
resolved as ros2run resolves them, nodes as separate processes."""

from __future__ import annotations

import math
import subprocess

import pytest

from carry_follower.ros.processes import (NodeProcess, dds_profile_path,
                                          resolve_executable,
                                          with_dds_profile,
                                          set_parameters_of, stop_all,
                                          wait_until, workspace_env)

pytestmark = [pytest.mark.ros, pytest.mark.slow]

EXECUTABLES = ["leader_sim", "follower_sim", "follower_controller",
               "twist_player", "recorder", "run_scenario", "analyze_bag",
               "replay_bag", "teleop_keyboard", "reproduce", "lifecycle",
               "live_view", "carry_guard"]


def test_package_xml_is_valid_format_3():
    from catkin_pkg.package import parse_package
    pkg = parse_package("package.xml")
    assert pkg.name == "carry_follower" and pkg.package_format == 3
    assert pkg.get_build_type() == "ament_python"
    deps = {d.name for d in pkg.exec_depends}
    assert {"rclpy", "nav_msgs", "geometry_msgs", "std_msgs", "sensor_msgs",
            "diagnostic_msgs", "rosgraph_msgs"} <= deps


@pytest.mark.timing_independent
def test_colcon_installs_the_ament_layout(workspace):
    assert (workspace / "share/ament_index/resource_index/packages"
            / "carry_follower").is_file()
    assert (workspace / "share/carry_follower/package.xml").is_file()
    for cfg in ("carry_follower.yaml", "scenarios.yaml"):
        assert (workspace / "share/carry_follower/config" / cfg).is_file()
    env = workspace_env(workspace)
    for exe in EXECUTABLES:
        path = resolve_executable(exe, env)
        assert path == workspace / "lib/carry_follower" / exe


def _probe(ctx):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    node = Node("probe", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    return node, ex


@pytest.mark.timing_independent
def test_installed_nodes_start_and_publish(workspace, ros_context, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    env = workspace_env(workspace)
    params = workspace / "share/carry_follower/config/carry_follower.yaml"
    procs = [NodeProcess(n, n, ["--params-file", str(params)], env,
                         tmp_path / "logs")
             for n in ("leader_sim", "follower_controller")]
    node, ex = _probe(ros_context)
    odoms, diags = [], []
    node.create_subscription(Odometry, "leader/odom", odoms.append, 100)
    node.create_subscription(DiagnosticArray, "/diagnostics", diags.append,
                             100)
    try:
        def with_leader():
            # a diagnostics message sent once the controller holds leader
            # states (discovery between the two processes takes a while)
            return [d for d in diags if any(
                kv.key == "received_leader" and kv.value not in ("", "0")
                for kv in d.status[0].values)]
        seen = wait_until(lambda: odoms and with_leader(), 20.0,
                          spin=lambda: ex.spin_once(timeout_sec=0.05),
                          procs=procs)
        assert seen, (len(odoms), [d.status[0].message for d in diags],
                      [p.tail() for p in procs])
        # Leader data, no follower state: the controller waits for the
        # follower (a start-up warning; losing data once engaged is an
        # error, tested in-process).
        last = with_leader()[-1].status[0]
        assert last.message.startswith("waiting for follower")
        assert last.level == b"\x01", (last.level, last.message,
                                       [(d.status[0].hardware_id,
                                         d.status[0].message)
                                        for d in diags])
        assert odoms[-1].header.frame_id == "odom"
    finally:
        stop_all(procs)
        node.destroy_node()
        ex.shutdown()
    # SIGINT is a clean shutdown.
    assert [p.returncode for p in procs] == [0, 0], [p.tail() for p in procs]


@pytest.mark.timing_independent
def test_bad_parameter_exits_with_message(workspace):
    env = workspace_env(workspace)
    exe = resolve_executable("follower_controller", env)
    res = subprocess.run([str(exe), "--ros-args", "-p",
                          "controller.d_min:=0.7"], env=env,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert "controller.d_min" in res.stderr and "0.7" in res.stderr


def test_three_node_processes_on_wall_time_keep_the_band(workspace,
                                                         ros_context,
                                                         tmp_path):
    """leader, plant and controller as separate processes on wall time; the
    leader is driven over leader/cmd_vel by a separate Twist publisher
    process once the follower loop is up."""
    from nav_msgs.msg import Odometry
    from std_msgs.msg import Float64MultiArray

    from carry_follower.control import status as st
    env = with_dds_profile(workspace_env(workspace),
                           dds_profile_path(workspace))
    logs = tmp_path / "logs"
    procs = [NodeProcess(n, n, [], env, logs)
             for n in ("leader_sim", "follower_sim", "follower_controller")]
    # The Twist publisher starts with the others, paused (no process joins
    # the graph during the drive), and is enabled once all are connected.
    procs.append(NodeProcess("twist_player", "twist_player",
                             ["-p", "scenario:=straight",
                              "-p", "enabled:=false"], env, logs))
    node, ex = _probe(ros_context)
    lead, foll, status = {}, {}, []
    # O(1) work per message: this process must not starve the nodes.
    latest = {"y": -math.inf, "stamp": 0}

    def keep(store, track=False):
        def cb(m):
            stamp = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
            p = m.pose.pose.position
            store[stamp] = (p.x, p.y)
            if track:
                latest["y"] = max(latest["y"], p.y)
                latest["stamp"] = max(latest["stamp"], stamp)
        return cb
    node.create_subscription(Odometry, "leader/odom", keep(lead, True),
                             1000)
    node.create_subscription(Odometry, "follower/odom", keep(foll), 1000)
    node.create_subscription(
        Float64MultiArray, "follower_controller/status",
        lambda m: status.append(st.decode_many(m.layout.dim[0].label,
                                               [m.data])), 1000)
    spin = lambda: ex.spin_once(timeout_sec=0.02)  # noqa: E731
    try:
        # Up and connected: the controller steps on fresh data from both.
        assert wait_until(lambda: status and status[-1]["source"][0]
                          == st.SOURCE_CODE["qp"], 30.0, spin=spin,
                          procs=procs), [p.tail() for p in procs]
        lead.clear()
        foll.clear()
        set_parameters_of(node, "twist_player", {"enabled": True}, spin)
        assert wait_until(lambda: latest["y"] > 1.2, 20.0, spin=spin,
                          procs=procs)
        t_end = latest["stamp"] + 6_000_000_000
        assert wait_until(lambda: latest["stamp"] >= t_end, 30.0,
                          spin=spin, procs=procs)
    finally:
        stop_all(procs)
        node.destroy_node()
        ex.shutdown()
    # D from the two odometries (each sim stamps with its own clock: pair
    # each follower sample with the nearest leader sample in time).
    ls = sorted(lead)
    import bisect
    d = []
    for t, (fx, fy) in sorted(foll.items()):
        i = bisect.bisect_left(ls, t)
        cands = [ls[j] for j in (i - 1, i) if 0 <= j < len(ls)]
        tl = min(cands, key=lambda c: abs(c - t))
        if abs(tl - t) < 20_000_000:
            lx, ly = lead[tl]
            d.append(math.hypot(lx - fx, ly - fy))
    assert len(d) > 200
    pts = [lead[t] for t in ls]
    travelled = sum(math.dist(a, b) for a, b in zip(pts, pts[1:]))
    assert travelled > 2.0  # the leader really drove (6 s at up to 0.5 m/s)
    assert 0.4 <= min(d) and max(d) <= 0.6, _explain(d, lead, foll, status)


def _explain(d, lead, foll, status):
    """What the controller saw around the worst sample (for a failure)."""
    def gaps(stamps):
        s = sorted(stamps)
        return max((b - a) * 1e-9 for a, b in zip(s, s[1:])) if len(s) > 1 \
            else 0.0
    rows = [(r["stamp_s"][0], r["distance"][0], int(r["source"][0]),
             int(r["level"][0]), r["v"][0], r["v_ref"][0], r["v_max"][0])
            for r in status]
    worst = min(rows, key=lambda r: r[1]) if rows else None
    near = [r for r in rows if worst and abs(r[0] - worst[0]) < 0.4]
    return (f"D in [{min(d):.3f}, {max(d):.3f}]; largest gaps [s]: leader "
            f"odom {gaps(lead):.3f}, follower odom {gaps(foll):.3f}, "
            f"controller steps {gaps([r[0] * 1e9 for r in rows]):.3f}; "
            f"status near the worst (t, D, source, level, v, v_ref, v_max): "
            + "; ".join("(%.3f %.3f %d %d %.2f %.2f %.2f)" % r for r in near))
