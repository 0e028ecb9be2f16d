#!/usr/bin/env python3
"""What one message delivery costs in one process, the floor under a
lockstep run.

A publisher and ``--subs`` raw subscriptions of ``nav_msgs/Odometry`` in
one context on rclpy's ``EventsExecutor``, as the lockstep runner composes
the nodes; ``--messages`` CDR publishes, the executor spun after every
``--batch`` of them (a control period's sub-step states), until every
subscription has taken every message.  Prints the process CPU time per
delivery (the publish's share included) for each round, and what the
deliveries of a recorded 16 s lockstep drive at the shipped 20 Hz
(``--deliveries``, counted from its profile) cost at that rate.

Asserts nothing::

    python benchmarks/bench_delivery.py [--messages 3000] [--subs 3]
        [--rounds 3]
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=3000)
    ap.add_argument("--subs", type=int, default=3)
    ap.add_argument("--batch", type=int, default=10)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--deliveries", type=int, default=30014,
                    help="deliveries of the recorded 16 s lockstep drive "
                         "(its profile's hooked callbacks)")
    ap.add_argument("--domain", type=int, default=1 + os.getpid() % 100)
    args = ap.parse_args(argv)

    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.context import Context
    from rclpy.experimental import EventsExecutor
    from rclpy.node import Node
    from rclpy.serialization import serialize_message
    from rclpy.task import Future

    ctx = Context()
    rclpy.init(context=ctx, domain_id=args.domain)
    pub_node = Node("bench_delivery_pub", context=ctx)
    sub_node = Node("bench_delivery_sub", context=ctx)
    pub = pub_node.create_publisher(Odometry, "bench_delivery", 10000)
    want = args.messages * args.subs
    state = {"got": 0, "future": Future()}

    def on_message(_data):
        state["got"] += 1
        if state["got"] == want:
            state["future"].set_result(True)
    subs = [sub_node.create_subscription(Odometry, "bench_delivery",
                                         on_message, 10000, raw=True)
            for _ in range(args.subs)]
    ex = EventsExecutor(context=ctx)
    ex.add_node(pub_node)
    ex.add_node(sub_node)
    deadline = time.monotonic() + 5.0
    while pub.get_subscription_count() < len(subs) \
            and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.05)
    data = serialize_message(Odometry())
    per = []
    try:
        for r in range(args.rounds):
            state["got"], state["future"] = 0, Future()
            c0 = time.process_time()
            for i in range(args.messages):
                pub.publish(data)
                if i % args.batch == args.batch - 1:
                    ex.spin_once(timeout_sec=0.0)
            ex.spin_until_future_complete(state["future"], timeout_sec=30.0)
            cpu = time.process_time() - c0
            if state["got"] != want:
                print(f"round {r + 1}: {state['got']} of {want} delivered",
                      file=sys.stderr)
                return 1
            per.append(cpu / want)
            print(f"round {r + 1}: {args.messages} publishes x {args.subs} "
                  f"subscriptions: {cpu * 1e6 / want:.1f} us CPU per "
                  f"delivery")
    finally:
        ex.shutdown()
        pub_node.destroy_node()
        sub_node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    best = min(per)
    print(f"{args.deliveries} deliveries (a recorded 16 s lockstep drive at "
          f"20 Hz) at the best round's rate: {args.deliveries * best:.2f} s "
          f"CPU, before any callback does any work")
    return 0


if __name__ == "__main__":
    sys.exit(main())
