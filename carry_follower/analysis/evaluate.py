"""How much the shipped controller beats the paper's, and what each part buys.

Runs the core simulator (no ROS) in parallel over

* the *ablation*: the paper's method, then the predictive band with the
  paper's reference ("no feed-forward"), the full mode without the barrier
  decay (``band_decay = 1``: the band alone), without the disturbance
  observer, and the full default, on the paper's scenarios and the public
  hard set, both bands;
* *random drives*: ``--random N`` seeded drives (``scenarios.random_drive``)
  in both bands, the paper's method and the default.

A drive is counted as *physically impossible* in a band when a step of the
leader's command forces the distance out of the band from ``D^d`` whatever
the follower does (``feasibility.py``: it learns of the step one sample
late and then has only its motors); those are listed and kept out of the
violation count, never dropped quietly::

    python -m carry_follower.evaluate [--random 200] [--out DIR] [--jobs N]

Beside every run of the shipped default that left the band it reports the
drive's clairvoyant margin (:mod:`.clairvoyant`: what any follower with the
same motors keeps knowing the drive in advance; ``--clairvoyant all`` for
every variant's violations, ``none`` to skip).  Runs go to
local processes, or to a Dask scheduler with ``--scheduler ADDRESS``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from .feasibility import forced_excursions, forced_out_of_band
from .backends import (LocalBackend, add_backend_args, make_backend,
                       map_with_progress)
from ..params import (Config, ParameterError, load_config,
                      paper_faithful_overrides, read_params_file)
from ..simulation.scenarios import HARD_SET, PAPER_SCENARIOS, load_scenario, random_drive
from ..simulation.sim import simulate

BANDS = ((0.40, 0.60), (0.45, 0.55))

#: The ablation's variants: label -> overrides on the shipped config.
VARIANTS = {
    "paper": paper_faithful_overrides(),
    "no feed-forward": {"controller.reference_mode": "paper"},
    "no decay": {"controller.band_decay": 1.0},
    "no observer": {"controller.disturbance_observer": False},
    "default": {},
}


def _drive(name: str):
    if name.startswith("random_"):
        return random_drive(int(name[len("random_"):]))
    return load_scenario(name)


#: Model mismatch cases: the plant's parameter scaled against the model's.
MISMATCH = (("viscous_friction", 1.3), ("viscous_friction", 0.7),
            ("mass", 1.3), ("mass", 0.7), ("yaw_inertia", 1.3),
            ("yaw_inertia", 0.7))


def run_case(job) -> dict:
    """One simulation: ``(variant, drive, band[, (robot key, factor)])``
    -> a result row."""
    variant, name, band = job[:3]
    mismatch = job[3] if len(job) > 3 else None
    base = job[4] if len(job) > 4 else {}
    over = dict(base)
    over.update(VARIANTS[variant])
    over.update({"controller.d_min": band[0], "controller.d_max": band[1]})
    cfg = load_config(overrides=over)
    sc = _drive(name)
    plant = None
    if mismatch is not None:
        key, f = mismatch
        plant = cfg.robot.replace(**{key: getattr(cfg.robot, key) * f})
    t0 = time.perf_counter()
    tr = simulate(cfg, sc, plant=plant)
    s = tr.summary()
    exc = forced_excursions(tr, cfg.robot, cfg.leader, sc.profile,
                            cfg.controller.d_des)
    t_sub, d_sub = np.asarray(tr.t_sub), np.asarray(tr.d_sub)
    settled = (t_sub >= 8.0) & (t_sub < sc.duration - 1.0)
    return {"variant": variant, "drive": name, "band": list(band),
            "mismatch": list(mismatch) if mismatch else None,
            "settled_err_m": float(np.max(np.abs(d_sub[settled]
                                                 - cfg.controller.d_des)))
            if settled.any() else math.nan,
            "violations": s["violations"], "d_min": s["d_min"],
            "d_max": s["d_max"], "rms": s["d_rms_error"],
            "solver_failures": s["solver_failures"],
            "step_p99_us": s["step_time_p99_us"],
            "impossible": forced_out_of_band(
                exc, cfg.controller.d_des, band[0], band[1]),
            "worst_forced_m": min((e for _, e in exc), default=0.0,
                                  key=lambda e: -abs(e)),
            "wall_s": time.perf_counter() - t0}


def run_all(jobs, workers, progress=True) -> list[dict]:
    """Every job's row, in job order; ``workers`` is a worker count (local
    processes) or a backend (:mod:`.backends`: local or Dask)."""
    if isinstance(workers, int):
        with LocalBackend(workers) as backend:
            return run_all(jobs, backend, progress)
    return map_with_progress(workers, run_case, jobs, progress)


def clairvoyant_case(job) -> dict:
    """``(drive, band, base overrides)`` -> the clairvoyant bound's summary
    on that drive and band (:mod:`.clairvoyant`), warm-started from the
    default follower."""
    from .clairvoyant import clairvoyant_bound
    name, band, base = job
    over = dict(base)
    over.update({"controller.d_min": band[0], "controller.d_max": band[1]})
    return clairvoyant_bound(load_config(overrides=over),
                             _drive(name)).summary()


def _violating(rows, variants=None):
    return [r for r in rows if r["violations"] and not r.get("mismatch")
            and (variants is None or r["variant"] in variants)]


def add_clairvoyant(rows: list[dict], backend, base=None,
                    variants=None) -> None:
    """Beside every row that left the band (of ``variants``, default all;
    model-mismatch rows excepted: their plant is not the model),
    ``clairvoyant_margin_m``: the largest margin any follower with the same
    motors keeps on that drive and band knowing it in advance.  One solve
    per (drive, band)."""
    bad = _violating(rows, variants)
    keys = list(dict.fromkeys((r["drive"], tuple(r["band"])) for r in bad))
    if not keys:
        return
    print(f"clairvoyant bound: {len(keys)} (drive, band) pair(s) with "
          "violations", file=sys.stderr)
    res = dict(zip(keys, backend.map(
        clairvoyant_case, [(d, b, dict(base or {})) for d, b in keys])))
    for r in bad:
        cv = res[(r["drive"], tuple(r["band"]))]
        r["clairvoyant_margin_m"] = cv["margin_m"]
        r["clairvoyant_status"] = cv["status"]


def violation_table(rows: list[dict]) -> str:
    """Every row that left the band, with its clairvoyant margin."""
    bad = _violating(rows)
    lines = [f"{'variant':16s} {'drive':18s} {'band':12s} {'samples':>7s} "
             f"{'D range [m]':>16s} {'clairvoyant [mm]':>16s}"]
    for r in bad:
        cv = r.get("clairvoyant_margin_m")
        lines.append(
            f"{r['variant']:16s} {r['drive']:18s} "
            f"[{r['band'][0]:.2f},{r['band'][1]:.2f}] {r['violations']:>7d} "
            f"[{r['d_min']:.3f}, {r['d_max']:.3f}] "
            + (f"{cv * 1e3:>+16.2f}" if cv is not None else f"{'-':>16s}")
            + ("  (one-step bound: impossible)" if r["impossible"] else ""))
    return "\n".join(lines)


def ablation_table(rows: list[dict]) -> str:
    """Per variant: violating cases (possible ones), samples outside, mean
    RMS on the paper's four scenarios."""
    lines = [f"{'variant':16s} {'cases out of band':>18s} "
             f"{'samples out':>11s} {'worst D [m]':>16s} "
             f"{'RMS paper 4 [m]':>15s}"]
    for v in VARIANTS:
        rs = [r for r in rows if r["variant"] == v]
        if not rs:
            continue
        poss = [r for r in rs if not r["impossible"]]
        bad = [r for r in poss if r["violations"]]
        rms = [r["rms"] for r in rs if r["drive"] in PAPER_SCENARIOS]
        lo = min(r["d_min"] for r in rs)
        hi = max(r["d_max"] for r in rs)
        lines.append(f"{v:16s} {len(bad):>8d} of {len(poss):<7d} "
                     f"{sum(r['violations'] for r in poss):>11d} "
                     f"[{lo:.3f}, {hi:.3f}] {np.mean(rms):>15.4f}")
    return "\n".join(lines)


