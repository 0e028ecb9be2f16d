"""The simulated leader: a unicycle that executes Twist commands under
velocity and acceleration limits (shared by the core simulator and the
``leader_sim`` node, so both move the leader identically)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..params import LeaderParams


def toward(current: float, target: float, max_step: float) -> float:
    """``current`` moved toward ``target`` by at most ``max_step``."""
    if target > current + max_step:
        return current + max_step
    if target < current - max_step:
        return current - max_step
    return target


def arc_step(pose: np.ndarray, v: float, w: float, dt: float) -> np.ndarray:
    """Exact unicycle motion for constant ``(v, w)`` over ``dt``."""
    x, y, th = pose
    if abs(w) < 1e-9:
        return np.array([x + v * dt * math.cos(th + 0.5 * w * dt),
                         y + v * dt * math.sin(th + 0.5 * w * dt),
                         th + w * dt])
    th1 = th + w * dt
    return np.array([x + v / w * (math.sin(th1) - math.sin(th)),
                     y - v / w * (math.cos(th1) - math.cos(th)), th1])


@dataclass
class LeaderModel:
    """Pose ``[x, y, theta]`` and executed twist ``[v, omega]``."""

    params: LeaderParams
    pose: np.ndarray
    twist: np.ndarray

    @classmethod
    def at(cls, params: LeaderParams, pose) -> "LeaderModel":
        return cls(params, np.asarray(pose, float).copy(), np.zeros(2))

    def limit(self, cmd_v: float, cmd_w: float) -> tuple[float, float]:
        p = self.params
        return (max(-p.v_max, min(p.v_max, cmd_v)),
                max(-p.omega_max, min(p.omega_max, cmd_w)))

    def advance(self, cmd, duration: float, substeps: int,
                on_substep=None) -> None:
        """Execute ``cmd = (v, omega)`` for ``duration`` in ``substeps``."""
        v_t, w_t = self.limit(float(cmd[0]), float(cmd[1]))
        h = duration / substeps
        p = self.params
        for i in range(substeps):
            v = toward(self.twist[0], v_t, p.accel_max * h)
            w = toward(self.twist[1], w_t, p.alpha_max * h)
            self.pose = arc_step(self.pose, v, w, h)
            self.twist = np.array([v, w])
            if on_substep is not None:
                on_substep(i, (i + 1) * h, self.pose)
