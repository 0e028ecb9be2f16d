"""run_scenario, the bags it records, analyze_bag, replay and teleop, each
as a user runs them: as processes, with real signals and exit codes."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from carry_follower.analysis.metrics import TIMING_KEYS
from carry_follower.params import load_config
from carry_follower.simulation.scenarios import load_scenario
from carry_follower.simulation.sim import simulate

from conftest import REALTIME_STRAIGHT_S, autogroup_nice, compiled_env
from domains import next_domain_id

pytestmark = [pytest.mark.ros, pytest.mark.slow]

METRIC_KEYS = ("d_min", "d_max", "violations", "time_outside_band_s",
               "d_rms_error", "steps", "solver_failures", "fallbacks",
               "slack_max")


def run_tool(tool, args, env=None, timeout=300):
    """``python -m carry_follower.tools.TOOL ARGS`` to its end, as
    ``subprocess.run`` with output captured; past ``timeout`` it is stopped
    as :func:`reap` stops it (its nodes too) and TimeoutExpired raised."""
    proc = subprocess.Popen(
        [sys.executable, "-m", f"carry_follower.tools.{tool}",
         *map(str, args)], env=env or os.environ.copy(),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:     # timed out, or interrupted (Ctrl-C)
            reap(proc)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def start_tool(tool, args, env):
    return subprocess.Popen(
        [sys.executable, "-m", f"carry_follower.tools.{tool}",
         *map(str, args)], env=env, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)


def reap(proc):
    """Stop if still running and close the pipes: SIGINT first (a tool's
    own clean stop, its nodes' too), SIGKILL after 20 s, and then the node
    processes it started, which are in sessions of their own and would
    otherwise run on, loading the machine for every later test."""
    if proc.poll() is None:
        children = _child_pids(proc.pid)
        proc.send_signal(signal.SIGINT)
        try:
            try:
                proc.communicate(timeout=20)
            except ValueError:  # already communicated: pipes closed
                proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
        for pid in children:
            try:
                if b"carry_follower" in Path(
                        f"/proc/{pid}/cmdline").read_bytes():
                    os.kill(pid, signal.SIGKILL)
            except (OSError, ProcessLookupError):
                pass    # gone (stopped by the tool's own SIGINT)
    try:
        proc.communicate(timeout=30)
    except ValueError:  # already communicated: pipes closed
        pass
    for pipe in (proc.stdout, proc.stderr):
        if pipe is not None and not pipe.closed:
            pipe.close()


def read_until(proc, needle, timeout=60.0):
    """Read the process output until a line contains ``needle``."""
    out = []
    deadline = time.monotonic() + timeout
    os.set_blocking(proc.stdout.fileno(), False)
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if line:
            out.append(line)
            if needle in line:
                return "".join(out)
        elif proc.poll() is not None:
            break
        else:
            time.sleep(0.05)
    raise AssertionError(f"'{needle}' not seen; output:\n{''.join(out)}")


def rosbags_messages(bag):
    """Every message of a bag through the independent ``rosbags`` reader."""
    from rosbags.highlevel import AnyReader
    out = []
    with AnyReader([Path(bag)]) as reader:
        for conn, t, raw in reader.messages():
            out.append((conn.topic, conn.msgtype, t,
                        reader.deserialize(raw, conn.msgtype)))
    return out


# -- both modes on the paper's scenarios ---------------------------------------

#: The recorded run below is this one (the default band): its summary
#: serves both.
RECORDED = ("straight", 0.4, 0.6)


#: Through the nodes in lockstep, two of the paper's four: the recorded
#: run (straight, the default band) and the circle on the tight band.
#: Lockstep equals the core simulator on every metric, so the other two
#: are the core's (test_predictive holds all four at the default); each
#: run here costs some 8 s of CPU.
LOCKSTEP_PAPER = [RECORDED, ("circle", 0.45, 0.55)]


@pytest.mark.parametrize("scenario, dmin, dmax", LOCKSTEP_PAPER)
def test_lockstep_paper_scenarios_hold_the_band(tmp_path, domain_id, request,
                                                scenario, dmin, dmax):
    if (scenario, dmin, dmax) == RECORDED:
        s = json.loads((request.getfixturevalue("lockstep_bag")
                        / "run.json").read_text())
        assert s["scenario"] == scenario and s["band"] == [dmin, dmax]
    else:
        out = tmp_path / "s.json"
        res = run_tool("run_scenario", ["--mode", "lockstep", "--scenario",
                                        scenario, "--dmin", dmin, "--dmax",
                                        dmax, "--summary-json", out,
                                        "--quiet"])
        assert res.returncode == 0, res.stderr
        s = json.loads(out.read_text())
    assert s["mode"] == "lockstep"
    assert s["violations"] == 0 and s["solver_failures"] == 0
    assert dmin <= s["d_min"] and s["d_max"] <= dmax
    # Lockstep equals the core simulator on every metric (both with the
    # carry guard on the leader's command).
    cfg = load_config(overrides={"controller.d_min": dmin,
                                 "controller.d_max": dmax})
    core = simulate(cfg, load_scenario(scenario), guard=True).summary()
    for k in METRIC_KEYS:
        assert s[k] == pytest.approx(core[k], rel=1e-9, abs=1e-12), k


#: Wall-clock drives of the realtime test [s]: the start from rest (the
#: largest D of every paper run, 0.14 s in) and the first manoeuvre (the
#: straight path's first corner, 4-5.5 s; the circle's change of sense at
#: 6.3 s).  The rest of each drive repeats these on the same timing path;
#: the whole drives run through the same nodes in lockstep above.
REALTIME_DRIVE_S = {"straight": REALTIME_STRAIGHT_S, "circle": 7.0}


#: On wall time, the same two: the recorded straight run on the default
#: band (test_realtime reads it too) and the circle on the tight one.  A
#: realtime run costs more than a core for its length (six node
#: processes), beside the parallel pass.
REALTIME_PAPER = LOCKSTEP_PAPER


@pytest.mark.parametrize("scenario, dmin, dmax", REALTIME_PAPER)
def test_realtime_paper_scenarios_hold_the_band(request, tmp_path, ws_env,
                                                scenario, dmin, dmax):
    duration = REALTIME_DRIVE_S[scenario]
    assert duration < load_scenario(scenario).duration
    if (scenario, dmin, dmax) == ("straight", 0.4, 0.6):
        # The recorded run test_realtime reads too (conftest).
        res, d = request.getfixturevalue("realtime_straight_run")
        out = d / "s.json"
    else:
        out = tmp_path / "s.json"
        res = run_tool("run_scenario", [
            "--mode", "realtime", "--scenario", scenario, "--dmin", dmin,
            "--dmax", dmax, "--duration", duration, "--summary-json", out,
            "--quiet", "--log-dir", tmp_path / "logs"],
            env=compiled_env(ws_env))
    assert res.returncode == 0, res.stdout + res.stderr
    s = json.loads(out.read_text())
    assert s["mode"] == "realtime"
    # the controller as users run it: the compiled step
    log = (out.parent / "logs" / "follower_controller.log").read_text()
    assert "compiled_step: the step's array work runs as compiled" in log
    assert s["steps"] > 0.8 * duration / 0.05
    assert s["violations"] == 0, s
    assert s["solver_failures"] == 0


# -- the bag ---------------------------------------------------------------------

#: The tests on the recorded run share one recording: ``make test`` sends a
#: module's tests to one xdist worker (``--dist loadfile``).


@pytest.fixture(scope="module")
def lockstep_bag(tmp_path_factory):
    d = tmp_path_factory.mktemp("lockstep")
    env = os.environ.copy()
    env["ROS_DOMAIN_ID"] = str(next_domain_id())
    res = run_tool("run_scenario", ["--scenario", "straight", "--record",
                                    d / "bag", "--summary-json",
                                    d / "run.json", "--quiet"], env=env)
    assert res.returncode == 0, res.stderr
    return d


def test_bag_holds_every_message_for_an_independent_reader(lockstep_bag):
    bag = lockstep_bag / "bag"
    assert (bag / "metadata.yaml").is_file()
    msgs = rosbags_messages(bag)
    by_topic = {}
    for topic, msgtype, t, msg in msgs:
        by_topic.setdefault(topic, []).append((msgtype, t, msg))
    cfg = load_config()
    steps = round(16.0 / cfg.controller.ts)   # 16 s: 1600 at the default
    ticks = steps + 1  # plus the final instant
    states = 1 + steps * cfg.sim.substeps
    expected = {
        "/clock": ticks, "/leader/odom": states,
        "/follower/odom": states, "/leader/twist": states,
        "/follower/joint_states": states,
        # + the stop command the guard leaves the leader with at shutdown
        "/leader/cmd_vel": ticks + 1, "/leader/cmd_vel_in": ticks + 1,
        "/follower_controller/status": ticks,
        "/follower/wheel_torques": ticks + 1,  # + the shutdown zero torque
    }
    for topic, n in expected.items():
        assert len(by_topic[topic]) == n, topic
    assert by_topic["/diagnostics"]
    assert by_topic["/leader/odom"][0][0] == "nav_msgs/msg/Odometry"
    # Content: the recorded leader ends where the core simulator's does
    # (the run's, with the carry guard on the leader's command).
    trace = simulate(cfg, load_scenario("straight"), guard=True)
    last = by_topic["/leader/odom"][-1][2]
    assert last.header.stamp.sec == 16 and last.header.stamp.nanosec == 0
    np.testing.assert_allclose(
        [last.pose.pose.position.x, last.pose.pose.position.y],
        trace.leader_xy_sub[-1], atol=1e-12)
    # Every follower odometry sample is the core's sub-step state.
    fx = np.array([[m.pose.pose.position.x, m.pose.pose.position.y]
                   for _, _, m in by_topic["/follower/odom"]])
    np.testing.assert_allclose(fx, np.array(trace.follower_xy_sub),
                               atol=1e-12)
    # The last torque is the shutdown zero.
    assert list(by_topic["/follower/wheel_torques"][-1][2].data) == [0, 0]
    # Log times are simulated time, in order.
    times = [t for _, _, t, _ in msgs]
    assert times == sorted(times) and 0 <= times[0] and \
        times[-1] <= 17 * 10**9


def test_analyze_bag_equals_the_runs_own_summary(lockstep_bag, tmp_path):
    out = tmp_path / "a.json"
    res = run_tool("analyze_bag", [lockstep_bag / "bag", "--summary-json",
                                   out, "--plots", tmp_path / "plots"])
    assert res.returncode == 0, res.stderr
    a = json.loads(out.read_text())
    run = json.loads((lockstep_bag / "run.json").read_text())
    for k in METRIC_KEYS + TIMING_KEYS + ("band", "d_des", "intent_used",
                                          "intent_fallbacks", "intent_steps"):
        assert a[k] == run[k], k
    # The leader's command as intent on every step but the first: at t = 0
    # the carry guard (on by default) has released no command yet, and the
    # core simulator with the guard counts that one fallback too.  In
    # lockstep a command reaches the step it belongs to: no step is taken
    # on a changed command (intent_step_change is for free-running).
    assert (run["intent_used"], run["intent_fallbacks"],
            run["intent_steps"]) == (run["steps"] - 1, 1, 0)
    pngs = sorted(p.name for p in (tmp_path / "plots").glob("*.png"))
    assert "bag_distance.png" in pngs and "bag_path.png" in pngs
    # no time passed during a lockstep step: no latency budget to draw
    assert not any(p.endswith("_latency.png") for p in pngs), pngs


def test_analyze_bag_compares_several_bags(lockstep_bag, tmp_path):
    other = tmp_path / "baseline.mcap"
    env = os.environ.copy()
    env["ROS_DOMAIN_ID"] = str(next_domain_id())
    # (a second run to set beside the first: 3 s of it compare as well)
    res = run_tool("run_scenario", ["--scenario", "straight", "--baseline",
                                    "--dmin", 0.45, "--dmax", 0.55,
                                    "--duration", 3, "--record", other,
                                    "--quiet"], env=env)
    assert res.returncode == 0, res.stderr
    res = run_tool("analyze_bag", [lockstep_bag / "bag", other, "--plots",
                                   tmp_path / "cmp"])
    assert res.returncode == 0, res.stderr
    assert "baseline.mcap" in res.stdout and "violations" in res.stdout
    assert (tmp_path / "cmp" / "comparison.png").is_file()


def test_replaying_a_runs_leader_reproduces_its_trace(lockstep_bag, tmp_path):
    from carry_follower.tools.analyze_bag import load_run
    env = os.environ.copy()
    env["ROS_DOMAIN_ID"] = str(next_domain_id())
    # The first 5 s of it (the start from rest and the first corner's
    # approach): the replay is the same code at every step after.
    res = run_tool("run_scenario", ["--leader-from-bag", lockstep_bag / "bag",
                                    "--duration", 5,
                                    "--record", tmp_path / "replayed",
                                    "--quiet"], env=env)
    assert res.returncode == 0, res.stderr
    a = load_run(lockstep_bag / "bag").arrays()
    b = load_run(tmp_path / "replayed").arrays()
    ts = load_config().controller.ts
    assert len(a["distance"]) == round(16.0 / ts)
    n = len(b["distance"])
    assert n == round(5.0 / ts)
    np.testing.assert_allclose(b["distance"], a["distance"][:n], atol=1e-9)
    m = len(b["d_sub"])
    assert m >= n
    np.testing.assert_allclose(b["d_sub"], a["d_sub"][:m], atol=1e-9)


def test_replay_bag_republishes_with_timing(lockstep_bag, ros_context):
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    got = []
    node = Node("listener", context=ros_context)
    node.create_subscription(Odometry, "leader/odom", got.append, 5000)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    # --depth: a history that holds the whole topic (3201 messages), so
    # that a starved listener cannot lose any (at the default 1000 one run
    # of the suite lost 1 at this rate, 1600 messages/s).
    proc = start_tool("replay_bag", [lockstep_bag / "bag", "--topics",
                                     "/leader/odom", "--rate", 8.0,
                                     "--wait-for-subscribers", 30,
                                     "--depth", 4000],
                      os.environ.copy())
    try:
        t0 = time.monotonic()
        while proc.poll() is None and time.monotonic() - t0 < 60:
            ex.spin_once(timeout_sec=0.02)
        wall = time.monotonic() - t0
        # What arrived before the player exited may still wait in the
        # reader's queue (one callback per spin_once, the worker maybe
        # starved): take it until a spin finds nothing, 0.5 s after the
        # last message.  (This loop used to test the 0.5 s before it spun:
        # a worker starved that long right after a message left the rest
        # in the queue.)
        from carry_follower.ros.spin import spin_until_quiet
        spin_until_quiet(lambda: ex.spin_once(timeout_sec=0.02),
                         lambda: len(got), 0.5,
                         max(0.0, 90 - (time.monotonic() - t0)))
    finally:
        reap(proc)
        node.destroy_node()
        ex.shutdown()
    assert proc.returncode == 0
    # 16 s of recording at 8x: at least 2 s of wall time.
    assert wall >= 2.0
    # Played once the listener was matched: every message arrives, in
    # order (16 s of odometry at 200 Hz, and the one at t = 0).
    assert len(got) == 3201, len(got)
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
              for m in got]
    assert stamps == sorted(stamps) and stamps[-1] == 16 * 10**9


@pytest.mark.parametrize("option, value, err", [
    ("--rate", "0", "--rate 0.0: must be > 0"),
    ("--wait-for-subscribers", "-1", "--wait-for-subscribers -1.0: must be >= 0"),
    ("--depth", "0", "--depth 0: must be >= 1"),
])
def test_replay_bag_refuses_bad_options(tmp_path, option, value, err,
                                        capsys):
    # refused before the bag is opened: no bag needed
    from carry_follower.tools import replay_bag
    assert replay_bag.main([str(tmp_path / "no_bag"), option, value]) == 2
    assert err in capsys.readouterr().err


# -- teleop, crash and Ctrl-C ---------------------------------------------------

#: The plumbing tests below (teleop, a crash, Ctrl-C) run the 20 Hz
#: follower: the same nodes and tools at a fifth of the default's control
#: steps (the band tests above run the default).
HZ20 = ["--params-file",
        Path(__file__).resolve().parents[1] / "config" / "20hz.yaml"]


def test_teleop_drive_is_followed_and_recorded(tmp_path, ws_env):
    bag = tmp_path / "teleop"
    out = tmp_path / "s.json"
    proc = start_tool("run_scenario", [
        "--mode", "realtime", "--scenario", "teleop", "--duration", 7,
        *HZ20, "--record", bag, "--summary-json", out, "--quiet"], ws_env)
    try:
        read_until(proc, "teleop: the leader obeys")
        # A separate process, the human, publishes a Twist sequence on
        # leader/cmd_vel_in: the carry guard passes it to the leader.  It
        # starts once the guard and the recorder are matched (not after
        # a fixed wait).  60 commands, 4.8 s: straight, then turning.
        drive = ("import rclpy, time\n"
                 "from geometry_msgs.msg import Twist\n"
                 "rclpy.init(); n = rclpy.create_node('driver')\n"
                 "p = n.create_publisher(Twist, 'leader/cmd_vel_in', 10)\n"
                 "t0 = time.monotonic()\n"
                 "while p.get_subscription_count() < 2 \\\n"
                 "        and time.monotonic() - t0 < 5.0:\n"
                 "    time.sleep(0.05)\n"
                 "time.sleep(0.2)\n"
                 "for k in range(60):\n"
                 "    t = Twist(); t.linear.x = 0.3\n"
                 "    t.angular.z = 0.4 if k > 30 else 0.0\n"
                 "    p.publish(t); time.sleep(0.08)\n"
                 "rclpy.shutdown()\n")
        drv = subprocess.run([sys.executable, "-c", drive], env=ws_env,
                             timeout=60, capture_output=True, text=True)
        assert drv.returncode == 0, drv.stderr
        rest, _ = proc.communicate(timeout=60)
    finally:
        reap(proc)
    assert proc.returncode == 0, rest
    s = json.loads(out.read_text())
    assert s["violations"] == 0, s
    msgs = rosbags_messages(bag)
    cmds = [m for topic, _, _, m in msgs if topic == "/leader/cmd_vel"]
    assert len(cmds) > 50 and any(c.angular.z == 0.4 for c in cmds)
    human = [m for topic, _, _, m in msgs if topic == "/leader/cmd_vel_in"]
    assert len(human) > 55
    lead = [(m.pose.pose.position.x, m.pose.pose.position.y)
            for topic, _, _, m in msgs if topic == "/leader/odom"]
    travelled = sum(math.dist(a, b) for a, b in zip(lead, lead[1:]))
    assert travelled > 1.0  # 4.8 s at 0.3 m/s: 1.44 m


def _pid_of_node(name: str, parent: int) -> int:
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
            stat = (d / "stat").read_text().split()
        except OSError:
            continue
        if f"__node:={name}".encode() in cmd and int(stat[3]) == parent:
            return int(d.name)
    raise AssertionError(f"no process for node {name}")


@pytest.mark.timing_independent
def test_child_crash_fails_the_run_and_leaves_a_readable_bag(tmp_path,
                                                             ws_env):
    bag = tmp_path / "crash.mcap"
    proc = start_tool("run_scenario", ["--mode", "realtime", "--scenario",
                                       "straight", *HZ20, "--record", bag],
                      ws_env)
    try:
        read_until(proc, "driving the leader")
        time.sleep(0.5)  # 100 of the follower's odometry messages
        os.kill(_pid_of_node("follower_sim", proc.pid), signal.SIGKILL)
        rest, _ = proc.communicate(timeout=60)
    finally:
        reap(proc)
    assert proc.returncode == 1
    assert "follower_sim" in rest and "exited" in rest
    msgs = rosbags_messages(bag)
    assert any(t == "/follower/odom" for t, _, _, _ in msgs)


def _await_driving_torque(context, timeout_s: float = 60.0) -> bool:
    """Listen on ``/follower/wheel_torques`` until a torque that is not
    zero comes: the controller is driving the follower."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from std_msgs.msg import Float64MultiArray
    node = Node("torque_watch", context=context)
    seen = []
    node.create_subscription(
        Float64MultiArray, "/follower/wheel_torques",
        lambda m: seen.append(any(abs(x) > 0 for x in m.data)), 100)
    ex = SingleThreadedExecutor(context=context)
    ex.add_node(node)
    try:
        deadline = time.monotonic() + timeout_s
        while not any(seen) and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        return any(seen)
    finally:
        ex.remove_node(node)
        node.destroy_node()
        ex.shutdown()


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
@pytest.mark.timing_independent
def test_ctrl_c_finishes_the_bag_and_exits_zero(tmp_path, ws_env, mode,
                                                ros_context):
    bag = tmp_path / "stopped"
    # realtime: the control loop at nice -2 (--loop-nice), time-shared
    loop_nice = ["--loop-nice", -2] if mode == "realtime" else []
    proc = start_tool("run_scenario", ["--mode", mode, "--scenario",
                                       "circle", *HZ20, "--record", bag,
                                       "--progress-period", 0.5, *loop_nice],
                      ws_env)
    try:
        if mode == "realtime":
            # Mid-drive: once the drive began, the controller seen driving
            # (a torque that is not zero on the topic: a starved run's
            # first seconds of statuses and torques can all be zero, and
            # a guard that holds the leader at start-up keeps them so),
            # then three progress lines (0.5 s apart) more, so that the
            # bag holds more than a few statuses.
            read_until(proc, "driving the leader")
            assert _await_driving_torque(ros_context), \
                "no torque other than zero within 60 s of the drive's start"
            # the recorder at this process's nice (beside other load a
            # niced recorder lost a drive's first seconds), the Twist
            # source --nice's 10 below it, the control loop at
            # --loop-nice's -2; each in a session of its own, so its
            # autogroup carries the same nice
            nodes = _node_children(proc.pid)
            base = os.getpriority(os.PRIO_PROCESS, 0)
            # (a new group starts at 0: run_scenario raises no group but
            # the loop's)
            loop = [(n, -2, -2) for n in ("leader_sim", "follower_sim",
                                          "follower_controller",
                                          "carry_guard")]
            twist = min(19, base + 10)
            for name, want, want_group in (
                    ("recorder", base, max(0, base)),
                    ("twist_player", twist, max(0, twist)), *loop):
                assert name in nodes, sorted(nodes)
                nice, group = nodes[name]
                assert nice == want, (name, nice, want)
                if group is not None:
                    assert group == want_group, (name, group, want_group)
            for _ in range(3):
                read_until(proc, "  t=")
        else:
            read_until(proc, "t=   2.")  # mid-drive
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=60)
    finally:
        reap(proc)
    assert proc.returncode == 0, rest
    assert "interrupted" in rest
    msgs = rosbags_messages(bag)
    status = [m for t, _, _, m in msgs if t == "/follower_controller/status"]
    assert len(status) > 10
    # The controller's last word, in the finished bag, is zero torque, after
    # a drive under way.  (Not always right after a driving torque: the
    # simulators stop with it, and a controller starved of CPU on a loaded
    # machine has braked on their stale states before its own stop.)
    torques = [list(m.data) for t, _, _, m in msgs
               if t == "/follower/wheel_torques"]
    assert len(torques) > 10
    assert any(abs(x) > 0 for d in torques for x in d)
    assert torques[-1] == [0.0, 0.0]


