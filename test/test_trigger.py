"""The phase-locked control trigger on a synthetic clock (no ROS)."""

from __future__ import annotations

import numpy as np
import pytest

from carry_follower.control.watchdog import CycleWatchdog, PhaseLockedTrigger

MS = 1_000_000


def _run(arrivals, period_ns=10 * MS, tol=0.2, deadline=False):
    """Feed ``(t, which)`` state arrivals (stamped at arrival) or ``(t,
    which, stamp)``; return the step instants, the ages of the older state
    at each step, and the watchdog.  ``deadline``: as the node does, a
    timer of 1.5 periods, reset by each step, steps on the held states
    when none came."""
    lock = PhaseLockedTrigger(period_ns, tol)
    wd = CycleWatchdog(period_ns)
    newest = {"leader": None, "follower": None}
    steps, ages = [], []
    timer = None

    def step(t):
        due = lock.stepped(t, newest["leader"], newest["follower"])
        if steps or due is not None:
            wd.fire(t, due, None)
        steps.append(t)
        if None not in newest.values():
            ages.append(t - min(newest.values()))
    for t, which, *stamp in arrivals:
        while deadline and timer is not None and timer <= t:
            if not steps or timer - steps[-1] >= (1.5 - tol) * period_ns:
                step(timer)
            timer += int(1.5 * period_ns)
        newest[which] = stamp[0] if stamp else t
        if timer is None:
            timer = t + int(1.5 * period_ns)
        if lock.ready(t, newest["leader"], newest["follower"]):
            step(t)
            timer = t + int(1.5 * period_ns)
    return np.array(steps), np.array(ages), wd


def _streams(rate_hz, dur_s, phase_ns=0, jitter_ns=0, seed=0):
    rng = np.random.default_rng(seed)
    per = int(1e9 / rate_hz)
    out = []
    for which, ph in (("leader", 0), ("follower", phase_ns)):
        for k in range(int(dur_s * rate_hz)):
            j = int(rng.integers(-jitter_ns, jitter_ns + 1)) if jitter_ns \
                else 0
            out.append((k * per + ph + j + 1, which))
    return sorted(out)


def test_locks_to_aligned_states_every_period():
    steps, ages, wd = _run(_streams(200, 2.0, phase_ns=100_000))
    d = np.diff(steps)
    # one step per 10 ms, on the second robot's state: both fresh
    assert np.all(np.abs(d - 10 * MS) <= 200_000)
    assert ages.max() <= 100_000
    assert wd.late_cycles == 0 and wd.skipped_cycles == 0
    assert len(steps) == pytest.approx(200, abs=1)


def test_timer_jitter_within_the_tolerance_keeps_the_lock():
    steps, ages, wd = _run(_streams(200, 3.0, phase_ns=300_000,
                                    jitter_ns=800_000, seed=3))
    assert wd.late_cycles == 0 and wd.skipped_cycles == 0
    assert np.median(np.diff(steps)) == pytest.approx(10 * MS, rel=0.1)
    # the older state is at most the phase plus the jitter old
    assert ages.max() <= 2_000_000


def test_no_step_without_new_states_from_both():
    lock = PhaseLockedTrigger(10 * MS)
    assert not lock.ready(0, None, 5)
    assert lock.ready(0, 1, 1)
    lock.stepped(0, 1, 1)
    # a period later, only the follower has a new state
    assert not lock.ready(20 * MS, 1, 15 * MS)
    assert lock.ready(20 * MS, 15 * MS, 15 * MS)


