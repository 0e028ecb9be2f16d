#!/usr/bin/env python3
"""The recorder process's CPU per recorded message, batched takes against
one callback per message, in one run.

A publisher process sends ``--topics`` Odometry topics at ``--rate`` Hz
each (4 x 200 Hz: the sub-step odometry and twist streams of a realtime
drive); a ``recorder`` process (the node as ``ros2 run`` starts it)
records them with each ``take_period`` of ``--periods``, the
configurations interleaved run by run.  For each run it prints the
recorder's CPU (``/proc``: its user + system time, DDS threads included)
over a ``--window`` of seconds after a warm-up, the messages the bag holds
with a log time in that window, and the CPU per message.  Asserts
nothing::

    python benchmarks/bench_recorder.py [--runs 2] [--window 8]
        [--periods 0,0.02] [--topics 4] [--rate 200]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PUBLISHER = r'''
import sys, time
import rclpy
from nav_msgs.msg import Odometry
n_topics, rate, seconds = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
rclpy.init()
node = rclpy.create_node("bench_recorder_publisher")
pubs = [node.create_publisher(Odometry, f"/bench/odom{i}", 100) for i in range(n_topics)]
msg = Odometry()
t0 = time.monotonic()
k = 0
while time.monotonic() - t0 < seconds:
    for pub in pubs:
        msg.header.stamp.nanosec = k % 1_000_000_000
        pub.publish(msg)
    k += 1
    time.sleep(max(0.0, t0 + k / rate - time.monotonic()))
'''


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def one_run(period: float, args, out: Path) -> tuple[float, int]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    seconds = args.warmup + args.window + 2.0
    pub = subprocess.Popen([sys.executable, "-c", PUBLISHER, str(args.topics),
                            str(args.rate), str(seconds)], env=env)
    topics = [f"/bench/odom{i}" for i in range(args.topics)]
    rec = subprocess.Popen(
        [sys.executable, "-m", "carry_follower.nodes.recorder", "--ros-args",
         "-p", f"output:={out}", "-p", f"take_period:={period}",
         "-p", f"topics:=[{','.join(topics)}]",
         "-p", f"types:=[{','.join(['nav_msgs/msg/Odometry'] * len(topics))}]",
         "--log-level", "warn"], env=env)
    try:
        time.sleep(args.warmup)
        c0, t0 = cpu_s(rec.pid), time.time_ns()
        time.sleep(args.window)
        c1, t1 = cpu_s(rec.pid), time.time_ns()
        pub.wait(timeout=60)
    finally:
        rec.send_signal(2)
        rec.wait(timeout=30)
        if pub.poll() is None:
            pub.kill()
    from carry_follower.io.bag import BagReader
    n = sum(1 for _, _, log_ns, _ in BagReader(out).messages() if t0 <= log_ns < t1)
    return c1 - c0, n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--window", type=float, default=8.0)
    ap.add_argument("--warmup", type=float, default=3.0)
    ap.add_argument("--periods", default="0,0.02")
    ap.add_argument("--topics", type=int, default=4)
    ap.add_argument("--rate", type=float, default=200.0)
    args = ap.parse_args()
    periods = [float(p) for p in args.periods.split(",")]
    results: dict[float, list[float]] = {p: [] for p in periods}
    with tempfile.TemporaryDirectory() as tmp:
        for run in range(args.runs):
            for period in periods:
                cpu, n = one_run(period, args, Path(tmp) / f"bag_{run}_{period}")
                per = 1e6 * cpu / max(n, 1)
                results[period].append(per)
                print(f"run {run + 1} take_period={period:<5g} {n:6d} messages in "
                      f"{args.window:g} s, recorder CPU {cpu:5.2f} s = "
                      f"{per:5.0f} us/message, load {os.getloadavg()[0]:.2f}",
                      flush=True)
    base = periods[0]
    for period in periods[1:]:
        ratios = [b / a for a, b in zip(results[base], results[period])]
        print(f"take_period {period:g} / {base:g}: "
              + ", ".join(f"{r:.2f}" for r in ratios) + " (CPU per message, run by run)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
