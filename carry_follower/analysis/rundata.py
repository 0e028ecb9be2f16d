"""Run data from message streams: the same arrays and summary as the core
simulator's, from what the nodes published (ROS-free: callers decode).

A live run (``run_scenario``) and a bag (``analyze_bag``) feed the same
:class:`RunData`, so a bag's analysis equals the run's own summary.

D is computed at every pair of leader/follower odometry samples with the
same stamp (lockstep, and any run on a shared clock); samples of
independent clocks are paired with the nearest one within half a sub-step.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from .metrics import latency_summary, summarize, world_summary
from ..control.status import SOURCES, decode_many

#: Status fields of the latency budget, in latency_summary's order.
LATENCY_FIELDS = ("readiness", "state_age_leader_s", "state_age_follower_s",
                  "cycle_latency_s", "late_cycles", "skipped_cycles")
#: Status counters of the leader's command as intent (running totals):
#: steps that used a command, steps that found none fresh, and (free
#: running) steps taken when a changed command was heard.
INTENT_FIELDS = ("intent_used", "intent_stale")
INTENT_STEPS = "intent_steps"


class RunData:

    def __init__(self):
        self.leader: dict[int, tuple] = {}    # stamp_ns -> (pose, twist)
        self.follower: dict[int, tuple] = {}
        self.status_label: str | None = None
        self.status_rows: list[list[float]] = []
        # the MuJoCo world's load: stamp_ns -> (travel, end force), the
        # drops' stamps, and the world's newest totals (its /diagnostics)
        self.slide: dict[int, tuple[float, float]] = {}
        self.drops: list[int] = []
        self.world_stats: dict[str, float] = {}

    # -- feeding ------------------------------------------------------------
    def add_odom(self, which: str, stamp_ns: int, pose, twist) -> None:
        store = self.leader if which == "leader" else self.follower
        store[int(stamp_ns)] = (tuple(map(float, pose)),
                                tuple(map(float, twist)))

    def add_status(self, label: str, data) -> None:
        if self.status_label is None:
            self.status_label = label
        elif label != self.status_label:
            raise ValueError("status records with different layouts")
        self.status_rows.append([float(x) for x in data])

    def add_slide(self, stamp_ns: int, travel: float, force: float) -> None:
        self.slide[int(stamp_ns)] = (float(travel), float(force))

    def add_drop(self, stamp_ns: int) -> None:
        self.drops.append(int(stamp_ns))

    def add_world_diagnostics(self, values: dict) -> None:
        """The ``carry_world: load`` status's key/values (strings)."""
        for k in ("load_force_max", "wheel_slip_max",
                  "leader_wheel_slip_max"):
            if k in values:
                try:
                    self.world_stats[k] = float(values[k])
                except ValueError:
                    pass

    def world_summary(self, a: dict, d_min: float, d_max: float) -> dict:
        """The world's keys (:func:`~.metrics.world_summary`), from the
        load's slide at the odometry pairs' stamps; empty without them."""
        if not self.slide:
            return {}
        pairs = self.pairs()
        force = [self.slide.get(f, (math.nan, 0.0))[1] for _, f in pairs]
        seen = max((f for _, f in self.slide.values()), default=0.0)
        stats = {"load_dropped": len(self.drops),
                 "load_force_max": max(seen, self.world_stats.get(
                     "load_force_max", 0.0)),
                 "wheel_slip_max": self.world_stats.get("wheel_slip_max",
                                                        0.0),
                 "leader_wheel_slip_max": self.world_stats.get(
                     "leader_wheel_slip_max", 0.0)}
        return world_summary(stats, a["t_sub"], a["d_sub"], force, d_min,
                             d_max)

    # -- results ------------------------------------------------------------
    def pairs(self) -> list[tuple[int, int]]:
        """(leader stamp, follower stamp) pairs at which D is measured."""
        if not self.leader or not self.follower:
            return []
        ls = sorted(self.leader)
        fs = sorted(self.follower)
        exact = [(t, t) for t in fs if t in self.leader]
        if len(exact) >= 0.9 * len(fs):
            return exact
        period = float(np.median(np.diff(fs))) if len(fs) > 1 else 0.0
        tol = 0.5 * period
        out = []
        for t in fs:
            i = bisect.bisect_left(ls, t)
            best = min((ls[j] for j in (i - 1, i) if 0 <= j < len(ls)),
                       key=lambda c: abs(c - t))
            if abs(best - t) <= tol:
                out.append((best, t))
        return out

    def arrays(self) -> dict[str, np.ndarray]:
        pairs = self.pairs()
        if not pairs:
            raise ValueError("no leader/follower odometry pairs to analyse")
        t0 = pairs[0][1]
        t_sub = np.array([(f - t0) * 1e-9 for _, f in pairs])
        lxy = np.array([self.leader[lt][0][:2] for lt, _ in pairs])
        fxy = np.array([self.follower[ft][0][:2] for _, ft in pairs])
        out = {"t_sub": t_sub, "leader_xy_sub": lxy, "follower_xy_sub": fxy,
               "d_sub": np.hypot(*(lxy - fxy).T)}
        if self.status_rows:
            cols = decode_many(self.status_label, self.status_rows)
            end_s = pairs[-1][1] * 1e-9
            # A step at the last recorded instant had no period to act in.
            keep = cols["stamp_s"] < end_s - 1e-9
            cols = {k: v[keep] for k, v in cols.items()}
            stamps = np.round(cols["stamp_s"] * 1e9).astype(np.int64)
            out["t"] = (stamps - t0) * 1e-9
            for k in ("distance", "v_ref", "omega_ref", "v_min", "v_max",
                      "omega_min", "omega_max", "slack_max", "iterations",
                      "solve_time_s", "step_time_s"):
                out[k] = cols[k]
            out["torque"] = np.column_stack([cols["torque_right"],
                                             cols["torque_left"]])
            out["follower_twist"] = np.column_stack([cols["v"],
                                                     cols["omega"]])
            out["success"] = cols["qp_success"] > 0.5
            for k in ("d_pred_min", "d_pred_max"):
                if k in cols:  # bags from before these fields lack them
                    out[k] = np.where(out["success"], cols[k], np.nan)
            out["source"] = np.array([SOURCES[int(s)] for s in
                                      cols["source"]])
            out["level"] = cols["level"]
            for k in LATENCY_FIELDS + INTENT_FIELDS + (INTENT_STEPS,):
                if k in cols:
                    out[k] = cols[k]
            out["band_d_min"] = cols["d_min"]
            out["band_d_max"] = cols["d_max"]
            out["band_d_des"] = cols["d_des"]
            out["leader_pose"] = np.array([self._near(self.leader, s)[0]
                                           for s in stamps])
            out["follower_pose"] = np.array([self._near(self.follower, s)[0]
                                             for s in stamps])
            out["leader_twist"] = np.array([self._near(self.leader, s)[1]
                                            for s in stamps])
        return out

    @staticmethod
    def _near(store: dict, stamp: int):
        if stamp in store:
            return store[stamp]
        keys = sorted(store)
        i = bisect.bisect_left(keys, stamp)
        best = min((keys[j] for j in (i - 1, i) if 0 <= j < len(keys)),
                   key=lambda c: abs(c - stamp))
        return store[best]

    def summary(self, d_min=None, d_max=None, d_des=None) -> dict:
        """The run summary (band from the controller's status records unless
        given)."""
        a = self.arrays()
        if "t" in a and len(a["t"]):
            d_min = a["band_d_min"][0] if d_min is None else d_min
            d_max = a["band_d_max"][0] if d_max is None else d_max
            d_des = a["band_d_des"][0] if d_des is None else d_des
        if d_min is None or d_max is None or d_des is None:
            raise ValueError("no controller status: give the band")
        n = len(a.get("t", []))
        success = a.get("success", np.zeros(0, bool))
        source = a.get("source", np.zeros(0, str))
        ran_qp = np.isin(source, ("qp", "previous_plan", "brake"))
        out = summarize(
            a["t_sub"], a["d_sub"], float(d_min), float(d_max),
            float(d_des), steps=n,
            solver_failures=int(np.sum(ran_qp & ~success)),
            step_times_s=a.get("step_time_s", np.zeros(0))[ran_qp]
            if n else [],
            slack_max=a.get("slack_max"),
            fallbacks=int(np.sum(source != "qp")))
        if n and all(k in a for k in LATENCY_FIELDS):
            out.update(latency_summary(*(a[k] for k in LATENCY_FIELDS)))
        if n and all(k in a for k in INTENT_FIELDS):
            used, stale = (int(np.max(a[k])) for k in INTENT_FIELDS)
            if used or stale:
                # the leader's command as intent was on (the core
                # simulator's key for the steps that found none fresh)
                out["intent_used"] = used
                out["intent_fallbacks"] = stale
                if INTENT_STEPS in a and len(a[INTENT_STEPS]):
                    out["intent_steps"] = int(np.max(a[INTENT_STEPS]))
        out.update(self.world_summary(a, float(d_min), float(d_max)))
        return out


