"""The follower in the MuJoCo world against the package's own plant.

Runs the core simulator (no ROS; the ``carry_world`` node in lockstep gives
the same numbers) on the paper's scenarios, the public hard set and
``--random N`` seeded drives, both bands, with the shipped default
controller and no carry guard (the follower alone), in

* ``plant``: the package's own plant (eq. 5, the model the controller
  predicts with);
* ``mujoco``: both robots and the 1 kg load in MuJoCo at wheel friction
  1.0 (``config/carry_follower.yaml``'s ``world.*``);
* ``mujoco friction 0.6``, ``mujoco load 0 kg``, ``mujoco load 2 kg``: the
  same world, one value changed (paper's scenarios and hard set only, or
  with ``--random-variants all``, the random drives too).

For each (world, drive set, band): drives out of band (a sample is out
when D is outside ``[D_min, D_max]`` or the load leans on its slide's end),
the samples out, the D range, the largest force at the slide's end, the
drops and the follower's largest wheel slip::

    python -m carry_follower.compare_worlds [--random 200] [--jobs 2]
        [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from .backends import (LocalBackend, add_backend_args, make_backend,
                       map_with_progress)
from ..params import ParameterError, load_config
from ..simulation.scenarios import (HARD_SET, PAPER_SCENARIOS, load_scenario,
                                    random_drive)
from ..simulation.sim import simulate

BANDS = ((0.40, 0.60), (0.45, 0.55))

#: label -> (world, overrides on the shipped configuration)
VARIANTS = {
    "plant": ("plant", {}),
    "mujoco": ("mujoco", {}),
    "mujoco friction 0.6": ("mujoco", {"world.wheel_friction": 0.6}),
    "mujoco load 0 kg": ("mujoco", {"world.load_mass": 0.0}),
    "mujoco load 2 kg": ("mujoco", {"world.load_mass": 2.0}),
}
#: The variants run on the random drives by default.
RANDOM_VARIANTS = ("plant", "mujoco")


#: Open loop (``--open-loop``): constant torques [u_r, u_l] from rest, the
#: quantity of [v, omega] they drive.
OPEN_LOOP = {"straight": ((0.4, 0.4), 0), "spin": ((0.15, -0.15), 1)}


def step_response(cfg, torque, which: int, seconds: float = 2.0,
                  h: float = 0.001):
    """The MuJoCo world's follower (``world.load`` as ``cfg`` says) under
    constant ``torque`` from rest: ``(steady, tau, world)``, the steady
    value of ``[v, omega][which]`` (mean of the last 0.2 s) and the time to
    63.2 % of it."""
    from ..simulation.world import CarryWorld
    w = CarryWorld(cfg, (5.0, 5.0, 0.0), (0.0, 0.0, 0.0))
    t, x = [], []
    for k in range(int(round(seconds / h))):
        w.advance((0.0, 0.0), np.asarray(torque, float), h)
        t.append((k + 1) * h)
        x.append(w.twist("follower")[which])
    t, x = np.array(t), np.array(x)
    steady = float(np.mean(x[t > seconds - 0.2]))
    tau = float(t[np.argmax(x >= (1 - math.exp(-1)) * steady)])
    return steady, tau, w


def eq5_response(cfg, torque, which: int) -> tuple[float, float]:
    """Eq. 5's steady value and time constant for the same torques."""
    from ..control.model import DiffDriveModel
    m = DiffDriveModel.from_params(cfg.robot)
    u = np.asarray(torque, float)
    a, b = ((m.a1, m.b1 * (u[0] + u[1])) if which == 0
            else (m.a2, m.b2 * (u[0] - u[1])))
    return -b / a, -1.0 / a


