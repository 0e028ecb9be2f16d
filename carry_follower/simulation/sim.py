"""Closed-loop simulation of leader, follower plant and RHC controller.

The leader executes a Twist profile (sampled every control period, as a
Twist source publishing at the control rate would), the follower plant
integrates eq. 5-6 with sub-steps, and the controller runs every ``T_s``
with zero-order hold.  D is measured at every sub-step.

Run headless::

    python -m carry_follower.sim --scenario straight --dmin 0.4 --dmax 0.6 \\
        --summary-json out.json --plots out/
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .faults import (CMD_STREAM, STREAMS, TORQUE_STREAM, Command,
                     DeliveryQueue, FaultChannels, FaultSpec, State,
                     input_overrides, load_faults)
from ..control.geometry import odometry_roundtrip
from ..control.guard import CarryGuard, guard_from_config, parse_status
from ..control.inputs import ROBOTS, InputConditioner
from ..control.leader import LeaderModel
from ..analysis.metrics import summarize, world_summary
from ..control.model import DiffDriveModel, integrate_plant
from ..params import (CONSTRAINT_MODES, Config, ParameterError, RobotParams,
                      load_config, read_params_file)
from .scenarios import Scenario, csv_scenario, load_scenario, random_drive
from ..control import status as st

if TYPE_CHECKING:
    from ..control.controller import StepResult


#: ``follower_sim``'s default ``torque_timeout`` [s]: then zero torque.
TORQUE_TIMEOUT_S = 0.5


@dataclass
class Trace:
    """Everything a run produced, at control rate and at sub-step rate."""

    ts: float
    d_min: float
    d_max: float
    d_des: float
    scenario: str
    constraint_mode: str
    # control rate (N)
    t: list = field(default_factory=list)
    leader_pose: list = field(default_factory=list)
    leader_twist: list = field(default_factory=list)
    follower_pose: list = field(default_factory=list)
    follower_twist: list = field(default_factory=list)
    torque: list = field(default_factory=list)
    distance: list = field(default_factory=list)
    v_ref: list = field(default_factory=list)
    omega_ref: list = field(default_factory=list)
    v_min: list = field(default_factory=list)
    v_max: list = field(default_factory=list)
    omega_min: list = field(default_factory=list)
    omega_max: list = field(default_factory=list)
    slack_max: list = field(default_factory=list)
    d_pred_min: list = field(default_factory=list)
    d_pred_max: list = field(default_factory=list)
    success: list = field(default_factory=list)
    source: list = field(default_factory=list)
    status: list = field(default_factory=list)
    iterations: list = field(default_factory=list)
    solve_time_s: list = field(default_factory=list)
    step_time_s: list = field(default_factory=list)
    # sub-step rate (M)
    t_sub: list = field(default_factory=list)
    leader_xy_sub: list = field(default_factory=list)
    follower_xy_sub: list = field(default_factory=list)
    d_sub: list = field(default_factory=list)
    # input conditioning (runs with faults only)
    band_margin: list = field(default_factory=list)
    discarded_states: list = field(default_factory=list)
    fault_counts: dict = field(default_factory=dict)
    # the carry guard (runs with the guard only): the human's command and
    # the one the leader got, at control rate
    cmd_human: list = field(default_factory=list)
    cmd_sent: list = field(default_factory=list)
    guard_mode: list = field(default_factory=list)
    guard_summary: dict = field(default_factory=dict)
    # the leader's command as intent: control instants it was on and no
    # fresh command was there (the prediction fell back to the seen motion)
    intent_fallbacks: int = -1
    # the MuJoCo world (runs in it only), at sub-step rate: the load's
    # slide travel and end force, held or dropped; and the world's totals
    load_travel: list = field(default_factory=list)
    load_force: list = field(default_factory=list)
    load_attached: list = field(default_factory=list)
    world_stats: dict = field(default_factory=dict)

    def record_step(self, t, lp, lt, fp, ft, res: StepResult) -> None:
        b = res.bounds
        self.t.append(t)
        self.leader_pose.append(np.array(lp))
        self.leader_twist.append(np.array(lt))
        self.follower_pose.append(np.array(fp))
        self.follower_twist.append(np.array(ft))
        self.torque.append(res.torque.copy())
        self.distance.append(res.distance)
        self.v_ref.append(res.reference.v)
        self.omega_ref.append(res.reference.omega)
        self.v_min.append(b.v_min)
        self.v_max.append(b.v_max)
        self.omega_min.append(b.omega_min)
        self.omega_max.append(b.omega_max)
        self.slack_max.append(res.slack_max)
        d = res.d_pred if res.success else np.full(1, math.nan)
        self.d_pred_min.append(float(np.min(d)))
        self.d_pred_max.append(float(np.max(d)))
        self.success.append(res.success)
        self.source.append(res.source)
        self.status.append(res.status)
        self.iterations.append(res.iterations)
        self.solve_time_s.append(res.solve_time_s)
        self.step_time_s.append(res.step_time_s)

    def record_brake(self, t, lp, lt, fp, ft, torque, source: str,
                     distance: float) -> None:
        """A control instant with a stale or missing state: no QP ran."""
        nan = math.nan
        self.t.append(t)
        for name, v, n in (("leader_pose", lp, 3), ("leader_twist", lt, 2),
                           ("follower_pose", fp, 3),
                           ("follower_twist", ft, 2)):
            getattr(self, name).append(np.array(v) if v is not None
                                       else np.full(n, nan))
        self.torque.append(np.array(torque, float))
        self.distance.append(distance)
        for name in ("v_ref", "omega_ref", "v_min", "v_max", "omega_min",
                     "omega_max", "slack_max", "solve_time_s",
                     "step_time_s"):
            getattr(self, name).append(nan)
        self.success.append(True)
        self.source.append(source)
        self.status.append("not run")
        self.iterations.append(0)

    def record_sub(self, t, lxy, fxy) -> None:
        self.t_sub.append(t)
        self.leader_xy_sub.append((float(lxy[0]), float(lxy[1])))
        self.follower_xy_sub.append((float(fxy[0]), float(fxy[1])))
        self.d_sub.append(math.hypot(lxy[0] - fxy[0], lxy[1] - fxy[1]))

    def record_world(self, world) -> None:
        """The load at this sub-step (worlds with a load only)."""
        load = getattr(world, "load", None)
        if load is None:
            return
        st_ = load()
        if st_ is None:
            return
        self.load_travel.append(st_.travel)
        self.load_force.append(st_.force)
        self.load_attached.append(st_.attached)

    def finish_world(self, world) -> None:
        stats = getattr(world, "stats", None)
        if stats is not None:
            self.world_stats = stats()

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self.__dict__.items()
                if isinstance(v, list)}

    def summary(self) -> dict:
        s = summarize(
            self.t_sub, self.d_sub, self.d_min, self.d_max, self.d_des,
            steps=len(self.t),
            solver_failures=int(sum(not ok for ok in self.success)),
            step_times_s=[x for x in self.step_time_s if math.isfinite(x)],
            slack_max=self.slack_max,
            fallbacks=int(sum(src != "qp" for src in self.source)))
        s["scenario"] = self.scenario
        s["constraint_mode"] = self.constraint_mode
        if self.world_stats:
            s.update(world_summary(self.world_stats, self.t_sub, self.d_sub,
                                   self.load_force, self.d_min, self.d_max))
        if self.intent_fallbacks >= 0:
            s["intent_fallbacks"] = int(self.intent_fallbacks)
        if self.band_margin:
            s["band_margin_max"] = float(max(self.band_margin))
            s["discarded_states"] = int(self.discarded_states[-1])
        if self.cmd_human:
            from ..control.guard import removed_fraction
            h, o = np.asarray(self.cmd_human), np.asarray(self.cmd_sent)
            s["guard_removed_v"] = removed_fraction(h[:, 0], o[:, 0], self.ts)
            s["guard_removed_omega"] = removed_fraction(h[:, 1], o[:, 1],
                                                        self.ts)
            s["guard_stopped_steps"] = int(sum(m == "stop"
                                               for m in self.guard_mode))
            s["guard_slowed_steps"] = int(sum(m == "slow"
                                              for m in self.guard_mode))
        return s


#: The worlds a run can drive the robots in: the package's own plant (the
#: leader model and eq. 5) and the MuJoCo world (:mod:`.world`).
WORLDS = ("plant", "mujoco")


class OwnPlant:
    """The package's own plant: the leader model executes its command, the
    follower integrates eq. 5-6 (the model the controller predicts with).

    The interface every world has: :meth:`advance` for one sub-step, then
    ``leader_pose``, ``leader_twist`` and ``follower`` (``[x, y, theta, v,
    omega]``)."""

    def __init__(self, cfg: Config, scenario: Scenario,
                 plant: RobotParams | None = None):
        self.model = DiffDriveModel.from_params(plant or cfg.robot)
        self.leader = LeaderModel.at(cfg.leader, scenario.leader_start)
        self.follower = np.array([*scenario.follower_start, 0.0, 0.0])

    @property
    def leader_pose(self) -> np.ndarray:
        return self.leader.pose

    @property
    def leader_twist(self) -> np.ndarray:
        return self.leader.twist

    def advance(self, cmd, torque, h: float) -> None:
        """``h`` seconds of the leader executing ``cmd`` and the follower
        under ``torque`` (None: no torque command, zero torque)."""
        self.leader.advance(cmd, h, 1)
        self.follower = integrate_plant(
            self.model, self.follower,
            _ZERO_TORQUE if torque is None else torque, h, 1)


_ZERO_TORQUE = np.zeros(2)


def make_world(cfg: Config, scenario: Scenario, world="plant",
               plant: RobotParams | None = None):
    """The world a run drives the robots in (:data:`WORLDS`, or a world
    object already made, e.g. a ``WorldPlant`` that keeps its states)."""
    if not isinstance(world, str):
        return world
    if world == "plant":
        return OwnPlant(cfg, scenario, plant)
    if world == "mujoco":
        if plant is not None:
            raise ParameterError("--plant-params: the MuJoCo world builds "
                                 "its robots from robot.* of the run's "
                                 "parameters; set them there")
        from .world import WorldPlant
        return WorldPlant(cfg, scenario.leader_start, scenario.follower_start)
    raise ParameterError(f"world = {world!r}: must be one of {list(WORLDS)}")


def _start(cfg: Config, scenario: Scenario, duration, plant, world="plant"):
    """What every closed-loop run starts from: the world (the leader and
    follower states), the step counts, the trace, and the control period
    in integer nanoseconds (sub-steps run on that grid, exactly as the
    simulator nodes advance in lockstep, so both give the same numbers)."""
    c = cfg.controller
    w = make_world(cfg, scenario, world, plant)
    duration = scenario.duration if duration is None else float(duration)
    trace = Trace(ts=c.ts, d_min=c.d_min, d_max=c.d_max, d_des=c.d_des,
                  scenario=scenario.name, constraint_mode=c.constraint_mode)
    trace.record_sub(0.0, w.leader_pose, w.follower)
    trace.record_world(w)
    return (w, int(round(duration / c.ts)), cfg.sim.substeps, trace,
            int(round(c.ts * 1e9)))


def guard_status(t_ns: int, source: str, res: StepResult | None, cfg: Config):
    """The status record the controller node publishes at ``t_ns``, as the
    ``carry_guard`` node reads it (through the same encoding)."""
    c = cfg.controller
    engaged = source not in ("stale_zero", "stale_brake")
    rec = {"stamp_s": t_ns * 1e-9, "d_min": c.d_min, "d_des": c.d_des,
           "d_max": c.d_max, "source": st.SOURCE_CODE[source],
           "readiness": st.ENGAGED if engaged else st.WAITING_FOR_FOLLOWER}
    if res is not None and res.success and engaged:
        rec.update(d_pred_min=float(np.min(res.d_pred)),
                   d_pred_max=float(np.max(res.d_pred)))
    return parse_status(st.STATUS_LABEL, st.encode(rec))


def _guarded(guard: CarryGuard | None, trace: Trace, t_ns: int, cmd, lp, lv,
             fp, fv, status) -> tuple:
    """The leader's command for ``t_ns`` through the guard: it holds the
    controller's status of this instant and both robots' odometry stamped
    ``t_ns``, as the node does in lockstep."""
    if guard is None:
        return cmd
    guard.on_state("leader", t_ns, t_ns, *map(float, lp), float(lv),
                   check_future=False)
    guard.on_state("follower", t_ns, t_ns, *map(float, fp), float(fv),
                   check_future=False)
    if status is not None:
        guard.on_status(t_ns, status, check_future=False)
    v, w = float(cmd[0]), float(cmd[1])
    out = guard.command(t_ns, v, w)
    trace.cmd_human.append((v, w))
    trace.cmd_sent.append((out.v, out.omega))
    trace.guard_mode.append(out.mode)
    trace.guard_summary = guard.summary()
    return (out.v, out.omega)


def simulate(cfg: Config, scenario: Scenario, duration: float | None = None,
             plant: RobotParams | None = None, progress=None,
             faults: FaultSpec | None = None, guard: bool = False,
             controller_dies_at: float | None = None,
             intent_delay_s: float = 0.0, world: str = "plant") -> Trace:
    """Run ``scenario`` closed loop.

    ``plant`` lets the simulated robot differ from the controller's model
    (model mismatch); by default both use ``cfg.robot``.  ``faults`` runs
    the states and torques through fault channels (:mod:`.faults`) and the
    controller through the input conditioner (:mod:`.inputs`), as the
    nodes do with a ``fault_relay`` between them.  ``guard`` puts the
    carry guard (:mod:`.guard`, ``cfg.guard``) on the leader's command, as
    ``run_scenario`` does with the ``carry_guard`` node.
    ``controller_dies_at`` [s]: from this control instant on the controller
    is dead (no step, no torque, no status), as after a SIGKILL; the plant
    holds its last torque for ``TORQUE_TIMEOUT_S``, then applies zero.
    With ``controller.leader_intent`` the controller hears the command the
    leader executes (after the guard, with one) as the ``follower_controller``
    node hears ``leader/cmd_vel``: without the guard, the command of each
    control instant before the step of that instant (as the Twist source
    publishes it); with the guard, after the step (the guard's command for
    an instant waits for the controller's status of that instant), so the
    step uses the command of the instant before.  ``intent_delay_s`` delays
    it (shorthand for a ``leader_cmd`` delay in ``faults``): the controller
    then uses it for what it is at its age (:mod:`..control.inputs`).
    ``world``: ``plant`` (the package's own, eq. 5) or ``mujoco`` (both
    robots and the load in MuJoCo, :mod:`.world`).
    """
    if intent_delay_s > 0.0:
        faults = faults or FaultSpec()
        faults = faults.replace(leader_cmd=dataclasses.replace(
            faults.leader_cmd, delay=faults.leader_cmd.delay
            + float(intent_delay_s)))
    if controller_dies_at is not None and faults is None:
        faults = FaultSpec()
    if faults is not None:
        return _simulate_faults(cfg, scenario, duration, plant, progress,
                                faults, guard, controller_dies_at, world)
    # (the controller, and the QP solvers under it, only when a run needs
    # them: the command lines that share this module's options and
    # summaries, run_scenario and analyze_bag, start without them)
    from ..control.controller import FollowerController
    intent = cfg.controller.leader_intent
    gd = guard_from_config(cfg) if guard else None
    ctrl = FollowerController.from_config(cfg)
    c = cfg.controller
    w, n_steps, n_sub, trace, ts_ns = _start(cfg, scenario, duration, plant,
                                             world)
    heard = None        # the command the controller holds (intent)
    if intent:
        trace.intent_fallbacks = 0
    for k in range(n_steps):
        t = k * c.ts
        cmd = scenario.profile.at(t)
        if gd is None:
            heard = np.array(cmd, dtype=float)
        lp = odometry_roundtrip(w.leader_pose)
        fp = odometry_roundtrip(w.follower[:3])
        lt, ft = w.leader_twist.copy(), w.follower[3:].copy()
        if intent and heard is None:
            trace.intent_fallbacks += 1
        res = ctrl.step(lp, lt, fp, ft, heard if intent else None)
        trace.record_step(t, lp, lt, fp, ft, res)
        start = k * ts_ns
        if gd is not None:
            cmd = _guarded(gd, trace, start, cmd, lp, lt[0], fp, ft[0],
                           guard_status(start, res.source, res, cfg))
            heard = np.array(cmd, dtype=float)
        for i in range(n_sub):
            t0 = start + (i * ts_ns) // n_sub
            t1 = start + ((i + 1) * ts_ns) // n_sub
            w.advance(cmd, res.torque, (t1 - t0) * 1e-9)
            trace.record_sub(t1 * 1e-9, w.leader_pose, w.follower)
            trace.record_world(w)
        if progress is not None:
            progress(k, n_steps, t, res)
    trace.finish_world(w)
    return trace


def _simulate_faults(cfg: Config, scenario: Scenario, duration, plant,
                     progress, faults: FaultSpec, guard: bool = False,
                     controller_dies_at: float | None = None,
                     world: str = "plant") -> Trace:
    """:func:`simulate` with faults: what the simulator nodes publish at
    each sub-step goes through the channels, and the leader's command
    through its own (``leader_cmd``, stamped with the instant the leader
    began executing it); the controller steps at every control instant on
    what was delivered by then."""
    from ..control.controller import FollowerController
    ctrl = FollowerController.from_config(cfg)
    cond = InputConditioner.from_config(cfg)
    chans = FaultChannels(faults)
    queues = {s: DeliveryQueue() for s in STREAMS}
    c = cfg.controller
    plant_params = plant or cfg.robot
    w, n_steps, n_sub, trace, ts_ns = _start(cfg, scenario, duration, plant,
                                             world)
    timeout_ns = int(round(TORQUE_TIMEOUT_S * 1e9))
    plant_u = np.zeros(2)
    plant_u_ns: int | None = None
    gd = guard_from_config(cfg) if guard else None
    dead_ns = None if controller_dies_at is None else \
        int(round(controller_dies_at * 1e9))
    intent = cfg.controller.leader_intent

    def send_command(t_ns: int, cmd) -> None:
        if intent:
            queues[CMD_STREAM].push(chans[CMD_STREAM].send(
                t_ns, Command(t_ns, np.array(cmd, dtype=float))))

    def publish_states(t_ns: int) -> None:
        for which, pose, twist in (("leader", w.leader_pose,
                                    w.leader_twist),
                                   ("follower", w.follower[:3],
                                    w.follower[3:])):
            stream = f"{which}_odom"
            msg = State(t_ns, odometry_roundtrip(pose),
                        np.array(twist, dtype=float))
            queues[stream].push(chans[stream].send(t_ns, msg, t_ns))

    publish_states(0)
    for k in range(n_steps):
        t = k * c.ts
        t_ns = k * ts_ns
        cmd = scenario.profile.at(t)
        if gd is None:
            send_command(t_ns, cmd)
        for which in ROBOTS:
            for _, m in queues[f"{which}_odom"].pop_due(t_ns):
                deliver_state(cond, which, m)
        for _, m in queues[CMD_STREAM].pop_due(t_ns):
            cond.command(m.stamp_ns, m.cmd)
        dead = dead_ns is not None and t_ns >= dead_ns
        if dead:
            # The controller is gone: no step, no torque, no status.
            dec = None
            trace.record_brake(t, None, None, None, None, np.zeros(2),
                               "controller_dead", trace.d_sub[-1])
            trace.band_margin.append(0.0)
        else:
            dec = cond.decide(ctrl, t_ns)
            if dec.result is not None:
                trace.record_step(t, dec.leader[0], dec.leader[1],
                                  dec.follower[0], dec.follower[1],
                                  dec.result)
            else:
                fol = dec.follower or (None, None)
                trace.record_brake(t, None, None, fol[0], fol[1],
                                   dec.torque, dec.source, trace.d_sub[-1])
            trace.band_margin.append(dec.margin)
            queues[TORQUE_STREAM].push(
                chans[TORQUE_STREAM].send(t_ns, dec.torque.copy()))
        trace.discarded_states.append(cond.discarded_total)
        for _, u in queues[TORQUE_STREAM].pop_due(t_ns):
            plant_u, plant_u_ns = u, t_ns
        if gd is not None:
            # The guard reads the simulators' own odometry, not the
            # controller's faulted copies.
            cmd = _guarded(gd, trace, t_ns, cmd,
                           odometry_roundtrip(w.leader_pose),
                           w.leader_twist[0],
                           odometry_roundtrip(w.follower[:3]), w.follower[3],
                           None if dead else
                           guard_status(t_ns, dec.source, dec.result, cfg))
            send_command(t_ns, cmd)
        start = k * ts_ns
        for i in range(n_sub):
            t0 = start + (i * ts_ns) // n_sub
            t1 = start + ((i + 1) * ts_ns) // n_sub
            if plant_u_ns is None or t0 - plant_u_ns > timeout_ns:
                u = None    # no torque command: zero (world: the brakes)
            else:
                u = np.clip(plant_u, plant_params.torque_min,
                            plant_params.torque_max)
            w.advance(cmd, u, (t1 - t0) * 1e-9)
            trace.record_sub(t1 * 1e-9, w.leader_pose, w.follower)
            trace.record_world(w)
            publish_states(t1)
        if progress is not None and dec is not None \
                and dec.result is not None:
            progress(k, n_steps, t, dec.result)
    trace.fault_counts = chans.counts()
    if intent:
        trace.intent_fallbacks = cond.intent_fallbacks
    trace.finish_world(w)
    return trace


def deliver_state(cond: InputConditioner, which: str, msg: State) -> bool:
    """Hand a delivered state to the conditioner as the controller node
    receives it: a perturbed pose went through a quaternion once more."""
    pose = odometry_roundtrip(msg.pose) if msg.perturbed else msg.pose
    return cond.ingest(which, msg.stamp_ns, pose, msg.twist)


def _progress_printer(stream=sys.stderr, every_s: float = 2.0):
    state = {"next": 0.0}

    def cb(k, n, t, res):
        if t + 1e-9 >= state["next"] or k == n - 1:
            state["next"] += every_s
            print(f"  t={t:6.2f}s  step {k + 1}/{n}  D={res.distance:.3f} m"
                  f"  solver={res.status}", file=stream)
    return cb


def build_arg_parser(prog=None, description=None) -> argparse.ArgumentParser:
    """Options shared by the simulator and the orchestrator."""
    ap = argparse.ArgumentParser(prog=prog, description=description)
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--scenario", default="straight",
                     help="scenario name from config/scenarios.yaml "
                          "(straight, circle)")
    src.add_argument("--leader-twist", metavar="FILE.csv",
                     help="leader drive as CSV with header t,v,omega")
    src.add_argument("--random-drive", metavar="SEED", type=int,
                     help="a seeded random leader drive (piecewise-constant "
                          "v in [-0.5, 0.5] m/s, omega in [-pi/4, pi/4] "
                          "rad/s, segments 0.5-4 s)")
    ap.add_argument("--dmin", type=float, help="D_min [m]")
    ap.add_argument("--dmax", type=float, help="D_max [m]")
    ap.add_argument("--ddes", type=float, help="D^d [m]")
    ap.add_argument("--duration", type=float, help="run length [s]")
    ap.add_argument("--params-file", metavar="YAML",
                    help="ros__parameters file (default: "
                         "config/carry_follower.yaml)")
    ap.add_argument("--plant-params", metavar="YAML",
                    help="ros__parameters file whose robot.* keys make the "
                         "simulated plant differ from the controller's "
                         "model (model mismatch); other keys are ignored")
    ap.add_argument("--constraint-mode", choices=list(CONSTRAINT_MODES),
                    help="'none' is the unconstrained baseline")
    ap.add_argument("--baseline", action="store_true",
                    help="shorthand for --constraint-mode none")
    ap.add_argument("--faults", metavar="FILE.yaml",
                    help="inject faults on the state and torque streams "
                         "(see carry_follower/simulation/faults.py); the spec's noise "
                         "is declared to the controller (inputs.*)")
    ap.add_argument("--undeclared-noise", action="store_true",
                    help="with --faults: do not declare the noise to the "
                         "controller (no filter, no noise margin)")
    ap.add_argument("--no-guard", action="store_true",
                    help="no carry guard on the leader's command (the "
                         "leader obeys the drive whatever the follower "
                         "does; see docs/carry_guard.md)")
    ap.add_argument("--slowdown", choices=["on", "off"],
                    help="the guard's slow-down near the band's edges "
                         "(default: guard.slowdown of the parameters)")
    ap.add_argument("--world", choices=list(WORLDS), default="plant",
                    help="where the robots move: 'plant', the package's "
                         "own (eq. 5); 'mujoco', both robots and the load "
                         "in MuJoCo (docs/world.md; needs the mujoco "
                         "package, which make setup installs)")
    ap.add_argument("--summary-json", metavar="PATH",
                    help="write the run summary as JSON")
    ap.add_argument("--plots", metavar="DIR", help="write PNG plots here")
    ap.add_argument("--quiet", action="store_true", help="no progress")
    return ap


def config_from_args(args) -> Config:
    over = {}
    if args.dmin is not None:
        over["controller.d_min"] = args.dmin
    if args.dmax is not None:
        over["controller.d_max"] = args.dmax
    if args.ddes is not None:
        over["controller.d_des"] = args.ddes
    mode = "none" if args.baseline else args.constraint_mode
    if mode is not None:
        over["controller.constraint_mode"] = mode
    if getattr(args, "slowdown", None) is not None:
        over["guard.slowdown"] = args.slowdown == "on"
    spec = faults_from_args(args)
    if spec is not None and not getattr(args, "undeclared_noise", False):
        declared = {k: v for k, v in input_overrides(spec).items() if v}
        over = {**declared, **over}
    return load_config(args.params_file, over)


def faults_from_args(args) -> FaultSpec | None:
    """The ``--faults`` spec (validated), or None."""
    path = getattr(args, "faults", None)
    return load_faults(path) if path else None


def scenario_from_args(args) -> Scenario:
    if args.leader_twist:
        return csv_scenario(args.leader_twist)
    if getattr(args, "random_drive", None) is not None:
        return random_drive(args.random_drive)
    return load_scenario(args.scenario)


def plant_from_args(args, cfg: Config) -> RobotParams | None:
    """The plant's parameters when ``--plant-params`` differs from the
    controller's model, else ``None`` (the plant is the model)."""
    if not getattr(args, "plant_params", None):
        return None
    return plant_params_from_file(args.plant_params, cfg.robot)


def plant_params_from_file(path, model: RobotParams) -> RobotParams:
    """``model`` with the ``robot.*`` keys of ``path`` applied."""
    flat = read_params_file(path)
    robot = {k.partition(".")[2]: v for k, v in flat.items()
             if k.startswith("robot.")}
    if not robot:
        raise ParameterError(f"{path}: no robot.* parameters for the plant")
    values = model.to_mapping()
    values.update(robot)
    return RobotParams.from_mapping(values)


def print_summary(summary: dict, stream=None) -> None:
    stream = stream or sys.stdout
    width = max(len(k) for k in summary)
    for k, v in summary.items():
        if isinstance(v, float):
            v = f"{v:.6g}"
        print(f"  {k:<{width}}  {v}", file=stream)


def print_fault_counts(counts: dict, stream=None) -> None:
    stream = stream or sys.stdout
    for name, c in counts.items():
        if c["sent"]:
            print(f"  faults {name}: " + ", ".join(
                f"{k} {v}" for k, v in c.items()), file=stream)


def main(argv=None) -> int:
    args = build_arg_parser(
        "python -m carry_follower.sim",
        "Closed-loop simulation of the RHC follower (no ROS).").parse_args(
        argv)
    try:
        cfg = config_from_args(args)
        scenario = scenario_from_args(args)
        plant = plant_from_args(args, cfg)
        faults = faults_from_args(args)
        if args.plots:
            from ..analysis.plotting import check_dpi_env
            check_dpi_env()
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        trace = simulate(cfg, scenario, args.duration, plant=plant,
                         progress=None if args.quiet else _progress_printer(),
                         faults=faults, guard=not args.no_guard,
                         world=args.world)
    except (ParameterError, ImportError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    summary = trace.summary()
    print(f"scenario {scenario.name}, band [{cfg.controller.d_min}, "
          f"{cfg.controller.d_max}], constraints "
          f"{cfg.controller.constraint_mode}"
          + (f", faults {args.faults}" if faults else "")
          + (", no guard" if args.no_guard else "")
          + (f", world {args.world}" if args.world != "plant" else "") + ":")
    print_summary(summary)
    if faults is not None:
        print_fault_counts(trace.fault_counts)
    if args.summary_json:
        Path(args.summary_json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.summary_json).write_text(json.dumps(summary, indent=2))
    if args.plots:
        from ..analysis.plotting import plot_trace
        for p in plot_trace(trace.arrays(), trace.summary(), args.plots,
                            prefix=f"{scenario.name}_"):
            print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
