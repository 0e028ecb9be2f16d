#!/usr/bin/env python3
"""What the host does to a thread that only sleeps: the floor under any
latency figure measured on this machine.

A reference sleeper wakes every millisecond for ``--duration`` seconds and
records how late each wake-up came; beside it, the CPU time the hypervisor
took from this machine's virtual CPUs (``steal`` in ``/proc/stat``).  On
SCHED_FIFO (``--priority``, where the process may: root or an ``rtprio``
limit) nothing of this machine's time-shared work can delay it, so a
wake-up more than a few milliseconds late on FIFO is the host's doing:
interrupts, the kernel, or the virtual CPU not running at all.  Time-shared
(``--priority 0``) it also sees the guest's own scheduling.

``bench_realtime.py`` runs it beside every realtime drive.  Alone::

    python benchmarks/host_probe.py [--duration 30] [--priority 90]
        [--json OUT] [--busy N]

``--busy N`` runs N busy loops beside the sleeper: on a virtual machine
whose host lets it use fewer CPUs than it has at once, as many busy loops
as CPUs stop the whole machine now and then (100 ms at a time on the
machine of docs/rate.md), fewer do not.

Prints figures, asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time

from carry_follower.ros.realtime import set_fifo_priority

#: wake-up lateness thresholds counted [s]
THRESHOLDS = (0.001, 0.003, 0.005, 0.010)
#: wake-ups later than this are kept with their instant (``probe_stalls``),
#: so a caller can tell the stalls of one window of the run [s]
STALL_S = 0.003
#: the most stalls kept
MAX_STALLS = 10000


def steal_seconds() -> float:
    """CPU time stolen from all of this machine's CPUs since boot [s]
    (``/proc/stat``'s ``steal`` column); NaN where the kernel has none."""
    try:
        with open("/proc/stat") as fh:
            fields = fh.readline().split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def set_priority(priority: int) -> str:
    """SCHED_FIFO at ``priority`` when > 0 and allowed (the nodes' own
    ``ros.realtime.set_fifo_priority``); the policy got."""
    if priority <= 0:
        return "time-shared"
    try:
        set_fifo_priority(priority)
    except PermissionError as exc:
        print(f"host_probe: SCHED_FIFO {priority} refused ({exc}); "
              "time-shared", file=sys.stderr)
        return "time-shared"
    return f"fifo {priority}"


def probe(duration: float, period: float = 0.001) -> dict:
    """Sleep to each instant of a ``period`` grid for ``duration`` seconds
    or until SIGTERM; the wake-up lateness figures [ms] and the steal over
    the run."""
    if duration <= 0 or period <= 0:
        raise ValueError(f"duration {duration}, period {period}: must be > 0")
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    steal0 = steal_seconds()
    t0 = time.monotonic()
    end = t0 + duration
    late = []
    stalls = []     # [instant due (time.monotonic), lateness ms]
    due = t0 + period
    while due < end and not stop:
        wait = due - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        now = time.monotonic()
        late.append(now - due)
        if now - due > STALL_S and len(stalls) < MAX_STALLS:
            stalls.append([due, 1e3 * (now - due)])
        due += period
        if now > due:  # a stall longer than a period: one sample for it
            due = now + period
    wall = time.monotonic() - t0
    steal = steal_seconds() - steal0
    late.sort()
    n = len(late)
    if n == 0:  # ended before its first wake-up
        late = [float("nan")]
    out = {
        "probe_wakeups": n,
        "probe_p50_ms": 1e3 * late[n // 2],
        "probe_p99_ms": 1e3 * late[min(n - 1, int(0.99 * n))],
        "probe_p999_ms": 1e3 * late[min(n - 1, int(0.999 * n))],
        "probe_max_ms": 1e3 * late[-1],
        "host_steal_percent": 100.0 * steal / (wall * (os.cpu_count() or 1)),
        "probe_stalls": stalls,
        "probe_start": t0,
    }
    for thr in THRESHOLDS:
        out[f"probe_over_{thr * 1e3:g}ms"] = sum(x > thr for x in late)
    return out


def window_figures(res: dict, start: float, end: float) -> dict:
    """The probe's stalls (wake-ups later than :data:`STALL_S`) due within
    ``[start, end]`` (``time.monotonic`` instants, this machine's): their
    largest lateness [ms] (0 without one) and how many were later than
    3 and 5 ms."""
    if end < start:
        raise ValueError(f"window [{start}, {end}]: ends before it starts")
    inside = [ms for due, ms in res.get("probe_stalls", ())
              if start <= due <= end]
    return {"probe_window_max_ms": max(inside, default=0.0),
            "probe_window_over_3ms": sum(ms > 3.0 for ms in inside),
            "probe_window_over_5ms": sum(ms > 5.0 for ms in inside)}


def busy_loops(n: int) -> list:
    """``n`` busy loops at normal priority, as processes (end them with
    :func:`kill_all`)."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"])
            for _ in range(n)]


def kill_all(procs) -> None:
    """Kill and reap ``procs`` (:func:`busy_loops`)."""
    for p in procs:
        p.kill()
        p.wait()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0,
                    help="seconds (SIGTERM ends it sooner, figures kept)")
    ap.add_argument("--priority", type=int, default=90,
                    help="SCHED_FIFO priority (0: time-shared)")
    ap.add_argument("--json", metavar="OUT",
                    help="write the figures to this file as well")
    ap.add_argument("--busy", type=int, default=0, metavar="N",
                    help="N busy loops beside the sleeper: a virtual "
                         "machine that may not use all its CPUs at once "
                         "is stopped whole when they do")
    args = ap.parse_args(argv)
    if args.busy < 0:
        ap.error(f"--busy {args.busy}: must be >= 0")
    hogs = busy_loops(args.busy)    # before the priority: not inherited
    policy = set_priority(args.priority)
    try:
        res = probe(args.duration)
    finally:
        kill_all(hogs)
    res["probe_policy"] = policy
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh)
    print(f"host_probe: {args.duration:g} s, 1 kHz sleeper, {policy}"
          + (f", {args.busy} busy loop(s) beside" if args.busy else "")
          + f"; steal {res['host_steal_percent']:.2f} % of the CPUs")
    print(f"  wake-up lateness p50 / p99 / p99.9 / max: "
          f"{res['probe_p50_ms']:.3f} / {res['probe_p99_ms']:.3f} / "
          f"{res['probe_p999_ms']:.3f} / {res['probe_max_ms']:.2f} ms")
    print("  wake-ups later than " + ", ".join(
        f"{t * 1e3:g} ms: {res[f'probe_over_{t * 1e3:g}ms']}"
        for t in THRESHOLDS) + f" (of {res['probe_wakeups']})")
    worst = sorted(res["probe_stalls"], key=lambda x: -x[1])[:10]
    if worst:
        print("  the largest stalls: " + ", ".join(
            f"{ms:.1f} ms at {due - res['probe_start']:.1f} s"
            for due, ms in worst))
    return 0


if __name__ == "__main__":
    sys.exit(main())
