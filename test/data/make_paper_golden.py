#!/usr/bin/env python3
"""Write ``paper_golden.npz``: the traces of the paper-faithful controller.

Run once, on the code that reproduced the paper (before the improved modes
were added), so that ``test_paper_golden.py`` can hold every later change to
``constraint_mode: paper`` and ``none`` against it::

    python test/data/make_paper_golden.py

The file holds, for each paper scenario, band and mode, the sub-step D trace
and the applied torques.
"""

from pathlib import Path

import numpy as np

from carry_follower.params import load_config
from carry_follower.simulation.scenarios import load_scenario
from carry_follower.simulation.sim import simulate

SCENARIOS = ("straight", "circle", "straight_90")
BANDS = ((0.40, 0.60), (0.45, 0.55))
MODES = ("paper", "none")
#: The paper-faithful settings (the keys the improved modes change).
PAPER_KEYS = {"controller.constraint_mode": "paper",
              "controller.reference_mode": "paper"}


def key(scenario, band, mode, what):
    return f"{scenario}/{band[0]:.2f}-{band[1]:.2f}/{mode}/{what}"


def golden_runs():
    for s in SCENARIOS:
        for b in BANDS:
            for m in MODES:
                yield s, b, m


def run(scenario, band, mode, base_overrides=None):
    over = dict(base_overrides or {})
    over.update({"controller.d_min": band[0], "controller.d_max": band[1],
                 "controller.constraint_mode": mode})
    trace = simulate(load_config(overrides=over), load_scenario(scenario))
    return np.asarray(trace.d_sub), np.asarray(trace.torque)


def main():
    out = {}
    for s, b, m in golden_runs():
        d, u = run(s, b, m, PAPER_KEYS)
        out[key(s, b, m, "d_sub")] = d
        out[key(s, b, m, "torque")] = u
    path = Path(__file__).with_name("paper_golden.npz")
    np.savez_compressed(path, **out)
    print(f"wrote {path} ({len(out)} arrays)")


if __name__ == "__main__":
    main()
