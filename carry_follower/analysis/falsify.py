"""``falsify``: search leader drives for the smallest band margin.

A drive is ``K`` piecewise-constant leader commands ``(v, omega)`` within a
speed envelope (default the paper's: ``|v| <= 0.5 m/s``, ``|omega| <=
pi/4``, and never beyond the leader model's own limits), each held for
0.2-2 s (on the control period's grid: the simulator samples the command
every ``T_s``), then a stop held for 1 s, as a replayed CSV ends.  Each
drive is run closed loop on the core simulator (:func:`sim.simulate`) from
the paper's start (follower at rest at ``D^d`` behind the leader), the
follower alone (no carry guard on the leader's command; ``--guard`` puts
it on), and its
*band margin* is the smallest distance from ``D`` to the nearer edge of
``[D_min, D_max]`` over every sub-step: negative means the follower left
the band.

The search minimizes that margin over the drive's ``3 K`` numbers, each
scaled to ``[-1, 1]``:

* ``cma`` (default): CMA-ES (the ``cma`` package) from the best of a
  random first batch, with IPOP restarts (a fresh random mean, twice the
  population) when it stalls; commands at the envelope's edges are
  reachable (the box is ``[-1.2, 1.2]``, clipped to the envelope), which is
  where an adversary's commands end up;
* ``random``: uniform sampling of the same box (the baseline it is
  compared with; see ``docs/adversary.md``).

Every evaluation is one simulation; ``--budget`` counts them.  The search
is seeded and the results do not depend on the number of workers or on
where they ran (local processes or a Dask cluster, ``--scheduler``).  The
worst drives are written as ``t,v,omega`` CSV files that::

    python -m carry_follower.sim --leader-twist worst_01.csv --dmin .. --dmax .. --no-guard

replays to the same margin (checked here before the summary is written),
each with its clairvoyant margin (:mod:`.clairvoyant`) when it left the
band::

    python -m carry_follower.falsify --dmin 0.45 --dmax 0.55 --budget 2000 \\
        --seed 1 --out out/falsify --summary-json out/falsify/summary.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .backends import add_backend_args, make_backend
from ..params import CONSTRAINT_MODES, Config, ParameterError, load_config
from ..simulation.scenarios import (PAPER_FOLLOWER_START, PAPER_LEADER_START, Scenario,
                        TwistProfile, csv_scenario)

#: The paper's speeds (section V) and the segment lengths searched.
PAPER_V_MAX = 0.5                 # m/s
PAPER_OMEGA_MAX = math.pi / 4.0   # rad/s
SEGMENT_S = (0.2, 2.0)            # s
#: The stop that ends every drive (as a replayed CSV's last row holds).
FINAL_STOP_S = 1.0
#: CMA-ES searches this box; the envelope is its [-1, 1] part.
CMA_BOX = 1.2
METHODS = ("cma", "random")


@dataclass(frozen=True)
class Envelope:
    """What the adversary may command."""

    v_max: float = PAPER_V_MAX
    omega_max: float = PAPER_OMEGA_MAX
    segment_min_s: float = SEGMENT_S[0]
    segment_max_s: float = SEGMENT_S[1]
    segments: int = 8

    def __post_init__(self):
        for name in ("v_max", "omega_max", "segment_min_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"envelope {name} = {v}: must be > 0")
        if not self.segment_max_s >= self.segment_min_s:
            raise ValueError(
                f"envelope segment_max_s = {self.segment_max_s}: must be >= "
                f"segment_min_s = {self.segment_min_s}")
        if not (isinstance(self.segments, int) and self.segments >= 1):
            raise ValueError(f"envelope segments = {self.segments}: must be "
                             "an integer >= 1")

    @property
    def dim(self) -> int:
        return 3 * self.segments

    def limits(self, cfg: Config) -> tuple[float, float]:
        """The envelope within the leader model's limits."""
        return (min(self.v_max, cfg.leader.v_max),
                min(self.omega_max, cfg.leader.omega_max))

    def steps(self, ts: float) -> tuple[int, int]:
        """Segment lengths in control periods (at least one)."""
        lo = max(1, math.ceil(self.segment_min_s / ts - 1e-9))
        hi = max(lo, math.floor(self.segment_max_s / ts + 1e-9))
        return lo, hi

    def profile(self, x, cfg: Config) -> TwistProfile:
        """The drive of the search vector ``x`` (``3 K`` numbers; each
        clipped to ``[-1, 1]``): segment ``i`` is ``x[3i:3i+3]`` = (length,
        v, omega), then the final stop."""
        x = np.clip(np.asarray(x, float).reshape(self.segments, 3), -1, 1)
        ts = cfg.controller.ts
        lo, hi = self.steps(ts)
        vm, wm = self.limits(cfg)
        t, v, w, k = [], [], [], 0
        for length, vv, ww in x:
            n = lo + int(round((length + 1.0) / 2.0 * (hi - lo)))
            t.append(k * ts)
            v.append(float(vv) * vm)
            w.append(float(ww) * wm)
            k += n
        t.append(k * ts)
        v.append(0.0)
        w.append(0.0)
        return TwistProfile(np.array(t), np.array(v), np.array(w),
                            end=k * ts + FINAL_STOP_S)


