"""``follower_sim``: the follower plant (paper eqs. 5-6).

Takes wheel torques on ``follower/wheel_torques``
(``std_msgs/Float64MultiArray``, one value per joint in the order of
``wheel_joints``: the message ros2_control's effort command controllers
take), saturates them to the motor limits, integrates the core's plant model
and publishes ``follower/odom`` (``nav_msgs/Odometry``) and
``follower/joint_states`` (``sensor_msgs/JointState``: wheel angles,
velocities, applied efforts).  Zero torque when torques stop arriving for
``torque_timeout``.

The plant's ``robot.*`` parameters default to the controller's; set them
differently (e.g. another params file for this node) to study model
mismatch.
"""

from __future__ import annotations

import sys

import numpy as np
from nav_msgs.msg import Odometry
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from ..control.model import DiffDriveModel, integrate_plant, wheel_speeds
from ..params import ParameterError, RobotParams
from ..ros.cdr import JointStateEncoder, OdometryEncoder
from ..ros.convert import Rejected, msg_to_torques, wheel_order
from ..ros.spin import run_node
from ..ros.params import declare_group, declare_plain
from ..ros.simbase import CommandHold, SimNodeBase
from ..simulation.scenarios import PAPER_FOLLOWER_START

DEFAULT_JOINTS = ["left_wheel_joint", "right_wheel_joint"]


def declare_wheels(node) -> tuple[list[str], tuple[int, int]]:
    """The ``wheel_joints`` / ``left_wheel_joint`` / ``right_wheel_joint``
    parameters shared by the plant and the controller."""
    joints = list(declare_plain(
        node, "wheel_joints", list(DEFAULT_JOINTS),
        "joint names in the order of the torque message's values"))
    left = declare_plain(node, "left_wheel_joint", DEFAULT_JOINTS[0],
                         "name of the left wheel joint")
    right = declare_plain(node, "right_wheel_joint", DEFAULT_JOINTS[1],
                          "name of the right wheel joint")
    try:
        order = wheel_order(joints, left, right)
    except ValueError as exc:
        raise ParameterError(str(exc)) from None
    return joints, order


class FollowerSim(SimNodeBase):

    def __init__(self, **kwargs):
        super().__init__("follower_sim", **kwargs)
        self.robot = declare_group(self, RobotParams)
        self.joints, self.order = declare_wheels(self)
        self.torque_timeout = declare_plain(
            self, "torque_timeout", 0.5,
            "apply zero torque when no command arrived for this long [s]",
            lo=0.0)
        start = self.declare_body("follower/base_link", PAPER_FOLLOWER_START)
        self._odom_enc = OdometryEncoder(self.frame_id, self.child_frame_id)
        self._joint_enc = JointStateEncoder(self.joints)
        self.model = DiffDriveModel.from_params(self.robot)
        self.state = np.array([*start, 0.0, 0.0])
        self.wheel_angle = np.zeros(2)  # right, left [rad]
        # the motor driver (a plant two sub-steps behind its clock is not
        # keeping up with it: paused; see CommandHold)
        self.hold = CommandHold(self.torque_timeout, 2 * self.substep_ns)
        self.torque_count = 0
        self.rejected: dict[str, int] = {}
        self.odom_pub = self.create_publisher(Odometry, "follower/odom", 100)
        self.joint_pub = self.create_publisher(JointState,
                                               "follower/joint_states", 100)
        self.create_subscription(Float64MultiArray, "follower/wheel_torques",
                                 self._on_torque, 100)

    def _on_torque(self, msg: Float64MultiArray) -> None:
        try:
            u = msg_to_torques(msg, self.order)
        except Rejected as exc:
            self.rejected[exc.reason] = self.rejected.get(exc.reason, 0) + 1
            self.throttled.warning("torque_rejected",
                                   f"wheel_torques rejected: {exc}")
            return
        # In lockstep the plant is never behind /clock: the command applies
        # from the state it answers (the core simulator's timing).
        self.hold.record(u, self.now_ns, self.arrival_clock_ns())
        self.torque_count += 1

    def applied_torque(self, at_ns: int) -> np.ndarray:
        """Motor output: the command in force, saturated; zero when stale."""
        u = self.hold.applied(at_ns)
        if u is None:
            return np.zeros(2)
        return np.clip(u, self.robot.torque_min, self.robot.torque_max)

    def integrate(self, start_ns: int, duration_s: float) -> None:
        self._u = self.applied_torque(start_ns)
        w0 = np.array(wheel_speeds(self.robot, *self.state[3:]))
        self.state = integrate_plant(self.model, self.state, self._u,
                                     duration_s, 1)
        w1 = np.array(wheel_speeds(self.robot, *self.state[3:]))
        self.wheel_angle += 0.5 * duration_s * (w0 + w1)

    def publish_state(self, stamp_ns: int) -> None:
        # Serialized here (carry_follower.ros.cdr): building the message
        # objects cost more than the physics at the sub-step rate.
        self.odom_pub.publish(self._odom_enc.encode(
            stamp_ns, self.state[:3], self.state[3:]))
        rates = wheel_speeds(self.robot, *self.state[3:])
        u = getattr(self, "_u", np.zeros(2))
        pos, vel, eff = [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]
        for k, idx in enumerate(self.order):  # k = 0 right, 1 left
            pos[idx] = float(self.wheel_angle[k])
            vel[idx] = float(rates[k])
            eff[idx] = float(u[k])
        self.joint_pub.publish(self._joint_enc.encode(stamp_ns, pos, vel,
                                                      eff))


def main(args=None) -> int:
    return run_node(FollowerSim, "follower_sim", args, executor="events")


if __name__ == "__main__":
    sys.exit(main())
