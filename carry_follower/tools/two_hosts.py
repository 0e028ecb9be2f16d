"""Two hosts on one machine: ``leader_sim`` (and the Twist source) in one
Linux network namespace, ``follower_sim`` + ``follower_controller`` in
another, joined by a veth pair; DDS over UDPv4 only, discovery across the
link.  Runs the paper's straight scenario and prints the run summary.

No root needed: the tool re-runs itself under ``unshare -rnm --fork`` (a
user namespace with its own network and mount namespaces: "host A"),
starts "host B" with ``unshare -nm`` and moves one end of the veth pair
into it.  Each host gets its own empty ``/dev/shm`` (tmpfs), so no
shared-memory transport can join them; traffic crosses the veth or not at
all.  DDS: ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4`` with
``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` (with ``LOCALHOST`` rmw_fastrtps
would add shared memory again) and a multicast route on both veth ends for
discovery.  The figures come from this process (on host A): leader
odometry from A, follower odometry and the controller's status across the
link, the same summary code as ``run_scenario``.

    python -m carry_follower.tools.two_hosts [--summary-json F] [--dmin 0.45 --dmax 0.55]

Exit codes: 0 run done (the summary says whether the band held), 1 a node
failed, 3 network namespaces are not available here (the reason printed).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

INSIDE = "CARRY_FOLLOWER_TWO_HOSTS_INSIDE"
NO_NETNS = 3
A_ADDR, B_ADDR = "10.231.0.1/24", "10.231.0.2/24"


def netns_unavailable() -> str | None:
    """Why user + network + mount namespaces cannot be used here, or None."""
    for tool in ("unshare", "nsenter", "ip", "mount"):
        if shutil.which(tool) is None:
            return f"'{tool}' not found"
    try:
        res = subprocess.run(
            ["unshare", "-rnm", "--fork", "sh", "-c",
             "ip link set lo up && ip link add v0 type veth peer name v1 "
             "&& mount -t tmpfs tmpfs /dev/shm && unshare -nm true"],
            capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"unshare failed: {exc}"
    if res.returncode != 0:
        return (f"unshare -rnm (user, network and mount namespaces) failed: "
                f"{res.stderr.strip() or res.returncode}")
    return None


def _run(cmd, **kw):
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=20,
                         **kw)
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: {res.stderr.strip()}")
    return res.stdout


def _counter(dev: str, what: str) -> int:
    """rx_bytes / tx_bytes of ``dev`` in this network namespace
    (``/proc/net/dev`` follows the namespace; ``/sys`` does not here)."""
    for line in Path("/proc/net/dev").read_text().splitlines():
        name, _, rest = line.partition(":")
        if name.strip() == dev:
            f = rest.split()
            return int(f[0] if what == "rx_bytes" else f[8])
    raise RuntimeError(f"no device {dev}")


def inside(args) -> int:
    """Host A: this process, inside the new namespaces."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from ..params import ParameterError
    from ..ros.processes import (NodeFailed, NodeProcess, check_alive,
                                 default_prefix, set_parameters_of, stop_all,
                                 wait_until, workspace_env)
    from ..simulation.sim import config_from_args, print_summary
    from ..control.status import ENGAGED
    from .run_scenario import Collector, write_params_file

    try:
        cfg = config_from_args(args)
    except (ValueError, ParameterError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from ..simulation.scenarios import load_scenario
    scenario = load_scenario(args.scenario or "straight")
    prefix = Path(args.prefix) if args.prefix else default_prefix()
    # Host A's network and /dev/shm.
    _run(["ip", "link", "set", "lo", "up"])
    _run(["mount", "-t", "tmpfs", "tmpfs", "/dev/shm"])
    holder = subprocess.Popen(["unshare", "-nm", "--propagation", "private",
                               "sleep", "100000"])
    procs: list = []
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    ctx = None
    try:
        me = os.readlink("/proc/self/ns/net")
        deadline = time.monotonic() + 10
        while os.readlink(f"/proc/{holder.pid}/ns/net") == me:
            if time.monotonic() > deadline:
                raise RuntimeError("host B's namespace did not appear")
            time.sleep(0.01)
        b = ["nsenter", "-t", str(holder.pid), "-n", "-m"]
        _run(["ip", "link", "add", "veth0", "type", "veth", "peer", "name",
              "veth1", "netns", str(holder.pid)])
        _run(b + ["mount", "-t", "tmpfs", "tmpfs", "/dev/shm"])
        for pre, dev, addr in (([], "veth0", A_ADDR), (b, "veth1", B_ADDR)):
            _run(pre + ["ip", "link", "set", "lo", "up"])
            _run(pre + ["ip", "addr", "add", addr, "dev", dev])
            _run(pre + ["ip", "link", "set", dev, "up"])
            _run(pre + ["ip", "route", "add", "224.0.0.0/4", "dev", dev])
        env = workspace_env(prefix)
        for var in ("FASTRTPS_DEFAULT_PROFILES_FILE", "ROS_STATIC_PEERS",
                    "ROS_LOCALHOST_ONLY"):
            env.pop(var, None)
        env.update(FASTDDS_BUILTIN_TRANSPORTS="UDPv4",
                   ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET",
                   ROS_DOMAIN_ID=str(args.domain))
        os.environ.clear()
        os.environ.update(env)
        params = write_params_file(cfg, work / "params.yaml")
        ros_args = ["--params-file", str(params)]
        csv = work / "leader_twist.csv"
        scenario.profile.to_csv(csv)
        logs = work / "logs"

        def fmt(pose):
            return "[" + ",".join(repr(float(x)) for x in pose) + "]"
        tx0, rx0 = _counter("veth0", "tx_bytes"), _counter("veth0",
                                                            "rx_bytes")
        t_start = time.monotonic()
        procs += [
            NodeProcess("leader_sim", "leader_sim", ros_args + [
                "-p", f"initial_pose:={fmt(scenario.leader_start)}"],
                env, logs),
            NodeProcess("twist_player", "twist_player", [
                "-p", f"csv:={csv}", "-p", "enabled:=false"], env, logs),
            NodeProcess("follower_sim", "follower_sim", ros_args + [
                "-p", f"initial_pose:={fmt(scenario.follower_start)}"],
                env, logs, wrapper=tuple(b)),
            NodeProcess("follower_controller", "follower_controller",
                        ros_args, env, logs, wrapper=tuple(b)),
        ]
        ctx = Context()
        rclpy.init(context=ctx, signal_handler_options=(
            rclpy.signals.SignalHandlerOptions.NO))
        node = Node("two_hosts", context=ctx)
        collector = Collector(node, cfg, 2.0, True)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)

        def spin():
            ex.spin_once(timeout_sec=0.02)
        if not wait_until(lambda: collector.last_readiness == ENGAGED
                          and node.count_publishers("/leader/cmd_vel") > 0,
                          60.0, spin=spin, procs=procs):
            raise NodeFailed("the controller on host B did not engage "
                             "within 60 s")
        engaged_s = time.monotonic() - t_start
        set_parameters_of(node, "twist_player", {"enabled": True}, spin)
        end = time.monotonic() + (args.duration or scenario.duration)
        while time.monotonic() < end:
            check_alive(procs)
            spin()
        stop_all(reversed(procs))
        procs = []
        t_stop = time.monotonic() + 0.3
        while time.monotonic() < t_stop:
            spin()
        summary = collector.data.summary()

        def gap(store):
            t = sorted(store)
            return max((b - a for a, b in zip(t, t[1:])), default=0) * 1e-9
        from ..control.status import SOURCES, decode_many
        steps = decode_many(collector.data.status_label or "",
                            collector.data.status_rows) \
            if collector.data.status_rows else {"source": []}
        summary.update(
            leader_odom_gap_max_s=gap(collector.data.leader),
            follower_odom_gap_max_s=gap(collector.data.follower),
            steps_by_source={name: int(sum(1 for x in steps["source"]
                                           if int(x) == k))
                             for k, name in enumerate(SOURCES)})
        summary.update(
            scenario=scenario.name, mode="two_hosts",
            engaged_after_start_s=engaged_s,
            veth_tx_bytes=_counter("veth0", "tx_bytes") - tx0,
            veth_rx_bytes=_counter("veth0", "rx_bytes") - rx0,
            shm_files_host_a=sorted(os.listdir("/dev/shm")),
            shm_files_host_b=sorted(_run(b + ["ls", "-A", "/dev/shm"])
                                    .split()),
            transport="UDPv4", discovery_range="SUBNET",
            addresses=[A_ADDR, B_ADDR])
        node.destroy_node()
        ex.shutdown()
    except NodeFailed as exc:
        print(f"error: {exc}", file=sys.stderr)
        for p in procs:
            print(f"--- {p.name}:\n{p.tail()}", file=sys.stderr)
        return 1
    finally:
        stop_all(reversed(procs))
        if ctx is not None:
            rclpy.try_shutdown(context=ctx)
        holder.kill()
        holder.wait()
    print(f"two hosts: host A {A_ADDR} (leader_sim, twist_player), host B "
          f"{B_ADDR} (follower_sim, follower_controller), veth, "
          f"UDPv4 only, own /dev/shm each")
    print(f"engaged {summary['engaged_after_start_s']:.2f} s after start; "
          f"veth0 sent {summary['veth_tx_bytes']} B, received "
          f"{summary['veth_rx_bytes']} B; shared-memory files: host A "
          f"{summary['shm_files_host_a']}, host B "
          f"{summary['shm_files_host_b']}")
    print(f"scenario {scenario.name}, band [{summary['band'][0]}, "
          f"{summary['band'][1]}]:")
    print_summary(summary)
    if args.summary_json:
        Path(args.summary_json).write_text(json.dumps(summary, indent=2))
    return 0


