"""The ROS nodes in-process: lockstep equivalence with the core, parameters,
bad input, stale data and shutdown behaviour."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytestmark = pytest.mark.ros

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import Twist, TwistStamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from carry_follower.control import status as st  # noqa: E402
from carry_follower.control.model import deadbeat_brake  # noqa: E402
from carry_follower.nodes.follower_controller import \
    FollowerControllerNode  # noqa: E402
from carry_follower.nodes.follower_sim import FollowerSim  # noqa: E402
from carry_follower.nodes.leader_sim import LeaderSim  # noqa: E402
from carry_follower.params import (ParameterError, load_config,  # noqa: E402
                                   overlay)
from carry_follower.ros.convert import (ns_to_stamp, stamp_to_ns,  # noqa: E402
                                        state_to_odometry)
from carry_follower.ros.lockstep import LockstepRunner  # noqa: E402
from carry_follower.ros.simbase import CLOCK_QOS  # noqa: E402
from carry_follower.simulation.scenarios import load_scenario  # noqa: E402
from carry_follower.simulation.sim import simulate  # noqa: E402

from conftest import lockstep_run, wait_for  # noqa: E402


# -- lockstep against the core ------------------------------------------------

def _lockstep_distances(ctx, cfg, scenario, duration=None, sim_params=None,
                        odom_stamps=None):
    n, col, u, _ = lockstep_run(ctx, cfg, scenario, duration, sim_params,
                                odom_stamps)
    return n, col["distance"], u


@pytest.mark.parametrize("substeps", [True, False],
                         ids=["substep_states", "control_rate_states"])
def test_lockstep_nodes_equal_core_simulator(ros_context, substeps):
    cfg = load_config()
    scenario = load_scenario("straight")
    # The whole drive with the states of every sub-step; with the states at
    # the control instants only, its first 6 s (the start and the first
    # corner): the same nodes, fewer messages.
    duration = scenario.duration if substeps else 6.0
    stamps = []
    n, d_ros, u_ros = _lockstep_distances(
        ros_context, cfg, scenario, duration=duration,
        sim_params={"publish_substeps": substeps}, odom_stamps=stamps)
    trace = simulate(cfg, scenario, duration=duration)
    d_core = np.array(trace.distance)
    # the default: 100 Hz with the leader's command heard before each step
    assert cfg.controller.leader_intent
    assert trace.intent_fallbacks == 0
    assert n == len(d_core) == round(duration / cfg.controller.ts)
    # Both run the same arithmetic on the same inputs: the traces agree to
    # far better than 1e-9 m.
    np.testing.assert_allclose(d_ros, d_core, rtol=0, atol=1e-9)
    # Torques arrive in wheel_joints order [left, right]; core is [r, l].
    np.testing.assert_allclose(u_ros[:, ::-1], np.array(trace.torque),
                               rtol=0, atol=1e-9)
    # ... and in fact bit for bit, whichever states the simulators publish.
    assert np.array_equal(d_ros, d_core)
    assert np.array_equal(u_ros[:, ::-1], np.array(trace.torque))
    assert d_ros.min() >= cfg.controller.d_min
    assert d_ros.max() <= cfg.controller.d_max
    ts_ns = int(round(cfg.controller.ts * 1e9))
    per_period = cfg.sim.substeps if substeps else 1
    assert len(stamps) >= n * per_period
    assert all(t % ts_ns == 0 for t in stamps) != substeps


def test_lockstep_nodes_equal_core_simulator_at_100hz(ros_context):
    """The shipped 100 Hz overlay (input blocking, the band's 20 ms grid)
    through the nodes in lockstep: the core simulator's numbers, bit for
    bit."""
    from carry_follower.params import config_dir, read_params_file
    cfg = load_config().with_overrides(
        read_params_file(config_dir() / "100hz.yaml"))
    assert cfg.controller.ts == 0.01 and cfg.controller.move_blocks > 0
    scenario = load_scenario("straight")
    n, d_ros, u_ros = _lockstep_distances(
        ros_context, cfg, scenario, duration=3.0,
        sim_params={"publish_substeps": False})
    trace = simulate(cfg, scenario, duration=3.0)
    assert n == len(trace.distance) == 300
    assert np.array_equal(d_ros, np.array(trace.distance))
    assert np.array_equal(u_ros[:, ::-1], np.array(trace.torque))


def test_lockstep_is_deterministic(ros_context):
    cfg = load_config(overrides={"controller.d_min": 0.45,
                                 "controller.d_max": 0.55})
    scenario = load_scenario("circle")
    _, d1, u1 = _lockstep_distances(ros_context, cfg, scenario, 3.0)
    _, d2, u2 = _lockstep_distances(ros_context, cfg, scenario, 3.0)
    assert np.array_equal(d1, d2) and np.array_equal(u1, u2)


def test_lockstep_hooks_every_subscription_also_ones_made_later(ros_context):
    """The runner awaits a stage by wrapping the composed nodes' callbacks
    (each checks the awaited condition after it has run); a subscription
    created after the runner was built (a lifecycle transition, a
    recorder's re-subscription) is wrapped as it is created, and every
    wrapped callback still gets its messages."""
    cfg = load_config()
    runner = LockstepRunner(cfg, load_scenario("straight"), ros_context)
    ctrl = runner.nodes.controller
    try:
        assert all(getattr(s.callback, "_lockstep_hooked", False)
                   for n in runner.nodes.all() for s in n.subscriptions)
        got = []
        late = ctrl.create_subscription(Float64MultiArray,
                                        "follower/wheel_torques",
                                        got.append, 100)
        assert getattr(late.callback, "_lockstep_hooked", False)
        for _ in range(4):
            runner.step()
        assert runner.tick == 4 and ctrl.steps == 4
        assert len(got) >= 3 and all(len(m.data) == 2 for m in got)
    finally:
        runner.shutdown()


# -- parameters ---------------------------------------------------------------

@pytest.mark.parametrize("overrides, needle", [
    ({"controller.d_min": 0.7}, "controller.d_min"),
    ({"controller.d_des": 0.9}, "controller.d_des"),
    ({"controller.ts": 0.0}, "controller.ts"),
    ({"controller.horizon": 0}, "controller.horizon"),
    ({"controller.q_v": -1.0}, "controller.q_v"),
    ({"controller.r_left": math.nan}, "controller.r_left"),
    ({"robot.torque_min": 2.0}, "robot.torque_"),
    ({"controller.constraint_mode": "magic"}, "controller.constraint_mode"),
    ({"controller.d_min": 1}, "controller.d_min"),  # wrong type: integer
    ({"wheel_joints": ["a", "b", "c"]}, "wheel_joints"),
    ({"intent_step_change": -0.05}, "intent_step_change"),
])
def test_bad_parameters_fail_at_start_up(ros_context, overrides, needle):
    params = [Parameter(k, value=v) for k, v in overrides.items()]
    with pytest.raises(ParameterError) as err:
        FollowerControllerNode(context=ros_context,
                               parameter_overrides=params)
    assert needle in str(err.value)


def test_band_changes_at_run_time_are_validated_as_a_whole(ros_context):
    node = FollowerControllerNode(context=ros_context)
    try:
        res = node.set_parameters([Parameter("controller.d_min", value=0.45),
                                   Parameter("controller.d_max", value=0.55)])
        assert all(r.successful for r in res)
        assert (node.core.ctrl.d_min, node.core.ctrl.d_max) == (0.45, 0.55)
        # d_max below d_des is refused and nothing changes.
        res = node.set_parameters_atomically(
            [Parameter("controller.d_max", value=0.48)])
        assert not res.successful and "d_des" in res.reason
        assert node.core.ctrl.d_max == 0.55
        # Read-only parameters cannot change.
        horizon = node.core.ctrl.horizon
        res = node.set_parameters([Parameter("controller.horizon", value=5)])
        assert not res[0].successful
        assert node.core.ctrl.horizon == horizon != 5
    finally:
        node.destroy_node()


# -- a controller on a hand-driven clock --------------------------------------

class Harness:
    """The controller in timer mode under use_sim_time (``realtime_trigger``
    'timer' unless given), with a test node that owns /clock, publishes
    both odometries and records the outputs."""

    def __init__(self, ctx, **params):
        # the node's plumbing at the 20 Hz follower (config/20hz.yaml): the
        # timings below are in its 50 ms periods
        params = {**{k: v for k, v in overlay("20hz").items()
                     if k.startswith("controller.")}, **params}
        params.setdefault("realtime_trigger", "timer")
        overrides = [Parameter("use_sim_time", value=True)]
        overrides += [Parameter(k, value=v) for k, v in params.items()]
        self.ctrl = FollowerControllerNode(context=ctx,
                                           parameter_overrides=overrides)
        self.io = Node("harness", context=ctx)
        self.clock_pub = self.io.create_publisher(Clock, "/clock", CLOCK_QOS)
        self.lead_pub = self.io.create_publisher(Odometry, "leader/odom", 10)
        self.foll_pub = self.io.create_publisher(Odometry, "follower/odom",
                                                 10)
        self.torques, self.status, self.diags = [], [], []
        self.io.create_subscription(Float64MultiArray,
                                    "follower/wheel_torques",
                                    lambda m: self.torques.append(
                                        list(m.data)), 100)
        self.io.create_subscription(
            Float64MultiArray, "follower_controller/status",
            lambda m: self.status.append(st.decode_many(
                m.layout.dim[0].label, [m.data])), 100)
        self.io.create_subscription(DiagnosticArray, "/diagnostics",
                                    self.diags.append, 100)
        self.ex = SingleThreadedExecutor(context=ctx)
        self.ex.add_node(self.ctrl)
        self.ex.add_node(self.io)
        self.t_ns = 1_000_000_000

    def clock(self, t_ns):
        self.t_ns = t_ns
        self.io.get_clock()  # the harness itself is on wall time
        self.clock_pub.publish(Clock(clock=ns_to_stamp(t_ns)))
        assert wait_for(lambda: self.ctrl.get_clock().now().nanoseconds
                        == t_ns, self.ex)

    def odom(self, which, stamp_ns, pose, twist, frame="odom"):
        msg = state_to_odometry(stamp_ns, frame, f"{which}/base_link", pose,
                                twist)
        (self.lead_pub if which == "leader" else self.foll_pub).publish(msg)
        return msg

    def send(self, which, msg):
        (self.lead_pub if which == "leader" else self.foll_pub).publish(msg)

    def fresh_pair(self, stamp_ns=None):
        s = self.t_ns if stamp_ns is None else stamp_ns
        self.odom("leader", s, [1.0, 1.0, math.pi / 2], [0.5, 0.0])
        self.odom("follower", s, [1.0, 0.5, math.pi / 2], [0.3, 0.1])

    def run_for(self, seconds, feed=True):
        """Advance the clock in 10 ms ticks, optionally feeding odometry."""
        n0 = self.ctrl.steps
        end = self.t_ns + int(seconds * 1e9)
        while self.t_ns < end:
            self.clock(self.t_ns + 10_000_000)
            if feed:
                self.fresh_pair()
            for _ in range(3):
                self.ex.spin_once(timeout_sec=0.005)
        return self.ctrl.steps - n0

    def close(self):
        self.ex.remove_node(self.io)
        self.io.destroy_node()
        self.ex.remove_node(self.ctrl)
        self.ctrl.destroy_node()
        self.ex.shutdown()


@pytest.fixture
def harness(ros_context):
    h = Harness(ros_context)
    h.clock(h.t_ns)
    yield h
    h.close()


def _all_finite(rows):
    return all(np.all(np.isfinite(np.asarray(r, float))) for r in rows)


def test_controller_follows_fresh_data(harness):
    assert harness.run_for(0.5) >= 8
    assert wait_for(lambda: len(harness.status) > 5, harness.ex)
    last = harness.status[-1]
    assert last["source"][0] == st.SOURCE_CODE["qp"]
    assert last["level"][0] == st.OK
    # The states are up to 10 ms old at the step and predicted forward to
    # it (leader at 0.5 m/s, follower at 0.3 m/s): D grows by < 5 mm.
    assert 0.5 < last["distance"][0] < 0.505
    assert _all_finite(harness.torques)


@pytest.mark.parametrize("mutate, reason", [
    (lambda m: setattr(m.pose.pose.position, "x", math.nan), "non_finite"),
    (lambda m: setattr(m.twist.twist.angular, "z", math.inf), "non_finite"),
    (lambda m: (setattr(m.pose.pose.orientation, "w", 0.0),
                setattr(m.pose.pose.orientation, "z", 0.0)),
     "bad_quaternion"),
    (lambda m: setattr(m.pose.pose.orientation, "w", 2.0), "bad_quaternion"),
    (lambda m: setattr(m.header, "frame_id", "map"), "wrong_frame"),
])
def test_bad_odometry_is_rejected_and_counted(harness, mutate, reason):
    harness.run_for(0.2)
    good_steps = harness.ctrl.steps
    msg = state_to_odometry(harness.t_ns, "odom", "leader/base_link",
                            [1.0, 1.0, 0.0], [0.5, 0.0])
    mutate(msg)
    harness.send("leader", msg)
    key = f"leader_{reason}"
    assert wait_for(lambda: harness.ctrl.rejected.get(key, 0) == 1,
                    harness.ex)
    harness.run_for(0.6)  # beyond one diagnostics_period
    assert harness.ctrl.steps > good_steps
    assert _all_finite(harness.torques)
    assert _all_finite([list(s.values()) for s in harness.status])
    # The counter reaches /diagnostics.
    assert wait_for(lambda: any(
        kv.key == f"rejected_{key}" and kv.value == "1"
        for d in harness.diags for s in d.status for kv in s.values),
        harness.ex)


def test_future_stamped_state_is_rejected(harness):
    harness.run_for(0.1)
    harness.odom("follower", harness.t_ns + 2_000_000_000,
                 [1.0, 0.5, 0.0], [0.0, 0.0])
    assert wait_for(lambda: harness.ctrl.rejected.get(
        "follower_future_stamp", 0) == 1, harness.ex)


def test_stale_leader_brakes_then_recovers(harness):
    harness.run_for(0.3)
    # Only the follower keeps reporting: after stale_timeout (0.5 s) the
    # controller brakes on the follower's measured twist and reports ERROR.
    end = harness.t_ns + 800_000_000
    while harness.t_ns < end:
        harness.clock(harness.t_ns + 10_000_000)
        harness.odom("follower", harness.t_ns, [1.0, 0.5, math.pi / 2],
                     [0.3, 0.1])
        harness.ex.spin_once(timeout_sec=0.005)
    assert wait_for(lambda: harness.status and
                    harness.status[-1]["source"][0]
                    == st.SOURCE_CODE["stale_brake"], harness.ex)
    s = harness.status[-1]
    assert s["level"][0] == st.ERROR
    c = harness.ctrl.core
    expected = deadbeat_brake(c.ad, c.bd, np.array([0.3, 0.1]),
                              c.robot.torque_min, c.robot.torque_max)
    # Message order is wheel_joints = [left, right].
    np.testing.assert_allclose(harness.torques[-1], expected[::-1],
                               atol=1e-12)
    assert np.abs(harness.torques[-1]).max() > 0.0  # a brake, not zero
    assert wait_for(lambda: any(d.status[0].level == bytes([st.ERROR])
                                for d in harness.diags), harness.ex)
    # Fresh data returns: back to the QP.
    harness.run_for(0.3)
    assert wait_for(lambda: harness.status[-1]["source"][0]
                    == st.SOURCE_CODE["qp"], harness.ex)


def test_stale_follower_gives_zero_torque(harness):
    harness.run_for(0.3)
    end = harness.t_ns + 800_000_000
    while harness.t_ns < end:
        harness.clock(harness.t_ns + 10_000_000)
        harness.odom("leader", harness.t_ns, [1.0, 1.0, 0.0], [0.5, 0.0])
        harness.ex.spin_once(timeout_sec=0.005)
    assert wait_for(lambda: harness.status[-1]["source"][0]
                    == st.SOURCE_CODE["stale_zero"], harness.ex)
    assert harness.torques[-1] == [0.0, 0.0]


def test_shutdown_publishes_zero_torque(ros_context):
    h = Harness(ros_context)
    h.clock(h.t_ns)
    h.run_for(0.3)
    assert any(abs(x) > 0 for x in h.torques[-1])
    h.ex.remove_node(h.ctrl)
    sent = h.ctrl.steps
    h.ctrl.destroy_node()
    # Every step's torque and then one zero torque arrive, in order.
    assert wait_for(lambda: len(h.torques) >= sent + 1, h.ex)
    assert len(h.torques) == sent + 1
    assert h.torques[-1] == [0.0, 0.0]
    h.ex.remove_node(h.io)
    h.io.destroy_node()
    h.ex.shutdown()


# -- the simulators -----------------------------------------------------------

def _close(ex, *nodes):
    for n in nodes:
        ex.remove_node(n)
        n.destroy_node()
    ex.shutdown()


def _sim_harness(ctx, node):
    io = Node("sim_io", context=ctx)
    clock = io.create_publisher(Clock, "/clock", CLOCK_QOS)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    ex.add_node(io)
    return io, clock, ex


@pytest.mark.parametrize("executor", ["single", "events"])
def test_free_running_simulators_publish_on_one_grid(ros_context, executor):
    """Both simulators free-running on the wall clock: each moves its state
    timer's phase onto the 5 ms grid (from wherever its one-shot start
    woke) and keeps it there, so their states are stamped within their
    timers' wake-ups of the same instants."""
    from rclpy.experimental import EventsExecutor
    sims = [LeaderSim(context=ros_context), FollowerSim(context=ros_context)]
    io = Node("grid_io", context=ros_context)
    stamps = {"leader": [], "follower": []}
    for which in stamps:
        io.create_subscription(
            Odometry, f"{which}/odom",
            lambda m, w=which: stamps[w].append(stamp_to_ns(m.header.stamp)),
            1000)
    ex = (EventsExecutor(context=ros_context) if executor == "events"
          else SingleThreadedExecutor(context=ros_context))
    for n in (*sims, io):
        ex.add_node(n)
    try:
        assert wait_for(lambda: all(len(v) >= 150 for v in stamps.values()),
                        ex, timeout_s=20.0)
        for sim in sims:
            a = sim._aligner
            assert a.aligned, (sim.get_name(), a)
            # a few moves: one, or more where a loaded machine delays the
            # firing that applies one (4 once in a fresh-clone run beside
            # the parallel pass); never the aligner's limit of 50
            assert 0 <= a.attempts <= 10, (sim.get_name(), a)
            assert sim._timer.timer_period_ns == a.period_ns
        period = sims[0]._aligner.period_ns
        for which, v in stamps.items():
            # the last 100 states' offsets from the grid: the timer's wake-up
            # (never early); the least of them a fraction of a millisecond
            off = np.array(v[-100:]) % period
            assert off.min() < 1_000_000, (which, off.min())
    finally:
        _close(ex, io, *sims)


def test_follower_sim_rejects_bad_torques_and_times_out(ros_context):
    sim = FollowerSim(context=ros_context, parameter_overrides=[
        Parameter("use_sim_time", value=True),
        Parameter("lockstep", value=True)])
    io, clock, ex = _sim_harness(ros_context, sim)
    pub = io.create_publisher(Float64MultiArray, "follower/wheel_torques",
                              10)
    odoms = []
    io.create_subscription(Odometry, "follower/odom", odoms.append, 1000)
    try:
        clock.publish(Clock(clock=ns_to_stamp(0)))
        assert wait_for(lambda: sim.last_ns == 0, ex)
        for bad, reason in (([1.0], "wrong_length"),
                            ([1.0, 2.0, 3.0], "wrong_length"),
                            ([math.nan, 0.0], "non_finite")):
            pub.publish(Float64MultiArray(data=bad))
            assert wait_for(lambda: sim.rejected.get(reason, 0) >= 1, ex)
        assert sim.torque_count == 0
        pub.publish(Float64MultiArray(data=[1.0, 1.0]))
        assert wait_for(lambda: sim.torque_count == 1, ex)
        # Held torque accelerates the robot ...
        clock.publish(Clock(clock=ns_to_stamp(100_000_000)))
        assert wait_for(lambda: sim.last_ns == 100_000_000, ex)
        assert sim.state[3] > 0.1
        # ... and is dropped after torque_timeout (0.5 s): friction only.
        clock.publish(Clock(clock=ns_to_stamp(2_000_000_000)))
        assert wait_for(lambda: sim.last_ns == 2_000_000_000, ex)
        assert np.all(sim.applied_torque(sim.now_ns) == 0.0)
        assert all(np.isfinite(o.pose.pose.position.x) for o in odoms)
    finally:
        _close(ex, io, sim)


def test_a_command_queued_while_the_plant_was_paused_applies_from_its_arrival():
    """follower_sim's motor driver (CommandHold): a plant frozen for a second
    (SIGSTOP) and continued integrates that second under the command it
    held before the pause (until torque_timeout), not under the ones sent
    meanwhile; a plant in step with its clock takes each command from the
    state it answers, as in lockstep."""
    from carry_follower.ros.simbase import CommandHold
    ms = 1_000_000
    drive, brake, zero = np.array([1.0, 1.0]), np.array([-1.5, -1.5]), \
        np.zeros(2)
    hold = CommandHold(0.5, 10 * ms)
    assert hold.applied(0) is None                      # nothing yet: zero
    # in step: a command 3 ms after the state it answers applies from it
    assert hold.record(drive, 100 * ms, 103 * ms) == 100 * ms
    assert hold.applied(100 * ms) is drive
    # paused at 100 ms; brake and zero commands wait in the queue and are
    # taken at 1.1 s on the clock, the plant still at 100 ms
    assert hold.record(brake, 100 * ms, 1100 * ms) == 1100 * ms
    assert hold.record(zero, 100 * ms, 1101 * ms) == 1101 * ms
    # the catch-up: the driver held the drive torque until its timeout ...
    assert hold.applied(400 * ms) is drive
    assert hold.applied(600 * ms) is drive
    assert hold.applied(601 * ms) is None
    assert hold.applied(1099 * ms) is None
    # ... and the commands from their arrival on, the newest last
    assert hold.applied(1100 * ms) is brake
    assert hold.applied(1200 * ms) is zero
    # back in step; no clock (lockstep): the plant's time
    assert hold.record(drive, 1205 * ms, 1207 * ms) == 1205 * ms
    assert hold.record(brake, 1210 * ms) == 1210 * ms
    assert hold.applied(1209 * ms) is drive and hold.applied(1210 * ms) \
        is brake
    # the old rule would have braked the paused second from 100 ms: the
    # follower, frozen while it drove forward, backed away from its leader


@pytest.mark.parametrize("stamped", [False, True])
def test_leader_sim_limits_and_command_timeout(ros_context, stamped):
    sim = LeaderSim(context=ros_context, parameter_overrides=[
        Parameter("use_sim_time", value=True),
        Parameter("lockstep", value=True),
        Parameter("stamped", value=stamped),
        Parameter("leader.accel_max", value=1.0)])
    io, clock, ex = _sim_harness(ros_context, sim)
    pub = io.create_publisher(TwistStamped if stamped else Twist,
                              "leader/cmd_vel", 10)
    try:
        clock.publish(Clock(clock=ns_to_stamp(0)))
        assert wait_for(lambda: sim.last_ns == 0, ex)
        tw = Twist()
        tw.linear.x = 5.0  # above leader.v_max = 1.0
        msg = TwistStamped(twist=tw) if stamped else tw
        if stamped:
            msg.header.stamp = ns_to_stamp(0)
        pub.publish(msg)
        assert wait_for(lambda: sim.cmd_count == 1, ex)
        clock.publish(Clock(clock=ns_to_stamp(200_000_000)))
        assert wait_for(lambda: sim.last_ns == 200_000_000, ex)
        # Acceleration limit: 1 m/s^2 for 0.2 s.
        assert sim.model.twist[0] == pytest.approx(0.2, abs=1e-9)
        clock.publish(Clock(clock=ns_to_stamp(400_000_000)))
        assert wait_for(lambda: sim.last_ns == 400_000_000, ex)
        assert sim.model.twist[0] == pytest.approx(0.4, abs=1e-9)
        # No command for more than cmd_timeout: brakes back to zero.
        clock.publish(Clock(clock=ns_to_stamp(2_000_000_000)))
        assert wait_for(lambda: sim.last_ns == 2_000_000_000, ex)
        assert sim.model.twist[0] == 0.0
    finally:
        _close(ex, io, sim)


def test_leader_sim_executes_a_command_from_its_arrival(ros_context):
    """Free-running, a command that arrives 2 ms into a 5 ms sub-step
    moves the leader from then on: the sub-step is split there (the
    controller dates the command by its arrival too).  In lockstep it
    arrives at the sub-step's start: one step, as before."""
    from carry_follower.control.leader import LeaderModel
    ms = 1_000_000
    sim = LeaderSim(context=ros_context, parameter_overrides=[
        Parameter("lockstep", value=True)])
    try:
        tw = Twist()
        tw.linear.x, tw.angular.z = 0.5, 1.0
        sim.last_ns = 100 * ms
        start = (sim.model.pose.copy(), sim.model.twist.copy())
        assert sim._accept(tw) == 100 * ms    # lockstep: from the state
        sim.integrate(100 * ms, 0.005)
        whole = LeaderModel(sim.params, start[0].copy(), start[1].copy())
        whole.advance((0.5, 1.0), 0.005, 1)
        assert np.array_equal(sim.model.pose, whole.pose)
        # free-running: the clock 2 ms past the state when it arrives
        sim.lockstep = False
        sim.arrival_clock_ns = lambda: 107 * ms
        sim.last_ns = 105 * ms
        before = (sim.model.pose.copy(), sim.model.twist.copy())
        tw.linear.x, tw.angular.z = -0.5, 0.0
        assert sim._accept(tw) == 107 * ms
        assert sim.cmd_hold.changes(105 * ms, 110 * ms) == [107 * ms]
        sim.integrate(105 * ms, 0.005)
        split = LeaderModel(sim.params, before[0].copy(), before[1].copy())
        split.advance((0.5, 1.0), 0.002, 1)
        split.advance((-0.5, 0.0), 0.003, 1)
        np.testing.assert_allclose(sim.model.pose, split.pose, atol=1e-15)
        np.testing.assert_allclose(sim.model.twist, split.twist, atol=1e-15)
        # the old rule (the whole sub-step under the new command) differs
        old = LeaderModel(sim.params, before[0].copy(), before[1].copy())
        old.advance((-0.5, 0.0), 0.005, 1)
        assert not np.allclose(sim.model.pose, old.pose, atol=1e-9)
        # the next sub-step: the new command only
        after = sim.model.pose.copy(), sim.model.twist.copy()
        sim.integrate(110 * ms, 0.005)
        nxt = LeaderModel(sim.params, after[0].copy(), after[1].copy())
        nxt.advance((-0.5, 0.0), 0.005, 1)
        np.testing.assert_allclose(sim.model.pose, nxt.pose, atol=1e-15)
        # held for cmd_timeout from its arrival, as any command
        timeout_ns = int(sim.cmd_timeout * 1e9)
        assert sim.active_cmd(107 * ms + timeout_ns) == (-0.5, 0.0)
        assert sim.active_cmd(107 * ms + timeout_ns + 1) == (0.0, 0.0)
    finally:
        sim.destroy_node()


def test_phase_locked_trigger_steps_on_both_states_of_a_period(ros_context):
    """realtime_trigger 'states' on a synthetic clock: a step as soon as
    both robots' states of the period are in, none on a state of the same
    period, and the deadline timer when the states stop."""
    h = Harness(ros_context, realtime_trigger="states")
    ms = 1_000_000
    try:
        h.clock(h.t_ns)
        pose_l, pose_f = [1.0, 1.0, math.pi / 2], [1.0, 0.5, math.pi / 2]
        t = h.t_ns
        for k in range(6):
            now = t + k * 25 * ms
            h.clock(now)
            h.odom("leader", now, pose_l, [0.0, 0.0])
            h.odom("follower", now, pose_f, [0.0, 0.0])
            assert wait_for(lambda: all(
                h.ctrl.states[w] is not None and h.ctrl.states[w][0] == now
                for w in ("leader", "follower")), h.ex)
            for _ in range(3):
                h.ex.spin_once(timeout_sec=0.005)
        stamps = [int(round(r["stamp_s"][0] * 1e9)) for r in h.status]
        # T_s 50 ms, states every 25 ms: the deadline's record while
        # waiting at 0, then steps at 0, 50 and 100 ms, each on the
        # arrival of the second state (the clock then at its stamp)
        assert [s_ - t for s_ in stamps] == [0, 0, 50 * ms, 100 * ms]
        assert h.status[0]["readiness"][0] != 2
        assert all(r["readiness"][0] == 2 for r in h.status[1:])
        assert all(r["state_age_leader_s"][0] == 0.0
                   and r["state_age_follower_s"][0] == 0.0
                   for r in h.status[1:])
        # no states: the deadline timer (1.5 T_s) steps
        n = len(h.status)
        h.clock(t + 125 * ms + 80 * ms)
        assert wait_for(lambda: len(h.status) > n, h.ex)
    finally:
        h.close()


def test_a_changed_command_is_used_when_heard(ros_context):
    """Phase-locked on states, a command that changes what the last step
    predicted is used at once: within the period the step is taken again
    (the sample count stays, the torque answers the command), the same
    command again changes nothing, and heard more than a period after the
    last step (its states late) it is the next step."""
    h = Harness(ros_context, realtime_trigger="states",
                **{"controller.leader_intent": True})
    pub = h.io.create_publisher(Twist, "leader/cmd_vel", 10)
    ms = 1_000_000
    pose_l, pose_f = [1.0, 1.0, math.pi / 2], [1.0, 0.5, math.pi / 2]

    def pair(now):
        h.clock(now)
        h.odom("leader", now, pose_l, [0.0, 0.0])
        h.odom("follower", now, pose_f, [0.0, 0.0])
        assert wait_for(lambda: h.ctrl.last_step_ns == now, h.ex)
        assert wait_for(lambda: len(h.status) == h.ctrl.status_sent
                        and len(h.torques) == len(h.status), h.ex)

    def command(now, v):
        h.clock(now)
        n = h.ctrl.intent_received
        cmd = Twist()
        cmd.linear.x = v
        pub.publish(cmd)
        assert wait_for(lambda: h.ctrl.intent_received == n + 1, h.ex)
        for _ in range(3):
            h.ex.spin_once(timeout_sec=0.005)

    try:
        t = h.t_ns
        for k in range(3):
            pair(t + k * 50 * ms)
        steps, n_status = h.ctrl.steps, len(h.status)
        held = h.torques[-1]
        command(t + 110 * ms, -0.5)          # the leader comes back
        assert wait_for(lambda: len(h.status) == n_status + 1, h.ex)
        rec = h.status[-1]
        assert int(round(rec["stamp_s"][0] * 1e9)) == t + 110 * ms
        assert rec["intent_steps"][0] == 1 and h.ctrl.steps == steps
        assert wait_for(lambda: len(h.torques) == n_status + 1, h.ex)
        assert max(h.torques[-1]) < min(held) - 0.05    # backing off
        command(t + 120 * ms, -0.5)          # nothing new
        assert len(h.status) == n_status + 1
        pair(t + 150 * ms)                   # the next period's states
        assert h.ctrl.steps == steps + 1
        assert h.status[-1]["intent_steps"][0] == 1
        command(t + 210 * ms, 0.0)           # a period on, no states yet
        assert h.ctrl.steps == steps + 2 and h.ctrl.intent_steps == 2
        assert int(round(h.status[-1]["stamp_s"][0] * 1e9)) == t + 210 * ms
        assert _all_finite(h.torques)
    finally:
        h.close()


def test_the_leaders_command_is_heard_as_intent(ros_context):
    """controller.leader_intent: the node predicts the leader toward the
    command on intent_topic while it is fresh; an old command is not used
    (counted), a non-finite one is rejected, and without intent the topic
    is ignored."""
    h = Harness(ros_context, **{"controller.leader_intent": True,
                                "intent_timeout": 0.2})
    pub = h.io.create_publisher(Twist, "leader/cmd_vel", 10)
    try:
        h.clock(h.t_ns)
        h.run_for(0.3)
        assert h.status[-1]["intent_used"][0] == 0   # nothing heard yet
        cmd = Twist()
        cmd.linear.x = -0.5
        pub.publish(cmd)
        assert wait_for(lambda: h.ctrl.intent_received == 1, h.ex)
        n = len(h.status)
        h.run_for(0.15)
        used = [r["intent_used"][0] for r in h.status[n:]]
        assert used and used[-1] >= 2 and used == sorted(used)
        # the prediction follows the command: the leader predicted to
        # reverse, so the predicted D shrinks (it is at 0.5 m/s forward)
        res = h.ctrl.last_result
        assert res is not None and res.leader_pred[-1, 1] < 1.0 + 0.5 * 0.5
        # 0.2 s later the command is stale: not used, counted
        h.run_for(0.3)
        assert h.status[-1]["intent_stale"][0] > 0
        # once stale, no step uses it any more
        assert h.status[-1]["intent_used"][0] == h.status[-3]["intent_used"][0]
        bad = Twist()
        bad.linear.x = math.nan
        pub.publish(bad)
        assert wait_for(lambda: h.ctrl.rejected.get("intent_non_finite", 0)
                        == 1, h.ex)
        assert _all_finite(h.torques)
    finally:
        h.close()
