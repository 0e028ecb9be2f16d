"""``sweep``: the core simulator over a parameter grid x leader drives, on
every core.

A grid file (YAML) maps parameter names to the values to try, e.g.::

    controller.horizon: [5, 10, 20]
    controller.d_min: [0.40, 0.45]

(the Cartesian product: 6 points here; optionally under a ``grid:`` key,
next to ``drives:``, ``csv:`` and ``seeds:`` lists).  Every point is applied
to the base configuration with :meth:`Config.with_overrides`, and each is
run on every drive: scenario names of ``config/scenarios.yaml`` (``paper``
and ``hard`` name the paper's and the hard set), leader-twist CSV files,
and seeded random drives (:func:`carry_follower.simulation.scenarios.random_drive`).
Runs are spread over a standard-library process pool; each is the
ROS-free :func:`carry_follower.simulation.sim.simulate`, so the numbers do not depend
on the number of workers (only the step timings do).

``--scheduler tcp://HOST:PORT`` sends the runs to a Dask distributed
scheduler's workers instead (:mod:`.backends`); the rows are the same.

Output: one CSV row per (point, drive), a printed summary per point
(violations, min/max D, RMS error, step p99 over its drives) and a plot.
``--speedup`` runs the sweep once on one worker as well and prints the
speed-up and whether the numbers were identical.

    python -m carry_follower.sweep --grid grid.yaml --drive paper \\
        --random 4 --out out/sweep --speedup
"""

from __future__ import annotations

import argparse
import csv
import itertools
import math
import os
import sys
import time
from concurrent.futures import as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import yaml

from .backends import add_backend_args, make_backend, process_pool
from .metrics import TIMING_KEYS
from ..params import Config, ParameterError, load_config

#: Summary keys written per run, in this order.
RESULT_KEYS = ("violations", "time_outside_band_s", "d_min", "d_max",
               "d_rms_error", "solver_failures", "fallbacks", "slack_max",
               "step_time_median_us", "step_time_p99_us")


@dataclass(frozen=True)
class Drive:
    """A leader drive: ``kind`` is ``scenario``, ``csv`` or ``random``."""

    kind: str
    value: str

    @property
    def label(self) -> str:
        if self.kind == "scenario":
            return self.value
        if self.kind == "csv":
            return Path(self.value).stem
        return f"random_{self.value}"

    def load(self):
        from ..simulation.scenarios import csv_scenario, load_scenario, random_drive
        if self.kind == "scenario":
            return load_scenario(self.value)
        if self.kind == "csv":
            return csv_scenario(self.value)
        return random_drive(int(self.value))


@dataclass(frozen=True)
class Job:
    index: int
    point: int
    overrides: tuple[tuple[str, Any], ...]
    drive: Drive


# -- the grid and the drives ---------------------------------------------------

def read_grid(path: str | Path) -> tuple[dict[str, list], dict[str, list]]:
    """``(grid, drives)`` of a grid file; ``drives`` holds the optional
    ``drives``/``csv``/``seeds`` lists."""
    data = yaml.safe_load(Path(path).read_text())
    if not isinstance(data, dict) or not data:
        raise ValueError(f"{path}: a grid file is a mapping of parameter "
                         "names to lists of values")
    extra = {k: data.pop(k) for k in ("drives", "csv", "seeds") if k in data}
    grid = data.pop("grid", None)
    if grid is None:
        grid = data
    elif data:
        raise ValueError(f"{path}: unknown keys {sorted(data)} next to "
                         "'grid'")
    if not isinstance(grid, dict) or not grid:
        raise ValueError(f"{path}: 'grid' must be a non-empty mapping")
    out = {}
    for name, values in grid.items():
        if not isinstance(values, list) or not values:
            raise ValueError(f"{path}: {name} = {values!r}: must be a "
                             "non-empty list of values")
        out[str(name)] = values
    for k, v in extra.items():
        if not isinstance(v, list):
            raise ValueError(f"{path}: {k} = {v!r}: must be a list")
    return out, extra


def grid_points(grid: Mapping[str, Sequence]) -> list[dict[str, Any]]:
    names = list(grid)
    return [dict(zip(names, combo))
            for combo in itertools.product(*(grid[n] for n in names))]