def drive_scenario(profile: TwistProfile, name: str = "falsify") -> Scenario:
    return Scenario(name=name, profile=profile,
                    leader_start=PAPER_LEADER_START,
                    follower_start=PAPER_FOLLOWER_START,
                    description="falsifier drive")


def band_margin(d_lo: float, d_hi: float, d_min: float, d_max: float) -> float:
    """Smallest distance to the nearer band edge (negative: outside)."""
    return float(min(d_lo - d_min, d_max - d_hi))


def margin_of(cfg: Config, scenario: Scenario, guard: bool = False) -> dict:
    """Run ``scenario`` closed loop (``guard``: with the carry guard on the
    leader's command, as ``sim`` runs by default): its margin and what
    decides it."""
    from ..simulation.sim import simulate
    s = simulate(cfg, scenario, guard=guard).summary()
    c = cfg.controller
    return {"margin_m": band_margin(s["d_min"], s["d_max"], c.d_min,
                                    c.d_max),
            "d_min": s["d_min"], "d_max": s["d_max"],
            "violations": s["violations"],
            "solver_failures": s["solver_failures"]}


def evaluate_job(job) -> dict:
    """``(cfg, envelope, x[, guard])`` -> the drive's margin (a backend
    job)."""
    cfg, env, x = job[:3]
    guard = bool(job[3]) if len(job) > 3 else False
    return margin_of(cfg, drive_scenario(env.profile(x, cfg)), guard)


def clairvoyant_job(job) -> dict:
    """``(cfg, profile)`` -> the clairvoyant bound's summary."""
    from .clairvoyant import clairvoyant_bound
    cfg, profile = job
    return clairvoyant_bound(cfg, drive_scenario(profile)).summary()


def _key(profile: TwistProfile) -> tuple:
    return tuple(np.round(np.concatenate([profile.t, profile.v,
                                          profile.omega]), 12))


@dataclass
class Evaluated:
    x: np.ndarray
    margin_m: float
    result: dict


class Search:
    """The evaluations so far, kept for the summary and the worst drives."""

    def __init__(self, cfg: Config, env: Envelope, backend, budget: int,
                 progress=None, guard: bool = False):
        self.cfg, self.env, self.backend = cfg, env, backend
        self.guard = guard
        self.budget = int(budget)
        self.evals: list[Evaluated] = []
        self.best_so_far: list[float] = []
        self.progress = progress
        self.t0 = time.monotonic()

    @property
    def left(self) -> int:
        return self.budget - len(self.evals)

    def evaluate(self, xs) -> list[float]:
        xs = [np.asarray(x, float) for x in xs][:max(0, self.left)]
        if not xs:
            return []
        rows = self.backend.map(evaluate_job,
                                [(self.cfg, self.env, x, self.guard)
                                 for x in xs])
        best = self.best_so_far[-1] if self.best_so_far else math.inf
        for x, r in zip(xs, rows):
            self.evals.append(Evaluated(x, r["margin_m"], r))
            best = min(best, r["margin_m"])
            self.best_so_far.append(best)
        if self.progress:
            self.progress(self)
        return [r["margin_m"] for r in rows]

    def distinct(self) -> list[tuple[Evaluated, TwistProfile]]:
        """Evaluated drives, worst first, one per distinct drive."""
        seen, out = set(), []
        for e in sorted(self.evals, key=lambda e: e.margin_m):
            p = self.env.profile(e.x, self.cfg)
            k = _key(p)
            if k not in seen:
                seen.add(k)
                out.append((e, p))
        return out


