"""Plots of a follower run: pure plotting, no ROS, no simulation.

Input is the ``arrays`` dict of :meth:`carry_follower.simulation.sim.Trace.arrays`
(or a dict of the same keys read from a bag) and the run summary of
:func:`carry_follower.analysis.metrics.summarize`.  Every figure needs only some of
the keys; a figure whose keys are missing is skipped, so a bag without, say,
solver timing still gets its path and distance plots.

Figures written by :func:`plot_trace` (``<prefix><name>.png``):

``path``      leader and follower paths with the allowed band (the annulus
              ``D_min <= D <= D_max`` around the leader) drawn every
              :data:`BAND_EVERY_S` seconds, as figs. 13, 15, 17, 19 of the
              paper;
``distance``  D(t) with D_min, D_max and D^d, samples outside the band
              highlighted, as figs. 14, 16, 18, 20;
``velocity``  v and omega of the follower against their references
              (eqs. 12-13) and bounds (eqs. 19, 21 and motor limits);
``torque``    the wheel torques [u_r, u_l];
``solver``    QP solve time, controller step time and OSQP iterations.

Figures are built as :class:`matplotlib.figure.Figure` objects, not through
pyplot, so they keep no global state and always render with Agg.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

# Headless by default.  If the importing program already uses pyplot (an
# interactive session), leave its backend alone: switching would close its
# figures, and the Figure objects below render with Agg regardless.
if "matplotlib.pyplot" not in sys.modules:
    matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib import image as mpl_image  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Annulus, Circle, Patch  # noqa: E402

from .metrics import latency_series  # noqa: E402

#: The figures' resolution [dots per inch] unless the environment's
#: ``CARRY_FOLLOWER_PLOT_DPI`` sets one in :data:`DPI_RANGE` (lower for
#: quick looks and cheap test runs, higher for print).
DEFAULT_DPI = 120
DPI_RANGE = (20, 600)


def dpi_from_env(environ=os.environ) -> int:
    """The figures' DPI: ``CARRY_FOLLOWER_PLOT_DPI`` when set, else
    :data:`DEFAULT_DPI`; a value that is not a whole number in
    :data:`DPI_RANGE` is refused with the variable's name."""
    text = environ.get("CARRY_FOLLOWER_PLOT_DPI", "").strip()
    if not text:
        return DEFAULT_DPI
    try:
        dpi = int(text)
    except ValueError:
        dpi = None
    if dpi is None or not DPI_RANGE[0] <= dpi <= DPI_RANGE[1]:
        raise ValueError(
            f"CARRY_FOLLOWER_PLOT_DPI={text!r}: a whole number from "
            f"{DPI_RANGE[0]} to {DPI_RANGE[1]} expected")
    return dpi


#: The figures' resolution, read from the environment at import (a bad
#: value leaves the default here and is raised by :func:`check_dpi_env`).
try:
    DPI = dpi_from_env()
    _DPI_ERROR: ValueError | None = None
except ValueError as _exc:
    DPI, _DPI_ERROR = DEFAULT_DPI, _exc


def check_dpi_env() -> None:
    """Raise the ``ValueError`` of a bad ``CARRY_FOLLOWER_PLOT_DPI`` (read
    at import).  The tools call it with their other arguments, so that a
    run that would plot stops before it starts; :func:`plot_trace` and
    :func:`plot_comparison` call it too."""
    if _DPI_ERROR is not None:
        raise ValueError(str(_DPI_ERROR))


#: Interval at which the allowed band is drawn around the leader [s].
BAND_EVERY_S = 2.0

LEADER_COLOR = "tab:blue"
FOLLOWER_COLOR = "tab:orange"
BAND_COLOR = "tab:green"
LIMIT_COLOR = "tab:red"
DES_COLOR = "tab:green"
VIOLATION_COLOR = "crimson"

__all__ = ["plot_trace", "plot_comparison", "FIGURES", "LATENCY_FIGURE"]

