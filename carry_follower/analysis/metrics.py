"""Run metrics: pure functions on arrays (no I/O, no ROS).

The same :func:`summarize` makes the core simulator's ``--summary-json``
and ``analyze_bag``'s summary, so the two can be compared key by key.
"""

from __future__ import annotations

import math

import numpy as np

#: RMS of D - D^d is taken after this settling time [s].
RMS_AFTER_S = 2.0


def band_violations(d: np.ndarray, d_min: float, d_max: float) -> np.ndarray:
    """Mask of samples outside ``[d_min, d_max]``."""
    d = np.asarray(d, float)
    return (d < d_min) | (d > d_max)


def summarize(t_sub, d_sub, d_min: float, d_max: float, d_des: float,
              steps: int, solver_failures: int, step_times_s,
              slack_max=None, fallbacks: int = 0) -> dict:
    """The run summary.

    ``t_sub``/``d_sub`` are D sampled at every simulator sub-step (and the
    initial instant); ``step_times_s`` the controller step durations.
    """
    t = np.asarray(t_sub, float)
    d = np.asarray(d_sub, float)
    if t.shape != d.shape or t.size == 0:
        raise ValueError("t_sub and d_sub must be non-empty and alike")
    out = band_violations(d, d_min, d_max)
    h = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    late = t >= RMS_AFTER_S - 1e-9
    err = d[late] - d_des
    st = np.asarray(step_times_s, float) * 1e6
    slack = (np.asarray(slack_max, float) if slack_max is not None
             else np.zeros(0))
    slack = slack[np.isfinite(slack)]
    return {
        "d_min": float(d.min()),
        "d_max": float(d.max()),
        "band": [float(d_min), float(d_max)],
        "d_des": float(d_des),
        "violations": int(out.sum()),
        "time_outside_band_s": float(out.sum() * h),
        "d_rms_error": float(math.sqrt(np.mean(err ** 2))) if err.size
        else math.nan,
        "steps": int(steps),
        "solver_failures": int(solver_failures),
        "fallbacks": int(fallbacks),
        "slack_max": float(slack.max()) if slack.size else 0.0,
        "step_time_median_us": float(np.median(st)) if st.size else math.nan,
        "step_time_p99_us": float(np.percentile(st, 99)) if st.size
        else math.nan,
    }


#: Keys that depend on the machine's speed, not on the run's numbers.
TIMING_KEYS = ("step_time_median_us", "step_time_p99_us")


#: The realtime latency budget (see :func:`latency_summary`); all 0 in
#: lockstep, where nothing takes simulated time.
LATENCY_KEYS = ("odom_to_torque_p50_ms", "odom_to_torque_p99_ms",
                "odom_to_trigger_p50_ms", "odom_to_trigger_p99_ms",
                "state_age_leader_p99_ms", "state_age_follower_p99_ms",
                "cycle_latency_p50_ms", "cycle_latency_p99_ms",
                "cycle_latency_max_ms", "late_cycles", "skipped_cycles")


def latency_series(readiness, state_age_leader_s, state_age_follower_s,
                   cycle_latency_s) -> dict[str, np.ndarray] | None:
    """The latency budget step by step, over the steps that had both
    robots' states (readiness 2; None without one): ``engaged``, the mask
    of those steps, and their ``age_leader``, ``age_follower``,
    ``odom_to_torque``, ``odom_to_trigger`` and ``cycle`` [ms] (see
    :func:`latency_summary`)."""
    engaged = np.asarray(readiness, float) == 2
    if not engaged.any():
        return None
    age_l = np.asarray(state_age_leader_s, float)[engaged] * 1e3
    age_f = np.asarray(state_age_follower_s, float)[engaged] * 1e3
    o2t = np.maximum(age_l, age_f)
    cyc = np.asarray(cycle_latency_s, float)[engaged] * 1e3
    return {"engaged": engaged, "age_leader": age_l, "age_follower": age_f,
            "odom_to_torque": o2t, "odom_to_trigger": o2t - cyc,
            "cycle": cyc}


