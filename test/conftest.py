"""Shared fixtures.  ROS tests are isolated from each other and from anything
else on the machine: a test-unique ROS_DOMAIN_ID and localhost-only
discovery, set in the environment so that child processes inherit them."""

from __future__ import annotations

import gc
import os
import time

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("RCUTILS_LOGGING_BUFFERED_STREAM", "1")
# Figures at 40 dpi instead of 120, in the test processes and every command
# line they start: the same figures, drawn on a third of the pixels (the
# suite's plotting took a fifth of the parallel pass's CPU).
# test_plotting checks the default DPI and the variable itself.
os.environ.setdefault("CARRY_FOLLOWER_PLOT_DPI", "40")
# The free-running controller nodes on the NumPy step, not the compiled
# loops (compiled_step): numba's import and the cached loops cost each
# controller process about 2 s of start-up, and the plumbing tests check
# the nodes, not the step's speed.  The tests of the compiled step and
# the realtime quality runs (the band held on wall time) take it back:
# compiled_env().
os.environ.setdefault("CARRY_FOLLOWER_COMPILED_STEP", "0")


def compiled_env(env: dict) -> dict:
    """``env`` with the controller's compiled step as users run it."""
    env = dict(env)
    env.pop("CARRY_FOLLOWER_COMPILED_STEP", None)
    return env

# One allocator for every test: unique per test, never shared between the
# xdist workers of a run, spread by run (see domains.py).
from domains import next_domain_id  # noqa: E402,F401

# A test that starts ROS without asking for a domain still gets one of its
# worker's own, never the default 0 every run would share.
os.environ["ROS_DOMAIN_ID"] = str(next_domain_id())

# The cyclic garbage collector of the pytest processes: a young generation
# of 10000 container allocations instead of 700, and what the collection
# imported frozen out of every later full collection.  A worker holds the
# bags, traces and messages of its module-scoped fixtures, and with the
# defaults each full collection traversed them all: 11.4 s of the parallel
# pass's CPU went to the collector, 5.1 s with these settings
# (docs/testing.md).  Only when cyclic garbage is reclaimed changes, not
# what the tests run; node processes and command lines keep the defaults.
gc.set_threshold(10_000, 10, 10)


def pytest_collection_finish(session):
    gc.collect()
    gc.freeze()


@pytest.fixture
def domain_id(monkeypatch) -> int:
    d = next_domain_id()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(d))
    return d


@pytest.fixture
def ros_context(domain_id):
    """A private rclpy Context on a test-unique domain."""
    import rclpy
    from rclpy.context import Context
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)


def wait_for(cond, executor, timeout_s: float = 5.0) -> bool:
    """Spin ``executor`` until ``cond()`` or a steady-clock deadline."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        executor.spin_once(timeout_sec=0.02)
    return True


def autogroups_enabled() -> bool:
    """The kernel shares the CPU between sessions' autogroups."""
    try:
        with open("/proc/sys/kernel/sched_autogroup_enabled") as fh:
            return fh.read().strip() == "1"
    except OSError:
        return False


def autogroup_nice(pid: int) -> int | None:
    """The nice of the autogroup of ``pid`` ("/autogroup-N nice K"), None
    where the kernel schedules without autogroups or ``pid`` is in the root
    group (the file is empty then)."""
    try:
        with open(f"/proc/{pid}/autogroup") as fh:
            fields = fh.read().split()
    except OSError:
        return None
    return int(fields[-1]) if fields and autogroups_enabled() else None


