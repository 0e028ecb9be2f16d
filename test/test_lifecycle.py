"""The controller as a managed (lifecycle) node, in process: transitions
over its services, a bad parameter failing configure, a refused transition,
the deactivation brake, the lifecycle state in the status record and
/diagnostics, and the markers it publishes."""

from __future__ import annotations

import numpy as np
import pytest

from ros_helpers import ros, ros_domain  # noqa: F401  (fixtures)
from bad_input_cases import MS, ControllerProbe  # noqa: E402

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from visualization_msgs.msg import Marker  # noqa: E402

from carry_follower.io import markers as mk  # noqa: E402
from carry_follower.control import status as st  # noqa: E402
from carry_follower.control.model import deadbeat_brake  # noqa: E402
from carry_follower.nodes.follower_controller import (  # noqa: E402
    ACTIVE, COMPILED_STEP_ENV, FINALIZED, INACTIVE, UNCONFIGURED,
    FollowerControllerNode)
from carry_follower.params import ParameterError  # noqa: E402
from carry_follower.ros.convert import state_to_odometry  # noqa: E402
from carry_follower.ros.lifecycle import LifecycleClient  # noqa: E402


def _managed(ros, **params):
    overrides = [Parameter("autostart", value=False)]
    overrides += [Parameter(k, value=v) for k, v in params.items()]
    node = ros.add(FollowerControllerNode(context=ros.context,
                                          parameter_overrides=overrides))
    client_node = ros.add(Node("lifecycle_test", context=ros.context))
    diags = []
    client_node.create_subscription(DiagnosticArray, "/diagnostics",
                                    diags.append, 100)
    spin = lambda: ros.executor.spin_once(timeout_sec=0.02)  # noqa: E731
    return node, LifecycleClient(client_node, "follower_controller", spin), \
        diags


def _diag_state(diags):
    kv = {v.key: v.value for v in diags[-1].status[0].values}
    return kv["lifecycle_state"]


def test_transitions_over_the_services(ros):
    node, lc, diags = _managed(ros, diagnostics_period=0.05)
    assert lc.state() == (UNCONFIGURED, "unconfigured")
    assert ros.spin_until(lambda: diags and _diag_state(diags)
                          == "unconfigured")
    # Not available here: refused with the ROS error, the node lives on.
    assert lc.change("activate") is False
    assert lc.change("deactivate") is False
    assert lc.state()[0] == UNCONFIGURED
    assert lc.change("configure")
    assert lc.state() == (INACTIVE, "inactive")
    assert node.core is not None
    assert lc.change("activate")
    assert lc.state() == (ACTIVE, "active")
    assert node._timer is not None and not node._timer.is_canceled()
    assert lc.change("configure") is False      # not from active
    assert lc.change("deactivate")
    assert lc.change("cleanup")
    assert lc.state()[0] == UNCONFIGURED and node.core is None
    assert ros.spin_until(lambda: _diag_state(diags) == "unconfigured")
    assert lc.change("configure") and lc.change("activate")
    assert lc.change("shutdown")
    assert lc.state() == (FINALIZED, "finalized")
    assert ros.spin_until(lambda: _diag_state(diags) == "finalized")
    assert lc.change("configure") is False


def test_a_bad_parameter_fails_configure_naming_it(ros):
    node, lc, _ = _managed(ros, **{"controller.d_min": 0.7})
    assert lc.change("configure") is False
    assert lc.state()[0] == UNCONFIGURED
    assert "controller.d_min" in node.configure_error
    assert "d_max" in node.configure_error


def test_autostart_with_a_bad_parameter_fails_the_start(ros):
    with pytest.raises(ParameterError, match="controller.d_min"):
        FollowerControllerNode(context=ros.context, parameter_overrides=[
            Parameter("controller.d_min", value=0.7)])


def test_band_is_checked_while_unconfigured(ros):
    node, lc, _ = _managed(ros)
    res = node.set_parameters_atomically(
        [Parameter("controller.d_max", value=0.48)])
    assert not res.successful and "d_des" in res.reason
    res = node.set_parameters_atomically(
        [Parameter("controller.d_min", value=0.45),
         Parameter("controller.d_max", value=0.55)])
    assert res.successful
    assert lc.change("configure")
    assert (node.core.ctrl.d_min, node.core.ctrl.d_max) == (0.45, 0.55)


def _follower(probe, twist, dt_ns=10 * MS):
    from bad_input_cases import FOLLOWER_POSE
    return state_to_odometry(probe.now - dt_ns, "odom", "follower/base_link",
                             FOLLOWER_POSE, twist)


def _instant(p) -> dict:
    """One control instant as the timer or lockstep trigger runs it."""
    p.node._step(p.now)
    return p.status[-1]


