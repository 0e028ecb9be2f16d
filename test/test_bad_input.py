"""Bad input, fuzzed: the controller node fed random and malformed odometry,
random parameter sets through its set-parameters service, and the plant
fed wrong-length and non-finite torques.  Never a crash, never a
non-finite or out-of-limit torque, every rejection counted; and the named
cases of the table in docs/faults.md, each run and checked."""

from __future__ import annotations

import math
import os
import re
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from ros_helpers import ros, ros_domain  # noqa: F401  (fixtures)

from carry_follower.params import paper_faithful_overrides

from bad_input_cases import (CASES, MS, T0, ControllerProbe,  # noqa: E402
                             PlantProbe, render_table)

pytestmark = pytest.mark.ros

FAULTS_PAGE = Path(__file__).resolve().parents[1] / "docs" / "faults.md"
FUZZ = settings(deadline=None, max_examples=40,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])


# -- the named cases ------------------------------------------------------------

@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_named_bad_input_case(ros, case):  # noqa: F811
    assert case.run(ros.context) == case.expected


def test_docs_table_is_the_named_cases():
    assert len(CASES) >= 25
    text = FAULTS_PAGE.read_text()
    m = re.search(r"<!-- bad-input-table -->\n(.*?)\n<!-- /bad-input-table"
                  r" -->", text, re.S)
    assert m, "docs/faults.md lacks the bad-input table markers"
    assert m.group(1) == render_table(), (
        "docs/faults.md table differs from test/bad_input_cases.py; regenerate "
        "with: .venv/bin/python test/bad_input_cases.py")


def test_a_flood_of_rejected_odometry_logs_once(ros, monkeypatch):  # noqa: F811
    """200 rejected messages within a second: one warning, and rclpy's
    logger (which finds its caller's frame on every call, printed or
    throttled) is called once, not 200 times."""
    import rclpy.impl.rcutils_logger as rcutils_logger
    calls = []
    real = rcutils_logger._find_caller

    def counting(frame):
        calls.append(1)
        return real(frame)
    probe = ControllerProbe(ros.context)
    try:
        monkeypatch.setattr(rcutils_logger, "_find_caller", counting)
        for i in range(200):
            msg = probe.good("leader", T0 - i * MS)
            msg.pose.pose.position.x = math.nan
            probe.odom("leader", msg)
        monkeypatch.setattr(rcutils_logger, "_find_caller", real)
        assert probe.node.rejected == {"leader_non_finite": 200}
        assert len(calls) == 1
    finally:
        probe.close()


# -- odometry -------------------------------------------------------------------

ODD = [math.nan, math.inf, -math.inf, 1e300, -1e300, 1e20, 2e6, -2e6, 150.0,
       0.0, -0.0, 5e-324]
value = st.one_of(st.floats(-5.0, 5.0), st.sampled_from(ODD),
                  st.floats(allow_nan=True, allow_infinity=True))


@st.composite
def quaternion(draw):
    yaw = draw(st.floats(-10.0, 10.0))
    unit = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
    kind = draw(st.sampled_from(["unit", "unit", "zero", "scaled", "any"]))
    if kind == "unit":
        return unit
    if kind == "zero":
        return (0.0, 0.0, 0.0, 0.0)
    if kind == "scaled":
        k = draw(st.sampled_from([0.5, 2.0, 1e-9, 1e10, 1.0005, 0.999]))
        return tuple(k * c for c in unit)
    return tuple(draw(value) for _ in range(4))


