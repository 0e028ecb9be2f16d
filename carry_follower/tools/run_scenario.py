"""``run_scenario``: the orchestrator (in place of a launch file).

Starts the leader, the follower plant, the controller, a Twist source for
the leader, the carry guard between the two (``--no-guard``: without) and
the recorder; waits until every node is up and connected;
runs; shuts everything down cleanly (zero torque, a complete bag); prints
the summary table; exits non-zero naming the node when one dies.

``--mode lockstep``: the real nodes composed in this process on simulated
time, deterministic, as fast as the machine allows.
``--mode realtime``: each node its own process on wall time, resolved
through the ament index like ``ros2 run`` (build with ``make setup`` or
``colcon build`` first).  ``--scenario teleop`` (realtime) lets whatever
publishes on ``leader/cmd_vel`` drive the leader until Ctrl-C or
``--duration``.

The controller is a managed node: a realtime run starts it unconfigured
and drives ``configure`` and ``activate`` over its lifecycle services once
every node is up; ``--pause-at T --resume-at T`` deactivate it (it brakes
the follower to rest, then zero torque) and activate it again T seconds
into the drive.  ``--foxglove [PORT]`` serves the run's topics live on a
Foxglove WebSocket server on 127.0.0.1 (``--foxglove-host`` to change).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

import yaml

from ..analysis.rundata import (WORLD_TOPICS, RunData, add_world_message,
                                margin)
from ..params import Config, ParameterError
from ..simulation.scenarios import (PAPER_FOLLOWER_START, PAPER_LEADER_START, Scenario,
                         TwistProfile)
from ..simulation.sim import (build_arg_parser, config_from_args, faults_from_args,
                   plant_from_args, print_summary, scenario_from_args)

#: The run's topics and types: what the recorder writes.
TOPICS = {
    "/leader/cmd_vel": "geometry_msgs/msg/Twist",
    "/leader/cmd_vel_in": "geometry_msgs/msg/Twist",
    "/leader/odom": "nav_msgs/msg/Odometry",
    "/leader/twist": "geometry_msgs/msg/Twist",
    "/follower/odom": "nav_msgs/msg/Odometry",
    "/follower/wheel_torques": "std_msgs/msg/Float64MultiArray",
    "/follower/joint_states": "sensor_msgs/msg/JointState",
    "/follower_controller/status": "std_msgs/msg/Float64MultiArray",
    "/follower_controller/markers": "visualization_msgs/msg/MarkerArray",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
}
CLOCK_TOPIC = {"/clock": "rosgraph_msgs/msg/Clock"}
#: What a run's data takes of the MuJoCo world's topics (the load's slide
#: and drops, the world's /diagnostics).
WORLD_MESSAGES = {"/load/slide": WORLD_TOPICS["/load/slide"],
                  "/load/dropped": WORLD_TOPICS["/load/dropped"],
                  "/diagnostics": TOPICS["/diagnostics"]}

#: How long a realtime system may take to come up and connect.
STARTUP_TIMEOUT_S = 30.0


def topics_for(lockstep: bool, stamped: bool = False,
               world: str = "plant") -> dict[str, str]:
    t = dict(TOPICS)
    if world == "mujoco":
        t.update(WORLD_TOPICS)
    if stamped:
        t["/leader/cmd_vel"] = "geometry_msgs/msg/TwistStamped"
        t["/leader/cmd_vel_in"] = "geometry_msgs/msg/TwistStamped"
    if lockstep:
        t.update(CLOCK_TOPIC)
    return t


def write_params_file(cfg: Config, path: Path) -> Path:
    """The run's core parameters for every node, in ros__parameters form."""
    nested: dict = {}
    for key, value in cfg.flat().items():
        group, _, name = key.partition(".")
        nested.setdefault(group, {})[name] = (list(value)
                                              if isinstance(value, tuple)
                                              else value)
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": nested}},
                                   sort_keys=False))
    return path