def check_points(base: Config, points: Sequence[Mapping[str, Any]]) -> None:
    """Every point must make a valid configuration (fails before any run,
    naming the parameter, value and rule)."""
    for p in points:
        base.with_overrides(p)


def expand_drives(names: Sequence[str] = (), csvs: Sequence[str] = (),
                  seeds: Sequence[int] = ()) -> list[Drive]:
    from ..simulation.scenarios import HARD_SET, PAPER_SCENARIOS, scenario_names
    known = scenario_names()
    drives: list[Drive] = []
    for name in names:
        group = {"paper": PAPER_SCENARIOS, "hard": HARD_SET}.get(name)
        for n in group or (name,):
            if n not in known:
                raise ValueError(f"drive {n!r}: not a scenario of "
                                 f"config/scenarios.yaml (known: {known}, "
                                 "or 'paper', 'hard')")
            drives.append(Drive("scenario", n))
    for path in csvs:
        if not Path(path).is_file():
            raise ValueError(f"drive CSV {path}: no such file")
        drives.append(Drive("csv", str(Path(path).resolve())))
    for seed in seeds:
        if int(seed) < 0:
            raise ValueError(f"random drive seed {seed}: must be >= 0")
        drives.append(Drive("random", str(int(seed))))
    unique = list(dict.fromkeys(drives))
    if not unique:
        raise ValueError("no drives: give --drive, --csv or --random/--seed")
    return unique


def make_jobs(points: Sequence[Mapping[str, Any]],
              drives: Sequence[Drive]) -> list[Job]:
    jobs = []
    for p, point in enumerate(points):
        for drive in drives:
            jobs.append(Job(len(jobs), p, tuple(point.items()), drive))
    return jobs


# -- running --------------------------------------------------------------------

_BASE: Config | None = None


def _init_worker(base: Config) -> None:
    global _BASE
    _BASE = base


def run_job(job: Job, base: Config | None = None) -> dict[str, Any]:
    """One simulation; the row of the result table."""
    from ..simulation.sim import simulate
    cfg = (base or _BASE).with_overrides(dict(job.overrides))
    t0 = time.perf_counter()
    summary = simulate(cfg, job.drive.load()).summary()
    row: dict[str, Any] = {"job": job.index, "point": job.point}
    row.update(dict(job.overrides))
    row["drive"] = job.drive.label
    row.update({k: summary[k] for k in RESULT_KEYS})
    row["wall_s"] = time.perf_counter() - t0
    return row


def run_base_job(pair: tuple[Job, Config]) -> dict[str, Any]:
    """:func:`run_job` for a backend: ``(job, base)``."""
    return run_job(*pair)


def run_sweep(base: Config, jobs: Sequence[Job], workers: int,
              progress=None, backend=None) -> list[dict[str, Any]]:
    """Rows in job order; ``workers`` = 1 runs in this process; a
    ``backend`` (:mod:`.backends`, e.g. Dask) replaces the local pool."""
    rows: list[dict[str, Any]] = []
    if backend is not None:
        return backend.map(run_base_job, [(job, base) for job in jobs],
                           progress)
    if workers <= 1:
        for job in jobs:
            rows.append(run_job(job, base))
            if progress:
                progress(len(rows), len(jobs), rows[-1])
        return rows
    with process_pool(workers, _init_worker, (base,)) as pool:
        futures = [pool.submit(run_job, job) for job in jobs]
        for fut in as_completed(futures):
            rows.append(fut.result())
            if progress:
                progress(len(rows), len(jobs), rows[-1])
    rows.sort(key=lambda r: r["job"])
    return rows


def numbers(rows: Sequence[Mapping[str, Any]]) -> list[tuple]:
    """The rows without what depends on the machine (timings)."""
    skip = set(TIMING_KEYS) | {"wall_s"}
    return [tuple((k, v) for k, v in r.items() if k not in skip)
            for r in rows]


