"""Real time: the controller's readiness, run_scenario waiting for it, the
Fast DDS profile and the latency counters.  Counts and correctness only;
timings are in ``benchmarks/``."""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from carry_follower.control import status as st
from carry_follower.ros.convert import stamp_to_ns
from carry_follower.ros.processes import engaged_log_ns

pytestmark = pytest.mark.ros

from conftest import autogroup_nice, autogroups_enabled, wait_for  # noqa: E402
from test_ros_nodes import Harness  # noqa: E402
from test_orchestrator import run_tool  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


def _diag_messages(h):
    return [(s.message, s.level[0],
             {kv.key: kv.value for kv in s.values})
            for d in h.diags for s in d.status]


def _tick(h, leader=False, follower=False, n=5):
    """Advance the synthetic clock by ``n`` 10 ms ticks, feeding the named
    odometries stamped now."""
    for _ in range(n):
        h.clock(h.t_ns + 10_000_000)
        if leader:
            h.odom("leader", h.t_ns, [1.0, 1.0, math.pi / 2], [0.5, 0.0])
        if follower:
            h.odom("follower", h.t_ns, [1.0, 0.5, math.pi / 2], [0.3, 0.1])
        for _ in range(3):
            h.ex.spin_once(timeout_sec=0.005)


@pytest.fixture
def harness(ros_context):
    h = Harness(ros_context)
    h.clock(h.t_ns)
    yield h
    h.close()


def test_readiness_goes_leader_follower_engaged_and_back(harness):
    h = harness
    # No data: waiting for the leader, a start-up warning, not an error.
    _tick(h, n=6)
    assert wait_for(lambda: h.status, h.ex)
    assert {r["readiness"][0] for r in h.status} == {st.WAITING_FOR_LEADER}
    assert h.status[-1]["level"][0] == st.WARN
    assert h.status[-1]["source"][0] == st.SOURCE_CODE["stale_zero"]
    # The leader alone: waiting for the follower.
    _tick(h, leader=True, n=10)
    assert wait_for(lambda: h.status[-1]["readiness"][0]
                    == st.WAITING_FOR_FOLLOWER, h.ex)
    assert h.status[-1]["level"][0] == st.WARN
    # Both: engaged, the QP runs.
    _tick(h, leader=True, follower=True, n=10)
    assert wait_for(lambda: h.status[-1]["readiness"][0] == st.ENGAGED,
                    h.ex)
    assert h.status[-1]["source"][0] == st.SOURCE_CODE["qp"]
    assert h.ctrl.engaged_once
    # The leader goes quiet for longer than stale_timeout: waiting for the
    # leader again, now an error (data lost while carrying).
    _tick(h, follower=True, n=60)
    assert wait_for(lambda: h.status[-1]["readiness"][0]
                    == st.WAITING_FOR_LEADER, h.ex)
    assert h.status[-1]["level"][0] == st.ERROR
    # Each state reached /diagnostics, in this order, words and key alike.
    assert wait_for(lambda: len(_diag_messages(h)) >= 4, h.ex)
    seen = []
    for msg, _, kv in _diag_messages(h):
        word = kv["readiness"]
        assert msg.startswith(word), (msg, word)
        if not seen or seen[-1] != word:
            seen.append(word)
    assert seen == ["waiting for leader", "waiting for follower", "engaged",
                    "waiting for leader"]


def test_engaged_needs_both_fresh_not_only_present(harness):
    h = harness
    # Both states arrive once, then nothing: engaged only while fresh.
    _tick(h, leader=True, follower=True, n=10)
    assert wait_for(lambda: h.status and h.status[-1]["readiness"][0]
                    == st.ENGAGED, h.ex)
    _tick(h, n=60)  # 0.6 s > stale_timeout 0.5 s
    assert wait_for(lambda: h.status[-1]["readiness"][0]
                    == st.WAITING_FOR_LEADER, h.ex)