@st.composite
def stamp(draw, now_ns):
    """(sec, nanosec) near now, far away, or malformed."""
    kind = draw(st.sampled_from(["near", "near", "near", "past", "future",
                                 "raw"]))
    if kind == "near":
        t = now_ns + draw(st.integers(-1_000, 300)) * MS
    elif kind == "past":
        t = draw(st.integers(-2 ** 31 * 10 ** 9, now_ns))
    elif kind == "future":
        t = draw(st.integers(now_ns, (2 ** 31 - 1) * 10 ** 9))
    else:
        return (draw(st.integers(-2 ** 31, 2 ** 31 - 1)),
                draw(st.integers(0, 2 ** 32 - 1)))
    return (t // 10 ** 9, t % 10 ** 9)


@st.composite
def odometry(draw, now_ns):
    from carry_follower.ros.convert import state_to_odometry
    which = draw(st.sampled_from(["leader", "follower"]))
    msg = state_to_odometry(0, "odom", f"{which}/base_link",
                            [0.0, 0.0, 0.0], [0.0, 0.0])
    msg.header.stamp.sec, msg.header.stamp.nanosec = draw(stamp(now_ns))
    msg.header.frame_id = draw(st.one_of(
        st.sampled_from(["odom"] * 6 + ["", "map", "Odom", "odom ", "/odom"]),
        st.text(max_size=6)))
    p, tw = msg.pose.pose.position, msg.twist.twist
    normal = draw(st.booleans())
    for obj, attr in ((p, "x"), (p, "y"), (p, "z"), (tw.linear, "x"),
                      (tw.linear, "y"), (tw.angular, "z")):
        v = draw(st.floats(-3.0, 3.0)) if normal else draw(value)
        setattr(obj, attr, 0.0 if attr == "z" and obj is p and normal
                else v)
    o = msg.pose.pose.orientation
    o.x, o.y, o.z, o.w = draw(quaternion())
    return which, msg


def expected_verdict(msg, which, now_ns, held, fresh) -> str:
    """What the controller must do with ``msg``: the counter it bumps, or
    'held'.  Written from the rules in docs/faults.md, independently of the node."""
    from carry_follower.ros.convert import (MAX_ABS_POSITION, MAX_ABS_RATE,
                                            MAX_ABS_SPEED, QUAT_NORM_TOL)
    h = msg.header
    if h.frame_id != "odom":
        return "wrong_frame"
    if h.stamp.nanosec >= 10 ** 9:
        return "bad_stamp"
    p, q, tw = msg.pose.pose.position, msg.pose.pose.orientation, \
        msg.twist.twist
    vals = [p.x, p.y, p.z, q.x, q.y, q.z, q.w, tw.linear.x, tw.linear.y,
            tw.angular.z]
    if not all(math.isfinite(v) for v in vals):
        return "non_finite"
    if abs(math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w) - 1.0) \
            > QUAT_NORM_TOL:
        return "bad_quaternion"
    if max(abs(p.x), abs(p.y), abs(p.z)) > MAX_ABS_POSITION or max(
            abs(tw.linear.x), abs(tw.linear.y)) > MAX_ABS_SPEED or abs(
            tw.angular.z) > MAX_ABS_RATE:
        return "out_of_range"
    t = h.stamp.sec * 10 ** 9 + h.stamp.nanosec
    if t - now_ns > 0.1e9:
        return "future_stamp"
    if held is not None and t <= held and fresh:
        return "duplicate" if t == held else "out_of_order"
    return "held"


@st.composite
def operations(draw):
    """A sequence of: odometry, bursts of 1000, clock moves (also back),
    and control steps.  Messages are drawn relative to the clock as it
    will be then."""
    ops, now = [], T0
    for _ in range(draw(st.integers(1, 25))):
        kind = draw(st.sampled_from(["odom"] * 10 + ["step"] * 6
                                    + ["tick"] * 4 + ["back", "burst"]))
        if kind == "odom":
            ops.append(("odom", *draw(odometry(now))))
        elif kind == "burst":
            ops.append(("burst", *draw(odometry(now))))
        elif kind == "tick":
            dt = draw(st.integers(1, 700)) * MS
            now += dt
            ops.append(("clock", now))
        elif kind == "back":
            now -= draw(st.integers(1, 10_000)) * MS
            ops.append(("clock", now))
        else:
            ops.append(("step",))
    return ops