class Collector:
    """Feeds a :class:`RunData` from the live topics and prints progress."""

    def __init__(self, node, cfg: Config, progress_period_s: float,
                 quiet: bool, recorder=None, world: str = "plant"):
        """``recorder``: a :class:`~carry_follower.nodes.recorder.Recorder`
        in the same process that records these topics; the collector then
        reads the messages it records (the same bytes, in the same order)
        instead of taking each a second time from its own subscriptions."""
        from nav_msgs.msg import Odometry
        from std_msgs.msg import Float64MultiArray

        from ..ros.cdr import Float64ArrayDecoder, odometry_state
        from ..ros.convert import Rejected
        self.data = RunData()
        self.cfg = cfg
        self.quiet = quiet
        self.period_ns = int(progress_period_s * 1e9)
        self.t0_ns: int | None = None
        self.next_ns = 0
        self.status_count = 0
        self.last_stamp_ns: int | None = None
        self.last_source = -1
        self.last_readiness = -1
        self.counts = {"/leader/odom": 0, "/follower/odom": 0,
                       "/follower_controller/status": 0}

        # Raw bytes, decoded by carry_follower.ros.cdr: every sub-step state
        # passes here, and rclpy's message objects cost ~10x more.
        def odom(which):
            def cb(data):
                self.counts[f"/{which}/odom"] += 1
                try:
                    stamp, pose, twist = odometry_state(data)
                except Rejected:
                    return
                self.data.add_odom(which, stamp, pose, twist)
            return cb
        # The status as bytes too (cdr.Float64ArrayDecoder), a record
        # every control step.
        self._status_dec = Float64ArrayDecoder()
        if recorder is not None:
            from rclpy.serialization import deserialize_message
            recorder.add_listener("leader/odom", odom("leader"))
            recorder.add_listener("follower/odom", odom("follower"))
            recorder.add_listener("follower_controller/status",
                                  self._on_status)
            if world == "mujoco":
                from ..io.bag import get_message_class as get_message
                for topic, type_name in WORLD_MESSAGES.items():
                    cls = get_message(type_name)

                    def listen(data, topic=topic, cls=cls):
                        add_world_message(self.data, topic,
                                          deserialize_message(data, cls))
                    recorder.add_listener(topic.lstrip("/"), listen)
            return
        node.create_subscription(Odometry, "leader/odom", odom("leader"),
                                 1000, raw=True)
        node.create_subscription(Odometry, "follower/odom", odom("follower"),
                                 1000, raw=True)
        node.create_subscription(Float64MultiArray,
                                 "follower_controller/status",
                                 self._on_status, 1000, raw=True)
        if world == "mujoco":
            from ..io.bag import get_message_class as get_message
            for topic, type_name in WORLD_MESSAGES.items():
                node.create_subscription(
                    get_message(type_name), topic,
                    lambda msg, topic=topic: add_world_message(
                        self.data, topic, msg), 1000)

    def _on_status(self, data: bytes) -> None:
        from ..control.status import label_index
        from ..ros.convert import Rejected
        self.counts["/follower_controller/status"] += 1
        try:
            label, values = self._status_dec.decode(data)
        except Rejected:
            return
        index = label_index(label)
        if len(values) != len(index) or "stamp_s" not in index:
            return
        self.data.add_status(label, values)
        self.status_count += 1

        def field(name, default=-1.0):
            i = index.get(name)
            return default if i is None else values[i]
        stamp = int(round(field("stamp_s") * 1e9))
        self.last_stamp_ns = stamp
        self.last_source = int(field("source"))
        self.last_readiness = int(field("readiness"))
        if self.t0_ns is None:
            self.t0_ns = stamp
        if not self.quiet and stamp - self.t0_ns >= self.next_ns:
            self.next_ns += self.period_ns
            d = field("distance")
            m = margin(d, field("d_min"), field("d_max"))
            print(f"  t={(stamp - self.t0_ns) * 1e-9:7.2f}s  D={d:.3f} m  "
                  f"band margin={m:+.3f} m  level={int(field('level'))}",
                  file=sys.stderr, flush=True)


def process_cpu_s(pid: int) -> float | None:
    """User + system CPU time of a running process [s] (Linux /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1]
        utime, stime = fields.split()[11:13]
        return (int(utime) + int(stime)) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def watch_at_lower_priority(by: int) -> tuple[int, bool]:
    """Run this process (which only watches: progress and summary) ``by``
    nice levels lower: every thread, Fast DDS's receive threads among them
    (a nice is a thread's: ``os.nice`` set the main thread alone, and the
    receive threads woke at nice 0 for every state), and, when this process
    leads its session, the session's autogroup, which is what weighs
    against the nodes' own sessions where Linux schedules by autogroup.
    Returns ``(threads set, autogroup set)``; a refusal leaves it as it
    was."""
    from ..ros.realtime import NICE_MAX, set_nice
    try:
        nice = min(NICE_MAX, os.getpriority(os.PRIO_PROCESS, 0) + int(by))
        return set_nice(nice)
    except (OSError, ValueError):
        return 0, False


def _finish(data: RunData, args, scenario_name: str, mode: str,
            cfg: Config, extra: dict | None = None) -> dict:
    summary = data.summary()
    summary.update(extra or {})
    summary["scenario"] = scenario_name
    summary["constraint_mode"] = cfg.controller.constraint_mode
    summary["mode"] = mode
    print(f"scenario {scenario_name} ({mode}), band "
          f"[{summary['band'][0]}, {summary['band'][1]}], constraints "
          f"{cfg.controller.constraint_mode}:")
    print_summary(summary)
    if args.summary_json:
        p = Path(args.summary_json)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(summary, indent=2))
        print(f"summary written to {p}")
    if args.plots:
        from ..analysis.plotting import plot_trace
        for p in plot_trace(data.arrays(), summary, args.plots,
                            prefix=f"{scenario_name}_"):
            print(f"wrote {p}")
    if getattr(args, "compare_paper", False) and args.scenario != "teleop":
        print_paper_comparison(summary, args, cfg)
    return summary


#: Rows of the side-by-side comparison with the paper's method.
COMPARE_KEYS = (("violations", "samples outside the band", "d"),
                ("time_outside_band_s", "time outside the band [s]", ".3f"),
                ("d_min", "min D [m]", ".4f"), ("d_max", "max D [m]", ".4f"),
                ("d_rms_error", "RMS(D - D^d) after 2 s [m]", ".4f"),
                ("solver_failures", "QP failures", "d"))


def print_paper_comparison(summary: dict, args, cfg: Config) -> dict:
    """The same drive and band with the paper's method (core simulator,
    which lockstep equals), printed beside this run's figures."""
    from ..params import paper_faithful_overrides
    from ..simulation.sim import simulate
    paper_cfg = cfg.with_overrides(paper_faithful_overrides())
    paper = simulate(paper_cfg, scenario_from_args(args),
                     args.duration).summary()
    mode = cfg.controller.constraint_mode
    print(f"\nthis run ({mode}) beside the paper's method on the same "
          f"drive and band:")
    print(f"  {'':30s} {'this run':>10s} {'paper':>10s}")
    for key, label, fmt in COMPARE_KEYS:
        print(f"  {label:30s} {summary[key]:>10{fmt}} {paper[key]:>10{fmt}}")
    return paper