def test_readiness_of():
    assert st.readiness_of(False, False) == st.WAITING_FOR_LEADER
    assert st.readiness_of(False, True) == st.WAITING_FOR_LEADER
    assert st.readiness_of(True, False) == st.WAITING_FOR_FOLLOWER
    assert st.readiness_of(True, True) == st.ENGAGED


# -- run_scenario waits for the controller --------------------------------------

@pytest.mark.slow
def test_run_scenario_does_not_drive_before_the_controller_engages(
        tmp_path, ws_env):
    # stale_timeout 0: every state is already stale when the timer looks at
    # it, so the controller never engages; the leader must not be driven.
    params = tmp_path / "never_engage.yaml"
    params.write_text("/**:\n  ros__parameters:\n    stale_timeout: 0.0\n")
    res = run_tool("run_scenario", [
        "--mode", "realtime", "--scenario", "straight", "--quiet",
        "--params-file", params, "--startup-timeout", 5,
        "--log-dir", tmp_path / "logs"], ws_env)
    out = res.stdout + res.stderr
    assert res.returncode == 1, out
    assert "controller: waiting for leader" in out, out
    assert "driving the leader" not in out


def engaged_log_time(log_path) -> float:
    """Wall time [s] of the controller's 'engaged' log line."""
    ns = engaged_log_ns(log_path)
    assert ns is not None, f"no 'engaged' line in {log_path}"
    return ns * 1e-9


# No timing decides this test's outcome, but it waits on wall time for
# most of its 10-15 s: it runs in the wall-clock pass (not marked
# timing_independent), which has that time to spare beside the parallel one.
# With the profile, it reads the recorded realtime drive that
# test_orchestrator's band test on the straight path reads too (conftest).
@pytest.mark.slow
@pytest.mark.parametrize("profile", [True, False])
def test_run_scenario_drives_only_once_engaged(request, tmp_path, ws_env,
                                               profile):
    from carry_follower.io.bag import BagReader, deserialize
    if profile:
        res, d = request.getfixturevalue("realtime_straight_run")
        bag, out, logs = d / "rt.mcap", d / "s.json", d / "logs"
    else:
        bag = tmp_path / "rt.mcap"
        out = tmp_path / "s.json"
        logs = tmp_path / "logs"
        # Fast DDS and rmw defaults, as without the package's profile.
        env = dict(ws_env)
        env.pop("FASTRTPS_DEFAULT_PROFILES_FILE")
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        res = run_tool("run_scenario", [
            "--mode", "realtime", "--scenario", "straight", "--duration", 3,
            "--record", bag, "--summary-json", out, "--quiet",
            "--log-dir", logs, "--no-dds-profile", "--state-rate", 50], env)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "controller engaged" in res.stderr
    assert ("Fast DDS profile" in res.stderr) == profile
    # the lines bench_realtime dates the drive by, each at a line's start
    import bench_realtime
    lines = res.stderr.splitlines()
    for said in (bench_realtime.DRIVE_START, bench_realtime.DRIVE_END):
        assert any(x.startswith(said) for x in lines), (said, res.stderr)
    # said where the CPU latency request can do nothing, and only there
    from carry_follower.ros.realtime import cpuidle_driver
    assert ("no cpuidle driver" in res.stderr) == \
        (cpuidle_driver() == "none"), res.stderr
    engaged_at = engaged_log_time(logs / "follower_controller.log")
    if profile:
        # The controller had its last zero torque acknowledged by the
        # plant and the recorder before they stopped with it: the
        # profile's 0.1 s heartbeat, against Fast DDS's 3 s, with which it
        # waited its whole 2 s at every stop.
        ctrl_log = (logs / "follower_controller.log").read_text()
        assert "not acknowledged" not in ctrl_log, ctrl_log[-2000:]
    drive = [t_ns * 1e-9 for _, type_name, t_ns, cdr in
             BagReader(bag).messages(["/leader/cmd_vel"])
             if deserialize(type_name, cdr).linear.x != 0.0]
    assert drive, "the leader was never driven"
    assert min(drive) > engaged_at
    # The simulators' states: at their state_rate (200 Hz), or at
    # --state-rate (50 Hz here), stamped at their timer's firings on the
    # grid of that period.
    period_ns = 5_000_000 if profile else 20_000_000
    for topic in ("/leader/odom", "/follower/odom"):
        stamps = np.array([stamp_to_ns(deserialize(t, cdr).header.stamp)
                           for _, t, _, cdr in BagReader(bag).messages(
                               [topic])])
        assert len(stamps) > 100, topic
        gaps = np.diff(stamps)
        assert abs(np.median(gaps) - period_ns) < 1_000_000, (topic, gaps)
    s = json.loads(out.read_text())
    assert s["steps"] > 0
    # The latency budget is in the summary, and it is a real run's: the
    # states a step used are older than zero, the counters are counts.
    from carry_follower.analysis.metrics import LATENCY_KEYS
    assert set(LATENCY_KEYS) <= set(s)
    assert s["odom_to_torque_p50_ms"] > 0.0 and s["cycle_latency_p50_ms"] > 0
    # a step is due when its states have come, after they were stamped
    assert s["odom_to_trigger_p50_ms"] > 0.0
    assert s["late_cycles"] >= 0 and s["skipped_cycles"] >= 0
    assert "odom_to_torque_p99_ms" in res.stdout


