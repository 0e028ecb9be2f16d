#!/usr/bin/env python3
"""Start-up time and the joining-process stall, Fast DDS defaults against
the package's profile, in one run.

Each run starts the installed ``leader_sim``, ``follower_sim``,
``follower_controller``, a ``twist_player`` driving the leader (straight
scenario) and a ``recorder`` as separate processes on a fresh domain, and
measures:

* **engaged**: from starting the processes to the controller's ``engaged``
  log line (its first step with fresh leader and follower states);
* **CPU** of each process over 2 s of steady running, and the latency of
  ``leader/odom`` from its stamp to the recorder's receipt (same receiver
  in both configurations: only the transport differs);
* **join**: 2 s into the drive one more process (a paused ``twist_player``)
  joins the graph; the largest gap between consecutive controller steps
  (status stamps, i.e. between torques) from 0.5 s before to 3 s after,
  and the controller's late/skipped cycle counters over the run.

Configurations, interleaved run by run so they share the machine's load:
``default`` (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, no XML),
``profile`` (``share/carry_follower/dds/fastdds_loopback_udp.xml``), and
``profile+default-joiner`` (the system on the profile, the joining process
on defaults, like an outside tool); ``+single`` / ``+events`` choose the
node processes' executor (``CARRY_FOLLOWER_EXECUTOR``; events is the
default for the simulators, controller and Twist source).  Prints counts;
asserts nothing::

    python benchmarks/bench_dds.py [--runs 20] [--configs default,profile]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from carry_follower.control import status as st  # noqa: E402
from carry_follower.ros.processes import (NodeProcess,  # noqa: E402
                                          dds_profile_path, default_prefix,
                                          stop_all, with_dds_profile,
                                          workspace_env)

CONFIGS = ("default", "profile", "profile+default-joiner")
TOPICS = {"/leader/odom": "nav_msgs/msg/Odometry",
          "/follower_controller/status": "std_msgs/msg/Float64MultiArray"}
TS = 0.05


def engaged_log_time(path: Path) -> tuple[float, float] | None:
    """Wall time of the controller's 'engaged' line, and the seconds from
    its node's creation it reports (the rest is process start-up)."""
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return None
    for line in text.splitlines():
        if "]: engaged" in line:
            after = line.rsplit("(", 1)[1].split(" s after")[0]
            return float(line.split("[")[2].split("]")[0]), float(after)
    return None


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        f = fh.read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def one_run(config: str, domain: int, prefix: Path, work: Path,
            join_at_s: float, after_join_s: float) -> dict:
    base = workspace_env(prefix)
    base["ROS_DOMAIN_ID"] = str(domain)
    base["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    for var in ("FASTRTPS_DEFAULT_PROFILES_FILE", "ROS_STATIC_PEERS"):
        base.pop(var, None)
    parts = config.split("+")
    system = (base if parts[0] == "default"
              else with_dds_profile(base, dds_profile_path(prefix)))
    for kind in ("single", "events"):
        if kind in parts:
            system = dict(system, CARRY_FOLLOWER_EXECUTOR=kind)
    joiner_env = base if "default-joiner" in parts else system
    logs = work / f"{config}_{domain}"
    bag = logs / "run.mcap"
    procs = []
    out = {"config": config}
    t0 = time.time()
    try:
        procs.append(NodeProcess("recorder", "recorder", [
            "-p", f"output:={bag}", "-p", f"topics:=[{','.join(TOPICS)}]",
            "-p", f"types:=[{','.join(TOPICS.values())}]"], system, logs))
        for name in ("leader_sim", "follower_sim", "follower_controller"):
            procs.append(NodeProcess(name, name, [], system, logs))
        procs.append(NodeProcess("twist_player", "twist_player",
                                 ["-p", "scenario:=straight"], system, logs))
        ctrl_log = logs / "follower_controller.log"
        deadline = time.monotonic() + 20.0
        engaged = None
        while engaged is None and time.monotonic() < deadline:
            time.sleep(0.05)
            engaged = engaged_log_time(ctrl_log)
        if engaged is None:
            out["engaged_s"] = None
            return out
        out["engaged_s"] = engaged[0] - t0
        out["node_to_engaged_s"] = engaged[1]
        time.sleep(0.5)
        c0 = {p.name: cpu_seconds(p.proc.pid) for p in procs}
        w0 = time.monotonic()
        time.sleep(max(0.0, join_at_s - 0.5))
        c1 = {p.name: cpu_seconds(p.proc.pid) for p in procs}
        w = time.monotonic() - w0
        out["cpu"] = {k: (c1[k] - c0[k]) / w for k in c0}
        t_join = time.time()
        procs.append(NodeProcess("joiner", "twist_player",
                                 ["-p", "enabled:=false"], joiner_env, logs))
        time.sleep(after_join_s)
        out["t_join"] = t_join
    finally:
        stop_all(procs)
    out.update(read_bag(bag, out.get("t_join")))
    return out


def read_bag(bag: Path, t_join: float | None) -> dict:
    from carry_follower.io.bag import BagReader, deserialize
    stamps, lat, late, skipped = [], [], 0, 0
    try:
        msgs = list(BagReader(bag).messages(list(TOPICS)))
    except Exception as exc:  # noqa: BLE001  (a figure, not a test)
        return {"bag_error": str(exc)}
    for topic, type_name, t_ns, cdr in msgs:
        m = deserialize(type_name, cdr)
        if topic == "/leader/odom":
            s = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
            lat.append((t_ns - s) * 1e-9)
            continue
        row = st.decode_many(m.layout.dim[0].label, [m.data])
        if row["readiness"][0] != st.ENGAGED:
            continue
        stamps.append(row["stamp_s"][0])
        late = max(late, int(row["late_cycles"][0]))
        skipped = max(skipped, int(row["skipped_cycles"][0]))
    out = {"late_cycles": late, "skipped_cycles": skipped,
           "odom_latency": lat}
    s = np.sort(np.array(stamps))
    if s.size > 2:
        gaps = np.diff(s)
        out["max_gap_s"] = float(gaps.max())
        if t_join is not None:
            sel = (s[1:] > t_join - 0.5) & (s[1:] < t_join + 3.0)
            out["join_gap_s"] = float(gaps[sel].max()) if sel.any() \
                else None
    return out


def pct(xs, q):
    return float(np.percentile(np.asarray(xs), q)) if len(xs) else np.nan


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--configs", default=",".join(CONFIGS[:2]))
    ap.add_argument("--first-domain", type=int, default=160)
    ap.add_argument("--join-at", type=float, default=2.0,
                    help="join this many seconds after engaged [s]")
    ap.add_argument("--after-join", type=float, default=3.0)
    args = ap.parse_args(argv)
    configs = args.configs.split(",")
    prefix = default_prefix()
    if prefix is None:
        print("build first: make setup", file=sys.stderr)
        return 2
    work = Path(tempfile.mkdtemp(prefix="bench_dds_"))
    results = {c: [] for c in configs}
    load0 = open("/proc/loadavg").read().strip()
    k = 0
    for i in range(args.runs):
        for c in configs:
            domain = args.first_domain + k % 70
            k += 1
            r = one_run(c, domain, prefix, work, args.join_at,
                        args.after_join)
            results[c].append(r)
            eng = r.get("engaged_s")
            print(f"run {i + 1:2d} {c:<24} engaged "
                  f"{'-' if eng is None else f'{eng:5.2f} s'} (node "
                  f"{r.get('node_to_engaged_s', float('nan')):4.2f} s)"
                  f"  join gap "
                  f"{r.get('join_gap_s') or float('nan'):5.3f} s  late "
                  f"{r.get('late_cycles', '-')}  skipped "
                  f"{r.get('skipped_cycles', '-')}", file=sys.stderr,
                  flush=True)
    load1 = open("/proc/loadavg").read().strip()
    print(f"\nbench_dds: {args.runs} runs per configuration, T_s = {TS} s, "
          f"join {args.join_at} s after engaged; loadavg before "
          f"[{load0}] after [{load1}]")
    hdr = (f"{'config':<24} {'engaged<=2s':>11} {'engaged med/max [s]':>20}"
           f" {'node->engaged med/max':>22}"
           f" {'join gap>150ms':>14} {'join gap med/max [s]':>21}"
           f" {'late':>5} {'skip':>5}")
    print(hdr)
    for c in configs:
        rs = results[c]
        eng = [r["engaged_s"] for r in rs if r.get("engaged_s") is not None]
        gaps = [r["join_gap_s"] for r in rs if r.get("join_gap_s")]
        node = [r["node_to_engaged_s"] for r in rs
                if r.get("node_to_engaged_s") is not None]
        print(f"{c:<24} {sum(e <= 2.0 for e in eng):>5}/{len(rs):<5}"
              f" {statistics.median(eng) if eng else np.nan:>9.2f}/"
              f"{max(eng) if eng else np.nan:<10.2f}"
              f" {statistics.median(node) if node else np.nan:>11.2f}/"
              f"{max(node) if node else np.nan:<10.2f}"
              f" {sum(g > 0.150 for g in gaps):>6}/{len(gaps):<7}"
              f" {statistics.median(gaps) if gaps else np.nan:>10.3f}/"
              f"{max(gaps) if gaps else np.nan:<10.3f}"
              f" {sum(r.get('late_cycles', 0) for r in rs):>5}"
              f" {sum(r.get('skipped_cycles', 0) for r in rs):>5}")
    print("\ncost (steady state, before the join):")
    names = ("leader_sim", "follower_sim", "follower_controller",
             "recorder", "twist_player")
    print(f"{'config':<24} {'odom latency p50/p99 [ms]':>26}  CPU [% of a "
          f"core] " + " ".join(f"{n:>10.10}" for n in names))
    for c in configs:
        rs = results[c]
        lat = [x for r in rs for x in r.get("odom_latency", [])]
        cpu = {n: statistics.mean(r["cpu"][n] for r in rs if "cpu" in r)
               for n in names if any("cpu" in r for r in rs)}
        print(f"{c:<24} {pct(lat, 50) * 1e3:>12.2f}/{pct(lat, 99) * 1e3:<13.2f}"
              f"                  "
              + " ".join(f"{cpu.get(n, np.nan) * 100:>10.1f}" for n in names))
    return 0


if __name__ == "__main__":
    sys.exit(main())
