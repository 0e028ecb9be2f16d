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