@pytest.mark.slow
def test_a_realtime_bag_draws_its_latency_budget(request, tmp_path):
    """analyze_bag's figures of a recorded realtime drive include the
    latency budget, whose figures are the summary's."""
    res, d = request.getfixturevalue("realtime_straight_run")
    assert res.returncode == 0, res.stdout + res.stderr
    out = tmp_path / "a.json"
    r = run_tool("analyze_bag", [d / "rt.mcap", "--plots", tmp_path / "p",
                                 "--summary-json", out])
    assert r.returncode == 0, r.stdout + r.stderr
    pngs = [p.name for p in (tmp_path / "p").glob("*_latency.png")]
    assert len(pngs) == 1, r.stdout
    a = json.loads(out.read_text())
    assert 0.0 < a["odom_to_trigger_p50_ms"] < a["odom_to_torque_p50_ms"]


# -- the Fast DDS profile ---------------------------------------------------------

def _process_dds(pid: int) -> tuple[list[str], list[str]]:
    """Fast DDS shared-memory segments mapped by ``pid`` and the local
    addresses (hex ``ADDR:PORT`` of /proc/net/udp) of its UDP sockets."""
    with open(f"/proc/{pid}/maps") as fh:
        shm = sorted({line.split()[-1] for line in fh
                      if "/dev/shm/fastrtps" in line})
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    with open("/proc/net/udp") as fh:
        rows = [line.split() for line in fh.read().splitlines()[1:]]
    return shm, [r[1] for r in rows if r[9] in inodes]