MODES = {
    "default": {},  # predictive band, feed-forward reference, DAQP
    # the paper's method (its rate and horizon too), OSQP
    "paper_osqp": {k: v for k, v in paper_faithful_overrides().items()
                   if k.startswith("controller.")},
}


@pytest.mark.parametrize("mode", list(MODES))
def test_fuzzed_odometry_never_crashes_and_is_counted(ros, mode):  # noqa: F811
    probe = ControllerProbe(ros.context, **MODES[mode])
    node = probe.node
    robot = node.core.robot
    stale, tol = node.stale_timeout * 1e9, node.future_tolerance * 1e9
    runs = []
    try:
        @settings(FUZZ, max_examples=15)
        @given(operations())
        def check(ops):
            runs.append(1)
            node.states = {"leader": None, "follower": None}
            node.rejected.clear()
            node.received = {"leader": 0, "follower": 0}
            probe.torques.clear()
            probe.status.clear()
            probe.set_time(T0)
            held = {"leader": None, "follower": None}
            expect: dict[str, int] = {}
            sent = {"leader": 0, "follower": 0}
            kept = {"leader": 0, "follower": 0}

            def is_fresh(which):
                h = held[which]
                return (h is not None and probe.now - h <= stale
                        and h - probe.now <= tol)

            def send(which, msg):
                verdict = expected_verdict(msg, which, probe.now,
                                           held[which], is_fresh(which))
                probe.odom(which, msg)
                sent[which] += 1
                if verdict == "held":
                    kept[which] += 1
                    held[which] = (msg.header.stamp.sec * 10 ** 9
                                   + msg.header.stamp.nanosec)
                else:
                    key = f"{which}_{verdict}"
                    expect[key] = expect.get(key, 0) + 1

            for op in ops:
                if op[0] == "odom":
                    send(op[1], op[2])
                elif op[0] == "burst":
                    for _ in range(1000):
                        send(op[1], op[2])
                elif op[0] == "clock":
                    probe.set_time(op[1])
                else:
                    row = probe.step()
                    u = np.array(probe.torques[-1])
                    assert np.all(np.isfinite(u)), u
                    assert np.all(u >= robot.torque_min) and np.all(
                        u <= robot.torque_max), u
                    assert all(math.isfinite(v) for v in row.values())
                    source = int(row["source"])
                    from carry_follower.control import status as s
                    if not is_fresh("follower"):
                        assert source == s.SOURCE_CODE["stale_zero"]
                        assert list(u) == [0.0, 0.0]
                    elif not is_fresh("leader"):
                        assert source == s.SOURCE_CODE["stale_brake"]
                    else:
                        assert s.SOURCES[source] in (
                            "qp", "previous_plan", "brake")
                # Every message is held or counted, by the right reason.
                assert node.rejected == expect
                for which in sent:
                    assert node.received[which] == sent[which]
                    assert sent[which] == kept[which] + sum(
                        v for k, v in expect.items()
                        if k.startswith(which + "_"))
                for which in held:
                    assert (node.states[which] is None) == \
                        (held[which] is None)
                    if held[which] is not None:
                        assert node.states[which][0] == held[which]
        check()
        assert len(runs) >= 10  # the examples really ran
    finally:
        probe.close()


# -- parameters through the service -----------------------------------------------

NAMES = ["controller.d_min", "controller.d_des", "controller.d_max"] * 3 + [
    "controller.horizon", "robot.mass", "stale_timeout", "frame_id",
    "controller.no_such"]
pvalue = st.one_of(
    st.floats(0.0, 1.2), st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.1, 1e300, 5e-324, math.nan, math.inf]),
    st.integers(-3, 3), st.text(max_size=4), st.booleans(),
    st.lists(st.floats(0, 1), max_size=3), st.none())


