"""Helpers for tests that start rclpy nodes.

Each test gets a private ``rclpy.context.Context`` on a test-unique
``ROS_DOMAIN_ID`` with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, a
``SingleThreadedExecutor`` bound to it, and :meth:`RosHarness.spin_until`
(spin until a condition holds or a steady-clock deadline passes, like
rosbag2_py's ``test/common.py::wait_for``).

Import the fixture into a test module with ``from ros_helpers import ros``.
"""

from __future__ import annotations

import time
import warnings
from typing import Callable

import pytest

with warnings.catch_warnings():
    # rosidl_generator_py (imported the first time a message type support is
    # loaded) pulls in lark, which imports the deprecated sre_* modules; under
    # pytest's filterwarnings=error that import would fail a test.  Import it
    # once here with just that warning silenced.
    warnings.filterwarnings(
        "ignore", message=r"module 'sre_(parse|constants|compile)' is deprecated",
        category=DeprecationWarning)
    import rosidl_generator_py  # noqa: F401

import rclpy  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from domains import next_domain_id  # noqa: E402

def unique_domain_id() -> int:
    """A domain id that differs between the tests of a run, is never used
    by two xdist workers at once and most likely differs from concurrent
    runs on this machine (see domains.py)."""
    return next_domain_id()


class RosHarness:
    """A private context + executor; nodes added here are destroyed at teardown."""

    def __init__(self, domain_id: int) -> None:
        self.domain_id = domain_id
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.executor = SingleThreadedExecutor(context=self.context)
        self._nodes: list = []

    def add(self, node):
        """Register ``node`` (built with ``context=harness.context``) for spinning."""
        self.executor.add_node(node)
        self._nodes.append(node)
        return node

    def remove(self, node) -> None:
        """Destroy a node now (e.g. to close a recorder's bag)."""
        if node in self._nodes:
            self._nodes.remove(node)
            self.executor.remove_node(node)
        node.destroy_node()

    def spin_until(self, condition: Callable[[], bool], timeout_s: float = 10.0,
                   step_s: float = 0.02) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if condition():
                return True
            self.executor.spin_once(timeout_sec=step_s)
        return condition()

    def spin_for(self, duration_s: float) -> None:
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.02)

    def close(self) -> None:
        for node in reversed(self._nodes):
            try:
                self.executor.remove_node(node)
            finally:
                node.destroy_node()
        self._nodes.clear()
        self.executor.shutdown()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture
def ros_domain(monkeypatch) -> int:
    """Isolate DDS traffic: a test-unique domain on loopback only. Child
    processes started by the test inherit both variables."""
    domain = unique_domain_id()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.delenv("ROS_STATIC_PEERS", raising=False)
    monkeypatch.delenv("ROS_LOCALHOST_ONLY", raising=False)
    return domain


@pytest.fixture
def ros(ros_domain):
    harness = RosHarness(ros_domain)
    try:
        yield harness
    finally:
        harness.close()