#: Names of the figures :func:`plot_trace` writes when every key is there.
FIGURES = ("path", "distance", "velocity", "torque", "solver")
#: The figure a realtime run adds (its status records carry the latency
#: budget; in lockstep every figure of it is 0, and it is left out).
LATENCY_FIGURE = "latency"


# --------------------------------------------------------------------------
# input helpers
# --------------------------------------------------------------------------

def _get(arrays: Mapping[str, Any], key: str, cols: int | None = None):
    """``arrays[key]`` as an array, or ``None`` if missing, empty or of the
    wrong shape (``cols`` columns when given, else one-dimensional)."""
    if key not in arrays or arrays[key] is None:
        return None
    a = np.asarray(arrays[key])
    if a.size == 0:
        return None
    if cols is None:
        return a.reshape(-1) if a.ndim <= 1 else None
    if a.ndim != 2 or a.shape[1] < cols:
        return None
    return a


def _float(a):
    return None if a is None else np.asarray(a, dtype=float)


def _pair(t, y):
    """``(t, y)`` if both exist and have the same length, else ``None``."""
    if t is None or y is None or len(t) != len(y) or len(t) == 0:
        return None
    return t, y


def _band(summary: Mapping[str, Any]):
    """``(D_min, D_max)`` of the constraint (not the measured extremes)."""
    b = summary.get("band")
    if b is None or len(b) != 2:
        return None
    lo, hi = float(b[0]), float(b[1])
    return (lo, hi) if math.isfinite(lo) and math.isfinite(hi) else None


def _d_des(summary: Mapping[str, Any]):
    v = summary.get("d_des")
    return float(v) if v is not None and math.isfinite(float(v)) else None


def _distance_series(arrays):
    """D(t), at sub-step rate if available, else at control rate."""
    sub = _pair(_float(_get(arrays, "t_sub")), _float(_get(arrays, "d_sub")))
    if sub is not None:
        return sub
    return _pair(_float(_get(arrays, "t")), _float(_get(arrays, "distance")))


def _xy_series(arrays, who: str):
    """``(t, xy)`` of ``who`` ('leader' / 'follower'), sub-step if there."""
    xy = _float(_get(arrays, f"{who}_xy_sub", 2))
    t = _float(_get(arrays, "t_sub"))
    if xy is not None:
        if t is None or len(t) != len(xy):
            t = None
        return t, xy[:, :2]
    pose = _float(_get(arrays, f"{who}_pose", 2))
    if pose is None:
        return None, None
    t = _float(_get(arrays, "t"))
    if t is None or len(t) != len(pose):
        t = None
    return t, pose[:, :2]


def _fmt_band(band) -> str:
    return "no band" if band is None else \
        f"band [{band[0]:.2f}, {band[1]:.2f}] m"


def _describe(summary: Mapping[str, Any]) -> str:
    """``'straight, band [0.40, 0.60] m, constraints: paper'``."""
    parts = []
    if summary.get("scenario"):
        parts.append(str(summary["scenario"]))
    parts.append(_fmt_band(_band(summary)))
    if summary.get("constraint_mode"):
        parts.append(f"constraints: {summary['constraint_mode']}")
    return ", ".join(parts)


def _runs_outside(mask: np.ndarray):
    """``[(i0, i1), ...]``: index ranges (inclusive) where ``mask`` holds."""
    m = np.asarray(mask, bool)
    if not m.any():
        return []
    edges = np.diff(np.concatenate([[0], m.astype(int), [0]]))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1) - 1
    return list(zip(starts, ends))


def _new_figure(w: float, h: float, rows: int = 1, sharex=True):
    fig = Figure(figsize=(w, h), dpi=DPI, layout="constrained")
    axes = fig.subplots(rows, 1, sharex=sharex, squeeze=False)[:, 0]
    return fig, axes


