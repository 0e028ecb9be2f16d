"""Faults on the streams between the robots and the controller (ROS-free).

A :class:`FaultSpec` says what happens to each stream:

* ``leader_odom`` and ``follower_odom`` (states into the controller):
  publishing-rate reduction, drop, fixed and random delay, reorder,
  duplicate, Gaussian pose and twist noise, a constant bias;
* ``wheel_torques`` (commands into the plant): drop and delay;
* ``leader_cmd`` (the leader's command, heard by the controller as its
  intent): publishing-rate reduction, drop, fixed and random delay,
  reorder, duplicate, Gaussian noise and a constant bias on [v, omega].

A :class:`Channel` applies one stream's faults: it takes ``(send time,
message)`` and yields ``(delivery time, message)`` pairs.  It is seeded and
deterministic: the same messages sent in the same order give the same
deliveries, whoever sends them.  The core simulator
(:func:`carry_follower.simulation.sim.simulate`) and the ``fault_relay`` node use the
same channels, so the two still agree under faults.

Spec file (YAML; every key optional, unknown keys are an error)::

    seed: 1
    leader_odom:
      rate: 20.0            # Hz; 0 = pass every state
      rate_offset: 0.025    # s, phase of the thinned rate
      drop: 0.1             # probability per message
      delay: 0.05           # s, fixed
      delay_jitter: 0.0     # s, uniform in [0, delay_jitter] on top
      reorder: 0.0          # probability a message is swapped with the next
      duplicate: 0.0        # probability a message is delivered twice
      pose_noise: 0.005     # m, std of x and y noise
      yaw_noise: 0.01       # rad
      v_noise: 0.0          # m/s
      omega_noise: 0.0      # rad/s
      pose_bias: [0, 0, 0]  # m, m, rad
      twist_bias: [0, 0]    # m/s, rad/s
    follower_odom: {...}
    wheel_torques:
      drop: 0.0
      delay: 0.0            # s (the plant applies it from the next tick)
    leader_cmd:
      drop: 0.1
      delay: 0.05           # s: the command as late as the odometry
      v_noise: 0.0          # m/s
      omega_noise: 0.0      # rad/s
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import yaml

from ..params import safe_load

#: Stream names, in the order their random generators are derived.
STATE_STREAMS = ("leader_odom", "follower_odom")
TORQUE_STREAM = "wheel_torques"
#: The leader's command on its way to the controller (intent).  Last, so
#: that adding it left the other streams' random generators unchanged.
CMD_STREAM = "leader_cmd"
STREAMS = STATE_STREAMS + (TORQUE_STREAM, CMD_STREAM)


class FaultSpecError(ValueError):
    """A fault spec value breaks its rule; the message names both."""


def _f(description: str, unit: str = "", lo: float = 0.0,
       hi: float | None = None, length: int | None = None):
    return {"description": description, "unit": unit, "lo": lo, "hi": hi,
            "length": length}


@dataclass(frozen=True)
class StreamFaults:
    """The faults of one stream (all zero: the stream is untouched)."""

    rate: float = field(default=0.0, metadata=_f(
        "publishing rate the stream is thinned to (the first message of "
        "each 1/rate period passes); 0 passes every message", "Hz"))
    rate_offset: float = field(default=0.0, metadata=_f(
        "phase of the thinned rate: periods start at rate_offset + n/rate "
        "(a sensor not synchronized with the control instants)", "s", 0.0,
        10.0))
    drop: float = field(default=0.0, metadata=_f(
        "probability a message is lost", "", 0.0, 1.0))
    delay: float = field(default=0.0, metadata=_f(
        "fixed transport delay", "s", 0.0, 10.0))
    delay_jitter: float = field(default=0.0, metadata=_f(
        "random extra delay, uniform in [0, delay_jitter]", "s", 0.0, 10.0))
    reorder: float = field(default=0.0, metadata=_f(
        "probability a message is held and delivered after the next one",
        "", 0.0, 1.0))
    duplicate: float = field(default=0.0, metadata=_f(
        "probability a message is delivered twice", "", 0.0, 1.0))
    pose_noise: float = field(default=0.0, metadata=_f(
        "standard deviation of the Gaussian noise on x and y", "m", 0.0, 1.0))
    yaw_noise: float = field(default=0.0, metadata=_f(
        "standard deviation of the Gaussian noise on the yaw", "rad", 0.0,
        1.0))
    v_noise: float = field(default=0.0, metadata=_f(
        "standard deviation of the Gaussian noise on v", "m/s", 0.0, 1.0))
    omega_noise: float = field(default=0.0, metadata=_f(
        "standard deviation of the Gaussian noise on omega", "rad/s", 0.0,
        1.0))
    pose_bias: tuple = field(default=(0.0, 0.0, 0.0), metadata=_f(
        "constant offset added to [x, y, yaw]", "m, m, rad", None, None, 3))
    twist_bias: tuple = field(default=(0.0, 0.0), metadata=_f(
        "constant offset added to [v, omega]", "m/s, rad/s", None, None, 2))

    @property
    def perturbs(self) -> bool:
        """Whether message contents change (noise or bias)."""
        return bool(self.pose_noise or self.yaw_noise or self.v_noise
                    or self.omega_noise or any(self.pose_bias)
                    or any(self.twist_bias))

    @property
    def active(self) -> bool:
        return self != StreamFaults()


#: The keys a torque stream takes.
TORQUE_KEYS = ("drop", "delay")
#: The keys the command stream takes (a command has no pose).
CMD_KEYS = ("rate", "rate_offset", "drop", "delay", "delay_jitter",
            "reorder", "duplicate", "v_noise", "omega_noise", "twist_bias")


@dataclass(frozen=True)
class FaultSpec:
    seed: int = 0
    leader_odom: StreamFaults = StreamFaults()
    follower_odom: StreamFaults = StreamFaults()
    wheel_torques: StreamFaults = StreamFaults()
    leader_cmd: StreamFaults = StreamFaults()

    @property
    def active(self) -> bool:
        return any(getattr(self, s).active for s in STREAMS)

    def stream(self, name: str) -> StreamFaults:
        return getattr(self, name)

    def to_mapping(self) -> dict:
        out: dict[str, Any] = {"seed": self.seed}
        for s in STREAMS:
            sf = getattr(self, s)
            d = {}
            for f in fields(StreamFaults):
                v = getattr(sf, f.name)
                if v != f.default:
                    d[f.name] = list(v) if isinstance(v, tuple) else v
            if d:
                out[s] = d
        return out

    def replace(self, **changes) -> "FaultSpec":
        import dataclasses
        return dataclasses.replace(self, **changes)


def _number(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) \
            or not math.isfinite(value):
        raise FaultSpecError(f"{key} = {value!r}: must be a finite number")
    return float(value)


def _stream_from_mapping(stream: str, body: Any) -> StreamFaults:
    if body is None:
        return StreamFaults()
    if not isinstance(body, Mapping):
        raise FaultSpecError(f"{stream} = {body!r}: must be a mapping of "
                             f"fault names to values")
    known = {f.name: f for f in fields(StreamFaults)}
    allowed = {TORQUE_STREAM: TORQUE_KEYS, CMD_STREAM: CMD_KEYS}.get(
        stream, tuple(known))
    kwargs = {}
    for k, v in body.items():
        key = f"{stream}.{k}"
        if k not in allowed:
            raise FaultSpecError(
                f"{key}: unknown fault for this stream; known: "
                + ", ".join(allowed))
        meta = known[k].metadata
        if meta["length"] is not None:
            if not isinstance(v, (list, tuple)) or len(v) != meta["length"]:
                raise FaultSpecError(f"{key} = {v!r}: must be a list of "
                                     f"{meta['length']} numbers")
            kwargs[k] = tuple(_number(key, x) for x in v)
            continue
        x = _number(key, v)
        if meta["lo"] is not None and x < meta["lo"]:
            raise FaultSpecError(f"{key} = {v!r}: must be >= {meta['lo']}")
        if meta["hi"] is not None and x > meta["hi"]:
            raise FaultSpecError(f"{key} = {v!r}: must be <= {meta['hi']}")
        kwargs[k] = x
    return StreamFaults(**kwargs)


def spec_from_mapping(data: Any) -> FaultSpec:
    """A validated :class:`FaultSpec` from a parsed YAML mapping."""
    if data is None:
        return FaultSpec()
    if not isinstance(data, Mapping):
        raise FaultSpecError(f"fault spec: {data!r} is not a mapping")
    unknown = sorted(set(data) - {"seed", *STREAMS})
    if unknown:
        raise FaultSpecError(
            f"{unknown[0]}: unknown key; known: seed, " + ", ".join(STREAMS))
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise FaultSpecError(f"seed = {seed!r}: must be an integer >= 0")
    return FaultSpec(seed=seed, **{
        s: _stream_from_mapping(s, data.get(s)) for s in STREAMS})


def load_faults(path: str | Path) -> FaultSpec:
    """Read and validate a fault spec file; errors name the file."""
    try:
        data = safe_load(Path(path).read_text())
    except yaml.YAMLError as exc:
        raise FaultSpecError(f"{path}: not valid YAML: {exc}") from None
    try:
        return spec_from_mapping(data)
    except FaultSpecError as exc:
        raise FaultSpecError(f"{path}: {exc}") from None


def input_overrides(spec: FaultSpec) -> dict[str, float]:
    """``inputs.*`` parameters that declare the spec's noise to the
    controller (what a deployment would configure from its sensor data
    sheet); it needs them for its filter and band margin."""
    lo, fo = spec.leader_odom, spec.follower_odom
    return {
        "inputs.pose_noise": max(lo.pose_noise, fo.pose_noise),
        "inputs.yaw_noise": max(lo.yaw_noise, fo.yaw_noise),
        "inputs.v_noise": max(lo.v_noise, fo.v_noise),
        "inputs.omega_noise": max(lo.omega_noise, fo.omega_noise),
    }


# -- channels -------------------------------------------------------------------

@dataclass
class State:
    """An odometry state as the controller takes it."""

    stamp_ns: int
    pose: np.ndarray | None   # [x, y, yaw]; None: unreadable, passed on
    twist: np.ndarray | None  # [v, omega]
    perturbed: bool = False
    raw: object = None        # the message it came from (relay)


@dataclass
class Command:
    """The leader's command as the controller hears it: ``[v, omega]``
    and the time it was sent (when the leader began executing it)."""

    stamp_ns: int
    cmd: np.ndarray           # [v, omega]
    perturbed: bool = False
    raw: object = None        # the message it came from (relay)


class Channel:
    """One stream's faults: ``send(t_ns, msg)`` returns the deliveries
    ``[(deliver_ns, msg), ...]`` it causes (possibly none, possibly a
    message held back earlier).

    The random draws per message are fixed in number (four uniforms, five
    normals), so that one fault's outcome never shifts another's.  For a
    state stream ``msg`` is a :class:`State` and ``stamp_ns`` decides the
    rate reduction; noise and bias are applied by :meth:`perturb`.
    """

    def __init__(self, faults: StreamFaults, seed: int, stream: str):
        self.faults = faults
        self.stream = stream
        self.rng = np.random.default_rng([seed, STREAMS.index(stream)])
        self.period_ns = (int(round(1e9 / faults.rate)) if faults.rate > 0
                          else 0)
        self.offset_ns = int(round(faults.rate_offset * 1e9))
        self._next_ns = self.offset_ns
        self._held = None      # a message waiting to be reordered
        self.sent = 0
        self.thinned = 0
        self.dropped = 0
        self.duplicated = 0
        self.reordered = 0

    @property
    def holding(self) -> bool:
        """A reordered message waits for the next one."""
        return self._held is not None

    def _passes_rate(self, stamp_ns: int) -> bool:
        if not self.period_ns:
            return True
        if stamp_ns < self._next_ns:
            return False
        off = self.offset_ns
        self._next_ns = ((stamp_ns - off) // self.period_ns + 1) \
            * self.period_ns + off
        return True

    def send(self, t_ns: int, msg, stamp_ns: int | None = None) -> list:
        """Deliveries caused by sending ``msg`` at ``t_ns``."""
        f = self.faults
        self.sent += 1
        if not self._passes_rate(t_ns if stamp_ns is None else stamp_ns):
            self.thinned += 1
            return []
        u = self.rng.random(4)
        noise = self.rng.standard_normal(5)
        if u[0] < f.drop:
            self.dropped += 1
            return []
        delay_ns = int(round((f.delay + f.delay_jitter * u[1]) * 1e9))
        msg = self.perturb(msg, noise)
        out = [(t_ns + delay_ns, msg)]
        if u[3] < f.duplicate:
            self.duplicated += 1
            out.append((t_ns + delay_ns, msg))
        if self._held is not None:
            # The held message goes right after this one.
            held, self._held = self._held, None
            return out + [(out[0][0], held)]
        if u[2] < f.reorder:
            self.reordered += 1
            self._held = msg
            return []
        return out

    def perturb(self, msg, noise: np.ndarray):
        f = self.faults
        if isinstance(msg, Command):
            if not (f.v_noise or f.omega_noise or any(f.twist_bias)):
                return msg
            cmd = msg.cmd + np.array(f.twist_bias) + noise[3:] * np.array(
                [f.v_noise, f.omega_noise])
            return Command(msg.stamp_ns, cmd, True, msg.raw)
        if not isinstance(msg, State) or not f.perturbs or msg.pose is None:
            return msg
        pose = msg.pose + np.array(f.pose_bias) + noise[:3] * np.array(
            [f.pose_noise, f.pose_noise, f.yaw_noise])
        twist = msg.twist + np.array(f.twist_bias) + noise[3:] * np.array(
            [f.v_noise, f.omega_noise])
        return State(msg.stamp_ns, pose, twist, True, msg.raw)


class FaultChannels:
    """The channels of a spec, one per stream."""

    def __init__(self, spec: FaultSpec):
        self.spec = spec
        self.channels = {s: Channel(spec.stream(s), spec.seed, s)
                         for s in STREAMS}

    def __getitem__(self, stream: str) -> Channel:
        return self.channels[stream]

    def counts(self) -> dict[str, dict[str, int]]:
        return {s: {"sent": c.sent, "thinned": c.thinned,
                    "dropped": c.dropped, "duplicated": c.duplicated,
                    "reordered": c.reordered}
                for s, c in self.channels.items()}


class DeliveryQueue:
    """Messages in flight, released in (delivery time, send order)."""

    def __init__(self):
        self._items: list = []
        self._seq = 0

    def push(self, deliveries) -> None:
        import heapq
        for t, m in deliveries:
            heapq.heappush(self._items, (t, self._seq, m))
            self._seq += 1

    def pop_due(self, t_ns: int) -> list:
        import heapq
        out = []
        while self._items and self._items[0][0] <= t_ns:
            t, _, m = heapq.heappop(self._items)
            out.append((t, m))
        return out

    def __len__(self) -> int:
        return len(self._items)

    def next_due(self) -> int | None:
        return self._items[0][0] if self._items else None
