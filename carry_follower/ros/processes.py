"""Nodes as processes: resolved through the ament index as ``ros2 run`` and
launch_ros resolve them, started with their own ``--ros-args``, stopped
cleanly, their output kept for error reports."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections import deque
from contextlib import contextmanager
from pathlib import Path

from .realtime import write_autogroup_nice

PACKAGE = "carry_follower"
SOURCE_ROOT = Path(__file__).resolve().parents[2]


class NodeFailed(RuntimeError):
    pass


@contextmanager
def _env_as(env: dict):
    saved = os.environ.copy()
    os.environ.clear()
    os.environ.update(env)
    try:
        yield
    finally:
        os.environ.clear()
        os.environ.update(saved)


def _prepend(env: dict, var: str, value: str) -> None:
    parts = [p for p in env.get(var, "").split(os.pathsep) if p]
    if value not in parts:
        parts.insert(0, value)
    env[var] = os.pathsep.join(parts)


def workspace_env(prefix: str | Path, base: dict | None = None) -> dict:
    """The environment ``source <prefix>/../setup.sh`` gives for this
    package: ``AMENT_PREFIX_PATH`` and ``PYTHONPATH`` from colcon's
    ``package.dsv`` hooks."""
    prefix = Path(prefix).resolve()
    env = dict(os.environ if base is None else base)
    _prepend(env, "AMENT_PREFIX_PATH", str(prefix))
    share = prefix / "share" / PACKAGE
    dsv = share / "package.dsv"
    if dsv.is_file():
        for line in dsv.read_text().splitlines():
            kind, _, rest = line.partition(";")
            if kind != "source" or not rest.endswith(".dsv"):
                continue
            hook = (prefix / rest).resolve() if not os.path.isabs(rest) \
                else Path(rest)
            if not hook.is_file():
                continue
            for h in hook.read_text().splitlines():
                fields = h.split(";")
                if len(fields) == 3 and fields[0].startswith("prepend"):
                    path = fields[2]
                    full = path if os.path.isabs(path) else str(prefix / path)
                    _prepend(env, fields[1], full)
    return env


def node_env(prefix: str | Path, domain: int | None = None,
             dds_profile: bool = True, base: dict | None = None) -> dict:
    """The environment node processes of this package run in: the
    workspace's (:func:`workspace_env`), the package's Fast DDS profile
    unless ``dds_profile`` is false, and ``ROS_DOMAIN_ID`` when given."""
    env = workspace_env(prefix, base)
    if dds_profile:
        env = with_dds_profile(env, dds_profile_path(prefix))
    if domain is not None:
        env["ROS_DOMAIN_ID"] = str(domain)
    return env


def default_prefix() -> Path | None:
    """An ament prefix holding this package: from ``AMENT_PREFIX_PATH``, or
    the ``install/`` that ``make setup`` builds."""
    for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if p and (Path(p) / "share/ament_index/resource_index/packages"
                  / PACKAGE).is_file():
            return Path(p)
    local = SOURCE_ROOT / "install" / PACKAGE
    if (local / "lib" / PACKAGE).is_dir():
        return local
    return None


#: The package's Fast DDS profile, relative to its share directory
#: (``dds/fastdds_loopback_udp.xml`` in the source tree explains it).
DDS_PROFILE = "dds/fastdds_loopback_udp.xml"


def dds_profile_path(prefix: str | Path | None = None) -> Path:
    """The installed Fast DDS profile of the package under ``prefix``
    (default: :func:`default_prefix`), or the source tree's."""
    prefix = default_prefix() if prefix is None else Path(prefix)
    if prefix is not None:
        installed = Path(prefix) / "share" / PACKAGE / DDS_PROFILE
        if installed.is_file():
            return installed.resolve()
    return SOURCE_ROOT / DDS_PROFILE


def with_dds_profile(env: dict, profile: str | Path) -> dict:
    """``env`` set up to use the Fast DDS XML ``profile``: Fast DDS 2.14
    reads ``FASTRTPS_DEFAULT_PROFILES_FILE``, and rmw_fastrtps keeps the
    profile's transports and peers only with
    ``ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT``.  ``ROS_DOMAIN_ID`` is
    left as it is."""
    env = dict(env)
    env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(profile)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT"
    for var in ("ROS_STATIC_PEERS", "ROS_LOCALHOST_ONLY",
                "FASTDDS_BUILTIN_TRANSPORTS"):
        env.pop(var, None)
    return env


