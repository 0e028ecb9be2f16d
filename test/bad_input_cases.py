"""Named bad-input cases for the controller and the plant, and the table
docs/faults.md carries.

Each case is a stimulus applied to a fresh node (in-process, on a clock the
case sets); what the node did is *observed* (counters, the next control
step's torque source, the torque the plant applies) and turned into the
table's cells.  ``test_bad_input.py`` runs every case and checks the
observation against the expected cells here, and checks that the docs'
table is :func:`render_table` of these cases, so the table cannot drift
from what the nodes do.

Print the table: ``.venv/bin/python test/bad_input_cases.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

#: The clock when a case starts [ns]: 1000 s.
T0 = 1_000_000_000_000
MS = 1_000_000

LEADER_POSE, LEADER_TWIST = [1.0, 1.0, math.pi / 2], [0.5, 0.0]
FOLLOWER_POSE, FOLLOWER_TWIST = [1.0, 0.5, math.pi / 2], [0.3, 0.1]


class ControllerProbe:
    """A ``follower_controller`` node driven by direct calls of its own
    callbacks on a clock set by hand (ROS time override), with every
    published torque and status record captured at its publisher."""

    def __init__(self, context, namespace: str = "", **params):
        from rclpy.parameter import Parameter

        from carry_follower.nodes.follower_controller import \
            FollowerControllerNode
        overrides = [Parameter("use_sim_time", value=True)]
        overrides += [Parameter(k, value=v) for k, v in params.items()]
        self.node = FollowerControllerNode(context=context,
                                           namespace=namespace,
                                           parameter_overrides=overrides)
        self.torques: list[list[float]] = []
        self.status: list[dict] = []
        self._wrap(self.node.torque_pub,
                   lambda m: self.torques.append(list(m.data)))
        self._wrap(self.node.status_pub, self._keep_status)
        self.set_time(T0)

    @staticmethod
    def _wrap(pub, keep):
        from rclpy.serialization import deserialize_message
        real = pub.publish

        def publish(msg):
            # the node publishes CDR bytes; read them as its readers do
            keep(deserialize_message(msg, pub.msg_type)
                 if isinstance(msg, bytes) else msg)
            real(msg)
        pub.publish = publish

    def _keep_status(self, msg):
        from carry_follower.control import status as st
        row = st.decode_many(msg.layout.dim[0].label, [msg.data])
        self.status.append({k: float(v[0]) for k, v in row.items()})

    def set_time(self, t_ns: int) -> None:
        from rclpy.time import Time
        self.now = int(t_ns)
        self.node.get_clock().set_ros_time_override(
            Time(nanoseconds=self.now))

    def odom(self, which: str, msg) -> None:
        self.node._on_odom(which, msg)

    def step(self) -> dict:
        self.node.control_step(self.now)
        return self.status[-1]

    def good(self, which: str, stamp_ns: int | None = None):
        from carry_follower.ros.convert import state_to_odometry
        pose, twist = ((LEADER_POSE, LEADER_TWIST) if which == "leader"
                       else (FOLLOWER_POSE, FOLLOWER_TWIST))
        return state_to_odometry(self.now - 10 * MS if stamp_ns is None
                                 else stamp_ns, "odom",
                                 f"{which}/base_link", pose, twist)

    def feed_good(self) -> None:
        self.odom("leader", self.good("leader"))
        self.odom("follower", self.good("follower"))

    def close(self) -> None:
        self.node.destroy_node()


class PlantProbe:
    """A ``follower_sim`` node driven by direct calls of its torque
    callback and its integration, on simulated time."""

    def __init__(self, context, **params):
        from rclpy.parameter import Parameter

        from carry_follower.nodes.follower_sim import FollowerSim
        overrides = [Parameter("use_sim_time", value=True),
                     Parameter("lockstep", value=True)]
        overrides += [Parameter(k, value=v) for k, v in params.items()]
        self.node = FollowerSim(context=context,
                                parameter_overrides=overrides)
        self.node._advance_to(T0, publish_each=False)

    def torque(self, data) -> None:
        from std_msgs.msg import Float64MultiArray
        self.node._on_torque(Float64MultiArray(data=list(data)))

    def advance(self, dt_ns: int) -> None:
        self.node._advance_to(self.node.now_ns + int(dt_ns),
                              publish_each=False)

    def applied(self) -> np.ndarray:
        """What the motors apply now, in message (wheel_joints) order."""
        u = self.node.applied_torque(self.node.now_ns)
        out = [0.0, 0.0]
        out[self.node.order[0]], out[self.node.order[1]] = u
        return np.array(out)

    def close(self) -> None:
        self.node.destroy_node()


# -- observations -> table cells ----------------------------------------------

def _counter_cell(before: dict, after: dict) -> str:
    delta = {k: after.get(k, 0) - before.get(k, 0) for k in after}
    delta = {k: v for k, v in delta.items() if v}
    if not delta:
        return "accepted"
    return "rejected: " + ", ".join(
        f"`{k}`" + (f" x{v}" if v != 1 else "") for k, v in sorted(
            delta.items()))


def _source_cell(row: dict) -> str:
    from carry_follower.control import status as st
    name = st.SOURCES[int(row["source"])]
    return {"qp": "QP torque (`qp`)",
            "previous_plan": "previous plan (`previous_plan`)",
            "brake": "brake (`brake`)",
            "stale_brake": "brakes: leader stale (`stale_brake`)",
            "stale_zero": "zero torque: follower stale (`stale_zero`)",
            }[name]


@dataclass
class Case:
    name: str
    target: str          # 'controller odometry', 'controller parameters', 'plant torque'
    stimulus: str        # what is sent, for the table
    run: Callable        # (context) -> (input cell, result cell)
    expected: tuple[str, str]
    params: dict = field(default_factory=dict)


def _odom_case(which: str, mutate, prior: bool = True, repeat: int = 1,
               before_step_ns: int = 0):
    """Good states first, stamped 10 ms ago (unless ``prior`` is false),
    then ``repeat`` copies of a good ``which`` message stamped now and
    changed by ``mutate(msg, i)``, then
    the clock advances ``before_step_ns`` and one control step runs."""
    def run(context):
        p = ControllerProbe(context)
        try:
            if prior:
                p.feed_good()
            else:
                p.odom("follower" if which == "leader" else "leader",
                       p.good("follower" if which == "leader"
                              else "leader"))
            before = dict(p.node.rejected)
            received = p.node.received[which]
            for i in range(repeat):
                msg = p.good(which, p.now)  # newer than the one held
                mutate(msg, i)
                p.odom(which, msg)
            assert p.node.received[which] == received + repeat
            cell = _counter_cell(before, p.node.rejected)
            if cell == "accepted" and repeat > 1:
                cell = f"accepted x{repeat}"
            p.set_time(p.now + before_step_ns)
            row = p.step()
            return cell, _check_torque(p, row)
        finally:
            p.close()
    return run


def _check_torque(p: ControllerProbe, row: dict) -> str:
    u = np.array(p.torques[-1])
    r = p.node.core.robot
    assert np.all(np.isfinite(u)), u
    assert np.all(u >= r.torque_min) and np.all(u <= r.torque_max), u
    assert all(math.isfinite(v) for v in row.values()), row
    return _source_cell(row)


def _clock_case(dt_ns: int, feed: str = "", bad=None):
    """Good states, then the clock moves by ``dt_ns`` (negative: back) in
    10 ms ticks, each with good ``feed`` odometry and, with ``bad =
    (which, mutate)``, a changed message; a control step every tick."""
    def run(context):
        p = ControllerProbe(context)
        try:
            p.feed_good()
            before = dict(p.node.rejected)
            if dt_ns > 0:
                for _ in range(dt_ns // (10 * MS)):
                    p.set_time(p.now + 10 * MS)
                    if feed:
                        p.odom(feed, p.good(feed, p.now))
                    if bad:
                        msg = p.good(bad[0], p.now)
                        bad[1](msg, 0)
                        p.odom(bad[0], msg)
                    _check_torque(p, p.step())
            else:
                p.set_time(p.now + dt_ns)
            cell = _counter_cell(before, p.node.rejected)
            if cell == "accepted" and not feed:
                cell = "none sent"
            return cell, _check_torque(p, p.step())
        finally:
            p.close()
    return run


def _param_case(params: dict, atomically: bool = True):
    """Good states, then ``params`` through the node's set-parameters
    handling (the service's path); one step."""
    def run(context):
        from rclpy.exceptions import ParameterNotDeclaredException
        from rclpy.parameter import Parameter
        p = ControllerProbe(context)
        try:
            p.feed_good()
            band = (p.node.core.ctrl.d_min, p.node.core.ctrl.d_des,
                    p.node.core.ctrl.d_max)
            plist = [Parameter(k, value=v) for k, v in params.items()]
            try:
                res = p.node.set_parameters_atomically(plist)
                ok, reason = res.successful, res.reason
            except ParameterNotDeclaredException as exc:
                # What the parameter service answers for this exception.
                ok, reason = False, f"not declared {exc}"
            c = p.node.core.ctrl
            if ok:
                cell = "accepted"
            else:
                assert (c.d_min, c.d_des, c.d_max) == band
                cell = f"refused: {_reason(reason)}"
            return cell, _check_torque(p, p.step())
        finally:
            p.close()
    return run


def _reason(text: str) -> str:
    """A short, stable form of a refusal reason."""
    for needle, short in (("must be > 0", "must be > 0"),
                          ("out of range", "out of range"),
                          ("Wrong parameter type", "wrong type"),
                          ("read-only", "read-only"),
                          ("read only", "read-only"),
                          ("not declared", "not declared"),
                          ("undeclared", "not declared"),
                          ("d_min must be < d_max", "d_min must be < d_max"),
                          ("must lie in", "d_des must lie in the band")):
        if needle in text:
            return short
    return text


def _plant_case(data, dt_ns: int = 10 * MS, first=(0.5, -0.5)):
    """A good torque, then ``data`` (None: nothing), then ``dt_ns`` of
    simulated time; the cell says what the motors apply."""
    def run(context):
        p = PlantProbe(context)
        try:
            p.torque(first)
            before = dict(p.node.rejected)
            if data is not None:
                p.torque(data)
            p.advance(dt_ns)
            u = p.applied()
            assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= 1.5), u
            assert np.all(np.isfinite(p.node.state)), p.node.state
            cell = (_counter_cell(before, p.node.rejected)
                    if data is not None else "none sent")
            return cell, "applies [" + ", ".join(f"{x:g}" for x in u) + \
                "] N m"
        finally:
            p.close()
    return run


