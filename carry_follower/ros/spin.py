"""The ``main()`` every node executable shares.

SIGINT and SIGTERM become ``KeyboardInterrupt`` in the spinning thread
(rclpy's own signal handler is not installed, because it shuts the context
down at once and a node could then no longer publish its stop command).
The node's ``destroy_node`` runs with the context still valid: the
controller publishes zero torque, the Twist source a zero Twist.  A bad
parameter exits with code 2 and a message naming it.
"""

from __future__ import annotations

import signal
import sys

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.signals import SignalHandlerOptions

from ..params import ParameterError


def run_node(factory, name: str, args=None) -> int:
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    node = None
    try:
        node = factory()
        rclpy.spin(node)
    except ParameterError as exc:
        print(f"{name}: bad parameter: {exc}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