def test_a_gap_restarts_the_grid_and_counts_late():
    arr = [(t * MS, w) for t in (0, 10, 20, 30) for w in ("leader",
                                                          "follower")]
    arr += [(t * MS, w) for t in (75, 85, 95) for w in ("leader",
                                                        "follower")]
    steps, _, wd = _run(sorted(arr))
    assert list(steps // MS) == [0, 10, 20, 30, 75, 85, 95]
    assert wd.late_cycles == 1          # the step at 75, due at 40
    assert wd.skipped_cycles >= 3


def test_locked_steps_see_fresher_states_than_a_free_timer():
    """What the lock buys: with 200 Hz states and a 100 Hz loop, a timer
    at a random phase uses states up to 5 ms old; the lock, fresh ones."""
    arrivals = _streams(200, 2.0, phase_ns=50_000)
    stamps = np.array([t for t, w in arrivals if w == "follower"])
    rng = np.random.default_rng(1)
    phase = int(rng.integers(0, 10 * MS))
    timer = np.arange(phase, int(2e9), 10 * MS)
    newest = stamps[np.searchsorted(stamps, timer, side="right") - 1]
    timer_age = (timer - newest)[timer >= stamps[0]]
    _, lock_age, _ = _run(arrivals)
    assert np.median(lock_age) < 0.2 * np.median(timer_age) + 1
    assert lock_age.max() < 0.5 * MS


def test_lateness_is_against_the_loop_s_rhythm_not_its_first_step():
    """The first pair came 0.2 ms after its stamps, every later one 3 ms
    after: a grid anchored at the first step would count every later step
    late (3 ms > 20 % of 10 ms); locked to the arrivals, a few at the
    start are, then none."""
    arr = []
    for k in range(300):
        for which in ("leader", "follower"):
            for half in (0, 5 * MS):
                stamp = k * 10 * MS + half
                delay = 200_000 if k == 0 else 3 * MS
                arr.append((stamp + delay, which, stamp))
    arr.sort()
    steps, ages, wd = _run(arr)
    assert len(steps) == 300
    assert np.all(np.abs(np.diff(steps) - 10 * MS) <= 3 * MS)
    assert 1 <= wd.late_cycles <= 10
    # the states it stepped on were the period's first: 3 ms old
    assert np.all(ages[1:] == 3 * MS)


def test_a_source_whose_stamps_lag_locks_on_its_own_stamps():
    """A remote leader whose states arrive 23 ms after their stamps, at an
    arbitrary phase against the follower's: never a pair of one instant,
    so the deadline steps once on the held states; from then on a step
    every period on the newest pair, none late (the constant lag is age,
    not lateness)."""
    arr = []
    for k in range(200):
        arr.append((k * 5 * MS + 23 * MS, "leader", k * 5 * MS + 1_700_000))
        arr.append((k * 5 * MS + 300_000, "follower", k * 5 * MS))
    arr = sorted(a for a in arr if a[0] < 990 * MS)   # both streams on
    steps, _, wd = _run(arr, deadline=True)
    d = np.diff(steps)
    assert np.all(np.abs(d[2:] - 10 * MS) <= 200_000)   # after the lock
    # late: the start-up's deadline steps only
    assert wd.late_cycles <= 2 and wd.skipped_cycles == 0
    _, _, wd_start = _run([a for a in arr if a[0] < 100 * MS],
                          deadline=True)
    assert wd_start.late_cycles == wd.late_cycles
    assert len(steps) >= 95
    # without the deadline's step no pair would ever have been taken
    assert len(_run(arr)[0]) == 0


def test_a_burst_of_queued_states_is_one_step():
    """Four periods of states delivered at once after a stall: one step on
    them, not four back to back; the lock goes on at the period."""
    arr = [(t * MS, w, t * MS) for t in (0, 10) for w in ("leader",
                                                         "follower")]
    arr += [(60 * MS + i, w, t * MS) for i, t in enumerate((20, 30, 40, 50))
            for w in ("leader", "follower")]
    arr += [(t * MS, w, t * MS) for t in (70, 80) for w in ("leader",
                                                           "follower")]
    arr.sort()
    steps, _, _ = _run(arr)
    assert list(steps // MS) == [0, 10, 60, 70, 80]


def test_an_earlier_arrival_moves_the_grid_at_once():
    lock = PhaseLockedTrigger(10 * MS)
    lock.stepped(5 * MS, 0, 0)                  # first step: 5 ms late
    assert lock.next_due_ns == 15 * MS
    assert lock.ready(13 * MS, 10 * MS, 10 * MS)
    assert lock.stepped(13 * MS, 10 * MS, 10 * MS) == 15 * MS
    assert lock.next_due_ns == 23 * MS          # follows the earlier one
    lock.stepped(27 * MS, 20 * MS, 20 * MS)     # 4 ms late: 1/8 of it
    assert lock.next_due_ns == 33 * MS + 500_000


def test_bad_settings_are_refused():
    with pytest.raises(ValueError):
        PhaseLockedTrigger(0)
    with pytest.raises(ValueError):
        PhaseLockedTrigger(10, tolerance=1.0)
    with pytest.raises(ValueError):
        PhaseLockedTrigger(10, drift_divisor=0)


def _aligned_timer(start_delay_ns, n=400, period_ns=5 * MS, seed=0,
                   late=(20_000, 300_000), loaded=0, loaded_late=None,
                   steps=()):
    """A periodic timer kept on the grid by GridAligner as the simulators
    do, with rcl's arithmetic: its one-shot start wakes ``start_delay_ns``
    late and the timer's first call is that instant; each call moves the
    next one on by the period (by whole periods more if it is already
    past); each firing wakes ``late`` ns after its call (the first
    ``loaded`` firings ``loaded_late``); the firing observes the next call
    and a phase move changes the period for one call.  ``steps``: (firing
    index, ns) jumps of the timer's phase (a stepped clock).  Returns the
    firings' offsets from the grid and the aligner."""
    from carry_follower.ros.simbase import GridAligner
    rng = np.random.default_rng(seed)
    a = GridAligner(period_ns)
    now = 1_234_567
    call = now + a.wait_ns(now) + start_delay_ns
    period, shifted, jumps = period_ns, False, dict(steps)
    offsets = []
    for k in range(n):
        call += jumps.get(k, 0)
        lo, hi = loaded_late if k < loaded else late
        now = call + int(rng.integers(lo, hi))
        offsets.append(a.offset_ns(now))
        call += period                      # rcl_timer_call, then ...
        while call < now:
            call += period
        if shifted:                         # ... the callback
            period, shifted = period_ns, False
        if a.observe(call):
            period, shifted = period_ns - a.shift_ns, True
    return np.array(offsets), a


def test_grid_aligner_brings_a_late_timer_onto_the_grid():
    """The start woke 1.8 ms late (a busy start-up): one phase move, and
    the firings end up within their wake-up of the grid."""
    offsets, a = _aligned_timer(1_800_000)
    assert offsets[:1].min() > 1_500_000        # off the grid at first
    assert a.attempts == 1 and a.aligned
    assert np.all((offsets[3:] >= 0) & (offsets[3:] <= 300_000))


def test_grid_aligner_is_not_led_off_the_grid_by_a_loaded_start_up():
    """Every firing of the first 2 s 0.5-7 ms late (all the nodes starting
    at once; past half a period a firing's own offset reads as early),
    from a start 2.5 ms late: one phase move, and on the grid after."""
    offsets, a = _aligned_timer(2_500_000, n=1200, loaded=400,
                                loaded_late=(500_000, 7 * MS), seed=4)
    assert a.attempts == 1 and a.aligned
    assert np.all((offsets[400:] >= 0) & (offsets[400:] <= 300_000))


def test_grid_aligner_follows_a_stepped_clock_and_gives_up_on_one_that_keeps_stepping():
    """The phase jumps by 2 ms once (the clock stepped): moved back at the
    next firing.  A clock that steps at every firing: left alone after
    max_attempts."""
    offsets, a = _aligned_timer(0, n=400, steps=[(200, 2 * MS)])
    assert a.attempts == 1 and a.aligned
    assert np.all((offsets[203:] >= 0) & (offsets[203:] <= 300_000))
    offsets, a = _aligned_timer(0, n=400,
                                steps=[(k, 2 * MS) for k in range(400)])
    assert a.attempts == a.max_attempts
    assert np.abs(offsets[-100:]).max() > 1 * MS      # left where it is


def test_grid_aligner_offsets_are_signed_from_the_nearest_instant():
    from carry_follower.ros.simbase import GridAligner
    a = GridAligner(5 * MS)
    assert a.offset_ns(10 * MS + 300_000) == 300_000
    assert a.offset_ns(10 * MS - 300_000) == -300_000
    assert 5 * MS // 4 <= a.wait_ns(10 * MS - 100_000) <= 5 * MS + 5 * MS // 4
    with pytest.raises(ValueError):
        GridAligner(0)


def test_a_step_late_by_half_a_period_keeps_the_lock_s_states():
    """States at 200 Hz, a 100 Hz loop: one period's states all arrive
    6 ms late, so that step runs on the period's second pair (5 ms later).
    One late cycle; the next steps are back on the first pair of each
    period, on time."""
    arr = []
    for k in range(100):
        for which in ("leader", "follower"):
            for half in (0, 5 * MS):
                stamp = k * 10 * MS + half
                delay = 6 * MS if k == 50 and half == 0 else 300_000
                arr.append((stamp + delay, which, stamp))
    arr.sort()
    steps, ages, wd = _run(arr)
    assert wd.late_cycles == 1
    stepped_on = (steps - 300_000) % (10 * MS)
    assert np.count_nonzero(stepped_on) == 1       # the late one only
    assert ages.max() <= 300_000


def test_a_slow_loop_on_fast_states_steps_once_a_period():
    """20 Hz on 200 Hz states: 20 % of the period (10 ms) is two of the
    source's state intervals, and the loop must still step every 50 ms on
    the states of the instant, not on one 10 ms before it."""
    arr = _streams(200, 3.0, phase_ns=100_000, jitter_ns=300_000, seed=5)
    steps, ages, wd = _run(arr, period_ns=50 * MS)
    d = np.diff(steps)
    assert np.all(np.abs(d - 50 * MS) <= 1 * MS)
    assert len(steps) == pytest.approx(60, abs=1)
    assert wd.late_cycles == 0
    assert ages.max() <= 1 * MS


def test_a_lagging_grid_does_not_hold_pairs_back_to_the_next_state():
    """The first pair came 4 ms late, every later one 1 ms after its
    stamps, with the robots' 200 Hz states 0.5 ms apart: every later step
    is on the period's first pair, at its arrival (the grid of due
    instants, anchored 3 ms late, only counts), never on the state after
    it with the other robot's 5 ms old one."""
    arr = []
    for k in range(200):
        for which, ph in (("leader", 0), ("follower", 500_000)):
            for half in (0, 5 * MS):
                stamp = k * 10 * MS + half + ph
                delay = 4 * MS if k == 0 and half == 0 else 1 * MS
                arr.append((stamp + delay, which, stamp))
    arr.sort()
    steps, ages, _ = _run(arr)
    assert len(steps) == 200
    assert np.all(ages[1:] <= 1_500_000)
    assert np.all((steps[1:] - 1_500_000) % (10 * MS) == 0)


def test_the_pair_keeps_its_offset_when_one_source_s_stamps_wobble():
    """20 Hz on 200 Hz states.  A follower state stamped 2.4 ms early is
    within the slack and taken; the follower's next period then starts
    2.4 ms earlier, so its state 5 ms before the next instant (95.1 ms)
    would pass as well, and the lock would walk onto a follower state a
    whole state older than the leader's.  The pair's offset refuses it
    and the lock steps on the follower's state of the instant."""
    lock = PhaseLockedTrigger(50 * MS)
    for k in range(-16, 1):                  # 5 ms states: the intervals
        lock.ready(k * 5 * MS, k * 5 * MS, k * 5 * MS)
    lock.stepped(300_000, 0, 0)
    assert lock.slack_ns(1) == 2.5 * MS
    assert lock.ready(50_300_000, 50 * MS, 47_600_000)
    lock.stepped(50_300_000, 50 * MS, 47_600_000)
    assert not lock.ready(100_300_000, 100 * MS, 95_100_000)
    assert lock.ready(100_400_000, 100 * MS, 100_100_000)


def _late_stamps(late):
    """200 Hz states of both robots, 0.5 ms in transit; ``late``: {(robot,
    k): ns} states of the 5 ms instant k whose timer fired that much late
    (stamped, and sent, that much after the instant)."""
    arr = []
    for k in range(400):
        for which, ph in (("leader", 0), ("follower", 30_000)):
            stamp = k * 5 * MS + ph + late.get((which, k), 0)
            arr.append((stamp + 500_000, which, stamp))
    return sorted(arr)


@pytest.mark.parametrize("late", [
    {("follower", 100): 2_850_000},
    {("leader", 100): 3_900_000},
    {("follower", 100): 2_850_000, ("leader", 202): 2_600_000,
     ("follower", 302): 4_500_000}])
def test_a_state_stamped_late_is_its_instant_s_state(late):
    """A simulator's timer that fired 2.6-4.5 ms late stamps its state so
    (as realtime runs showed, three late cycles of four in one 30 s run):
    past the slack of 2 ms from its robot's grid, yet the state of that
    instant, not of the next (due 5 ms after it).  The loop steps on it at
    its arrival and stays on its grid: no period without a torque, every
    other step at its usual time."""
    steps, ages, _ = _run(_late_stamps(late))
    d = np.diff(steps)
    assert d.max() < 15 * MS              # no empty period
    assert len(steps) == 200
    for (which, k), ns in late.items():
        if k % 2 == 0:                    # an instant the loop steps on
            t = k * 5 * MS + (30_000 if which == "follower" else 0) + ns
            assert t + 500_000 in steps
    usual = [s for s in steps if (s - 530_000) % (10 * MS) == 0]
    assert len(usual) == 200 - sum(k % 2 == 0 for _, k in late)


@pytest.mark.parametrize("late_robot", ["leader", "follower"])
def test_a_lock_on_pairs_a_state_apart_heals(late_robot):
    """20 Hz on 200 Hz states, the other robot's states 0.3 ms after
    ``late_robot``'s.  The first step is the deadline's, on the held
    states: one robot's newest is a state (5 ms) older than the other's,
    and that offset became the lock's, kept for good (a realtime 20 Hz
    run's odometry-to-torque median was 6.4-6.7 ms in two of four).  A
    pair nearer the same instant than the lock's offset by more than the
    slack re-locks on it: from the second period on, the loop steps on
    states of one instant, at most 0.3 ms apart."""
    lock = PhaseLockedTrigger(50 * MS)
    other = "follower" if late_robot == "leader" else "leader"
    newest = {}
    arr = []
    for k in range(-4, 200):
        arr.append((k * 5 * MS + 500_000, late_robot, k * 5 * MS))
        arr.append((k * 5 * MS + 800_000, other, k * 5 * MS + 300_000))
    arr.sort()
    steps, pairs = [], []
    for t, which, stamp in arr:
        newest[which] = stamp
        if len(newest) < 2:
            continue
        if not steps and t >= 20 * MS + 500_000:
            # the deadline's step: the other robot's state of 20 ms is
            # still to come, its newest is 5 ms older
            lock.stepped(t, newest["leader"], newest["follower"])
            steps.append(t)
            pairs.append(newest["leader"] - newest["follower"])
            continue
        if steps and lock.ready(t, newest["leader"], newest["follower"]):
            lock.stepped(t, newest["leader"], newest["follower"])
            steps.append(t)
            pairs.append(newest["leader"] - newest["follower"])
    assert abs(pairs[0]) > 4 * MS           # the deadline's pair
    assert np.all(np.abs(pairs[2:]) <= 300_000)
    assert np.all(np.abs(np.diff(steps[2:]) - 50 * MS) <= 1_000)