def lockstep_run(ctx, cfg, scenario, duration=None, sim_params=None,
                 odom_stamps=None, world="plant", faults=None, inspect=None):
    """The nodes in lockstep (:class:`LockstepRunner`, with the fault relay
    for ``faults``) with a probe on the controller's status and torques:
    ``(steps, status fields per step as arrays, torques per step [left,
    right], inspect(runner) before shutdown or None)``.  Without faults the
    controller must have rejected nothing.  ``odom_stamps``: a list the
    follower's odometry stamps go to."""
    import numpy as np
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from std_msgs.msg import Float64MultiArray

    from carry_follower.control import status as st
    from carry_follower.ros.lockstep import LockstepRunner
    sims = sim_params or {}
    node_params = ({"leader_sim": sims, "follower_sim": sims}
                   if world == "plant" else {"carry_world": sims})
    runner = LockstepRunner(cfg, scenario, ctx, node_params=node_params,
                            world=world, faults=faults)
    ctrl = runner.nodes.controller
    rows, torque = [], []
    probe = Node("probe", context=ctx)
    if odom_stamps is not None:
        probe.create_subscription(
            Odometry, "follower/odom",
            lambda m: odom_stamps.append(m.header.stamp.sec * 10**9
                                         + m.header.stamp.nanosec), 1000)
    probe.create_subscription(
        Float64MultiArray, "follower_controller/status",
        lambda m: rows.append(st.decode_many(m.layout.dim[0].label,
                                             [m.data])), 1000)
    probe.create_subscription(
        Float64MultiArray, "follower/wheel_torques",
        lambda m: torque.append(list(m.data)), 1000)
    runner.executor.add_node(probe)
    try:
        n = runner.run(duration)
        assert wait_for(lambda: len(rows) >= n + 1, runner.executor, 5.0)
        if faults is None:
            assert ctrl.rejected == {}
        extra = inspect(runner) if inspect is not None else None
    finally:
        runner.executor.remove_node(probe)
        probe.destroy_node()
        runner.shutdown()
    col = {k: np.array([r[k][0] for r in rows[:n]]) for k in rows[0]}
    return n, col, np.array(torque[:n]), extra


