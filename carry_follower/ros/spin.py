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


def run_node(factory, name: str, args=None,
             startup_errors=(ParameterError,)) -> int:
    """Build the node with ``factory`` and spin it; ``startup_errors``
    raised while building it exit with code 2 and their message."""
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    node = None
    try:
        node = factory()
        rclpy.spin(node)
    except startup_errors as exc:
        what = "bad parameter: " if isinstance(exc, ParameterError) else ""
        print(f"{name}: {what}{exc}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
