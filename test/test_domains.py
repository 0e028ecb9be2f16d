"""The test domain allocator: xdist workers of one run never share a
domain."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).parent


def _domains_of(worker: str, count: int, uid: str, n: int = 250,
                narrowed: str | None = None) -> list[int]:
    code = ("import json, domains; "
            f"print(json.dumps([domains.next_domain_id() for _ in range({n})]))")
    env = dict(os.environ, PYTEST_XDIST_WORKER=worker,
               PYTEST_XDIST_WORKER_COUNT=str(count),
               PYTEST_XDIST_TESTRUNUID=uid, PYTHONPATH=str(HERE))
    env.pop("CARRY_FOLLOWER_TEST_DOMAINS", None)
    if narrowed is not None:
        env["CARRY_FOLLOWER_TEST_DOMAINS"] = narrowed
    out = subprocess.run([sys.executable, "-c", code], env=env, check=True,
                         capture_output=True, text=True, timeout=60)
    return json.loads(out.stdout)


@pytest.mark.parametrize("count", [2, 3, 7])
def test_workers_of_one_run_never_share_a_domain(count):
    uid = "3f2a9c41d0e94b7f8a6b5c4d3e2f1a0b"
    sets = [set(_domains_of(f"gw{i}", count, uid)) for i in range(count)]
    for i, s in enumerate(sets):
        assert s and all(1 <= d <= 100 for d in s)
        for other in sets[i + 1:]:
            assert not s & other
    # consecutive tests of one worker get different domains
    seq = _domains_of("gw0", count, uid, 5)
    assert len(set(seq)) == 5


def test_runs_are_spread():
    a = _domains_of("gw0", 2, "00000001" + "0" * 24, 1)
    b = _domains_of("gw0", 2, "0000abcd" + "0" * 24, 1)
    assert a != b


def test_two_runs_side_by_side_never_share_a_domain():
    """make test's parallel pass (2 workers on 1-80) and its wall-clock
    pass beside it (one process on 81-100), each with its own run id."""
    a = set(_domains_of("gw0", 2, "1" * 32, narrowed="1-80"))
    b = set(_domains_of("gw1", 2, "1" * 32, narrowed="1-80"))
    c = set(_domains_of("", 1, "", narrowed="81-100"))
    assert a and b and c
    assert not a & b and not (a | b) & c
    assert all(1 <= d <= 80 for d in a | b)
    assert c == set(range(81, 101))


@pytest.mark.parametrize("bad", ["0-10", "50-40", "x", "90-101"])
def test_a_bad_range_is_refused(bad):
    with pytest.raises(subprocess.CalledProcessError) as err:
        _domains_of("gw0", 2, "1" * 32, narrowed=bad)
    assert "CARRY_FOLLOWER_TEST_DOMAINS" in err.value.stderr
