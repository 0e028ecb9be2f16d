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

``--kill-figure PATH`` also plots D and the leader's speed after the
controller dies 1.5 s into the straight drive (core simulator, which the
lockstep nodes equal): without the guard, with a plain stop, and with the
default (the held leader moves with the follower).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from ..analysis.backends import process_pool
from ..analysis.evaluate import BANDS, _drive
from ..params import load_config
from ..simulation.scenarios import HARD_SET, PAPER_SCENARIOS
from ..simulation.sim import simulate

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


KILL_AT_S = 1.5


def kill_runs(duration: float = 5.0) -> dict:
    """D(t) and the leader's speed after the controller dies, per way."""
    from ..simulation.scenarios import load_scenario
    cfg = load_config()
    scenario = load_scenario("straight")
    ways = {"no guard": (cfg, False),
            "guard, plain stop": (cfg.with_overrides(
                {"guard.match_follower": False}), True),
            "guard (default)": (cfg, True)}
    out = {}
    for label, (c, guard) in ways.items():
        tr = simulate(c, scenario, duration, guard=guard,
                      controller_dies_at=KILL_AT_S)
        out[label] = {"t": np.asarray(tr.t_sub), "d": np.asarray(tr.d_sub),
                      "t_cmd": np.asarray(tr.t),
                      "v": np.asarray(tr.cmd_sent)[:, 0] if guard else None,
                      "d_min": float(np.min(tr.d_sub)),
                      "d_max": float(np.max(tr.d_sub))}
        if not guard:
            out[label]["v"] = np.array([scenario.profile.at(t)[0]
                                        for t in tr.t])
    return out


def kill_figure(path) -> dict:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    runs = kill_runs()
    cfg = load_config()
    fig, (ax, av) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    for label, r in runs.items():
        ax.plot(r["t"], r["d"], label=f"{label}: D in [{r['d_min']:.3f}, "
                                       f"{r['d_max']:.3f}] m")
        av.step(r["t_cmd"], r["v"], where="post", label=label)
    for y in (cfg.controller.d_min, cfg.controller.d_max):
        ax.axhline(y, color="k", lw=0.8, ls="--")
    for a in (ax, av):
        a.axvline(KILL_AT_S, color="r", lw=0.8)
        a.grid(alpha=0.3)
    ax.set_ylabel("D [m]")
    ax.set_title("controller killed at 1.5 s (straight drive, band "
                 f"[{cfg.controller.d_min}, {cfg.controller.d_max}])")
    ax.legend(fontsize=8)
    av.set_ylabel("leader's command v [m/s]")
    av.set_xlabel("t [s]")
    av.legend(fontsize=8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return runs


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
    ap.add_argument("--kill-figure", metavar="PNG",
                    help="also plot the controller-kill runs here")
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
    with process_pool(args.jobs) as ex:
        for k, r in enumerate(ex.map(one, jobs, chunksize=2)):
            r["group"] = group_of[r["drive"]]
            rows.append(r)
            if (k + 1) % 20 == 0 or k + 1 == len(jobs):
                print(f"  {k + 1}/{len(jobs)} runs, "
                      f"{time.monotonic() - t0:.0f} s", file=sys.stderr,
                      flush=True)
    table(rows)
    if args.kill_figure:
        runs = kill_figure(args.kill_figure)
        print(f"controller killed at {KILL_AT_S} s (straight, core "
              f"simulator): " + "; ".join(
                  f"{k}: D in [{r['d_min']:.3f}, {r['d_max']:.3f}] m"
                  for k, r in runs.items()))
        print(f"wrote {args.kill_figure}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
