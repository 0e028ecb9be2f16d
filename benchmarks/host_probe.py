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
        [--json OUT]

Prints figures, asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time

from carry_follower.ros.realtime import set_fifo_priority

#: wake-up lateness thresholds counted [s]
THRESHOLDS = (0.001, 0.003, 0.005, 0.010)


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
    due = t0 + period
    while due < end and not stop:
        wait = due - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        now = time.monotonic()
        late.append(now - due)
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
    }
    for thr in THRESHOLDS:
        out[f"probe_over_{thr * 1e3:g}ms"] = sum(x > thr for x in late)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0,
                    help="seconds (SIGTERM ends it sooner, figures kept)")
    ap.add_argument("--priority", type=int, default=90,
                    help="SCHED_FIFO priority (0: time-shared)")
    ap.add_argument("--json", metavar="OUT",
                    help="write the figures to this file as well")
    args = ap.parse_args(argv)
    policy = set_priority(args.priority)
    res = probe(args.duration)
    res["probe_policy"] = policy
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh)
    print(f"host_probe: {args.duration:g} s, 1 kHz sleeper, {policy}; "
          f"steal {res['host_steal_percent']:.2f} % of the CPUs")
    print(f"  wake-up lateness p50 / p99 / p99.9 / max: "
          f"{res['probe_p50_ms']:.3f} / {res['probe_p99_ms']:.3f} / "
          f"{res['probe_p999_ms']:.3f} / {res['probe_max_ms']:.2f} ms")
    print("  wake-ups later than " + ", ".join(
        f"{t * 1e3:g} ms: {res[f'probe_over_{t * 1e3:g}ms']}"
        for t in THRESHOLDS) + f" (of {res['probe_wakeups']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