def _save(fig: Figure, path: Path) -> Path:
    """Render once and write the pixels as a PNG.  (``savefig`` drew each
    figure twice, once to lay it out and once to render it: the same
    pixels, tested, for a quarter more CPU.)"""
    canvas = FigureCanvasAgg(fig)
    canvas.draw()   # the constrained layout runs inside the draw
    mpl_image.imsave(path, np.asarray(canvas.buffer_rgba()), format="png",
                     dpi=DPI)
    return path


def _set_xlim(ax, lo, hi) -> None:
    """Clip the time axis to the data, unless it spans no time at all
    (one sample), where matplotlib would warn about a singular range."""
    if math.isfinite(lo) and math.isfinite(hi) and hi > lo:
        ax.set_xlim(lo, hi)


def _finite_limits(*series, pad: float = 0.08, floor_span: float = 1e-3):
    vals = [np.asarray(s, float).ravel() for s in series if s is not None]
    vals = [v[np.isfinite(v)] for v in vals]
    vals = [v for v in vals if v.size]
    if not vals:
        return None
    lo = min(v.min() for v in vals)
    hi = max(v.max() for v in vals)
    span = max(hi - lo, floor_span)
    return lo - pad * span, hi + pad * span


# --------------------------------------------------------------------------
# figures of one run
# --------------------------------------------------------------------------

def _plot_path(arrays, summary, path: Path) -> Path | None:
    t_l, lxy = _xy_series(arrays, "leader")
    t_f, fxy = _xy_series(arrays, "follower")
    if lxy is None or fxy is None:
        return None
    band = _band(summary)
    fig, (ax,) = _new_figure(7.5, 7.0)
    ax.plot(lxy[:, 0], lxy[:, 1], color=LEADER_COLOR, lw=2.0,
            label="leader", zorder=3)
    ax.plot(fxy[:, 0], fxy[:, 1], color=FOLLOWER_COLOR, lw=2.0,
            label="follower", zorder=3)
    for xy, c in ((lxy, LEADER_COLOR), (fxy, FOLLOWER_COLOR)):
        ax.plot(*xy[0], marker="o", ms=9, color=c, mec="k", zorder=5)
        ax.plot(*xy[-1], marker="s", ms=9, color=c, mec="k", zorder=5)
    handles, _ = ax.get_legend_handles_labels()
    handles += [
        Line2D([], [], ls="", marker="o", ms=8, mfc="w", mec="k",
               label="start"),
        Line2D([], [], ls="", marker="s", ms=8, mfc="w", mec="k",
               label="end"),
    ]
    same_clock = (t_l is not None and t_f is not None and len(t_l) == len(t_f)
                  and len(lxy) == len(fxy))
    if band is not None and t_l is not None \
            and np.isfinite(t_l[[0, -1]]).all():
        d_lo, d_hi = band
        marks = np.arange(t_l[0], t_l[-1] + 1e-9, BAND_EVERY_S)
        idx = np.unique(np.clip(np.searchsorted(t_l, marks - 1e-9), 0,
                                len(t_l) - 1))
        for i in idx:
            c = tuple(lxy[i])
            if not np.all(np.isfinite(c)):
                continue
            ax.add_patch(Annulus(c, d_hi, d_hi - d_lo, facecolor=BAND_COLOR,
                                 alpha=0.10, edgecolor="none", zorder=1))
            for r in band:
                ax.add_patch(Circle(c, r, fill=False, lw=0.6, ls="--",
                                    edgecolor=BAND_COLOR, alpha=0.7,
                                    zorder=1))
            ax.annotate(f"{t_l[i]:.0f} s", c,
                        xytext=(c[0] + d_hi * 0.74, c[1] + d_hi * 0.74),
                        textcoords="data", fontsize=7, color="dimgray",
                        ha="left", va="bottom")
            if same_clock:
                ax.plot([lxy[i, 0], fxy[i, 0]], [lxy[i, 1], fxy[i, 1]],
                        color="dimgray", lw=0.8, zorder=2)
                ax.plot(*fxy[i], marker=".", color=FOLLOWER_COLOR, ms=6,
                        zorder=4)
        handles.append(Patch(
            facecolor=BAND_COLOR, alpha=0.25, edgecolor=BAND_COLOR,
            label=f"allowed follower region D_min <= D <= D_max, around "
                  f"the leader every {BAND_EVERY_S:g} s"))
        if same_clock:
            handles.append(Line2D([], [], color="dimgray", lw=0.8,
                                  label="leader-follower at that instant"))
    if band is not None and same_clock:
        d = np.hypot(*(lxy - fxy).T)
        out = (d < band[0]) | (d > band[1])
        if out.any():
            ax.plot(fxy[out, 0], fxy[out, 1], ls="", marker=".", ms=3,
                    color=VIOLATION_COLOR, zorder=4)
            handles.append(Line2D(
                [], [], ls="", marker=".", ms=8, color=VIOLATION_COLOR,
                label=f"follower outside the band ({int(out.sum())} "
                      f"samples)"))
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(handles=handles, loc="upper center",
              bbox_to_anchor=(0.5, -0.07), ncol=2, fontsize=8)
    ax.set_title(f"Paths of leader and follower\n{_describe(summary)}")
    return _save(fig, path)


