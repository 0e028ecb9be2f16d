"""``robustness``: the controller of the shipped configuration over the
paper's scenarios and the hard set, under each fault alone and all
together, for both bands, on the core simulator (in parallel).

Cases:

* ``drop``: 10 % of the leader and follower odometry, of the torques and
  of the leader's commands lost;
* ``delay``: leader and follower odometry 50 ms late (the command on time);
* ``delay_cmd``: the odometry and the leader's command 50 ms late;
* ``noise``: 5 mm / 0.01 rad Gaussian noise on both odometries (declared
  to the controller: ``inputs.pose_noise``, ``inputs.yaw_noise``);
* ``rate``: leader odometry at 20 Hz instead of 200 Hz, not synchronized
  with the control instants (25 ms phase);
* ``mass±``, ``friction±``, ``inertia±``: the plant's mass, viscous friction
  or yaw inertia 30 % off the controller's model;
* ``all+`` / ``all-``: drop, delay, noise and rate together, with every
  plant parameter +30 % / -30 %.

Prints one line per run (violations, min/max D, RMS of D - D^d, the largest
band margin) and a summary per case and band.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from ..analysis.backends import process_pool
from ..simulation import scenarios as sc
from ..simulation.faults import FaultSpec, input_overrides, spec_from_mapping
from ..params import load_config

BANDS = ((0.40, 0.60), (0.45, 0.55))
NOISE = {"pose_noise": 0.005, "yaw_noise": 0.01}
STATE_FAULTS = {
    "drop": {"leader_odom": {"drop": 0.1}, "follower_odom": {"drop": 0.1},
             "wheel_torques": {"drop": 0.1}, "leader_cmd": {"drop": 0.1}},
    "delay": {"leader_odom": {"delay": 0.05},
              "follower_odom": {"delay": 0.05}},
    "delay_cmd": {"leader_odom": {"delay": 0.05},
                  "follower_odom": {"delay": 0.05},
                  "leader_cmd": {"delay": 0.05}},
    "noise": {"leader_odom": dict(NOISE), "follower_odom": dict(NOISE)},
    "rate": {"leader_odom": {"rate": 20.0, "rate_offset": 0.025}},
}
PLANT = {"mass": "mass", "friction": "viscous_friction",
         "inertia": "yaw_inertia"}
MISMATCH = 0.3


def _merge(*specs: dict) -> dict:
    out: dict = {}
    for s in specs:
        for stream, body in s.items():
            out.setdefault(stream, {}).update(body)
    return out


def cases() -> dict[str, tuple[dict | None, dict]]:
    """``{name: (fault mapping or None, {plant field: factor})}``."""
    out: dict = {"nominal": (None, {})}
    for name, f in STATE_FAULTS.items():
        out[name] = (f, {})
    for name, fld in PLANT.items():
        out[f"{name}+"] = (None, {fld: 1 + MISMATCH})
        out[f"{name}-"] = (None, {fld: 1 - MISMATCH})
    everything = _merge(*STATE_FAULTS.values())
    out["all+"] = (everything, {f: 1 + MISMATCH for f in PLANT.values()})
    out["all-"] = (everything, {f: 1 - MISMATCH for f in PLANT.values()})
    return out


def default_scenarios() -> list[str]:
    return list(sc.PAPER_SCENARIOS) + list(sc.HARD_SET)


def run_case(job: tuple) -> dict:
    """One run (in a worker process)."""
    from ..simulation.sim import simulate
    scenario, band, case, seed, params_file = job[:5]
    # the intent: None (the parameters'), True or False; its extra delay
    intent = job[5] if len(job) > 5 else None
    intent_delay = job[6] if len(job) > 6 else 0.0
    fault_map, plant_factors = cases()[case]
    spec = None
    over = {"controller.d_min": band[0], "controller.d_max": band[1]}
    if intent is not None:
        over["controller.leader_intent"] = bool(intent)
    if fault_map is not None:
        spec = spec_from_mapping({"seed": seed, **fault_map})
        over.update({k: v for k, v in input_overrides(spec).items() if v})
    cfg = load_config(params_file, over)
    plant = None
    if plant_factors:
        r = cfg.robot
        plant = r.replace(**{f: getattr(r, f) * k
                             for f, k in plant_factors.items()})
    t0 = time.perf_counter()
    trace = simulate(cfg, sc.load_scenario(scenario), plant=plant,
                     faults=spec, intent_delay_s=intent_delay)
    s = trace.summary()
    return {"scenario": scenario, "band": list(band), "case": case,
            "seed": seed, "violations": s["violations"],
            "time_outside_band_s": s["time_outside_band_s"],
            "d_min": s["d_min"], "d_max": s["d_max"],
            "d_rms_error": s["d_rms_error"],
            "band_margin_max": s.get("band_margin_max", 0.0),
            "discarded_states": s.get("discarded_states", 0),
            "fallbacks": s["fallbacks"],
            "solver_failures": s["solver_failures"],
            "constraint_mode": cfg.controller.constraint_mode,
            "reference_mode": cfg.controller.reference_mode,
            "wall_s": time.perf_counter() - t0}


def print_runs(rows, stream=None) -> None:
    stream = stream or sys.stdout
    print(f"{'scenario':<14} {'band':<12} {'case':<10} {'viol':>5} "
          f"{'out [s]':>7} {'min D':>7} {'max D':>7} {'RMS':>7} "
          f"{'margin':>7}", file=stream)
    for r in rows:
        b = r["band"]
        print(f"{r['scenario']:<14} [{b[0]:.2f},{b[1]:.2f}] {r['case']:<10} "
              f"{r['violations']:>5} {r['time_outside_band_s']:>7.3f} "
              f"{r['d_min']:>7.4f} {r['d_max']:>7.4f} "
              f"{r['d_rms_error']:>7.4f} {r['band_margin_max']:>7.4f}",
              file=stream)


def print_summary(rows, stream=None) -> None:
    stream = stream or sys.stdout
    """Per case and band: scenarios held, total violations, worst D."""
    print(f"\n{'case':<10} {'band':<12} {'held':>7} {'viol':>6} "
          f"{'min D':>7} {'max D':>7} {'mean RMS':>8}  failing", file=stream)
    keys = []
    for r in rows:
        k = (r["case"], tuple(r["band"]))
        if k not in keys:
            keys.append(k)
    for case, band in keys:
        rs = [r for r in rows if r["case"] == case
              and tuple(r["band"]) == band]
        bad = [r["scenario"] for r in rs if r["violations"]]
        rms = sum(r["d_rms_error"] for r in rs) / len(rs)
        print(f"{case:<10} [{band[0]:.2f},{band[1]:.2f}] "
              f"{len(rs) - len(bad):>3}/{len(rs):<3} "
              f"{sum(r['violations'] for r in rs):>6} "
              f"{min(r['d_min'] for r in rs):>7.4f} "
              f"{max(r['d_max'] for r in rs):>7.4f} {rms:>8.4f}  "
              + (", ".join(bad) if bad else "-"), file=stream)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="robustness", description="The shipped controller under each "
        "fault alone and all together, on the core simulator.")
    ap.add_argument("--scenarios", nargs="+", metavar="NAME",
                    help="default: the paper's scenarios and the hard set")
    ap.add_argument("--cases", nargs="+", metavar="CASE",
                    help="default: all of " + ", ".join(cases()))
    ap.add_argument("--band", nargs=2, type=float, action="append",
                    metavar=("DMIN", "DMAX"),
                    help="default: both [0.4, 0.6] and [0.45, 0.55]")
    ap.add_argument("--seed", type=int, default=1, help="fault seed")
    ap.add_argument("--params-file", metavar="YAML")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--json", metavar="PATH", help="write every run here")
    ap.add_argument("--quiet", action="store_true",
                    help="the summary only, not every run")
    it = ap.add_mutually_exclusive_group()
    it.add_argument("--intent", action="store_true",
                    help="the controller hears the leader's command "
                         "(controller.leader_intent true; the default's)")
    it.add_argument("--no-intent", action="store_true",
                    help="the controller does not hear the leader's command "
                         "(controller.leader_intent false)")
    ap.add_argument("--intent-delay", type=float, default=0.0, metavar="S",
                    help="the command reaches the follower S seconds after "
                         "the leader, on top of a case's own delay "
                         "(default: 0)")
    args = ap.parse_args(argv)
    if not (args.intent_delay >= 0.0 and args.intent_delay < 10.0):
        ap.error(f"--intent-delay {args.intent_delay}: must be in [0, 10) s")
    names = args.scenarios or default_scenarios()
    chosen = args.cases or list(cases())
    unknown = [c for c in chosen if c not in cases()]
    try:
        if unknown:
            raise ValueError(f"unknown case(s) {unknown}; known: "
                             f"{list(cases())}")
        for n in names:
            sc.load_scenario(n)
        cfg = load_config(args.params_file)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    bands = [tuple(b) for b in args.band] if args.band else list(BANDS)
    intent = True if args.intent else (False if args.no_intent else None)
    heard = cfg.controller.leader_intent if intent is None else intent
    jobs = [(n, b, c, args.seed, args.params_file, intent,
             args.intent_delay)
            for n in names for b in bands for c in chosen]
    print(f"robustness: {len(jobs)} runs ({len(names)} scenarios x "
          f"{len(bands)} bands x {len(chosen)} cases), constraint_mode "
          f"{cfg.controller.constraint_mode}, reference_mode "
          f"{cfg.controller.reference_mode}, T_s {cfg.controller.ts} s, "
          + (f"intent (extra delay {args.intent_delay:g} s)" if heard
             else "no intent") + f", {args.jobs} processes",
          file=sys.stderr)
    t0 = time.monotonic()
    if args.jobs > 1:
        with process_pool(args.jobs) as ex:
            rows = list(ex.map(run_case, jobs))
    else:
        rows = [run_case(j) for j in jobs]
    print(f"robustness: done in {time.monotonic() - t0:.1f} s",
          file=sys.stderr)
    if not args.quiet:
        print_runs(rows)
    print_summary(rows)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