def _child_pids(pid: int) -> list[int]:
    """The processes whose parent is ``pid``."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            # "pid (comm) state ppid ...": comm may hold spaces
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
    return out


def _node_children(pid: int) -> dict:
    """``{node name: (nice, autogroup nice or None)}`` of the node
    processes whose parent is ``pid`` (``__node:=NAME`` on their command
    line); the autogroup's nice as :func:`conftest.autogroup_nice`."""
    out = {}
    for child in _child_pids(pid):
        try:
            argv = Path(f"/proc/{child}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        names = [a[len(b"__node:="):].decode() for a in argv
                 if a.startswith(b"__node:=")]
        if names:
            out[names[0]] = (os.getpriority(os.PRIO_PROCESS, child),
                             autogroup_nice(child))
    return out


class _Child:
    """What stop_all needs of a node process, around any command."""

    def __init__(self, name, code, tmp_path):
        self.name = name
        self._log = open(tmp_path / f"{name}.log", "wb")
        self.proc = subprocess.Popen([sys.executable, "-c", code],
                                     stdout=self._log, stderr=subprocess.STDOUT)

    @property
    def alive(self):
        return self.proc.poll() is None


def test_stop_all_names_the_nodes_that_outlive_their_signal(tmp_path, capfd):
    from carry_follower.ros.processes import stop_all
    code = ("import pathlib, signal, time\n"
            "{ignore}"
            "pathlib.Path({ready!r}).touch()\n"
            "time.sleep(60)\n")
    ready = [tmp_path / "polite.ready", tmp_path / "stubborn.ready"]
    # (SIGINT set explicitly: a child inherits an ignored SIGINT, and an
    # xdist worker ignores it)
    kids = [_Child("polite", code.format(
                ignore="signal.signal(signal.SIGINT, "
                       "signal.default_int_handler)\n",
                ready=str(ready[0])), tmp_path),
            _Child("stubborn", code.format(
                ignore="signal.signal(signal.SIGINT, signal.SIG_IGN)\n",
                ready=str(ready[1])), tmp_path)]
    deadline = time.monotonic() + 60
    while not all(r.exists() for r in ready) \
            and time.monotonic() < deadline:
        time.sleep(0.02)
    stop_all(kids, timeout=2.0)
    err = capfd.readouterr().err
    assert kids[0].proc.returncode != 0 and kids[1].proc.returncode == \
        -signal.SIGTERM
    assert "warning: stubborn still running 2 s after SIGINT: sending " \
           "SIGTERM" in err
    assert "polite" not in err and "SIGKILL" not in err