def test_deactivate_brakes_to_rest_then_zero_and_quiet(ros):
    p = ControllerProbe(ros.context)
    node = p.node
    try:
        p.feed_good()
        rec = _instant(p)
        assert rec["lifecycle_state"] == ACTIVE
        assert rec["source"] == st.SOURCE_CODE["qp"]
        assert node.trigger_deactivate().name == "SUCCESS"
        assert node.lifecycle_state == INACTIVE
        # Still moving: the deadbeat brake on the measured twist.
        p.set_time(p.now + 50 * MS)
        p.feed_good()
        rec = _instant(p)
        assert rec["source"] == st.SOURCE_CODE["lifecycle_brake"]
        assert rec["lifecycle_state"] == INACTIVE
        c = node.core
        want = deadbeat_brake(c.ad, c.bd, np.array([0.3, 0.1]),
                              c.robot.torque_min, c.robot.torque_max)
        got = p.torques[-1]
        np.testing.assert_allclose([got[node.order[0]], got[node.order[1]]],
                                   want, rtol=0, atol=1e-12)
        # At rest: zero torque, one last record, then nothing.
        p.set_time(p.now + 50 * MS)
        p.odom("follower", _follower(p, [0.001, 0.0]))
        rec = _instant(p)
        assert rec["source"] == st.SOURCE_CODE["lifecycle_zero"]
        assert p.torques[-1] == [0.0, 0.0]
        n_t, n_s = len(p.torques), len(p.status)
        for _ in range(3):
            p.set_time(p.now + 50 * MS)
            p.feed_good()
            node._step(p.now)
        assert (len(p.torques), len(p.status)) == (n_t, n_s)
        # Re-activated: the QP at the next step, states were kept.
        assert node.trigger_activate().name == "SUCCESS"
        p.set_time(p.now + 50 * MS)
        p.feed_good()
        rec = _instant(p)
        assert rec["source"] == st.SOURCE_CODE["qp"]
        assert rec["readiness"] == st.ENGAGED
        assert rec["lifecycle_state"] == ACTIVE
    finally:
        p.close()


def test_markers_each_marked_step(ros):
    p = ControllerProbe(ros.context, markers_rate=10.0, markers_frame="map")
    got = []
    p._wrap(p.node.marker_pub, got.append)
    try:
        for k in range(6):
            p.set_time(p.now + 50 * MS)
            p.feed_good()
            p.step()
        assert len(got) == 3  # 10 Hz of a 20 Hz loop
        msg = got[-1]
        if isinstance(msg, bytes):      # published as CDR
            from rclpy.serialization import deserialize_message
            from visualization_msgs.msg import MarkerArray
            msg = deserialize_message(msg, MarkerArray)
        assert {m.ns for m in msg.markers} == set(mk.KINDS)
        assert all(m.header.frame_id == "map" for m in msg.markers)
        c = p.node.core.ctrl
        rings = [m for m in msg.markers if m.ns == mk.NS_BAND]
        for m, r in zip(rings, (c.d_min, c.d_des, c.d_max)):
            assert np.hypot(m.points[5].x, m.points[5].y) == pytest.approx(r)
            # the leader as the step used it: its state 10 ms old, carried
            # forward to the control instant at 0.5 m/s along +y
            assert (m.pose.position.x, m.pose.position.y) == pytest.approx(
                (1.0, 1.005), abs=1e-9)
        paths = [m for m in msg.markers if m.ns == mk.NS_PREDICTED]
        n = len(p.node.last_result.pred_times)  # horizon x points per step
        assert n >= c.horizon
        assert [len(m.points) for m in paths] == [n + 1] * 2
        assert all(m.action == Marker.ADD for m in paths)
        text = [m for m in msg.markers if m.ns == mk.NS_DISTANCE][0]
        assert text.text.startswith(
            f"D = {p.node.last_result.distance:.3f} m")
    finally:
        p.close()


def test_markers_off(ros):
    p = ControllerProbe(ros.context, markers_rate=0.0)
    got = []
    p._wrap(p.node.marker_pub, got.append)
    try:
        p.feed_good()
        p.step()
        assert got == []
    finally:
        p.close()


@pytest.mark.parametrize("params, compiled", [
    ({}, True), ({"compiled_step": False}, False), ({"lockstep": True}, False)])
def test_the_free_running_controller_steps_with_the_compiled_loops(
        ros, monkeypatch, params, compiled):
    """``compiled_step`` (control/kernels.py): on by default free-running;
    off when asked, and in lockstep, which must equal the core bit for
    bit."""
    monkeypatch.delenv(COMPILED_STEP_ENV, raising=False)
    node, lc, _ = _managed(ros, **params)
    assert lc.change("configure") is True
    assert node.compiled is compiled
    assert node.core.predictor.kernels is compiled
    assert node.core.qp.kernels is compiled


def test_the_suite_s_variable_turns_the_compiled_loops_off(ros,
                                                           monkeypatch):
    monkeypatch.setenv(COMPILED_STEP_ENV, "0")
    node, lc, _ = _managed(ros)
    assert lc.change("configure") is True
    assert node.compiled is False and not node.core.predictor.kernels


def test_without_numba_the_controller_steps_with_numpy(ros, monkeypatch):
    from carry_follower.control import kernels
    monkeypatch.delenv(COMPILED_STEP_ENV, raising=False)
    monkeypatch.setattr(kernels, "numba", None)
    node, lc, _ = _managed(ros)
    assert lc.change("configure") is True
    assert node.compiled is False and not node.core.predictor.kernels
    assert not node.core.qp.kernels
