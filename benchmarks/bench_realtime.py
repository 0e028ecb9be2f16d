#!/usr/bin/env python3
"""The realtime latency budget, before and after the package's fixes, in
one run.

Runs ``run_scenario --mode realtime`` (straight scenario, tight band) for
``--duration`` seconds per configuration, interleaved run by run, and
prints the summary's timing figures with the load average around each run:

* ``before``: Fast DDS and rmw defaults (``--no-dds-profile``), every node
  on the ``SingleThreadedExecutor`` (``CARRY_FOLLOWER_EXECUTOR=single``),
  all processes at the same priority (``--nice 0``);
* ``after``: run_scenario's defaults (the package's DDS profile, the
  EventsExecutor for the control loop, recorder/Twist source/watcher at
  nice +10).

``20hz-fifo`` and ``100hz-fifo`` are those with the control loop on
SCHED_FIFO (``--realtime-priority 50``).  ``100hz-null-step`` is the
default without the guard and with the controller's step made free
(``benchmarks/null_step/``): the floor of the node path, beside
``100hz-noguard``, the same without the guard only.  ``100hz-halt`` is
the default without the controller's CPU latency request
(``cpu_latency_us:=-1``: idle CPUs halt).  ``--hog N`` runs N
busy loops at normal priority beside every run (a machine that also does
other work).

Beside every run, the host's own figures (``host_probe.py``): the CPU time
the hypervisor stole from the machine during the run and how late a
1 kHz reference sleeper on SCHED_FIFO woke (``--probe-priority``; 0 runs
it time-shared, ``--no-probe`` not at all).  A FIFO sleeper's wake-ups
more than a few ms late are stalls no scheduling of the nodes can avoid.
The probe runs from before the nodes start to after they stop;
``probe_window_*`` are its stalls during the drive alone (start-up, when
every node's process loads at once, has its own).

Asserts nothing::

    python benchmarks/bench_realtime.py [--duration 60] [--runs 1]
        [--configs before,after | 20hz,100hz,20hz-fifo,100hz-fifo,100hz-timer,
                   100hz-s100,100hz-nice,100hz-noguard,100hz-null-step,
                   100hz-numpy,100hz-fifo-numpy,100hz-halt]
        [--hog N] [--probe-priority 90 | --no-probe]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import host_probe

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from carry_follower.ros.realtime import cpuidle_driver  # noqa: E402

CONFIGS = {
    "before": (["--no-dds-profile", "--nice", "0"],
               {"CARRY_FOLLOWER_EXECUTOR": "single",
                "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}),
    "after": ([], {}),
    # the package's default (100 Hz with the leader's command) and the
    # 20 Hz follower (config/20hz.yaml), both with the phase-locked trigger
    "100hz": ([], {}),
    "20hz": (["--params-file", "config/20hz.yaml"], {}),
    # the same with the control loop on SCHED_FIFO
    "100hz-fifo": (["--realtime-priority", "50"], {}),
    "20hz-fifo": (["--params-file", "config/20hz.yaml",
                   "--realtime-priority", "50"], {}),
    # 100 Hz with the free-running timer instead of the phase lock
    "100hz-timer": (["--controller-param", "realtime_trigger:=timer"], {}),
    # the default with the simulators' states at 100 Hz, one per control
    # period, instead of 200 Hz (docs/rate.md: tried, not kept)
    "100hz-s100": (["--state-rate", "100"], {}),
    # the default with the control loop time-shared at nice -10 (the
    # machine's own management agent's), its session groups too
    "100hz-nice": (["--loop-nice", "-10"], {}),
    # the default with the controller's step in NumPy only, not the
    # compiled loops (compiled_step, control/kernels.py)
    "100hz-numpy": (["--controller-param", "compiled_step:=false"], {}),
    "100hz-fifo-numpy": (["--realtime-priority", "50", "--controller-param",
                          "compiled_step:=false"], {}),
    # the default without the controller's CPU wake-up latency request
    # (cpu_latency_us, ros/realtime.py): idle CPUs halt
    "100hz-halt": (["--controller-param", "cpu_latency_us:=-1"], {}),
    # the default without the carry guard, and the same with the
    # controller's step made free (null_step/sitecustomize.py: the first
    # step's result with zero torque, held): the floor of the node path,
    # what a step that cost nothing would leave of the latency figures
    "100hz-noguard": (["--no-guard"], {}),
    "100hz-null-step": (["--no-guard"],
                        {"CARRY_FOLLOWER_BENCH_NULL_STEP": "1",
                         "PYTHONPATH": "+" + str(ROOT / "benchmarks"
                                                 / "null_step")}),
}
#: the targets at the default (a 60 s drive, time-shared)
TARGETS = {"late_cycles": 0, "step_time_p99_us": 2000.0,
           "odom_to_torque_p99_ms": 3.0}
KEYS = ("steps", "violations", "d_min", "d_max", "controller_cpu_percent", "step_time_median_us", "step_time_p99_us",
        "odom_to_torque_p50_ms", "odom_to_torque_p99_ms",
        "odom_to_trigger_p50_ms", "odom_to_trigger_p99_ms",
        "state_age_leader_p99_ms", "state_age_follower_p99_ms",
        "cycle_latency_p50_ms", "cycle_latency_p99_ms",
        "cycle_latency_max_ms", "late_cycles", "skipped_cycles")
#: the host's figures over each run (host_probe.py)
HOST_KEYS = ("host_steal_percent", "probe_p99_ms", "probe_max_ms",
             "probe_over_3ms", "probe_over_5ms", "probe_window_max_ms",
             "probe_window_over_5ms")


#: run_scenario's lines at the start and the end of the drive (stderr)
DRIVE_START = "realtime: driving the leader"
DRIVE_END = "realtime: the controller used"


@dataclass
class Timed:
    """A finished run_scenario: its exit code, output, and the drive's
    window on this machine's ``time.monotonic`` (None if not seen)."""
    returncode: int
    stderr: str
    drive: tuple[float, float] | None


