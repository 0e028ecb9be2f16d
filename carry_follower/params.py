"""Parameter objects: the one source of truth for every tunable value.

Each group is a frozen dataclass whose fields carry their own description,
unit and valid range (``field(metadata=...)``).  The same metadata is used

* by the core, which validates a whole group at construction and raises
  :class:`ParameterError` naming the parameter, its value and the rule;
* by the ROS nodes, which declare one ROS parameter per field with a
  ``ParameterDescriptor`` built from it (see ``carry_follower.ros.params``);
* by :func:`load_config`, which reads ``config/*.yaml`` in the
  ``ros__parameters`` layout that ``--ros-args --params-file`` takes.

The ROS parameter name of a field is ``<group>.<field>``, e.g.
``robot.mass`` or ``controller.d_min``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping

import yaml

CONSTRAINT_MODES = ("paper", "none", "predictive")
REFERENCE_MODES = ("paper", "feedforward")
SOLVERS = ("osqp", "daqp")
QP_FORMS = ("auto", "condensed", "sparse")


class ParameterError(ValueError):
    """A parameter value breaks its rule; the message names both."""


def _p(description: str, unit: str = "", lo: float | None = None,
       hi: float | None = None, lo_open: bool = False, choices=None,
       runtime: bool = False, length: int | None = None):
    return {
        "description": description,
        "unit": unit,
        "lo": lo,
        "hi": hi,
        "lo_open": lo_open,
        "choices": choices,
        "runtime": runtime,
        "length": length,
    }


def _type_error(name: str, value: Any, f: dataclasses.Field):
    want = type(f.default)
    kind = {bool: "a boolean", int: "an integer", float: "a number",
            str: "a string", tuple: "a list of numbers"}.get(want, want)
    return ParameterError(f"{name} = {value!r}: must be {kind}")


def _check_field(group: str, f: dataclasses.Field, value: Any) -> None:
    meta = f.metadata
    name = f"{group}.{f.name}"
    default = f.default
    # Types first: a YAML '1e-6' is a string, '10.0' a float, 'true' a bool.
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise _type_error(name, value, f)
        return
    if isinstance(default, str):
        if not isinstance(value, str):
            raise _type_error(name, value, f)
    elif isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise _type_error(name, value, f)
    elif isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _type_error(name, value, f)
    if meta.get("choices") is not None:
        if value not in meta["choices"]:
            raise ParameterError(
                f"{name} = {value!r}: must be one of {list(meta['choices'])}")
        return
    if isinstance(value, str):
        return
    values = value if isinstance(value, tuple) else (value,)
    if meta.get("length") is not None and len(values) != meta["length"]:
        raise ParameterError(
            f"{name} = {list(values)!r}: must have exactly {meta['length']} "
            f"values")
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, float)) \
                or not math.isfinite(v):
            raise ParameterError(f"{name} = {value!r}: must be a finite number")
        lo, hi = meta.get("lo"), meta.get("hi")
        if lo is not None:
            if meta.get("lo_open") and not v > lo:
                raise ParameterError(f"{name} = {value!r}: must be > {lo}")
            if not meta.get("lo_open") and not v >= lo:
                raise ParameterError(f"{name} = {value!r}: must be >= {lo}")
        if hi is not None and not v <= hi:
            raise ParameterError(f"{name} = {value!r}: must be <= {hi}")


class _Group:
    """Mixin: per-field validation, flat-dict conversion."""

    GROUP = ""

    def _validate_fields(self) -> None:
        for f in fields(self):
            _check_field(self.GROUP, f, getattr(self, f.name))

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]):
        """Build from ``{field: value}``; unknown keys are an error."""
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise ParameterError(
                f"unknown parameter(s) in group '{cls.GROUP}': "
                + ", ".join(f"{cls.GROUP}.{k}" for k in unknown))
        kwargs = {}
        for k, v in values.items():
            default = known[k].default
            if isinstance(default, float) and isinstance(v, int) \
                    and not isinstance(v, bool):
                v = float(v)
            if isinstance(default, tuple):
                v = tuple(float(x) if isinstance(x, int) else x for x in v)
            kwargs[k] = v
        return cls(**kwargs)

    def to_mapping(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class RobotParams(_Group):
    """Torque-driven differential-drive robot (paper eq. 5, Table I)."""

    GROUP = "robot"

    mass: float = field(default=4.0, metadata=_p(
        "robot mass M (not given in the paper; see docs/paper.md)", "kg", 0.0,
        lo_open=True))
    wheel_inertia: float = field(default=0.005, metadata=_p(
        "wheel inertia I_w (Table I)", "N m s^2/rad", 0.0, lo_open=True))
    yaw_inertia: float = field(default=0.05, metadata=_p(
        "inertia about the rotation centre I_v (Table I)", "N m s^2/rad",
        0.0, lo_open=True))
    half_track: float = field(default=0.1, metadata=_p(
        "distance between a wheel and the rotation centre l (Table I)", "m",
        0.0, lo_open=True))
    viscous_friction: float = field(default=0.05, metadata=_p(
        "viscous friction coefficient c (Table I)", "N m s/rad", 0.0))
    wheel_radius: float = field(default=0.05, metadata=_p(
        "wheel radius r (Table I)", "m", 0.0, lo_open=True))
    torque_min: float = field(default=-1.5, metadata=_p(
        "lowest wheel torque the motor gives (eq. 4 u_min)", "N m"))
    torque_max: float = field(default=1.5, metadata=_p(
        "highest wheel torque the motor gives (eq. 4 u_max)", "N m"))
    v_max: float = field(default=1.0, metadata=_p(
        "largest |v| the robot may reach (motor performance, eq. 15)", "m/s",
        0.0, lo_open=True))
    omega_max: float = field(default=3.0, metadata=_p(
        "largest |omega| the robot may reach (motor performance, eq. 20)",
        "rad/s", 0.0, lo_open=True))

    def __post_init__(self):
        self._validate_fields()
        if not self.torque_min < self.torque_max:
            raise ParameterError(
                f"robot.torque_min = {self.torque_min} and robot.torque_max = "
                f"{self.torque_max}: torque_min must be < torque_max")
        if not self.torque_min <= 0.0 <= self.torque_max:
            raise ParameterError(
                f"robot.torque_min = {self.torque_min}, robot.torque_max = "
                f"{self.torque_max}: zero torque must be within the limits")


#: Upper limit of the band distances [m]: far beyond any carried object, and
#: below where the bounds geometry overflows (a band of 1e300 m gave NaN).
BAND_MAX = 100.0


@dataclass(frozen=True)
class ControllerParams(_Group):
    """The RHC follower: reference law, band, QP (paper eqs. 12-24)."""

    GROUP = "controller"

    ts: float = field(default=0.01, metadata=_p(
        "sample time T_s (not given in the paper; see docs/paper.md)", "s", 0.0,
        lo_open=True))
    horizon: int = field(default=50, metadata=_p(
        "prediction horizon H_p (not given in the paper)", "steps", 1, 200))
    d_des: float = field(default=0.5, metadata=_p(
        "desired leader-follower distance D^d", "m", 0.0, lo_open=True,
        hi=BAND_MAX, runtime=True))
    d_min: float = field(default=0.4, metadata=_p(
        "smallest allowed distance D_min", "m", 0.0, lo_open=True,
        hi=BAND_MAX, runtime=True))
    d_max: float = field(default=0.6, metadata=_p(
        "largest allowed distance D_max", "m", 0.0, lo_open=True,
        hi=BAND_MAX, runtime=True))
    k_rho: float = field(default=1.5, metadata=_p(
        "distance gain K_rho of eq. 12", "1/s"))
    k_alpha: float = field(default=1.5, metadata=_p(
        "bearing gain K_alpha of eq. 13", "1/s"))
    k_phi: float = field(default=-0.3, metadata=_p(
        "heading gain K_phi of eq. 13", "1/s"))
    q_v: float = field(default=100.0, metadata=_p(
        "weight of the v tracking error, Q[0,0]", "", 0.0))
    q_omega: float = field(default=2.0, metadata=_p(
        "weight of the omega tracking error, Q[1,1]", "", 0.0))
    r_right: float = field(default=0.1, metadata=_p(
        "weight of the right wheel torque, R[0,0]", "", 0.0, lo_open=True))
    r_left: float = field(default=0.1, metadata=_p(
        "weight of the left wheel torque, R[1,1]", "", 0.0, lo_open=True))
    constraint_mode: str = field(default="predictive", metadata=_p(
        "distance-band constraints: 'predictive' (the band on the predicted "
        "positions over the horizon), 'paper' (eqs. 14-21) or 'none' "
        "(unconstrained baseline: motor limits only)",
        choices=CONSTRAINT_MODES))
    reference_mode: str = field(default="feedforward", metadata=_p(
        "reference law: 'feedforward' (the leader's motion fed forward) or "
        "'paper' (eqs. 12-13)", choices=REFERENCE_MODES))
    slack_weight_l1: float = field(default=1.0e3, metadata=_p(
        "linear (exact-penalty) weight on bound slack", "", 0.0,
        lo_open=True))
    slack_weight_l2: float = field(default=1.0e2, metadata=_p(
        "quadratic weight on bound slack", "", 0.0, lo_open=True))
    eps_abs: float = field(default=1.0e-6, metadata=_p(
        "OSQP absolute tolerance", "", 0.0, lo_open=True))
    eps_rel: float = field(default=1.0e-6, metadata=_p(
        "OSQP relative tolerance", "", 0.0))
    max_iter: int = field(default=10000, metadata=_p(
        "OSQP iteration limit", "", 1))
    polish: bool = field(default=True, metadata=_p(
        "OSQP solution polishing"))
    solver: str = field(default="daqp", metadata=_p(
        "QP solver: 'osqp' (ADMM, sparse) or 'daqp' (dense dual "
        "active-set); both solve the same problem", choices=SOLVERS))
    qp_form: str = field(default="auto", metadata=_p(
        "QP formulation: 'condensed' (torques only, dense), 'sparse' "
        "(velocities and positions as variables: cost linear in H_p; osqp "
        "only) or 'auto' (condensed for daqp; for osqp, sparse from "
        "H_p >= 20)", choices=QP_FORMS))
    # -- the predictive band (constraint_mode 'predictive') ------------------
    band_points: int = field(default=1, metadata=_p(
        "instants per T_s at which the predicted D is constrained (the last "
        "at the end of each step)", "", 1, 20))
    band_decay: float = field(default=0.4, metadata=_p(
        "decay rate gamma of the barrier condition h(t+T) >= (1-gamma) "
        "h(t) on h = D - D_min and h = D_max - D, per T = gain_period "
        "(1: the band alone)", "", 0.0, 1.0, lo_open=True))
    band_spacing: float = field(default=0.02, metadata=_p(
        "time between the instants at which the predicted D is constrained, "
        "chosen among the band_points-per-T_s prediction instants (the "
        "nearest one at or after each multiple); 0: every prediction "
        "instant", "s", 0.0, 1.0))
    band_geometric_margin: float = field(default=0.002, metadata=_p(
        "tightening of the band for the motion between constraint instants "
        "and the linearization", "m", 0.0, 0.05))
    band_iterations: int = field(default=3, metadata=_p(
        "linearizations per sample at most: after a solve whose plan the "
        "linearization predicts worse than band_relinearize_tol, the rows "
        "are linearized again about the new plan (1: one real-time "
        "iteration)", "", 1, 5))
    band_relinearize_tol: float = field(default=0.001, metadata=_p(
        "linearization error of the predicted positions that triggers "
        "another linearization", "m", 0.0, lo_open=True))
    leader_ramp_s: float = field(default=0.05, metadata=_p(
        "predict the leader's twist changing at the rate seen between the "
        "last two samples for this long, then held (0: twist held)", "s",
        0.0, 1.0))
    leader_intent: bool = field(default=True, metadata=_p(
        "predict the leader executing its command (the one it is given on "
        "leader/cmd_vel, from the time it was sent, at the leader's limits) "
        "instead of its measured twist held or ramped; with no command "
        "heard within the node's intent_timeout, the prediction falls back "
        "to the measured twist (counted)"))
    hedge_speed: float = field(default=0.0, metadata=_p(
        "hedge against the leader's next command: move the distance target "
        "D^d, as little as it takes and within the band, to where a step of "
        "the leader's speed to +-hedge_speed (along its heading, at its "
        "acceleration limit, capped at leader.v_max) is absorbable "
        "(control/hedge.py); 0: off, the target is D^d", "m/s", 0.0, 5.0))
    hedge_margin: float = field(default=0.005, metadata=_p(
        "room kept beyond the least change of D such a step forces "
        "(hedge_speed > 0)", "m", 0.0, 0.1))
    hedge_target: bool = field(default=True, metadata=_p(
        "hedge_speed > 0: move the distance target into the hedged band"))
    hedge_rows: bool = field(default=False, metadata=_p(
        "hedge_speed > 0: the constraint mode enforces the hedged band "
        "instead of the band; the predictive band's rows narrow it per "
        "instant along the prediction (the leader's twist held, the "
        "follower's nominal plan), the others take it as it is now"))
    # -- feed-forward reference (reference_mode 'feedforward') ---------------
    ff_cos_min: float = field(default=0.5, metadata=_p(
        "below this |cos alpha| the radial speed law v cos(alpha) = s fades "
        "out instead of dividing by cos(alpha)", "", 0.05, 1.0))
    ff_phi_axis: bool = field(default=False, metadata=_p(
        "the heading term K_phi phi aligns the follower with the leader's "
        "line of motion (phi modulo pi), not its heading: a leader driving "
        "backward toward the follower does not turn it off the line"))
    # -- offset-free tracking --------------------------------------------------
    disturbance_observer: bool = field(default=True, metadata=_p(
        "estimate the unmodelled acceleration of v and omega and predict "
        "with it (offset-free tracking)"))
    observer_gain: float = field(default=0.5, metadata=_p(
        "gain of the disturbance estimate per gain_period (at another T_s "
        "the per-sample gain that gives the same time constant)", "", 0.0,
        1.0, lo_open=True))
    # -- rate independence and input blocking --------------------------------
    gain_period: float = field(default=0.05, metadata=_p(
        "the period that band_decay and observer_gain are stated for: at "
        "any T_s they mean the same decay per second", "s", 0.0,
        lo_open=True, hi=1.0))
    move_blocks: int = field(default=10, metadata=_p(
        "torque blocks over the horizon (input blocking): the first sample "
        "free, the rest of the horizon split into move_blocks - 1 blocks of "
        "held torques, so the QP's size does not grow with H_p; 0 (or >= "
        "H_p): one torque pair per sample, the full problem", "", 0, 200))

    def __post_init__(self):
        self._validate_fields()
        check_band(self.d_min, self.d_des, self.d_max)


def check_band(d_min: float, d_des: float, d_max: float) -> None:
    """The distance band rule, shared by start-up and run-time changes."""
    if not d_min < d_max:
        raise ParameterError(
            f"controller.d_min = {d_min}, controller.d_max = {d_max}: "
            f"d_min must be < d_max")
    if not d_min <= d_des <= d_max:
        raise ParameterError(
            f"controller.d_des = {d_des}: must lie in [d_min, d_max] = "
            f"[{d_min}, {d_max}]")


@dataclass(frozen=True)
class LeaderParams(_Group):
    """The simulated leader: limits applied to its Twist commands."""

    GROUP = "leader"

    v_max: float = field(default=1.0, metadata=_p(
        "largest |v| the leader executes", "m/s", 0.0, lo_open=True))
    omega_max: float = field(default=2.0, metadata=_p(
        "largest |omega| the leader executes", "rad/s", 0.0, lo_open=True))
    accel_max: float = field(default=10.0, metadata=_p(
        "largest |dv/dt| the leader executes", "m/s^2", 0.0, lo_open=True))
    alpha_max: float = field(default=20.0, metadata=_p(
        "largest |domega/dt| the leader executes", "rad/s^2", 0.0,
        lo_open=True))

    def __post_init__(self):
        self._validate_fields()


@dataclass(frozen=True)
class SimParams(_Group):
    """Closed-loop simulation (plant integration)."""

    GROUP = "sim"

    substeps: int = field(default=2, metadata=_p(
        "integration sub-steps per control period (D is measured at each)",
        "", 1, 10000))

    def __post_init__(self):
        self._validate_fields()


@dataclass(frozen=True)
class InputParams(_Group):
    """Conditioning of the odometry the controller takes (``inputs.py``):
    forward prediction to the control instant, the noise it is told to
    expect (for its filter and band margin)."""

    GROUP = "inputs"

    predict: bool = field(default=True, metadata=_p(
        "predict the newest state of each robot forward to the control "
        "instant (leader: constant-twist arc; follower: the torque model "
        "under the torques applied since)"))
    pose_noise: float = field(default=0.0, metadata=_p(
        "expected standard deviation of the odometry's x and y noise "
        "(0: no filter, no noise margin)", "m", 0.0, 1.0))
    yaw_noise: float = field(default=0.0, metadata=_p(
        "expected standard deviation of the odometry's yaw noise", "rad",
        0.0, 1.0))
    v_noise: float = field(default=0.0, metadata=_p(
        "expected standard deviation of the odometry's v noise", "m/s",
        0.0, 1.0))
    omega_noise: float = field(default=0.0, metadata=_p(
        "expected standard deviation of the odometry's omega noise",
        "rad/s", 0.0, 1.0))
    filter_time: float = field(default=0.05, metadata=_p(
        "time constant of the filter that blends a noisy measurement with "
        "the model's prediction to its stamp (used only for the quantities "
        "with a declared noise)", "s", 0.0))
    margin_sigmas: float = field(default=2.0, metadata=_p(
        "band margin: standard deviations of the filtered distance error",
        "", 0.0))
    leader_accel: float = field(default=10.0, metadata=_p(
        "band margin: unknown leader acceleration assumed over the age of "
        "its newest state (0.5 a age^2)", "m/s^2", 0.0))
    max_margin_fraction: float = field(default=0.15, metadata=_p(
        "the band margin is at most this fraction of the band width",
        "", 0.0, 0.45))

    def __post_init__(self):
        self._validate_fields()


@dataclass(frozen=True)
class GuardParams(_Group):
    """The carry guard on the leader's command (``carry_follower.control.guard``):
    when it stops the leader, and how it slows it down near the band's
    edges.  Times in seconds, so they mean the same at any control rate."""

    GROUP = "guard"

    status_timeout: float = field(default=0.15, metadata=_p(
        "stop the leader when the controller's newest status record is "
        "older than this (its heartbeat; 15 periods at 100 Hz, 3 at 20 Hz)", "s", 0.0,
        lo_open=True))
    state_timeout: float = field(default=0.1, metadata=_p(
        "stop the leader when the newest leader or follower odometry the "
        "guard holds is older than this", "s", 0.0, lo_open=True))
    fallback_time: float = field(default=0.25, metadata=_p(
        "stop the leader when the controller has published torques from "
        "anything but its QP (previous plan, brake) for longer than this",
        "s", 0.0))
    band_margin: float = field(default=0.02, metadata=_p(
        "stop the leader when D (from the two odometries) is outside "
        "[D_min, D_max] by more than this", "m", 0.0))
    release_time: float = field(default=0.2, metadata=_p(
        "after a stop, the pair must be healthy this long before the "
        "human's command passes again", "s", 0.0))
    future_tolerance: float = field(default=0.1, metadata=_p(
        "reject status records and odometry stamped further ahead of the "
        "guard's clock than this", "s", 0.0))
    match_follower: bool = field(default=True, metadata=_p(
        "while the leader is held and both odometries are fresh, the leader "
        "moves with the follower (its radial speed) instead of stopping "
        "dead, so a follower rolling on after its controller died does not "
        "close in below D_min; false: a plain stop"))
    match_gain: float = field(default=1.0, metadata=_p(
        "while matching: rate at which D outside the band's inner half "
        "is brought back", "1/s", 0.0))
    match_speed_max: float = field(default=0.5, metadata=_p(
        "while matching: the largest |v| the guard commands", "m/s", 0.0))
    slowdown: bool = field(default=True, metadata=_p(
        "slow the leader down near the band's edges (measured D and the "
        "controller's predicted D extremes): the part of its speed that "
        "moves D toward the near edge is scaled down"))
    slowdown_predicted: bool = field(default=True, metadata=_p(
        "the slow-down also acts on the controller's predicted D extremes "
        "(two records in a row predicting D beyond an edge)"))
    slowdown_zone: float = field(default=0.015, metadata=_p(
        "width of the slow-down zone inside each edge of the band: at the "
        "zone's inner border the speed is untouched, at the edge it is 0",
        "m", 0.0, lo_open=True))
    slowdown_accel: float = field(default=2.0, metadata=_p(
        "inside the slow-down zone, the leader's commanded speed changes at "
        "most this fast (accelerations and reversals)", "m/s^2", 0.0,
        lo_open=True))

    def __post_init__(self):
        self._validate_fields()


@dataclass(frozen=True)
class WorldParams(_Group):
    """The MuJoCo world (``carry_follower.simulation.world``, the
    ``carry_world`` node): both robots on wheels and casters, and the
    carried load between them.  The robots' own values come from
    ``robot.*``; these are what a physics world adds."""

    GROUP = "world"

    timestep: float = field(default=0.001, metadata=_p(
        "physics time step (an integration sub-step is split into steps "
        "no longer than this)", "s", 0.0, 0.01, lo_open=True))
    wheel_friction: float = field(default=1.0, metadata=_p(
        "wheel-floor sliding friction coefficient (a full-torque start asks "
        "about 0.8 of the floor: below it the wheels slip)", "", 0.0, 5.0,
        lo_open=True))
    load: bool = field(default=True, metadata=_p(
        "the load between the robots (false: two free robots, as for the "
        "open-loop comparison with eq. 5)"))
    load_mass: float = field(default=1.0, metadata=_p(
        "mass of the carried load (0 allowed: then a 1 g load)", "kg", 0.0,
        100.0))
    load_length: float = field(default=0.7, metadata=_p(
        "length of the load's body, for its contact with the floor once "
        "dropped and for the pictures", "m", 0.0, 5.0, lo_open=True))
    carry_height: float = field(default=0.15, metadata=_p(
        "height of the carry points (the ball joints) above the floor",
        "m", 0.0, 1.0, lo_open=True))
    breakaway_force: float = field(default=40.0, metadata=_p(
        "the load is dropped when the force at the slide's end of travel "
        "exceeds this", "N", 0.0, lo_open=True))
    slide_damping: float = field(default=0.0, metadata=_p(
        "viscous damping of the slide inside its travel", "N s/m", 0.0))
    brakes: bool = field(default=True, metadata=_p(
        "a robot whose wheels get no torque command holds them (motor "
        "brakes); false: they roll free"))
    brake_torque: float = field(default=3.0, metadata=_p(
        "largest holding torque of a wheel brake", "N m", 0.0))
    brake_gain: float = field(default=2.0, metadata=_p(
        "wheel brake: torque per wheel rate, up to brake_torque",
        "N m s/rad", 0.0, lo_open=True))
    leader_torque_max: float = field(default=3.0, metadata=_p(
        "the leader's wheel motors: largest |torque| its speed servo gives",
        "N m", 0.0, lo_open=True))
    leader_gain: float = field(default=1.0, metadata=_p(
        "the leader's wheel speed servo: torque per wheel-rate error, on "
        "top of the torque the leader's commanded acceleration needs",
        "N m s/rad", 0.0))

    def __post_init__(self):
        self._validate_fields()


@dataclass(frozen=True)
class Config:
    """Every group together, as one file of ``config/`` holds them."""

    robot: RobotParams = RobotParams()
    controller: ControllerParams = ControllerParams()
    leader: LeaderParams = LeaderParams()
    sim: SimParams = SimParams()
    inputs: InputParams = InputParams()
    guard: GuardParams = GuardParams()
    world: WorldParams = WorldParams()

    GROUPS = {"robot": RobotParams, "controller": ControllerParams,
              "leader": LeaderParams, "sim": SimParams,
              "inputs": InputParams, "guard": GuardParams,
              "world": WorldParams}

    def flat(self) -> dict[str, Any]:
        """``{'robot.mass': 4.0, ...}``: the ROS parameter names and values."""
        out = {}
        for g in self.GROUPS:
            for k, v in getattr(self, g).to_mapping().items():
                out[f"{g}.{k}"] = v
        return out

    def with_overrides(self, flat: Mapping[str, Any]) -> "Config":
        """A copy with ``{'controller.d_min': 0.45, ...}`` applied."""
        per_group: dict[str, dict[str, Any]] = {}
        for key, value in flat.items():
            group, _, name = key.partition(".")
            if group not in self.GROUPS or not name:
                raise ParameterError(f"unknown parameter '{key}'")
            per_group.setdefault(group, {})[name] = value
        changes = {}
        for group, values in per_group.items():
            current = getattr(self, group).to_mapping()
            current.update(values)
            changes[group] = self.GROUPS[group].from_mapping(current)
        return dataclasses.replace(self, **changes)


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = tuple(v) if isinstance(v, list) else v
    return out


#: libyaml's parser where PyYAML was built with it: the same values as
#: ``yaml.safe_load`` (the constructor is the same Python one) at a tenth of
#: the time (22 ms to 2.3 ms for the scenarios and the parameters), which
#: every simulation set-up and every node process paid.
_SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def safe_load(text: str) -> Any:
    """``yaml.safe_load``, with the C parser where available."""
    return yaml.load(text, Loader=_SAFE_LOADER)


def read_params_file(path: str | Path) -> dict[str, Any]:
    """Flat ``{name: value}`` of a ``ros__parameters`` YAML file.

    Entries for every node (``/**``) come first; entries for named nodes
    are merged on top in file order.  Keys outside the core's groups (node
    options such as ``stale_timeout``) are kept: callers pick what they use.
    """
    data = safe_load(Path(path).read_text()) or {}
    if not isinstance(data, Mapping):
        raise ParameterError(f"{path}: not a ros__parameters YAML mapping")
    flat: dict[str, Any] = {}
    ordered = sorted(data.items(), key=lambda kv: kv[0] != "/**")
    for node, body in ordered:
        if not isinstance(body, Mapping) or "ros__parameters" not in body:
            raise ParameterError(
                f"{path}: entry '{node}' has no 'ros__parameters' mapping")
        flat.update(_flatten(body["ros__parameters"] or {}))
    return flat


def load_config(path: str | Path | None = None,
                overrides: Mapping[str, Any] | None = None) -> Config:
    """The core :class:`Config` from a params file (default: the paper's)."""
    path = Path(path) if path is not None else default_config_path()
    flat = {k: v for k, v in read_params_file(path).items()
            if k.partition(".")[0] in Config.GROUPS}
    cfg = Config().with_overrides(flat)
    if overrides:
        cfg = cfg.with_overrides(overrides)
    return cfg


def overlay(name: str) -> dict[str, Any]:
    """The core parameters of ``config/<name>.yaml`` as overrides, e.g.
    ``load_config(overrides=overlay("20hz"))``: the 20 Hz follower."""
    flat = read_params_file(config_dir() / f"{name}.yaml")
    return {k: v for k, v in flat.items()
            if k.partition(".")[0] in Config.GROUPS}


def paper_faithful_overrides() -> dict[str, Any]:
    """The settings that make the controller the paper's method exactly.

    ``config/carry_follower.yaml`` ships the improved modes; these
    overrides put back the paper's (``make reproduce`` and the golden
    regression test use them).
    """
    return {"controller.constraint_mode": "paper",
            "controller.reference_mode": "paper",
            "controller.disturbance_observer": False,
            "controller.solver": "osqp",
            "controller.qp_form": "condensed",
            "controller.move_blocks": 0,
            "controller.hedge_speed": 0.0,
            # the paper's rate and horizon (the values this package chose
            # for them, docs/paper.md), not the 100 Hz default's
            "controller.ts": 0.05,
            "controller.horizon": 10,
            "controller.q_omega": 10.0,
            "controller.leader_intent": False,
            "controller.band_points": 2,
            "controller.band_spacing": 0.0,
            "sim.substeps": 10}


def config_dir() -> Path:
    """``config/`` of the source tree, or ``share/carry_follower/config``."""
    here = Path(__file__).resolve().parent
    candidates = [here.parent / "config"]
    try:
        from ament_index_python.packages import get_package_share_directory
        candidates.append(
            Path(get_package_share_directory("carry_follower")) / "config")
    except Exception:  # not installed in an ament prefix: source tree only
        pass
    for c in candidates:
        if (c / "carry_follower.yaml").is_file():
            return c
    raise FileNotFoundError(
        "carry_follower config directory not found (looked in "
        + ", ".join(str(c) for c in candidates) + ")")


def default_config_path() -> Path:
    return config_dir() / "carry_follower.yaml"