def start_live_view(node, args, stamped: bool = False):
    """The ``--foxglove`` server for the run's topics on ``node`` (None
    without ``--foxglove``); waits up to ``--foxglove-wait`` seconds for a
    client to subscribe before the run goes on."""
    if args.foxglove is None:
        return None
    from ..ros.live import LiveView
    live = LiveView(node, topics_for(False, stamped), host=args.foxglove_host,
                    port=args.foxglove)
    print(f"foxglove: live view on {live.url} (Foxglove: Open connection -> "
          f"Foxglove WebSocket; layout "
          f"share/carry_follower/foxglove/carry_follower_layout.json)",
          file=sys.stderr, flush=True)
    if args.foxglove_wait > 0.0:
        deadline = time.monotonic() + args.foxglove_wait
        while time.monotonic() < deadline and not any(
                ch.has_sinks() for ch in live.channels.values()):
            time.sleep(0.05)
    return live


# -- lockstep -------------------------------------------------------------------

def run_lockstep(args, cfg: Config, scenario: Scenario,
                 leader_records=None, faults=None) -> int:
    """``leader_records`` (from a bag) replace the simulated leader."""
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from ..ros.lockstep import LockstepRunner, StageTimeout

    ctx = Context()
    # Every node of a lockstep run lives in this process: discovery OFF
    # keeps other ROS processes on the machine (another run on the same
    # domain) from injecting messages into a deterministic run.
    saved_range = os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE")
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "OFF"
    try:
        rclpy.init(context=ctx, signal_handler_options=(
            rclpy.signals.SignalHandlerOptions.NO))
    finally:
        if saved_range is None:
            del os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"]
        else:
            os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = saved_range
    runner = None
    collector = None
    recorder = None
    live = None
    interrupted = False
    previous = {}
    try:
        def make_collector(context):
            node = Node("run_scenario", context=context)
            nonlocal collector, live
            # With a recorder (made first), from what it records.
            collector = Collector(node, cfg, args.progress_period,
                                  args.quiet, recorder=recorder,
                                  world=args.world)
            live = start_live_view(node, args)
            return node

        extra = [make_collector]
        if args.record:
            def make_recorder(context):
                from ..nodes.recorder import Recorder
                topics = topics_for(True, world=args.world)
                nonlocal recorder
                # Without message info, each message in its own callback:
                # the EventsExecutor of the lockstep cannot hand the info
                # over, and does not go by the batched takes' callback group.
                recorder = Recorder(context=context, taken_by_owner=True,
                                    parameter_overrides=[
                    Parameter("output", value=str(args.record)),
                    Parameter("take_period", value=0.0),
                    Parameter("topics", value=list(topics)),
                    Parameter("types", value=list(topics.values())),
                    Parameter("use_sim_time", value=True)])
                return recorder
            extra.insert(0, make_recorder)
        cli = (["--ros-args", "--params-file", args.params_file]
               if args.params_file else None)
        plant = plant_from_args(args, cfg)
        sims = {"publish_substeps": not args.control_rate_states}
        node_params = {"leader_sim": dict(sims), "follower_sim": dict(sims),
                       "carry_world": dict(sims)}
        if plant is not None:
            node_params["follower_sim"].update({
                f"robot.{k}": v for k, v in plant.to_mapping().items()})
        runner = LockstepRunner(cfg, scenario, ctx, cli_args=cli,
                                extra_nodes=extra, node_params=node_params,
                                leader_records=leader_records, faults=faults,
                                guard=not args.no_guard
                                and leader_records is None,
                                world=args.world)
        previous = {sig: signal.signal(sig, runner.interrupt)
                    for sig in (signal.SIGINT, signal.SIGTERM)}
        print(f"lockstep: {scenario.name}, {args.duration or scenario.duration}"
              f" s simulated", file=sys.stderr)
        t0, c0 = time.monotonic(), time.process_time()
        plan = []
        if args.pause_at is not None:
            plan = [(args.pause_at, "deactivate"),
                    (args.resume_at, "activate")]
        n = runner.run(args.duration, plan=plan)
        wall = time.monotonic() - t0
        cpu = time.process_time() - c0
        # every status record the controller published (one a step; fewer
        # while it was deactivated)
        sent = runner.nodes.controller.status_sent
        runner.spin_until(lambda: collector.status_count >= sent, 5.0)
        sim_s = n * cfg.controller.ts
        # CPU time beside wall time: on a shared machine it is the figure
        # that does not depend on the others' load.
        print(f"lockstep: {n} steps, {sim_s:.2f} s simulated in "
              f"{wall:.3f} s wall, {cpu:.3f} s CPU "
              f"({sim_s / wall:.1f}x real time)", file=sys.stderr)
    except KeyboardInterrupt:
        interrupted = True
        print("interrupted: shutting down", file=sys.stderr)
    except StageTimeout as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    finally:
        if runner is not None:
            if recorder is not None:
                # Every message still in flight, the controller's final
                # zero torque among them, reaches the bag.
                runner.stop_controller()
                runner.spin_until_quiet(lambda: dict(recorder.message_counts))
            runner.shutdown()
        if live is not None:
            live.close()
        rclpy.try_shutdown(context=ctx)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if args.record:
        print(f"bag written to {args.record}")
    if collector is None or not collector.data.follower:
        return 0 if interrupted else 1
    _finish(collector.data, args, scenario.name, "lockstep", cfg)
    return 0


