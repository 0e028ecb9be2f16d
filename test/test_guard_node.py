"""The carry_guard node: lockstep equality with the core simulator (with
and without faults), a controller killed mid-drive, bad and stale inputs,
the stop it keeps sending, /diagnostics and start-up errors."""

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
from std_msgs.msg import Float64MultiArray, MultiArrayDimension  # noqa: E402

from carry_follower.control import status as st  # noqa: E402
from carry_follower.simulation.faults import spec_from_mapping  # noqa: E402
from carry_follower.nodes.carry_guard import CarryGuardNode  # noqa: E402
from carry_follower.params import ParameterError, load_config, overlay  # noqa: E402
from carry_follower.ros.convert import (ns_to_stamp,  # noqa: E402
                                        state_to_odometry)
from carry_follower.ros.lockstep import LockstepRunner  # noqa: E402
from carry_follower.simulation.scenarios import load_scenario  # noqa: E402
from carry_follower.simulation.sim import simulate  # noqa: E402

from conftest import wait_for  # noqa: E402
from test_fault_nodes import EVERYTHING  # noqa: E402


# -- lockstep ------------------------------------------------------------------

def _lockstep(ctx, cfg, scenario, duration, faults=None, guard=True,
              kill_at_s=None):
    runner = LockstepRunner(cfg, scenario, ctx, faults=faults, guard=guard)
    torques, twist = [], []
    probe = Node("probe", context=ctx)
    probe.create_subscription(
        Float64MultiArray, "follower/wheel_torques",
        lambda m: torques.append(list(m.data)), 1000)
    leader_xy, follower_xy = [], []
    probe.create_subscription(
        Odometry, "leader/odom", lambda m: leader_xy.append(
            (m.pose.pose.position.x, m.pose.pose.position.y)), 10000)
    probe.create_subscription(
        Odometry, "follower/odom", lambda m: follower_xy.append(
            (m.pose.pose.position.x, m.pose.pose.position.y)), 10000)
    probe.create_subscription(
        Odometry, "leader/odom", lambda m: twist.append(
            (m.header.stamp.sec + m.header.stamp.nanosec * 1e-9,
             m.twist.twist.linear.x)), 10000)
    runner.executor.add_node(probe)
    n_steps = int(round(duration / cfg.controller.ts))
    try:
        for k in range(n_steps + 1):
            if kill_at_s is not None and k * cfg.controller.ts >= kill_at_s:
                runner.kill_controller()
            runner.step()
        runner.spin_until(lambda: len(follower_xy) >= len(leader_xy), 2.0)
        g = runner.nodes.guard
        summary = g.guard.summary() if g is not None else None
        if summary is not None:
            # the lockstep run judges the final instant's command too
            summary["last_mode"] = g.mode
    finally:
        runner.executor.remove_node(probe)
        probe.destroy_node()
        runner.shutdown()
    m = min(len(leader_xy), len(follower_xy))
    d = np.hypot(*(np.array(leader_xy[:m]) - np.array(follower_xy[:m])).T)
    return n_steps, np.array(torques), d, np.array(twist), summary


def test_lockstep_with_guard_equals_core_simulator(ros_context):
    cfg = load_config(overrides={"controller.d_min": 0.45,
                                 "controller.d_max": 0.55})
    scenario = load_scenario("circle")
    n, u, d, _, summary = _lockstep(ros_context, cfg, scenario, 4.0)
    trace = simulate(cfg, scenario, 4.0, guard=True)
    assert np.array_equal(u[:n, ::-1], np.array(trace.torque))
    np.testing.assert_allclose(d[:len(trace.d_sub)], trace.d_sub, rtol=0,
                               atol=1e-12)
    # Healthy all along: the guard passed every command.  With it the
    # controller hears each command one period later (after its step, as
    # the guard waits for its status), so the first step has none; without
    # the command as intent, a run without the guard is the same run.
    assert trace.guard_summary["trips"] == summary["trips"]
    assert sum(summary["trips"].values()) == 0
    assert trace.intent_fallbacks == 1
    deaf = cfg.with_overrides({"controller.leader_intent": False})
    assert np.array_equal(
        np.array(simulate(deaf, scenario, 1.0, guard=True).torque),
        np.array(simulate(deaf, scenario, 1.0).torque))


@pytest.mark.parametrize("slowdown", [False, True],
                         ids=["stop_only", "slowdown"])
