"""The controller's step made free, for ``bench_realtime.py``'s
``100hz-null-step`` configuration: the floor of the node path.

On this directory's path (``PYTHONPATH``) with
``CARRY_FOLLOWER_BENCH_NULL_STEP=1``, the ``follower_controller`` process
runs its first step as usual and from then on returns that step's result
with zero torque, at no cost: the states' delivery, the input conditioner,
the torque's publish and the status record are as in any run, the QP and
everything around it are gone.  The follower stands still (zero torque),
so the run needs ``--no-guard`` (the guard would stop the leader once D
leaves the band) and its band figures mean nothing; its latency figures
are what the nodes cost without the step.  Every other process, and every
process without the variable, is left as it is.
"""

import os


def _is_controller() -> bool:
    try:
        with open("/proc/self/cmdline", "rb") as fh:
            return b"follower_controller" in fh.read()
    except OSError:
        return False


if os.environ.get("CARRY_FOLLOWER_BENCH_NULL_STEP") == "1" and \
        _is_controller():
    import dataclasses
    import time

    import numpy as np

    from carry_follower.control import controller as _controller

    _real_step = _controller.FollowerController.step
    _held = []

    def _null_step(self, *args, **kwargs):
        if not _held:
            res = _real_step(self, *args, **kwargs)
            _held.append(dataclasses.replace(res, torque=np.zeros(2)))
            return _held[0]
        t0 = time.perf_counter()
        return dataclasses.replace(_held[0],
                                   step_time_s=time.perf_counter() - t0)

    _controller.FollowerController.step = _null_step
