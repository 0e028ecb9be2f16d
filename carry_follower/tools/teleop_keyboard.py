"""``teleop_keyboard``: drive the leader from the keyboard.

For machines without ``teleop_twist_keyboard`` (same keys)::

       u    i    o          i / ,   forward / backward
       j    k    l          j / l   turn left / right (u o m . combine)
       m    ,    .          k or space   stop
                            q / z   all speeds x1.1 / x0.9
                            Ctrl-C  quit (publishes a stop)

Publishes ``geometry_msgs/Twist`` (``TwistStamped`` with ``-p
stamped:=true``) on ``leader/cmd_vel`` at ``rate`` Hz, repeating the last
command so the leader's command timeout does not brake it.
"""

from __future__ import annotations

import os
import select
import signal
import sys

MOVES = {
    "i": (1, 0), ",": (-1, 0), "j": (0, 1), "l": (0, -1),
    "u": (1, 1), "o": (1, -1), "m": (-1, -1), ".": (-1, 1),
    "k": (0, 0), " ": (0, 0),
}
SPEED = {"q": 1.1, "z": 0.9}
#: How long quitting waits for the subscribers to acknowledge the stop [s].
STOP_ACK_TIMEOUT_S = 2.0


class KeyTeleop:
    """Key -> (v, omega) state machine (no ROS, no terminal)."""

    def __init__(self, speed: float = 0.3, turn: float = 0.6):
        self.speed, self.turn = speed, turn
        self.lin, self.ang = 0, 0

    def key(self, ch: str) -> bool:
        """Apply one key; False if it is not a teleop key."""
        if ch in MOVES:
            self.lin, self.ang = MOVES[ch]
        elif ch in SPEED:
            self.speed *= SPEED[ch]
            self.turn *= SPEED[ch]
        else:
            return False
        return True

    @property
    def cmd(self) -> tuple[float, float]:
        return self.lin * self.speed, self.ang * self.turn


USAGE = ("usage: teleop_keyboard [--ros-args -p stamped:=true "
         "-p rate:=10.0 -p speed:=0.3 -p turn:=0.6]")


def main(argv=None) -> int:
    own = list(sys.argv[1:] if argv is None else argv)
    if "--ros-args" in own:
        own = own[:own.index("--ros-args")]
    if "-h" in own or "--help" in own:
        print(USAGE + "\n\n" + __doc__.strip())
        return 0
    import rclpy
    from geometry_msgs.msg import Twist, TwistStamped
    from rclpy.executors import ExternalShutdownException
    from rclpy.duration import Duration
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions

    from ..ros.convert import cmd_to_twist
    from ..ros.params import declare_plain

    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    node = Node("teleop_keyboard")
    stamped = declare_plain(node, "stamped", False, "publish TwistStamped")
    rate = declare_plain(node, "rate", 10.0, "publish rate [Hz]", lo=0.1)
    speed = declare_plain(node, "speed", 0.3, "linear speed [m/s]", lo=0.0)
    turn = declare_plain(node, "turn", 0.6, "angular speed [rad/s]", lo=0.0)
    pub = node.create_publisher(TwistStamped if stamped else Twist,
                                "leader/cmd_vel", 10)
    teleop = KeyTeleop(speed, turn)

    def publish():
        tw = cmd_to_twist(*teleop.cmd)
        if stamped:
            msg = TwistStamped(twist=tw)
            msg.header.stamp = node.get_clock().now().to_msg()
            pub.publish(msg)
        else:
            pub.publish(tw)

    fd = sys.stdin.fileno()
    tty = os.isatty(fd)
    saved = None
    if tty:
        import termios
        import tty as ttymod
        saved = termios.tcgetattr(fd)
        ttymod.setcbreak(fd)
        # Ctrl-C arrives as a key (as with teleop_twist_keyboard's raw
        # mode), so that the stop command is published before quitting.
        mode = termios.tcgetattr(fd)
        mode[3] &= ~termios.ISIG
        termios.tcsetattr(fd, termios.TCSANOW, mode)
    print(__doc__.split("::", 1)[1].split("Publishes")[0], file=sys.stderr)
    try:
        while rclpy.ok():
            ready, _, _ = select.select([fd], [], [], 1.0 / rate)
            if ready:
                ch = os.read(fd, 1).decode(errors="ignore")
                if ch == "":  # end of input
                    break
                if ch == "\x03":
                    break
                if teleop.key(ch):
                    v, w = teleop.cmd
                    print(f"\rv={v:+.2f} m/s  omega={w:+.2f} rad/s   ",
                          end="", file=sys.stderr, flush=True)
            publish()
            rclpy.spin_once(node, timeout_sec=0.0)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if saved is not None:
            import termios
            termios.tcsetattr(fd, termios.TCSADRAIN, saved)
        if rclpy.ok():
            teleop.key("k")
            publish()
            # The stop must reach the leader: exiting right after publish()
            # can tear the participant down before a (busy) subscriber has
            # taken the sample, and the stop is lost.
            pub.wait_for_all_acked(Duration(seconds=STOP_ACK_TIMEOUT_S))
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
