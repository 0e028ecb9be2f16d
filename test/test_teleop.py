"""teleop_keyboard: the key map, and the executable driven through a
pseudo-terminal as a person at a keyboard would."""

from __future__ import annotations

import os
import pty
import subprocess
import sys

import pytest

from carry_follower.tools.teleop_keyboard import KeyTeleop

from conftest import wait_for


def test_keys_map_to_twists():
    t = KeyTeleop(speed=0.3, turn=0.6)
    assert t.cmd == (0.0, 0.0)
    assert t.key("i") and t.cmd == (0.3, 0.0)
    assert t.key("j") and t.cmd == (0.0, 0.6)
    assert t.key("o") and t.cmd == (0.3, -0.6)
    assert t.key("q") and t.cmd == pytest.approx((0.33, -0.66))
    assert t.key(" ") and t.cmd == (0.0, 0.0)
    assert not t.key("x") and t.cmd == (0.0, 0.0)


@pytest.mark.ros
def test_teleop_keyboard_publishes_what_is_typed(ros_context, domain_id):
    from geometry_msgs.msg import Twist
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    got = []
    node = Node("listener", context=ros_context)
    node.create_subscription(Twist, "leader/cmd_vel", got.append, 1000)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    master, slave = pty.openpty()
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    proc = subprocess.Popen(
        [sys.executable, "-m", "carry_follower.tools.teleop_keyboard"],
        stdin=slave, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        env=env)
    os.close(slave)
    try:
        assert wait_for(lambda: len(got) > 3, ex, 20.0)  # idle: zeros
        assert got[-1].linear.x == 0.0
        os.write(master, b"i")
        assert wait_for(lambda: got[-1].linear.x == pytest.approx(0.3), ex)
        os.write(master, b"l")
        assert wait_for(lambda: got[-1].angular.z == pytest.approx(-0.6)
                        and got[-1].linear.x == 0.0, ex)
        n = len(got)
        os.write(master, b"\x03")  # Ctrl-C in cbreak mode: quit
        assert proc.wait(timeout=10) == 0
        assert wait_for(lambda: len(got) > n and got[-1].angular.z == 0.0
                        and got[-1].linear.x == 0.0, ex)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
        node.destroy_node()
        ex.shutdown()
