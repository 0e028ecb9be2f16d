#!/usr/bin/env python3
"""Controller step against the bare QP solve it contains, per solver, QP
form, constraint mode and horizon, in one run.

For each constraint mode (``paper``: the paper-faithful settings; ``none``
and ``predictive``: the shipped settings with that mode) and each horizon
H_p, the controller inputs ``(leader_pose, leader_twist, follower_pose,
follower_twist)`` of one closed-loop run of the scenario are collected, then
replayed through a fresh controller per variant (solver x QP form).  Each
step is timed from outside (``FollowerController.step``, everything), and
the bare solve is the solver's own update + solve inside that very step
(``StepResult.solve_time_s``: ``perf_counter`` around exactly those calls),
so both figures come from the same problems with the same warm starts.
The step minus the solve is the Python around it (reference, constraint
rows, QP vectors, checks, result).

Every variant of one (mode, H_p) replays the same states, interleaved pass
by pass, so a change in the machine's load hits them alike.  Fewer passes
(and at H_p = 40 and 80 only the first part of the drive) keep the run
short.  The rate table's last columns replay the first steps of its
drives one per T_s, sleeping between them as the controller node does
(``--no-paced`` leaves them out): on a machine that shares its CPUs, such
a step runs several times slower than back to back, and that is the step
time the node reports.  Then the default's step with NumPy and with the
compiled loops the free-running node runs (``--no-compiled`` leaves it
out).  At the end, the lockstep real-time factor
with and without recording (``bench_lockstep.py``), unless ``--no-lockstep``.

Prints figures, asserts nothing (timing is no pass/fail test)::

    python benchmarks/bench_step.py [--horizons 5 10 20 40 80] [--passes 3]
"""

from __future__ import annotations

import argparse
import gc
import platform
import sys
import time
from pathlib import Path

import numpy as np
import osqp
import scipy

from carry_follower.control.controller import FollowerController
from carry_follower.params import (ControllerParams, ParameterError,
                                   load_config, paper_faithful_overrides)
from carry_follower.simulation.scenarios import load_scenario
from carry_follower.simulation.sim import simulate

ns = time.perf_counter_ns
MODES = ("paper", "none", "predictive")
HORIZONS = (5, 10, 20, 40, 80)
HAS_FORM = "qp_form" in ControllerParams.__dataclass_fields__


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def loadavg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "?"


def variants(solvers, forms):
    out = []
    for s in solvers:
        for f in (forms if HAS_FORM else ("condensed",)):
            if s == "daqp" and f == "sparse":
                continue  # see qp.py: DAQP takes the condensed form only
            if s != "daqp" and f == "blocked":
                continue  # blocking.py: the blocked QP is DAQP's
            out.append((s, f))
    return out


#: (T_s, H_p) of the rate table: a 0.5 s look-ahead at 20, 50 and 100 Hz,
#: with the band's rows every 20-25 ms (config/100hz.yaml at 100 Hz).
RATES = ((0.05, 10), (0.02, 25), (0.01, 50))
#: steps of the rate table's paced replay (20 s at T_s = 0.05)
PACED_STEPS = 400


def rate_overrides(ts: float, horizon: int) -> dict:
    if ts >= 0.05:
        return {"controller.ts": ts, "controller.horizon": horizon}
    return {"controller.ts": ts, "controller.horizon": horizon,
            "controller.band_points": 1, "controller.band_spacing": 0.02}


def config_for(mode: str, horizon: int, solver: str, form: str | None,
               scenario_band, extra=None):
    over = dict(paper_faithful_overrides()) if mode == "paper" else {}
    over.update(extra or {})
    over.update({"controller.constraint_mode": mode,
                 "controller.horizon": horizon,
                 "controller.solver": solver})
    if form is not None and HAS_FORM:
        if form == "blocked":
            over["controller.qp_form"] = "condensed"
            over.setdefault("controller.move_blocks",
                            ControllerParams().move_blocks)
        else:
            over["controller.qp_form"] = form
            over["controller.move_blocks"] = 0   # the full problem
    if scenario_band is not None:
        over["controller.d_min"], over["controller.d_max"] = scenario_band
    return load_config(overrides=over)


def collect_states(cfg, scenario_name: str, duration=None):
    """The controller inputs of a closed-loop run, as float arrays."""
    trace = simulate(cfg, load_scenario(scenario_name), duration=duration)
    return [tuple(np.asarray(x, float) for x in s) for s in zip(
        trace.leader_pose, trace.leader_twist, trace.follower_pose,
        trace.follower_twist)]


