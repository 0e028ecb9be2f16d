"""The ``main()`` every node executable shares.

SIGINT and SIGTERM stop the spin (rclpy's own signal handler is not
installed, because it shuts the context down at once and a node could
then no longer publish its stop command).
The node's ``destroy_node`` runs with the context still valid: the
controller publishes zero torque, the Twist source a zero Twist.  A bad
parameter exits with code 2 and a message naming it.

The control-loop nodes (simulators, controller, Twist source, carry
guard, fault relay) and ``run_scenario``'s watching process spin on
rclpy's ``EventsExecutor``: its ready queue lives in C++, and per message
it costs about half the CPU of the ``SingleThreadedExecutor``'s wait set
(measured with ``benchmarks/bench_dds.py``), which matters at 200 Hz
odometry on a loaded machine.  The recorder keeps the
``SingleThreadedExecutor`` (raw subscriptions with their message info
fail in the ``EventsExecutor`` of this rclpy).
``CARRY_FOLLOWER_EXECUTOR=single`` or ``events`` overrides the choice for
every node (:func:`make_executor`).
From start-up on, SIGINT/SIGTERM set a flag checked between events (an
exception raised inside an ``EventsExecutor`` callback would leave it
mid-event); one that comes while the node is built stops it once built.
A node that declared ``realtime_priority`` gets its process's threads on
SCHED_FIFO once built (:mod:`carry_follower.ros.realtime`).
SIGUSR1 writes every thread's Python stack to stderr and changes nothing
else (``faulthandler``, in C: it answers even while the main thread is
held in a C call, where a Python signal handler never runs):
``stop_all`` asks a node for it before the SIGTERM it sends to one still
running after its SIGINT, so the node's log says where it hung.
"""

from __future__ import annotations

import faulthandler
import inspect
import os
import signal
import sys
import threading
import time

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.signals import SignalHandlerOptions

from ..params import ParameterError
from .realtime import apply_realtime_priority


#: Environment variable choosing the node processes' executor.
EXECUTOR_ENV = "CARRY_FOLLOWER_EXECUTOR"


def make_executor(context, default: str = "events"):
    """The executor the ``CARRY_FOLLOWER_EXECUTOR`` environment variable
    names, else ``default`` ('events' or 'single'), on ``context``."""
    kind = os.environ.get(EXECUTOR_ENV) or default
    if kind == "single":
        from rclpy.executors import SingleThreadedExecutor
        return SingleThreadedExecutor(context=context)
    if kind == "events":
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    raise ParameterError(f"{EXECUTOR_ENV} = {kind!r}: must be 'events' "
                         f"or 'single'")


#: The signal that makes a node built by :func:`run_node` write its
#: threads' stacks to stderr.
DUMP_SIGNAL = signal.SIGUSR1


def stop_on_signals(escalate=lambda: False) -> tuple[list[int], dict]:
    """SIGINT and SIGTERM from now on append their number to the returned
    list instead of raising where they land (raised inside an executor's
    callback, a ``KeyboardInterrupt`` leaves an ``EventsExecutor``
    mid-event or is lost); the spinning loop checks the list between
    spins.  A second signal raises ``KeyboardInterrupt`` where it lands
    while ``escalate()`` is true.  Also returns the handlers replaced, by
    signal, for a caller that puts them back."""
    got: list[int] = []

    def on_signal(signum, _frame):
        got.append(signum)
        if len(got) > 1 and escalate():
            raise KeyboardInterrupt
    old = {sig: signal.signal(sig, on_signal)
           for sig in (signal.SIGINT, signal.SIGTERM)}
    return got, old


def spin_until_quiet(spin_once, counts, quiet_s: float, timeout_s: float,
                     cut=lambda: False) -> bool:
    """Call ``spin_once()`` until ``counts()`` has not changed for
    ``quiet_s``: True; False once ``timeout_s`` has passed or ``cut()``
    is true (checked before each spin)."""
    deadline = time.monotonic() + timeout_s
    last, since = counts(), time.monotonic()
    while time.monotonic() < deadline and not cut():
        spin_once()
        now = counts()
        if now != last:
            last, since = now, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            return True
    return False


def _spin(node, default: str, stop: list[int] | None = None) -> None:
    ex = make_executor(node.context, default)
    if stop is None:
        stop, _ = stop_on_signals()
    ex.add_node(node)
    try:
        while not stop and rclpy.ok(context=node.context):
            ex.spin_once(timeout_sec=0.1)
        drain = getattr(node, "drain", None)
        if stop and drain is not None and rclpy.ok(context=node.context):
            # A node that takes what its readers still hold before it goes
            # (the recorder) does so; a second signal cuts that short.
            drain(lambda: ex.spin_once(timeout_sec=0.05),
                  cut=lambda: len(stop) > 1)
    finally:
        ex.remove_node(node)
        ex.shutdown()


