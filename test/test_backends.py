"""Dask distributed as the batch backend: the same results as local
processes, for the falsifier, sweep and evaluate."""

from __future__ import annotations

import pytest

from carry_follower.analysis import evaluate, falsify, sweep
from carry_follower.analysis.backends import DaskBackend, LocalBackend, make_backend
from carry_follower.analysis.metrics import TIMING_KEYS
from carry_follower.params import load_config, overlay

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def scheduler():
    """A Dask LocalCluster on loopback: two worker processes."""
    from distributed import LocalCluster
    cluster = LocalCluster(n_workers=2, threads_per_worker=1,
                           processes=True, host="127.0.0.1",
                           dashboard_address="127.0.0.1:0")
    try:
        yield cluster.scheduler_address
    finally:
        cluster.close()


def test_backend_choice():
    b = make_backend(None, 3)
    assert isinstance(b, LocalBackend) and b.workers == 3
    with pytest.raises(ValueError, match="workers"):
        LocalBackend(-1)


#: Dask against local runs on the 20 Hz follower: a fifth of the default's
#: steps through the same code.
HZ20 = overlay("20hz")
HZ20_FILE = "config/20hz.yaml"


def test_falsifier_on_dask_equals_local(scheduler):
    cfg = load_config(overrides={**HZ20, "controller.d_min": 0.45,
                                 "controller.d_max": 0.55})
    env = falsify.Envelope(segments=2)
    with LocalBackend(2) as local:
        a = falsify.falsify(cfg, env, 10, seed=5, popsize=5, backend=local)
    with DaskBackend(scheduler) as dask:
        assert "2 worker" in dask.describe()
        b = falsify.falsify(cfg, env, 10, seed=5, popsize=5, backend=dask)
    assert [e.result for e in a.evals] == [e.result for e in b.evals]
    assert a.best_so_far == b.best_so_far


def test_falsify_cli_on_a_scheduler(scheduler, tmp_path):
    out = tmp_path / "s.json"
    assert falsify.main(["--scheduler", scheduler, "--budget", "4",
                         "--segments", "2", "--popsize", "4", "--write",
                         "1", "--params-file", HZ20_FILE,
                         "--out", str(tmp_path), "--summary-json",
                         str(out), "--quiet", "--no-clairvoyant"]) == 0
    assert '"backend": "dask"' in out.read_text()
    assert falsify.main(["--scheduler", "tcp://127.0.0.1:1",
                         "--scheduler-timeout", "1", "--budget", "1",
                         "--out", str(tmp_path)]) == 2


def _short_csv(tmp_path):
    f = tmp_path / "short.csv"
    f.write_text("t,v,omega\n0,0.4,0\n1,0.3,0.5\n2,0,0\n")
    return f


def test_sweep_on_dask_equals_local(scheduler, tmp_path):
    base = load_config(overrides=HZ20)
    points = sweep.grid_points({"controller.horizon": [5, 10]})
    drives = sweep.expand_drives([], [str(_short_csv(tmp_path))], [])
    jobs = sweep.make_jobs(points, drives)
    local = sweep.run_sweep(base, jobs, 2)
    with DaskBackend(scheduler) as dask:
        remote = sweep.run_sweep(base, jobs, 1, backend=dask)
    assert sweep.numbers(remote) == sweep.numbers(local)
    assert sweep.main(["--grid", str(_grid(tmp_path)), "--csv",
                       str(_short_csv(tmp_path)), "--scheduler", scheduler,
                       "--params-file", HZ20_FILE,
                       "--out", str(out := tmp_path / "sw"), "--quiet"]) == 0
    assert (out / "sweep.csv").is_file()


def _grid(tmp_path):
    g = tmp_path / "grid.yaml"
    g.write_text("controller.horizon: [5]\n")
    return g


def test_evaluate_on_dask_equals_local(scheduler):
    # The spin: the shortest drive of the hard set on which paper mode
    # leaves the tight band (9.4 s; its clairvoyant bound costs 2.4 s of
    # CPU against the u-turn's 4.4 s, and it runs twice).
    jobs = [("paper", "spin", (0.45, 0.55))]
    drop = {"wall_s", "step_p99_us", *TIMING_KEYS}

    def strip(rows):
        return [{k: v for k, v in r.items() if k not in drop} for r in rows]
    local = evaluate.run_all(jobs, 2, progress=False)
    with DaskBackend(scheduler) as dask:
        remote = evaluate.run_all(jobs, dask, progress=False)
        evaluate.add_clairvoyant(remote, dask)
    with LocalBackend(2) as lb:
        evaluate.add_clairvoyant(local, lb)
    assert strip(remote) == strip(local)
    bad = [r for r in local if r["violations"]]
    assert bad, "paper mode leaves the tight band on the spin"
    for r in bad:
        own = falsify.band_margin(r["d_min"], r["d_max"], *r["band"])
        assert r["clairvoyant_margin_m"] >= own
    table = evaluate.violation_table(local)
    assert "spin" in table
    assert f"{bad[0]['clairvoyant_margin_m'] * 1e3:+.2f}" in table


