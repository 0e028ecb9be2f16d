#!/usr/bin/env python3
"""Time one controller step against the bare QP solve it contains.

Collects the inputs ``(leader_pose, leader_twist, follower_pose,
follower_twist)`` the controller saw in a closed-loop run of the paper's
straight scenario, then replays them and times, interleaved in one loop:

(a) ``FollowerController.step`` (reference + bounds + QP + result);
(b) the bare OSQP ``update(q, l, u)`` + ``solve()`` of the very same QP data
    (the vectors the controller's ``RhcQp`` builds) on a second,
    identically set-up ``RhcQp``, fed the same sequence of problems, so its
    warm start follows the controller's;
(c) the parts of the step around the solve: the reference law, the bounds,
    and building the QP vectors.

Prints figures, asserts nothing (timing is no pass/fail test)::

    python benchmarks/bench_step.py [--repeat 20] [--horizon 10]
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

from carry_follower.constraints import compute_bounds
from carry_follower.controller import FollowerController
from carry_follower.params import load_config
from carry_follower.reference import paper_reference
from carry_follower.scenarios import load_scenario
from carry_follower.sim import simulate

ns = time.perf_counter_ns


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def collect_states(cfg, scenario_name: str):
    """The controller inputs of a closed-loop run, as float arrays."""
    trace = simulate(cfg, load_scenario(scenario_name))
    return [tuple(np.asarray(x, float) for x in s) for s in zip(
        trace.leader_pose, trace.leader_twist, trace.follower_pose,
        trace.follower_twist)]


def one_pass(cfg, states, out=None):
    """Replay ``states`` once through a fresh controller and a fresh bare
    QP; append timings [ns] to ``out`` (a dict of lists) if given."""
    c, r = cfg.controller, cfg.robot
    h = c.horizon
    ctrl = FollowerController.from_config(cfg)
    bare = FollowerController.from_config(cfg).qp  # identical set-up
    solver = bare._solver
    solved = osqp.SolverStatus.OSQP_SOLVED
    agree = 0
    for lp, lt, fp, ft in states:
        t0 = ns()
        res = ctrl.step(lp, lt, fp, ft)
        t1 = ns()
        zref = np.tile([res.reference.v, res.reference.omega], (h, 1))
        q, lvec, uvec = ctrl.qp._vectors(ft, zref, res.bounds.lower,
                                         res.bounds.upper)
        t2 = ns()
        solver.update(q=q, l=lvec, u=uvec)
        sol = solver.solve(raise_error=False)
        t3 = ns()
        if sol.info.status_val != solved:
            bare.reset_warm_start()  # as RhcQp.solve does
        agree += int(sol.info.iter == res.iterations)
        # (c) the parts around the solve, on the same state
        t4 = ns()
        paper_reference(lp, lt, fp, c.d_des, c.k_rho, c.k_alpha, c.k_phi)
        t5 = ns()
        compute_bounds(c.constraint_mode, lp, lt, fp, c.d_min, c.d_max,
                       c.ts, h, r.v_max, r.omega_max)
        t6 = ns()
        zref = np.tile([res.reference.v, res.reference.omega], (h, 1))
        ctrl.qp._vectors(ft, zref, res.bounds.lower, res.bounds.upper)
        t7 = ns()
        if out is not None:
            out["step"].append(t1 - t0)
            out["bare"].append(t3 - t2)
            out["osqp_run"].append(sol.info.run_time * 1e9)
            out["reference"].append(t5 - t4)
            out["bounds"].append(t6 - t5)
            out["vectors"].append(t7 - t6)
            out["iterations"].append(res.iterations)
    return agree


def stats_us(x_ns):
    x = np.asarray(x_ns, float) / 1e3
    return np.median(x), np.percentile(x, 99), x.mean()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=20,
                    help="timed passes over the run's states "
                         "(default: %(default)s)")
    ap.add_argument("--horizon", type=int,
                    help="prediction horizon H_p (default: the config's)")
    ap.add_argument("--scenario", default="straight",
                    help="scenario of config/scenarios.yaml "
                         "(default: %(default)s)")
    ap.add_argument("--band", type=float, nargs=2, metavar=("DMIN", "DMAX"),
                    help="distance band [m] (default: the config's)")
    args = ap.parse_args(argv)
    over = {}
    if args.horizon is not None:
        over["controller.horizon"] = args.horizon
    if args.band is not None:
        over["controller.d_min"], over["controller.d_max"] = args.band
    cfg = load_config(overrides=over)
    c = cfg.controller

    print(f"machine   {platform.platform()}, {cpu_model()}, "
          f"{platform.machine()}")
    print(f"software  python {platform.python_version()}, numpy "
          f"{np.__version__}, scipy {scipy.__version__}, osqp "
          f"{osqp.__version__}")
    states = collect_states(cfg, args.scenario)
    print(f"run       {args.scenario}, band [{c.d_min:.2f}, {c.d_max:.2f}] "
          f"m, constraints {c.constraint_mode}, H_p = {c.horizon}, "
          f"T_s = {c.ts} s, eps_abs = {c.eps_abs:g}, polish "
          f"{'on' if c.polish else 'off'}")
    print(f"samples   {len(states)} states x {args.repeat} repetitions = "
          f"{len(states) * args.repeat} (after 1 warm-up pass; gc off while "
          f"timing)")

    one_pass(cfg, states)  # warm-up: imports, caches, allocator
    out = {k: [] for k in ("step", "bare", "osqp_run", "reference",
                           "bounds", "vectors", "iterations")}
    agree = 0
    gc_was = gc.isenabled()
    gc.disable()
    try:
        for _ in range(args.repeat):
            agree += one_pass(cfg, states, out)
    finally:
        if gc_was:
            gc.enable()
    n = len(out["step"])

    rows = [
        ("(a) FollowerController.step", out["step"]),
        ("(b) OSQP update + solve (bare)", out["bare"]),
        ("    of which OSQP's own run_time", out["osqp_run"]),
        ("(c) reference law (eqs. 12-13)", out["reference"]),
        ("    bounds (compute_bounds)", out["bounds"]),
        ("    QP vectors (RhcQp._vectors)", out["vectors"]),
    ]
    print()
    print(f"{'':36s}{'median':>10s}{'p99':>10s}{'mean':>10s}   [us]")
    for label, x in rows:
        med, p99, mean = stats_us(x)
        print(f"{label:36s}{med:10.1f}{p99:10.1f}{mean:10.1f}")
    a, b = stats_us(out["step"]), stats_us(out["bare"])
    print(f"{'ratio step / bare solve':36s}{a[0] / b[0]:10.2f}"
          f"{a[1] / b[1]:10.2f}{a[2] / b[2]:10.2f}")
    parts = sum(stats_us(out[k])[2] for k in ("bare", "reference", "bounds",
                                               "vectors"))
    print(f"{'remainder of step (mean a-b-c)':36s}{'':20s}"
          f"{a[2] - parts:10.1f}   (input checks, QP data check, result)")
    it = np.asarray(out["iterations"])
    print()
    print(f"OSQP iterations per step: median {np.median(it):.0f}, p99 "
          f"{np.percentile(it, 99):.0f}, max {it.max()}")
    print(f"bare solve reproduced the controller's iteration count in "
          f"{agree}/{n} solves")
    return 0


if __name__ == "__main__":
    sys.exit(main())
