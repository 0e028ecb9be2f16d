"""Real-time scheduling of the control-loop nodes (``realtime_priority``,
``run_scenario --realtime-priority``): every thread on SCHED_FIFO, threads
started later too, the refusal without CAP_SYS_NICE, the range checks;
their time-shared priority (``nice``, ``run_scenario --loop-nice``): every
thread and the session's autogroup at that nice; and the controller's CPU
wake-up latency request (``cpu_latency_us``): held while it steps, dropped
when it stops."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from carry_follower.params import ParameterError
from carry_follower.ros.realtime import (CPU_LATENCY_MAX_US,
                                         CPU_LATENCY_PATH, CpuLatencyRequest,
                                         cpuidle_driver,
                                         hold_cpu_latency, read_cpu_latency,
                                         set_fifo_priority, set_nice)

from conftest import autogroups_enabled
from test_orchestrator import read_until

ROOT = Path(__file__).resolve().parents[1]
#: runs a command without CAP_SYS_NICE (root included)
NO_SYS_NICE = ("setpriv", "--inh-caps=-sys_nice", "--bounding-set=-sys_nice")

#: Runs in a child (the test process itself stays time-shared): a thread
#: before, the priority, a thread after; prints every thread's policy and
#: priority.
_CHILD = """
import json, os, threading
from carry_follower.ros.realtime import set_fifo_priority
stop = threading.Event()
threading.Thread(target=stop.wait).start()
try:
    n = set_fifo_priority({prio})
    threading.Thread(target=stop.wait).start()
    out = [(os.sched_getscheduler(int(t)), os.sched_getparam(int(t)).sched_priority)
           for t in os.listdir("/proc/self/task")]
    print(json.dumps({{"set": n, "threads": out}}))
except PermissionError as exc:
    print(json.dumps({{"refused": exc.strerror}}))
finally:
    stop.set()
"""


def _child(prio: int, prefix=()) -> dict:
    res = subprocess.run([*prefix, sys.executable, "-c",
                          _CHILD.format(prio=prio)], capture_output=True,
                         text=True, timeout=60, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


def test_every_thread_and_every_later_one_on_fifo():
    got = _child(17)
    assert got["set"] == 2          # this thread and the one before
    assert len(got["threads"]) == 3
    assert all(t == [os.SCHED_FIFO, 17] for t in got["threads"])


def test_refused_without_cap_sys_nice():
    got = _child(17, prefix=NO_SYS_NICE)
    assert got == {"refused": "Operation not permitted"}


@pytest.mark.parametrize("setter, value, msg", [
    (set_fifo_priority, 0, "must be in 1..99"),
    (set_fifo_priority, 100, "must be in 1..99"),
    (set_fifo_priority, -1, "must be in 1..99"),
    (set_nice, 20, "must be in -20..19"),
    (set_nice, -21, "must be in -20..19")])
def test_priority_out_of_range_is_refused(setter, value, msg):
    with pytest.raises(ValueError, match=msg):
        setter(value)


@pytest.mark.ros
@pytest.mark.parametrize("name, bad, good", [("realtime_priority", 100, 30),
                                             ("nice", 20, -5),
                                             ("cpu_latency_us", -2, 10)])
def test_node_parameter_range(ros_context, name, bad, good):
    from rclpy.parameter import Parameter
    from carry_follower.nodes.follower_controller import \
        FollowerControllerNode
    with pytest.raises(ParameterError, match=name):
        FollowerControllerNode(context=ros_context, parameter_overrides=[
            Parameter(name, value=bad)])
    node = FollowerControllerNode(context=ros_context, parameter_overrides=[
        Parameter(name, value=good)])
    try:
        assert getattr(node, name) == good
    finally:
        node.destroy_node()


def _policies(pid: int) -> set:
    out = set()
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            out.add((os.sched_getscheduler(int(tid)),
                     os.sched_getparam(int(tid)).sched_priority))
        except ProcessLookupError:
            pass
    return out


@contextlib.contextmanager
def _node_process(domain_id: int, refused: bool, node: str, param: str):
    """The package's ``node`` in a process (and a session) of its own with
    ``-p param``, without CAP_SYS_NICE where ``refused``; stopped by SIGINT
    at the end, which it must exit from with 0."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id),
               PYTHONUNBUFFERED="1")
    prefix = NO_SYS_NICE if refused else ()
    proc = subprocess.Popen(
        [*prefix, sys.executable, "-m", f"carry_follower.nodes.{node}",
         "--ros-args", "-p", param], env=env, cwd=ROOT,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True)
    try:
        yield proc
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        proc.stdout.close()
    assert proc.returncode == 0


