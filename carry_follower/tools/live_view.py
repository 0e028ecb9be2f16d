"""``live_view``: serve a running system's topics on a Foxglove WebSocket
server, for robots that are not started by ``run_scenario`` (which has
``--foxglove`` for its own runs).

Subscribes to the topics ``run_scenario`` records (markers, status,
odometries, torques, diagnostics; ``--topic NAME:TYPE`` adds more) and
forwards the bytes unchanged with their ROS 2 schemas, so the shipped
layout (``share/carry_follower/foxglove/carry_follower_layout.json``)
shows them as it shows a bag.  Binds 127.0.0.1 unless ``--host`` says
otherwise.  Runs until Ctrl-C.

    python -m carry_follower.tools.live_view [--port 8765]
"""

from __future__ import annotations

import argparse
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="live_view",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--port", type=int, default=8765,
                    help="port (default 8765; 0: any free port, printed)")
    ap.add_argument("--host", default="127.0.0.1",
                    help="address to bind (default 127.0.0.1: this machine "
                         "only)")
    ap.add_argument("--topic", action="append", default=[],
                    metavar="NAME:TYPE",
                    help="also serve NAME of TYPE (e.g. "
                         "/map:nav_msgs/msg/OccupancyGrid); repeatable")
    ap.add_argument("--stamped", action="store_true",
                    help="leader/cmd_vel carries TwistStamped")
    ap.add_argument("--duration", type=float, metavar="S",
                    help="stop after S seconds (default: Ctrl-C)")
    args = ap.parse_args(argv)
    from ..tools.run_scenario import topics_for
    topics = topics_for(False, args.stamped)
    for spec in args.topic:
        name, sep, type_name = spec.partition(":")
        if not sep or not name.startswith("/") or "/" not in type_name:
            ap.error(f"--topic {spec!r}: expected /NAME:pkg/msg/Type")
        topics[name] = type_name
    if not 0 <= args.port <= 65535:
        ap.error(f"--port {args.port}: must be in [0, 65535]")

    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from ..ros.live import LiveView
    from ..ros.spin import stop_on_signals
    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=(
        rclpy.signals.SignalHandlerOptions.NO))
    # Ctrl-C and SIGTERM set a flag, turned into KeyboardInterrupt between
    # spins: raised inside a callback, a signal can be lost.
    signals, _ = stop_on_signals()
    node = Node("live_view", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    live = None
    try:
        try:
            live = LiveView(node, topics, host=args.host, port=args.port)
        except (RuntimeError, ValueError, LookupError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(f"live_view: {len(topics)} topics on {live.url}",
              file=sys.stderr, flush=True)
        end = time.monotonic() + args.duration if args.duration else None
        last = time.monotonic()
        while end is None or time.monotonic() < end:
            ex.spin_once(timeout_sec=0.1)
            if signals:
                raise KeyboardInterrupt
            if time.monotonic() - last >= 10.0:
                last = time.monotonic()
                seen = sum(1 for n in live.counts.values() if n)
                print(f"live_view: {sum(live.counts.values())} messages "
                      f"forwarded on {seen} topics", file=sys.stderr,
                      flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        if live is not None:
            live.close()
        node.destroy_node()
        ex.shutdown()
        rclpy.try_shutdown(context=ctx)
    return 0


if __name__ == "__main__":
    sys.exit(main())