def run_random(search: Search, rng: np.random.Generator,
               batch: int) -> None:
    while search.left > 0:
        n = min(batch, search.left)
        search.evaluate(rng.uniform(-1.0, 1.0, (n, search.env.dim)))


def run_cma(search: Search, rng: np.random.Generator, popsize: int | None,
            seed: int) -> None:
    try:
        import cma
    except ImportError as exc:  # pragma: no cover - pinned dependency
        raise RuntimeError("--method cma needs the 'cma' package (pip "
                           "install cma; pinned in requirements.txt)"
                           ) from exc
    dim = search.env.dim
    pop = popsize or (4 + int(3 * math.log(dim)))
    restart = 0
    while search.left > 0:
        # A random first batch; its best drive is the start of the run.
        n0 = min(search.left, max(pop, search.budget // 20))
        xs = rng.uniform(-1.0, 1.0, (n0, dim))
        f = search.evaluate(xs)
        if search.left <= 0:
            return
        x0 = xs[int(np.argmin(f))]
        opts = {"seed": int(seed) * 1000 + restart + 1, "popsize": pop,
                "bounds": [-CMA_BOX, CMA_BOX], "verbose": -9,
                "tolfun": 1e-7, "tolx": 1e-6,
                "maxfevals": search.left}
        es = cma.CMAEvolutionStrategy(x0, 0.5, opts)
        while search.left >= pop and not es.stop():
            xs = es.ask()
            es.tell(xs, search.evaluate(xs))
        if 0 < search.left < pop:
            search.evaluate(es.ask()[:search.left])
        restart += 1
        pop *= 2


def falsify(cfg: Config, env: Envelope, budget: int, seed: int = 0,
            method: str = "cma", backend=None, popsize: int | None = None,
            progress=None, guard: bool = False) -> Search:
    """Run the search; the :class:`Search` holds every evaluation.
    ``guard``: the drives go through the carry guard (the follower and the
    guard together are judged); by default the follower alone."""
    if method not in METHODS:
        raise ValueError(f"method {method!r}: one of {METHODS}")
    if budget < 1:
        raise ValueError(f"budget {budget}: must be >= 1")
    own = backend is None
    backend = backend or make_backend(None, 1)
    search = Search(cfg, env, backend, budget, progress, guard)
    rng = np.random.default_rng(seed)
    try:
        if method == "random":
            run_random(search, rng, popsize or 16)
        else:
            run_cma(search, rng, popsize, seed)
    finally:
        if own:
            backend.close()
    return search


def first_reaching(best_so_far, level: float) -> int | None:
    """Evaluations a search took to reach a margin <= ``level``."""
    for i, b in enumerate(best_so_far):
        if b <= level:
            return i + 1
    return None


# -- command line ---------------------------------------------------------------

def _progress(stream=None, every_s: float = 5.0):
    stream = stream or sys.stderr
    state = {"last": -math.inf}

    def cb(search: Search):
        now = time.monotonic()
        n = len(search.evals)
        if now - state["last"] < every_s and n < search.budget:
            return
        state["last"] = now
        bad = sum(e.margin_m < 0 for e in search.evals)
        el = now - search.t0
        print(f"  [{n}/{search.budget}] {el:6.1f} s, ~"
              f"{el / n * (search.budget - n):.0f} s left; worst margin "
              f"{search.best_so_far[-1] * 1e3:+.2f} mm; {bad} evaluations "
              "out of band", file=stream, flush=True)
    return cb


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m carry_follower.falsify",
        description="Search piecewise-constant leader drives for the "
        "smallest band margin of a configuration (core simulator).")
    ap.add_argument("--params-file", metavar="YAML",
                    help="ros__parameters file (default: "
                         "config/carry_follower.yaml; paper mode: "
                         "config/paper_mode.yaml)")
    ap.add_argument("--dmin", type=float, help="D_min [m]")
    ap.add_argument("--dmax", type=float, help="D_max [m]")
    ap.add_argument("--ddes", type=float, help="D^d [m]")
    ap.add_argument("--constraint-mode", choices=list(CONSTRAINT_MODES))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VAL",
                    help="any parameter, e.g. controller.band_decay=1 "
                         "(repeatable; YAML values)")
    ap.add_argument("--budget", type=int, default=400, metavar="N",
                    help="simulations (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--method", choices=METHODS, default="cma",
                    help="cma: CMA-ES with restarts; random: uniform "
                         "sampling (the baseline)")
    ap.add_argument("--popsize", type=int,
                    help="CMA-ES population (default 4 + 3 ln(3K)); "
                         "random: batch size")
    ap.add_argument("--v-max", type=float, default=PAPER_V_MAX,
                    help="|v| envelope [m/s] (default %(default)s)")
    ap.add_argument("--omega-max", type=float, default=PAPER_OMEGA_MAX,
                    help="|omega| envelope [rad/s] (default pi/4)")
    ap.add_argument("--segment-min", type=float, default=SEGMENT_S[0],
                    help="shortest segment [s] (default %(default)s)")
    ap.add_argument("--segment-max", type=float, default=SEGMENT_S[1],
                    help="longest segment [s] (default %(default)s)")
    ap.add_argument("--segments", type=int, default=8,
                    help="commands per drive (default %(default)s)")
    ap.add_argument("--guard", action="store_true",
                    help="run the drives through the carry guard on the "
                         "leader's command (default: the follower alone, "
                         "as sim --no-guard)")
    ap.add_argument("--write", type=int, default=10, metavar="N",
                    help="write the N worst distinct drives (default "
                         "%(default)s)")
    ap.add_argument("--no-clairvoyant", action="store_true",
                    help="do not compute the clairvoyant margin of the "
                         "written drives that left the band")
    ap.add_argument("--out", metavar="DIR", default="out/falsify",
                    help="worst_NN.csv go here (default %(default)s)")
    ap.add_argument("--summary-json", metavar="PATH")
    ap.add_argument("--quiet", action="store_true", help="no progress")
    add_backend_args(ap)
    return ap