def one_pass(cfg, states, out=None):
    """Replay ``states`` once through a fresh controller; append the step
    and solve times [ns] and the iterations to ``out`` if given."""
    ctrl = FollowerController.from_config(cfg)
    fails = 0
    step = ctrl.step
    cpu = time.thread_time_ns
    for lp, lt, fp, ft in states:
        c0 = cpu()
        t0 = ns()
        res = step(lp, lt, fp, ft)
        t1 = ns()
        c1 = cpu()
        fails += int(not res.success)
        if out is not None:
            out["step"].append(t1 - t0)
            out["cpu"].append(c1 - c0)
            out["solve"].append(res.solve_time_s * 1e9)
            out["iter"].append(res.iterations)
    return fails


def paced_pass(cfg, states, period_s: float) -> list:
    """Replay ``states`` through a fresh controller one step per
    ``period_s``, sleeping to each period's instant between steps as a
    node does between its states; the step times [ns].  On a machine that
    shares its CPUs (a virtual machine), a step that follows a pause runs
    slower than one of a back-to-back replay: what was in the caches
    before the pause is gone."""
    ctrl = FollowerController.from_config(cfg)
    step = ctrl.step
    out = []
    due = time.monotonic()
    for lp, lt, fp, ft in states:
        due += period_s
        wait = due - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        t0 = ns()
        step(lp, lt, fp, ft)
        out.append(ns() - t0)
    return out