def test_fuzzed_parameters_through_the_service(ros):  # noqa: F811
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    from carry_follower.params import (BAND_MAX, ParameterError,
                                       check_band)
    # A namespace of its own: no other node on this DDS domain answers.
    probe = ControllerProbe(
        ros.context, namespace=f"/params_{os.getpid()}_"
                               f"{time.monotonic_ns() % 10**6}")
    node = ros.add(probe.node)
    client_node = ros.add(Node("param_fuzzer", context=ros.context))
    client = AsyncParameterClient(client_node, node.get_fully_qualified_name())
    assert ros.spin_until(client.services_are_ready, 20.0)
    robot = node.core.robot
    runs = []
    try:
        @settings(deadline=None, max_examples=40,
                  suppress_health_check=[HealthCheck.function_scoped_fixture,
                                         HealthCheck.too_slow])
        @given(st.lists(st.tuples(st.sampled_from(NAMES), pvalue),
                        min_size=1, max_size=3), st.booleans())
        @example([("controller.d_min", 101.0), ("controller.d_min", 0.5)],
                 True)
        def check(pairs, atomically):
            runs.append(1)
            c0 = node.core.ctrl
            band = {"controller.d_min": c0.d_min,
                    "controller.d_des": c0.d_des,
                    "controller.d_max": c0.d_max}
            params = [Parameter(k, value=v) for k, v in pairs]

            def ok_band(b, ps):
                """Would this set be accepted, from band ``b``?"""
                b = dict(b)
                # rclpy refuses a wrong type anywhere in the set; the node
                # judges the set it would end with (a name given twice:
                # the last value)
                if any(p.name not in b or not isinstance(p.value, float)
                       for p in ps):
                    return None
                # rclpy checks every value given against the declared
                # range [0, BAND_MAX] (NaN is outside it), a name given
                # twice too (hypothesis found d_min = 101 then 0.5 refused)
                if any(not (0.0 <= p.value <= BAND_MAX or math.isclose(
                        p.value, BAND_MAX, rel_tol=Node.PARAM_REL_TOL))
                       for p in ps):
                    return None
                for p in {p.name: p for p in ps}.values():
                    v = p.value
                    if not math.isfinite(v) or not 0 < v <= BAND_MAX:
                        return None
                    b[p.name] = v
                try:
                    check_band(b["controller.d_min"], b["controller.d_des"],
                               b["controller.d_max"])
                except ParameterError:
                    return None
                return b
            if atomically:
                future = client.set_parameters_atomically(params)
            else:
                future = client.set_parameters(params)
            assert ros.spin_until(future.done, 20.0), "no answer"
            resp = future.result()
            if atomically:
                want = ok_band(band, params)
                assert resp.result.successful == (want is not None), (
                    pairs, resp.result.reason)
                if want is not None:
                    band = want
            else:
                assert len(resp.results) == len(params)
                for p, r in zip(params, resp.results):
                    want = ok_band(band, [p])
                    assert r.successful == (want is not None), (
                        p.name, p.value, r.reason)
                    if want is not None:
                        band = want
            c = node.core.ctrl
            assert (c.d_min, c.d_des, c.d_max) == (
                band["controller.d_min"], band["controller.d_des"],
                band["controller.d_max"])
            # The node still steps, and its torque stays in the limits.
            probe.feed_good()
            probe.set_time(probe.now + 50 * MS)
            probe.feed_good()
            row = probe.step()
            u = np.array(probe.torques[-1])
            assert np.all(np.isfinite(u)) and np.all(
                np.abs(u) <= robot.torque_max), u
            assert all(math.isfinite(v) for v in row.values())
        check()
        assert len(runs) >= 10  # the examples really ran
    finally:
        ros.remove(client_node)


# -- torques into the plant ----------------------------------------------------------

