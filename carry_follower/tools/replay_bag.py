"""``replay_bag BAG``: republish a bag's topics with their recorded timing,
like ``ros2 bag play``.

The recorded CDR bytes are published as they are (no re-serialization).
``--topics`` picks topics, ``--rate`` scales time (2 = twice as fast),
``--loop`` starts over at the end.  ``/clock`` is not republished unless
asked for with ``--topics``.
"""

from __future__ import annotations

import argparse
import sys
import time

from ..io.bag import BagError, BagReader, get_message_class


def replay(node, reader: BagReader, topics=None, rate: float = 1.0,
           loop: bool = False, spin=None, should_stop=lambda: False) -> int:
    """Publish the bag's messages on ``node``; returns how many."""
    available = reader.topics()
    chosen = list(topics) if topics else [t for t in available
                                          if t != "/clock"]
    unknown = [t for t in chosen if t not in available]
    if unknown:
        raise BagError(f"topics not in the bag: {unknown}; it has "
                       f"{sorted(available)}")
    pubs = {t: node.create_publisher(get_message_class(available[t]), t, 100)
            for t in chosen}
    sent = 0
    while True:
        start_wall = time.monotonic()
        first = None
        for topic, _, log_ns, cdr in reader.messages(chosen):
            if first is None:
                first = log_ns
            due = start_wall + (log_ns - first) * 1e-9 / rate
            while True:
                if should_stop():
                    return sent
                wait = due - time.monotonic()
                if wait <= 0:
                    break
                if spin is not None:
                    spin(min(wait, 0.05))
                else:
                    time.sleep(min(wait, 0.05))
            pubs[topic].publish(cdr)
            sent += 1
        if not loop or first is None:
            return sent


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="replay_bag",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("bag")
    ap.add_argument("--topics", nargs="+", metavar="TOPIC")
    ap.add_argument("--rate", type=float, default=1.0)
    ap.add_argument("--loop", action="store_true")
    args, ros_args = ap.parse_known_args(argv)
    if not args.rate > 0:
        print(f"error: --rate {args.rate}: must be > 0", file=sys.stderr)
        return 2
    try:
        reader = BagReader(args.bag)
    except (BagError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node
    rclpy.init(args=ros_args)
    node = Node("replay_bag")
    try:
        spin = lambda t: rclpy.spin_once(node, timeout_sec=t)  # noqa: E731
        n = replay(node, reader, args.topics, args.rate, args.loop,
                   spin=spin)
        # Let the last messages leave before the publishers go away.
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            spin(0.05)
        print(f"replayed {n} messages from {args.bag}")
    except BagError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