@pytest.fixture(scope="session")
def workspace(tmp_path_factory, worker_id):
    """This package built with colcon (a plain install, not symlinked) into
    a temporary workspace; returns the package's install prefix.  Built
    once per run: the xdist workers of a run share it (the first to come
    builds it under a lock, the others wait for it).  ``make test`` names
    one directory for both of its passes in ``CARRY_FOLLOWER_TEST_WS_ROOT``,
    so they share one build too."""
    import fcntl
    from pathlib import Path
    from carry_follower.tools.build_workspace import colcon_build
    root = tmp_path_factory.getbasetemp()
    if worker_id != "master":
        root = root.parent      # the run's directory, above each worker's
    if os.environ.get("CARRY_FOLLOWER_TEST_WS_ROOT"):
        root = Path(os.environ["CARRY_FOLLOWER_TEST_WS_ROOT"])
        root.mkdir(parents=True, exist_ok=True)
    ws = root / "ws"
    with open(root / "ws.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (ws / "built").exists():
            res = colcon_build(ws / "install", ws / "build", symlink=False,
                               log_base=ws / "log")
            assert res.returncode == 0, res.stdout + res.stderr
            (ws / "built").touch()
    return ws / "install" / "carry_follower"


@pytest.fixture
def ws_env(workspace, domain_id):
    """Environment of a shell that sourced the workspace, on this test's
    ROS domain, with the package's Fast DDS profile (as run_scenario uses
    it: UDP on 127.0.0.1 only; the domain still separates tests)."""
    from carry_follower.ros.processes import node_env
    return node_env(workspace, domain_id)


#: The realtime drive of the straight path on the default band [0.4, 0.6],
#: recorded, with the package's Fast DDS profile: one run that both
#: test_orchestrator (the band held on wall time) and test_realtime (the
#: leader driven only once the controller engaged, the latency counters)
#: read.  Six seconds: the start and the first corner.
REALTIME_STRAIGHT_S = 6.0


@pytest.fixture(scope="session")
def realtime_straight_run(workspace, tmp_path_factory):
    """``run_scenario --mode realtime`` on the straight path: (the finished
    process, its directory with ``rt.mcap``, ``s.json`` and ``logs/``)."""
    import subprocess
    import sys
    from carry_follower.ros.processes import node_env
    d = tmp_path_factory.mktemp("realtime_straight")
    env = compiled_env(node_env(workspace, next_domain_id()))
    res = subprocess.run(
        [sys.executable, "-m", "carry_follower.tools.run_scenario",
         "--mode", "realtime", "--scenario", "straight", "--dmin", "0.4",
         "--dmax", "0.6", "--duration", str(REALTIME_STRAIGHT_S),
         "--record", str(d / "rt.mcap"), "--summary-json", str(d / "s.json"),
         "--quiet", "--log-dir", str(d / "logs")],
        env=env, capture_output=True, text=True, timeout=300)
    return res, d


#: Modules whose every test runs node processes on wall time.  (The other
#: wall-time tests are found by their fixtures; test_realtime's readiness
#: and latency tests run on a synthetic clock and go with the parallel
#: pass.)
WALLCLOCK_MODULES = {"test_process_faults", "test_two_hosts"}


def pytest_collection_modifyitems(config, items):
    """Mark the tests whose outcome depends on processes keeping wall time
    (a realtime drive must hold its band): ``make test`` runs them alone,
    one at a time, after the rest has run in parallel, so that another
    worker's CPU-bound test cannot starve their 20 Hz controller (on a
    2-core machine that gave late cycles and a broken tight band).  A test
    that needs the workspace but whose outcome no timing decides (a
    lockstep run, an exit code, a file) says so with
    ``@pytest.mark.timing_independent`` and stays in the parallel pass."""
    for item in items:
        fixtures = set(getattr(item, "fixturenames", ()))
        module = item.module.__name__.rpartition(".")[2] if item.module \
            else ""
        if item.get_closest_marker("timing_independent"):
            continue
        if fixtures & {"ws_env", "workspace"} or module in WALLCLOCK_MODULES:
            item.add_marker(pytest.mark.wallclock)
    items[:] = schedule_order(items)


#: The parallel pass hands out whole modules (``--dist loadfile``) in
#: collection order (``make test`` passes ``--no-loadscope-reorder``; xdist
#: would otherwise send the modules with the most tests first).  Pairs of
#: one module that mostly waits (node processes, messages, timeouts) and
#: one that computes, longest first: while the wall-clock pass drives,
#: one worker then computes while the other waits, where two waiting
#: workers left a core idle (41 s of idle CPU in one run); the modules not
#: listed, short and CPU-bound, come last and even out the two workers'
#: ends.  Walls and CPU from ``--cpu-profile`` (docs/testing.md).
SCHEDULE = [
    ("test_orchestrator",  # 56 s of wall, 31 s of CPU
     "test_predictive"),   # 34 s, 21 s
    ("test_live_view", "test_reproduce"),
    ("test_ros_nodes", "test_falsify"),
    ("test_guard_node", "test_sim"),
    ("test_recorder", "test_constraints"),
    ("test_realtime", "test_blocking"),
    ("test_teleop", "test_hedge"),
    # waiting and computing by turns: the last pairs still wait
    ("test_bad_input", "test_plotting"),
    ("test_docs", "test_backends"),
]


def schedule_order(items):
    """``items`` grouped by module, in :data:`SCHEDULE`'s order, then the
    other modules by their number of tests, most first; each module's own
    order kept."""
    by_module: dict[str, list] = {}
    for item in items:
        name = item.module.__name__.rpartition(".")[2] if item.module \
            else ""
        by_module.setdefault(name, []).append(item)
    first = [m for pair in SCHEDULE for m in pair if m in by_module]
    rest = sorted((m for m in by_module if m not in first),
                  key=lambda m: -len(by_module[m]))
    return [item for m in first + rest for item in by_module[m]]


# -- where the suite's CPU goes ---------------------------------------------------

def pytest_addoption(parser):
    parser.addoption(
        "--cpu-profile", metavar="PREFIX", default=None,
        help="append one JSON line per test to PREFIX.<pid>.jsonl: its "
             "CPU time in this process and in the child processes it "
             "reaped (node processes, command lines), and its wall time; "
             "summarize with benchmarks/suite_cpu.py")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    prefix = item.config.getoption("cpu_profile")
    if not prefix:
        yield
        return
    import json
    import resource

    def cpu():
        s = resource.getrusage(resource.RUSAGE_SELF)
        c = resource.getrusage(resource.RUSAGE_CHILDREN)
        return (s.ru_utime + s.ru_stime, c.ru_utime + c.ru_stime)

    gc_s = [0.0, 0.0]   # this test's collector time, the start of a pass

    def collector(phase, info):
        if phase == "start":
            gc_s[1] = time.process_time()
        else:
            gc_s[0] += time.process_time() - gc_s[1]
    gc.callbacks.append(collector)
    (s0, c0), t0 = cpu(), time.monotonic()
    try:
        yield
    finally:
        gc.callbacks.remove(collector)
    (s1, c1), t1 = cpu(), time.monotonic()
    os.makedirs(os.path.dirname(os.path.abspath(prefix)), exist_ok=True)
    with open(f"{prefix}.{os.getpid()}.jsonl", "a") as fh:
        fh.write(json.dumps({"test": item.nodeid, "self_s": s1 - s0,
                             "children_s": c1 - c0, "wall_s": t1 - t0,
                             "gc_s": gc_s[0], "end_unix_s": time.time()})
                 + "\n")
