"""Reproduce section V of the paper: four scenarios, paper mode vs baseline.

Runs the straight and the circular path (``config/scenarios.yaml``) with
the bands ``[0.4, 0.6]`` and ``[0.45, 0.55]``, each once with the paper's
distance constraints (eqs. 14-21) and once as the unconstrained baseline
(``constraint_mode: none``: same reference law, same QP, motor limits
only), on the core simulator.  Prints a table of the outcomes beside the
figures the paper reports, writes it as ``reproduction.md`` and
``reproduction.json``, and plots like figs. 13-20 into ``plots/``::

    python -m carry_follower.reproduce --out out/reproduction

Exit status 0 only if every paper-mode run stays inside its band at every
simulator sub-step and no QP failed; 1 otherwise (the failing runs are
named); 2 on a configuration error.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from .metrics import RMS_AFTER_S
from ..params import Config, load_config, paper_faithful_overrides
from ..simulation.scenarios import load_scenario
from ..simulation.sim import simulate

SCENARIOS = ("straight", "circle")
BANDS = ((0.40, 0.60), (0.45, 0.55))
#: ``paper`` and ``none`` are the paper's method and its baseline (with
#: ``params.paper_faithful_overrides``); ``predictive`` is the shipped
#: default (predictive band, feed-forward reference, disturbance observer).
MODES = ("paper", "none", "predictive")
MODE_LABELS = {
    "predictive": "default (predictive band, feed-forward, observer)",
    "paper": "paper mode (constraints of eqs. 14-21)",
    "none": "baseline (motor limits only)",
}

#: D range [min, max] the paper reports in section V-A; for the circular
#: path (section V-B) it gives no numbers.
PAPER_D_RANGE = {
    ("straight", (0.40, 0.60)): (0.401, 0.554),
    ("straight", (0.45, 0.55)): (0.450, 0.545),
}
#: The paper's figures (path, D(t)) of each scenario and band.
PAPER_FIGURES = {
    ("straight", (0.40, 0.60)): "13, 14",
    ("circle", (0.40, 0.60)): "15, 16",
    ("straight", (0.45, 0.55)): "17, 18",
    ("circle", (0.45, 0.55)): "19, 20",
}

#: Paper mode and baseline count as the same run within this [m].
SAME_TOL_M = 1e-6

COLUMNS = (
    # key, header, width, formatter
    ("scenario", "scenario", 8, str),
    ("band", "band [m]", 12, lambda b: f"[{b[0]:.2f}, {b[1]:.2f}]"),
    ("constraint_mode", "mode", 10, str),
    ("d_min", "min D [m]", 9, lambda v: f"{v:.3f}"),
    ("d_max", "max D [m]", 9, lambda v: f"{v:.3f}"),
    ("violations", "violations", 10, str),
    ("time_outside_band_s", "outside [s]", 11, lambda v: f"{v:.3f}"),
    ("d_rms_error", "RMS [m]", 7,
     lambda v: "-" if v is None else f"{v:.4f}"),
    ("solver_failures", "QP fails", 8, str),
    ("paper_d_range", "paper min/max D", 15,
     lambda r: "-" if r is None else f"[{r[0]:.3f}, {r[1]:.3f}]"),
    ("paper_figures", "paper figs", 10, lambda f: f or "-"),
)


def _band_tag(band) -> str:
    return f"{band[0]:.2f}-{band[1]:.2f}"


def _json_safe(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    return v


def case_config(band, mode: str, base: Config | None = None) -> Config:
    """The configuration of one row: ``paper`` and ``none`` are the paper's
    method exactly (``paper_faithful_overrides``), ``predictive`` the
    shipped default; ``band`` applied."""
    over = dict(paper_faithful_overrides()) if mode in ("paper", "none") \
        else {}
    over.update({"controller.d_min": band[0], "controller.d_max": band[1],
                 "controller.constraint_mode": mode})
    if base is None:
        return load_config(overrides=over)
    return base.with_overrides(over)


def run_case(scenario: str, band, mode: str, base: Config | None = None):
    """Simulate one case; return ``(config, trace, summary)``."""
    cfg = case_config(band, mode, base)
    trace = simulate(cfg, load_scenario(scenario))
    return cfg, trace, trace.summary()


def make_row(scenario: str, band, mode: str, summary: dict) -> dict:
    key = (scenario, tuple(band))
    paper = mode == "paper"
    row = {"scenario": scenario, "band": [float(band[0]), float(band[1])],
           "constraint_mode": mode}
    row.update({k: v for k, v in summary.items()
                if k not in ("scenario", "constraint_mode", "band")})
    rng = PAPER_D_RANGE.get(key) if paper else None
    row["paper_d_range"] = list(rng) if rng else None
    row["paper_figures"] = PAPER_FIGURES.get(key) if paper else None
    return _json_safe(row)


def format_table(rows: list[dict]) -> str:
    widths = [max(w, len(h)) for _, h, w, _ in COLUMNS]
    lines = ["  ".join(h.ljust(w) for (_, h, _, _), w in zip(COLUMNS, widths))]
    lines.append("  ".join("-" * w for w in widths))
    for r in rows:
        lines.append("  ".join(
            fmt(r.get(k)).ljust(w)
            for (k, _, _, fmt), w in zip(COLUMNS, widths)).rstrip())
    return "\n".join(lines)


def format_markdown(rows: list[dict], cfg: Config, failures: list[str],
                    plots: dict[str, list[str]]) -> str:
    c, sim = cfg.controller, cfg.sim
    out = [
        "# Reproduction of section V (Nakamura & Kawabe)",
        "",
        "Core simulator, paper parameters from `config/carry_follower.yaml` "
        f"(T_s = {c.ts} s, H_p = {c.horizon}, D^d = {c.d_des} m, "
        f"K_rho = {c.k_rho}, K_alpha = {c.k_alpha}, K_phi = {c.k_phi}, "
        f"Q = diag({c.q_v}, {c.q_omega}), R = diag({c.r_right}, "
        f"{c.r_left})). Mode `paper` applies the distance constraints of "
        "eqs. 14-21; mode `none` is the baseline: same reference law and "
        "QP, motor limits only.",
        "",
        f"D is measured at every simulator sub-step (T_s / {sim.substeps}); "
        "*violations* counts sub-step samples outside the band, "
        "*outside* is the time they cover, *RMS* is the RMS of D - D^d "
        f"after t = {RMS_AFTER_S:g} s, *QP fails* the steps whose QP did not "
        "solve. *paper min/max D* is the range of D the paper reports "
        "(section V-A; it gives none for the circular path).",
        "",
    ]
    heads = [h for _, h, _, _ in COLUMNS]
    out.append("| " + " | ".join(heads) + " |")
    out.append("|" + "|".join("---" for _ in heads) + "|")
    for r in rows:
        out.append("| " + " | ".join(fmt(r.get(k))
                                     for k, _, _, fmt in COLUMNS) + " |")
    out.append("")
    notes = comparison_notes(rows)
    if notes:
        out += [f"- {n}" for n in notes] + [""]
    if failures:
        out.append("**Not reproduced:** " + "; ".join(failures) + ".")
    else:
        out.append("All four paper-mode runs stay inside their band with no "
                   "QP failure.")
    if plots:
        out += ["", "## Plots", ""]
        for title, files in plots.items():
            out.append(f"### {title}")
            out.append("")
            for f in files:
                out.append(f"![{Path(f).stem}]({f})")
            out.append("")
    return "\n".join(out).rstrip() + "\n"


def comparison_notes(rows: list[dict]) -> list[str]:
    """One line per scenario and band: what the constraints changed."""
    notes = []
    by_case: dict[tuple, dict[str, dict]] = {}
    for r in rows:
        key = (r["scenario"], tuple(r["band"]))
        by_case.setdefault(key, {})[r["constraint_mode"]] = r
    for (scenario, band), modes in by_case.items():
        p, n = modes.get("paper"), modes.get("none")
        if p is None or n is None:
            continue
        case = f"{scenario} [{band[0]:.2f}, {band[1]:.2f}]"
        same = p["violations"] == n["violations"] and all(
            p[k] is not None and n[k] is not None
            and abs(p[k] - n[k]) <= SAME_TOL_M
            for k in ("d_min", "d_max", "d_rms_error"))
        if same:
            notes.append(
                f"{case}: the band constraints did not change the outcome "
                f"(paper mode and baseline agree to {SAME_TOL_M:g} m in min "
                "D, max D and RMS).")
        else:
            notes.append(
                f"{case}: baseline D in [{n['d_min']:.3f}, "
                f"{n['d_max']:.3f}] m with {n['violations']} samples "
                f"outside; paper mode D in [{p['d_min']:.3f}, "
                f"{p['d_max']:.3f}] m with {p['violations']}.")
    return notes


def check(rows: list[dict]) -> list[str]:
    """What keeps the paper-mode runs from reproducing the paper's claim."""
    failures = []
    for r in rows:
        if r["constraint_mode"] != "paper":
            continue
        if r["violations"] or r["solver_failures"]:
            failures.append(
                f"{r['scenario']} [{r['band'][0]:.2f}, {r['band'][1]:.2f}] "
                f"paper: {r['violations']} samples outside the band, "
                f"{r['solver_failures']} QP failures")
    return failures