def latency_summary(readiness, state_age_leader_s, state_age_follower_s,
                    cycle_latency_s, late_cycles, skipped_cycles) -> dict:
    """The latency budget from the controller's status records, over the
    steps from its first engagement on.

    ``state_age_*`` is the age of the newest state of each robot a step
    used, at the instant its torque was published; odometry->torque
    latency is the older of the two.  ``cycle_latency`` runs from the
    instant the step was due (the states' arrival, or the deadline
    timer's firing) to the torque publish; the rest of each step's
    odometry->torque latency, odometry->trigger, is the time from the
    older state's stamp to that instant: the simulator's or driver's
    publish, the transport and the wait for the controller's process, so
    a miss of the odometry->torque budget is told to lie before the step
    or in it.  ``late_cycles`` and
    ``skipped_cycles`` are the watchdog's running counters: the summary
    gives their increase over those steps (including the first).
    """
    ser = latency_series(readiness, state_age_leader_s,
                         state_age_follower_s, cycle_latency_s)
    if ser is None:
        return {}
    first = int(np.argmax(ser["engaged"]))
    age_l, age_f = ser["age_leader"], ser["age_follower"]
    o2t, trig, cyc = (ser["odom_to_torque"], ser["odom_to_trigger"],
                      ser["cycle"])

    def grown(counter):
        c = np.asarray(counter, float)
        before = c[first - 1] if first > 0 else 0.0
        return int(c[-1] - before)
    return {
        "odom_to_torque_p50_ms": float(np.percentile(o2t, 50)),
        "odom_to_torque_p99_ms": float(np.percentile(o2t, 99)),
        "odom_to_trigger_p50_ms": float(np.percentile(trig, 50)),
        "odom_to_trigger_p99_ms": float(np.percentile(trig, 99)),
        "state_age_leader_p99_ms": float(np.percentile(age_l, 99)),
        "state_age_follower_p99_ms": float(np.percentile(age_f, 99)),
        "cycle_latency_p50_ms": float(np.percentile(cyc, 50)),
        "cycle_latency_p99_ms": float(np.percentile(cyc, 99)),
        "cycle_latency_max_ms": float(cyc.max()),
        "late_cycles": grown(late_cycles),
        "skipped_cycles": grown(skipped_cycles),
    }


#: The keys a run in the MuJoCo world adds to its summary.
WORLD_KEYS = ("load_dropped", "load_force_max", "wheel_slip_max",
              "leader_wheel_slip_max", "load_end_samples")


def world_summary(stats: dict, t_sub, d_sub, load_force, d_min: float,
                  d_max: float) -> dict:
    """A MuJoCo world run's own figures: the load's drops, its largest force
    at the slide's end, the largest wheel slip of the follower (and of the
    leader); and the samples out of band
    counted again with the load against its end of travel as out too (the
    slide's travel is the band).  ``load_force`` is the end force at the
    same samples as ``d_sub`` (empty for a world with no load)."""
    out = {"load_dropped": int(stats.get("load_dropped", 0)),
           "load_force_max": float(stats.get("load_force_max", 0.0)),
           "wheel_slip_max": float(stats.get("wheel_slip_max", 0.0)),
           "leader_wheel_slip_max": float(stats.get("leader_wheel_slip_max",
                                                    0.0))}
    f = np.asarray(load_force, float)
    d = np.asarray(d_sub, float)
    if f.size and f.size == d.size:
        at_end = f > 0.0
        mask = band_violations(d, d_min, d_max) | at_end
        t = np.asarray(t_sub, float)
        h = float(np.median(np.diff(t))) if t.size > 1 else 0.0
        out["load_end_samples"] = int(at_end.sum())
        out["violations"] = int(mask.sum())
        out["time_outside_band_s"] = float(mask.sum() * h)
    return out