def test_lockstep_with_guard_equals_core_simulator_under_faults(ros_context,
                                                                slowdown):
    # The 20 Hz follower without the command as intent: a weaker follower
    # than the default, so that the guard acts here (with the command, the
    # slow-down alone no longer keeps D inside the margin on this drive).
    cfg = load_config(overrides={**overlay("20hz"),
                                 "controller.d_min": 0.45,
                                 "controller.d_max": 0.55,
                                 "inputs.pose_noise": 0.005,
                                 "inputs.v_noise": 0.01,
                                 "guard.slowdown": slowdown})
    scenario = load_scenario("circle")
    spec = spec_from_mapping(EVERYTHING)
    n, u, d, _, summary = _lockstep(ros_context, cfg, scenario, 4.0, spec)
    trace = simulate(cfg, scenario, 4.0, faults=spec, guard=True)
    assert np.array_equal(u[:n, ::-1], np.array(trace.torque))
    np.testing.assert_allclose(d[:len(trace.d_sub)], trace.d_sub, rtol=0,
                               atol=1e-12)
    # Here the guard acted, the same way in both: the controller starts on
    # stale states (held), and without the slow-down D leaves the band by
    # more than the margin (stopped); with it, slowed instead.
    assert summary["trips"] == trace.guard_summary["trips"]
    assert summary["counts"] == trace.guard_summary["counts"]
    # (the lockstep run's one more decision, the final instant's command,
    # which the core simulator does not run to)
    assert summary["decisions"] == trace.guard_summary["decisions"] + 1
    assert summary["slowed"] == trace.guard_summary["slowed"] + (
        summary["last_mode"] == "slow")
    assert summary["trips"]["controller_not_engaged"] == 1
    assert trace.summary()["guard_stopped_steps"] > 0
    if slowdown:
        assert summary["slowed"] > 0
        assert summary["trips"]["band_exceeded"] == 0
    else:
        assert summary["slowed"] == 0
        assert summary["trips"]["band_exceeded"] > 0


def test_controller_killed_mid_drive_the_guard_stops_the_leader(ros_context):
    cfg = load_config()
    scenario = load_scenario("straight")
    kill = 1.5
    d_min, d_max = cfg.controller.d_min, cfg.controller.d_max
    # The default: the held leader moves with the follower, which rolls on
    # under its last torque (torque_timeout) and then coasts to rest.
    _, _, d, tw, summary = _lockstep(ros_context, cfg, scenario, 4.0,
                                     kill_at_s=kill)
    t, v = tw[:, 0], tw[:, 1]
    assert v[(t > 1.0) & (t < kill)].min() == pytest.approx(0.5)
    after = v[t > kill]
    assert np.all(np.diff(after) <= 1e-12)           # never speeds up
    slow = t[(t > kill) & (np.abs(v) < 0.01)]
    assert slow.size and slow[0] - kill <= 2.0
    assert summary["trips"]["controller_silent"] == 1
    assert d_min <= d.min() and d.max() <= d_max
    # The core simulator's dead controller is the same run.
    core = simulate(cfg, scenario, 4.0, guard=True, controller_dies_at=kill)
    np.testing.assert_allclose(d[:len(core.d_sub)], core.d_sub, rtol=0,
                               atol=1e-12)
    assert core.guard_summary["trips"] == summary["trips"]
    # A plain stop: at rest within the heartbeat timeout, one period to
    # see it and the braking from 0.5 m/s at the leader's own limit; but
    # then the rolling follower closes in below D_min.
    plain = cfg.with_overrides({"guard.match_follower": False})
    _, _, d1, tw1, _ = _lockstep(ros_context, plain, scenario, 4.0,
                                 kill_at_s=kill)
    g = cfg.guard
    bound = g.status_timeout + cfg.controller.ts + 0.5 / cfg.leader.accel_max
    t1, v1 = tw1[:, 0], tw1[:, 1]
    at_rest = t1[(t1 > kill) & (np.abs(v1) < 1e-9)]
    assert at_rest.size and at_rest[0] - kill <= bound + 1e-9
    assert np.all(np.abs(v1[t1 >= at_rest[0]]) < 1e-9)
    assert d1.max() <= d_max and d1.min() < d_min
    # Without the guard the leader drives on and the object is dropped.
    _, _, d0, tw0, _ = _lockstep(ros_context, cfg, scenario, 4.0,
                                 guard=False, kill_at_s=kill)
    assert tw0[-1, 1] == pytest.approx(0.5)
    assert d0.max() > d_max + 0.3


# -- the node on its own, on wall time ------------------------------------------

def _status(stamp_ns, readiness=st.ENGAGED, label=st.STATUS_LABEL,
            data=None):
    rec = {"stamp_s": stamp_ns * 1e-9, "readiness": readiness,
           "source": st.SOURCE_CODE["qp"], "d_min": 0.4, "d_max": 0.6}
    m = Float64MultiArray(data=data if data is not None else st.encode(rec))
    m.layout.dim = [MultiArrayDimension(label=label, size=len(m.data),
                                        stride=len(m.data))]
    return m


