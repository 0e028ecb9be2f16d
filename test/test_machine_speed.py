"""benchmarks/machine_speed.py: the machine's speed, sampled beside other
work (the figures themselves are no pass/fail)."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "machine_speed.py"
sys.path.insert(0, str(SCRIPT.parent))
import machine_speed  # noqa: E402


def test_summary_of_known_samples():
    line = machine_speed.summarize([0.020, 0.040, 0.025])
    assert line == ("machine speed: the reference work took a median of "
                    "25.0 ms of CPU (fastest 20.0 ms, slowest 40.0 ms; "
                    "3 samples)")
    assert machine_speed.summarize([]) == "machine speed: no sample"


def test_watch_logs_samples_until_terminated_and_the_summary_reads_them(
        tmp_path):
    log = tmp_path / "speed.txt"
    proc = subprocess.Popen([sys.executable, str(SCRIPT), "--every", "0.1",
                             "--log", str(log)])
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and (
                not log.exists() or len(log.read_text().split()) < 2):
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    finally:
        proc.kill()
    samples = machine_speed.read_log(str(log))
    assert len(samples) >= 2 and all(0 < s < 10 for s in samples)
    res = subprocess.run([sys.executable, str(SCRIPT), "--summary",
                          str(log)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    m = re.fullmatch(r"machine speed: the reference work took a median of "
                     r"([\d.]+) ms of CPU \(fastest ([\d.]+) ms, slowest "
                     r"([\d.]+) ms; (\d+) samples\)\n", res.stdout)
    assert m, res.stdout
    assert float(m[2]) <= float(m[1]) <= float(m[3])
    assert int(m[4]) == len(samples)
    assert float(m[2]) == pytest.approx(1e3 * min(samples), abs=0.06)
    assert float(m[3]) == pytest.approx(1e3 * max(samples), abs=0.06)


@pytest.mark.parametrize("argv, err", [
    (["--runs", "0"], "--runs must be at least 1"),
    (["--every", "5"], "--every needs a positive period and --log"),
    (["--every", "0", "--log", "x"], "--every needs a positive period"),
])
def test_bad_arguments_are_usage_errors(argv, err, capsys):
    with pytest.raises(SystemExit) as exc:
        machine_speed.main(argv)
    assert exc.value.code == 2
    assert err in capsys.readouterr().err


def test_unreadable_log_exits_1(tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("0.02\nnot a number\n")
    assert machine_speed.main(["--summary", str(bad)]) == 1
    assert machine_speed.main(["--summary", str(tmp_path / "none")]) == 1
    assert "cannot read" in capsys.readouterr().err

