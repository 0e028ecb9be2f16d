"""benchmarks/null_step: bench_realtime's controller with a free step (its
figures are the benchmark's; here, that the hook does what it says and
nothing where it is not asked for)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HOOK = ROOT / "benchmarks" / "null_step"

# Run under a command line that names follower_controller, as the node's
# process does; prints what two steps returned.
PROBE = r"""
import json, sys, time
import numpy as np
from carry_follower.control.controller import FollowerController
from carry_follower.params import load_config
ctrl = FollowerController.from_config(load_config())
state = ([0.5, 0.0, 0.0], [0.3, 0.0], [0.0, 0.02, 0.0], [0.0, 0.0])
first = ctrl.step(*state)
t0 = time.perf_counter()
second = ctrl.step([0.6, 0.1, 0.2], [0.3, 0.1], [0.05, 0.0, 0.0], [0.1, 0.0])
dt = time.perf_counter() - t0
print(json.dumps({"patched": FollowerController.step.__name__,
                  "torques": [first.torque.tolist(), second.torque.tolist()],
                  "distances": [first.distance, second.distance],
                  "second_step_s": dt}))
# follower_controller
"""


def probe(env_var: bool) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        p for p in (str(HOOK), env.get("PYTHONPATH")) if p)
    env.pop("CARRY_FOLLOWER_BENCH_NULL_STEP", None)
    if env_var:
        env["CARRY_FOLLOWER_BENCH_NULL_STEP"] = "1"
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_the_hook_holds_the_first_result_with_zero_torque():
    got = probe(env_var=True)
    assert got["patched"] == "_null_step"
    assert got["torques"] == [[0.0, 0.0], [0.0, 0.0]]
    # the second step is the first one's result, not a step on its states
    assert got["distances"][1] == got["distances"][0]


def test_without_the_variable_the_step_is_the_controller_s():
    got = probe(env_var=False)
    assert got["patched"] == "step"
    assert got["torques"][0] != [0.0, 0.0]
    assert got["distances"][1] != got["distances"][0]