class Rig:
    """A guard and a test node that plays the controller, the two robots'
    odometry and the human, and listens to the guard."""

    def __init__(self, ctx, stamped=False, **params):
        over = [Parameter("stamped", value=stamped)] + [
            Parameter(k, value=v) for k, v in params.items()]
        self.guard = CarryGuardNode(context=ctx, parameter_overrides=over)
        self.io = Node("io", context=ctx)
        typ = TwistStamped if stamped else Twist
        self.stamped = stamped
        self.cmd = self.io.create_publisher(typ, "leader/cmd_vel_in", 100)
        self.status = self.io.create_publisher(
            Float64MultiArray, "follower_controller/status", 100)
        self.odom = {w: self.io.create_publisher(Odometry, f"{w}/odom", 100)
                     for w in ("leader", "follower")}
        self.out, self.diag = [], []
        self.io.create_subscription(
            typ, "leader/cmd_vel",
            lambda m: self.out.append(m.twist if stamped else m), 1000)
        self.io.create_subscription(DiagnosticArray, "/diagnostics",
                                    self.diag.append, 100)
        self.ex = SingleThreadedExecutor(context=ctx)
        self.ex.add_node(self.guard)
        self.ex.add_node(self.io)
        assert wait_for(lambda: self.cmd.get_subscription_count() > 0
                        and self.io.count_publishers("leader/cmd_vel") > 0
                        and self.status.get_subscription_count() > 0
                        and all(p.get_subscription_count() > 0
                                for p in self.odom.values()), self.ex)

    def now(self):
        return self.io.get_clock().now().nanoseconds

    def healthy_inputs(self, d=0.5):
        t = self.now()
        self.odom["follower"].publish(state_to_odometry(
            t, "odom", "f", [1.0, 0.5, math.pi / 2], [0.0, 0.0]))
        self.odom["leader"].publish(state_to_odometry(
            t, "odom", "l", [1.0, 0.5 + d, math.pi / 2], [0.0, 0.0]))
        self.status.publish(_status(t))
        return t

    def send(self, v, w, stamp_ns=None):
        tw = Twist()
        tw.linear.x, tw.angular.z = v, w
        if self.stamped:
            m = TwistStamped(twist=tw)
            m.header.stamp = ns_to_stamp(self.now() if stamp_ns is None
                                         else stamp_ns)
            self.cmd.publish(m)
        else:
            self.cmd.publish(tw)

    def spin(self, cond, timeout=5.0):
        return wait_for(cond, self.ex, timeout)

    def close(self):
        for n in (self.io, self.guard):
            self.ex.remove_node(n)
            n.destroy_node()
        self.ex.shutdown()


@pytest.mark.parametrize("stamped", [False, True], ids=["twist", "stamped"])
def test_node_passes_when_healthy_and_stops_when_the_controller_is_silent(
        ros_context, stamped):
    # Generous timeouts: the outcome must not depend on the machine's load.
    rig = Rig(ros_context, stamped, **{"guard.status_timeout": 1.0,
                                       "guard.state_timeout": 3.0,
                                       "input_timeout": 5.0,
                                       "guard.release_time": 0.0,
                                       "rate": 20.0})
    try:
        for _ in range(3):
            rig.healthy_inputs()
            rig.spin(lambda: rig.guard.status_stamp_ns is not None
                     and all(rig.guard.state_stamp_ns.values()))
        # (Before the inputs came, the guard held the leader on its own:
        # those stops may be in ``out`` already.)  Fresh inputs with each
        # try: a starved test process may hand the guard a command more
        # than the 1 s status_timeout after the last status.
        n0 = len(rig.out)

        def passed():
            rig.healthy_inputs()
            rig.send(0.3, 0.2)
            return rig.spin(lambda: any(
                (o.linear.x, o.angular.z) == (0.3, 0.2)
                for o in rig.out[n0:]), 1.0)
        assert any(passed() for _ in range(5))
        # Silence: the status ages past 1 s (the odometry's 3 s later);
        # the guard sends the stop on its own (the human says nothing),
        # then keeps it.
        trips = rig.guard.guard.trips["controller_silent"]  # start-up: 0-1
        n = len(rig.out)
        assert rig.spin(lambda: len(rig.out) > n + 5, 5.0)
        last = rig.out[-1]
        assert (last.linear.x, last.angular.z) == (0.0, 0.0)
        assert rig.guard.mode == "stop"
        rig.send(0.3, 0.2)       # the human's command is replaced now
        m = len(rig.out)
        assert rig.spin(lambda: len(rig.out) > m)
        assert all(o.linear.x == 0.0 for o in rig.out[m:])
        g = rig.guard.guard
        assert g.trips["controller_silent"] == trips + 1
        assert rig.spin(lambda: any(
            s.values and dict((kv.key, kv.value) for kv in s.values).get(
                "mode") == "stop" for a in rig.diag for s in a.status))
    finally:
        rig.close()


