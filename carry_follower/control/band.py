"""The one interface between the constraint modes and the QP.

A constraint mode turns the band ``[D_min, D_max]`` and the current states
into :class:`ConstraintRows`: soft bounds on the predicted velocities
``z(k+1) .. z(k+H_p)`` and, optionally, soft rows on the predicted follower
positions at the instants of a :class:`~carry_follower.control.prediction.
HorizonPredictor`.  The QP (``qp.py``) consumes nothing else, so a new mode
is one new module with a class that has ``name``, ``position_rows`` (the
number of position rows, fixed per mode) and :meth:`rows`, registered in
``modes.py`` (the registry imports the modes; the modes import only this
interface, so there is no import cycle).

* ``paper``: eqs. 14-21 (``constraints.py``), bounds on ``z`` only;
* ``none``: the motor limits alone (the unconstrained baseline);
* ``predictive``: the band on the predicted positions over the horizon
  (``predictive.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .constraints import Bounds, compute_bounds


@dataclass(frozen=True)
class StepInputs:
    """What a mode may use at one sample (poses ``[x, y, theta]``, twists
    ``[v, omega]``, the band it must enforce, and the follower's nominal
    plan: the previous torques shifted one step)."""

    leader_pose: np.ndarray
    leader_twist: np.ndarray
    follower_pose: np.ndarray
    follower_twist: np.ndarray
    d_min: float
    d_max: float
    u_nominal: np.ndarray          # (2H,)
    disturbance: np.ndarray        # (2,) acceleration estimate, or zeros
    leader_accel: np.ndarray | None = None  # (2,) [dv/dt, domega/dt] seen
    #: the leader's commanded twist [v, omega] (intent) and its limits
    #: (v_max, omega_max, accel_max, alpha_max): predict toward it
    leader_command: np.ndarray | None = None
    leader_limits: tuple | None = None
    #: the band hedged along the prediction (``hedge.HedgedTarget``):
    #: a mode that predicts may narrow ``[d_min, d_max]`` per instant with
    #: its ``band_ahead``; None: the band as given
    hedge: Any = None


@dataclass(frozen=True)
class ConstraintRows:
    """Soft constraints over the horizon, as the QP takes them."""

    bounds: Bounds                          # on z(k+1..k+H), (H, 2) each
    pos_matrix: np.ndarray | None = None    # (N, 2H): rows G U
    pos_lower: np.ndarray | None = None     # (N,)
    pos_upper: np.ndarray | None = None     # (N,)
    info: Any = None                        # the mode's own diagnostics
    #: the rows without ``G`` (for the sparse QP): the linearization's
    #: segments; ``pos_lower``/``pos_upper`` then bound ``G (U - U_bar)``
    pos_ltv: Any = None


class PaperMode:
    """Eqs. 14-21: one-step bounds on (v, omega), the same for every step."""

    name = "paper"
    position_rows = 0

    def __init__(self, ctrl, robot, predictor=None):
        self.ctrl, self.robot = ctrl, robot

    def rows(self, s: StepInputs) -> ConstraintRows:
        c, r = self.ctrl, self.robot
        return ConstraintRows(bounds=compute_bounds(
            self.name, s.leader_pose, s.leader_twist, s.follower_pose,
            s.d_min, s.d_max, c.ts, c.horizon, r.v_max, r.omega_max))


class NoneMode(PaperMode):
    """The unconstrained baseline: motor limits only."""

    name = "none"

    def __init__(self, ctrl, robot, predictor=None):
        super().__init__(ctrl, robot, predictor)
        # the same every step (as compute_bounds('none', ...) gives them)
        self._rows = ConstraintRows(bounds=compute_bounds(
            self.name, None, None, None, ctrl.d_min, ctrl.d_max, ctrl.ts,
            ctrl.horizon, robot.v_max, robot.omega_max))

    def rows(self, s: StepInputs) -> ConstraintRows:
        return self._rows
