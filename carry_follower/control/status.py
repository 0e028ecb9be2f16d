"""The controller's per-step status record (ROS-free).

``follower_controller`` publishes one record per control step as a
``std_msgs/Float64MultiArray`` whose single layout dimension is labelled
with the comma-separated field names below, so a bag is self-describing.
Every value is finite (NaN is never published; a failed QP reports
``qp_success = 0`` and zero slack).
"""

from __future__ import annotations

import functools
import math
from types import MappingProxyType

import numpy as np

STATUS_FIELDS = (
    "stamp_s", "distance", "d_min", "d_des", "d_max",
    "v_ref", "omega_ref", "v_min", "v_max", "omega_min", "omega_max",
    "v", "omega", "torque_right", "torque_left", "slack_max",
    "qp_success", "qp_status_val", "iterations", "solve_time_s",
    "step_time_s", "source", "level",
    # predictive band: predicted D over the horizon, disturbance estimate
    "d_pred_min", "d_pred_max", "dist_v", "dist_omega",
    # inputs: band tightening from configured noise/delay, discarded states
    "band_margin", "discarded_states",
    # readiness (0 waiting for leader, 1 waiting for follower, 2 engaged)
    # and the realtime latency budget
    "readiness", "state_age_leader_s", "state_age_follower_s",
    "cycle_latency_s", "late_cycles", "skipped_cycles",
    # lifecycle_msgs/State primary id: 1 unconfigured, 2 inactive,
    # 3 active, 4 finalized
    "lifecycle_state",
    # the leader's command as intent: steps that used it, commands too
    # old, steps taken when a changed command was heard
    "intent_used", "intent_stale", "intent_steps",
)
STATUS_LABEL = ",".join(STATUS_FIELDS)

#: Where the published torque came from.
SOURCES = ("qp", "previous_plan", "brake", "stale_brake", "stale_zero",
           # deactivation: braking to standstill, then zero torque
           "lifecycle_brake", "lifecycle_zero")
SOURCE_CODE = {s: float(i) for i, s in enumerate(SOURCES)}

#: Readiness of the controller (field ``readiness``), and its words in
#: ``/diagnostics``: a leader state fresher than ``stale_timeout`` comes
#: first, then the follower's; with both the controller is engaged.
WAITING_FOR_LEADER, WAITING_FOR_FOLLOWER, ENGAGED = 0, 1, 2
READINESS = ("waiting for leader", "waiting for follower", "engaged")


def readiness_of(leader_fresh: bool, follower_fresh: bool) -> int:
    if not leader_fresh:
        return WAITING_FOR_LEADER
    return ENGAGED if follower_fresh else WAITING_FOR_FOLLOWER


#: diagnostic_msgs/DiagnosticStatus levels.
OK, WARN, ERROR = 0, 1, 2


def encode(values: dict) -> list[float]:
    """A record from ``{field: value}``; missing fields are 0, NaN -> 0."""
    out = []
    for f in STATUS_FIELDS:
        v = float(values.get(f, 0.0))
        out.append(v if math.isfinite(v) else 0.0)
    return out


@functools.lru_cache(maxsize=16)
def label_fields(label: str) -> tuple[str, ...]:
    """The field names of records published under ``label`` (a publisher
    keeps one label: the readers of every record split it once)."""
    return tuple(label.split(",")) if label else ()


@functools.lru_cache(maxsize=16)
def label_index(label: str):
    """``{field: position}`` of ``label``, read-only (cached as
    :func:`label_fields`)."""
    return MappingProxyType({n: i for i, n in enumerate(label_fields(label))})


def decode_many(label: str, rows) -> dict[str, np.ndarray]:
    """Column arrays from records published under ``label``."""
    names = label_fields(label)
    if not names:
        return {}
    a = np.asarray(rows, dtype=float).reshape(-1, len(names))
    return {n: a[:, i] for i, n in enumerate(names)}