def test_fuzzed_torques_into_the_plant(ros):  # noqa: F811
    probe = PlantProbe(ros.context)
    sim = probe.node
    r = sim.robot
    runs = []
    try:
        @FUZZ
        @given(st.lists(st.tuples(
            st.lists(value, max_size=5),
            st.integers(0, 300).map(lambda k: k * MS)), min_size=1, max_size=20))
        def check(seq):
            runs.append(1)
            sim.rejected.clear()
            expect: dict[str, int] = {}
            for data, dt in seq:
                accepted = len(data) == 2 and all(math.isfinite(x)
                                                  for x in data)
                before = sim.torque_count
                probe.torque(data)
                if accepted:
                    assert sim.torque_count == before + 1
                    want = np.clip([data[sim.order[0]], data[sim.order[1]]],
                                   r.torque_min, r.torque_max)
                    np.testing.assert_array_equal(
                        sim.applied_torque(sim.now_ns), want)
                else:
                    reason = ("wrong_length" if len(data) != 2
                              else "non_finite")
                    expect[reason] = expect.get(reason, 0) + 1
                    assert sim.torque_count == before
                probe.advance(dt)
                u = sim.applied_torque(sim.now_ns)
                assert np.all(np.isfinite(u))
                assert np.all(u >= r.torque_min) and np.all(u <= r.torque_max)
                assert np.all(np.isfinite(sim.state)), sim.state
                assert sim.rejected == expect
        check()
        assert len(runs) >= 10  # the examples really ran
    finally:
        probe.close()


# -- a burst over DDS ---------------------------------------------------------------

def test_burst_of_1000_malformed_messages_over_dds(ros):  # noqa: F811
    """1000 malformed odometry messages published at once through a real
    topic: the node survives, keeps stepping on its timer, every message it
    was handed is held or counted, and every torque is finite and zero
    (no valid follower state)."""
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray

    from carry_follower.nodes.follower_controller import \
        FollowerControllerNode
    from carry_follower.ros.convert import state_to_odometry
    # A namespace of its own: nothing else on this machine's DDS domain
    # can publish into these topics.
    ns = f"/burst_{os.getpid()}_{time.monotonic_ns() % 10**6}"
    ctrl = ros.add(FollowerControllerNode(
        context=ros.context, namespace=ns,
        parameter_overrides=[Parameter("stale_timeout", value=0.5)]))
    io = ros.add(Node("burster", context=ros.context, namespace=ns))
    pub = io.create_publisher(Odometry, "follower/odom", QoSProfile(
        depth=1000, reliability=ReliabilityPolicy.RELIABLE))
    torques = []
    io.create_subscription(Float64MultiArray, "follower/wheel_torques",
                           lambda m: torques.append(list(m.data)), 1000)
    assert ros.spin_until(lambda: pub.get_subscription_count() > 0
                          and torques, 10.0)
    kinds = [("pose.pose.position.x", math.nan), ("twist.twist.linear.x",
                                                  1e300),
             ("pose.pose.orientation.w", 0.0), ("header.frame_id", "")]
    now = ctrl.get_clock().now().nanoseconds
    for i in range(1000):
        msg = state_to_odometry(now, "odom", "follower/base_link",
                                [0.0, 0.0, 0.0], [0.0, 0.0])
        path, v = kinds[i % len(kinds)]
        obj = msg
        *head, last = path.split(".")
        for h in head:
            obj = getattr(obj, h)
        setattr(obj, last, v)
        pub.publish(msg)
    steps0 = ctrl.steps
    seen = {"n": -1, "t": time.monotonic()}

    def settled():
        """Nothing new for 1 s."""
        n = ctrl.received["follower"]
        if n != seen["n"]:
            seen["n"], seen["t"] = n, time.monotonic()
        return time.monotonic() - seen["t"] > 1.0
    assert ros.spin_until(settled, 30.0)
    received = ctrl.received["follower"]
    # The subscription keeps the newest 100 (its depth) of a burst
    # published faster than it is read; those it was handed are counted.
    assert 100 <= received <= 1000
    rejected = {k: v for k, v in ctrl.rejected.items()
                if k.startswith("follower_")}
    assert sum(rejected.values()) == received, rejected
    assert set(rejected) == {"follower_non_finite", "follower_out_of_range",
                             "follower_bad_quaternion",
                             "follower_wrong_frame"}
    assert ctrl.steps > steps0
    assert torques and all(t == [0.0, 0.0] for t in torques)
