"""ROS domain ids for tests: unique per test within a run, never shared
between the pytest-xdist workers of one run, and spread by run so that two
runs side by side on one machine most likely differ too.

With ``n`` workers, worker ``i`` only hands out domains ``d`` with
``(d - 1) % n == i`` (from the first ``100 - 100 % n`` of 1..100, the range
that stays clear of Linux's ephemeral ports), so two workers cannot meet on
a domain whatever their counters do.  Every test module takes its domains
from here (the ``domain_id`` and ``ros_domain`` fixtures).

``CARRY_FOLLOWER_TEST_DOMAINS=LO-HI`` narrows the range to LO..HI, which
the workers then share out the same way: ``make test`` gives its parallel
pass and the wall-clock pass beside it disjoint ranges, so the two runs
cannot meet on a domain either.
"""

from __future__ import annotations

import itertools
import os

#: Domains 1..DOMAINS are used.
DOMAINS = 100
#: Environment variable narrowing the range ("LO-HI", within 1..DOMAINS).
RANGE_ENV = "CARRY_FOLLOWER_TEST_DOMAINS"


def _range() -> tuple[int, int]:
    text = os.environ.get(RANGE_ENV, "").strip()
    if not text:
        return 1, DOMAINS
    lo, sep, hi = text.partition("-")
    try:
        lo_i, hi_i = int(lo), int(hi)
    except ValueError:
        lo_i = hi_i = 0
    if not sep or not 1 <= lo_i <= hi_i <= DOMAINS:
        raise RuntimeError(f"{RANGE_ENV}={text!r}: expected LO-HI with "
                           f"1 <= LO <= HI <= {DOMAINS}")
    return lo_i, hi_i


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
_LO, _HI = _range()
_SLOTS = (_HI - _LO + 1) // _COUNT
if _SLOTS < 1:
    raise RuntimeError(f"{RANGE_ENV}: {_HI - _LO + 1} domain(s) for "
                       f"{_COUNT} workers")
_counter = itertools.count((_run_seed() * 7) % _SLOTS)


def next_domain_id() -> int:
    """A domain id in [LO, HI] (1..DOMAINS unless narrowed) for one test
    (child processes included)."""
    slot = next(_counter) % _SLOTS
    return _LO + slot * _COUNT + _INDEX
