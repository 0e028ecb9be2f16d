"""ROS domain ids for tests: unique per test within a run, never shared
between the pytest-xdist workers of one run, and spread by run so that two
runs side by side on one machine most likely differ too.

With ``n`` workers, worker ``i`` only hands out domains ``d`` with
``(d - 1) % n == i`` (from the first ``100 - 100 % n`` of 1..100, the range
that stays clear of Linux's ephemeral ports), so two workers cannot meet on
a domain whatever their counters do.  Every test module takes its domains
from here (the ``domain_id`` and ``ros_domain`` fixtures).
"""

from __future__ import annotations

import itertools
import os

#: Domains 1..DOMAINS are used.
DOMAINS = 100


def _worker() -> tuple[int, int]:
    """``(index, count)`` of this pytest-xdist worker; ``(0, 1)`` without."""
    name = os.environ.get("PYTEST_XDIST_WORKER", "")
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1") or 1)
    index = int(name[2:]) if name.startswith("gw") and name[2:].isdigit() \
        else 0
    return index % max(1, count), max(1, count)


def _run_seed() -> int:
    """The same for every worker of one run: the xdist controller's pid
    (the workers' parent), else this process's pid."""
    uid = os.environ.get("PYTEST_XDIST_TESTRUNUID")
    if uid:
        return int(uid[:8], 16)
    return os.getpid()


_INDEX, _COUNT = _worker()
_SLOTS = (DOMAINS - DOMAINS % _COUNT) // _COUNT
_counter = itertools.count((_run_seed() * 7) % _SLOTS)


def next_domain_id() -> int:
    """A domain id in [1, DOMAINS] for one test (child processes included)."""
    slot = next(_counter) % _SLOTS
    return 1 + slot * _COUNT + _INDEX
