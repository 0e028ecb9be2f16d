#!/usr/bin/env python3
"""How fast this machine is right now: the CPU time of one fixed piece of
the suite's own work, the core simulator's run of the 20 Hz follower
(config/20hz.yaml) on the first 2 s of the straight path (40 controller
steps).

On this shared host the same work costs one CPU time for a few seconds,
then about 1.8 times as much for a few seconds, and so on, with the share
of slow seconds changing from hour to hour (about 22 ms
of CPU at the fast speed, 40 ms and more at the slow one).  A timing
means little without that share beside it: run this beside the work to
judge (``--every``) and print the summary at the end (``--summary``).

Prints figures, asserts nothing::

    python benchmarks/machine_speed.py [--runs 5]          # now
    python benchmarks/machine_speed.py --every 10 --log F  # until stopped
    python benchmarks/machine_speed.py --summary F         # F's samples
"""

from __future__ import annotations

import argparse
import signal
import statistics
import sys
import time

#: The reference work: the first 2 s of the straight path.
DURATION_S = 2.0


def _reference():
    """A function that runs the reference work once and returns its CPU
    time in seconds (after one untimed run: imports, caches)."""
    from carry_follower.params import load_config, overlay
    from carry_follower.simulation.scenarios import load_scenario
    from carry_follower.simulation.sim import simulate
    # the 20 Hz follower, so the figure stays that of the same work
    cfg = load_config(overrides=overlay("20hz"))
    sc = load_scenario("straight")
    simulate(cfg, sc, duration=DURATION_S)

    def once() -> float:
        t0 = time.process_time()
        simulate(cfg, sc, duration=DURATION_S)
        return time.process_time() - t0
    return once


def summarize(samples: list[float]) -> str:
    """One line on ``samples`` (CPU seconds of the reference work): their
    median, fastest and slowest.  (No share of a run's own fastest sample:
    a run the host kept slow throughout has no fast sample to compare to.)"""
    if not samples:
        return "machine speed: no sample"
    return (f"machine speed: the reference work took a median of "
            f"{1e3 * statistics.median(samples):.1f} ms of CPU (fastest "
            f"{1e3 * min(samples):.1f} ms, slowest {1e3 * max(samples):.1f} "
            f"ms; {len(samples)} samples)")


def read_log(path: str) -> list[float]:
    with open(path) as fh:
        return [float(line) for line in fh if line.strip()]


def watch(every_s: float, log: str) -> int:
    """Append one sample to ``log`` every ``every_s`` seconds, until
    SIGTERM or SIGINT."""
    once = _reference()
    stop = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.append(True))
    with open(log, "a") as fh:
        while not stop:
            fh.write(f"{once():.6f}\n")
            fh.flush()
            deadline = time.monotonic() + every_s
            while not stop and time.monotonic() < deadline:
                time.sleep(min(0.2, every_s))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5,
                    help="samples taken now, one after the other (default 5)")
    ap.add_argument("--every", type=float, metavar="S",
                    help="take a sample every S seconds until stopped "
                         "(SIGTERM, Ctrl-C), appending to --log")
    ap.add_argument("--log", metavar="FILE",
                    help="the samples' file, one CPU time [s] per line")
    ap.add_argument("--summary", metavar="FILE",
                    help="print the summary of FILE's samples and exit")
    args = ap.parse_args(argv)
    if args.summary:
        try:
            print(summarize(read_log(args.summary)))
        except (OSError, ValueError) as exc:
            print(f"machine speed: cannot read {args.summary}: {exc}",
                  file=sys.stderr)
            return 1
        return 0
    if args.every is not None:
        if not args.every > 0 or not args.log:
            ap.error("--every needs a positive period and --log")
        return watch(args.every, args.log)
    if args.runs < 1:
        ap.error("--runs must be at least 1")
    once = _reference()
    print(summarize([once() for _ in range(args.runs)]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