def build_parser():
    from ..simulation.sim import build_arg_parser
    ap = build_arg_parser("two_hosts", __doc__.splitlines()[0])
    ap.add_argument("--domain", type=int, default=None,
                    help="ROS_DOMAIN_ID (default: from the process id)")
    ap.add_argument("--prefix", help="ament prefix holding the package "
                                     "(default: as run_scenario finds it)")
    ap.add_argument("--work", help="directory for logs and parameters")
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if os.environ.get(INSIDE):
        return inside(args)
    why = netns_unavailable()
    if why is not None:
        print(f"two_hosts: network namespaces not available: {why}",
              file=sys.stderr)
        return NO_NETNS
    import tempfile
    argv = list(sys.argv[1:] if argv is None else argv)
    if args.domain is None:
        argv += ["--domain", str(1 + (os.getpid() * 11) % 100)]
    tmp = None
    if args.work is None:
        tmp = tempfile.mkdtemp(prefix="two_hosts_")
        argv += ["--work", tmp]
    if args.prefix is None:
        from ..ros.processes import default_prefix
        prefix = default_prefix()
        if prefix is None:
            print("error: run 'make setup' first (no ament prefix)",
                  file=sys.stderr)
            return 2
        argv += ["--prefix", str(prefix)]
    env = dict(os.environ)
    env[INSIDE] = "1"
    res = subprocess.run(["unshare", "-rnm", "--fork", "--propagation",
                          "private", sys.executable, "-m",
                          "carry_follower.tools.two_hosts", *argv], env=env)
    if tmp is not None and res.returncode == 0:
        shutil.rmtree(tmp, ignore_errors=True)
    return res.returncode


if __name__ == "__main__":
    sys.exit(main())