@pytest.mark.ros
@pytest.mark.parametrize("refused", [False, True])
def test_node_process_runs_its_threads_on_fifo_or_says_it_cannot(
        domain_id, refused):
    with _node_process(domain_id, refused, "leader_sim",
                       "realtime_priority:=23") as proc:
        if refused:
            out = read_until(proc, "SCHED_FIFO refused", timeout=30.0)
            assert "running at normal priority" in out
            # and it runs on, time-shared
            time.sleep(0.3)
            assert proc.poll() is None
            assert _policies(proc.pid) == {(os.SCHED_OTHER, 0)}
        else:
            read_until(proc, "SCHED_FIFO priority 23 on", timeout=30.0)
            pol = _policies(proc.pid)
            assert pol == {(os.SCHED_FIFO, 23)}, pol
            assert len(os.listdir(f"/proc/{proc.pid}/task")) > 1


def test_run_scenario_refuses_a_bad_priority():
    for args, msg in ((["--mode", "realtime", "--realtime-priority", "100"],
                       "must be in 0..99"),
                      (["--mode", "lockstep", "--realtime-priority", "5"],
                       "needs --mode realtime"),
                      (["--mode", "realtime", "--loop-nice", "-21"],
                       "--loop-nice -21: must be in -20..19"),
                      (["--mode", "lockstep", "--loop-nice", "-5"],
                       "--loop-nice needs --mode realtime")):
        res = subprocess.run([sys.executable, "-m",
                              "carry_follower.tools.run_scenario",
                              "--scenario", "straight", *args],
                             capture_output=True, text=True, timeout=120,
                             cwd=ROOT)
        assert res.returncode == 2, res.stderr
        assert msg in res.stderr


# -- nice ------------------------------------------------------------------

#: Runs in a child: a thread before, the nice, a thread after; prints every
#: thread's nice, what set_nice returned and the autogroup file.
_NICE_CHILD = """
import json, os, threading
from carry_follower.ros.realtime import set_nice
stop = threading.Event()
threading.Thread(target=stop.wait).start()
try:
    n, group = set_nice({nice})
    threading.Thread(target=stop.wait).start()
    out = [os.getpriority(os.PRIO_PROCESS, int(t))
           for t in os.listdir("/proc/self/task")]
    with open("/proc/self/autogroup") as fh:
        ag = fh.read().split()
    print(json.dumps({{"set": n, "group": group, "threads": out,
                      "autogroup": ag}}))
except PermissionError as exc:
    print(json.dumps({{"refused": exc.strerror}}))
finally:
    stop.set()
"""


def _nice_child(nice: int, prefix=(), session: bool = True) -> dict:
    res = subprocess.run([*prefix, sys.executable, "-c",
                          _NICE_CHILD.format(nice=nice)],
                         capture_output=True, text=True, timeout=60, cwd=ROOT,
                         start_new_session=session)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


def test_nice_on_every_thread_and_the_session_s_group():
    got = _nice_child(-4)
    assert got["set"] == 2          # this thread and the one before
    assert got["threads"] == [-4, -4, -4]
    # a session of its own: its own autogroup, which takes the nice
    assert got["group"] is autogroups_enabled()
    if autogroups_enabled():
        assert got["autogroup"][-2:] == ["nice", "-4"]


def test_nice_leaves_a_shared_session_s_group_alone():
    """A process that does not lead its session (a node started from a
    shell) leaves the group, which it shares with the shell, as it is."""
    got = _nice_child(3, session=False)
    assert got["threads"] == [3, 3, 3]
    assert got["group"] is False
    mine = Path("/proc/self/autogroup").read_text().split()
    assert got["autogroup"] == mine


#: Runs in a child: a thread before (as Fast DDS's receive threads are
#: started before run_scenario lowers its watcher), the watcher's
#: lowering, a thread after; prints every thread's nice and the group's.
_WATCH_CHILD = """
import json, os, threading
from carry_follower.tools.run_scenario import watch_at_lower_priority
stop = threading.Event()
threading.Thread(target=stop.wait).start()
base = os.getpriority(os.PRIO_PROCESS, 0)
n, group = watch_at_lower_priority(7)
threading.Thread(target=stop.wait).start()
out = [os.getpriority(os.PRIO_PROCESS, int(t))
       for t in os.listdir("/proc/self/task")]
with open("/proc/self/autogroup") as fh:
    ag = fh.read().split()
print(json.dumps({"base": base, "set": n, "group": group, "threads": out,
                  "autogroup": ag}))
stop.set()
"""


