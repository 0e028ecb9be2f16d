"""Cost of the controller's ``~/markers`` per published array and per
control step at a given marker rate and control rate.

Builds the markers of a real controller step (core only) and converts and
publishes them the way ``follower_controller`` does (a real rclpy
publisher, nobody subscribed, plus a run with a subscriber in the same
process to include serialization to a reader).  Prints median / p90 / max
per marker array, and the share of a control period the default throttle
costs.

    .venv/bin/python benchmarks/bench_markers.py [--rate 10] [--control-hz 100]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000,
                    help="marker arrays to build and publish")
    ap.add_argument("--rate", type=float, default=10.0,
                    help="marker rate [Hz] (the node's default)")
    ap.add_argument("--control-hz", type=float, default=100.0,
                    help="control rate the share is computed for [Hz]")
    args = ap.parse_args(argv)

    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from visualization_msgs.msg import MarkerArray

    from carry_follower.control.controller import FollowerController
    from carry_follower.io.markers import step_markers
    from carry_follower.params import Config
    from carry_follower.ros.markers import MarkerConverter

    cfg = Config()
    core = FollowerController.from_config(cfg)
    res = core.step([0.5, 0.0, 0.0], [0.4, 0.1], [0.0, 0.0, 0.0], [0.3, 0.0])
    c = cfg.controller
    band = (c.d_min, c.d_des, c.d_max)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "OFF"
    ctx = Context()
    rclpy.init(context=ctx)
    node = Node("bench_markers", context=ctx)
    pub = node.create_publisher(MarkerArray, "markers", 10)
    conv = MarkerConverter("odom")
    got = []
    try:
        for label, subscribe in (("no subscriber", False),
                                 ("subscriber in process", True)):
            if subscribe:
                node.create_subscription(MarkerArray, "markers",
                                         got.append, 10)
                ex = SingleThreadedExecutor(context=ctx)
                ex.add_node(node)
            times = {"build": [], "convert": [], "publish": []}
            for k in range(args.n):
                t0 = time.perf_counter()
                # as in the node: the predictions are computed for the
                # status record anyway; a fresh result each time would
                # re-time them, so take them out of the measurement.
                fp, lp = res.follower_pred, res.leader_pred
                specs = step_markers([0.5 + 1e-4 * k, 0.0], [0.0, 0.0], band,
                                     res.distance, fp, lp)
                t1 = time.perf_counter()
                msg = conv.to_msg(specs, 1_000_000 * k)
                t2 = time.perf_counter()
                pub.publish(msg)
                t3 = time.perf_counter()
                times["build"].append(t1 - t0)
                times["convert"].append(t2 - t1)
                times["publish"].append(t3 - t2)
                if subscribe and k % 50 == 0:
                    ex.spin_once(timeout_sec=0.0)
            tot = np.add(np.add(times["build"], times["convert"]),
                         times["publish"]) * 1e6
            print(f"{label}: {args.n} marker arrays "
                  f"({len(specs)} markers, "
                  f"{sum(len(m.points) for m in msg.markers)} points)")
            for k, v in times.items():
                v = np.asarray(v) * 1e6
                print(f"  {k:8s} median {np.median(v):7.1f} us  p90 "
                      f"{np.percentile(v, 90):7.1f} us  max {v.max():8.1f} us")
            med, p90 = np.median(tot), np.percentile(tot, 90)
            per_step = med * min(1.0, args.rate / args.control_hz)
            period_us = 1e6 / args.control_hz
            print(f"  total    median {med:7.1f} us  p90 {p90:7.1f} us; at "
                  f"{args.rate:g} Hz markers and {args.control_hz:g} Hz "
                  f"control: {per_step:.1f} us per step on average = "
                  f"{100 * per_step / period_us:.2f} % of the "
                  f"{period_us / 1e3:g} ms period (a marked step: "
                  f"{100 * med / period_us:.1f} %)")
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    print(f"load average: {os.getloadavg()[0]:.2f} "
          f"{os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
