"""The phase-locked control trigger on a synthetic clock (no ROS)."""

from __future__ import annotations

import numpy as np
import pytest

from carry_follower.control.watchdog import CycleWatchdog, PhaseLockedTrigger

MS = 1_000_000


def _run(arrivals, period_ns=10 * MS, tol=0.2):
    """Feed ``(t, which)`` state arrivals (stamped at arrival); return the
    step instants, the ages of the older state at each step, and the
    watchdog."""
    lock = PhaseLockedTrigger(period_ns, tol)
    wd = CycleWatchdog(period_ns)
    newest = {"leader": None, "follower": None}
    steps, ages = [], []
    for t, which in arrivals:
        newest[which] = t
        if lock.ready(t, newest["leader"], newest["follower"]):
            due = lock.stepped(t, newest["leader"], newest["follower"])
            wd.fire(t, due, None)
            steps.append(t)
            ages.append(t - min(newest.values()))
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
    assert lock.ready(20 * MS, 19 * MS, 15 * MS)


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


def test_bad_settings_are_refused():
    with pytest.raises(ValueError):
        PhaseLockedTrigger(0)
    with pytest.raises(ValueError):
        PhaseLockedTrigger(10, tolerance=1.0)