def test_node_rejects_and_counts_bad_inputs(ros_context):
    # A generous input_timeout: a loaded machine may hand the NaN command
    # over late, and it must still be judged on its value, not its age.
    rig = Rig(ros_context, stamped=True, **{"guard.status_timeout": 2.0,
                                            "guard.state_timeout": 2.0,
                                            "input_timeout": 5.0,
                                            "diagnostics_period": 0.05})
    try:
        rig.healthy_inputs()
        assert rig.spin(lambda: rig.guard.status_stamp_ns is not None)
        rig.send(math.nan, 0.0)
        rig.send(0.2, 0.0, stamp_ns=rig.now() - 20 * 10**9)  # stale stamp
        rig.status.publish(_status(0, label="distance,level",
                                   data=[0.5, 0.0]))
        rig.status.publish(_status(0, data=[math.nan] * len(
            st.STATUS_FIELDS)))
        rig.status.publish(_status(rig.now() + 5 * 10**9))   # future
        bad = state_to_odometry(rig.now(), "odom", "l", [1.0, 1.0, 0.0],
                                [0.0, 0.0])
        bad.pose.pose.position.x = math.inf
        rig.odom["leader"].publish(bad)
        wrong = state_to_odometry(rig.now(), "map", "l", [1.0, 1.0, 0.0],
                                  [0.0, 0.0])
        rig.odom["follower"].publish(wrong)
        want = {"cmd_non_finite": 1, "cmd_stale": 1, "status_bad_label": 1,
                "status_non_finite": 1, "status_future_stamp": 1,
                "leader_non_finite": 1, "follower_wrong_frame": 1}
        assert rig.spin(lambda: rig.guard.guard.rejected == want), \
            rig.guard.guard.rejected
        # Nothing refused reached the leader, and nothing sent is NaN.
        assert all(math.isfinite(o.linear.x) for o in rig.out)
        assert all(o.linear.x != 0.2 for o in rig.out)

        def counted():
            for a in rig.diag:
                for s in a.status:
                    kv = {v.key: v.value for v in s.values}
                    if kv.get("rejected_total") == "7":
                        return kv
            return None
        assert rig.spin(lambda: counted() is not None)
        assert counted()["rejected_cmd_stale"] == "1"
    finally:
        rig.close()


@pytest.mark.wallclock   # the release time is waited out on wall time
def test_node_band_exceeded_stops_and_release_waits(ros_context):
    rig = Rig(ros_context, **{"guard.status_timeout": 2.0,
                              "guard.state_timeout": 2.0,
                              "guard.release_time": 0.3,
                              "guard.match_follower": False})
    try:
        rig.healthy_inputs(d=0.7)
        assert rig.spin(lambda: rig.guard.status_stamp_ns is not None
                        and rig.guard.guard.distance() is not None
                        and rig.guard.guard.distance() > 0.65)
        heard = rig.guard.received["cmd"]
        rig.send(0.4, 0.0)
        assert rig.spin(lambda: rig.guard.received["cmd"] > heard)
        # stopped for the band, by this command or by the guard's own timer
        # before it; a start-up stop on stale inputs may have come first,
        # when the timer judged before the first inputs: then the band adds
        # no trip, only its count
        g = rig.guard.guard
        assert g.stopped and g.counts["band_exceeded"] >= 1
        assert g.trips["band_exceeded"] + g.trips["leader_stale"] == 1
        assert rig.spin(lambda: rig.out)
        assert rig.out[-1].linear.x == 0.0
        rig.healthy_inputs(d=0.5)
        assert rig.spin(lambda: rig.guard.guard.distance() < 0.55)
        n = len(rig.out)
        rig.send(0.4, 0.0)                   # healthy, not yet released
        assert rig.spin(lambda: len(rig.out) > n)
        assert rig.out[n].linear.x == 0.0
        rig.spin(lambda: False, 0.4)
        rig.healthy_inputs(d=0.5)
        rig.spin(lambda: False, 0.1)
        n = len(rig.out)
        rig.send(0.4, 0.0)
        assert rig.spin(lambda: len(rig.out) > n)
        assert rig.out[-1].linear.x == 0.4
    finally:
        rig.close()


@pytest.mark.parametrize("overrides, needle", [
    ({"guard.status_timeout": 0.0}, "guard.status_timeout"),
    ({"guard.band_margin": -0.1}, "guard.band_margin"),
    ({"leader.accel_max": 0.0}, "leader.accel_max"),
    ({"controller.d_min": 0.7}, "controller.d_min"),
])
def test_bad_parameters_fail_at_start_up(ros_context, overrides, needle):
    with pytest.raises(ParameterError) as err:
        CarryGuardNode(context=ros_context, parameter_overrides=[
            Parameter(k, value=v) for k, v in overrides.items()])
    assert needle in str(err.value)