def _plot_distance_on(ax, t, d, band, label="D"):
    """D(t) in black, samples outside ``band`` and their spans in red;
    returns how many samples are outside."""
    ax.plot(t, d, color="k", lw=1.4, label=label, zorder=3)
    n_out = 0
    if band is not None:
        out = (d < band[0]) | (d > band[1])
        n_out = int(out.sum())
        for i0, i1 in _runs_outside(out):
            ax.axvspan(t[i0], t[i1], color=VIOLATION_COLOR, alpha=0.15,
                       lw=0, zorder=1)
        if n_out:
            ax.plot(t[out], d[out], ls="", marker=".", ms=3,
                    color=VIOLATION_COLOR, zorder=4)
    return n_out


def _band_lines(ax, band, d_des, shade=True):
    if band is not None:
        if shade:
            ax.axhspan(band[0], band[1], color=BAND_COLOR, alpha=0.07,
                       lw=0, zorder=0)
        ax.axhline(band[1], color=LIMIT_COLOR, ls="--", lw=1.2,
                   label=f"D_max = {band[1]:.3g} m")
        ax.axhline(band[0], color=LIMIT_COLOR, ls="-.", lw=1.2,
                   label=f"D_min = {band[0]:.3g} m")
    if d_des is not None:
        ax.axhline(d_des, color=DES_COLOR, ls=":", lw=1.4,
                   label=f"D^d = {d_des:.3g} m")


def _plot_distance(arrays, summary, path: Path) -> Path | None:
    series = _distance_series(arrays)
    if series is None:
        return None
    t, d = series
    band, d_des = _band(summary), _d_des(summary)
    fig, (ax,) = _new_figure(9.0, 4.8)
    _band_lines(ax, band, d_des)
    pred = _pair(_float(_get(arrays, "t")), _float(_get(arrays, "d_pred_min")))
    hi = _float(_get(arrays, "d_pred_max"))
    if pred is not None and hi is not None and hi.shape == pred[1].shape \
            and np.isfinite(pred[1]).any():
        ax.fill_between(pred[0], pred[1], hi, step="post", color="0.6",
                        alpha=0.35, lw=0,
                        label="predicted D over the horizon (min-max)")
    n_out = _plot_distance_on(ax, t, d, band, label="D (measured)")
    if np.isfinite(d).any():
        i_lo, i_hi = int(np.nanargmin(d)), int(np.nanargmax(d))
        ax.plot(t[i_lo], d[i_lo], marker="v", ms=8, color="k", ls="",
                label=f"min D = {d[i_lo]:.3f} m at t = {t[i_lo]:.2f} s")
        ax.plot(t[i_hi], d[i_hi], marker="^", ms=8, color="k", ls="",
                label=f"max D = {d[i_hi]:.3f} m at t = {t[i_hi]:.2f} s")
    if band is not None:
        if n_out:
            ax.plot([], [], ls="", marker="s", ms=8, color=VIOLATION_COLOR,
                    alpha=0.4, label=f"outside the band: {n_out} samples")
        else:
            ax.plot([], [], ls="", label="no sample outside the band")
    lim = _finite_limits(d, band, d_des, pad=0.25)
    if lim is not None:
        ax.set_ylim(*lim)
    _set_xlim(ax, t[0], t[-1])
    ax.set_xlabel("time t [s]")
    _dress(ax, "leader-follower distance D [m]")
    ax.set_title(f"Distance D(t)\n{_describe(summary)}")
    return _save(fig, path)


