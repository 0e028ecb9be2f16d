"""The control loop's watchdogs (ROS-free): late and skipped cycles.

:class:`ReactionWatchdog` is what the controller node reports: a cycle is
late when its torque leaves more than a period after the arrival of the
newest state it used, or when a period passes with no torque at all.
:class:`CycleWatchdog` judges a timer against its own due instants:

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
class ReactionWatchdog:
    """Late and empty control periods, judged by what the loop is for: a
    torque that answers the newest state it used.

    A cycle is **late** when its torque leaves more than one period
    ``T_s`` after the arrival of the newest state it used, and every
    period in which no torque left at all, between two engaged torques,
    counts as a late cycle too (``skipped_cycles`` counts those apart).
    A grid of due instants does not enter: its phase is a choice, and a
    grid anchored at an unlucky first instant once made 5997 of 6011
    cycles "late" by their ordinary transport time.  Times are integers
    in nanoseconds on one clock (wall time, or simulated time in tests)."""

    period_ns: int
    late_cycles: int = 0
    skipped_cycles: int = 0
    #: the last engaged torque [ns], None after a break in engagement
    last_torque_ns: int | None = None
    #: the last torque's reaction time [ns]
    last_reaction_ns: int = 0

    def __post_init__(self):
        if self.period_ns <= 0:
            raise ValueError(f"period_ns = {self.period_ns}: must be > 0")

    def torque(self, sent_ns: int, newest_arrival_ns: int | None) -> bool:
        """Account for an engaged torque sent at ``sent_ns`` from states
        the newest of which arrived at ``newest_arrival_ns``; True when
        the cycle was late."""
        late = False
        if newest_arrival_ns is not None:
            self.last_reaction_ns = max(0, sent_ns - newest_arrival_ns)
            late = self.last_reaction_ns > self.period_ns
        last = self.last_torque_ns
        if last is not None and sent_ns > last:
            empty = max(0, round((sent_ns - last) / self.period_ns) - 1)
            self.skipped_cycles += empty
            self.late_cycles += empty
        self.late_cycles += late
        self.last_torque_ns = sent_ns
        return late

    def pause(self) -> None:
        """Engagement broke (inputs stale, the controller inactive): the
        time until the next engaged torque is not an empty period."""
        self.last_torque_ns = None


@dataclass
class PhaseLockedTrigger:
    """When a control loop locked to its input states steps (ROS-free).

    The loop steps as soon as *both* robots have a state of the next
    period, at least half a period after its last step on states (a
    deadline step without any, while waiting for them, does not count).
    A robot's state is of the next period when it is stamped at
    least a period, less a slack, after the one the last step used; the
    slack absorbs the source's timer jitter and is ``tolerance`` periods,
    but at most half the source's own state interval (the median of its
    last stamp increments), so that a 200 Hz source's state 5 ms before
    the instant is never taken for it at 20 Hz.  Before any state was
    used, a pair stamped within the slack of each other starts the lock;
    from then on the two stamps must keep their offset (followed slowly,
    within the slack), so the lock never drifts onto one robot's state a
    state interval older than the other's.  The offset is judged with a
    state stamped after its instant taken at the instant
    (:meth:`_pair_stamps`): one stamped late past the slack (its source's
    timer fired late, as a simulator's does now and then by 2.5-4.5 ms)
    is that instant's state and is stepped on at its arrival, not taken
    for another instant's and waited past; one stamped early is judged as
    it is.
    So the step follows the states' arrival by its own computing time, not
    by a free-running timer's phase against them, and each robot is judged
    on its own stamps: a source whose stamps lag its arrival (a remote
    robot, a delayed stream) locks as well as a local one.

    The due instants, on the arrival clock, are a grid of the period whose
    phase is locked to the arrivals: a step that comes before its due
    instant moves the grid to it at once (an arrival is late by its
    transport, never early, so the earliest is the grid's phase), and one
    that comes after moves it by ``1/drift_divisor`` of its lateness (a
    source whose phase moved for good is followed in a few periods).  So
    a cycle is *late* (for :class:`CycleWatchdog`) when its states came
    more than the watchdog's fraction of the period after the loop's own
    rhythm, whatever their constant transport time; after a gap of more
    than a period the grid restarts at the step.  The age of the states
    themselves is measured apart (the node's ``state_age_*``).  Without
    new states the caller's deadline (a timer) steps instead and calls
    :meth:`stepped` too.  Times are integers in nanoseconds on any clock."""

    period_ns: int
    tolerance: float = 0.2
    drift_divisor: int = 8
    next_due_ns: int | None = None
    last_step_ns: int | None = None
    used: tuple = (None, None)
    #: leader stamp - follower stamp of the lock's pairs (followed slowly)
    pair_offset_ns: int | None = None
    #: stamp increments kept per source for its state interval
    interval_window: int = 16

    def __post_init__(self):
        if self.period_ns <= 0:
            raise ValueError(f"period_ns = {self.period_ns}: must be > 0")
        if not 0.0 <= self.tolerance < 1.0:
            raise ValueError(f"tolerance = {self.tolerance}: must be in "
                             f"[0, 1)")
        if self.drift_divisor < 1:
            raise ValueError(f"drift_divisor = {self.drift_divisor}: must "
                             f"be >= 1")
        self._seen = [None, None]
        self._increments = ([], [])
        tol = self.tolerance * self.period_ns
        self._slack = [tol, tol]

    def _see(self, i: int, stamp: int) -> None:
        """Take source ``i``'s newest stamp; its slack changes only here."""
        last = self._seen[i]
        if last is None or stamp == last:
            self._seen[i] = stamp
            return
        inc = self._increments[i]
        if stamp > last:
            inc.append(stamp - last)
            del inc[:-self.interval_window]
        else:
            inc.clear()                 # the stream restarted
        self._seen[i] = stamp
        tol = self.tolerance * self.period_ns
        self._slack[i] = (min(tol, sorted(inc)[len(inc) // 2] / 2)
                          if inc else tol)

    def slack_ns(self, i: int) -> float:
        """The stamp slack of source ``i`` (0 leader, 1 follower)."""
        return self._slack[i]

    def _pair_slack_ns(self) -> float:
        """How far a pair's stamps may stray from the lock's offset."""
        return min(self._slack)

    def _next_period(self, i: int, stamp: int, used: int) -> bool:
        """Whether ``stamp`` is a state of the period after ``used``'s (or
        of a stream that restarted behind it)."""
        if stamp < used:
            return True
        return stamp - used >= self.period_ns - self.slack_ns(i)

    def ready(self, now_ns: int, leader_stamp: int | None,
              follower_stamp: int | None) -> bool:
        """Whether a step is due now with these newest state stamps."""
        for i, stamp in enumerate((leader_stamp, follower_stamp)):
            if stamp is not None:
                self._see(i, stamp)
        if leader_stamp is None or follower_stamp is None:
            return False
        self._relock_nearer(leader_stamp, follower_stamp)
        ul, uf = self.used
        if ul is None or uf is None:
            # nothing used yet: a pair of the same instant (a deadline
            # step that used held states sets ``used``, so lagging
            # sources lock from there)
            if abs(leader_stamp - follower_stamp) > self._pair_slack_ns():
                return False
        elif not (self._next_period(0, leader_stamp, ul)
                  and self._next_period(1, follower_stamp, uf)):
            return False
        elif self.pair_offset_ns is not None:
            # a state stamped late (its source's timer fired late) is its
            # instant's state and pairs with the other robot's
            gl, gf = self._pair_stamps(leader_stamp, follower_stamp)
            if abs(gl - gf - self.pair_offset_ns) > self._pair_slack_ns():
                # both are of the next period, but one robot's is a state
                # older (or newer) against the other's than the lock's
                # pair: its state of the instant is still to come
                return False
        # a burst of queued states is one step: half a period at least
        # since the last step.  No more than that, and not a gate on the
        # grid of due instants: a pair held back after a late step waits
        # for the next state's arrival, steps late again, and the loop
        # stays locked half a state late on the other robot's older state
        last = self.last_step_ns
        return last is None or 2 * (now_ns - last) >= self.period_ns

    def stepped(self, now_ns: int, leader_stamp: int | None = None,
                follower_stamp: int | None = None) -> int | None:
        """Record a step at ``now_ns`` that used these stamps; returns the
        instant it was due (None for the first), for the watchdog."""
        due = self.next_due_ns
        if due is None or now_ns - due > self.period_ns:
            self.next_due_ns = now_ns + self.period_ns
        else:
            late = now_ns - due
            shift = late if late < 0 else late // self.drift_divisor
            self.next_due_ns = due + self.period_ns + shift
        if leader_stamp is not None and follower_stamp is not None:
            pl, pf = self._pair_stamps(leader_stamp, follower_stamp)
            d = pl - pf
            ref = self.pair_offset_ns
            if ref is None or abs(d - ref) > self._pair_slack_ns():
                self.pair_offset_ns = d     # a new lock (or a deadline's)
            else:
                self.pair_offset_ns = ref + (d - ref) // self.drift_divisor
        if leader_stamp is not None or follower_stamp is not None:
            self.last_step_ns = now_ns
            self.used = tuple(self._on_grid(i, s, u) for i, (s, u) in
                              enumerate(zip((leader_stamp, follower_stamp),
                                            self.used)))
        return due

    def _relock_nearer(self, leader_stamp: int, follower_stamp: int) -> None:
        """After a step on a pair a state apart (a deadline's step on the
        held states, one robot's newest a state older than the other's),
        the other robot's state of the same instant comes within the same
        period: a pair nearer one instant than the lock's offset by more
        than the slack, neither of the next period, becomes the lock's
        (offset and used stamps), so the next step is on states of one
        instant.  A lock a source's delay set (its stamps lag the other's
        by the delay) is never nearer: it stays."""
        ul, uf = self.used
        ref = self.pair_offset_ns
        if ul is None or uf is None or ref is None \
                or leader_stamp < ul or follower_stamp < uf \
                or self._next_period(0, leader_stamp, ul) \
                or self._next_period(1, follower_stamp, uf):
            return
        d = leader_stamp - follower_stamp
        if abs(d) < abs(ref) - self._pair_slack_ns():
            self.pair_offset_ns = d
            self.used = (leader_stamp, follower_stamp)

    def _pair_stamps(self, leader_stamp: int, follower_stamp: int) -> tuple:
        """The stamps the pair's offset is judged on: a stamp up to half a
        period after the nearest instant of its robot's grid of periods
        from the one it used is taken at that instant (a late state is its
        instant's state), an earlier one as it is (a state before the
        instant is a state older than the other robot's)."""
        out = []
        for stamp, used in zip((leader_stamp, follower_stamp), self.used):
            if used is not None and stamp > used:
                nominal = used + self.period_ns * round(
                    (stamp - used) / self.period_ns)
                if nominal > used:
                    stamp = min(stamp, nominal)
            out.append(stamp)
        return tuple(out)

    def _on_grid(self, i: int, stamp: int | None,
                 used: int | None) -> int | None:
        """What to hold as used for a step on ``stamp``: the stamp itself
        while it lies within the slack of the grid of periods after
        ``used`` (so a source's own rate drift is followed), else that
        grid's instant.  A step that came late on a source's later state
        of the same period (its 200 Hz state 5 ms after the 100 Hz one)
        would otherwise shift every later step by that much."""
        if stamp is None or used is None or stamp < used:
            return stamp
        slack = self.slack_ns(i)
        nominal = used + self.period_ns * int(
            (stamp - used + slack) // self.period_ns)
        return stamp if stamp - nominal <= slack else nominal