@pytest.mark.parametrize("session", [True, False])
def test_run_scenario_s_watcher_lowers_every_thread(session):
    """``run_scenario --nice``: every thread of the watching process, the
    ones started before among them (``os.nice`` lowered the calling
    thread alone), and the session's group where it leads its session."""
    res = subprocess.run([sys.executable, "-c", _WATCH_CHILD],
                         capture_output=True, text=True, timeout=60,
                         cwd=ROOT, start_new_session=session)
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout)
    want = min(19, got["base"] + 7)
    assert got["set"] == 2
    assert got["threads"] == [want] * 3
    if session and autogroups_enabled():
        assert got["group"] is True
        assert got["autogroup"][-2:] == ["nice", str(want)]
    else:
        assert got["group"] is False
        if not session:
            assert got["autogroup"] == \
                Path("/proc/self/autogroup").read_text().split()


def test_nice_below_zero_refused_without_cap_sys_nice():
    got = _nice_child(-4, prefix=NO_SYS_NICE)
    assert got == {"refused": "Permission denied"} or \
        got == {"refused": "Operation not permitted"}, got


def _nices(pid: int) -> set:
    out = set()
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            out.add(os.getpriority(os.PRIO_PROCESS, int(tid)))
        except ProcessLookupError:
            pass
    return out


@pytest.mark.ros
@pytest.mark.parametrize("refused", [False, True])
def test_node_process_runs_at_its_nice_or_says_it_cannot(domain_id, refused):
    with _node_process(domain_id, refused, "follower_sim",
                       "nice:=-3") as proc:
        if refused:
            base = os.getpriority(os.PRIO_PROCESS, 0)
            out = read_until(proc, "nice -3: refused", timeout=30.0)
            assert f"running at nice {base}" in out
            time.sleep(0.3)
            assert proc.poll() is None
            assert _nices(proc.pid) == {base}
        else:
            read_until(proc, "nice -3 on", timeout=30.0)
            assert _nices(proc.pid) == {-3}
            assert len(os.listdir(f"/proc/{proc.pid}/task")) > 1
            if autogroups_enabled():
                ag = Path(f"/proc/{proc.pid}/autogroup").read_text().split()
                assert ag[-2:] == ["nice", "-3"]


def test_scheduling_refusals_read_from_the_node_logs(tmp_path):
    from types import SimpleNamespace
    from carry_follower.ros.processes import scheduling_refusals
    logs = {
        "leader_sim": "[WARN] [1798178165.84] [leader_sim]: nice -10: "
                      "refused (Permission denied); running at nice 0\n"
                      "[WARN] [1798178165.90] [leader_sim]: nice -10: "
                      "refused (again)\n",
        "follower_controller":
            "[INFO] [1.0] [follower_controller]: engaged\n"
            "[WARN] [1798178166.06] [follower_controller]: "
            "realtime_priority 50: SCHED_FIFO refused (Operation not "
            "permitted); running at normal priority\n"
            "[WARN] [1798178166.07] [follower_controller]: nice -10: "
            "refused (Permission denied)\n",
        "carry_guard": "[INFO] [1.0] [carry_guard]: nice -10 on 9 "
                       "thread(s) and its session's autogroup\n"}
    procs = []
    for name, text in logs.items():
        (tmp_path / f"{name}.log").write_text(text)
        procs.append(SimpleNamespace(name=name,
                                     log_path=tmp_path / f"{name}.log"))
    procs.append(SimpleNamespace(name="gone", log_path=tmp_path / "no.log"))
    assert scheduling_refusals(procs) == {
        "nice -10": ["leader_sim", "follower_controller"],
        "realtime_priority 50": ["follower_controller"]}
    assert scheduling_refusals(procs[2:]) == {}


@pytest.mark.slow
def test_run_scenario_says_when_the_loop_s_nice_is_refused():
    """Without CAP_SYS_NICE the drive goes on, time-shared, and
    run_scenario says which nodes were refused."""
    res = subprocess.run(
        [*NO_SYS_NICE, sys.executable, "-m",
         "carry_follower.tools.run_scenario", "--mode", "realtime",
         "--scenario", "straight", "--duration", "1", "--loop-nice", "-4"],
        capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-3000:]
    line = [ln for ln in res.stderr.splitlines() if "refused in" in ln]
    assert line == ["realtime: nice -4 refused in leader_sim, follower_sim, "
                    "follower_controller, carry_guard (needs CAP_SYS_NICE): "
                    "they run time-shared at this process's nice"], \
        res.stderr[-3000:]


# -- numpy's BLAS threads in the node processes ---------------------------------

#: Prints the node module's OPENBLAS_NUM_THREADS and the thread count of
#: numpy's OpenBLAS (the library numpy's wheel bundles), or None where
#: numpy is built on another BLAS.
_BLAS_CHILD = """
import ctypes, glob, json, os
import carry_follower.nodes.{node}
import numpy
libs = glob.glob(os.path.join(os.path.dirname(numpy.__file__), "..",
                              "numpy.libs", "libscipy_openblas*"))
n = ctypes.CDLL(libs[0]).scipy_openblas_get_num_threads64_() if libs else None
print(json.dumps([os.environ.get("OPENBLAS_NUM_THREADS"), n]))
"""


