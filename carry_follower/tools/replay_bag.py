"""``replay_bag BAG``: republish a bag's topics with their recorded timing,
like ``ros2 bag play``.

The recorded CDR bytes are published as they are (no re-serialization).
``--topics`` picks topics, ``--rate`` scales time (2 = twice as fast),
``--loop`` starts over at the end.  ``/clock`` is not republished unless
asked for with ``--topics``.  ``--wait-for-subscribers S`` holds the first
message until every replayed topic has a subscriber (at most S seconds):
discovery can take seconds on a loaded machine, and what is published
before it is lost to a volatile subscriber.  ``--depth N`` is each
publisher's history: a reliable subscriber may fall up to N messages
behind without losing any (default :data:`PUBLISH_DEPTH`); a depth of at
least a topic's message count makes the whole of it arrive, however slow
the subscriber.
"""

from __future__ import annotations

import argparse
import sys
import time

from ..io.bag import BagError, BagReader, get_message_class
from ..ros.processes import wait_until


#: Publisher history depth: how far (messages per topic) a subscriber may
#: fall behind before a KEEP_LAST publisher overwrites samples it has not
#: yet delivered.  (A starved listener of a replay at 8x, 1600 messages/s,
#: lost 550 of 3201 odometry messages at depth 100, and 1 at depth 1000.)
PUBLISH_DEPTH = 1000


def replay(node, reader: BagReader, topics=None, rate: float = 1.0,
           loop: bool = False, spin=None, should_stop=lambda: False,
           wait_for_subscribers: float = 0.0,
           depth: int = PUBLISH_DEPTH) -> int:
    """Publish the bag's messages on ``node``, each topic's publisher with
    a KEEP_LAST history of ``depth``; returns how many.  With
    ``wait_for_subscribers`` > 0, first wait (at most that long [s]) until
    every topic's publisher has a subscriber."""
    available = reader.topics()
    chosen = list(topics) if topics else [t for t in available
                                          if t != "/clock"]
    unknown = [t for t in chosen if t not in available]
    if unknown:
        raise BagError(f"topics not in the bag: {unknown}; it has "
                       f"{sorted(available)}")
    pubs = {t: node.create_publisher(get_message_class(available[t]), t,
                                     depth)
            for t in chosen}
    if wait_for_subscribers > 0:
        matched = wait_until(
            lambda: should_stop() or all(p.get_subscription_count() > 0
                                         for p in pubs.values()),
            wait_for_subscribers,
            spin=None if spin is None else (lambda: spin(0.02)))
        if should_stop():
            return 0
        if not matched:
            alone = [t for t, p in pubs.items()
                     if p.get_subscription_count() == 0]
            print(f"replay_bag: no subscriber after "
                  f"{wait_for_subscribers:g} s on {alone}; playing",
                  file=sys.stderr)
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
            _drain(pubs)
            return sent


#: The longest wait at the end for the subscribers' acknowledgements [s].
DRAIN_S = 10.0


def _drain(pubs) -> None:
    """Wait (at most DRAIN_S) until every reliable subscriber acknowledged
    what was published: a publisher that goes away first takes the
    messages a slow subscriber has not received yet with it (a starved
    listener got 2834 of 3201 messages replayed at 8x when replay_bag
    waited a fixed 0.5 s)."""
    from rclpy.duration import Duration
    deadline = time.monotonic() + DRAIN_S
    late = [t for t, p in pubs.items() if not p.wait_for_all_acked(
        Duration(seconds=max(0.0, deadline - time.monotonic())))]
    if late:
        print(f"replay_bag: not every subscriber acknowledged {late} "
              f"within {DRAIN_S:g} s", file=sys.stderr)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="replay_bag",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("bag")
    ap.add_argument("--topics", nargs="+", metavar="TOPIC")
    ap.add_argument("--rate", type=float, default=1.0)
    ap.add_argument("--loop", action="store_true")
    ap.add_argument("--wait-for-subscribers", type=float, default=0.0,
                    metavar="S",
                    help="hold the first message until every replayed "
                         "topic has a subscriber, at most S seconds "
                         "(default 0: play at once)")
    ap.add_argument("--depth", type=int, default=PUBLISH_DEPTH, metavar="N",
                    help="each publisher's history: a subscriber may fall "
                         "up to N messages behind without losing any "
                         f"(default {PUBLISH_DEPTH})")
    args, ros_args = ap.parse_known_args(argv)
    if not args.rate > 0:
        print(f"error: --rate {args.rate}: must be > 0", file=sys.stderr)
        return 2
    if not args.wait_for_subscribers >= 0:
        print(f"error: --wait-for-subscribers {args.wait_for_subscribers}: "
              f"must be >= 0", file=sys.stderr)
        return 2
    if not args.depth >= 1:
        print(f"error: --depth {args.depth}: must be >= 1", file=sys.stderr)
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
                   spin=spin, wait_for_subscribers=args.wait_for_subscribers,
                   depth=args.depth)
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
