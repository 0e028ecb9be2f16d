#!/usr/bin/env python3
"""The latency the carry guard adds to the human's command, in real time.

Starts the installed ``carry_guard`` as its own process (the package's Fast
DDS profile, as ``run_scenario --mode realtime`` runs it, ``stamped:=true``)
and plays, from this process, the controller (status records at 20 Hz),
both robots' odometry (200 Hz, the pair healthy) and the human
(``TwistStamped`` on ``leader/cmd_vel_in`` at 20 Hz, stamped when sent).
The guard passes the header through, so on ``leader/cmd_vel`` the time from
the stamp to the receipt here is the round trip human -> guard -> leader:
the hop the guard adds plus one hop a leader's base would see anyway, and
the guard's own work (its ``/diagnostics`` report ``latency_us_mean`` and
``latency_us_max``, from the command's callback to its publish).  Prints
the figures; asserts nothing::

    python benchmarks/bench_guard.py [--seconds 20]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0,
                    help="commands sent for this long (default 20 s)")
    ap.add_argument("--domain", type=int, default=None)
    args = ap.parse_args(argv)
    if not args.seconds > 0:
        ap.error("--seconds must be > 0")

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import Twist, TwistStamped
    from nav_msgs.msg import Odometry
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    from carry_follower.control import status as st
    from carry_follower.ros.convert import (ns_to_stamp, stamp_to_ns,
                                            state_to_odometry)
    from carry_follower.ros.processes import (NodeProcess, default_prefix,
                                              node_env, stop_all, wait_until)
    prefix = default_prefix()
    if prefix is None:
        print("error: run 'make setup' first (no ament prefix)",
              file=sys.stderr)
        return 2
    domain = args.domain if args.domain is not None else \
        1 + (os.getpid() * 7) % 100
    env = node_env(prefix, domain)
    saved = os.environ.copy()
    os.environ.clear()
    os.environ.update(env)
    work = Path(tempfile.mkdtemp(prefix="bench_guard_"))
    procs = [NodeProcess("carry_guard", "carry_guard",
                         ["-p", "stamped:=true"], env, work)]
    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=(
        rclpy.signals.SignalHandlerOptions.NO))
    node = Node("bench_guard", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    cmd = node.create_publisher(TwistStamped, "leader/cmd_vel_in", 100)
    status = node.create_publisher(Float64MultiArray,
                                   "follower_controller/status", 100)
    odom = {w: node.create_publisher(Odometry, f"{w}/odom", 100)
            for w in ("leader", "follower")}
    lat, modes, diag = [], [], {}

    stamps = set()

    def on_out(m):
        # The human's commands only (not the guard's own stops).
        t = stamp_to_ns(m.header.stamp)
        if t in stamps:
            lat.append(time.time_ns() - t)

    def on_diag(a):
        for s in a.status:
            if s.name.endswith("carry guard"):
                diag.update({kv.key: kv.value for kv in s.values})
    node.create_subscription(TwistStamped, "leader/cmd_vel", on_out, 1000)
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 100)

    def now():
        return time.time_ns()

    def feed_odom():
        t = now()
        odom["follower"].publish(state_to_odometry(
            t, "odom", "f", [1.0, 0.5, math.pi / 2], [0.0, 0.0]))
        odom["leader"].publish(state_to_odometry(
            t, "odom", "l", [1.0, 1.0, math.pi / 2], [0.0, 0.0]))

    def feed_status():
        rec = {"stamp_s": now() * 1e-9, "readiness": st.ENGAGED,
               "source": st.SOURCE_CODE["qp"], "d_min": 0.4, "d_max": 0.6,
               "d_des": 0.5}
        m = Float64MultiArray(data=st.encode(rec))
        m.layout.dim = [MultiArrayDimension(label=st.STATUS_LABEL,
                                            size=len(m.data),
                                            stride=len(m.data))]
        status.publish(m)
    node.create_timer(0.005, feed_odom)
    node.create_timer(0.05, feed_status)
    code = 0
    try:
        if not wait_until(lambda: cmd.get_subscription_count() > 0
                          and node.count_publishers("leader/cmd_vel") > 0,
                          30.0, spin=lambda: ex.spin_once(timeout_sec=0.01),
                          procs=procs):
            print("error: carry_guard did not connect", file=sys.stderr)
            return 1
        # The pair healthy for a moment before the human drives.
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.005)
        sent = 0
        t_end = time.monotonic() + args.seconds
        next_cmd = time.monotonic()
        while time.monotonic() < t_end:
            if time.monotonic() >= next_cmd:
                m = TwistStamped()
                m.twist = Twist()
                m.twist.linear.x = 0.3
                t = now()
                stamps.add(t)
                m.header.stamp = ns_to_stamp(t)
                cmd.publish(m)
                sent += 1
                next_cmd += 0.05
            ex.spin_once(timeout_sec=0.002)
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.01)
    finally:
        stop_all(procs)
        node.destroy_node()
        ex.shutdown()
        rclpy.try_shutdown(context=ctx)
        os.environ.clear()
        os.environ.update(saved)
    if not lat:
        print("error: nothing came back from the guard", file=sys.stderr)
        return 1
    us = sorted(x / 1e3 for x in lat)

    def q(p):
        return us[min(len(us) - 1, int(p * len(us)))]
    print(f"carry_guard latency, load average "
          f"{open('/proc/loadavg').read().split()[:3]}")
    print(f"  commands sent {sent}, passed back {len(us)} "
          f"(mode at the end: {diag.get('mode', '?')}; decisions that held "
          f"the leader, per reason: "
          f"{ {k[8:]: v for k, v in diag.items() if k.startswith('stopped_') and v != '0'} })")
    print(f"  human -> guard -> here (two DDS hops): median "
          f"{statistics.median(us):.0f} us, p90 {q(0.9):.0f} us, p99 "
          f"{q(0.99):.0f} us, max {us[-1]:.0f} us")
    print(f"  inside the guard (callback to publish): mean "
          f"{diag.get('latency_us_mean', '?')} us, max "
          f"{diag.get('latency_us_max', '?')} us")
    print("  one control period is 50000 us")
    return code


if __name__ == "__main__":
    sys.exit(main())