def build_arg_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m carry_follower.reproduce",
        description="Reproduce the paper's section V: straight and circular "
                    "path, bands [0.4, 0.6] and [0.45, 0.55], paper mode "
                    "and unconstrained baseline.")
    ap.add_argument("--out", metavar="DIR", default="out/reproduction",
                    help="output directory (default: %(default)s)")
    ap.add_argument("--params-file", metavar="YAML",
                    help="base ros__parameters file (default: "
                         "config/carry_follower.yaml)")
    ap.add_argument("--no-plots", action="store_true",
                    help="write the table only")
    ap.add_argument("--quiet", action="store_true",
                    help="print the table and the verdict only")
    return ap


def main(argv=None) -> int:
    args = build_arg_parser().parse_args(argv)
    out = Path(args.out)
    say = (lambda *a: None) if args.quiet else \
        (lambda *a: print(*a, file=sys.stderr))
    try:
        base = load_config(args.params_file)
        if not args.no_plots:
            from .plotting import check_dpi_env
            check_dpi_env()
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    plot_dir = out / "plots"
    if not args.no_plots:
        from .plotting import plot_comparison, plot_trace
    rows: list[dict] = []
    plots: dict[str, list[str]] = {}
    for scenario in SCENARIOS:
        for band in BANDS:
            runs = {}
            for mode in MODES:
                t0 = time.perf_counter()
                cfg, trace, summary = run_case(scenario, band, mode, base)
                say(f"ran {scenario} [{band[0]:.2f}, {band[1]:.2f}] {mode}: "
                    f"{summary['violations']} violations, "
                    f"{time.perf_counter() - t0:.2f} s")
                rows.append(make_row(scenario, band, mode, summary))
                runs[mode] = (trace.arrays(), summary)
            if args.no_plots:
                continue
            tag = f"{scenario}_{_band_tag(band)}"
            figs = PAPER_FIGURES.get((scenario, band))
            title = (f"{scenario}, band [{band[0]:.2f}, {band[1]:.2f}] m"
                     + (f" (paper figs. {figs})" if figs else ""))
            arrays, summary = runs["paper"]
            summary = dict(summary, torque_limits=[
                cfg.robot.torque_min, cfg.robot.torque_max])
            files = plot_trace(arrays, summary, plot_dir,
                               prefix=f"{tag}_paper_")
            cmp_path = plot_comparison(
                [(MODE_LABELS[m], *runs[m]) for m in MODES], plot_dir,
                f"{tag}_paper_vs_baseline",
                title=f"{scenario}: distance D(t), paper mode vs baseline, "
                      f"band [{band[0]:.2f}, {band[1]:.2f}] m")
            files.append(cmp_path)
            for f in files:
                say(f"wrote {f}")
            plots[title] = [str(Path(f).relative_to(out)) for f in files]
    failures = check(rows)
    table = format_table(rows)
    print(table)
    (out / "reproduction.md").write_text(
        format_markdown(rows, base, failures, plots))
    (out / "reproduction.json").write_text(json.dumps(_json_safe({
        "rows": rows,
        "passed": not failures,
        "failures": failures,
        "config": base.flat(),
        "plots": plots,
    }), indent=2) + "\n")
    say(f"wrote {out / 'reproduction.md'} and {out / 'reproduction.json'}")
    if failures:
        print("NOT REPRODUCED:")
        for f in failures:
            print(f"  {f}")
        return 1
    print("all four paper-mode runs stay inside their band with no QP "
          "failure")
    return 0


if __name__ == "__main__":
    sys.exit(main())
