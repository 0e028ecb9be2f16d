"""What the carry guard's slow-down takes from the human and what it buys.

Runs the core simulator (no ROS; it runs the same guard as the
``carry_guard`` node) on the paper's scenarios, the public hard set and
seeded random drives, in the wide and the tight band, three ways: without
the guard, with the guard (stop only), and with the guard's slow-down.  Per
drive: the share of the human's speed command the guard took away
(``sum |v_human - v_sent| / sum |v_human|``, the same for omega), the steps
it held the leader, and the band figures (samples outside, the worst
excursion beyond an edge)::

    python -m carry_follower.tools.guard_eval [--random 20] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from ..evaluate import BANDS, _drive
from ..params import load_config
from ..scenarios import HARD_SET, PAPER_SCENARIOS
from ..sim import simulate

VARIANTS = {
    "no guard": None,
    "guard": {"guard.slowdown": False},
    "slow-down": {"guard.slowdown": True},
}


def one(job) -> dict:
    name, band, variant, extra = job
    over = {"controller.d_min": band[0], "controller.d_max": band[1]}
    over.update(extra or {})
    guard = VARIANTS[variant] is not None
    if guard:
        over.update(VARIANTS[variant])
    cfg = load_config(overrides=over)
    tr = simulate(cfg, _drive(name), guard=guard)
    s = tr.summary()
    d = np.asarray(tr.d_sub)
    out = {"drive": name, "band": list(band), "variant": variant,
           "violations": s["violations"],
           "excursion_m": float(max(0.0, band[0] - d.min(),
                                    d.max() - band[1])),
           "d_min": float(d.min()), "d_max": float(d.max()),
           "removed_v": s.get("guard_removed_v", 0.0),
           "removed_omega": s.get("guard_removed_omega", 0.0),
           "stopped_steps": s.get("guard_stopped_steps", 0),
           "slowed_steps": s.get("guard_slowed_steps", 0)}
    return out


def groups(n_random: int) -> dict[str, list[str]]:
    return {"paper": list(PAPER_SCENARIOS), "hard set": list(HARD_SET),
            "random": [f"random_{k}" for k in range(n_random)]}


def table(rows: list[dict], stream=sys.stdout) -> None:
    by = {}
    for r in rows:
        by.setdefault((r["group"], tuple(r["band"]), r["variant"]),
                      []).append(r)
    print(f"{'drives':9s} {'band':13s} {'variant':10s} {'n':>3s} "
          f"{'outside':>8s} {'worst mm':>9s} {'removed v %':>12s} "
          f"{'max %':>6s} {'removed w %':>12s} {'held':>5s}", file=stream)
    for (g, band, variant), rs in by.items():
        rv = [100 * r["removed_v"] for r in rs]
        rw = [100 * r["removed_omega"] for r in rs]
        print(f"{g:9s} [{band[0]}, {band[1]}] {variant:10s} {len(rs):3d} "
              f"{sum(r['violations'] > 0 for r in rs):4d}/{len(rs):<3d} "
              f"{1000 * max(r['excursion_m'] for r in rs):9.2f} "
              f"{np.mean(rv):12.2f} {max(rv):6.2f} {np.mean(rw):12.2f} "
              f"{sum(r['stopped_steps'] for r in rs):5d}", file=stream)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m carry_follower.tools.guard_eval",
        description=__doc__.splitlines()[0])
    ap.add_argument("--random", type=int, default=20, metavar="N",
                    help="seeded random drives (default 20)")
    ap.add_argument("--jobs", type=int, default=2,
                    help="worker processes (default 2)")
    ap.add_argument("--zone", type=float, metavar="M",
                    help="guard.slowdown_zone for the slow-down variant")
    ap.add_argument("--accel", type=float, metavar="A",
                    help="guard.slowdown_accel for the slow-down variant")
    ap.add_argument("--json", metavar="PATH", help="write every row")
    args = ap.parse_args(argv)
    if args.random < 0 or args.jobs < 1:
        ap.error("--random must be >= 0 and --jobs >= 1")
    extra = {}
    if args.zone is not None:
        extra["guard.slowdown_zone"] = args.zone
    if args.accel is not None:
        extra["guard.slowdown_accel"] = args.accel
    try:
        load_config(overrides=extra)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    jobs, group_of = [], {}
    for g, names in groups(args.random).items():
        for name in names:
            group_of[name] = g
            for band in BANDS:
                for variant in VARIANTS:
                    jobs.append((name, band, variant, extra))
    rows = []
    t0 = time.monotonic()
    with ProcessPoolExecutor(max_workers=args.jobs) as ex:
        for k, r in enumerate(ex.map(one, jobs, chunksize=2)):
            r["group"] = group_of[r["drive"]]
            rows.append(r)
            if (k + 1) % 20 == 0 or k + 1 == len(jobs):
                print(f"  {k + 1}/{len(jobs)} runs, "
                      f"{time.monotonic() - t0:.0f} s", file=sys.stderr,
                      flush=True)
    table(rows)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