def case_table(rows: list[dict]) -> str:
    """Violations per drive and band for every variant."""
    variants = [v for v in VARIANTS if any(r["variant"] == v for r in rows)]
    drives = list(dict.fromkeys(r["drive"] for r in rows))
    head = f"{'drive':18s} {'band':12s} " + " ".join(
        f"{v:>15s}" for v in variants)
    lines = [head]
    for d in drives:
        for b in BANDS:
            cell = []
            imp = False
            for v in variants:
                (r,) = [r for r in rows if r["variant"] == v
                        and r["drive"] == d and tuple(r["band"]) == b]
                imp = imp or r["impossible"]
                cell.append(f"{r['violations']:>5d} {r['rms']:.4f}")
            lines.append(f"{d:18s} [{b[0]:.2f},{b[1]:.2f}] " + " ".join(
                f"{c:>15s}" for c in cell) + ("  (impossible)" if imp
                                               else ""))
    return "\n".join(lines)


def random_summary(rows: list[dict]) -> str:
    lines = []
    for v in dict.fromkeys(r["variant"] for r in rows):
        for b in BANDS:
            rs = [r for r in rows if r["variant"] == v
                  and tuple(r["band"]) == b]
            imp = [r for r in rs if r["impossible"]]
            poss = [r for r in rs if not r["impossible"]]
            bad = [r for r in poss if r["violations"]]
            lines.append(
                f"{v:10s} [{b[0]:.2f}, {b[1]:.2f}]: {len(bad)} of "
                f"{len(poss)} possible drives leave the band "
                f"({sum(r['violations'] for r in poss)} samples); "
                f"{len(imp)} impossible ({sum(bool(r['violations']) for r in imp)}"
                f" of them left it)")
            if bad:
                lines.append("    left the band: " + ", ".join(
                    f"{r['drive']} ({r['violations']})" for r in bad[:20]))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m carry_follower.evaluate",
        description=__doc__.split("\n\n")[0])
    ap.add_argument("--random", type=int, default=200, metavar="N",
                    help="random drives per band (default: %(default)s; "
                         "0 for none)")
    ap.add_argument("--no-ablation", action="store_true",
                    help="random drives only")
    ap.add_argument("--variants", nargs="+", default=["paper", "default"],
                    choices=list(VARIANTS),
                    help="variants run on the random drives (default: "
                         "%(default)s)")
    ap.add_argument("--mismatch", action="store_true",
                    help="also the circle and the straight path with the "
                         "plant's mass, friction and yaw inertia at "
                         "+-30 %% of the model's")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                    help="worker processes (default: all cores)")
    ap.add_argument("--clairvoyant", choices=("default", "all", "none"),
                    default="default",
                    help="compute the clairvoyant margin beside the "
                         "violations of the default variant (default), of "
                         "every variant (all: one NLP per drive and band, "
                         "slow with the paper's many), or none")
    add_backend_args(ap, workers_flag=None)
    ap.add_argument("--out", metavar="DIR", help="write evaluation.json")
    ap.add_argument("--params-file", metavar="YAML", action="append",
                    default=[],
                    help="ros__parameters overlay(s) on the shipped "
                         "config, applied before each variant's own "
                         "settings (e.g. config/20hz.yaml: the whole "
                         "evaluation at that rate); repeatable")
    args = ap.parse_args(argv)
    base = {}
    for f in args.params_file:
        try:
            base.update({k: v for k, v in read_params_file(f).items()
                         if k.partition(".")[0] in Config.GROUPS})
            load_config(overrides=base)
        except (OSError, ParameterError) as exc:
            ap.error(f"--params-file {f}: {exc}")
    if base:
        c = load_config(overrides=base).controller
        print(f"config: T_s {c.ts} s, H_p {c.horizon} "
              f"({c.ts * c.horizon:.2f} s look-ahead), overlays "
              f"{', '.join(args.params_file)}", file=sys.stderr)
    try:
        backend = make_backend(args.scheduler, args.jobs,
                               args.scheduler_timeout)
    except ValueError as exc:
        ap.error(str(exc))
    with backend:
        return _run(args, base, backend)