def open_loop_table() -> str:
    """The world's robot against eq. 5, no load: steady values and time
    constants of a straight and a spin."""
    cfg = load_config(overrides={"world.load": False})
    lines = [f"{'motion':9s} {'torques [N m]':>14s} {'steady eq. 5':>13s} "
             f"{'world':>9s} {'error':>7s} {'tau eq. 5 [s]':>13s} "
             f"{'world':>7s} {'error':>7s} {'slip [m/s]':>10s}"]
    for name, (u, which) in OPEN_LOOP.items():
        steady, tau, w = step_response(cfg, u, which)
        s5, t5 = eq5_response(cfg, u, which)
        unit = "m/s" if which == 0 else "rad/s"
        lines.append(
            f"{name:9s} {str(list(u)):>14s} {s5:>8.4f} {unit:5s}"
            f"{steady:>8.4f} {100 * (steady / s5 - 1):>+6.2f}% "
            f"{t5:>13.4f} {tau:>7.4f} {100 * (tau / t5 - 1):>+6.2f}% "
            f"{w.slip_max['follower']:>10.4f}")
    lines.append("")
    lines.append("full-torque start, 0.2 s, no load: the follower's largest "
                 "wheel slip [m/s] by wheel-floor friction")
    cells = []
    for mu in FRICTIONS:
        cells.append(f"{mu:g}: {full_torque_slip(mu):.3f}")
    lines.append("  " + ", ".join(cells))
    return "\n".join(lines)


#: The frictions of the open-loop slip check.
FRICTIONS = (1.0, 0.9, 0.8, 0.7, 0.6)


def full_torque_slip(friction: float, seconds: float = 0.2) -> float:
    """The follower's largest wheel slip [m/s] over a full-torque start
    from rest on a floor of ``friction``, no load."""
    from ..simulation.world import CarryWorld
    cfg = load_config(overrides={"world.load": False,
                                 "world.wheel_friction": friction})
    w = CarryWorld(cfg, (5.0, 5.0, 0.0), (0.0, 0.0, 0.0))
    top = cfg.robot.torque_max
    for _ in range(int(round(seconds / 0.002))):
        w.advance((0.0, 0.0), np.array([top, top]), 0.002)
    return w.slip_max["follower"]


def _drive(name: str):
    if name.startswith("random_"):
        return random_drive(int(name[len("random_"):]))
    return load_scenario(name)


def drive_set(name: str) -> str:
    if name in PAPER_SCENARIOS:
        return "paper"
    if name in HARD_SET:
        return "hard"
    return "random"


def run_case(job) -> dict:
    """``(variant, drive, band)`` -> a result row."""
    variant, name, band = job
    world, over = VARIANTS[variant]
    cfg = load_config(overrides={**over, "controller.d_min": band[0],
                                 "controller.d_max": band[1]})
    t0 = time.perf_counter()
    tr = simulate(cfg, _drive(name), world=world)
    s = tr.summary()
    return {"variant": variant, "drive": name, "set": drive_set(name),
            "band": list(band), "violations": s["violations"],
            "d_min": s["d_min"], "d_max": s["d_max"],
            "rms": s["d_rms_error"],
            "solver_failures": s["solver_failures"],
            "load_dropped": s.get("load_dropped", 0),
            "load_force_max": s.get("load_force_max", 0.0),
            "wheel_slip_max": s.get("wheel_slip_max", 0.0),
            "load_end_samples": s.get("load_end_samples", 0),
            "wall_s": time.perf_counter() - t0}


def jobs_for(n_random: int, random_variants=RANDOM_VARIANTS) -> list:
    fixed = list(PAPER_SCENARIOS) + list(HARD_SET)
    randoms = [f"random_{i}" for i in range(n_random)]
    jobs = [(v, d, b) for v in VARIANTS for d in fixed for b in BANDS]
    jobs += [(v, d, b) for v in random_variants for d in randoms
             for b in BANDS]
    return jobs


def run_all(jobs, backend, progress=True) -> list[dict]:
    return map_with_progress(backend, run_case, jobs, progress)