def test_evaluate_and_sweep_refuse_an_unreachable_scheduler(tmp_path):
    assert evaluate.main(["--no-ablation", "--random", "0",
                          "--clairvoyant", "none"]) == 0
    with pytest.raises(SystemExit) as exc:
        evaluate.main(["--no-ablation", "--random", "0", "--scheduler",
                       "tcp://127.0.0.1:1", "--scheduler-timeout", "1"])
    assert exc.value.code == 2
    assert sweep.main(["--grid", str(_grid(tmp_path)), "--csv",
                       str(_short_csv(tmp_path)), "--scheduler",
                       "tcp://127.0.0.1:1", "--scheduler-timeout", "0.5",
                       "--out", str(tmp_path)]) == 2
    assert sweep.main(["--grid", str(_grid(tmp_path)), "--csv",
                       str(_short_csv(tmp_path)), "--scheduler",
                       "tcp://127.0.0.1:1", "--scheduler-timeout", "0",
                       "--out", str(tmp_path)]) == 2


def test_the_pool_forks_only_without_other_python_threads():
    """In a fresh process: fork alone, forkserver beside another Python
    thread, and the pool's results the same either way."""
    import subprocess
    import sys
    code = """
import threading
from carry_follower.analysis.backends import LocalBackend, pool_context
out = [pool_context().get_start_method()]
with LocalBackend(2) as lb:
    out.append(lb.map(abs, [-3, 2, -1]))
stop = threading.Event()
t = threading.Thread(target=stop.wait)
t.start()
try:
    out.append(pool_context().get_start_method())
    with LocalBackend(2) as lb:
        out.append(lb.map(abs, [-3, 2, -1]))
finally:
    stop.set()
print(out)
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == \
        "['fork', [3, 2, 1], 'forkserver', [3, 2, 1]]"



RUN_ON_LOCAL_BACKEND = """
with LocalBackend(2) as lb:
    pids = lb.map(job, [0, 1, 2, 3])
"""
RUN_ON_PROCESS_POOL = """
with process_pool(2, setup, (7,)) as pool:
    pids = [f.result() for f in [pool.submit(job, k) for k in range(4)]]
"""


@pytest.mark.parametrize("run", [RUN_ON_LOCAL_BACKEND, RUN_ON_PROCESS_POOL],
                         ids=["local_backend", "process_pool"])
def test_forked_workers_never_finalize_the_parents_garbage(tmp_path, run):
    """A cycle left unreachable in the parent is finalized in the parent
    before the pool forks, not by a worker's garbage collector (a worker
    crashed collecting what rclpy tests had left in a pytest process): in
    the batch tools' backend and in the pools of sweep, robustness and
    guard_eval (the process_pool case, with an initializer); and what it
    still holds is frozen in the workers."""
    import os
    import subprocess
    import sys
    log = tmp_path / "finalized"
    (tmp_path / "collecting_job.py").write_text(
        "import gc, os\n"
        "SET = []\n"
        "def setup(value):\n"
        "    SET.append(value)\n"
        "def job(_):\n"
        "    gc.collect()\n"
        "    assert SET in ([], [7])\n"
        "    return os.getpid(), gc.get_freeze_count()\n")
    code = f"""
import gc, os
from carry_follower.analysis.backends import (LocalBackend, pool_context,
                                              process_pool)
from collecting_job import job, setup

class Cycle:
    def __del__(self):
        with open({str(log)!r}, "a") as fh:
            fh.write(f"{{os.getpid()}}\\n")

gc.disable()  # the cycle stays garbage until someone collects it
a, b = Cycle(), Cycle()
a.other, b.other = b, a
del a, b
assert pool_context().get_start_method() == "fork"
{run}
print(os.getpid(), len({{p for p, _ in pids}} - {{os.getpid()}}),
      min(n for _, n in pids), gc.get_freeze_count())
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True,
                         text=True, timeout=120,
                         env={**os.environ, "PYTHONPATH": str(tmp_path)})
    assert res.returncode == 0, res.stderr
    parent, workers, frozen_in_workers, frozen_after = res.stdout.split()
    assert int(workers) >= 1  # the jobs ran in forked workers
    assert log.read_text().split() == [parent, parent]
    # What the parent held at the fork stays out of the workers' collector;
    # the parent's own collector has it back.
    assert int(frozen_in_workers) > 1000
    assert int(frozen_after) == 0


def test_every_process_pool_of_the_package_comes_from_process_pool():
    """One place makes the package's pools, so the fork guard above holds
    for all of them."""
    from pathlib import Path
    import carry_follower
    root = Path(carry_follower.__file__).parent
    makers = sorted(str(p.relative_to(root)) for p in root.rglob("*.py")
                    if "ProcessPoolExecutor(" in p.read_text())
    assert makers == ["analysis/backends.py"]
