"""``python -m carry_follower.tools.world_picture``: a picture of a carry in
the MuJoCo world, and of the load dropped when the follower stops.

Runs one drive twice in the world (core simulator, which the
``carry_world`` node in lockstep equals), the controller stopping
``--stop-at`` seconds in: without the carry guard (the leader drives on,
the follower's wheels are braked, the load is dropped) and with it (the
leader is held).  Draws the run without the guard at three instants
(carrying; against the slide's end; dropped) rendered offscreen by MuJoCo
(EGL; a drawn top view where no offscreen GL works, or with ``--render
none``), and below them D(t) and the force at the slide's end of both
runs.  Writes one PNG (default ``docs/world_drop.png``).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

DEFAULT_OUT = Path(__file__).resolve().parents[2] / "docs" / "world_drop.png"


def _runs(drive: str, d_min: float, d_max: float, stop_at: float,
          duration: float):
    from ..params import load_config
    from ..simulation.scenarios import load_scenario
    from ..simulation.sim import simulate
    from ..simulation.world import WorldPlant
    cfg = load_config(overrides={"controller.d_min": d_min,
                                 "controller.d_max": d_max})
    sc = load_scenario(drive)
    out = {}
    for guard in (False, True):
        plant = WorldPlant(cfg, sc.leader_start, sc.follower_start,
                           keep_states=not guard)
        tr = simulate(cfg, sc, duration=duration, guard=guard,
                      controller_dies_at=stop_at, world=plant)
        out[guard] = (tr, plant)
    return cfg, out


def _instants(trace, plant, stop_at: float) -> list[float]:
    """Carrying (just before the stop); against the slide's end (the
    sample of the largest force before the drop); dropped (0.6 s later)."""
    t = np.asarray(trace.t_sub)
    f = np.asarray(trace.load_force)
    drops = plant.world.drop_times
    t_drop = drops[0] if drops else t[-1]
    # the force is sampled at the end of each sub-step: the drop's own
    # sample holds the force that broke the load away
    upto = (t <= t_drop + 0.01) & (t > stop_at)
    t_end = float(t[upto][np.argmax(f[upto])]) if upto.any() else stop_at
    return [max(0.0, stop_at - 0.5), t_end, min(t[-1], t_drop + 0.6)]


def _qpos_at(plant, t: float):
    times = np.array([h[0] for h in plant.history])
    return plant.history[int(np.argmin(np.abs(times - t)))][1]


def _render(plant, qpos, width=480, height=360):
    import mujoco
    w = plant.world
    d = mujoco.MjData(w.model)
    d.qpos[:] = qpos
    if w.has_load and not w.attached:
        d.eq_active[w._eq_follower] = 0
    mujoco.mj_forward(w.model, d)
    cam = mujoco.MjvCamera()
    lp = d.xpos[w._body["leader"]]
    fp = d.xpos[w._body["follower"]]
    cam.lookat[:] = 0.5 * (lp + fp)
    cam.distance = 1.6
    cam.elevation = -40.0
    heading = math.degrees(math.atan2(lp[1] - fp[1], lp[0] - fp[0]))
    cam.azimuth = heading + 120.0
    with mujoco.Renderer(w.model, height, width) as r:
        r.update_scene(d, camera=cam)
        return r.render()


def _top_view(ax, plant, qpos, cfg) -> None:
    """A drawn top view: the robots as boxes, the load as a bar."""
    import mujoco
    from matplotlib.patches import Polygon
    w = plant.world
    d = mujoco.MjData(w.model)
    d.qpos[:] = qpos
    mujoco.mj_forward(w.model, d)
    for k, color in (("leader", "tab:blue"), ("follower", "tab:orange")):
        b = w._body[k]
        c, rot = d.xpos[b][:2], d.xmat[b].reshape(3, 3)[:2, :2]
        box = np.array([[0.15, 0.08], [-0.15, 0.08], [-0.15, -0.08],
                        [0.15, -0.08]])
        ax.add_patch(Polygon(c + box @ rot.T, closed=True, color=color,
                             alpha=0.8))
    if w.has_load:
        lb = w._load_body
        a = d.xpos[lb][:2]
        axis = d.xmat[lb].reshape(3, 3)[:2, 0]
        e = a + axis * cfg.world.load_length
        ax.plot([a[0], e[0]], [a[1], e[1]], color="tab:green", lw=4)
    mid = 0.5 * (d.xpos[w._body["leader"]][:2]
                 + d.xpos[w._body["follower"]][:2])
    ax.set_xlim(mid[0] - 0.8, mid[0] + 0.8)
    ax.set_ylim(mid[1] - 0.6, mid[1] + 0.6)
    ax.set_aspect("equal")


def draw(drive="straight", d_min=0.45, d_max=0.55, stop_at=1.5,
         duration=4.0, out: Path = DEFAULT_OUT, render: str = "auto") -> dict:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from ..analysis.plotting import DPI
    cfg, runs = _runs(drive, d_min, d_max, stop_at, duration)
    tr, plant = runs[False]
    instants = _instants(tr, plant, stop_at)
    fig = Figure(figsize=(12, 7.5))
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, 3, height_ratios=[1.15, 1.0])
    t_sub = np.asarray(tr.t_sub)
    rendered = render != "none"
    labels = ("carrying", "at the slide's end", "dropped")
    for i, (t, label) in enumerate(zip(instants, labels)):
        ax = fig.add_subplot(grid[0, i])
        q = _qpos_at(plant, t)
        j = int(np.argmin(np.abs(t_sub - t)))
        title = (f"t = {t:.2f} s, {label}\nD = {tr.d_sub[j]:.3f} m, "
                 f"force {tr.load_force[j]:.0f} N")
        img = None
        if rendered:
            try:
                img = _render(plant, q)
            except Exception as exc:  # noqa: BLE001 - no offscreen GL here
                if render == "egl":
                    raise
                print(f"world_picture: no offscreen rendering ({exc}); "
                      f"drawing top views", file=sys.stderr)
                rendered = False
        if img is not None:
            ax.imshow(img)
            ax.set_xticks([])
            ax.set_yticks([])
        else:
            _top_view(ax, plant, q, cfg)
            ax.set_xlabel("x [m]")
        ax.set_title(title, fontsize=10)
    ax_d = fig.add_subplot(grid[1, :2])
    ax_f = fig.add_subplot(grid[1, 2])
    for guard, style in ((False, "-"), (True, "--")):
        r, _ = runs[guard]
        name = "carry guard" if guard else "no guard"
        ax_d.plot(r.t_sub, r.d_sub, style, label=name)
        ax_f.plot(r.t_sub, r.load_force, style, label=name)
    for y in (d_min, d_max):
        ax_d.axhline(y, color="tab:red", lw=0.8)
    ax_d.axhline(cfg.controller.d_des, color="tab:green", lw=0.8, ls=":")
    ax_d.axvline(stop_at, color="0.4", lw=0.8, ls=":")
    ax_d.set_ylim(d_min - 0.05, min(max(tr.d_sub) + 0.05, d_max + 0.4))
    ax_d.set_xlabel("t [s]")
    ax_d.set_ylabel("D [m]")
    ax_d.set_title(f"{drive}: the controller stops at {stop_at:g} s "
                   f"(band [{d_min:g}, {d_max:g}] m)", fontsize=10)
    ax_d.legend(loc="upper left", fontsize=9)
    ax_f.axhline(cfg.world.breakaway_force, color="tab:red", lw=0.8)
    ax_f.set_xlabel("t [s]")
    ax_f.set_ylabel("force at the slide's end [N]")
    ax_f.set_title(f"load dropped past {cfg.world.breakaway_force:g} N",
                   fontsize=10)
    ax_f.legend(loc="upper left", fontsize=9)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=DPI)
    s0, s1 = runs[False][0].summary(), runs[True][0].summary()
    return {"path": str(out), "rendered": rendered, "instants": instants,
            "no_guard": s0, "guard": s1}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m carry_follower.tools.world_picture",
        description="Picture a carry in the MuJoCo world and the load "
                    "dropped when the follower stops.")
    ap.add_argument("--drive", default="straight")
    ap.add_argument("--dmin", type=float, default=0.45)
    ap.add_argument("--dmax", type=float, default=0.55)
    ap.add_argument("--stop-at", type=float, default=1.5, metavar="T",
                    help="the controller stops T seconds in (default 1.5)")
    ap.add_argument("--duration", type=float, default=4.0)
    ap.add_argument("--render", choices=["auto", "egl", "none"],
                    default="auto",
                    help="frames rendered by MuJoCo offscreen (auto: where "
                         "it works), or drawn top views (none)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT,
                    metavar="FILE.png")
    args = ap.parse_args(argv)
    if not 0.0 < args.stop_at < args.duration:
        ap.error("need 0 < --stop-at < --duration")
    try:
        res = draw(args.drive, args.dmin, args.dmax, args.stop_at,
                   args.duration, args.out, args.render)
    except (ValueError, KeyError, ImportError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for k in ("no_guard", "guard"):
        s = res[k]
        print(f"{k:8s}: load dropped {s['load_dropped']}, peak force "
              f"{s['load_force_max']:.1f} N, D in [{s['d_min']:.3f}, "
              f"{s['d_max']:.3f}] m, {s['violations']} samples out")
    print(f"wrote {res['path']} ("
          + ("rendered by MuJoCo" if res["rendered"] else "drawn top views")
          + ")")
    return 0


if __name__ == "__main__":
    sys.exit(main())