def summarize_points(rows: Sequence[Mapping[str, Any]],
                     names: Sequence[str]) -> list[dict[str, Any]]:
    """Per grid point, over its drives."""
    out = []
    for point, group in itertools.groupby(rows, key=lambda r: r["point"]):
        g = list(group)
        rms = [r["d_rms_error"] for r in g if math.isfinite(r["d_rms_error"])]
        out.append({
            "point": point,
            **{n: g[0][n] for n in names},
            "drives": len(g),
            "drives_violated": sum(r["violations"] > 0 for r in g),
            "violations": sum(r["violations"] for r in g),
            "d_min": min(r["d_min"] for r in g),
            "d_max": max(r["d_max"] for r in g),
            "d_rms_error": (math.sqrt(sum(x * x for x in rms) / len(rms))
                            if rms else math.nan),
            "step_time_p99_us": max(r["step_time_p99_us"] for r in g),
        })
    return out


# -- output ---------------------------------------------------------------------

def write_csv(rows: Sequence[Mapping[str, Any]], path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow(r)
    return path


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def print_summary(points: Sequence[Mapping[str, Any]], names: Sequence[str],
                  stream=None) -> None:
    stream = stream or sys.stdout
    cols = (["point", *names, "drives", "drives_violated", "violations",
             "d_min", "d_max", "d_rms_error", "step_time_p99_us"])
    head = {"drives_violated": "violated", "d_rms_error": "rms",
            "step_time_p99_us": "p99_us"}
    table = [[head.get(c, c) for c in cols]]
    table += [[_fmt(p[c]) for c in cols] for p in points]
    widths = [max(len(row[i]) for row in table) for i in range(len(cols))]
    for row in table:
        print("  ".join(cell.rjust(w) for cell, w in zip(row, widths)),
              file=stream)


def plot_sweep(rows: Sequence[Mapping[str, Any]],
               points: Sequence[Mapping[str, Any]], names: Sequence[str],
               base: Config, path: Path) -> Path:
    """Min/max D of every run per grid point (one bar per drive), with each
    point's band, and the RMS error per point."""
    from . import plotting  # noqa: F401 - selects the headless backend
    from matplotlib import colormaps
    from matplotlib.figure import Figure

    drives = list(dict.fromkeys(r["drive"] for r in rows))
    fig = Figure(figsize=(max(7.0, 0.9 * len(points) + 4.5), 6.5))
    ax, ax2 = fig.subplots(2, 1, sharex=True)
    labels = [", ".join(f"{n.split('.')[-1]}={_fmt(p[n])}" for n in names)
              for p in points]
    cmap = colormaps["tab20"]
    width = 0.8 / max(1, len(drives))
    for j, drive in enumerate(drives):
        xs, lo, hi = [], [], []
        for r in rows:
            if r["drive"] == drive:
                xs.append(r["point"] - 0.4 + (j + 0.5) * width)
                lo.append(r["d_min"])
                hi.append(r["d_max"])
        ax.vlines(xs, lo, hi, lw=max(1.0, 60.0 * width / len(points) ** 0.5),
                  color=cmap(j % 20), label=drive)
    for i, p in enumerate(points):
        c = base.with_overrides({n: p[n] for n in names}).controller
        for b in (c.d_min, c.d_max):
            ax.hlines(b, i - 0.45, i + 0.45, color="k", ls="--", lw=0.9)
    ax.set_ylabel("D range per run [m]\n(dashed: band)")
    ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(True, alpha=0.3)
    ax2.bar(range(len(points)), [p["d_rms_error"] for p in points],
            color="C0")
    for i, p in enumerate(points):
        if p["violations"]:
            ax2.annotate(f"{p['violations']} viol.", (i, p["d_rms_error"]),
                         ha="center", va="bottom", fontsize="small",
                         color="C3")
    ax2.set_ylabel("RMS(D - D^d) [m]")
    ax2.set_xticks(range(len(points)))
    ax2.set_xticklabels(labels, rotation=30, ha="right", fontsize="small")
    ax2.grid(True, alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


# -- command line ---------------------------------------------------------------

def _progress(stream=None, every_s: float = 1.0):
    stream = stream or sys.stderr
    state = {"t0": time.monotonic(), "last": 0.0}

    def cb(done, total, row):
        now = time.monotonic()
        if done < total and now - state["last"] < every_s:
            return
        state["last"] = now
        el = now - state["t0"]
        eta = el / done * (total - done)
        print(f"  [{done}/{total}] {el:6.1f} s, ~{eta:.0f} s left; last: "
              f"point {row['point']} {row['drive']}: "
              f"{row['violations']} violations, D in "
              f"[{row['d_min']:.3f}, {row['d_max']:.3f}]",
              file=stream, flush=True)
    return cb


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="sweep", description="Run the core simulator over a parameter "
        "grid x leader drives on all cores; write a CSV table and a plot.")
    ap.add_argument("--grid", required=True, metavar="YAML",
                    help="parameter -> list of values (Cartesian product)")
    ap.add_argument("--params-file", metavar="YAML",
                    help="base parameters (default: the package's)")
    ap.add_argument("--drive", action="append", default=[], metavar="NAME",
                    help="scenario of config/scenarios.yaml, or 'paper' / "
                         "'hard' (repeatable)")
    ap.add_argument("--csv", action="append", default=[], metavar="FILE",
                    help="leader twist CSV t,v,omega (repeatable)")
    ap.add_argument("--random", type=int, default=0, metavar="N",
                    help="random drives with seeds 0..N-1")
    ap.add_argument("--seed", action="append", type=int, default=[],
                    help="a random drive seed (repeatable)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                    help="processes (default: all cores)")
    ap.add_argument("--out", default="out/sweep", metavar="DIR",
                    help="sweep.csv and sweep.png go here")
    ap.add_argument("--speedup", action="store_true",
                    help="also run on 1 worker; print the speed-up and "
                         "whether the numbers are identical")
    ap.add_argument("--quiet", action="store_true", help="no progress")
    add_backend_args(ap, workers_flag=None)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        grid, extra = read_grid(args.grid)
        base = load_config(args.params_file)
        points = grid_points(grid)
        check_points(base, points)
        drives = expand_drives(
            list(args.drive) + [str(x) for x in extra.get("drives", [])],
            list(args.csv) + [str(x) for x in extra.get("csv", [])],
            list(range(args.random)) + list(args.seed)
            + [int(x) for x in extra.get("seeds", [])])
        if args.workers < 1:
            raise ValueError(f"--workers {args.workers}: must be >= 1")
        backend = (make_backend(args.scheduler, timeout=args.scheduler_timeout)
                   if args.scheduler else None)
    except (ValueError, OSError, ParameterError, yaml.YAMLError) as exc:
        print(f"sweep: error: {exc}", file=sys.stderr)
        return 2
    jobs = make_jobs(points, drives)
    names = list(grid)
    where = (backend.describe() if backend is not None
             else f"{args.workers} worker(s)")
    print(f"sweep: {len(points)} grid points x {len(drives)} drives = "
          f"{len(jobs)} runs on {where}", file=sys.stderr)
    progress = None if args.quiet else _progress()
    t0 = time.monotonic()
    try:
        rows = run_sweep(base, jobs, args.workers, progress, backend)
    finally:
        if backend is not None:
            backend.close()
    wall = time.monotonic() - t0
    print(f"sweep: {len(jobs)} runs in {wall:.2f} s wall on {where}",
          file=sys.stderr)
    if args.speedup:
        t1 = time.monotonic()
        serial = run_sweep(base, jobs, 1, progress)
        wall1 = time.monotonic() - t1
        same = numbers(serial) == numbers(rows)
        print(f"sweep: 1 worker {wall1:.2f} s, {args.workers} workers "
              f"{wall:.2f} s: speed-up {wall1 / wall:.2f}x on "
              f"{os.cpu_count()} cores; numbers identical: "
              f"{'yes' if same else 'NO'}")
        if not same:
            return 1
    out = Path(args.out)
    table = write_csv(rows, out / "sweep.csv")
    summary = summarize_points(rows, names)
    write_csv(summary, out / "sweep_points.csv")
    print_summary(summary, names)
    plot = plot_sweep(rows, summary, names, base, out / "sweep.png")
    print(f"wrote {table}, {out / 'sweep_points.csv'}, {plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
