"""``analyze_bag BAG [BAG ...]``: summary and plots from recorded bags.

Reads only the bag (it works on a bag from another machine): leader and
follower odometry and the controller's status records, and in a bag of the
MuJoCo world (``run_scenario --world mujoco``) the load's slide, its drops
and the world's ``/diagnostics`` (``load_dropped``, ``load_force_max``,
``wheel_slip_max``).  One bag: prints the
same summary ``run_scenario --summary-json`` writes (the same code computes
both) and, with ``--plots``, the figures.  Several bags: one comparison
table and an overlay of D(t).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..analysis.rundata import RunData, add_world_message
from ..io.bag import BagError, BagReader, deserialize, normalize_type_name
from ..analysis.metrics import TIMING_KEYS
from ..simulation.sim import print_summary

WANTED = ("/leader/odom", "/follower/odom", "/follower_controller/status")
#: A MuJoCo world's load (its drops, end force and wheel slip), where a bag
#: has it.
WORLD_WANTED = ("/load/slide", "/load/dropped", "/diagnostics")
ODOMETRY = "nav_msgs/msg/Odometry"
COMPARE_KEYS = ("d_min", "d_max", "violations", "time_outside_band_s",
                "d_rms_error", "steps", "solver_failures", "slack_max",
                "step_time_median_us", "load_dropped", "load_force_max")


def load_run(path, reader: BagReader | None = None) -> RunData:
    """A :class:`RunData` from a bag (bare .mcap or rosbag2 directory)."""
    from ..ros.cdr import odometry_state
    from ..ros.convert import Rejected
    reader = BagReader(path) if reader is None else reader
    topics = reader.topics()
    missing = [t for t in WANTED[:2] if t not in topics]
    if missing:
        raise BagError(f"{path}: no {', '.join(missing)} recorded "
                       f"(topics: {sorted(topics)})")
    wrong = {t: topics[t] for t in WANTED[:2]
             if normalize_type_name(topics[t]) != ODOMETRY}
    if wrong:
        raise BagError(f"{path}: {wrong}: expected {ODOMETRY}")
    data = RunData()
    wanted = WANTED + tuple(t for t in WORLD_WANTED if t in topics)
    for topic, type_name, _, cdr in reader.messages(wanted):
        if topic in WORLD_WANTED:
            add_world_message(data, topic, deserialize(type_name, cdr))
            continue
        if topic == "/follower_controller/status":
            msg = deserialize(type_name, cdr)
            label = msg.layout.dim[0].label if msg.layout.dim else ""
            data.add_status(label, msg.data)
            continue
        try:
            # straight from the CDR bytes: the checks and the result of
            # odometry_to_state on the message, without its objects
            stamp, pose, twist = odometry_state(cdr)
        except Rejected:
            continue
        data.add_odom("leader" if topic == "/leader/odom" else "follower",
                      stamp, pose, twist)
    return data


def bag_summary(path) -> tuple[RunData, dict]:
    """The run and its summary; ``bag_complete`` is false for a bag whose
    recorder never closed it (killed): read up to its last complete
    chunk."""
    reader = BagReader(path)
    data = load_run(path, reader)
    s = data.summary()
    s["bag"] = str(path)
    s["bag_complete"] = reader.complete
    if not reader.complete:
        end = reader.end_time_ns
        start = reader.start_time_ns
        span = (end - start) * 1e-9 if end is not None and start is not None \
            else 0.0
        print(f"warning: {path}: not closed (no summary; was the recorder "
              f"killed?): read {reader.message_count} messages, {span:.2f} "
              f"s, up to its last complete chunk", file=sys.stderr)
    return data, s


def comparison_table(summaries: list[dict]) -> str:
    names = [Path(s["bag"]).name for s in summaries]
    w = max(len(k) for k in COMPARE_KEYS)
    cw = max(12, *(len(n) for n in names))
    lines = [" " * w + "  " + "  ".join(f"{n:>{cw}}" for n in names)]
    for k in ("band",) + COMPARE_KEYS:
        cells = []
        for s in summaries:
            v = s.get(k, "-")
            if isinstance(v, float):
                v = f"{v:.4g}"
            elif isinstance(v, list):
                v = "[" + ", ".join(f"{x:g}" for x in v) + "]"
            cells.append(f"{str(v):>{cw}}")
        lines.append(f"{k:<{w}}  " + "  ".join(cells))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="analyze_bag", description=__doc__
                                 .splitlines()[0])
    ap.add_argument("bags", nargs="+", metavar="BAG")
    ap.add_argument("--summary-json", metavar="PATH",
                    help="write the summary (a list for several bags)")
    ap.add_argument("--plots", metavar="DIR", help="write PNG plots here")
    args = ap.parse_args(argv)
    if args.plots:
        from ..analysis.plotting import check_dpi_env
        try:
            check_dpi_env()
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    runs = []
    for b in args.bags:
        try:
            runs.append((b,) + bag_summary(b))
        except (BagError, ValueError, OSError) as exc:
            print(f"error: {b}: {exc}", file=sys.stderr)
            return 1
    if len(runs) == 1:
        print(f"bag {runs[0][0]}:")
        print_summary(runs[0][2])
    else:
        print(comparison_table([r[2] for r in runs]))
        print("(" + ", ".join(TIMING_KEYS) + " are the recording machine's)")
    if args.summary_json:
        out = runs[0][2] if len(runs) == 1 else [r[2] for r in runs]
        Path(args.summary_json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.summary_json).write_text(json.dumps(out, indent=2))
    if args.plots:
        from ..analysis.plotting import plot_comparison, plot_trace
        paths = []
        for b, data, s in runs:
            prefix = Path(b).name.removesuffix(".mcap") + "_"
            paths += plot_trace(data.arrays(), s, args.plots, prefix=prefix)
        if len(runs) > 1:
            paths.append(plot_comparison(
                [(Path(b).name, d.arrays(), s) for b, d, s in runs],
                args.plots, "comparison"))
        for p in paths:
            print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
