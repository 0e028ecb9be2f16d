"""``lifecycle NODE TRANSITION``: drive a managed node over its lifecycle
services, as ``ros2 lifecycle get/set`` does (ros2cli is not in the PyPI
wheels).

    python -m carry_follower.tools.lifecycle /follower_controller get
    python -m carry_follower.tools.lifecycle /follower_controller configure
    python -m carry_follower.tools.lifecycle /follower_controller activate
    python -m carry_follower.tools.lifecycle /follower_controller deactivate

Transitions: configure, activate, deactivate, cleanup, shutdown; ``get``
prints the current state.  Exit codes: 0 done, 1 refused or failed (the
node's log says why) or no answer, 2 bad arguments.
"""

from __future__ import annotations

import argparse
import sys

from ..ros.lifecycle import TRANSITIONS


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="lifecycle", description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n".join(__doc__.splitlines()[3:]))
    ap.add_argument("node", help="the managed node, e.g. /follower_controller")
    ap.add_argument("transition", choices=("get",) + TRANSITIONS)
    ap.add_argument("--timeout", type=float, default=10.0, metavar="S",
                    help="give up after S seconds without an answer")
    args = ap.parse_args(argv)
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from ..ros.lifecycle import LifecycleClient, LifecycleError
    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=(
        rclpy.signals.SignalHandlerOptions.NO))
    node = Node("lifecycle_cli", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    try:
        lc = LifecycleClient(node, args.node,
                             lambda: ex.spin_once(timeout_sec=0.05))
        if args.transition == "get":
            sid, label = lc.state(args.timeout)
            print(f"{label} [{sid}]")
            return 0
        if lc.change(args.transition, args.timeout):
            sid, label = lc.state(args.timeout)
            print(f"{args.transition}: done, now {label} [{sid}]")
            return 0
        sid, label = lc.state(args.timeout)
        print(f"{args.transition}: refused or failed in state {label} "
              f"[{sid}] (see the node's log)", file=sys.stderr)
        return 1
    except LifecycleError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 1
    finally:
        node.destroy_node()
        ex.shutdown()
        rclpy.try_shutdown(context=ctx)


if __name__ == "__main__":
    sys.exit(main())
