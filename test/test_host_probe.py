"""benchmarks/host_probe.py and bench_realtime's dating of the drive: the
stalls a probe saw, told by the window they fell in (the figures
themselves are no pass/fail)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import bench_realtime  # noqa: E402
import host_probe  # noqa: E402


def test_window_figures_count_only_the_stalls_inside():
    res = {"probe_stalls": [[10.0, 99.0], [20.0, 4.0], [21.0, 6.5],
                            [30.5, 50.0]]}
    w = host_probe.window_figures(res, 20.0, 30.0)
    assert w == {"probe_window_max_ms": 6.5, "probe_window_over_3ms": 2,
                 "probe_window_over_5ms": 1}
    # none inside: a largest stall of 0, not a missing figure
    assert host_probe.window_figures(res, 11.0, 19.0) == {
        "probe_window_max_ms": 0.0, "probe_window_over_3ms": 0,
        "probe_window_over_5ms": 0}
    with pytest.raises(ValueError):
        host_probe.window_figures(res, 30.0, 20.0)


def test_probe_keeps_its_stalls_with_their_instants(tmp_path):
    """A probe that is stopped (SIGSTOP) for 0.2 s holds that stall, dated
    within the pause, and its window figures find it."""
    out = tmp_path / "probe.json"
    proc = subprocess.Popen([sys.executable, str(ROOT / "benchmarks" /
                                                 "host_probe.py"),
                             "--duration", "1.5", "--priority", "0",
                             "--json", str(out)],
                            stdout=subprocess.DEVNULL)
    try:
        time.sleep(0.8)       # start-up, then some wake-ups
        t0 = time.monotonic()
        proc.send_signal(19)  # SIGSTOP
        time.sleep(0.2)
        proc.send_signal(18)  # SIGCONT
        t1 = time.monotonic()
        assert proc.wait(timeout=60) == 0
    finally:
        proc.kill()
    res = json.loads(out.read_text())
    big = [s for s in res["probe_stalls"] if s[1] > 150.0]
    assert big, res["probe_stalls"]
    due, ms = big[0]
    assert t0 - 0.01 <= due <= t1 and ms <= (t1 - t0) * 1e3 + 50.0
    w = host_probe.window_figures(res, t0 - 0.01, t1)
    assert w["probe_window_max_ms"] == ms
    assert host_probe.window_figures(res, t1, t1 + 10.0)[
        "probe_window_max_ms"] < 150.0


def test_run_timed_dates_the_drive_from_the_lines_that_open_and_close_it():
    script = ("import sys, time\n"
              "print('realtime: controller engaged', file=sys.stderr)\n"
              "time.sleep(0.3)\n"
              f"print({bench_realtime.DRIVE_START!r} + ' (straight)', "
              "file=sys.stderr, flush=True)\n"
              "time.sleep(0.5)\n"
              f"print({bench_realtime.DRIVE_END!r} + ' 20 %', "
              "file=sys.stderr, flush=True)\n"
              "time.sleep(0.3)\n"
              "sys.exit(3)\n")
    t0 = time.monotonic()
    res = bench_realtime.run_timed([sys.executable, "-c", script])
    t1 = time.monotonic()
    assert res.returncode == 3
    assert "controller engaged" in res.stderr
    start, end = res.drive
    assert t0 + 0.3 <= start < end <= t1 - 0.3
    assert end - start == pytest.approx(0.5, abs=0.2)
    # a run that never drove has no window
    res = bench_realtime.run_timed([sys.executable, "-c", "pass"])
    assert res.drive is None and res.returncode == 0
