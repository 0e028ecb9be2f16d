"""The clairvoyant bound: the largest band margin a follower with the same
motors could keep on a drive it knew in advance.

One optimal-control problem over the whole drive, on the plant the
simulator integrates (:mod:`.model`: eq. 5 on top of the unicycle, torque
per wheel within ``[torque_min, torque_max]``), the torque held over each
control period as the controller's is::

    maximize  s
    over      u_k in [torque_min, torque_max]^2,  x_k (k = 0..N)
    s.t.      x_0 = the simulator's start (at rest, at D^d behind the leader)
              x_{k+1} = RK4^M(x_k, u_k)          (M = sim.substeps steps)
              D_min + s <= D(t_j) <= D_max - s   at every sub-step t_j

with the leader's positions at the sub-steps from the leader model, exactly
as the simulator moves it.  Multiple shooting (a state per control period,
the ``M`` RK4 sub-steps inside), solved by IPOPT through CasADi to the
tolerance :data:`IPOPT_TOL`.  The shipped follower's own run (its torques,
re-integrated) is a feasible point and the warm start.

The margin reported (``margin_m``) is that of the best torque sequence
found, re-simulated on the plant with the project's own integrator
(:func:`model.integrate_plant`): a follower with these torques keeps this
margin, so the number is never optimistic about what is reachable.  It is
an upper bound on every causal follower only as far as IPOPT's point is the
global optimum of a non-convex problem (the distance constraints); the
problem is smooth and the warm start feasible, but no certificate of
globality is claimed.  Knowing the future, the optimal follower
pre-positions: the bound is loose for causal followers (see
``docs/adversary.md``).

    python -m carry_follower.clairvoyant --leader-twist FILE.csv \\
        --dmin 0.45 --dmax 0.55 --summary-json out/clairvoyant.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..control.leader import LeaderModel
from ..control.model import DiffDriveModel, integrate_plant
from ..params import Config, ParameterError, load_config
from ..simulation.scenarios import Scenario, csv_scenario

#: IPOPT's convergence tolerance (scaled NLP error) and the largest
#: constraint violation it accepts.
IPOPT_TOL = 1e-8
IPOPT_CONSTR_TOL = 1e-9


@dataclass
class ClairvoyantResult:
    margin_m: float           # best torque sequence, re-simulated
    nlp_margin_m: float       # IPOPT's solution, re-simulated
    nlp_objective_m: float    # IPOPT's s
    causal_margin_m: float    # the shipped follower on the same drive
    status: str
    iterations: int
    solve_s: float
    torque: np.ndarray        # (N, 2), the best sequence
    t_sub: np.ndarray
    d_sub: np.ndarray

    def summary(self) -> dict:
        return {"margin_m": self.margin_m,
                "nlp_margin_m": self.nlp_margin_m,
                "nlp_objective_m": self.nlp_objective_m,
                "causal_margin_m": self.causal_margin_m,
                "status": self.status, "iterations": self.iterations,
                "solve_s": self.solve_s, "steps": int(len(self.torque)),
                "ipopt_tol": IPOPT_TOL,
                "ipopt_constr_viol_tol": IPOPT_CONSTR_TOL}


def _grid(cfg: Config, scenario: Scenario):
    c = cfg.controller
    ts_ns = int(round(c.ts * 1e9))
    n_steps = int(round(scenario.duration / c.ts))
    m = cfg.sim.substeps
    h = np.empty((n_steps, m))
    for i in range(m):
        h[:, i] = (((i + 1) * ts_ns) // m - (i * ts_ns) // m) * 1e-9
    return n_steps, m, h


def leader_track(cfg: Config, scenario: Scenario) -> np.ndarray:
    """Leader ``(x, y)`` at every sub-step, shape ``(N, M, 2)``, as
    :func:`sim.simulate` moves it (the leader ignores the follower)."""
    n_steps, m, h = _grid(cfg, scenario)
    leader = LeaderModel.at(cfg.leader, scenario.leader_start)
    out = np.empty((n_steps, m, 2))
    for k in range(n_steps):
        cmd = scenario.profile.at(k * cfg.controller.ts)
        for i in range(m):
            leader.advance(cmd, h[k, i], 1)
            out[k, i] = leader.pose[:2]
    return out


def follower_start(scenario: Scenario) -> np.ndarray:
    return np.array([*scenario.follower_start, 0.0, 0.0])


def rollout(cfg: Config, scenario: Scenario, torque, lxy=None):
    """Re-simulate torques ``(N, 2)`` on the plant: node states ``(N+1,
    5)`` and ``D`` at ``t = 0`` and every sub-step."""
    n_steps, m, h = _grid(cfg, scenario)
    lxy = leader_track(cfg, scenario) if lxy is None else lxy
    model = DiffDriveModel.from_params(cfg.robot)
    x = follower_start(scenario)
    nodes = [x]
    l0 = np.array(scenario.leader_start[:2])
    d = [math.hypot(*(l0 - x[:2]))]
    for k in range(n_steps):
        for i in range(m):
            x = integrate_plant(model, x, torque[k], h[k, i], 1)
            d.append(math.hypot(*(lxy[k, i] - x[:2])))
        nodes.append(x)
    return np.array(nodes), np.array(d)


def margin(d: np.ndarray, cfg: Config) -> float:
    c = cfg.controller
    return float(min(np.min(d) - c.d_min, c.d_max - np.max(d)))


def _nlp(cfg: Config, scenario: Scenario, lxy: np.ndarray):
    try:
        import casadi as ca
    except ImportError as exc:  # pragma: no cover - pinned dependency
        raise RuntimeError(
            "the clairvoyant bound needs CasADi (pip install casadi; pinned "
            "in requirements.txt)") from exc
    n_steps, m, h = _grid(cfg, scenario)
    mod = DiffDriveModel.from_params(cfg.robot)
    x = ca.SX.sym("x", 5)
    u = ca.SX.sym("u", 2)
    hh = ca.SX.sym("h")
    bu = ca.mtimes(ca.DM(mod.B), u)

    def rhs(s):
        return ca.vertcat(s[3] * ca.cos(s[2]), s[3] * ca.sin(s[2]), s[4],
                          mod.a1 * s[3] + bu[0], mod.a2 * s[4] + bu[1])
    k1 = rhs(x)
    k2 = rhs(x + 0.5 * hh * k1)
    k3 = rhs(x + 0.5 * hh * k2)
    k4 = rhs(x + hh * k3)
    step = ca.Function("step", [x, u, hh],
                       [x + hh / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)])
    # One control period: M sub-steps; D at each against the leader.
    x0 = ca.SX.sym("x0", 5)
    uk = ca.SX.sym("uk", 2)
    lk = ca.SX.sym("lk", 2, m)
    hk = ca.SX.sym("hk", m)
    xs, ds = x0, []
    for i in range(m):
        xs = step(xs, uk, hk[i])
        ds.append(ca.sqrt((lk[0, i] - xs[0]) ** 2 + (lk[1, i] - xs[1]) ** 2))
    period = ca.Function("period", [x0, uk, lk, hk],
                         [xs, ca.horzcat(*ds)])
    pm = period.map(n_steps)
    X = ca.MX.sym("X", 5, n_steps + 1)
    U = ca.MX.sym("U", 2, n_steps)
    s = ca.MX.sym("s")
    L = ca.DM(lxy.transpose(2, 0, 1).reshape(2, m * n_steps))
    H = ca.DM(h.T)
    xend, D = pm(X[:, :n_steps], U, L, H)
    dvec = ca.vec(D)
    g = ca.vertcat(ca.vec(xend - X[:, 1:]), dvec - s, dvec + s)
    w = ca.vertcat(ca.vec(X), ca.vec(U), s)
    solver = ca.nlpsol("clairvoyant", "ipopt", {"x": w, "f": -s, "g": g}, {
        "ipopt.tol": IPOPT_TOL,
        "ipopt.constr_viol_tol": IPOPT_CONSTR_TOL,
        "ipopt.max_iter": 3000,
        "ipopt.print_level": 0, "print_time": False,
        "ipopt.sb": "yes"})
    c = cfg.controller
    nd = n_steps * m
    big = 1e20
    lbg = np.concatenate([np.zeros(5 * n_steps), np.full(nd, c.d_min),
                          np.full(nd, -big)])
    ubg = np.concatenate([np.zeros(5 * n_steps), np.full(nd, big),
                          np.full(nd, c.d_max)])
    xi = follower_start(scenario)
    lbx = np.full(w.shape[0], -big)
    ubx = np.full(w.shape[0], big)
    lbx[:5], ubx[:5] = xi, xi
    nx = 5 * (n_steps + 1)
    r = cfg.robot
    lbx[nx:nx + 2 * n_steps] = r.torque_min
    ubx[nx:nx + 2 * n_steps] = r.torque_max
    # The start counts as it does in the simulator's margin.
    d0 = math.hypot(*(np.array(scenario.leader_start[:2]) - xi[:2]))
    ubx[-1] = min(d0 - c.d_min, c.d_max - d0)
    return solver, (lbx, ubx, lbg, ubg), n_steps


def clairvoyant_bound(cfg: Config, scenario: Scenario,
                      causal_torque: np.ndarray | None = None
                      ) -> ClairvoyantResult:
    """Solve the whole-drive problem; see the module docstring.
    ``causal_torque`` (N, 2) is the shipped follower's torque sequence (run
    here when not given)."""
    if causal_torque is None:
        from ..simulation.sim import simulate
        causal_torque = np.asarray(simulate(cfg, scenario).torque, float)
    r = cfg.robot
    causal_torque = np.clip(np.asarray(causal_torque, float), r.torque_min,
                            r.torque_max)
    lxy = leader_track(cfg, scenario)
    nodes, d_causal = rollout(cfg, scenario, causal_torque, lxy)
    m_causal = margin(d_causal, cfg)
    solver, (lbx, ubx, lbg, ubg), n = _nlp(cfg, scenario, lxy)
    w0 = np.concatenate([nodes.reshape(-1), causal_torque.reshape(-1),
                         [min(m_causal, ubx[-1])]])
    t0 = time.perf_counter()
    sol = solver(x0=w0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    solve_s = time.perf_counter() - t0
    stats = solver.stats()
    w = np.asarray(sol["x"]).reshape(-1)
    nx = 5 * (n + 1)
    u_nlp = np.clip(w[nx:nx + 2 * n].reshape(n, 2), r.torque_min,
                    r.torque_max)
    _, d_nlp = rollout(cfg, scenario, u_nlp, lxy)
    m_nlp = margin(d_nlp, cfg)
    if m_nlp >= m_causal:
        best_u, best_d, best = u_nlp, d_nlp, m_nlp
    else:
        best_u, best_d, best = causal_torque, d_causal, m_causal
    _, _, h = _grid(cfg, scenario)
    t_sub = np.concatenate([[0.0], np.cumsum(h.reshape(-1))])
    return ClairvoyantResult(
        margin_m=best, nlp_margin_m=m_nlp, nlp_objective_m=float(w[-1]),
        causal_margin_m=m_causal, status=str(stats.get("return_status")),
        iterations=int(stats.get("iter_count", -1)), solve_s=solve_s,
        torque=best_u, t_sub=t_sub, d_sub=best_d)


def plot_bound(cfg: Config, scenario: Scenario, res: ClairvoyantResult,
               path: str | Path) -> Path:
    """D over the drive: the shipped follower and the clairvoyant one, with
    the band, above the leader's commands."""
    from . import plotting  # noqa: F401 - selects the headless backend
    from matplotlib.figure import Figure
    from ..simulation.sim import simulate
    tr = simulate(cfg, scenario)
    c = cfg.controller
    fig = Figure(figsize=(7.5, 5.0))
    ax, ax2 = fig.subplots(2, 1, sharex=True,
                           gridspec_kw={"height_ratios": [2, 1]})
    ax.plot(tr.t_sub, tr.d_sub, color="C3",
            label=f"shipped follower ({res.causal_margin_m * 1e3:+.1f} mm)")
    ax.plot(res.t_sub, res.d_sub, color="C0",
            label=f"clairvoyant ({res.margin_m * 1e3:+.1f} mm)")
    for b in (c.d_min, c.d_max):
        ax.axhline(b, color="k", ls="--", lw=0.9)
    ax.axhline(c.d_des, color="k", ls=":", lw=0.7)
    ax.set_ylabel("D [m]")
    ax.legend(fontsize="small", loc="best")
    ax.grid(True, alpha=0.3)
    p = scenario.profile
    tt = np.r_[p.t, p.end]
    ax2.step(tt, np.r_[p.v, p.v[-1]], where="post", label="v [m/s]")
    ax2.step(tt, np.r_[p.omega, p.omega[-1]], where="post",
             label="omega [rad/s]")
    ax2.set_xlabel("t [s]")
    ax2.set_ylabel("leader command")
    ax2.legend(fontsize="small", loc="best")
    ax2.grid(True, alpha=0.3)
    ax.set_title(f"{scenario.name}: band [{c.d_min}, {c.d_max}], "
                 f"{c.constraint_mode} mode")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m carry_follower.clairvoyant",
        description="The largest band margin any follower with the same "
        "motors could keep on a leader drive known in advance (one NLP "
        "over the whole drive, CasADi + IPOPT).")
    ap.add_argument("--leader-twist", required=True, metavar="FILE.csv",
                    help="leader drive, CSV with header t,v,omega")
    ap.add_argument("--dmin", type=float, help="D_min [m]")
    ap.add_argument("--dmax", type=float, help="D_max [m]")
    ap.add_argument("--ddes", type=float, help="D^d [m]")
    ap.add_argument("--params-file", metavar="YAML",
                    help="robot, leader, sim and band parameters (default: "
                         "config/carry_follower.yaml); the controller's own "
                         "settings choose the causal follower compared with")
    ap.add_argument("--summary-json", metavar="PATH")
    ap.add_argument("--plot", metavar="PNG",
                    help="D over the drive, shipped vs clairvoyant follower")
    args = ap.parse_args(argv)
    over = {f"controller.{k}": getattr(args, a) for a, k in
            (("dmin", "d_min"), ("dmax", "d_max"), ("ddes", "d_des"))
            if getattr(args, a) is not None}
    try:
        cfg = load_config(args.params_file, over)
        scenario = csv_scenario(args.leader_twist)
    except (ValueError, OSError, ParameterError) as exc:
        print(f"clairvoyant: error: {exc}", file=sys.stderr)
        return 2
    c = cfg.controller
    print(f"clairvoyant: {scenario.name}, {scenario.duration:.2f} s, band "
          f"[{c.d_min}, {c.d_max}]: solving ...", file=sys.stderr)
    res = clairvoyant_bound(cfg, scenario)
    s = res.summary()
    s.update({"drive": str(args.leader_twist), "band": [c.d_min, c.d_max]})
    print(f"clairvoyant margin {res.margin_m * 1e3:+.3f} mm (IPOPT "
          f"{res.status}, {res.iterations} iterations, {res.solve_s:.1f} s);"
          f" the shipped follower: {res.causal_margin_m * 1e3:+.3f} mm")
    if args.summary_json:
        p = Path(args.summary_json)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(s, indent=1))
    if args.plot:
        print(f"wrote {plot_bound(cfg, scenario, res, args.plot)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