def test_stop_all_asks_a_hung_node_for_its_stacks(tmp_path, capfd):
    """A node still running after its SIGINT (here one that ignores it,
    waiting in ``held_here``) is asked for its threads' stacks before the
    SIGTERM, and they are in its log.  (A child that is no node of the
    package is not asked, SIGUSR1 would kill it: the stubborn child above
    ends by the SIGTERM.)"""
    from carry_follower.ros.processes import stop_all
    ready = tmp_path / "stuck.ready"
    code = ("import faulthandler, pathlib, signal, sys, threading\n"
            "signal.signal(signal.SIGINT, signal.SIG_IGN)\n"
            "faulthandler.register(signal.SIGUSR1, all_threads=True, "
            "chain=False)\n"
            f"pathlib.Path({str(ready)!r}).touch()\n"
            "def held_here():\n"
            "    threading.Event().wait(60)\n"
            "held_here()\n")
    stuck = _Child("stuck", code, tmp_path)
    stuck.dumps_stacks = True
    deadline = time.monotonic() + 60
    while not ready.exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    stop_all([stuck], timeout=1.0)
    err = capfd.readouterr().err
    assert stuck.proc.returncode == -signal.SIGTERM
    assert ("stuck still running 1 s after SIGINT: sending SIGTERM "
            "(threads' stacks written to the log of stuck)") in err
    log = (tmp_path / "stuck.log").read_text()
    assert "most recent call first" in log and "held_here" in log