@pytest.mark.parametrize("node, preset, expected", [
    ("leader_sim", None, "1"), ("follower_controller", None, "1"),
    ("follower_sim", "2", "2")])
def test_node_processes_keep_numpy_on_one_blas_thread(node, preset, expected):
    """Every node module limits OpenBLAS to one thread before numpy loads,
    unless the environment already chose a number."""
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if preset is not None:
        env["OPENBLAS_NUM_THREADS"] = preset
    res = subprocess.run([sys.executable, "-c", _BLAS_CHILD.format(node=node)],
                         env=env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    var, threads = json.loads(res.stdout)
    assert var == expected
    assert threads in (None, int(expected))


# -- CPU wake-up latency ---------------------------------------------------

def _fds_on(path: str, pid="self") -> int:
    """How many of process ``pid``'s open files are ``path``."""
    n = 0
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            n += os.readlink(f"/proc/{pid}/fd/{fd}") == path
        except OSError:
            pass            # closed meanwhile
    return n


def test_cpu_latency_request_writes_its_value_and_ends_with_its_file(
        tmp_path):
    path = tmp_path / "latency"
    path.write_bytes(b"")
    with CpuLatencyRequest(25, str(path)) as req:
        assert req.held and _fds_on(str(path)) == 1
        # the s32 of microseconds the kernel reads
        assert path.read_bytes() == struct.pack("=i", 25)
    assert not req.held and _fds_on(str(path)) == 0
    req.release()               # again: nothing
    for bad in (-1, CPU_LATENCY_MAX_US + 1):
        with pytest.raises(ValueError, match="must be in"):
            CpuLatencyRequest(bad, str(path))
    assert _fds_on(str(path)) == 0


class _Log:
    def __init__(self):
        self.lines = []

    def warning(self, msg):
        self.lines.append(("warning", msg))

    def info(self, msg):
        self.lines.append(("info", msg))


class _Node:
    def __init__(self, us):
        self.cpu_latency_us = us
        self.log = _Log()

    def get_logger(self):
        return self.log


def test_a_refused_cpu_latency_request_is_said_and_the_node_runs_on(
        tmp_path):
    node = _Node(0)
    assert hold_cpu_latency(node, str(tmp_path / "missing")) is None
    (level, msg), = node.log.lines
    assert level == "warning" and "refused" in msg and "root" in msg
    off = _Node(-1)
    assert hold_cpu_latency(off, str(tmp_path / "missing")) is None
    assert off.log.lines == []      # off: not even tried


@pytest.mark.parametrize("driver, level, said", [
    ("none\n", "warning", "changes nothing here"),
    ("haltpoll\n", "info", "cpuidle driver haltpoll"),
    (None, "info", "CPUs poll)"),          # the kernel does not say
])
def test_the_request_says_when_no_cpuidle_driver_can_honour_it(
        tmp_path, driver, level, said):
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    drv = tmp_path / "current_driver"
    if driver is not None:
        drv.write_text(driver)
    assert cpuidle_driver(str(drv)) == (driver.strip() if driver else None)
    node = _Node(0)
    req = hold_cpu_latency(node, str(dev), str(drv))
    try:
        assert req is not None and req.held    # held either way
        (got_level, msg), = node.log.lines
        assert got_level == level and said in msg, msg
    finally:
        req.release()
    assert dev.read_bytes() == struct.pack("=i", 0)


@pytest.mark.ros
@pytest.mark.parametrize("params, held", [
    ({}, True), ({"cpu_latency_us": -1}, False),
    ({"lockstep": True}, False)])
def test_the_controller_holds_the_cpu_latency_while_it_steps(
        ros_context, params, held):
    """Free-running, active: the request is held (this machine's tests run
    as root, who may write the device), at 0 by default; off with -1 and
    in lockstep; deactivated and cleaned up, it is dropped."""
    from rclpy.parameter import Parameter
    from carry_follower.nodes.follower_controller import \
        FollowerControllerNode
    assert os.access(CPU_LATENCY_PATH, os.W_OK), "the suite runs as root"
    node = FollowerControllerNode(context=ros_context, parameter_overrides=[
        Parameter(k, value=v) for k, v in params.items()])
    try:
        assert node.lifecycle_state == 3        # autostart: active
        assert (node._cpu_latency is not None) is held
        assert _fds_on(CPU_LATENCY_PATH) == int(held)
        if held:
            assert node._cpu_latency.latency_us == 0
            assert read_cpu_latency() == 0
        node.trigger_deactivate()
        node.trigger_cleanup()
        assert node._cpu_latency is None
        assert _fds_on(CPU_LATENCY_PATH) == 0
    finally:
        node.destroy_node()
    assert _fds_on(CPU_LATENCY_PATH) == 0