# -- realtime -------------------------------------------------------------------

def run_realtime(args, cfg: Config, scenario: Scenario | None,
                 faults=None) -> int:
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node

    from ..control.status import ENGAGED, READINESS
    from ..ros.lifecycle import LifecycleClient, LifecycleError
    from ..ros.realtime import (CPUIDLE_DRIVER_PATH, NO_CPUIDLE_DRIVER,
                                NO_CPUIDLE_NOTE, cpuidle_driver)
    from ..ros.spin import make_executor, spin_until_quiet, stop_on_signals
    from ..ros.processes import (NodeFailed, NodeProcess, check_alive,
                                 dds_profile_path, default_prefix,
                                 scheduling_refusals, set_parameters_of,
                                 stop_all, wait_until, with_dds_profile,
                                 workspace_env)
    prefix = default_prefix()
    if prefix is None:
        print("error: carry_follower is not built into an ament prefix; run "
              "'make setup' (or colcon build and source install/setup.sh)",
              file=sys.stderr)
        return 2
    env = workspace_env(prefix)
    if not args.no_dds_profile:
        profile = (Path(args.dds_profile).resolve() if args.dds_profile
                   else dds_profile_path(prefix))
        if not profile.is_file():
            print(f"error: --dds-profile {profile}: no such file",
                  file=sys.stderr)
            return 2
        # This process's own participant (the collector) uses it too: set
        # before the first node is created.
        env = with_dds_profile(env, profile)
        for var in ("FASTRTPS_DEFAULT_PROFILES_FILE",
                    "ROS_AUTOMATIC_DISCOVERY_RANGE"):
            os.environ[var] = env[var]
        for var in set(os.environ) - set(env):
            del os.environ[var]
        print(f"realtime: Fast DDS profile {profile}", file=sys.stderr)
    work = Path(tempfile.mkdtemp(prefix="carry_follower_run_"))
    log_dir = Path(args.log_dir) if args.log_dir else work / "logs"
    params = write_params_file(cfg, work / "params.yaml")
    plant = plant_from_args(args, cfg)
    plant_args = []
    if plant is not None:
        plant_args = ["--params-file", str(write_params_file(
            cfg.with_overrides({f"robot.{k}": v for k, v in
                                plant.to_mapping().items()}),
            work / "plant_params.yaml"))]
    sim_args = ([] if args.state_rate is None
                else ["-p", f"state_rate:={args.state_rate!r}"])
    ros_args = []
    if args.params_file:
        ros_args += ["--params-file", str(Path(args.params_file).resolve())]
    ros_args += ["--params-file", str(params)]
    rt_args = []
    if args.realtime_priority:
        # the control loop: simulators, controller, guard, fault relay
        rt_args = ["-p", f"realtime_priority:={args.realtime_priority}"]
    if args.loop_nice:
        rt_args += ["-p", f"nice:={args.loop_nice}"]
    ros_args += rt_args
    if scenario is not None:
        leader_start = scenario.leader_start
        follower_start = scenario.follower_start
    else:
        leader_start, follower_start = PAPER_LEADER_START, \
            PAPER_FOLLOWER_START
    procs: list = []
    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=(
        rclpy.signals.SignalHandlerOptions.NO))
    node = Node("run_scenario", context=ctx)
    collector = Collector(node, cfg, args.progress_period, args.quiet,
                          world=args.world)
    try:
        live = start_live_view(node, args, args.stamped)
    except RuntimeError as exc:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        print(f"error: {exc}", file=sys.stderr)
        return 2
    # The EventsExecutor: this process takes every state at 200 Hz and every
    # status record, and the SingleThreadedExecutor's wait set, rebuilt in
    # Python for each, made it the heaviest process after the recorder.
    ex = make_executor(ctx)
    ex.add_node(node)
    # Ctrl-C and SIGTERM set a flag that the spin turns into
    # KeyboardInterrupt between events: raised inside one of the
    # EventsExecutor's callbacks, it was lost, and a loaded run drove on.
    signals, old_handlers = stop_on_signals()

    def spin():
        ex.spin_once(timeout_sec=0.02)
        if signals:
            signals.clear()
            raise KeyboardInterrupt
    code = 0
    interrupted = False
    extra: dict = {}

    def fmt(pose):
        return "[" + ",".join(repr(float(x)) for x in pose) + "]"
    t_start = time.monotonic()
    try:
        if args.record:
            topics = topics_for(False, args.stamped, args.world)
            # At the control loop's nice, not --nice's: its session's
            # group at nice +10 also yielded tenfold to every other session
            # on the machine, and beside two busy loops it recorded nothing
            # of a drive's first seconds.
            procs.append(NodeProcess(
                "recorder", "recorder",
                ["-p", f"output:={Path(args.record).resolve()}",
                 "-p", f"topics:=[{','.join(topics)}]",
                 "-p", f"types:=[{','.join(topics.values())}]"],
                env, log_dir))
        if args.world == "plant":
            procs.append(NodeProcess("leader_sim", "leader_sim",
                                     ros_args + sim_args + [
                "-p", f"initial_pose:={fmt(leader_start)}",
                "-p", f"stamped:={'true' if args.stamped else 'false'}"],
                env, log_dir))
        ctrl_remaps, plant_remaps = [], []
        if faults is not None:
            # The relay sits between the simulators and the controller and
            # between the controller and the plant (faults/... topics).
            from ..nodes.fault_relay import (CONTROLLER_INTENT,
                                             CONTROLLER_REMAPS, PLANT_REMAPS)
            spec_file = work / "faults.yaml"
            spec_file.write_text(yaml.safe_dump(faults.to_mapping()))
            procs.append(NodeProcess("fault_relay", "fault_relay", [
                "-p", f"faults_file:={spec_file}",
                "-p", f"stamped:={'true' if args.stamped else 'false'}",
                *rt_args], env, log_dir))
            ctrl_remaps = [a for r in CONTROLLER_REMAPS for a in ("-r", r)]
            # the leader's command through the relay too, stamped there
            ctrl_remaps += [a for k, v in CONTROLLER_INTENT.items()
                            for a in ("-p", f"{k}:={str(v).lower()}")]
            plant_remaps = [a for r in PLANT_REMAPS for a in ("-r", r)]
        elif args.stamped:
            ctrl_remaps = ["-p", "intent_stamped:=true"]
        if args.world == "plant":
            procs.append(NodeProcess("follower_sim", "follower_sim",
                                     ros_args + plant_args + plant_remaps
                                     + sim_args + [
                "-p", f"initial_pose:={fmt(follower_start)}"], env, log_dir))
        else:
            # both robots and the load, behind the simulators' topics
            procs.append(NodeProcess("carry_world", "carry_world",
                                     ros_args + plant_remaps + sim_args + [
                "-p", f"leader_initial_pose:={fmt(leader_start)}",
                "-p", f"follower_initial_pose:={fmt(follower_start)}",
                "-p", f"stamped:={'true' if args.stamped else 'false'}"],
                env, log_dir))
        # Managed: configured and activated below, over its services.
        ctrl_params = [a for kv in args.controller_param
                       for a in ("-p", kv)]
        procs.append(NodeProcess("follower_controller", "follower_controller",
                                 ros_args + ctrl_remaps + ctrl_params
                                 + ["-p", "autostart:=false"], env, log_dir))
        ctrl_proc = procs[-1]
        stamped = ["-p", f"stamped:={'true' if args.stamped else 'false'}"]
        source_remap = []
        if not args.no_guard:
            # Between the human's command (the Twist source, or teleop on
            # leader/cmd_vel_in) and the leader.
            procs.append(NodeProcess("carry_guard", "carry_guard",
                                     ros_args + stamped, env, log_dir))
            source_remap = ["-r", "leader/cmd_vel:=leader/cmd_vel_in"]
        if scenario is not None:
            # The Twist source starts now, paused, and is enabled once all
            # are connected: no process joins the graph during the drive
            # (a joining process was seen to stall the controller ~0.3 s).
            csv = work / "leader_twist.csv"
            scenario.profile.to_csv(csv)
            procs.append(NodeProcess("twist_player", "twist_player", [
                "-p", f"csv:={csv}", "-p", "enabled:=false", *stamped,
                *source_remap], env, log_dir, nice=args.nice))
        if args.nice:
            # This process only watches (progress, summary).
            watch_at_lower_priority(args.nice)
        print("realtime: waiting for the nodes to come up and connect",
              file=sys.stderr)

        lifecycle = LifecycleClient(node, "follower_controller", spin)

        def up():
            names = set(node.get_node_names())
            return {p.name for p in procs} <= names and lifecycle.ready()

        def connected():
            # The drive starts once the controller reports itself engaged
            # (fresh leader and follower states) and every node is up.
            return (up() and collector.last_readiness == ENGAGED
                    and (scenario is None or node.count_publishers(
                        "/leader/cmd_vel_in" if not args.no_guard
                        else "/leader/cmd_vel") > 0)
                    and (args.no_guard or node.count_publishers(
                        "/leader/cmd_vel") > 0))
        deadline = time.monotonic() + args.startup_timeout
        if wait_until(up, args.startup_timeout, spin=spin, procs=procs):
            for transition in ("configure", "activate"):
                if not lifecycle.change(transition):
                    raise NodeFailed(
                        f"follower_controller refused to {transition} "
                        f"(see {log_dir / 'follower_controller.log'})")
            print(f"realtime: controller configured and active "
                  f"{time.monotonic() - t_start:.2f} s after start",
                  file=sys.stderr)
        if not wait_until(connected, max(0.0, deadline - time.monotonic()),
                          spin=spin, procs=procs):
            seen = (READINESS[collector.last_readiness]
                    if collector.last_readiness in (0, 1, 2)
                    else "no status from the controller")
            raise NodeFailed("the nodes did not connect within "
                             f"{args.startup_timeout:g} s (controller: "
                             f"{seen}); logs in {log_dir}")
        print(f"realtime: controller engaged, all nodes up "
              f"{time.monotonic() - t_start:.2f} s after start",
              file=sys.stderr)
        # Each node applied its scheduling before it spun; a refusal is
        # in its log, and said here (the run goes on, time-shared).
        for what, names in scheduling_refusals(procs).items():
            print(f"realtime: {what} refused in {', '.join(names)} (needs "
                  f"CAP_SYS_NICE): they run time-shared at this process's "
                  f"nice", file=sys.stderr)
        # The nodes run on this machine: the controller's warning, once.
        if cpuidle_driver() == NO_CPUIDLE_DRIVER:
            print("realtime: "
                  + NO_CPUIDLE_NOTE.format(path=CPUIDLE_DRIVER_PATH),
                  file=sys.stderr)
        if scenario is not None:
            set_parameters_of(node, "twist_player", {"enabled": True}, spin)
            duration = args.duration or scenario.duration
            print(f"realtime: driving the leader ({scenario.name}, "
                  f"{duration:.1f} s)", file=sys.stderr)
        else:
            duration = args.duration
            print("realtime: teleop: the leader obeys "
                  + ("leader/cmd_vel" if args.no_guard else
                     "leader/cmd_vel_in, through the carry guard")
                  + (f" for {duration:.0f} s" if duration else
                     " until Ctrl-C"), file=sys.stderr)
        t_drive = time.monotonic()
        end = t_drive + duration if duration else None
        # (when [s into the drive], transition), in order
        plan = []
        if args.pause_at is not None:
            plan = [(args.pause_at, "deactivate"),
                    (args.resume_at, "activate")]
        cpu_at = (t_drive, process_cpu_s(ctrl_proc.proc.pid))
        try:
            while end is None or time.monotonic() < end:
                check_alive(procs)
                if plan and time.monotonic() - t_drive >= plan[0][0]:
                    _, transition = plan.pop(0)
                    ok = lifecycle.change(transition)
                    print(f"realtime: t={time.monotonic() - t_drive:.2f}s "
                          f"{transition} the controller: "
                          f"{'done' if ok else 'REFUSED'}", file=sys.stderr)
                    if not ok:
                        raise NodeFailed(f"follower_controller refused to "
                                         f"{transition}")
                spin()
        finally:
            cpu_now = process_cpu_s(ctrl_proc.proc.pid)
            if cpu_at[1] is not None and cpu_now is not None:
                share = 100.0 * (cpu_now - cpu_at[1]) / max(
                    1e-9, time.monotonic() - cpu_at[0])
                extra["controller_cpu_percent"] = share
                print(f"realtime: the controller used {share:.1f} % of a "
                      f"core during the drive", file=sys.stderr)
    except KeyboardInterrupt:
        interrupted = True
        print("interrupted: shutting down", file=sys.stderr)
    except (NodeFailed, LifecycleError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = 1
    finally:
        # Twist source and controller first (they publish their stops),
        # the recorder last so the bag holds them.
        rec = [p for p in procs if p.name == "recorder"]
        others = [p for p in procs if p.name != "recorder"]
        stop_all(others)
        # What they sent before they exited is in this process already:
        # take it until a spin finds nothing 0.1 s after the last message
        # (at most 0.5 s, what this wait always took before).
        spin_until_quiet(spin, lambda: tuple(collector.counts.values()),
                         0.1, 0.5)
        stop_all(rec)
        for p in procs:
            if p.returncode not in (0, None) and code == 0 \
                    and not interrupted:
                print(f"warning: {p.name} exited with {p.returncode}:\n"
                      f"{p.tail()}", file=sys.stderr)
        if live is not None:
            live.close()
        node.destroy_node()
        ex.shutdown()
        rclpy.try_shutdown(context=ctx)
        for sig, handler in old_handlers.items():
            signal.signal(sig, handler)
    if args.record:
        print(f"bag written to {args.record}")
    if code == 0 and not args.log_dir:
        shutil.rmtree(work, ignore_errors=True)
    elif code != 0:
        print(f"node logs kept in {log_dir}", file=sys.stderr)
    if collector.data.follower and collector.data.status_rows:
        _finish(collector.data, args,
                scenario.name if scenario else "teleop", "realtime", cfg,
                extra)
    return code


def _ros_param_arg(text: str) -> str:
    name, sep, value = text.partition(":=")
    if not sep or not name or not value:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected NAME:=VALUE (a ROS parameter assignment)")
    return text


def _state_rate_arg(text: str) -> float:
    try:
        rate = float(text)
    except ValueError:
        rate = math.nan
    if not (math.isfinite(rate) and rate >= 0.0):
        raise argparse.ArgumentTypeError(
            f"{text!r}: a state rate is a finite number of Hz >= 0")
    return rate


def build_parser():
    ap = build_arg_parser(
        "run_scenario", "Run the leader, follower plant and RHC controller "
        "nodes on a scenario, record and summarise.")
    ap.add_argument("--mode", choices=["lockstep", "realtime"],
                    default="lockstep")
    ap.add_argument("--record", metavar="PATH",
                    help="record every topic: a rosbag2 directory, or a "
                         "bare .mcap file")
    ap.add_argument("--leader-from-bag", metavar="BAG",
                    help="(lockstep) drive a fresh plant and controller from "
                         "the leader odometry recorded in BAG")
    ap.add_argument("--control-rate-states", action="store_true",
                    help="(lockstep) the simulators publish their states "
                         "at the control instants only, not at every "
                         "sub-step (faster; D is then sampled every T_s)")
    ap.add_argument("--stamped", action="store_true",
                    help="leader/cmd_vel carries TwistStamped")
    ap.add_argument("--progress-period", type=float, default=2.0,
                    help="progress line every this many seconds [s]")
    ap.add_argument("--log-dir", help="(realtime) node logs here")
    ap.add_argument("--dds-profile", metavar="FILE.xml",
                    help="(realtime) Fast DDS XML profile for every process "
                         "(default: the package's "
                         "share/carry_follower/dds/fastdds_loopback_udp.xml:"
                         " UDP on 127.0.0.1, no shared memory, fast "
                         "discovery)")
    ap.add_argument("--no-dds-profile", action="store_true",
                    help="(realtime) no profile: Fast DDS and rmw defaults "
                         "from the environment")
    ap.add_argument("--nice", type=int, default=10, metavar="N",
                    help="(realtime) run the Twist source and this process "
                         "N nice levels below this process's nice at start, "
                         "where the recorder, the simulators and the "
                         "controller run unless --loop-nice moves them (0: "
                         "all alike)")
    ap.add_argument("--realtime-priority", type=int, default=0,
                    metavar="P",
                    help="(realtime) run the simulators, the controller, the "
                         "carry guard and the fault relay on SCHED_FIFO at "
                         "priority P (1-99; their realtime_priority "
                         "parameter); needs CAP_SYS_NICE, else each warns, "
                         "this tool says so, and they run at normal priority "
                         "(default 0: normal scheduling)")
    ap.add_argument("--loop-nice", type=int, default=0, metavar="N",
                    help="(realtime) run the simulators, the controller, the "
                         "carry guard and the fault relay, and their "
                         "session's groups, at nice N, time-shared (-20..19; "
                         "their nice parameter); below 0 needs CAP_SYS_NICE, "
                         "else each warns, this tool says so, and they run "
                         "at this process's nice (default 0: left as it is)")
    ap.add_argument("--state-rate", type=_state_rate_arg, metavar="HZ",
                    help="(realtime) the simulators publish their states at "
                         "HZ (their state_rate parameter, default 200; 0: "
                         "every integration sub-step): the odometry rate "
                         "the controller gets, and D is sampled at it")
    ap.add_argument("--startup-timeout", type=float,
                    default=STARTUP_TIMEOUT_S, metavar="S",
                    help="(realtime) give up when the controller is not "
                         "engaged and every node up within S seconds")
    ap.add_argument("--controller-param", action="append", default=[],
                    metavar="NAME:=VALUE", type=_ros_param_arg,
                    help="(realtime) a ROS parameter of the controller node, "
                         "e.g. realtime_trigger:=timer; repeatable")
    ap.add_argument("--pause-at", type=float, metavar="T",
                    help="deactivate the controller T seconds into the "
                         "drive: it brakes the follower to rest, then "
                         "publishes zero torque (lockstep: not with "
                         "--faults)")
    ap.add_argument("--resume-at", type=float, metavar="T",
                    help="(with --pause-at) activate it again T seconds "
                         "into the drive (past the drive's end: never)")
    ap.add_argument("--foxglove", type=int, nargs="?", const=8765,
                    metavar="PORT",
                    help="serve the run's topics live on a Foxglove "
                         "WebSocket server (default port 8765; 0: any free "
                         "port, printed)")
    ap.add_argument("--foxglove-host", default="127.0.0.1", metavar="ADDR",
                    help="address the live view binds (default 127.0.0.1: "
                         "this machine only)")
    ap.add_argument("--foxglove-wait", type=float, default=0.0, metavar="S",
                    help="with --foxglove: wait up to S seconds for a "
                         "client to subscribe before the run starts")
    ap.add_argument("--compare-paper", action="store_true",
                    help="also run the paper's method on the same drive and "
                         "band (core simulator) and print both side by side")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    leader_records = None
    try:
        cfg = config_from_args(args)
        faults = faults_from_args(args)
        if faults is not None and (args.leader_from_bag
                                   or args.control_rate_states):
            raise ValueError("--faults needs the simulated leader and the "
                             "states of every sub-step (not "
                             "--leader-from-bag, --control-rate-states)")
        plant_from_args(args, cfg)  # a bad --plant-params fails here
        if args.state_rate is not None and args.mode != "realtime":
            raise ValueError("--state-rate is the free-running simulators' "
                             "rate (--mode realtime); lockstep publishes "
                             "every sub-step (or, with "
                             "--control-rate-states, every T_s)")
        if args.world == "mujoco":
            if args.plant_params:
                raise ValueError("--plant-params: the MuJoCo world builds "
                                 "its robots from robot.* of the run's "
                                 "parameters (--params-file)")
            if args.leader_from_bag:
                raise ValueError("--leader-from-bag needs the package's "
                                 "plant (--world plant): the MuJoCo world "
                                 "simulates its leader")
            import importlib.util
            if importlib.util.find_spec("mujoco") is None:
                raise ValueError("--world mujoco needs the mujoco package "
                                 "(make setup installs it)")
        if args.plots:
            from ..analysis.plotting import check_dpi_env
            check_dpi_env()
        _check_pause(args)
        from ..ros.realtime import NICE_MAX, NICE_MIN, PRIORITY_MAX
        if not 0 <= args.realtime_priority <= PRIORITY_MAX:
            raise ValueError(f"--realtime-priority {args.realtime_priority}"
                             f": must be in 0..{PRIORITY_MAX}")
        if args.realtime_priority and args.mode != "realtime":
            raise ValueError("--realtime-priority needs --mode realtime")
        if not NICE_MIN <= args.loop_nice <= NICE_MAX:
            raise ValueError(f"--loop-nice {args.loop_nice}: must be in "
                             f"{NICE_MIN}..{NICE_MAX}")
        if args.loop_nice and args.mode != "realtime":
            raise ValueError("--loop-nice needs --mode realtime")
        if args.scenario == "teleop":
            if args.mode != "realtime":
                raise ValueError("--scenario teleop needs --mode realtime")
            scenario = None
        elif args.leader_from_bag:
            if args.mode != "lockstep":
                raise ValueError("--leader-from-bag needs --mode lockstep")
            scenario, leader_records = _scenario_from_bag(
                args.leader_from_bag)
        else:
            scenario = scenario_from_args(args)
    except (ValueError, OSError, ParameterError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.record:
        Path(args.record).parent.mkdir(parents=True, exist_ok=True)
        if Path(args.record).exists():
            print(f"error: {args.record} exists; remove it or choose another "
                  f"--record path", file=sys.stderr)
            return 2
    # A polite SIGTERM is a Ctrl-C: finish the bag.
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if args.mode == "lockstep":
        return run_lockstep(args, cfg, scenario, leader_records, faults)
    return run_realtime(args, cfg, scenario, faults)


def _check_pause(args) -> None:
    if args.pause_at is None and args.resume_at is None:
        return
    if args.mode == "lockstep" and args.faults:
        raise ValueError("--pause-at/--resume-at in lockstep: not with "
                         "--faults")
    if args.pause_at is None or args.resume_at is None:
        raise ValueError("--pause-at and --resume-at go together")
    if not 0.0 <= args.pause_at < args.resume_at:
        raise ValueError(f"--pause-at {args.pause_at:g} --resume-at "
                         f"{args.resume_at:g}: need 0 <= pause < resume")


def _scenario_from_bag(bag) -> tuple[Scenario, list]:
    """The recorded leader of ``bag``, with the follower starting where it
    did; returns the scenario and the leader records to replay."""
    from ..io.bag import BagReader, deserialize
    from ..nodes.bag_leader import recorded_leader
    from ..ros.convert import odometry_to_state
    records = recorded_leader(bag)
    if not records:
        raise ValueError(f"{bag}: no leader odometry")
    first = next(iter(BagReader(bag).messages(["/follower/odom"])), None)
    lead0 = odometry_to_state(deserialize("nav_msgs/msg/Odometry",
                                          records[0][2]))
    follower_start = PAPER_FOLLOWER_START
    if first is not None:
        follower_start = tuple(odometry_to_state(
            deserialize(first[1], first[3]))[1])
    end_s = (records[-1][0] - records[0][0]) * 1e-9
    scenario = Scenario(name=Path(bag).stem,
                        profile=TwistProfile(t=[0.0], v=[0.0], omega=[0.0],
                                             end=end_s),
                        leader_start=tuple(lead0[1]),
                        follower_start=follower_start,
                        description=f"leader recorded in {bag}")
    return scenario, records


if __name__ == "__main__":
    sys.exit(main())