def _dress(ax, ylabel: str) -> None:
    """Y label, grid and the legend outside on the right: every panel."""
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8,
              borderaxespad=0.0)


def _plot_velocity(arrays, summary, path: Path) -> Path | None:
    t = _float(_get(arrays, "t"))
    ft = _float(_get(arrays, "follower_twist", 2))
    if _pair(t, ft) is None:
        return None
    lt = _float(_get(arrays, "leader_twist", 2))
    if lt is not None and len(lt) != len(t):
        lt = None
    mode = summary.get("constraint_mode")
    fig, axes = _new_figure(9.0, 6.6, rows=2)
    specs = (
        (0, "v", "v_ref", "v_min", "v_max", "forward velocity v [m/s]",
         "v_f", "v^d (eq. 12)"),
        (1, "omega", "omega_ref", "omega_min", "omega_max",
         "angular velocity omega [rad/s]", "omega_f", "omega^d (eq. 13)"),
    )
    for col, name, k_ref, k_lo, k_hi, ylabel, lab_f, lab_ref in specs:
        ax = axes[col]
        ref = _float(_get(arrays, k_ref))
        lo = _float(_get(arrays, k_lo))
        hi = _float(_get(arrays, k_hi))
        ref = ref if _pair(t, ref) else None
        lo = lo if _pair(t, lo) else None
        hi = hi if _pair(t, hi) else None
        if lo is not None and hi is not None:
            ok, bad = lo <= hi, lo > hi  # both False where a bound is NaN
            ax.fill_between(t, lo, hi, where=ok, step="post",
                            color=BAND_COLOR, alpha=0.12, lw=0,
                            label="allowed by the bounds")
            if bad.any():
                ax.fill_between(t, hi, lo, where=bad, step="post",
                                color=VIOLATION_COLOR, alpha=0.3, lw=0,
                                label="bounds contradict (min > max)")
        bound_src = ("distance band + motor limits" if mode == "paper"
                     else "motor limits" if mode == "none" else "bounds")
        if hi is not None:
            ax.step(t, hi, where="post", color=LIMIT_COLOR, ls="--", lw=1.0,
                    label=f"{name}_max ({bound_src})")
        if lo is not None:
            ax.step(t, lo, where="post", color=LIMIT_COLOR, ls="-.", lw=1.0,
                    label=f"{name}_min ({bound_src})")
        if lt is not None:
            ax.plot(t, lt[:, col], color=LEADER_COLOR, lw=1.0, alpha=0.8,
                    label=f"leader {name}")
        if ref is not None:
            ax.step(t, ref, where="post", color="k", ls=":", lw=1.4,
                    label=lab_ref)
        ax.plot(t, ft[:, col], color=FOLLOWER_COLOR, lw=1.6,
                label=f"follower {lab_f} (measured)")
        lim = _finite_limits(ft[:, col], ref, lo, hi,
                             None if lt is None else lt[:, col])
        if lim is not None:
            ax.set_ylim(*lim)
        _dress(ax, ylabel)
    axes[-1].set_xlabel("time t [s]")
    _set_xlim(axes[-1], t[0], t[-1])
    fig.suptitle(f"Follower velocities, references and bounds\n"
                 f"{_describe(summary)}")
    return _save(fig, path)