def config_from(args) -> Config:
    import yaml
    over = {}
    for item in args.set:
        key, sep, val = item.partition("=")
        if not sep:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        over[key.strip()] = yaml.safe_load(val)
    for flag, key in (("dmin", "controller.d_min"),
                      ("dmax", "controller.d_max"),
                      ("ddes", "controller.d_des"),
                      ("constraint_mode", "controller.constraint_mode")):
        if getattr(args, flag) is not None:
            over[key] = getattr(args, flag)
    return load_config(args.params_file, over)


def replay_command(csv_path: Path, args, cfg: Config) -> str:
    c = cfg.controller
    parts = ["python -m carry_follower.sim", f"--leader-twist {csv_path}",
             f"--dmin {c.d_min!r}", f"--dmax {c.d_max!r}"]
    if args.params_file:
        parts.append(f"--params-file {args.params_file}")
    if not args.guard:
        parts.append("--no-guard")
    return " ".join(parts)


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        cfg = config_from(args)
        env = Envelope(args.v_max, args.omega_max, args.segment_min,
                       args.segment_max, args.segments)
        if args.budget < 1:
            raise ValueError(f"--budget {args.budget}: must be >= 1")
        if args.write < 0:
            raise ValueError(f"--write {args.write}: must be >= 0")
        backend = make_backend(args.scheduler, args.workers,
                               args.scheduler_timeout)
    except (ValueError, OSError, ParameterError) as exc:
        print(f"falsify: error: {exc}", file=sys.stderr)
        return 2
    c = cfg.controller
    with backend:
        print(f"falsify: {args.method}, budget {args.budget}, seed "
              f"{args.seed}, band [{c.d_min}, {c.d_max}], mode "
              f"{c.constraint_mode}/{c.reference_mode}, ts {c.ts}, on "
              f"{backend.describe()}", file=sys.stderr)
        t0 = time.monotonic()
        search = falsify(cfg, env, args.budget, args.seed, args.method,
                         backend, args.popsize,
                         None if args.quiet else _progress())
        wall = time.monotonic() - t0
        distinct = search.distinct()
        worst = distinct[:args.write]
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        rows = []
        for i, (e, prof) in enumerate(worst, start=1):
            path = out / f"worst_{i:02d}.csv"
            prof.to_csv(path)
            rows.append({"csv": str(path), "margin_m": e.margin_m,
                         "d_min": e.result["d_min"],
                         "d_max": e.result["d_max"],
                         "replay": replay_command(path, args, cfg)})
        # The written files, read back and run again: the same margins.
        replays = backend.map(_replay_job, [(cfg, r["csv"], args.guard)
                                            for r in rows])
        for r, m in zip(rows, replays):
            r["replay_margin_m"] = m
        mismatch = [r for r in rows if r["replay_margin_m"] != r["margin_m"]]
        bad = [r for r in rows if r["margin_m"] < 0.0]
        if bad and not args.no_clairvoyant:
            print(f"falsify: clairvoyant bound for {len(bad)} drive(s) "
                  "out of band", file=sys.stderr)
            profs = [csv_scenario(r["csv"]).profile for r in bad]
            for r, cv in zip(bad, backend.map(
                    clairvoyant_job, [(cfg, p) for p in profs])):
                r["clairvoyant_margin_m"] = cv["margin_m"]
                r["clairvoyant_status"] = cv["status"]
    violating = sum(e.margin_m < 0.0 for e, _ in distinct)
    summary = {
        "worst_margin_m": search.best_so_far[-1],
        "violating_drives": violating,
        "violating_evaluations": sum(e.margin_m < 0 for e in search.evals),
        "distinct_drives": len(distinct),
        "budget": args.budget, "evaluations": len(search.evals),
        "method": args.method, "seed": args.seed,
        "band": [c.d_min, c.d_max], "d_des": c.d_des, "ts": c.ts,
        "constraint_mode": c.constraint_mode,
        "reference_mode": c.reference_mode,
        "params_file": args.params_file, "set": list(args.set),
        "guard": bool(args.guard),
        "envelope": asdict(env),
        "envelope_effective": dict(zip(("v_max", "omega_max"),
                                       env.limits(cfg))),
        "backend": backend.name, "wall_s": wall,
        "worst": rows, "best_so_far_m": search.best_so_far,
    }
    print(f"falsify: {len(search.evals)} simulations in {wall:.1f} s; "
          f"worst margin {summary['worst_margin_m'] * 1e3:+.2f} mm; "
          f"{violating} of {len(distinct)} distinct drives out of band")
    for r in rows:
        cv = r.get("clairvoyant_margin_m")
        print(f"  {r['csv']}: margin {r['margin_m'] * 1e3:+.2f} mm"
              + (f", clairvoyant {cv * 1e3:+.2f} mm" if cv is not None
                 else ""))
    if args.summary_json:
        p = Path(args.summary_json)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(summary, indent=1))
    if mismatch:
        print(f"falsify: error: {len(mismatch)} written drive(s) replay "
              "to another margin", file=sys.stderr)
        return 1
    return 0


def _replay_job(job) -> float:
    cfg, path, guard = job
    return margin_of(cfg, csv_scenario(path), guard)["margin_m"]


if __name__ == "__main__":
    sys.exit(main())
