"""Throttled log messages, decided before rclpy's logger is called.

rclpy's ``logger.warning(msg, throttle_duration_sec=1.0)`` finds its
caller's frame first (``inspect.getframeinfo`` and ``os.path.realpath``
on every frame up to the caller) and only then asks whether the message
is due: about a millisecond of CPU per call here, whether it is printed
or dropped.  Called per rejected message or per disengaged step, that
was most of what a flood of bad odometry cost the controller.
:class:`LogThrottle` drops the message before any of that.
"""

from __future__ import annotations

import time
from collections.abc import Callable


class LogThrottle:
    """At most one message per ``period_s`` per ``key`` (a call site's
    name) on ``logger``, on the steady clock: the first call logs, later
    ones within ``period_s`` of the last logged one are dropped (as
    rclpy's ``throttle_duration_sec``, one call site at a time)."""

    def __init__(self, logger, period_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s = {period_s}: must be > 0")
        self._logger = logger
        self.period_s = float(period_s)
        self._clock = clock
        self._last: dict[str, float] = {}

    def _due(self, key: str) -> bool:
        now = self._clock()
        last = self._last.get(key)
        if last is not None and now - last < self.period_s:
            return False
        self._last[key] = now
        return True

    def warning(self, key: str, msg: str) -> bool:
        """Log ``msg`` at WARN if ``key`` is due; whether it was logged."""
        if not self._due(key):
            return False
        self._logger.warning(msg)
        return True

    def error(self, key: str, msg: str) -> bool:
        """Log ``msg`` at ERROR if ``key`` is due; whether it was logged."""
        if not self._due(key):
            return False
        self._logger.error(msg)
        return True
