"""The control loop's watchdog (ROS-free): late and skipped cycles.

A periodic timer is *due* at instants spaced by the period ``T_s``.  When
it fires at ``now`` for the instant ``due``, the cycle is **late** if
``now - due > late_fraction * T_s`` (20 % by default), and the timer has
**skipped** every instant between ``due`` and the next one it is due at
(rcl's timers, like this count, jump over instants they missed rather than
firing for each).  Times are integers in nanoseconds on any clock (wall
time, or simulated time in tests).
"""

from __future__ import annotations

from dataclasses import dataclass

#: A cycle firing later than this fraction of the period is late.
LATE_FRACTION = 0.2


@dataclass
class CycleWatchdog:
    period_ns: int
    late_fraction: float = LATE_FRACTION
    late_cycles: int = 0
    skipped_cycles: int = 0
    #: lateness of the last cycle [ns] (0 when its due instant was unknown)
    last_lateness_ns: int = 0

    def __post_init__(self):
        if self.period_ns <= 0:
            raise ValueError(f"period_ns = {self.period_ns}: must be > 0")

    def fire(self, now_ns: int, due_ns: int | None,
             next_due_ns: int | None) -> int:
        """Account for one firing at ``now_ns`` of the cycle due at
        ``due_ns`` (None: unknown, e.g. the first firing, or after the
        clock jumped back); ``next_due_ns`` is when the timer is due next.
        Returns the lateness [ns] (>= 0)."""
        if due_ns is None or now_ns < due_ns - self.period_ns:
            self.last_lateness_ns = 0
            return 0
        late = max(0, now_ns - due_ns)
        self.last_lateness_ns = late
        if late > self.late_fraction * self.period_ns:
            self.late_cycles += 1
        if next_due_ns is not None and next_due_ns > due_ns:
            # Instants strictly between this one and the next due one.
            self.skipped_cycles += max(
                0, round((next_due_ns - due_ns) / self.period_ns) - 1)
        elif late >= self.period_ns:
            self.skipped_cycles += late // self.period_ns
        return late
