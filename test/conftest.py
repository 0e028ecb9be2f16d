"""Shared fixtures.  ROS tests are isolated from each other and from anything
else on the machine: a test-unique ROS_DOMAIN_ID and localhost-only
discovery, set in the environment so that child processes inherit them."""

from __future__ import annotations

import itertools
import os
import time

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("RCUTILS_LOGGING_BUFFERED_STREAM", "1")

# Domains 1..100 spread by process id, so that two test runs side by side
# do not share a domain either.
_domains = itertools.count(1 + (os.getpid() * 7) % 97)


def next_domain_id() -> int:
    return 1 + (next(_domains) % 100)


@pytest.fixture
def domain_id(monkeypatch) -> int:
    d = next_domain_id()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(d))
    return d


@pytest.fixture
def ros_context(domain_id):
    """A private rclpy Context on a test-unique domain."""
    import rclpy
    from rclpy.context import Context
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)


def wait_for(cond, executor, timeout_s: float = 5.0) -> bool:
    """Spin ``executor`` until ``cond()`` or a steady-clock deadline."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        executor.spin_once(timeout_sec=0.02)
    return True