def _plot_torque(arrays, summary, path: Path) -> Path | None:
    t = _float(_get(arrays, "t"))
    u = _float(_get(arrays, "torque", 2))
    if _pair(t, u) is None:
        return None
    fig, (ax,) = _new_figure(9.0, 4.2)
    lim = summary.get("torque_limits")
    if lim is not None and len(lim) == 2:
        ax.axhline(float(lim[1]), color=LIMIT_COLOR, ls="--", lw=1.0,
                   label=f"torque limits {float(lim[0]):g} / "
                         f"{float(lim[1]):g} N m")
        ax.axhline(float(lim[0]), color=LIMIT_COLOR, ls="--", lw=1.0)
    ax.step(t, u[:, 0], where="post", color="tab:purple", lw=1.3,
            label="u_r (right wheel)")
    ax.step(t, u[:, 1], where="post", color="tab:cyan", lw=1.3,
            label="u_l (left wheel)")
    _set_xlim(ax, t[0], t[-1])
    ax.set_xlabel("time t [s]")
    _dress(ax, "wheel torque [N m]")
    ax.set_title(f"Wheel torques (held for one sample)\n{_describe(summary)}")
    return _save(fig, path)


def _stats_us(x):
    x = x[np.isfinite(x)]
    if not x.size:
        return ""
    return (f"median {np.median(x):.0f} us, p99 {np.percentile(x, 99):.0f}"
            f" us, max {x.max():.0f} us")


def _plot_solver(arrays, summary, path: Path) -> Path | None:
    t = _float(_get(arrays, "t"))
    if t is None:
        return None
    times = {}
    for key, lab, c in (("step_time_s", "controller step", "tab:gray"),
                        ("solve_time_s", "OSQP update + solve", "tab:blue")):
        y = _float(_get(arrays, key))
        if _pair(t, y) is not None:
            times[key] = (y * 1e6, lab, c)
    it = _float(_get(arrays, "iterations"))
    it = it if _pair(t, it) is not None else None
    if not times and it is None:
        return None
    rows = int(bool(times)) + int(it is not None)
    fig, axes = _new_figure(9.0, 1.6 + 2.6 * rows, rows=rows)
    ok = _get(arrays, "success")
    failed = (~ok.astype(bool)) if _pair(t, ok) is not None else None
    src = _get(arrays, "source")
    fallback = (np.asarray(src).astype(str) != "qp") \
        if _pair(t, src) is not None else None
    row = 0
    if times:
        ax = axes[row]
        row += 1
        positive = True
        for y, lab, c in times.values():
            ax.plot(t, y, color=c, lw=1.0, label=f"{lab}: {_stats_us(y)}")
            positive &= bool(np.all(y[np.isfinite(y)] > 0))
        top = max(float(np.nanmax(y)) for y, _, _ in times.values())
        if positive:
            # Spikes are orders above the median: log scale, with headroom
            # above the data for the legend.
            ax.set_yscale("log")
            bottom = min(float(np.nanmin(y)) for y, _, _ in times.values())
            ax.set_ylim(bottom / 1.5, top * 6.0)
        elif math.isfinite(top) and top > 0:
            ax.set_ylim(bottom=0, top=top * 1.4)
        ax.set_ylabel("wall time [us]")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="upper left", fontsize=8, framealpha=0.9)
    if it is not None:
        ax = axes[row]
        ax.step(t, it, where="post", color="tab:blue", lw=1.0,
                label=f"OSQP iterations (median {np.median(it):.0f}, "
                      f"max {it.max():.0f})")
        if failed is not None:
            ax.plot(t[failed], it[failed], ls="", marker="x", ms=7,
                    color=VIOLATION_COLOR,
                    label=f"QP not solved: {int(failed.sum())} steps")
        if fallback is not None and fallback.any():
            ax.plot(t[fallback], np.zeros(int(fallback.sum())), ls="",
                    marker="|", ms=10, color="k",
                    label=f"torque not from the QP: {int(fallback.sum())} "
                          f"steps")
        ax.set_ylabel("OSQP iterations")
        ax.set_ylim(0, max(float(np.nanmax(it)), 1.0) * 1.45)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left", fontsize=8, framealpha=0.9)
    axes[-1].set_xlabel("time t [s]")
    _set_xlim(axes[-1], t[0], t[-1])
    fig.suptitle(f"QP solver effort\n{_describe(summary)}")
    return _save(fig, path)


