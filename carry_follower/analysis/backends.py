"""Where batch runs execute: local processes, or a Dask cluster.

The batch tools (``falsify``, ``evaluate``, ``sweep``) hand a module-level
function and a list of picklable jobs to :func:`make_backend`'s result and
get the results back in job order.  By default the jobs run on a
standard-library process pool on this machine; given a Dask scheduler
address (``--scheduler tcp://127.0.0.1:8786``) they run on that cluster's
workers through ``distributed.Client.map`` instead.  Nothing here
distributes anything itself: the process pool and Dask do.

Every job is a deterministic simulation, so the results do not depend on
where they ran (only wall-clock timings do); the tests check that the Dask
backend returns exactly what the local one does.
"""

from __future__ import annotations

import gc
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from typing import Any, Callable, Iterable, Sequence


def default_workers() -> int:
    return os.cpu_count() or 1


def pool_context():
    """The start method of the local pool: ``fork`` (cheap: the workers
    inherit the imported modules) while this process runs no other Python
    thread, else ``forkserver``: a child forked beside other Python
    threads inherits their half-done state (one such worker crashed in
    its garbage collector beside a Dask cluster's threads).  Native
    threads (BLAS, a middleware) hold no Python state and are left out;
    but the objects of this process are the children's too, and a forked
    worker's garbage collector once crashed on what an earlier user of
    rclpy left behind in the parent: :func:`process_pool` collects the
    parent's garbage, and freezes what is left, before it forks."""
    import multiprocessing
    import threading
    methods = multiprocessing.get_all_start_methods()
    if threading.active_count() == 1 and "fork" in methods:
        return multiprocessing.get_context("fork")
    if "forkserver" in methods:
        return multiprocessing.get_context("forkserver")
    return multiprocessing.get_context("spawn")


def _started() -> None:
    """The no-op whose submit starts a pool's workers."""


def process_pool(workers: int, initializer: Callable | None = None,
                 initargs: tuple = ()) -> ProcessPoolExecutor:
    """A pool of ``workers`` processes on :func:`pool_context`, started.

    Every process pool of the package comes from here.  A pool that forks
    starts all its workers at its first submit: that submit (a no-op) is
    made here, between ``gc.collect()``, which finalizes the parent's
    garbage in the parent, and ``gc.unfreeze()``, so that what the parent
    still holds is frozen while the workers fork and no worker's collector
    ever traverses or finalizes it (a forked worker crashed in its
    collector on what rclpy tests had left in a pytest process)."""
    ctx = pool_context()
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                               initializer=initializer, initargs=initargs)
    if ctx.get_start_method() != "fork":
        return pool
    gc.collect()
    gc.freeze()
    try:
        pool.submit(_started).result()
    except BaseException:
        pool.shutdown(cancel_futures=True)
        raise
    finally:
        gc.unfreeze()
    return pool


class LocalBackend:
    """A process pool on this machine (``workers`` = 1: this process)."""

    name = "local"

    def __init__(self, workers: int | None = None):
        self.workers = int(workers or default_workers())
        if self.workers < 1:
            raise ValueError(f"workers {self.workers}: must be >= 1")
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def map(self, fn: Callable, jobs: Sequence[Any],
            progress: Callable[[int, int, Any], None] | None = None
            ) -> list[Any]:
        """``[fn(j) for j in jobs]``, in job order; ``progress(done, total,
        result)`` after each result arrives (in arrival order)."""
        jobs = list(jobs)
        if self.workers == 1 or len(jobs) <= 1:
            out = []
            for j in jobs:
                out.append(fn(j))
                if progress:
                    progress(len(out), len(jobs), out[-1])
            return out
        if self._pool is None:
            self._pool = process_pool(self.workers)
        futures = [self._pool.submit(fn, j) for j in jobs]
        return _collect(futures, lambda f: f.result(), progress)

    def describe(self) -> str:
        return f"{self.workers} local process(es)"