def resolve_executable(executable: str, env: dict,
                       package: str = PACKAGE) -> Path:
    """``<prefix>/lib/<package>/<executable>``, the way ros2run finds it."""
    from ament_index_python.packages import (PackageNotFoundError,
                                             get_package_prefix)
    with _env_as(env):
        try:
            prefix = get_package_prefix(package)
        except (PackageNotFoundError, OSError) as exc:
            raise NodeFailed(f"package '{package}' not found in the ament "
                             f"index ({exc}); run 'make setup' or "
                             f"'colcon build'") from None
    path = Path(prefix) / "lib" / package / executable
    if not os.access(path, os.X_OK):
        raise NodeFailed(f"executable '{executable}' not found at {path}")
    return path


def lower_priority(pid: int, nice: int) -> None:
    """Run the process ``pid`` (just started, in a session of its own) at
    ``nice``: lower priority for what the control loop does not wait on
    (raising it needs privileges; lowering never does).

    Where Linux schedules by autogroup (``/proc/sys/kernel/
    sched_autogroup_enabled``: on in Ubuntu's kernels and on the machines
    this package was measured on), a session's processes share the CPU as
    one group, and
    the groups share it by the group's nice, not by their processes' own:
    a node in a session of its own at nice +10 weighed as much against the
    controller as at 0.  So the session's group gets the same nice
    (:func:`~carry_follower.ros.realtime.write_autogroup_nice`, which tries
    again while the kernel's rate limit answers EAGAIN)."""
    nice = min(19, int(nice))
    try:
        os.setpriority(os.PRIO_PROCESS, pid, nice)
    except OSError:
        pass
    try:
        write_autogroup_nice(f"/proc/{pid}/autogroup", nice)
    except PermissionError:
        pass                # not ours to change


class NodeProcess:
    """One node in its own process, output to a log file."""

    #: the package's node executables write their threads' stacks to their
    #: log on ``spin.DUMP_SIGNAL`` (:func:`stop_all` asks before SIGTERM)
    dumps_stacks = True

    def __init__(self, name: str, executable: str, ros_args: list[str],
                 env: dict, log_dir: Path, wrapper: tuple[str, ...] = (),
                 nice: int = 0):
        """``wrapper``: a command that execs the node (e.g. ``nsenter -t
        PID -n`` to run it in another network namespace); ``nice``: this
        many nice levels below this process."""
        self.name = name
        self.path = resolve_executable(executable, env)
        log_dir.mkdir(parents=True, exist_ok=True)
        self.log_path = log_dir / f"{name}.log"
        self._log = open(self.log_path, "wb")
        self.cmd = [*wrapper, str(self.path), "--ros-args", "-r",
                    f"__node:={name}", *ros_args]
        self.proc = subprocess.Popen(
            self.cmd, env=env, stdin=subprocess.DEVNULL, stdout=self._log,
            stderr=subprocess.STDOUT, start_new_session=True)
        target = os.getpriority(os.PRIO_PROCESS, 0) + nice
        if target > 0:
            # (this process's own nice too: a session of its own would
            # otherwise shed it, :func:`lower_priority`)
            lower_priority(self.proc.pid, target)

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    @property
    def returncode(self):
        return self.proc.poll()

    def tail(self, lines: int = 60) -> str:
        if not self._log.closed:
            self._log.flush()
        try:
            with open(self.log_path, "rb") as fh:
                text = fh.read().decode(errors="replace")
        except OSError:
            return ""
        return "\n".join(deque(text.splitlines(), maxlen=lines))

    def stop(self, timeout: float = 5.0) -> int | None:
        """SIGINT (the node's own clean shutdown), then SIGTERM, SIGKILL
        (:func:`stop_all` of this one)."""
        stop_all([self], timeout)
        return self.proc.poll()


#: How long a node is given to write its stacks before the SIGTERM [s].
DUMP_WAIT_S = 0.3


