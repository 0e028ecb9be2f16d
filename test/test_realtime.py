"""Real time: the controller's readiness, run_scenario waiting for it, the
Fast DDS profile and the latency counters.  Counts and correctness only;
timings are in ``benchmarks/``."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import pytest

from carry_follower import status as st

pytestmark = pytest.mark.ros

from conftest import wait_for  # noqa: E402
from test_ros_nodes import Harness  # noqa: E402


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

def run_tool(tool, args, env, timeout=300):
    return subprocess.run([sys.executable, "-m", f"carry_follower.tools.{tool}",
                           *map(str, args)], env=env, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.slow
def test_run_scenario_does_not_drive_before_the_controller_engages(
        tmp_path, ws_env):
    # stale_timeout 0: every state is already stale when the timer looks at
    # it, so the controller never engages; the leader must not be driven.
    params = tmp_path / "never_engage.yaml"
    params.write_text("/**:\n  ros__parameters:\n    stale_timeout: 0.0\n")
    res = run_tool("run_scenario", [
        "--mode", "realtime", "--scenario", "straight", "--quiet",
        "--params-file", params, "--startup-timeout", 6,
        "--log-dir", tmp_path / "logs"], ws_env)
    out = res.stdout + res.stderr
    assert res.returncode == 1, out
    assert "controller: waiting for leader" in out, out
    assert "driving the leader" not in out


def engaged_log_time(log_path) -> float:
    """Wall time [s] of the controller's 'engaged' log line (rcutils'
    default format: ``[INFO] [<sec.nsec>] [name]: message``)."""
    with open(log_path, errors="replace") as fh:
        lines = fh.read().splitlines()
    for line in lines:
        if "]: engaged" in line:
            return float(line.split("[")[2].split("]")[0])
    raise AssertionError(f"no 'engaged' line in {log_path}")


@pytest.mark.slow
def test_run_scenario_drives_only_once_engaged(tmp_path, ws_env):
    from carry_follower.bag import BagReader, deserialize
    bag = tmp_path / "rt.mcap"
    out = tmp_path / "s.json"
    logs = tmp_path / "logs"
    res = run_tool("run_scenario", [
        "--mode", "realtime", "--scenario", "straight", "--duration", 3,
        "--record", bag, "--summary-json", out, "--quiet",
        "--log-dir", logs], ws_env)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "controller engaged" in res.stderr
    engaged_at = engaged_log_time(logs / "follower_controller.log")
    drive = [t_ns * 1e-9 for _, type_name, t_ns, cdr in
             BagReader(bag).messages(["/leader/cmd_vel"])
             if deserialize(type_name, cdr).linear.x != 0.0]
    assert drive, "the leader was never driven"
    assert min(drive) > engaged_at
    s = json.loads(out.read_text())
    assert s["steps"] > 0