def _plot_latency(arrays, summary, path: Path) -> Path | None:
    """The latency budget of a realtime run, step by step from the first
    engaged one: each step's odometry->torque (the older state's age when
    its torque left) and its part before the step's trigger
    (odometry->trigger), the late periods marked; below, their
    distribution with the p50 and p99."""
    t_all = _float(_get(arrays, "t"))
    cols = [_float(_get(arrays, k)) for k in (
        "readiness", "state_age_leader_s", "state_age_follower_s",
        "cycle_latency_s")]
    if t_all is None or any(_pair(t_all, y) is None for y in cols):
        return None
    ser = latency_series(*cols)
    if ser is None:
        return None
    sel = ser["engaged"]
    o2t, trig = ser["odom_to_torque"], ser["odom_to_trigger"]
    t = t_all[sel]
    if not np.any(o2t > 0):
        return None         # lockstep: no time passes during a step
    fig, axes = _new_figure(9.0, 6.4, rows=2, sharex=False)
    ax = axes[0]
    for y, lab, c in ((o2t, "odometry -> torque", "tab:red"),
                      (trig, "odometry -> trigger (before the step)",
                       "tab:blue")):
        ax.plot(t, y, color=c, lw=0.7, label=f"{lab}: p50 "
                f"{np.percentile(y, 50):.2f}, p99 {np.percentile(y, 99):.2f}"
                f", max {y.max():.2f} ms")
    late = _float(_get(arrays, "late_cycles"))
    if _pair(t_all, late) is not None:
        grew = np.diff(late[sel], prepend=late[sel][0]) > 0
        if grew.any():
            ax.plot(t[grew], o2t[grew], ls="", marker="x", ms=6,
                    color=VIOLATION_COLOR,
                    label=f"late period: {int(grew.sum())}")
    if np.all(trig > 0):
        ax.set_yscale("log")
        ax.set_ylim(trig.min() / 1.5, o2t.max() * 6.0)
    else:
        ax.set_ylim(bottom=min(0.0, float(trig.min())),
                    top=float(o2t.max()) * 1.4)
    ax.set_ylabel("latency [ms]")
    ax.set_xlabel("time t [s]")
    _set_xlim(ax, t[0], t[-1])
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="upper left", fontsize=8, framealpha=0.9)
    ax = axes[1]
    hi = float(np.percentile(o2t, 99.9)) * 1.3
    bins = np.linspace(min(0.0, float(trig.min())), max(hi, 1e-3), 80)
    for y, lab, c in ((o2t, "odometry -> torque", "tab:red"),
                      (trig, "odometry -> trigger", "tab:blue")):
        ax.hist(np.clip(y, bins[0], bins[-1]), bins=bins, color=c,
                alpha=0.5, label=lab)
        for q, ls in ((50, ":"), (99, "--")):
            ax.axvline(np.percentile(y, q), color=c, ls=ls, lw=1.0)
    ax.set_yscale("log")
    ax.set_xlabel("latency [ms] (dotted: p50, dashed: p99; the last bin "
                  "holds everything beyond)")
    ax.set_ylabel("steps")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    fig.suptitle(f"Latency budget, {int(sel.sum())} engaged steps\n"
                 f"{_describe(summary)}")
    return _save(fig, path)


_PLOTTERS = {
    "path": _plot_path,
    "distance": _plot_distance,
    "velocity": _plot_velocity,
    "torque": _plot_torque,
    "solver": _plot_solver,
    LATENCY_FIGURE: _plot_latency,
}