def _warm_logging() -> None:
    """Pay the first log call's cost before spinning.  rclpy finds each
    log call's caller with ``inspect.getframeinfo``, whose first call
    maps every loaded module to its file: about 30 ms here, which was the
    controller's first engaged step (its "engaged" line) and three skipped
    cycles at 100 Hz.  Later calls cost about 0.2 ms."""
    inspect.getframeinfo(inspect.currentframe())


def run_node(factory, name: str, args=None,
             startup_errors=(ParameterError,), executor: str = "single") -> int:
    """Build the node with ``factory`` and spin it; ``startup_errors``
    raised while building it exit with code 2 and their message.

    A signal that comes while the node is being built stops it once it is
    built, as one that comes while it spins (its drain, then
    ``destroy_node``): raised inside the constructor, it had left the node
    unbuilt and never destroyed (the recorder's bag closed at exit without
    the messages its readers had acknowledged).  A second signal during
    the build interrupts it."""
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    building = [True]
    stop, _ = stop_on_signals(escalate=lambda: building[0])
    faulthandler.register(DUMP_SIGNAL, file=sys.stderr, all_threads=True,
                          chain=False)
    node = None
    code = 0
    try:
        node = factory()
        building[0] = False
        apply_realtime_priority(node)
        _warm_logging()
        _spin(node, executor, stop)
    except startup_errors as exc:
        what = "bad parameter: " if isinstance(exc, ParameterError) else ""
        print(f"{name}: {what}{exc}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        _teardown(name, node, code)
    return code


#: How long each step of a stopped node's teardown (``destroy_node``, the
#: context's shutdown) may take before the process exits without the rest
#: [s]; a node whose ``destroy_node`` is work that must finish (the
#: recorder closes its bag) sets ``teardown_timeout_s = None``.  Below
#: ``stop_all``'s 5 s, the backstop below included, with 1.5 s to spare for
#: a loaded machine (at 3.5 + 1 s, a held interpreter's exit came 5.3 s
#: after the SIGINT on one), with the controller's wait for its zero torque
#: to be acknowledged (at most 2 s) inside it.
TEARDOWN_TIMEOUT_S = 3.0
#: ``faulthandler``'s exit after a bound passed with the interpreter held [s]
TEARDOWN_BACKSTOP_S = 0.5


def _bounded(call, timeout_s: float) -> bool:
    """Run ``call()`` in a daemon thread for at most ``timeout_s``; True
    when it returned in time (what it raised is raised here)."""
    done = threading.Event()
    raised: list[BaseException] = []

    def run():
        try:
            call()
        except BaseException as exc:   # handed to the caller below
            raised.append(exc)
        finally:
            done.set()
    threading.Thread(target=run, name="teardown", daemon=True).start()
    if not done.wait(timeout_s):
        return False
    if raised:
        raise raised[0]
    return True


def _teardown(name: str, node, code: int) -> None:
    """``node.destroy_node()`` (its own stop messages first: the
    controller's zero torque, the Twist source's zero Twist), then the
    context's shutdown, each bounded by :data:`TEARDOWN_TIMEOUT_S`.  In
    about one of a few dozen runs of the lifecycle test, ``follower_sim``'s
    ``destroy_node`` never returned: the rcl node's finalization waited
    inside rclpy, rmw or Fast DDS, and the process outlived its SIGINT and
    SIGTERM (docs/testing.md).  Past the bound the node says so and
    the process exits with ``code`` without the rest of the teardown (its
    peers drop it at the end of its discovery lease).  Should the waiting
    call hold the interpreter, ``faulthandler`` exits the process with its
    threads' stacks :data:`TEARDOWN_BACKSTOP_S` later (code 1)."""
    steps = [(rclpy.try_shutdown, TEARDOWN_TIMEOUT_S)]
    if node is not None:
        steps.insert(0, (node.destroy_node,
                         getattr(node, "teardown_timeout_s",
                                 TEARDOWN_TIMEOUT_S)))
    for step, bound in steps:
        if bound is None:
            step()
            continue
        faulthandler.dump_traceback_later(bound + TEARDOWN_BACKSTOP_S,
                                          exit=True)
        try:
            done = _bounded(step, bound)
        finally:
            faulthandler.cancel_dump_traceback_later()
        if not done:
            print(f"{name}: {step.__name__}() still running {bound:g} s "
                  f"after the node stopped: exiting without the rest of the "
                  f"teardown", file=sys.stderr, flush=True)
            sys.stdout.flush()
            os._exit(code)