def _set(path: str, value):
    def mutate(msg, i):
        obj = msg
        *head, last = path.split(".")
        for h in head:
            obj = getattr(obj, h)
        setattr(obj, last, value)
    return mutate


def _quat(x, y, z, w):
    def mutate(msg, i):
        o = msg.pose.pose.orientation
        o.x, o.y, o.z, o.w = x, y, z, w
    return mutate


def _stamp(sec, nanosec=0):
    def mutate(msg, i):
        msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    return mutate


def _stamp_rel(dt_ns):
    def mutate(msg, i):
        from carry_follower.ros.convert import ns_to_stamp, stamp_to_ns
        msg.header.stamp = ns_to_stamp(stamp_to_ns(msg.header.stamp)
                                       + dt_ns)
    return mutate


def _burst_forward(msg, i):
    from carry_follower.ros.convert import ns_to_stamp, stamp_to_ns
    msg.header.stamp = ns_to_stamp(stamp_to_ns(msg.header.stamp)
                                   + i * 10_000)


NAN, INF = math.nan, math.inf
HALF = math.sqrt(0.5)
O = "controller odometry"
P = "controller parameters"
T = "plant torque"

CASES = [
    # -- odometry into the controller -------------------------------------
    Case("nan_position", O, "leader `pose.position.x` = NaN",
         _odom_case("leader", _set("pose.pose.position.x", NAN)),
         ("rejected: `leader_non_finite`", "QP torque (`qp`)")),
    Case("inf_yaw_rate", O, "follower `twist.angular.z` = +Inf",
         _odom_case("follower", _set("twist.twist.angular.z", INF)),
         ("rejected: `follower_non_finite`", "QP torque (`qp`)")),
    Case("nan_quaternion", O, "leader `orientation.w` = NaN",
         _odom_case("leader", _set("pose.pose.orientation.w", NAN)),
         ("rejected: `leader_non_finite`", "QP torque (`qp`)")),
    Case("position_1e300", O, "leader `position.y` = 1e300",
         _odom_case("leader", _set("pose.pose.position.y", 1e300)),
         ("rejected: `leader_out_of_range`", "QP torque (`qp`)")),
    Case("speed_1e300", O, "follower `twist.linear.x` = -1e300",
         _odom_case("follower", _set("twist.twist.linear.x", -1e300)),
         ("rejected: `follower_out_of_range`", "QP torque (`qp`)")),
    Case("position_2e6", O, "leader `position.x` = 2e6 m (limit 1e6)",
         _odom_case("leader", _set("pose.pose.position.x", 2e6)),
         ("rejected: `leader_out_of_range`", "QP torque (`qp`)")),
    Case("leader_50_m_s", O, "leader `twist.linear.x` = 50 m/s (limit 100)",
         _odom_case("leader", _set("twist.twist.linear.x", 50.0)),
         ("accepted", "QP torque (`qp`)")),
    Case("zero_quaternion", O, "leader orientation (0, 0, 0, 0)",
         _odom_case("leader", _quat(0.0, 0.0, 0.0, 0.0)),
         ("rejected: `leader_bad_quaternion`", "QP torque (`qp`)")),
    Case("quaternion_norm_2", O, "follower orientation (0, 0, 0, 2)",
         _odom_case("follower", _quat(0.0, 0.0, 0.0, 2.0)),
         ("rejected: `follower_bad_quaternion`", "QP torque (`qp`)")),
    Case("quaternion_norm_1_0005", O,
         "leader orientation of norm 1.0005 (tolerance 1e-3)",
         _odom_case("leader", _quat(0.0, 0.0, HALF * 1.0005,
                                    HALF * 1.0005)),
         ("accepted", "QP torque (`qp`)")),
    Case("quaternion_rolled", O, "leader unit orientation rolled 90 deg",
         _odom_case("leader", _quat(HALF, 0.0, 0.0, HALF)),
         ("accepted", "QP torque (`qp`)")),
    Case("empty_frame_id", O, "leader `header.frame_id` = ''",
         _odom_case("leader", _set("header.frame_id", "")),
         ("rejected: `leader_wrong_frame`", "QP torque (`qp`)")),
    Case("frame_map", O, "follower `header.frame_id` = 'map'",
         _odom_case("follower", _set("header.frame_id", "map")),
         ("rejected: `follower_wrong_frame`", "QP torque (`qp`)")),
    Case("frame_trailing_space", O, "leader `header.frame_id` = 'odom '",
         _odom_case("leader", _set("header.frame_id", "odom ")),
         ("rejected: `leader_wrong_frame`", "QP torque (`qp`)")),
    Case("nanosec_1e9", O, "leader `stamp.nanosec` = 1 000 000 000",
         _odom_case("leader", _stamp(1000, 1_000_000_000)),
         ("rejected: `leader_bad_stamp`", "QP torque (`qp`)")),
    Case("stamp_far_past_first", O,
         "first leader message stamped 1970 (sec 0)",
         _odom_case("leader", _stamp(0), prior=False),
         ("accepted", "brakes: leader stale (`stale_brake`)")),
    Case("stamp_negative_first", O,
         "first follower message stamped sec = -2^31",
         _odom_case("follower", _stamp(-2 ** 31), prior=False),
         ("accepted", "zero torque: follower stale (`stale_zero`)")),
    Case("stamp_far_future", O, "leader stamped sec = 2^31 - 1 (2038)",
         _odom_case("leader", _stamp(2 ** 31 - 1)),
         ("rejected: `leader_future_stamp`", "QP torque (`qp`)")),
    Case("stamp_0_2_s_ahead", O, "follower stamped 0.2 s ahead "
         "(tolerance 0.1 s)", _odom_case("follower", _stamp_rel(200 * MS)),
         ("rejected: `follower_future_stamp`", "QP torque (`qp`)")),
    Case("stamp_0_05_s_ahead", O, "leader stamped 0.05 s ahead",
         _odom_case("leader", _stamp_rel(50 * MS)),
         ("accepted", "QP torque (`qp`)")),
    Case("stamp_going_back", O,
         "leader stamped 10 ms before the state held",
         _odom_case("leader", _stamp_rel(-20 * MS)),
         ("rejected: `leader_out_of_order`", "QP torque (`qp`)")),
    Case("stamp_far_past_after_good", O,
         "leader stamped 1970 after a good state",
         _odom_case("leader", _stamp(0)),
         ("rejected: `leader_out_of_order`", "QP torque (`qp`)")),
    Case("duplicate_stamp", O, "follower message with the held stamp",
         _odom_case("follower", _stamp_rel(-10 * MS)),
         ("rejected: `follower_duplicate`", "QP torque (`qp`)")),
    Case("burst_1000_nan", O, "1000 leader messages with NaN x at once",
         _odom_case("leader", _set("pose.pose.position.x", NAN),
                    repeat=1000),
         ("rejected: `leader_non_finite` x1000", "QP torque (`qp`)")),
    Case("burst_1000_good", O,
         "1000 good leader messages 10 us apart at once",
         _odom_case("leader", _burst_forward,
                    repeat=1000),
         ("accepted x1000", "QP torque (`qp`)")),
    Case("burst_1000_same", O, "1000 copies of one new follower message",
         _odom_case("follower", lambda m, i: None, repeat=1000),
         ("rejected: `follower_duplicate` x999", "QP torque (`qp`)")),
    Case("nan_stream_0_6_s", O,
         "0.6 s of NaN leader messages (stale_timeout 0.5 s), follower "
         "fresh", _clock_case(600 * MS, feed="follower",
                              bad=("leader",
                                   _set("pose.pose.position.x", NAN))),
         ("rejected: `leader_non_finite` x60",
          "brakes: leader stale (`stale_brake`)")),
    Case("leader_silent_0_6_s", O,
         "leader stops for 0.6 s, follower fresh",
         _clock_case(600 * MS, feed="follower"),
         ("accepted", "brakes: leader stale (`stale_brake`)")),
    Case("follower_silent_0_6_s", O,
         "follower stops for 0.6 s, leader fresh",
         _clock_case(600 * MS, feed="leader"),
         ("accepted", "zero torque: follower stale (`stale_zero`)")),
    Case("clock_back_5_s", O,
         "the clock goes back 5 s after both states are held",
         _clock_case(-5_000 * MS),
         ("none sent", "zero torque: follower stale (`stale_zero`)")),
    # -- parameters through set-parameters ----------------------------------
    Case("d_min_zero", P, "`controller.d_min` = 0.0",
         _param_case({"controller.d_min": 0.0}),
         ("refused: must be > 0", "QP torque (`qp`)")),
    Case("d_min_nan", P, "`controller.d_min` = NaN",
         _param_case({"controller.d_min": NAN}),
         ("refused: out of range", "QP torque (`qp`)")),
    Case("d_max_inf", P, "`controller.d_max` = +Inf",
         _param_case({"controller.d_max": INF}),
         ("refused: out of range", "QP torque (`qp`)")),
    Case("band_inverted", P, "`controller.d_min` = 0.7 (> d_max 0.6)",
         _param_case({"controller.d_min": 0.7}),
         ("refused: d_min must be < d_max", "QP torque (`qp`)")),
    Case("d_des_outside", P, "`controller.d_des` = 0.9",
         _param_case({"controller.d_des": 0.9}),
         ("refused: d_des must lie in the band", "QP torque (`qp`)")),
    Case("d_min_integer", P, "`controller.d_min` = 1 (integer)",
         _param_case({"controller.d_min": 1}),
         ("refused: wrong type", "QP torque (`qp`)")),
    Case("d_max_string", P, "`controller.d_max` = 'wide'",
         _param_case({"controller.d_max": "wide"}),
         ("refused: wrong type", "QP torque (`qp`)")),
    Case("horizon_read_only", P, "`controller.horizon` = 5 (read-only)",
         _param_case({"controller.horizon": 5}),
         ("refused: read-only", "QP torque (`qp`)")),
    Case("undeclared", P, "`controller.no_such` = 1.0",
         _param_case({"controller.no_such": 1.0}),
         ("refused: not declared", "QP torque (`qp`)")),
    Case("tight_band", P, "d_min 0.45, d_max 0.55 together",
         _param_case({"controller.d_min": 0.45, "controller.d_max": 0.55}),
         ("accepted", "QP torque (`qp`)")),
    # -- torques into the plant -----------------------------------------------
    Case("torque_one_value", T, "`[1.0]`", _plant_case([1.0]),
         ("rejected: `wrong_length`", "applies [0.5, -0.5] N m")),
    Case("torque_empty", T, "`[]`", _plant_case([]),
         ("rejected: `wrong_length`", "applies [0.5, -0.5] N m")),
    Case("torque_three_values", T, "`[1, 1, 1]`", _plant_case([1, 1, 1]),
         ("rejected: `wrong_length`", "applies [0.5, -0.5] N m")),
    Case("torque_nan", T, "`[NaN, 0]`", _plant_case([NAN, 0.0]),
         ("rejected: `non_finite`", "applies [0.5, -0.5] N m")),
    Case("torque_inf", T, "`[0, -Inf]`", _plant_case([0.0, -INF]),
         ("rejected: `non_finite`", "applies [0.5, -0.5] N m")),
    Case("torque_1e300", T, "`[1e300, -1e300]`",
         _plant_case([1e300, -1e300]),
         ("accepted", "applies [1.5, -1.5] N m")),
    Case("torque_in_limits", T, "`[0.2, 1.0]`", _plant_case([0.2, 1.0]),
         ("accepted", "applies [0.2, 1] N m")),
    Case("torque_stops", T, "no torque for 0.6 s (torque_timeout 0.5 s)",
         _plant_case(None, dt_ns=600 * MS),
         ("none sent", "applies [0, 0] N m")),
]


def render_table(cases=CASES) -> str:
    lines = ["| case | input | what is sent | message | result |",
             "|---|---|---|---|---|"]
    for c in cases:
        msg, result = c.expected
        lines.append(f"| `{c.name}` | {c.target} | {c.stimulus} | {msg} | "
                     f"{result} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(render_table())
