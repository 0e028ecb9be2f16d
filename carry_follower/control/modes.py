"""The constraint modes by name: the registry over ``band.py``'s interface.

``band.py`` holds the interface (:class:`~carry_follower.control.band.StepInputs`,
:class:`~carry_follower.control.band.ConstraintRows`) and the paper's own modes;
each further mode is a module that imports that interface only.  This
module imports them all, so nothing imports back into it.
"""

from __future__ import annotations

from .band import NoneMode, PaperMode
from .predictive import PredictiveMode

#: Constraint modes by ``controller.constraint_mode``.
MODES = {"paper": PaperMode, "none": NoneMode, "predictive": PredictiveMode}


def make_mode(name: str, ctrl, robot, predictor):
    """The constraint mode ``name`` for these parameters."""
    if name not in MODES:
        raise ValueError(f"constraint mode {name!r} unknown; known: "
                         f"{sorted(MODES)}")
    return MODES[name](ctrl, robot, predictor)