def table(rows: list[dict]) -> str:
    """One line per (drive set, band, world)."""
    lines = [f"{'drives':8s} {'band':12s} {'world':20s} {'out of band':>12s} "
             f"{'samples':>8s} {'D range [m]':>16s} {'peak force [N]':>14s} "
             f"{'drops':>5s} {'slip [m/s]':>10s} {'RMS [mm]':>8s}"]
    sets = ("paper", "hard", "random")
    for st in sets:
        for band in BANDS:
            for v in VARIANTS:
                rs = [r for r in rows if r["set"] == st and r["variant"] == v
                      and tuple(r["band"]) == band]
                if not rs:
                    continue
                out = sum(1 for r in rs if r["violations"])
                lines.append(
                    f"{st + f' ({len(rs)})':8s} "
                    f"[{band[0]:.2f},{band[1]:.2f}]  {v:20s} "
                    f"{f'{out} of {len(rs)}':>12s} "
                    f"{sum(r['violations'] for r in rs):>8d} "
                    f"[{min(r['d_min'] for r in rs):.3f}, "
                    f"{max(r['d_max'] for r in rs):.3f}] "
                    f"{max(r['load_force_max'] for r in rs):>14.1f} "
                    f"{sum(r['load_dropped'] for r in rs):>5d} "
                    f"{max(r['wheel_slip_max'] for r in rs):>10.3f} "
                    f"{1e3 * float(np.mean([r['rms'] for r in rs])):>8.2f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m carry_follower.compare_worlds",
        description="The shipped follower in the MuJoCo world (both robots "
                    "and the load) against the package's own plant: the "
                    "paper's scenarios, the hard set and random drives, "
                    "both bands (core simulator, no carry guard).")
    ap.add_argument("--random", type=int, default=200, metavar="N",
                    help="seeded random drives (default: %(default)s)")
    ap.add_argument("--random-variants", choices=["plant-and-mujoco", "all"],
                    default="plant-and-mujoco",
                    help="worlds run on the random drives (default: the "
                         "plant and the default world)")
    ap.add_argument("--only", nargs="+", choices=list(VARIANTS),
                    metavar="WORLD",
                    help=f"run only these worlds ({', '.join(VARIANTS)})")
    ap.add_argument("--out", metavar="DIR",
                    help="write rows.json and table.txt here")
    ap.add_argument("--open-loop", action="store_true",
                    help="only the open-loop check: the world's robot "
                         "against eq. 5 (steady speeds, time constants)")
    add_backend_args(ap)
    args = ap.parse_args(argv)
    if args.random < 0:
        ap.error("--random must be >= 0")
    try:
        import mujoco  # noqa: F401
    except ImportError:
        print("error: the MuJoCo world needs the mujoco package (make setup "
              "installs it)", file=sys.stderr)
        return 2
    if args.open_loop:
        print(open_loop_table())
        return 0
    rv = tuple(VARIANTS) if args.random_variants == "all" \
        else RANDOM_VARIANTS
    jobs = jobs_for(args.random, rv)
    if args.only:
        jobs = [j for j in jobs if j[0] in args.only]
    try:
        backend = make_backend(args.scheduler, args.workers,
                               args.scheduler_timeout)
    except (ValueError, ParameterError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"compare_worlds: {len(jobs)} runs", file=sys.stderr)
    t0 = time.monotonic()
    with backend:
        rows = run_all(jobs, backend)
    text = table(rows)
    print(text)
    print(f"({len(rows)} runs in {time.monotonic() - t0:.0f} s; no carry "
          f"guard; a sample is out when D is outside the band or the load "
          f"is against its slide's end)")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "rows.json").write_text(json.dumps(rows, indent=1))
        (out / "table.txt").write_text(text + "\n")
        print(f"wrote {out / 'rows.json'} and {out / 'table.txt'}")
    bad = [r for r in rows if not math.isfinite(r["d_min"])]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
