#!/usr/bin/env python3
"""The figure of docs/rate.md: D(t) on the tight band's `reverse` drive for
the 20 Hz follower (config/20hz.yaml) with and without the leader's command
as intent, at 100 Hz without it, and the default (100 Hz with it), core
simulator::

    python benchmarks/rate_figure.py [--out docs/rate_reverse.png]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from carry_follower.params import load_config, overlay  # noqa: E402
from carry_follower.simulation.scenarios import load_scenario  # noqa: E402
from carry_follower.simulation.sim import simulate  # noqa: E402

TIGHT = {"controller.d_min": 0.45, "controller.d_max": 0.55}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/rate_reverse.png")
    ap.add_argument("--scenario", default="reverse")
    args = ap.parse_args(argv)
    hz20 = overlay("20hz")
    no_intent = {"controller.leader_intent": False}
    runs = {
        "20 Hz (config/20hz.yaml)": load_config(overrides={**hz20, **TIGHT}),
        "20 Hz + intent": load_config(overrides={
            **hz20, **TIGHT, "controller.leader_intent": True}),
        "100 Hz, no intent": load_config(overrides={**TIGHT, **no_intent}),
        "default: 100 Hz + intent": load_config(overrides=TIGHT),
    }
    fig, ax = plt.subplots(figsize=(8, 3.6))
    for label, cfg in runs.items():
        tr = simulate(cfg, load_scenario(args.scenario))
        s = tr.summary()
        ax.plot(tr.t_sub, tr.d_sub, lw=1.2,
                label=f"{label}: {s['violations']} samples out, D in "
                      f"[{s['d_min']:.3f}, {s['d_max']:.3f}]")
        print(f"{label:28s} violations {s['violations']:4d}  D "
              f"[{s['d_min']:.4f}, {s['d_max']:.4f}]  RMS "
              f"{s['d_rms_error']:.4f}")
    for y, ls in ((0.45, "--"), (0.5, ":"), (0.55, "--")):
        ax.axhline(y, color="k", lw=0.8, ls=ls)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("D [m]")
    ax.set_title(f"{args.scenario} on [0.45, 0.55]: one sample of reaction "
                 f"against the leader's full reversal")
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