def plot_trace(arrays: Mapping[str, Any], summary: Mapping[str, Any],
               outdir, prefix: str = "") -> list[Path]:
    """Write the PNGs of one run into ``outdir``; return their paths.

    Figures whose input keys are missing from ``arrays`` are skipped, as
    is the latency budget (:data:`LATENCY_FIGURE`) of a run in which no
    time passed during a step (the core simulator, lockstep).
    ``summary`` supplies ``band``, ``d_des``, ``scenario`` and
    ``constraint_mode`` for limits and titles, and optionally
    ``torque_limits`` ``[u_min, u_max]``.
    """
    check_dpi_env()
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, plotter in _PLOTTERS.items():
        p = plotter(arrays, summary, outdir / f"{prefix}{name}.png")
        if p is not None:
            written.append(p)
    return written


# --------------------------------------------------------------------------
# several runs
# --------------------------------------------------------------------------

Run = tuple[str, Mapping[str, Any], Mapping[str, Any]]


def plot_comparison(runs: Sequence[Run], outdir, name: str,
                    title: str | None = None) -> Path | None:
    """Overlay D(t) of several runs ``[(label, arrays, summary), ...]``.

    Written to ``outdir/<name>.png``.  When all runs share one band it is
    drawn once and shaded; otherwise each run's band is drawn in its colour.
    Runs without a distance series are left out; with none, nothing is
    written and ``None`` returned.
    """
    check_dpi_env()
    usable = [(lab, _distance_series(a), s) for lab, a, s in runs]
    usable = [(lab, ser, s) for lab, ser, s in usable if ser is not None]
    if not usable:
        return None
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    bands = {_band(s) for _, _, s in usable}
    des = {_d_des(s) for _, _, s in usable}
    common = len(bands) == 1
    fig, (ax,) = _new_figure(9.5, 5.0)
    if common:
        _band_lines(ax, next(iter(bands)), next(iter(des)) if len(des) == 1
                    else None)
    colors = matplotlib.colormaps["tab10"].colors
    t_lo, t_hi = math.inf, -math.inf
    all_d = []
    any_out = False
    for i, (lab, (t, d), s) in enumerate(usable):
        c = colors[i % len(colors)]
        band = _band(s)
        text = (f"{lab}: D in [{np.nanmin(d):.3f}, {np.nanmax(d):.3f}] m"
                if np.isfinite(d).any() else f"{lab}: no finite D")
        if band is not None:
            out = int(((d < band[0]) | (d > band[1])).sum())
            text += f", {out} samples outside"
            if out:
                mask = (d < band[0]) | (d > band[1])
                ax.plot(t[mask], d[mask], ls="", marker=".", ms=3,
                        color=VIOLATION_COLOR, zorder=4)
                any_out = True
        ax.plot(t, d, color=c, lw=1.4, label=text, zorder=3)
        if not common and band is not None:
            for r, ls in ((band[1], "--"), (band[0], "-.")):
                ax.axhline(r, color=c, ls=ls, lw=1.0)
        t_lo, t_hi = min(t_lo, t[0]), max(t_hi, t[-1])
        all_d.append(d)
    if any_out:
        ax.plot([], [], ls="", marker=".", ms=8, color=VIOLATION_COLOR,
                label="samples outside their run's band")
    lim = _finite_limits(*all_d, *[b for b in bands if b is not None],
                         *[x for x in des if x is not None], pad=0.2)
    if lim is not None:
        ax.set_ylim(*lim)
    _set_xlim(ax, t_lo, t_hi)
    ax.set_xlabel("time t [s]")
    ax.set_ylabel("leader-follower distance D [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), fontsize=8,
              ncol=2)
    if title is None:
        title = "Distance D(t) compared"
        if common:
            title += f", {_fmt_band(next(iter(bands)))}"
    ax.set_title(title)
    return _save(fig, outdir / f"{name}.png")