#: A node whose destroy_node never returns: waiting with the interpreter
#: free (``wait``), or holding it, in a C call (``hold``).
STUCK_NODE = """
import ctypes, sys, threading
from rclpy.node import Node
from carry_follower.ros.spin import run_node

class Stuck(Node):
    def __init__(self):
        super().__init__("stuck_teardown")
        self.create_timer(0.05, self.tick)
        self.said = False

    def tick(self):
        if not self.said:
            print("spinning", flush=True)
            self.said = True

    def destroy_node(self):
        print("destroying", flush=True)
        if sys.argv[1] == "wait":
            threading.Event().wait(60)
        else:
            ctypes.PyDLL(None).sleep(60)

sys.exit(run_node(Stuck, "stuck_teardown"))
"""


# Its bounds are on wall time (3.5 s designed against stop_all's 5 s): in
# the parallel pass, beside a loaded pair of cores, the held case once
# exited 5.07 s after its SIGINT.  So it runs in the wall-clock pass.
@pytest.mark.wallclock
@pytest.mark.parametrize("how, code", [("wait", 0), ("hold", 1)])
def test_a_teardown_that_never_returns_is_bounded(tmp_path, domain_id, how,
                                                   code):
    """A stopped node whose destroy_node never returns: the process exits
    TEARDOWN_TIMEOUT_S after the stop with its own code (0) and says so; a
    call that holds the interpreter is ended TEARDOWN_BACKSTOP_S later by
    faulthandler, with the threads' stacks (code 1).  Neither needs
    stop_all's SIGTERM (5 s after the SIGINT)."""
    from carry_follower.ros.spin import (TEARDOWN_BACKSTOP_S,
                                         TEARDOWN_TIMEOUT_S)
    script = tmp_path / "stuck.py"
    script.write_text(STUCK_NODE)
    out = open(tmp_path / "out.log", "wb")
    p = subprocess.Popen([sys.executable, str(script), how], stdout=out,
                         stderr=subprocess.STDOUT)
    try:
        log = tmp_path / "out.log"
        deadline = time.monotonic() + 30
        while "spinning" not in log.read_text() and p.poll() is None \
                and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "spinning" in log.read_text(), log.read_text()
        t0 = time.monotonic()
        p.send_signal(signal.SIGINT)
        assert p.wait(timeout=TEARDOWN_TIMEOUT_S + 10) == code, \
            log.read_text()
        took = time.monotonic() - t0
    finally:
        if p.poll() is None:
            p.kill()
        out.close()
    text = log.read_text()
    assert "destroying" in text
    if how == "wait":
        assert TEARDOWN_TIMEOUT_S <= took < TEARDOWN_TIMEOUT_S + 1.5, took
        assert (f"stuck_teardown: destroy_node() still running "
                f"{TEARDOWN_TIMEOUT_S:g} s after the node stopped: exiting "
                f"without the rest of the teardown") in text
    else:
        held = TEARDOWN_TIMEOUT_S + TEARDOWN_BACKSTOP_S
        assert held <= took < held + 2.5, took
        assert "most recent call first" in text and "destroy_node" in text
    # within stop_all's patience: no SIGTERM needed
    assert took < 5.0


