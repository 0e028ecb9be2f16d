"""Scenario definitions: leader Twist profiles and initial poses.

The paper's scenarios live in ``config/scenarios.yaml``; a leader drive can
also come from a CSV file with header ``t,v,omega`` (seconds, m/s, rad/s;
each row holds until the next), the format anyone uses to replay a drive.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..params import config_dir, safe_load

#: Profile look-ups treat times within this of a breakpoint as past it, so
#: that a time computed as k*Ts and one read from an integer-nanosecond
#: clock pick the same row.
TIME_TOL = 1e-9

PAPER_LEADER_START = (1.0, 1.0, math.pi / 2.0)
PAPER_FOLLOWER_START = (1.0, 0.5, math.pi / 2.0)

#: The paper's two paths (section V).
PAPER_SCENARIOS = ("straight", "circle")
#: The public hard set (``config/scenarios.yaml`` says why each is there).
HARD_SET = ("straight_90", "stop", "u_turn", "reverse", "s_curve", "spin",
            "start_full_accel")

#: Random leader drives: piecewise-constant commands within the paper's
#: speeds, each held for a random time.
RANDOM_V = (-0.5, 0.5)            # m/s
RANDOM_OMEGA = (-math.pi / 4.0, math.pi / 4.0)   # rad/s
RANDOM_SEGMENT_S = (0.5, 4.0)     # s
RANDOM_DURATION_S = 20.0          # s of driving, then 1 s at rest


@dataclass(frozen=True)
class TwistProfile:
    """Piecewise-constant leader command: row ``i`` holds from ``t[i]``."""

    t: np.ndarray
    v: np.ndarray
    omega: np.ndarray
    end: float  # duration of the drive [s]

    def __post_init__(self):
        if len(self.t) == 0:
            raise ValueError("a twist profile needs at least one row")
        if not (len(self.t) == len(self.v) == len(self.omega)):
            raise ValueError("t, v and omega must have the same length")
        for name, a in (("t", self.t), ("v", self.v), ("omega", self.omega)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"twist profile: non-finite {name}")
        if np.any(np.diff(self.t) <= 0.0):
            raise ValueError("twist profile: times must strictly increase")
        if self.t[0] < 0.0:
            raise ValueError("twist profile: times must be >= 0")

    def at(self, t: float) -> tuple[float, float]:
        """The command in force at time ``t``: zero before the first row and
        from ``end`` on (the drive is over: the leader is told to stop)."""
        i = int(np.searchsorted(self.t, t + TIME_TOL, side="right")) - 1
        if i < 0 or t + TIME_TOL >= self.end:
            return 0.0, 0.0
        return float(self.v[i]), float(self.omega[i])

    @classmethod
    def from_segments(cls, segments) -> "TwistProfile":
        t, v, w = [], [], []
        now = 0.0
        for i, seg in enumerate(segments):
            d = float(seg["duration"])
            if not d > 0.0:
                raise ValueError(f"segment {i}: duration must be > 0")
            t.append(now)
            v.append(float(seg["v"]))
            w.append(float(seg["omega"]))
            now += d
        return cls(np.array(t), np.array(v), np.array(w), end=now)

    @classmethod
    def from_csv(cls, path: str | Path) -> "TwistProfile":
        with open(path, newline="") as fh:
            reader = csv.DictReader(fh)
            cols = [c.strip() for c in (reader.fieldnames or [])]
            if cols[:3] != ["t", "v", "omega"]:
                raise ValueError(
                    f"{path}: header must be 't,v,omega', got {cols}")
            rows = []
            for n, row in enumerate(reader, start=2):
                try:
                    rows.append(tuple(float(row[k]) for k in
                                      reader.fieldnames[:3]))
                except (TypeError, ValueError) as exc:
                    raise ValueError(f"{path}:{n}: {exc}") from None
        if not rows:
            raise ValueError(f"{path}: no rows")
        a = np.array(rows)
        # The last row holds for one more second, as a final command would.
        try:
            return cls(a[:, 0], a[:, 1], a[:, 2], end=float(a[-1, 0]) + 1.0)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None

    def to_csv(self, path: str | Path) -> None:
        with open(path, "w", newline="") as fh:
            fh.write("t,v,omega\n")
            for row in zip(self.t, self.v, self.omega):
                fh.write(",".join(repr(float(x)) for x in row) + "\n")


@dataclass(frozen=True)
class Scenario:
    name: str
    profile: TwistProfile
    leader_start: tuple[float, float, float] = PAPER_LEADER_START
    follower_start: tuple[float, float, float] = PAPER_FOLLOWER_START
    description: str = ""

    @property
    def duration(self) -> float:
        return self.profile.end


def scenario_names(path: str | Path | None = None) -> list[str]:
    return list(_read(path))


def _read(path):
    p = Path(path) if path else config_dir() / "scenarios.yaml"
    return safe_load(p.read_text())


def load_scenario(name: str, path: str | Path | None = None) -> Scenario:
    data = _read(path)
    if name not in data:
        raise ValueError(f"scenario {name!r} unknown; known: {list(data)}")
    s = data[name]
    return Scenario(
        name=name, profile=TwistProfile.from_segments(s["segments"]),
        leader_start=tuple(float(x) for x in s["leader_start"]),
        follower_start=tuple(float(x) for x in s["follower_start"]),
        description=s.get("description", ""))


def csv_scenario(path: str | Path) -> Scenario:
    return Scenario(name=Path(path).stem,
                    profile=TwistProfile.from_csv(path),
                    description=f"leader twist from {path}")


def random_drive(seed: int, duration: float = RANDOM_DURATION_S) -> Scenario:
    """A seeded random leader drive: piecewise-constant ``v`` in
    ``RANDOM_V`` and ``omega`` in ``RANDOM_OMEGA``, each segment held for a
    time drawn from ``RANDOM_SEGMENT_S``, for ``duration`` seconds, then
    1 s at rest.  The leader model's own limits (acceleration) apply as for
    every drive.  The same seed gives the same drive on every machine
    (numpy's PCG64)."""
    seed = int(seed)
    if seed < 0:
        raise ValueError(f"random drive seed {seed}: must be >= 0")
    if not duration > 0.0:
        raise ValueError(f"random drive duration {duration}: must be > 0")
    rng = np.random.default_rng(seed)
    segments, now = [], 0.0
    while now < duration - 1e-9:
        d = min(float(rng.uniform(*RANDOM_SEGMENT_S)), duration - now)
        segments.append({"duration": d, "v": float(rng.uniform(*RANDOM_V)),
                         "omega": float(rng.uniform(*RANDOM_OMEGA))})
        now += d
    segments.append({"duration": 1.0, "v": 0.0, "omega": 0.0})
    return Scenario(
        name=f"random_{seed}", profile=TwistProfile.from_segments(segments),
        description=f"random leader drive, seed {seed}")