def passes_for(h: int, base: int) -> int:
    return max(1, base if h <= 10 else base // 2 if h <= 20 else 1)


def duration_for(h: int):
    """The whole drive up to H_p = 20; the first 8 s at 40, the first 5 s
    at 80 (the first straight and corner), where one step of the condensed
    OSQP form takes tens of milliseconds."""
    return None if h <= 20 else 8.0 if h <= 40 else 5.0


def rate_table(args) -> None:
    """The default mode (predictive band, DAQP; blocked above H_p = 10) at
    each (T_s, H_p) of :data:`RATES`, on the tight band's hard drives: step
    and solve median / p99 in wall time, and the step's median CPU time
    (the figure a loaded machine disturbs least); then, unless
    ``--no-paced``, the step median / p99 of the drive's first
    :data:`PACED_STEPS` steps replayed one per T_s (:func:`paced_pass`),
    the rhythm the controller node steps at."""
    print("rate table: default mode, 0.5 s look-ahead, band [0.45, 0.55], "
          "drives reverse + s_curve + stop")
    hdr = (f"{'T_s':>5s} {'H_p':>3s} {'blocks':>6s} {'rows':>4s} {'n':>5s} "
           f"{'step med':>9s} {'step p99':>9s} {'solve med':>9s} "
           f"{'solve p99':>9s} {'cpu med':>8s} {'fails':>5s}"
           + ("" if args.no_paced else
              f" {'paced med':>9s} {'paced p99':>9s} {'ratio':>8s}"))
    print(hdr + "   [us]")
    print("-" * len(hdr))
    for ts, h in RATES:
        over = {**rate_overrides(ts, h), "controller.d_min": 0.45,
                "controller.d_max": 0.55}
        cfg = load_config(overrides=over)
        states = []
        for name in ("reverse", "s_curve", "stop"):
            states += collect_states(cfg, name)
        one_pass(cfg, states[:40])
        o = {"step": [], "solve": [], "iter": [], "cpu": []}
        gc_was = gc.isenabled()
        gc.disable()
        try:
            fails = one_pass(cfg, states, o)
        finally:
            if gc_was:
                gc.enable()
        ctrl = FollowerController.from_config(cfg)
        st = np.asarray(o["step"], float) / 1e3
        so = np.asarray(o["solve"], float) / 1e3
        cp = np.asarray(o["cpu"], float) / 1e3
        nb = len(ctrl.blocks) if ctrl.blocks else h
        print(f"{ts:5.2f} {h:3d} {nb:6d} {ctrl.mode.position_rows:4d} "
              f"{len(st):5d} {np.median(st):9.1f} {np.percentile(st, 99):9.1f} "
              f"{np.median(so):9.1f} {np.percentile(so, 99):9.1f} "
              f"{np.median(cp):8.1f} {fails:5d}", end="", flush=True)
        if not args.no_paced:
            gc.disable()
            try:
                pc = np.asarray(paced_pass(cfg, states[:PACED_STEPS], ts),
                                float) / 1e3
            finally:
                if gc_was:
                    gc.enable()
            same = st[:len(pc)]     # the same steps, back to back
            print(f" {np.median(pc):9.1f} {np.percentile(pc, 99):9.1f} "
                  f"{np.median(pc) / np.median(same):7.2f}x", end="")
        print(flush=True)
    print(f"load      {loadavg()} at end of the rate table")
    if not args.no_paced:
        print(f"paced: the first {PACED_STEPS} of those steps, one per T_s "
              f"(sleeping between, as the node does); ratio: its median "
              f"to the same steps' back to back")


def compiled_table(args) -> None:
    """The default (100 Hz, 0.5 s look-ahead, tight band) with the NumPy
    step and with the compiled loops the free-running node runs
    (``FollowerController.use_kernels``, ``compiled_step``), on the same
    states of reverse + s_curve + stop, interleaved pass by pass: back to
    back, then the first :data:`PACED_STEPS` paced one per T_s."""
    cfg = load_config(overrides={"controller.d_min": 0.45,
                                 "controller.d_max": 0.55})
    states = []
    for name in ("reverse", "s_curve", "stop"):
        states += collect_states(cfg, name)
    ts = cfg.controller.ts
    print("compiled step: the default, band [0.45, 0.55], drives reverse + "
          "s_curve + stop, NumPy against compiled loops (compiled_step)")
    hdr = (f"{'step':9s} {'pass':>4s} {'b2b med':>8s} {'b2b p99':>8s} "
           f"{'paced med':>9s} {'paced p99':>9s}")
    print(hdr + "   [us]")
    print("-" * len(hdr))
    res = {"numpy": [], "compiled": []}

    def make(kind):
        ctrl = FollowerController.from_config(cfg)
        if kind == "compiled":
            ctrl.use_kernels()
        return ctrl
    for p in range(2):
        for kind in res:
            ctrl = make(kind)
            for st in states[:40]:        # warm-up
                ctrl.step(*st)
            ctrl = make(kind)
            gc_was = gc.isenabled()
            gc.disable()
            try:
                b2b = []
                for st in states:
                    t0 = ns()
                    ctrl.step(*st)
                    b2b.append(ns() - t0)
                ctrl = make(kind)
                paced = []
                due = time.monotonic()
                for st in states[:PACED_STEPS]:
                    due += ts
                    wait = due - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                    t0 = ns()
                    ctrl.step(*st)
                    paced.append(ns() - t0)
            finally:
                if gc_was:
                    gc.enable()
            b, q = np.asarray(b2b) / 1e3, np.asarray(paced) / 1e3
            res[kind].append((np.median(b), np.median(q)))
            print(f"{kind:9s} {p + 1:4d} {np.median(b):8.1f} "
                  f"{np.percentile(b, 99):8.1f} {np.median(q):9.1f} "
                  f"{np.percentile(q, 99):9.1f}", flush=True)
    for i, what in enumerate(("back to back", "paced")):
        r = [c[i] / n[i] for n, c in zip(res["numpy"], res["compiled"])]
        print(f"compiled / NumPy median, {what}: "
              + ", ".join(f"{x:.2f}" for x in r) + " (per pass)")
    print(f"load      {loadavg()} at end of the compiled-step table")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--horizons", type=int, nargs="+", default=HORIZONS)
    ap.add_argument("--modes", nargs="+", default=MODES, choices=MODES)
    ap.add_argument("--solvers", nargs="+", default=("osqp", "daqp"),
                    choices=("osqp", "daqp"))
    ap.add_argument("--forms", nargs="+",
                    default=("condensed", "sparse", "blocked"),
                    choices=("condensed", "sparse", "blocked"),
                    help="QP forms; 'blocked': input blocking "
                         "(controller.move_blocks, DAQP)")
    ap.add_argument("--no-rates", action="store_true",
                    help="skip the rate table (T_s, H_p) = "
                         + ", ".join(f"({t}, {h})" for t, h in RATES))
    ap.add_argument("--no-paced", action="store_true",
                    help="no paced replay (one step per T_s) in the rate "
                         "table")
    ap.add_argument("--passes", type=int, default=3,
                    help="timed passes over the run's states at H_p <= 10 "
                         "(half at 20, one above; default: %(default)s)")
    ap.add_argument("--scenario", default="straight",
                    help="scenario of config/scenarios.yaml "
                         "(default: %(default)s)")
    ap.add_argument("--band", type=float, nargs=2, metavar=("DMIN", "DMAX"),
                    help="distance band [m] (default: the config's)")
    ap.add_argument("--no-compiled", action="store_true",
                    help="skip the compiled step's table (NumPy against "
                         "the compiled loops, back to back and paced)")
    ap.add_argument("--no-lockstep", action="store_true",
                    help="skip the lockstep real-time factor")
    ap.add_argument("--lockstep-repeat", type=int, default=1)
    args = ap.parse_args(argv)

    import daqp  # noqa: F401  (version for the header)
    from importlib.metadata import version
    print(f"machine   {platform.platform()}, {cpu_model()}, "
          f"{platform.machine()}")
    print(f"software  python {platform.python_version()}, numpy "
          f"{np.__version__}, scipy {scipy.__version__}, osqp "
          f"{osqp.__version__}, daqp {version('daqp')}")
    print(f"run       {args.scenario}"
          + (f", band [{args.band[0]}, {args.band[1]}] m" if args.band
             else ", band of the config")
          + "; step = FollowerController.step, solve = the solver's update "
            "+ solve inside it (same problems, same warm starts); gc off "
            "while timing")
    print(f"load      {loadavg()} (1, 5, 15 min) at start")
    var = variants(args.solvers, args.forms)
    print()
    hdr = (f"{'mode':10s} {'H_p':>3s} {'solver':6s} {'form':9s} "
           f"{'n':>5s} {'step med':>9s} {'step p99':>9s} {'solve med':>9s} "
           f"{'solve p99':>9s} {'ratio med':>9s} {'ratio p99':>9s} "
           f"{'step-solve':>10s} {'iter med':>8s} {'fails':>5s}")
    print(hdr + "   [us]")
    print("-" * len(hdr))
    t_start = time.perf_counter()
    for mode in args.modes:
        for h in args.horizons:
            # the states come from one closed-loop run with the fastest
            # variant (the others give the same torques to 1e-6)
            firsts = ([("daqp", "condensed")] if h <= 20 else
                      [("osqp", "sparse"), ("daqp", "condensed")])
            for s0, f0 in firsts:   # the first this problem can be
                try:
                    states = collect_states(
                        config_for(mode, h, s0, f0, args.band),
                        args.scenario, duration_for(h))
                    break
                except ParameterError:
                    continue
            cfgs = {v: config_for(mode, h, *v, args.band) for v in var}
            here = []
            for v in var:
                try:
                    FollowerController.from_config(cfgs[v])
                except ParameterError as exc:
                    # e.g. the default's band every 20 ms needs the
                    # condensed form: that variant is not this problem
                    print(f"{mode:10s} {h:3d} {v[0]:6s} {v[1]:9s} "
                          f"not run: {exc}")
                    continue
                here.append(v)
            out = {v: {"step": [], "solve": [], "iter": [], "cpu": []}
                   for v in here}
            fails = {v: 0 for v in here}
            for v in here:  # warm-up: caches, allocator
                one_pass(cfgs[v], states[:40])
            gc_was = gc.isenabled()
            gc.disable()
            try:
                for _ in range(passes_for(h, args.passes)):
                    for v in here:
                        fails[v] += one_pass(cfgs[v], states, out[v])
            finally:
                if gc_was:
                    gc.enable()
            for v in here:
                o = out[v]
                st = np.asarray(o["step"], float) / 1e3
                so = np.asarray(o["solve"], float) / 1e3
                sm, sp = np.median(st), np.percentile(st, 99)
                qm, qp_ = np.median(so), np.percentile(so, 99)
                print(f"{mode:10s} {h:3d} {v[0]:6s} {v[1]:9s} {len(st):5d} "
                      f"{sm:9.1f} {sp:9.1f} {qm:9.1f} {qp_:9.1f} "
                      f"{sm / qm:9.2f} {sp / qp_:9.2f} "
                      f"{np.median(st - so):10.1f} "
                      f"{np.median(o['iter']):8.0f} {fails[v]:5d}",
                      flush=True)
        print()
    print(f"step bench: {time.perf_counter() - t_start:.0f} s; load "
          f"{loadavg()} at end")
    if not args.no_rates:
        print()
        rate_table(args)
    if not args.no_compiled:
        print()
        compiled_table(args)
    if not args.no_lockstep:
        here = Path(__file__).resolve().parent
        lock = here / "bench_lockstep.py"
        if lock.is_file():
            sys.path.insert(0, str(here))
            import bench_lockstep
            print()
            bench_lockstep.main(["--repeat", str(args.lockstep_repeat)])
        else:
            print("lockstep: benchmarks/bench_lockstep.py not found")
    return 0


if __name__ == "__main__":
    sys.exit(main())
