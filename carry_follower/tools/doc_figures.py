"""``python -m carry_follower.tools.doc_figures``: draw the documentation's
figures of the paper's method against the default, D(t) on one drive and
band (core simulator, which the lockstep nodes equal).

Writes ``<out>/<drive>_paper_vs_default.png`` for each drive (default: the
U-turn, the circle and the S-curve on the tight band [0.45, 0.55], the
figures in ``docs/``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

DEFAULT_DRIVES = ("u_turn", "circle", "s_curve")
DEFAULT_OUT = Path(__file__).resolve().parents[2] / "docs"


def draw(drive: str, d_min: float, d_max: float, out: Path) -> Path:
    from ..params import load_config, paper_faithful_overrides
    from ..analysis.plotting import plot_comparison
    from ..simulation.scenarios import load_scenario
    from ..simulation.sim import simulate
    base = load_config(overrides={"controller.d_min": d_min,
                                  "controller.d_max": d_max})
    scenario = load_scenario(drive)
    runs = []
    for label, cfg in (
            ("paper's method", base.with_overrides(paper_faithful_overrides())),
            ("default (predictive band, feed-forward, observer)", base)):
        trace = simulate(cfg, scenario)
        runs.append((label, trace.arrays(), trace.summary()))
    return plot_comparison(
        runs, out, f"{drive}_paper_vs_default",
        title=f"{drive}: D(t), paper's method vs default, "
              f"band [{d_min:.2f}, {d_max:.2f}] m")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m carry_follower.tools.doc_figures",
        description="Draw D(t) of the paper's method against the default "
                    "on drives of config/scenarios.yaml (core simulator).")
    ap.add_argument("--drives", nargs="+", default=list(DEFAULT_DRIVES),
                    metavar="DRIVE", help="drives (default: %(default)s)")
    ap.add_argument("--dmin", type=float, default=0.45)
    ap.add_argument("--dmax", type=float, default=0.55)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, metavar="DIR",
                    help="directory to write to (default: docs/)")
    args = ap.parse_args(argv)
    from ..simulation.scenarios import load_scenario
    try:
        for drive in args.drives:
            load_scenario(drive)
    except (KeyError, ValueError) as exc:
        ap.error(f"unknown drive: {exc}")
    from ..analysis.plotting import check_dpi_env
    try:
        check_dpi_env()
    except ValueError as exc:
        ap.error(str(exc))
    for drive in args.drives:
        print(f"wrote {draw(drive, args.dmin, args.dmax, args.out)}",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