def run_timed(cmd: list[str], **kwargs) -> Timed:
    """Run ``cmd`` (run_scenario), reading its stderr as it comes, to date
    the lines that open and close the drive."""
    lines, start, end = [], None, None
    with subprocess.Popen(cmd, stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE, text=True,
                          **kwargs) as proc:
        for line in proc.stderr:
            now = time.monotonic()
            lines.append(line)
            if start is None and line.startswith(DRIVE_START):
                start = now
            elif start is not None and end is None and \
                    line.startswith(DRIVE_END):
                end = now
    return Timed(proc.returncode, "".join(lines),
                 (start, end) if start is not None and end is not None
                 else None)


def loadavg() -> str:
    """The 1-minute load average."""
    with open("/proc/loadavg") as fh:
        return fh.read().split()[0]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--configs", default="before,after")
    ap.add_argument("--scenario", default="straight")
    ap.add_argument("--hog", type=int, default=0, metavar="N",
                    help="N busy loops at normal priority during each run")
    ap.add_argument("--probe-priority", type=int, default=90,
                    help="SCHED_FIFO priority of the host probe beside "
                         "each run (0: time-shared)")
    ap.add_argument("--no-probe", action="store_true",
                    help="no host probe (the steal is still read)")
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="bench_realtime_"))
    rows = []
    k = 0
    for i in range(args.runs):
        for name in args.configs.split(","):
            extra, env_over = CONFIGS[name]
            env = dict(os.environ)
            env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
            for var, value in env_over.items():
                if value.startswith("+"):   # prepended to a path list
                    value = os.pathsep.join(
                        p for p in (value[1:], env.get(var)) if p)
                env[var] = value
            env["ROS_DOMAIN_ID"] = str(230 - k % 20)
            k += 1
            out = work / f"{name}_{i}.json"
            l0 = loadavg()
            hogs = host_probe.busy_loops(args.hog)
            host_out = work / f"{name}_{i}_host.json"
            steal0 = host_probe.steal_seconds()
            t0 = time.monotonic()
            # the probe runs as long as run_scenario does (start-up and
            # stop included)
            probe = None if args.no_probe else subprocess.Popen(
                [sys.executable, str(ROOT / "benchmarks" / "host_probe.py"),
                 "--duration", str(args.duration + 600),
                 "--priority", str(args.probe_priority),
                 "--json", str(host_out)],
                stdout=subprocess.DEVNULL)
            try:
                res = run_timed(
                    [sys.executable, "-m",
                     "carry_follower.tools.run_scenario",
                     "--mode", "realtime", "--scenario", args.scenario,
                     "--duration", str(args.duration), "--dmin", "0.45",
                     "--dmax", "0.55", "--quiet", "--summary-json",
                     str(out), *extra], env=env, cwd=ROOT)
            finally:
                host_probe.kill_all(hogs)
                if probe is not None:
                    probe.terminate()
                    probe.wait()
            wall = time.monotonic() - t0
            l1 = loadavg()
            if res.returncode != 0 or not out.is_file():
                print(f"{name} run {i + 1} failed ({res.returncode}):\n"
                      f"{res.stderr[-2000:]}", file=sys.stderr)
                continue
            s = json.loads(out.read_text())
            s["host_steal_percent"] = 100.0 * (
                host_probe.steal_seconds() - steal0) / (
                wall * (os.cpu_count() or 1))
            if host_out.is_file():
                host = json.loads(host_out.read_text())
                s.update({k: v for k, v in host.items()
                          if k not in ("probe_stalls", "probe_start")})
                # the stalls of the drive itself, not of the start-up
                if res.drive is not None:
                    s.update(host_probe.window_figures(host, *res.drive))
            rows.append((name, i + 1, s, l0, l1))
            print(f"{name} run {i + 1} done, loadavg {l0} -> {l1}",
                  file=sys.stderr, flush=True)
    print(f"bench_realtime: run_scenario --mode realtime --scenario "
          f"{args.scenario} --duration {args.duration:g} --dmin 0.45 "
          f"--dmax 0.55" + (f", {args.hog} busy loop(s) beside"
                            if args.hog else ""))
    # the CPU latency request (cpu_latency_us) works only through a
    # cpuidle driver
    print(f"cpuidle driver: {cpuidle_driver() or 'not said'} ('none': the "
          f"controller's CPU latency request changes nothing here)")
    w = max(len(k) for k in KEYS)
    print(f"{'':<{w}}  " + "  ".join(f"{n + ' ' + str(i):>12}"
                                     for n, i, *_ in rows))
    for key in KEYS + HOST_KEYS:
        cells = []
        for _, _, s, _, _ in rows:
            v = s.get(key, float("nan"))
            cells.append(f"{v:>12.4g}" if isinstance(v, float)
                         else f"{v:>12}")
        print(f"{key:<{w}}  " + "  ".join(cells))
    print(f"{'loadavg 1 min before':<{w}}  "
          + "  ".join(f"{r[3]:>12}" for r in rows))
    print(f"{'loadavg 1 min after':<{w}}  "
          + "  ".join(f"{r[4]:>12}" for r in rows))
    # the default's targets, run by run (time-shared, 60 s)
    print("targets: " + ", ".join(f"{k} <= {v:g}" for k, v in
                                  TARGETS.items()))
    met = {}
    for name, i, s, _, _ in rows:
        missed = [f"{k} {s.get(k)}" for k, v in TARGETS.items()
                  if not s.get(k, float("inf")) <= v]
        met.setdefault(name, []).append(not missed)
        print(f"  {name} run {i}: "
              + ("met" if not missed else "missed: " + ", ".join(missed)))
    if args.runs > 1:
        # one run says little: the spread between runs is the machine's
        print("  met in " + ", ".join(f"{sum(m)} of {len(m)} {name} runs"
                                      for name, m in met.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
