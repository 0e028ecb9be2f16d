"""LogThrottle: throttled log messages decided before rclpy's logger runs."""

from __future__ import annotations

import pytest

from carry_follower.ros.throttle import LogThrottle


class FakeLogger:
    def __init__(self):
        self.lines: list[tuple[str, str]] = []

    def warning(self, msg):
        self.lines.append(("warning", msg))

    def error(self, msg):
        self.lines.append(("error", msg))


def test_one_message_per_period_per_key():
    now = [100.0]
    log = FakeLogger()
    throttled = LogThrottle(log, 1.0, clock=lambda: now[0])
    assert throttled.warning("a", "a1")
    assert not throttled.warning("a", "a2")       # same key, within 1 s
    assert throttled.error("b", "b1")             # another key: its own period
    now[0] += 0.999
    assert not throttled.warning("a", "a3")
    now[0] += 0.001
    assert throttled.warning("a", "a4")           # 1 s after the last logged
    assert not throttled.warning("a", "a5")       # a's period restarted at a4
    assert throttled.error("b", "b2")             # b logged 1.0 s ago: due
    assert log.lines == [("warning", "a1"), ("error", "b1"), ("warning", "a4"),
                         ("error", "b2")]


def test_bad_period_is_refused():
    with pytest.raises(ValueError, match="period_s"):
        LogThrottle(FakeLogger(), 0.0)
