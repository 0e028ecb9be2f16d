#!/usr/bin/env python3
"""The test suite's two passes, as ``make test`` runs them.

* the **parallel pass**: every test but the ``wallclock`` ones, on
  pytest-xdist workers (``--workers``, default ``auto``), a module's tests
  on one worker (``--dist loadfile``: its module-scoped fixtures run once);
* the **wall-clock pass**: the ``wallclock`` tests (node processes on wall
  time whose timing decides the outcome), one at a time.

Where the machine lets a process take a real-time policy (``chrt -r 10
true`` succeeds), the two passes run side by side: the wall-clock pass on
SCHED_RR priority 10, which takes a core from any time-shared task, and
the parallel pass time-shared at the caller's own nice on the CPU it
leaves, with their ROS domains split (1-80 and 81-100,
``test/domains.py``).  (Not at nice 19: a node process takes its
caller's nice into its session's autogroup, so every node of the
parallel pass would run at nice 19 and starve beside any other work on
the machine.)
``--one-after-the-other`` runs them in turn instead (and is what happens
without the policy); ``--fast`` runs the parallel pass alone.  Both passes
share one colcon-built test workspace, in a directory removed at the end.
Extra arguments go to both pytest runs (``-x``, ``-k expr``...).

Exit status: 0 when every pass that ran passed.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PARALLEL_DOMAINS, WALLCLOCK_DOMAINS = "1-80", "81-100"


def can_use_round_robin() -> bool:
    try:
        return subprocess.run(["chrt", "-r", "10", "true"],
                              capture_output=True).returncode == 0
    except OSError:
        return False


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", default=os.environ.get("TEST_WORKERS",
                                                        "auto"),
                    help="pytest-xdist workers of the parallel pass "
                         "(auto: one per core; 0: in one process)")
    ap.add_argument("--fast", action="store_true",
                    help="the parallel pass only (no node processes on "
                         "wall time)")
    ap.add_argument("--one-after-the-other", action="store_true",
                    help="the wall-clock pass after the parallel one, not "
                         "beside it on SCHED_RR")
    ap.add_argument("--log-dir", default=str(ROOT / "out"),
                    help="where the side-by-side wall-clock pass writes "
                         "its log (test_wallclock.log)")
    args, extra = ap.parse_known_args(argv)
    py = sys.executable
    parallel = [py, "-m", "pytest", "-n", str(args.workers), "--dist",
                "loadfile", "--no-loadscope-reorder", "-m", "not wallclock",
                *extra]
    wallclock = [py, "-m", "pytest", "-n", "0", "-m", "wallclock", *extra]
    env = dict(os.environ)
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    ws = tempfile.mkdtemp(prefix="carry_follower_test_ws_")
    env["CARRY_FOLLOWER_TEST_WS_ROOT"] = ws
    t0 = time.monotonic()
    try:
        if args.fast:
            rcs = [subprocess.call(parallel, cwd=ROOT, env=env)]
        elif not args.one_after_the_other and can_use_round_robin():
            log = Path(args.log_dir) / "test_wallclock.log"
            log.parent.mkdir(parents=True, exist_ok=True)
            print("run_suite: the wall-clock pass on SCHED_RR beside the "
                  "parallel pass", flush=True)
            with open(log, "w") as fh:
                wc = subprocess.Popen(
                    ["chrt", "-r", "10", *wallclock], cwd=ROOT,
                    stdout=fh, stderr=subprocess.STDOUT,
                    env=dict(env, CARRY_FOLLOWER_TEST_DOMAINS=
                             WALLCLOCK_DOMAINS))
                prc = subprocess.call(
                    parallel, cwd=ROOT,
                    env=dict(env, CARRY_FOLLOWER_TEST_DOMAINS=
                             PARALLEL_DOMAINS))
                wrc = wc.wait()
            print(f"run_suite: the wall-clock pass ({log}):", flush=True)
            sys.stdout.write(log.read_text())
            rcs = [prc, wrc]
        else:
            rcs = [subprocess.call(parallel, cwd=ROOT, env=env),
                   subprocess.call(wallclock, cwd=ROOT, env=env)]
    finally:
        shutil.rmtree(ws, ignore_errors=True)
    # (pytest's 5: no test selected, as a -k expression may leave a pass)
    failed = any(rc != 0 and not (rc == 5 and extra) for rc in rcs)
    print(f"run_suite: {'FAILED' if failed else 'passed'}, "
          f"{time.monotonic() - t0:.1f} s wall", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
