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


@dataclass
class PhaseLockedTrigger:
    """When a control loop locked to its input states steps (ROS-free).

    The loop steps as soon as *both* robots have a state stamped within
    this period (at or after the instant it is due, less ``tolerance``, a
    fraction of the period: the sources' timer jitter) and newer than the
    ones its last step used:
    so the step follows the states' arrival by its own computing time, not
    by a free-running timer's phase against them.  The due instants keep a
    grid of the period while the steps keep up with it; after a gap of more
    than a period the grid restarts at the step.  Without new states the
    caller's deadline (a timer) steps instead and calls :meth:`stepped`
    too.  Times are integers in nanoseconds on any clock."""

    period_ns: int
    tolerance: float = 0.2
    next_due_ns: int | None = None
    used: tuple = (None, None)

    def __post_init__(self):
        if self.period_ns <= 0:
            raise ValueError(f"period_ns = {self.period_ns}: must be > 0")
        if not 0.0 <= self.tolerance < 1.0:
            raise ValueError(f"tolerance = {self.tolerance}: must be in "
                             f"[0, 1)")

    def ready(self, now_ns: int, leader_stamp: int | None,
              follower_stamp: int | None) -> bool:
        """Whether a step is due now with these newest state stamps."""
        if leader_stamp is None or follower_stamp is None:
            return False
        ul, uf = self.used
        if (ul is not None and leader_stamp <= ul) or \
                (uf is not None and follower_stamp <= uf):
            return False
        due = self.next_due_ns
        if due is None:
            return True
        # both states of this period: stamped at or after its start
        start = due - self.tolerance * self.period_ns
        return (now_ns >= start and leader_stamp >= start
                and follower_stamp >= start)

    def stepped(self, now_ns: int, leader_stamp: int | None = None,
                follower_stamp: int | None = None) -> int | None:
        """Record a step at ``now_ns`` that used these stamps; returns the
        instant it was due (None for the first), for the watchdog."""
        due = self.next_due_ns
        if due is None or now_ns - due > self.period_ns:
            self.next_due_ns = now_ns + self.period_ns
        else:
            self.next_due_ns = due + self.period_ns
        if leader_stamp is not None or follower_stamp is not None:
            self.used = (leader_stamp, follower_stamp)
        return due
