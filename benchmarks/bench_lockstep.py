"""Lockstep speed: wall time and real-time factor of ``run_scenario --mode
lockstep`` with and without recording, in one run.

Each variant runs the real CLI in a fresh interpreter; the figure is the
wall time (and process CPU time) of the drive itself as ``run_scenario``
prints it (node set-up and interpreter start excluded).  The variants are
interleaved, ``--repeat`` rounds, so a change in the machine's load hits all
of them alike; the median and the best round are printed, with the load
average.

The headline figure (``recording, whole run``) counts everything a user
waits for: the whole process of the recording run (start-up, the drive, the
bag's close, the summary) minus the whole process of the same command for a
``--short`` drive (0.1 s: the start-up and the fixed costs), so

    RTF = drive duration / (wall(drive) - wall(0.1 s drive)),

and the same with the processes' CPU time (user + system of the child,
which the machine's other load does not inflate as much as wall time).

    .venv/bin/python benchmarks/bench_lockstep.py [--scenario straight]
        [--repeat 3] [--params-file config/20hz.yaml] [--only-whole]
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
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


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_once(scenario: str, record: bool, extra: list[str], work: Path,
             domain: int) -> tuple[float, float, float, float, float]:
    """(simulated s, drive wall s, drive CPU s, process wall s, process
    CPU s) of one run."""
    cmd = [sys.executable, "-m", "carry_follower.tools.run_scenario",
           "--mode", "lockstep", "--scenario", scenario, "--quiet", *extra]
    if record:
        bag = Path(tempfile.mkdtemp(dir=work)) / "bag"
        cmd += ["--record", str(bag)]
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    c0, t0 = _children_cpu_s(), time.monotonic()
    out = subprocess.run(cmd, capture_output=True, text=True, env=env,
                         timeout=300)
    wall, cpu = time.monotonic() - t0, _children_cpu_s() - c0
    m = LINE.search(out.stderr)
    if out.returncode != 0 or m is None:
        raise RuntimeError(f"{' '.join(cmd)} failed ({out.returncode}):\n"
                           f"{out.stderr[-2000:]}")
    return (float(m.group(2)), float(m.group(3)), float(m.group(4)), wall,
            cpu)


def whole_run_figures(args, work: Path, extra: list[str]) -> None:
    """The headline: the recording run's whole process beyond a short
    run's, ``--repeat`` interleaved pairs."""
    d_wall, d_cpu, sim_s = [], [], 0.0
    for _ in range(args.repeat):
        sim_s, _, _, wall, cpu = run_once(args.scenario, True, extra, work,
                                          args.domain)
        _, _, _, wall0, cpu0 = run_once(
            args.scenario, True, extra + ["--duration", str(args.short)],
            work, args.domain)
        d_wall.append(wall - wall0)
        d_cpu.append(cpu - cpu0)
        print(f"  round: {wall:.3f} s - {wall0:.3f} s wall, {cpu:.3f} s - "
              f"{cpu0:.3f} s CPU", flush=True)
    w, c = statistics.median(d_wall), statistics.median(d_cpu)
    print(f"recording, whole run ({sim_s:.1f} s drive beyond a "
          f"{args.short:g} s drive's start-up): median {w:.3f} s wall "
          f"-> {sim_s / w:.1f}x real time (best {sim_s / min(d_wall):.1f}x); "
          f"{c:.3f} s CPU -> {sim_s / c:.1f}x (best "
          f"{sim_s / min(d_cpu):.1f}x)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="straight")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--domain", type=int, default=1 + os.getpid() % 100,
                    help="ROS_DOMAIN_ID of the runs")
    ap.add_argument("--short", type=float, default=0.1,
                    help="duration of the start-up run subtracted in the "
                         "whole-run figure [s]")
    ap.add_argument("--params-file", help="an overlay for every run, e.g. "
                    "config/20hz.yaml")
    ap.add_argument("--only-whole", action="store_true",
                    help="only the headline whole-run figure")
    args = ap.parse_args(argv)
    extra = ["--params-file", args.params_file] if args.params_file else []
    walls: dict[str, list[float]] = {name: [] for name, _, _ in VARIANTS}
    cpus: dict[str, list[float]] = {name: [] for name, _, _ in VARIANTS}
    sim_s = 0.0
    load0 = Path("/proc/loadavg").read_text().split()[:3]
    print(f"lockstep {args.scenario}"
          + (f" with {args.params_file}" if args.params_file else "")
          + f", {args.repeat} rounds; load average {' '.join(load0)}",
          flush=True)
    with tempfile.TemporaryDirectory(prefix="bench_lockstep_") as tmp:
        whole_run_figures(args, Path(tmp), extra)
        if args.only_whole:
            print(f"load average after: "
                  f"{' '.join(Path('/proc/loadavg').read_text().split()[:3])}")
            return 0
        for _ in range(args.repeat):
            for name, rec, more in VARIANTS:
                sim_s, wall, cpu, _, _ = run_once(
                    args.scenario, bool(rec), extra + more, Path(tmp),
                    args.domain)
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