def margin(d: float, d_min: float, d_max: float) -> float:
    """Distance to the nearer band edge (negative outside the band)."""
    if not math.isfinite(d):
        return math.nan
    return min(d - d_min, d_max - d)


#: The MuJoCo world's topics a run's data takes (``carry_world``).
WORLD_TOPICS = {
    "/load/pose": "geometry_msgs/msg/PoseStamped",
    "/load/slide": "sensor_msgs/msg/JointState",
    "/load/dropped": "std_msgs/msg/Header",
    "/leader/joint_states": "sensor_msgs/msg/JointState",
}
#: ``/diagnostics`` status of the world's load (``carry_world: load``).
WORLD_STATUS_SUFFIX = ": load"


def _ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def add_world_message(data: RunData, topic: str, msg) -> None:
    """Feed ``data`` one message of the world's topics (or a
    ``/diagnostics`` array), as a bag or a live subscription gives it."""
    topic = "/" + topic.lstrip("/")
    if topic == "/load/slide":
        if len(msg.position) and len(msg.effort):
            data.add_slide(_ns(msg.header.stamp), msg.position[0],
                           msg.effort[0])
    elif topic == "/load/dropped":
        data.add_drop(_ns(msg.stamp))
    elif topic == "/diagnostics":
        for status in msg.status:
            if status.name.endswith(WORLD_STATUS_SUFFIX):
                data.add_world_diagnostics({kv.key: kv.value
                                            for kv in status.values})