class DaskBackend:
    """The workers of a running Dask distributed scheduler."""

    name = "dask"

    def __init__(self, address: str, timeout: float = 10.0):
        try:
            from distributed import Client
        except ImportError as exc:  # pragma: no cover - pinned dependency
            raise RuntimeError(
                "--scheduler needs the 'distributed' package (pip install "
                "dask distributed; pinned in requirements.txt)") from exc
        self.address = address
        try:
            self.client = Client(address, timeout=timeout)
        except (OSError, TimeoutError) as exc:
            raise ValueError(f"scheduler {address}: cannot connect ({exc})"
                             ) from None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None

    def map(self, fn: Callable, jobs: Sequence[Any],
            progress: Callable[[int, int, Any], None] | None = None
            ) -> list[Any]:
        from distributed import as_completed
        jobs = list(jobs)
        if not jobs:
            return []
        # pure=False: equal jobs are still run (and counted) separately.
        futures = self.client.map(fn, jobs, pure=False)
        order = {f.key: i for i, f in enumerate(futures)}
        out: list[Any] = [None] * len(jobs)
        done = 0
        for fut in as_completed(futures):
            out[order[fut.key]] = fut.result()
            done += 1
            if progress:
                progress(done, len(jobs), out[order[fut.key]])
        return out

    def describe(self) -> str:
        n = len(self.client.scheduler_info(n_workers=-1).get("workers", {}))
        return f"Dask scheduler {self.address} ({n} worker(s))"


def _collect(futures, result, progress) -> list[Any]:
    from concurrent.futures import as_completed
    index = {f: i for i, f in enumerate(futures)}
    out: list[Any] = [None] * len(futures)
    done = 0
    for f in as_completed(futures):
        out[index[f]] = result(f)
        done += 1
        if progress:
            progress(done, len(futures), out[index[f]])
    return out


def make_backend(scheduler: str | None = None, workers: int | None = None,
                 timeout: float = 10.0):
    """The Dask backend when ``scheduler`` is an address (``timeout``: how
    long to try to connect [s]), else local processes."""
    if scheduler:
        if not timeout > 0:
            raise ValueError(f"scheduler timeout {timeout}: must be > 0")
        return DaskBackend(scheduler, timeout)
    return LocalBackend(workers)


def add_backend_args(ap, workers_flag: str = "--jobs") -> None:
    """``--scheduler ADDRESS`` (and the local worker count flag, if the tool
    has none yet: pass ``workers_flag=None`` then)."""
    if workers_flag:
        ap.add_argument(workers_flag, type=int, default=default_workers(),
                        dest="workers",
                        help="local worker processes (default: all cores)")
    ap.add_argument("--scheduler", metavar="ADDRESS",
                    help="run on a Dask distributed scheduler, e.g. "
                         "tcp://127.0.0.1:8786 (default: local processes)")
    ap.add_argument("--scheduler-timeout", type=float, default=10.0,
                    metavar="S",
                    help="give up connecting to the scheduler after S "
                         "seconds (default: 10)")


def progress_printer(label: str, stream=None, every: int | None = None):
    """A ``progress`` callback printing every ``every``-th result."""
    stream = stream or sys.stderr

    def cb(done, total, _result):
        step = every or max(1, total // 10)
        if done % step == 0 or done == total:
            print(f"  {label}: {done}/{total}", file=stream, flush=True)
    return cb


def chunks(seq: Iterable[Any], n: int) -> list[list[Any]]:
    seq = list(seq)
    return [seq[i:i + n] for i in range(0, len(seq), n)]


def map_with_progress(backend, fn: Callable, jobs: Sequence[Any],
                      progress: bool = True) -> list:
    """``backend.map(fn, jobs)``, printing ``  done/total runs, N s`` to
    stderr some twenty times along the way (and at the end) when
    ``progress``."""
    import time
    t0 = time.monotonic()
    step = max(1, len(jobs) // 20)

    def cb(done, total, _row):
        if progress and (done % step == 0 or done == total):
            print(f"  {done}/{total} runs, {time.monotonic() - t0:.0f} s",
                  file=sys.stderr, flush=True)
    return backend.map(fn, jobs, cb)