@pytest.mark.timing_independent
def test_profile_is_installed_and_names_what_it_sets(workspace):
    import xml.etree.ElementTree as ET

    from carry_follower.ros.processes import DDS_PROFILE, dds_profile_path
    path = dds_profile_path(workspace)
    assert path == (workspace / "share" / "carry_follower"
                    / DDS_PROFILE).resolve()
    ns = {"f": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
    root = ET.parse(path).getroot()
    part = root.find(".//f:participant", ns)
    assert part.get("is_default_profile") == "true"
    assert part.findtext(".//f:useBuiltinTransports", namespaces=ns) \
        == "false"
    assert root.findtext(".//f:transport_descriptor/f:type",
                         namespaces=ns) == "UDPv4"
    peers = part.findall(".//f:initialPeersList//f:address", ns)
    assert [p.text for p in peers] == ["127.0.0.1"]
    # No port is fixed: ROS_DOMAIN_ID keeps separating domains.
    assert root.find(".//f:port", ns) is None
    # Writers' heartbeat every 0.1 s (acknowledgements, repairs), not 3 s.
    writer = root.find(".//f:data_writer", ns)
    assert writer.get("is_default_profile") == "true"
    hb = writer.find("f:times/f:heartbeatPeriod", ns)
    assert (hb.findtext("f:sec", namespaces=ns),
            hb.findtext("f:nanosec", namespaces=ns)) == ("0", "100000000")


def test_with_dds_profile_sets_what_rmw_needs(tmp_path):
    from carry_follower.ros.processes import with_dds_profile
    env = with_dds_profile({"ROS_DOMAIN_ID": "7", "ROS_STATIC_PEERS": "x",
                            "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"},
                           tmp_path / "p.xml")
    assert env == {"ROS_DOMAIN_ID": "7",
                   "FASTRTPS_DEFAULT_PROFILES_FILE": str(tmp_path / "p.xml"),
                   "ROS_AUTOMATIC_DISCOVERY_RANGE": "SYSTEM_DEFAULT"}


@pytest.mark.slow
@pytest.mark.timing_independent
def test_profile_drops_shared_memory_and_stays_on_loopback(
        workspace, ros_context, tmp_path):
    """A node started with the profile maps no Fast DDS shared memory,
    binds UDP on 127.0.0.1 only, and is still discovered by a participant
    on default settings (this test process) on the same domain; without
    the profile the same node maps shared-memory ports."""
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from carry_follower.ros.processes import (NodeProcess, dds_profile_path,
                                              with_dds_profile,
                                              workspace_env)
    base = workspace_env(workspace)
    envs = {"profile": with_dds_profile(base, dds_profile_path(workspace)),
            "default": base}
    node = Node("probe", context=ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    got = []
    node.create_subscription(Odometry, "leader/odom", got.append, 10)
    seen = {}
    try:
        for name, env in envs.items():
            proc = NodeProcess("leader_sim", "leader_sim", [], env,
                               tmp_path / name)
            try:
                got.clear()
                assert wait_for(lambda: len(got) > 5, ex, 30.0), proc.tail()
                seen[name] = _process_dds(proc.proc.pid)
                if name == "default":
                    # Without the profile the node maps the shared-memory
                    # segments of the peers it matches, some of which may
                    # come after the first samples (once seen in a loaded
                    # run): look again for up to 5 s.
                    def mapped():
                        seen[name] = _process_dds(proc.proc.pid)
                        return bool(seen[name][0])
                    wait_for(mapped, ex, 5.0)
            finally:
                proc.stop()
    finally:
        node.destroy_node()
        ex.shutdown()
    shm, socks = seen["profile"]
    assert shm == [] and socks
    assert all(s.startswith("0100007F:") for s in socks), socks  # 127.0.0.1
    shm, socks = seen["default"]
    assert any("fastrtps_port" in s for s in shm), shm


# -- the latency budget -------------------------------------------------------------

def test_watchdog_counts_late_and_skipped_cycles():
    from carry_follower.control.watchdog import CycleWatchdog
    ms = 1_000_000
    w = CycleWatchdog(50 * ms)
    assert w.fire(1000 * ms, None, 1050 * ms) == 0  # due unknown
    assert w.fire(1050 * ms, 1050 * ms, 1100 * ms) == 0
    assert w.fire(1110 * ms, 1100 * ms, 1150 * ms) == 10 * ms  # 20 %: on time
    assert (w.late_cycles, w.skipped_cycles) == (0, 0)
    assert w.fire(1161 * ms, 1150 * ms, 1200 * ms) == 11 * ms  # late
    assert (w.late_cycles, w.skipped_cycles) == (1, 0)
    # 120 ms late: the instants 1250 and 1300 passed without a firing.
    assert w.fire(1320 * ms, 1200 * ms, 1350 * ms) == 120 * ms
    assert (w.late_cycles, w.skipped_cycles) == (2, 2)
    # Without the next due instant the skipped ones follow from the delay.
    w2 = CycleWatchdog(50 * ms)
    w2.fire(1175 * ms, 1000 * ms, None)
    assert (w2.late_cycles, w2.skipped_cycles) == (1, 3)
    # The clock jumped back (simulation restarted): not a late cycle.
    assert w.fire(10 * ms, 1350 * ms, 60 * ms) == 0
    assert (w.late_cycles, w.skipped_cycles) == (2, 2)
    with pytest.raises(ValueError):
        CycleWatchdog(0)


def _advance(h, t_ns, feed=False):
    """Tick the synthetic clock in 10 ms steps up to ``t_ns`` (feeding both
    odometries stamped at each tick if asked)."""
    while h.t_ns < t_ns:
        h.clock(min(t_ns, h.t_ns + 10_000_000))
        if feed:
            h.fresh_pair()
        for _ in range(3):
            h.ex.spin_once(timeout_sec=0.005)


def _record_at(h, t_ns):
    assert wait_for(lambda: any(int(round(r["stamp_s"][0] * 1e9)) == t_ns
                                for r in h.status), h.ex), \
        f"no step at {t_ns}: {[r['stamp_s'][0] for r in h.status[-3:]]}"
    return next(r for r in h.status
                if int(round(r["stamp_s"][0] * 1e9)) == t_ns)


def test_latency_counters_on_a_synthetic_clock(harness):
    """On simulated time nothing takes time, so every figure is exact: the
    state ages are the clock minus the stamps used, the cycle latency is
    how late the timer fired, and a late cycle is a torque more than T_s
    after the arrival of the newest state it used, or a period without
    a torque."""
    h = harness
    ms = 1_000_000
    _advance(h, h.t_ns + 500 * ms, feed=True)
    assert wait_for(lambda: h.status and h.status[-1]["readiness"][0]
                    == st.ENGAGED, h.ex)
    steps = [int(round(r["stamp_s"][0] * 1e9)) for r in h.status]
    assert all(b - a == 50 * ms for a, b in zip(steps[-5:], steps[-4:]))
    for r in h.status:
        assert r["late_cycles"][0] == 0 and r["skipped_cycles"][0] == 0
    for r in h.status[2:]:
        assert r["cycle_latency_s"][0] == 0.0
    # A delayed state: the follower's newest is 30 ms old, the leader's
    # 10 ms, at the instant D the timer fires.
    d = steps[-1] + 50 * ms
    while d - 30 * ms <= h.t_ns:
        d += 50 * ms
    _advance(h, d - 30 * ms)
    h.odom("follower", h.t_ns, [1.0, 0.5, math.pi / 2], [0.3, 0.1])
    assert wait_for(lambda: h.ctrl.states["follower"][0] == h.t_ns, h.ex)
    _advance(h, d - 10 * ms)
    h.odom("leader", h.t_ns, [1.0, 1.0, math.pi / 2], [0.5, 0.0])
    assert wait_for(lambda: h.ctrl.states["leader"][0] == h.t_ns, h.ex)
    _advance(h, d)
    r = _record_at(h, d)
    assert r["state_age_follower_s"][0] == pytest.approx(0.030, abs=1e-12)
    assert r["state_age_leader_s"][0] == pytest.approx(0.010, abs=1e-12)
    assert r["cycle_latency_s"][0] == 0.0
    assert (r["late_cycles"][0], r["skipped_cycles"][0]) == (0, 0)
    # The timer 20 ms late, its newest state 30 ms old at the torque: the
    # cycle latency says so, and the cycle is not late (within T_s).
    _advance(h, d + 40 * ms, feed=True)
    h.clock(d + 70 * ms)
    r = _record_at(h, d + 70 * ms)
    assert r["cycle_latency_s"][0] == pytest.approx(0.020, abs=1e-12)
    assert (r["late_cycles"][0], r["skipped_cycles"][0]) == (0, 0)
    # States stop at d + 90 ms; the timer due at d + 150 ms fires at
    # d + 210 ms: its torque leaves 120 ms after the newest state came
    # (late), and the period of d + 200 ms had no torque (late, empty).
    _advance(h, d + 90 * ms, feed=True)
    h.clock(d + 100 * ms)
    _record_at(h, d + 100 * ms)
    h.clock(d + 210 * ms)
    r = _record_at(h, d + 210 * ms)
    assert r["cycle_latency_s"][0] == pytest.approx(0.060, abs=1e-12)
    assert (r["late_cycles"][0], r["skipped_cycles"][0]) == (2, 1)
    _advance(h, d + 250 * ms, feed=True)
    r = _record_at(h, d + 250 * ms)
    assert r["cycle_latency_s"][0] == 0.0
    assert (r["late_cycles"][0], r["skipped_cycles"][0]) == (2, 1)
    # The counters reach /diagnostics.
    _advance(h, d + 800 * ms, feed=True)
    assert wait_for(lambda: any(
        kv["late_cycles"] == "2" and kv["skipped_cycles"] == "1"
        for _, _, kv in _diag_messages(h)), h.ex)


def test_reaction_watchdog():
    from carry_follower.control.watchdog import ReactionWatchdog
    ms = 1_000_000
    w = ReactionWatchdog(10 * ms)
    assert not w.torque(100 * ms, 95 * ms)        # 5 ms after its state
    assert not w.torque(110 * ms, 100 * ms)       # exactly T_s: on time
    assert w.torque(121 * ms, 110 * ms)           # 11 ms: late
    assert (w.late_cycles, w.skipped_cycles) == (1, 0)
    # 40 ms to the next torque: the three periods between had none
    assert not w.torque(161 * ms, 158 * ms)
    assert (w.late_cycles, w.skipped_cycles) == (4, 3)
    # a break in engagement is not empty periods
    w.pause()
    assert not w.torque(900 * ms, 899 * ms)
    assert (w.late_cycles, w.skipped_cycles) == (4, 3)
    with pytest.raises(ValueError):
        ReactionWatchdog(0)


def test_latency_summary_from_status_records():
    """Hand-made status records through RunData: the summary's latency
    figures are those of the engaged steps only."""
    import numpy as np

    from carry_follower.analysis.rundata import RunData
    from carry_follower.analysis.metrics import LATENCY_KEYS
    data = RunData()
    t0 = 10**9
    for k in range(201):  # 1 s of sub-steps at 5 ms
        t = t0 + k * 5_000_000
        data.add_odom("leader", t, [1.0, 1.0 + 1e-3 * k, 0.0], [0.2, 0.0])
        data.add_odom("follower", t, [1.0, 0.5 + 1e-3 * k, 0.0], [0.2, 0.0])
    ages_f = [0.001 * (k % 5) for k in range(20)]
    for k in range(20):
        rec = {"stamp_s": (t0 + k * 50_000_000) * 1e-9, "distance": 0.5,
               "d_min": 0.4, "d_des": 0.5, "d_max": 0.6,
               "readiness": 0 if k < 3 else 2, "qp_success": 1.0,
               "state_age_leader_s": 9.0 if k < 3 else 0.002,
               "state_age_follower_s": ages_f[k],
               "cycle_latency_s": 0.5 if k < 3 else 0.001 * (k == 10) * 30,
               # 4 late cycles during start-up, 1 once engaged (step 10)
               "late_cycles": 4 + (k >= 10), "skipped_cycles": 2 * (k >= 10)}
        data.add_status(st.STATUS_LABEL, st.encode(rec))
    s = data.summary()
    assert set(LATENCY_KEYS) <= set(s)
    eng_f = np.array(ages_f[3:]) * 1e3
    o2t = np.maximum(2.0, eng_f)
    assert s["odom_to_torque_p99_ms"] == pytest.approx(np.percentile(o2t, 99))
    assert s["odom_to_torque_p50_ms"] == pytest.approx(np.median(o2t))
    assert s["state_age_leader_p99_ms"] == pytest.approx(2.0)
    assert s["state_age_follower_p99_ms"] == pytest.approx(
        np.percentile(eng_f, 99))
    assert s["cycle_latency_max_ms"] == pytest.approx(30.0)
    assert s["cycle_latency_p50_ms"] == 0.0
    # odometry->trigger is each step's odometry->torque less its cycle
    cyc = np.array([0.001 * (k == 10) * 30 for k in range(3, 20)]) * 1e3
    assert s["odom_to_trigger_p99_ms"] == pytest.approx(
        np.percentile(o2t - cyc, 99))
    assert s["odom_to_trigger_p50_ms"] == pytest.approx(
        np.median(o2t - cyc))
    assert (s["late_cycles"], s["skipped_cycles"]) == (1, 2)


@pytest.mark.slow
@pytest.mark.timing_independent
def test_node_process_can_run_at_lower_priority(workspace, tmp_path):
    from carry_follower.ros.processes import NodeProcess, workspace_env
    env = workspace_env(workspace)
    base = os.getpriority(os.PRIO_PROCESS, 0)
    procs = [NodeProcess("twist_player", "twist_player",
                         ["-p", "enabled:=false"], env, tmp_path, nice=n)
             for n in (0, 7)]
    try:
        nices = [os.getpriority(os.PRIO_PROCESS, p.proc.pid) for p in procs]
        groups = [autogroup_nice(p.proc.pid) for p in procs]
    finally:
        for p in procs:
            p.stop()
    assert nices == [base, min(19, base + 7)]
    if autogroups_enabled():
        # each in a session of its own, so in an autogroup of its own (this
        # process may be in none: in init's session its file is empty); the
        # group carries the node's nice where that is above 0 (a new group
        # starts at 0, and raising priority is not ours to do)
        assert groups == [max(0, n) for n in nices]
    else:
        assert groups == [None, None]


def test_lower_priority_tries_the_autogroup_write_again_on_eagain(
        monkeypatch):
    """Without CAP_SYS_ADMIN the kernel takes one autogroup write per
    100 ms machine-wide: a node started right after another still gets its
    group's nice."""
    import errno
    from carry_follower.ros import processes, realtime
    written, answers = [], [errno.EAGAIN, errno.EAGAIN, None]

    class FakeFile:
        def __init__(self, path, mode):
            self.path = path

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def write(self, text):
            err = answers.pop(0)
            if err is not None:
                raise OSError(err, os.strerror(err))
            written.append((self.path, text))

    # the write is realtime.write_autogroup_nice's, which set_nice uses too
    monkeypatch.setattr(realtime, "open", FakeFile, raising=False)
    monkeypatch.setattr(processes.os, "setpriority", lambda *a: None)
    slept = []
    monkeypatch.setattr(realtime.time, "sleep", slept.append)
    processes.lower_priority(4242, 12)
    assert written == [("/proc/4242/autogroup", "12")]
    assert slept == [realtime.AUTOGROUP_RETRY_S] * 2
    # a refusal other than EAGAIN (no autogroups, not ours) ends the tries
    answers[:] = [errno.EPERM, None]
    processes.lower_priority(4242, 3)
    assert len(answers) == 1 and len(written) == 1


def test_engaged_log_time_reads_rcutils_console_lines(tmp_path):
    log = tmp_path / "c.log"
    log.write_text(
        "[WARN] [1797545051.900000000] [follower_controller]: waiting\n"
        "[INFO] [1797545052.1062] [follower_controller]: engaged: leader "
        "and follower states fresh\n"
        "[INFO] [1797545053.000000000] [follower_controller]: engaged: "
        "a second time\n")
    assert engaged_log_ns(log) == 1797545052_106200000
    log.write_text("[INFO] [1797545052.5] [x]: not engaged yet\n")
    assert engaged_log_ns(log) is None
    assert engaged_log_ns(tmp_path / "missing.log") is None


def test_state_rate_is_a_realtime_rate_of_hz(capsys):
    """``run_scenario --state-rate``: a finite rate >= 0, and only for the
    free-running simulators (lockstep publishes every sub-step)."""
    from carry_follower.tools import run_scenario
    parser = run_scenario.build_parser()
    assert parser.parse_args(["--state-rate", "200"]).state_rate == 200.0
    assert parser.parse_args([]).state_rate is None
    for bad in ("-1", "nan", "inf", "fast"):
        with pytest.raises(SystemExit):
            parser.parse_args(["--state-rate", bad])
        assert "a state rate is" in capsys.readouterr().err
    assert run_scenario.main(["--mode", "lockstep", "--scenario", "straight",
                              "--state-rate", "200"]) == 2
    assert "--mode realtime" in capsys.readouterr().err