def _run(args, base, backend) -> int:
    print(f"evaluate: on {backend.describe()}", file=sys.stderr)
    rows: list[dict] = []
    if not args.no_ablation:
        jobs = [(v, d, b, None, base) for v in VARIANTS
                for d in PAPER_SCENARIOS + HARD_SET for b in BANDS]
        print(f"ablation: {len(jobs)} runs on {backend.describe()}",
              file=sys.stderr)
        abl = run_all(jobs, backend)
        rows += abl
        print("Per drive: violations (sub-step samples outside the band) "
              "and RMS(D - D^d) after 2 s")
        print(case_table(abl))
        print()
        print("What each part buys (paper scenarios and hard set, both "
              "bands; impossible cases left out of the count):")
        print(ablation_table(abl))
        print()
    if args.mismatch:
        jobs = [(v, d, (0.45, 0.55), m, base)
                for v in ("paper", "no observer", "default")
                for d in PAPER_SCENARIOS for m in MISMATCH]
        print(f"model mismatch: {len(jobs)} runs", file=sys.stderr)
        mm = run_all(jobs, backend)
        rows += mm
        print("Model mismatch, band [0.45, 0.55]: violations, and max "
              "|D - D^d| from 8 s until the final stop [m]")
        print(f"{'drive':9s} {'plant':22s} " + " ".join(
            f"{v:>18s}" for v in ("paper", "no observer", "default")))
        for d in PAPER_SCENARIOS:
            for m in MISMATCH:
                cells = []
                for v in ("paper", "no observer", "default"):
                    (r,) = [r for r in mm if r["variant"] == v
                            and r["drive"] == d and r["mismatch"] == list(m)]
                    cells.append(f"{r['violations']:>5d} "
                                 f"{r['settled_err_m']:.4f}")
                print(f"{d:9s} {m[0] + ' x' + str(m[1]):22s} " + " ".join(
                    f"{c:>18s}" for c in cells))
        print()
    if args.random > 0:
        jobs = [(v, f"random_{i}", b, None, base) for v in args.variants
                for i in range(args.random) for b in BANDS]
        print(f"random drives: {len(jobs)} runs on {backend.describe()}",
              file=sys.stderr)
        rnd = run_all(jobs, backend)
        rows += rnd
        print(f"Random drives (seeds 0-{args.random - 1}):")
        print(random_summary(rnd))
    which = {"default": ["default"], "all": None,
             "none": []}[args.clairvoyant]
    if which != [] and _violating(rows, which):
        add_clairvoyant(rows, backend, base, which)
        print()
        print("Violations, with the clairvoyant margin (the largest any "
              "follower with the same motors keeps on that drive, knowing "
              "it in advance):")
        print(violation_table(_violating(rows, which)))
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "evaluation.json").write_text(json.dumps(
            [{k: (None if isinstance(v, float) and not math.isfinite(v)
                  else v) for k, v in r.items()} for r in rows], indent=1))
        print(f"wrote {out / 'evaluation.json'}", file=sys.stderr)
    possible_bad = [r for r in rows if r["variant"] == "default"
                    and not r["impossible"] and r["violations"]]
    return 1 if possible_bad else 0


if __name__ == "__main__":
    sys.exit(main())