def stop_all(procs, timeout: float = 5.0) -> None:
    """Stop them together: SIGINT to each (in reverse start order), then
    wait for all; SIGTERM, then SIGKILL, to those still running after
    ``timeout``.  (One after the other, each node's clean shutdown, some
    0.3 s, added up: 1.8 s for a realtime run's five nodes.)  Before the
    SIGTERM, a node still running is asked for its threads' stacks
    (``dumps_stacks``: ``spin.DUMP_SIGNAL``), which go to its log."""
    from .spin import DUMP_SIGNAL
    procs = list(reversed(list(procs)))
    previous = None
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        running = [p for p in procs if p.alive]
        if not running:
            break
        if previous is not None:
            # A node that outlives its clean shutdown is a fault to see,
            # not to hide behind the harder signal.
            dumped = []
            if sig == signal.SIGTERM:
                for p in running:
                    if getattr(p, "dumps_stacks", False):
                        try:
                            p.proc.send_signal(DUMP_SIGNAL)
                            dumped.append(p.name)
                        except ProcessLookupError:
                            pass
                if dumped:
                    time.sleep(DUMP_WAIT_S)
            print(f"warning: {', '.join(p.name for p in running)} still "
                  f"running {timeout:g} s after {previous.name}: sending "
                  f"{sig.name}"
                  + (f" (threads' stacks written to the log of "
                     f"{', '.join(dumped)})" if dumped else ""),
                  file=sys.stderr)
        previous = sig
        for p in running:
            try:
                p.proc.send_signal(sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + timeout
        for p in running:
            try:
                p.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
    for p in procs:
        p._log.close()


def check_alive(procs) -> None:
    for p in procs:
        if not p.alive:
            raise NodeFailed(
                f"node '{p.name}' exited with code {p.returncode}; last "
                f"output:\n{p.tail()}")


def wait_until(cond, timeout_s: float, spin=None, procs=()) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond():
        check_alive(procs)
        if time.monotonic() > deadline:
            return False
        if spin is not None:
            spin()
        else:
            time.sleep(0.02)
    return True


def set_parameters_of(node, target: str, params: dict, spin,
                      timeout_s: float = 10.0) -> None:
    """Set parameters of the node ``target`` through its parameter
    services (as ``ros2 param set`` does), spinning ``node`` meanwhile."""
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    client = AsyncParameterClient(node, target)
    deadline = time.monotonic() + timeout_s
    while not client.services_are_ready():
        if time.monotonic() > deadline:
            raise NodeFailed(f"parameter services of '{target}' not ready "
                             f"within {timeout_s:.0f} s")
        spin()
    future = client.set_parameters(
        [Parameter(k, value=v) for k, v in params.items()])
    while not future.done():
        if time.monotonic() > deadline:
            raise NodeFailed(f"setting {sorted(params)} on '{target}' "
                             f"timed out")
        spin()
    results = future.result().results
    bad = [r.reason for r in results if not r.successful]
    if bad:
        raise NodeFailed(f"'{target}' refused {sorted(params)}: {bad}")


_ENGAGED_LINE = re.compile(
    rb"^\[INFO\] \[(\d+)\.(\d+)\] \[[^\]]*\]: engaged:")


def engaged_log_ns(log_path: str | Path) -> int | None:
    """The wall time [ns] at which a controller's log says it engaged
    (rcutils' default console format, ``[INFO] [SEC.FRAC] [name]: ...``),
    or None (no such line, or no log)."""
    try:
        data = Path(log_path).read_bytes()
    except OSError:
        return None
    for line in data.splitlines():
        m = _ENGAGED_LINE.match(line)
        if m:
            frac = m.group(2).decode()
            return int(m.group(1)) * 10**9 + int(frac.ljust(9, "0")[:9])
    return None


#: A node's refusal of its scheduling (``ros/realtime.py``'s warnings).
_REFUSED_LINE = re.compile(
    rb"^\[WARN\] \[[\d.]+\] \[[^\]]*\]: "
    rb"((?:realtime_priority|nice) -?\d+): (?:SCHED_FIFO )?refused")


def scheduling_refusals(procs) -> dict[str, list[str]]:
    """``{what was refused ("nice -10", "realtime_priority 50"): [node
    names]}`` from the logs of ``procs`` (:class:`NodeProcess`), each
    node's first refusal of each; empty when none was."""
    out: dict[str, list[str]] = {}
    for proc in procs:
        try:
            data = Path(proc.log_path).read_bytes()
        except OSError:
            continue
        for line in data.splitlines():
            m = _REFUSED_LINE.match(line)
            if m:
                names = out.setdefault(m.group(1).decode(), [])
                if proc.name not in names:
                    names.append(proc.name)
    return out
