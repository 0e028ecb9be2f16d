#!/usr/bin/env python3
"""The falsifier's search against uniform random sampling, at equal and at
a quarter of the budget, on seeded runs.

For each seed, random sampling gets ``--budget`` simulations and CMA-ES
(``falsify --method cma``) a run of its own with a quarter of them, on the same configuration,
band and envelope.  Printed per seed: the worst margin each found, whether
CMA-ES at a quarter of the budget found a margin at least as small as
random sampling with the whole budget, and how many simulations CMA-ES
needed to get there; a plot of the worst margin so far against the
simulations spent.  Asserts nothing::

    .venv/bin/python benchmarks/falsify_vs_random.py --dmin 0.45 --dmax 0.55 \\
        --budget 1000 --seeds 1 2 3 --out docs/falsify_vs_random.png
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from carry_follower.analysis.backends import make_backend  # noqa: E402
from carry_follower.analysis.falsify import (Envelope, falsify,  # noqa: E402
                                    first_reaching)
from carry_follower.params import load_config  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--params-file")
    ap.add_argument("--dmin", type=float, default=0.45)
    ap.add_argument("--dmax", type=float, default=0.55)
    ap.add_argument("--budget", type=int, default=1000,
                    help="random sampling's budget; CMA-ES gets a quarter")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--scheduler")
    ap.add_argument("--out", default="out/falsify_vs_random.png")
    ap.add_argument("--json", help="write the curves and the table here")
    args = ap.parse_args(argv)
    cfg = load_config(args.params_file, {"controller.d_min": args.dmin,
                                         "controller.d_max": args.dmax})
    env = Envelope()
    quarter = args.budget // 4
    rows, curves = [], {}
    with make_backend(args.scheduler, args.workers) as backend:
        for seed in args.seeds:
            t0 = time.monotonic()
            rnd = falsify(cfg, env, args.budget, seed, "random", backend)
            t1 = time.monotonic()
            cm = falsify(cfg, env, quarter, seed, "cma", backend)
            t2 = time.monotonic()
            r_best = rnd.best_so_far[-1]
            c_q = cm.best_so_far[quarter - 1]
            rows.append({
                "seed": seed, "random_budget": args.budget,
                "random_worst_m": r_best,
                "random_at_quarter_m": rnd.best_so_far[quarter - 1],
                "cma_budget": quarter, "cma_worst_m": c_q,
                "cma_sims_to_random_worst": first_reaching(cm.best_so_far,
                                                           r_best),
                "random_violating": sum(e.margin_m < 0 for e in rnd.evals),
                "cma_violating": sum(e.margin_m < 0 for e in cm.evals),
                "wall_random_s": t1 - t0, "wall_cma_s": t2 - t1})
            curves[seed] = (rnd.best_so_far, cm.best_so_far)
            r = rows[-1]
            print(f"seed {seed}: random {args.budget}: {r_best * 1e3:+.2f} mm"
                  f" | CMA-ES {quarter}: {c_q * 1e3:+.2f} mm "
                  f"({'as small or smaller' if c_q <= r_best else 'LARGER'})"
                  f", reached random's worst after "
                  f"{r['cma_sims_to_random_worst']} sims",
                  flush=True)
    print(f"load average {os.getloadavg()}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(
            {"rows": rows, "curves": {str(k): v for k, v in curves.items()}},
            indent=1))
    from carry_follower.analysis import plotting  # noqa: F401 - headless backend
    from matplotlib.figure import Figure
    fig = Figure(figsize=(7.5, 4.2))
    ax = fig.subplots()
    for i, (seed, (r, c)) in enumerate(curves.items()):
        ax.plot(range(1, len(r) + 1), [x * 1e3 for x in r], color=f"C{i}",
                ls="--", label=f"random, seed {seed}")
        ax.plot(range(1, len(c) + 1), [x * 1e3 for x in c], color=f"C{i}",
                label=f"CMA-ES, seed {seed}")
    ax.axvline(quarter, color="k", lw=0.8, ls=":")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("simulations")
    ax.set_ylabel("worst band margin so far [mm]")
    ax.set_title(f"band [{args.dmin}, {args.dmax}], "
                 f"{cfg.controller.constraint_mode} mode")
    ax.legend(fontsize="small")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
