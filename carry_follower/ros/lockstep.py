"""Deterministic lockstep simulation of the real nodes in one process.

The nodes are the same classes ``ros2 run`` starts; here they are composed
in one executor on simulated time.  A small clock node publishes ``/clock``
and sequences each control period over the real topics:

1. ``/clock`` = ``t_k``: the leader and follower simulators integrate
   ``[t_{k-1}, t_k]`` in sub-steps and publish their states at every
   sub-step (stamped with exact simulated times);
2. the controller, triggered by the two states stamped ``t_k``, runs one
   step and publishes torques (and its status);
3. the Twist source publishes the leader command for ``t_k`` (with the
   carry guard, on ``leader/cmd_vel_in``, once the guard holds the
   controller's status and both states of ``t_k``: it passes or replaces
   the command at once, so it adds no step of delay);
4. the coordinator waits until the plant holds the torques and the leader
   holds the command, then moves to ``t_{k+1}``.

With ``controller.leader_intent`` and no guard, the command of ``t_k``
comes before the step it belongs to: once the controller holds both states
of ``t_k``, the Twist source publishes it, the leader and the controller
take it, and ``lockstep/tick`` then triggers the step (the controller runs
on ``lockstep_trigger: tick``).  With the guard, the leader's command of
``t_k`` waits for the controller's status of ``t_k``, so the controller
hears it after its step, and uses it at ``t_{k+1}`` for what it is then: a
command one period old.  The core simulator does the same in both cases.

Each wait is on the message having been *handled* by its node, so no
message is lost, reordered or applied a step late, and the same scenario run
twice gives identical results.  This mirrors the core simulator step for
step (``carry_follower.simulation.sim.simulate``).

The nodes spin on rclpy's ``EventsExecutor`` (its ready queue lives in C++;
the ``SingleThreadedExecutor`` rebuilds a wait set in Python for every
callback, which made the ~45 messages of a control period cost ~15 ms).
A stage is awaited with one ``spin_until_future_complete`` rather than a
``spin_once`` per message (~95 deliveries per control period with a
recorder): every subscription callback of the composed nodes is wrapped so
that, once it has run, it checks the awaited condition and completes the
stage's future, which stops the executor's loop.  A recorder made
``taken_by_owner`` is not spun at all: the runner takes what its
subscriptions hold after each tick, before the next ``/clock``, so every
message keeps the log time of the tick it was published in, at a tenth of
an executor delivery's cost (the recorder took about 45 % of the run's
deliveries).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from rclpy.context import Context
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.task import Future
from rosgraph_msgs.msg import Clock

from ..params import Config
from ..simulation.scenarios import Scenario
from .convert import ns_to_stamp
from .simbase import CLOCK_QOS
from .spin import spin_until_quiet

#: A stage that does not complete within this wall time is an error.
STAGE_TIMEOUT_S = 10.0
#: Longest single spin while a stage is awaited: how soon an interrupt (or
#: a condition no hooked callback changes) is noticed.
SPIN_SLICE_S = 0.05


class StageTimeout(RuntimeError):
    pass


def node_overrides(cfg: Config, extra: dict | None = None) -> list[Parameter]:
    """Parameter overrides for every node from one :class:`Config`."""
    values = dict(cfg.flat())
    values.update(extra or {})
    out = []
    for k, v in values.items():
        if isinstance(v, tuple):
            v = list(v)
        out.append(Parameter(k, value=v))
    return out


@dataclass
class LockstepNodes:
    clock: Node
    leader: Node
    follower: Node
    controller: Node
    twist: Node | None
    extra: list = field(default_factory=list)
    guard: Node | None = None

    def all(self) -> list[Node]:
        """Every node once (in a MuJoCo world one node is both robots)."""
        nodes = [self.clock, self.leader]
        if self.follower is not self.leader:
            nodes.append(self.follower)
        nodes.append(self.controller)
        if self.twist is not None:
            nodes.append(self.twist)
        if self.guard is not None:
            nodes.append(self.guard)
        return nodes + list(self.extra)


class LockstepRunner:
    """Build the nodes, then :meth:`run` the scenario tick by tick."""

    def __init__(self, cfg: Config, scenario: Scenario, context: Context,
                 cli_args: list[str] | None = None,
                 node_params: dict | None = None, extra_nodes=(),
                 leader_records=None, faults=None, guard: bool = False,
                 world: str = "plant"):
        """``leader_records`` (from ``bag_leader.recorded_leader``) replace
        the simulated leader and its Twist source by a recorded leader.

        ``faults`` (a :class:`~carry_follower.simulation.faults.FaultSpec`) puts a
        ``fault_relay`` between the simulators and the controller and
        between the controller and the plant; the controller then steps on
        ``lockstep/tick``, after the relay has released what is due.

        ``guard`` puts the ``carry_guard`` node between the Twist source
        and the leader (``leader/cmd_vel_in`` -> ``leader/cmd_vel``).

        ``world="mujoco"``: one ``carry_world`` node (both robots and the
        load, :mod:`carry_follower.nodes.carry_world`) in place of
        ``leader_sim`` and ``follower_sim``, behind the same topics; it is
        both :attr:`LockstepNodes.leader` and ``.follower``."""
        from ..nodes.bag_leader import BagLeader
        from ..nodes.carry_guard import CarryGuardNode
        from ..nodes.follower_controller import FollowerControllerNode
        from ..nodes.follower_sim import FollowerSim
        from ..nodes.leader_sim import LeaderSim
        from ..nodes.twist_player import TwistPlayer

        self.cfg = cfg
        self.scenario = scenario
        self.context = context
        self.ts_ns = int(round(cfg.controller.ts * 1e9))
        common = node_overrides(cfg, {"use_sim_time": True,
                                      "lockstep": True})
        node_params = node_params or {}

        def params(name, extra):
            more = dict(extra)
            more.update(node_params.get(name, {}))
            return common + [Parameter(k, value=v) for k, v in more.items()]

        kw = {"context": context, "cli_args": cli_args}
        ctrl_kw, plant_kw = dict(kw), dict(kw)
        self.faults = faults
        #: the command of t_k reaches the controller before its step
        #: (a recorded leader's commands come where the recorded run had
        #: them: after the step where a carry guard sent them)
        self.intent_first = (cfg.controller.leader_intent and not guard
                             and not getattr(leader_records, "guarded",
                                             False))
        if faults is not None:
            from ..nodes.fault_relay import CONTROLLER_REMAPS, PLANT_REMAPS
            if leader_records is not None:
                raise ValueError("faults need the simulated leader, not a "
                                 "recorded one")
            for name in ("leader_sim", "follower_sim", "carry_world"):
                if node_params.get(name, {}).get("publish_substeps") is False:
                    raise ValueError("faults need the states of every "
                                     "sub-step (publish_substeps true)")

            def remapped(remaps):
                out = list(cli_args or ["--ros-args"])
                for r in remaps:
                    out += ["-r", r]
                return out
            from ..nodes.fault_relay import CONTROLLER_INTENT
            ctrl_kw["cli_args"] = remapped(CONTROLLER_REMAPS)
            plant_kw["cli_args"] = remapped(PLANT_REMAPS)
            node_params = dict(node_params)
            node_params["follower_controller"] = {
                **node_params.get("follower_controller", {}),
                **CONTROLLER_INTENT, "lockstep_trigger": "tick"}
        elif self.intent_first:
            node_params = dict(node_params)
            node_params["follower_controller"] = {
                **node_params.get("follower_controller", {}),
                "lockstep_trigger": "tick"}
        clock = Node("lockstep_clock", context=context,
                     parameter_overrides=[Parameter("use_sim_time",
                                                    value=True)])
        self._clock_pub = clock.create_publisher(Clock, "/clock", CLOCK_QOS)
        self._tick_pub = clock.create_publisher(Clock, "lockstep/tick",
                                                CLOCK_QOS)
        if world not in ("plant", "mujoco"):
            raise ValueError(f"world = {world!r}: 'plant' or 'mujoco'")
        if world == "mujoco":
            if leader_records is not None:
                raise ValueError("the MuJoCo world simulates its leader: "
                                 "not a recorded one")
            from ..nodes.carry_world import CarryWorldNode
            leader = follower = CarryWorldNode(parameter_overrides=params(
                "carry_world", {
                    "leader_initial_pose": list(scenario.leader_start),
                    "follower_initial_pose": list(scenario.follower_start)}),
                **plant_kw)
        elif leader_records is not None:
            leader = BagLeader(leader_records, context=context)
        else:
            leader = LeaderSim(parameter_overrides=params(
                "leader_sim", {"initial_pose": list(scenario.leader_start)}),
                **kw)
        if world == "plant":
            follower = FollowerSim(parameter_overrides=params(
                "follower_sim",
                {"initial_pose": list(scenario.follower_start)}), **plant_kw)
        self.nodes = LockstepNodes(
            clock=clock,
            leader=leader,
            follower=follower,
            controller=FollowerControllerNode(
                parameter_overrides=params("follower_controller", {}),
                **ctrl_kw),
            twist=None if leader_records is not None else TwistPlayer(
                profile=scenario.profile,
                parameter_overrides=params("twist_player", {}),
                **(dict(kw, cli_args=list(cli_args or ["--ros-args"])
                        + ["-r", "leader/cmd_vel:=leader/cmd_vel_in"])
                   if guard else kw)),
        )
        if guard:
            if leader_records is not None:
                raise ValueError("the guard needs the simulated leader and "
                                 "its Twist source, not a recorded leader")
            self.nodes.guard = CarryGuardNode(
                parameter_overrides=params("carry_guard", {}), **kw)
        self.controller_dead = False
        #: deactivated over its lifecycle (:meth:`deactivate_controller`)
        self.controller_inactive = False
        self.relay = None
        if faults is not None:
            from ..nodes.fault_relay import FaultRelayNode
            self.relay = FaultRelayNode(spec=faults, context=context,
                                        parameter_overrides=params(
                                            "fault_relay", {}))
            self.nodes.extra.append(self.relay)
        for make in extra_nodes:
            self.nodes.extra.append(make(context))
        self._share_time_source()
        #: the awaited stage: (condition, future completed when it holds)
        self._pending: tuple | None = None
        for n in self.nodes.all():
            self._hook_callbacks(n)
        self.executor = EventsExecutor(context=context)
        #: nodes whose messages the runner takes after each tick (a
        #: recorder made ``taken_by_owner``) instead of the executor
        self._taken = [n for n in self.nodes.all()
                       if getattr(n, "taken_by_owner", False)]
        for n in self.nodes.all():
            if n not in self._taken:
                self.executor.add_node(n)
        self.tick = 0
        self.interrupted = False

    def _share_time_source(self) -> None:
        """One ``/clock`` subscription sets the simulated time of every
        node's clock (the clock node's time source), instead of one per
        node on ``use_sim_time``: each was a message taken and a callback
        per tick.  The clock message is taken before any state it causes
        (they are published in its handlers), so every node reads the same
        time as with its own subscription."""
        shared = getattr(self.nodes.clock, "_time_source", None)
        if shared is None or not shared.ros_time_is_active:
            return
        for node in self.nodes.all():
            if node is self.nodes.clock:
                continue
            own = getattr(node, "_time_source", None)
            if own is None or not own.ros_time_is_active:
                continue
            own.detach_node()
            shared.attach_clock(node.get_clock())

    def _hook_callbacks(self, node: Node) -> None:
        """Wrap the node's (message-only) subscription callbacks so that
        each checks the awaited stage's condition after it has run, and
        those of the subscriptions it creates from now on (a lifecycle
        transition, a recorder's re-subscription) as they are created.
        Idempotent."""
        for sub in node.subscriptions:
            self._hook(sub)
        if getattr(node, "_lockstep_hooks", False):
            return
        create = node.create_subscription

        def create_subscription(*args, **kwargs):
            return self._hook(create(*args, **kwargs))
        node.create_subscription = create_subscription
        node._lockstep_hooks = True

    def _hook(self, sub):
        from rclpy.subscription import Subscription
        if not (getattr(sub.callback, "_lockstep_hooked", False)
                or sub._callback_type
                != Subscription.CallbackType.MessageOnly):
            sub.callback = self._hooked(sub.callback)
        return sub

    def _hooked(self, callback):
        def run(msg):
            callback(msg)
            pending = self._pending
            if pending is not None and pending[0]():
                self._pending = None
                pending[1].set_result(True)
        run._lockstep_hooked = True
        return run

    def interrupt(self, *_args) -> None:
        """Stop at the next stage boundary with ``KeyboardInterrupt``.

        Install as the SIGINT/SIGTERM handler while the runner spins: a
        ``KeyboardInterrupt`` raised inside a callback would surface from
        the ``EventsExecutor`` as a ``RuntimeError`` and leave it
        mid-event; a flag checked between spins stops cleanly."""
        self.interrupted = True

    # -- stepping -------------------------------------------------------------
    def _wait(self, cond, what) -> None:
        """Spin until ``cond()`` holds; ``what`` names the stage (or is a
        function returning the name of the part still missing)."""
        if cond():
            return
        future = Future()
        self._pending = (cond, future)
        deadline = time.monotonic() + STAGE_TIMEOUT_S
        try:
            while not future.done():
                if self.interrupted:
                    raise KeyboardInterrupt
                left = deadline - time.monotonic()
                if left <= 0.0:
                    name = what() if callable(what) else what
                    raise StageTimeout(f"lockstep tick {self.tick}: timed "
                                       f"out waiting for {name}")
                self.executor.spin_until_future_complete(
                    future, timeout_sec=min(left, SPIN_SLICE_S))
                if not future.done() and cond():
                    break
        finally:
            self._pending = None

    def publish_clock(self, t_ns: int) -> None:
        self._clock_pub.publish(Clock(clock=ns_to_stamp(t_ns)))

    def kill_controller(self) -> None:
        """The controller stops dead, as under SIGKILL: it is no longer
        spun (no torque, no status, no stop command); the coordinator
        stops waiting for it."""
        c = self.nodes.controller
        if c in self.executor.get_nodes():
            self.executor.remove_node(c)
        self.controller_dead = True

    def deactivate_controller(self) -> None:
        """Deactivate the controller over its lifecycle, as ``lifecycle
        deactivate`` does: it brakes the follower to rest over the next
        control instants, publishes zero torque and goes quiet; the
        coordinator then waits for its brake steps while they last."""
        if self.relay is not None:
            raise ValueError("deactivating the controller in lockstep: not "
                             "with faults")
        c = self.nodes.controller
        c.trigger_deactivate()
        self.controller_inactive = True

    def activate_controller(self) -> None:
        """Activate it again (:meth:`deactivate_controller`)."""
        self.nodes.controller.trigger_activate()
        self.controller_inactive = False

    def step(self) -> None:
        """One control period: tick ``k`` at ``t_k = k T_s``; then the
        nodes taken by the runner take what the tick published, on its
        time (before the next ``/clock``)."""
        self._step_tick()
        self._take()

    def _take(self) -> None:
        for n in self._taken:
            n.take_pending()

    def _spin_once(self, timeout_sec: float) -> None:
        """One executor event outside the ticks, then what the nodes taken
        by the runner hold."""
        self.executor.spin_once(timeout_sec=timeout_sec)
        self._take()

    def _step_tick(self) -> None:
        if self.relay is not None:
            return self._step_with_faults()
        if self.controller_inactive and not self.controller_dead:
            return self._step_inactive()
        if self.intent_first and not self.controller_dead:
            return self._step_intent_first()
        n = self.nodes
        t_ns = self.tick * self.ts_ns
        steps = n.controller.steps
        torques = n.follower.torque_count
        leader, follower, controller = n.leader, n.follower, n.controller
        # The stages in order; they are awaited as one (each holds once
        # the ones before it do, and a timeout names the first missing).
        stages = (
            (lambda: leader.last_ns == t_ns, "leader_sim state"),
            (lambda: follower.last_ns == t_ns, "follower_sim state"),
            (lambda: controller.steps > steps
             and controller.last_step_ns == t_ns, "follower_controller step"),
            (lambda: follower.torque_count > torques, "follower_sim torque"),
        )
        self.publish_clock(t_ns)
        if self.controller_dead:
            # a killed controller: the states only
            self._wait(lambda: (leader.last_ns == t_ns
                                and follower.last_ns == t_ns),
                       lambda: next(w for c, w in stages[:2] if not c()))
        else:
            self._wait(lambda: (follower.torque_count > torques
                                and controller.last_step_ns == t_ns
                                and controller.steps > steps
                                and leader.last_ns == t_ns
                                and follower.last_ns == t_ns),
                       lambda: next(w for c, w in stages if not c()))
        self._leader_command(t_ns)
        self.tick += 1

    def _step_intent_first(self) -> None:
        """:meth:`step` with the command of ``t_k`` before the step: the
        states of ``t_k``, then the command (leader and controller), then
        the tick that triggers the step, then the torque."""
        n = self.nodes
        t_ns = self.tick * self.ts_ns
        leader, follower, controller = n.leader, n.follower, n.controller
        steps = controller.steps
        torques = follower.torque_count
        self.publish_clock(t_ns)

        def states_in():
            got = controller.states
            return (leader.last_ns == t_ns and follower.last_ns == t_ns
                    and got["leader"] is not None
                    and got["leader"][0] == t_ns
                    and got["follower"] is not None
                    and got["follower"][0] == t_ns)
        self._wait(states_in, "follower_controller states")
        if n.twist is not None:
            self._publish_command(t_ns, heard_by_controller=True)
        else:
            self._replay_commands(t_ns)
        self._tick_pub.publish(Clock(clock=ns_to_stamp(t_ns)))
        self._wait(lambda: controller.steps > steps
                   and controller.last_step_ns == t_ns
                   and follower.torque_count > torques,
                   "follower_controller step and follower_sim torque")
        self.tick += 1

    def _step_inactive(self) -> None:
        """:meth:`step` with the controller deactivated: the states of
        ``t_k``, then its brake step while it brakes (torque and status),
        nothing once it is quiet; then the leader's command."""
        n = self.nodes
        t_ns = self.tick * self.ts_ns
        leader, follower, c = n.leader, n.follower, n.controller
        torques = follower.torque_count
        braking = c._braking_since_ns is not None
        self.publish_clock(t_ns)
        self._wait(lambda: leader.last_ns == t_ns and follower.last_ns == t_ns
                   and (c.lockstep_trigger == "tick" or not braking
                        or (c.last_step_ns == t_ns
                            and follower.torque_count > torques)),
                   "simulator states and follower_controller brake step")
        if braking and c.lockstep_trigger == "tick":
            def states_in():
                got = c.states
                return all(got[k] is not None and got[k][0] == t_ns
                           for k in ("leader", "follower"))
            self._wait(states_in, "follower_controller states")
            self._tick_pub.publish(Clock(clock=ns_to_stamp(t_ns)))
            self._wait(lambda: c.last_step_ns == t_ns
                       and follower.torque_count > torques,
                       "follower_controller brake step")
        self._leader_command(t_ns, status=braking)
        self.tick += 1

    def _leader_command(self, t_ns: int, status: bool = True) -> None:
        """The Twist source's command for ``t_k``, held by the leader
        (through the guard, once it holds what it judges ``t_k`` by)."""
        n = self.nodes
        if n.twist is None:
            self._replay_commands(t_ns)
            return
        g = n.guard
        if g is not None:
            self._wait(lambda: g.state_stamp_ns["leader"] == t_ns
                       and g.state_stamp_ns["follower"] == t_ns,
                       "carry_guard states")
            if status and not self.controller_dead:
                self._wait(lambda: g.status_stamp_ns == t_ns,
                           "carry_guard status")
        # (with the guard, heard by the controller too before the next
        # step; with the relay, it is released at the next tick instead)
        self._publish_command(t_ns, heard_by_controller=(
            g is not None and not self.controller_dead
            and not self.controller_inactive and self.relay is None))

    def _publish_command(self, t_ns: int, heard_by_controller: bool) -> None:
        """The Twist source's command for ``t_k``, held by the leader (and
        heard by the controller, if asked)."""
        n = self.nodes
        cmds, heard = n.leader.cmd_count, n.controller.intent_heard
        n.twist.publish_at(t_ns * 1e-9)
        self._wait(lambda: n.leader.cmd_count > cmds and (
            not heard_by_controller or n.controller.intent_heard > heard),
            "leader_sim command" + (" and follower_controller command"
                                    if heard_by_controller else ""))

    def _replay_commands(self, t_ns: int) -> None:
        """A recorded leader's commands logged up to ``t_k``, heard by the
        controller before it goes on."""
        publish = getattr(self.nodes.leader, "publish_commands", None)
        if publish is None:
            return
        heard = self.nodes.controller.intent_heard
        sent = publish(t_ns)
        if sent and not self.controller_dead:
            self._wait(lambda: self.nodes.controller.intent_heard
                       >= heard + sent, "follower_controller command")

    def _step_with_faults(self) -> None:
        """:meth:`step` with the relay between the nodes: the simulators'
        states reach the relay, which releases what is due by ``t_k``; the
        controller steps on the tick; its torque goes through the relay
        (released now if due now) to the plant."""
        from ..simulation.faults import TORQUE_STREAM
        n, relay = self.nodes, self.relay
        t_ns = self.tick * self.ts_ns
        steps = n.controller.steps
        self.publish_clock(t_ns)
        self._wait(lambda: n.leader.last_ns == t_ns, "leader_sim state")
        self._wait(lambda: n.follower.last_ns == t_ns, "follower_sim state")
        self._wait(lambda: relay.last_stamp_ns["leader_odom"] == t_ns
                   and relay.last_stamp_ns["follower_odom"] == t_ns,
                   "fault_relay states")
        relay.release(t_ns)

        def states_in():
            got = n.controller.received
            return (got["leader"] == relay.published["leader_odom"]
                    and got["follower"] == relay.published["follower_odom"])
        self._wait(states_in, "follower_controller states")
        if self.intent_first and n.twist is not None:
            # the command of t_k through the relay before the step
            from ..simulation.faults import CMD_STREAM
            cmds, sent = n.leader.cmd_count, relay.received[CMD_STREAM]
            n.twist.publish_at(t_ns * 1e-9)
            self._wait(lambda: n.leader.cmd_count > cmds
                       and relay.received[CMD_STREAM] > sent,
                       "leader_sim and fault_relay command")
            relay.release(t_ns)
            self._wait(lambda: n.controller.intent_heard
                       == relay.published[CMD_STREAM],
                       "follower_controller command")
        self._tick_pub.publish(Clock(clock=ns_to_stamp(t_ns)))
        self._wait(lambda: n.controller.steps > steps
                   and n.controller.last_step_ns == t_ns,
                   "follower_controller step")
        self._wait(lambda: relay.received[TORQUE_STREAM]
                   >= n.controller.steps, "fault_relay torque")
        relay.release(t_ns)
        self._wait(lambda: n.follower.torque_count
                   + sum(n.follower.rejected.values())
                   == relay.published[TORQUE_STREAM], "follower_sim torque")
        if not self.intent_first:
            self._leader_command(t_ns)
        self.tick += 1

    def run(self, duration: float | None = None, progress=None,
            plan=()) -> int:
        """Run ``duration`` seconds (default: the scenario's); returns the
        number of control steps.  ``plan``: ``(t [s], "deactivate" or
        "activate")`` lifecycle transitions of the controller, each made
        before the first tick at or after its ``t``."""
        duration = self.scenario.duration if duration is None else duration
        n_steps = int(round(duration / self.cfg.controller.ts))
        plan = sorted(plan)
        for k in range(n_steps):
            while plan and k * self.ts_ns >= round(plan[0][0] * 1e9):
                _, transition = plan.pop(0)
                getattr(self, f"{transition}_controller")()
            self.step()
            if progress is not None:
                progress(k, n_steps)
        # The final instant: the last period is integrated and seen by the
        # controller; its step there has no period left to act in.
        self.step()
        return n_steps

    def spin_until(self, cond, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > deadline:
                return False
            self._spin_once(0.02)
        return True

    def stop_controller(self) -> None:
        """Destroy the controller first: it publishes its zero torque while
        the other nodes (a recorder among them) still spin."""
        c = self.nodes.controller
        if self.controller_dead and not getattr(c, "_destroyed", False):
            c._destroyed = True
            c.destroy_node()
        if c in self.executor.get_nodes():
            self.executor.remove_node(c)
            # The EventsExecutor still runs events queued for a removed
            # node (e.g. after an interrupt mid-stage): let them run while
            # the node is alive, then destroy it.
            self._drain()
            c.destroy_node()

    def _drain(self, quiet_s: float = 0.05) -> None:
        end = time.monotonic() + quiet_s
        while time.monotonic() < end:
            self._spin_once(0.01)

    def spin_until_quiet(self, counts, quiet_s: float = 0.5,
                         timeout_s: float = 10.0) -> bool:
        """Spin until ``counts()`` has not changed for ``quiet_s``."""
        return spin_until_quiet(lambda: self._spin_once(0.02), counts,
                                quiet_s, timeout_s)

    def shutdown(self) -> None:
        self.stop_controller()
        for n in self.nodes.all():
            if n is self.nodes.controller:
                continue
            try:
                if n not in self._taken:
                    self.executor.remove_node(n)
            finally:
                n.destroy_node()
        self.executor.shutdown()
