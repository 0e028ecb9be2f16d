"""Real-time scheduling of a node process (``realtime_priority``).

A control-loop node (the simulators, the controller, the carry guard, the
fault relay) declares ``realtime_priority``: 0 keeps the normal
time-sharing scheduler, 1-99 puts every thread of its process (the
executor's and the middleware's receive threads) on ``SCHED_FIFO`` at that
priority once the node is built, so a state that arrives wakes the loop at
once, whatever else the machine runs.  It takes ``CAP_SYS_NICE`` (root, or
an ``rtprio`` limit in ``/etc/security/limits.conf``, as for ros2_control's
controller manager); refused, the node says so and runs on at normal
priority.  Linux keeps 5 % of every second for other tasks
(``/proc/sys/kernel/sched_rt_runtime_us``), so a looping node cannot lock
the machine up.

:func:`set_fifo_priority` is ROS-free.
"""

from __future__ import annotations

import os
import threading

#: ``realtime_priority``'s range (SCHED_FIFO priorities; 0: off).
PRIORITY_MAX = 99
DESCRIPTION = ("SCHED_FIFO priority of every thread of this node's process, "
               "set once it is built (0: normal scheduling); needs "
               "CAP_SYS_NICE, else a warning and normal scheduling")


def set_fifo_priority(priority: int, tasks: str = "/proc/self/task") -> int:
    """Put every thread of this process on ``SCHED_FIFO`` at ``priority``
    (threads started later inherit it from the thread that starts them);
    returns the number of threads set.  Raises ``PermissionError`` when
    the scheduler refuses, ``ValueError`` for a priority out of 1-99."""
    if not 1 <= int(priority) <= PRIORITY_MAX:
        raise ValueError(f"SCHED_FIFO priority {priority}: must be in "
                         f"1..{PRIORITY_MAX}")
    param = os.sched_param(int(priority))
    # This thread first: a thread started meanwhile inherits the policy.
    os.sched_setscheduler(0, os.SCHED_FIFO, param)
    done = 1
    try:
        tids = os.listdir(tasks)
    except FileNotFoundError:
        return done
    own = str(threading.get_native_id())
    for tid in tids:
        if tid == own:
            continue
        try:
            os.sched_setscheduler(int(tid), os.SCHED_FIFO, param)
        except ProcessLookupError:
            continue        # the thread ended meanwhile
        done += 1
    return done


def declare_realtime_priority(node) -> int:
    """Declare ``realtime_priority`` on ``node`` and keep it as
    ``node.realtime_priority`` (applied by :func:`apply_realtime_priority`
    when the node's process spins it)."""
    from .params import declare_plain
    node.realtime_priority = int(declare_plain(
        node, "realtime_priority", 0, DESCRIPTION, lo=0, hi=PRIORITY_MAX))
    return node.realtime_priority


def apply_realtime_priority(node) -> bool:
    """Apply ``node.realtime_priority`` (if the node declared it) to this
    process; logs the outcome.  Returns True when SCHED_FIFO was set."""
    priority = getattr(node, "realtime_priority", 0)
    if not priority:
        return False
    log = node.get_logger()
    try:
        n = set_fifo_priority(priority)
    except PermissionError as exc:
        log.warning(f"realtime_priority {priority}: SCHED_FIFO refused "
                    f"({exc.strerror}); running at normal priority (needs "
                    f"CAP_SYS_NICE or an rtprio limit)")
        return False
    log.info(f"SCHED_FIFO priority {priority} on {n} thread(s)")
    return True