def test_a_node_writes_its_stacks_on_request_and_runs_on(tmp_path, ws_env):
    """SIGUSR1 to a node executable: every thread's stack in its log, the
    node still running, and its SIGINT then stops it cleanly (exit 0)."""
    from carry_follower.ros.processes import NodeProcess, stop_all
    from carry_follower.ros.spin import DUMP_SIGNAL
    p = NodeProcess("leader_sim", "leader_sim", [], ws_env, tmp_path)
    try:
        deadline = time.monotonic() + 30
        while "state timer" not in p.tail() and p.alive \
                and time.monotonic() < deadline:
            time.sleep(0.05)   # built and spinning: its timer is aligned
        assert p.alive, p.tail()
        p.proc.send_signal(DUMP_SIGNAL)
        # faulthandler writes the stacks a line at a time: a read between
        # the first thread's header and the main thread's frames once saw
        # half the dump.  Wait for the main thread's frame itself.
        def dump():
            text = p.tail(400)
            at = text.find("most recent call first")
            return "" if at < 0 else text[at:]
        deadline = time.monotonic() + 10
        while "_spin" not in dump() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "most recent call first" in p.tail(400)
        assert "_spin" in dump()             # the main thread, spinning
        time.sleep(0.3)
        assert p.alive
    finally:
        stop_all([p])
    assert p.returncode == 0, p.tail()
