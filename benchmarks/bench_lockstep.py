"""Lockstep speed: wall time and real-time factor of ``run_scenario --mode
lockstep`` with and without recording, in one run.

Each variant runs the real CLI in a fresh interpreter; the figure is the
wall time (and process CPU time) of the drive itself as ``run_scenario``
prints it (node set-up and interpreter start excluded).  The variants are interleaved, ``--repeat``
rounds, so a change in the machine's load hits all of them alike; the
median and the best round are printed, with the load average.

    .venv/bin/python benchmarks/bench_lockstep.py [--scenario straight]
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

LINE = re.compile(r"lockstep: (\d+) steps, ([0-9.]+) s simulated in "
                  r"([0-9.]+) s wall, ([0-9.]+) s CPU")

VARIANTS = [
    ("recording, sub-step states (default)", ["--record"], []),
    ("no recording, sub-step states", [], []),
    ("no recording, control-rate states", [], ["--control-rate-states"]),
    ("recording, control-rate states", ["--record"],
     ["--control-rate-states"]),
]


def run_once(scenario: str, record: bool, extra: list[str], work: Path,
             domain: int) -> tuple[float, float, float]:
    cmd = [sys.executable, "-m", "carry_follower.tools.run_scenario",
           "--mode", "lockstep", "--scenario", scenario, "--quiet", *extra]
    if record:
        bag = Path(tempfile.mkdtemp(dir=work)) / "bag"
        cmd += ["--record", str(bag)]
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    out = subprocess.run(cmd, capture_output=True, text=True, env=env,
                         timeout=300)
    m = LINE.search(out.stderr)
    if out.returncode != 0 or m is None:
        raise RuntimeError(f"{' '.join(cmd)} failed ({out.returncode}):\n"
                           f"{out.stderr[-2000:]}")
    return float(m.group(2)), float(m.group(3)), float(m.group(4))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="straight")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--domain", type=int, default=1 + os.getpid() % 100,
                    help="ROS_DOMAIN_ID of the runs")
    args = ap.parse_args(argv)
    walls: dict[str, list[float]] = {name: [] for name, _, _ in VARIANTS}
    cpus: dict[str, list[float]] = {name: [] for name, _, _ in VARIANTS}
    sim_s = 0.0
    load0 = Path("/proc/loadavg").read_text().split()[:3]
    with tempfile.TemporaryDirectory(prefix="bench_lockstep_") as tmp:
        for _ in range(args.repeat):
            for name, rec, extra in VARIANTS:
                sim_s, wall, cpu = run_once(args.scenario, bool(rec), extra,
                                            Path(tmp), args.domain)
                walls[name].append(wall)
                cpus[name].append(cpu)
    load1 = Path("/proc/loadavg").read_text().split()[:3]
    print(f"lockstep {args.scenario}: {sim_s:.1f} s simulated, "
          f"{args.repeat} rounds; load average {' '.join(load0)} -> "
          f"{' '.join(load1)}")
    print("RTF = simulated / wall time; CPU = the run's process time "
          "(what an unloaded machine's wall time would be)")
    print(f"{'variant':40s} {'wall med':>9s} {'wall min':>9s} "
          f"{'RTF med':>8s} {'RTF max':>8s} {'CPU med':>8s} {'sim/CPU':>8s}")
    for name, _, _ in VARIANTS:
        w, c = walls[name], cpus[name]
        med, best, cmed = statistics.median(w), min(w), statistics.median(c)
        print(f"{name:40s} {med:8.3f}s {best:8.3f}s {sim_s / med:7.1f}x "
              f"{sim_s / best:7.1f}x {cmed:7.3f}s {sim_s / cmed:7.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
