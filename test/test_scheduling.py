"""Real-time scheduling of the control-loop nodes (``realtime_priority``,
``run_scenario --realtime-priority``): every thread on SCHED_FIFO, threads
started later too, the refusal without CAP_SYS_NICE, the range checks."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from carry_follower.params import ParameterError
from carry_follower.ros.realtime import set_fifo_priority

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


@pytest.mark.parametrize("prio", [0, 100, -1])
def test_priority_out_of_range_is_refused(prio):
    with pytest.raises(ValueError, match="must be in 1..99"):
        set_fifo_priority(prio)


@pytest.mark.ros
def test_node_parameter_range(ros_context):
    from rclpy.parameter import Parameter
    from carry_follower.nodes.follower_controller import \
        FollowerControllerNode
    with pytest.raises(ParameterError, match="realtime_priority"):
        FollowerControllerNode(context=ros_context, parameter_overrides=[
            Parameter("realtime_priority", value=100)])
    node = FollowerControllerNode(context=ros_context, parameter_overrides=[
        Parameter("realtime_priority", value=30)])
    try:
        assert node.realtime_priority == 30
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


@pytest.mark.ros
@pytest.mark.parametrize("refused", [False, True])
def test_node_process_runs_its_threads_on_fifo_or_says_it_cannot(
        domain_id, refused):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id),
               PYTHONUNBUFFERED="1")
    prefix = NO_SYS_NICE if refused else ()
    proc = subprocess.Popen(
        [*prefix, sys.executable, "-m", "carry_follower.nodes.leader_sim",
         "--ros-args", "-p", "realtime_priority:=23"], env=env, cwd=ROOT,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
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
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        proc.stdout.close()
    assert proc.returncode == 0


def test_run_scenario_refuses_a_bad_priority():
    for args, msg in ((["--mode", "realtime", "--realtime-priority", "100"],
                       "must be in 0..99"),
                      (["--mode", "lockstep", "--realtime-priority", "5"],
                       "needs --mode realtime")):
        res = subprocess.run([sys.executable, "-m",
                              "carry_follower.tools.run_scenario",
                              "--scenario", "straight", *args],
                             capture_output=True, text=True, timeout=120,
                             cwd=ROOT)
        assert res.returncode == 2, res.stderr
        assert msg in res.stderr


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
