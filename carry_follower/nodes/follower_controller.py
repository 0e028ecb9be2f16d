"""``follower_controller``: the RHC follower (paper section IV).

Subscribes to ``leader/odom`` and ``follower/odom``, runs the core's
:class:`~carry_follower.controller.FollowerController` every ``T_s`` and
publishes ``follower/wheel_torques`` (``std_msgs/Float64MultiArray`` in
``wheel_joints`` order), a per-step status record on ``~/status`` (see
:mod:`carry_follower.status`) and ``/diagnostics``.

Safety: messages with NaN/Inf, a bad quaternion, the wrong frame or
magnitudes no robot has are rejected (throttled warning, counted by
reason); so is a state stamped before (``out_of_order``) or at
(``duplicate``) the one held.  States older than ``stale_timeout``
make it brake (deadbeat brake on the follower's measured twist when only the
leader is stale; zero torque when the follower's own state is stale) and
report ERROR until fresh data returns; states stamped further than
``future_tolerance`` ahead of the clock are rejected on arrival, and a held
state that is that far ahead after the clock went back counts as stale.  A
band change that breaks a rule is refused with the rule.  On shutdown it
publishes zero torque.

Readiness (status field ``readiness``, key and message prefix in
``/diagnostics``): ``waiting for leader`` until a fresh leader state is in,
``waiting for follower`` until a fresh follower state is, then
``engaged``.  Missing data before the first engagement is a start-up
warning; losing it afterwards is an error.

Latency budget (status fields): ``state_age_leader_s`` and
``state_age_follower_s``, the age of the newest state of each robot the
step used at the instant its torque was published; ``cycle_latency_s``,
from the instant the timer was due to that publish; ``late_cycles`` and
``skipped_cycles``, a watchdog's running counts of timer firings more than
20 % of ``T_s`` late and of control instants passed without a firing
(:mod:`carry_follower.watchdog`).

Inputs go through the core's :class:`~carry_follower.inputs.InputConditioner`
(``inputs.*`` parameters): noisy states are filtered where a noise is
declared, both robots are predicted forward to the control instant, and the
band is tightened by the margin the declared noise and the leader state's
age call for (status ``band_margin``; ``discarded_states`` counts the
duplicate and out-of-order states).  A state aged 0 without declared noise
reaches the QP untouched.

``lockstep: true`` replaces the timer by a data trigger: a step runs when
the leader and follower states of the same sample instant ``k T_s`` are both
in (``lockstep_trigger: states``), or when ``lockstep/tick``
(``rosgraph_msgs/Clock``) announces the instant (``lockstep_trigger:
tick``: with faults between the simulators and the controller, the states
of ``k T_s`` may never come).  Either makes a simulation deterministic.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from .. import status as st
from ..controller import FollowerController
from ..inputs import InputConditioner
from ..params import (ControllerParams, InputParams, ParameterError,
                      RobotParams, SimParams, check_band)
from ..ros.cdr import odometry_state
from ..ros.convert import (Rejected, ns_to_stamp, stamp_to_ns,
                           torques_to_msg)
from ..ros.spin import run_node
from ..ros.params import declare_group, declare_plain
from ..watchdog import CycleWatchdog, PhaseLockedTrigger
from .follower_sim import declare_wheels

BAND_PARAMS = ("controller.d_min", "controller.d_des", "controller.d_max")
#: Phase-locked trigger: a state may trigger the next step this fraction of
#: T_s before a whole period has passed since the last (timer jitter), and
#: without new states the deadline timer steps every DEADLINE_PERIODS T_s.
PHASE_TOLERANCE = 0.2
DEADLINE_PERIODS = 1.5


class FollowerControllerNode(Node):

    def __init__(self, **kwargs):
        super().__init__("follower_controller", **kwargs)
        self._created_s = time.monotonic()
        robot = declare_group(self, RobotParams)
        ctrl = declare_group(self, ControllerParams)
        self.core = FollowerController(robot, ctrl)
        inputs = declare_group(self, InputParams)
        sim = declare_group(self, SimParams)
        self.inputs = InputConditioner(robot, inputs,
                                       ctrl.ts / sim.substeps)
        self.joints, self.order = declare_wheels(self)
        self.frame_id = declare_plain(
            self, "frame_id", "odom", "fixed frame both odometries must use")
        self.stale_timeout = declare_plain(
            self, "stale_timeout", 0.5,
            "brake when a state is older than this [s]", lo=0.0)
        self.future_tolerance = declare_plain(
            self, "future_tolerance", 0.1,
            "reject states stamped further ahead of the clock [s]", lo=0.0)
        self.lockstep = declare_plain(
            self, "lockstep", False,
            "step on synchronized inputs instead of a timer (simulation)")
        self.lockstep_trigger = declare_plain(
            self, "lockstep_trigger", "states",
            "with lockstep: 'states' (step when both states of k T_s are "
            "in) or 'tick' (step on lockstep/tick)")
        if self.lockstep_trigger not in ("states", "tick"):
            raise ParameterError(
                f"lockstep_trigger = {self.lockstep_trigger!r}: must be one "
                f"of ['states', 'tick']")
        self.realtime_trigger = declare_plain(
            self, "realtime_trigger", "states",
            "without lockstep: 'states' (phase-locked: step when both "
            "robots' new states are in and a period has passed since the "
            "last step, with a timer as the deadline when they do not come) "
            "or 'timer' (a timer every T_s, whatever the states' phase)")
        if self.realtime_trigger not in ("states", "timer"):
            raise ParameterError(
                f"realtime_trigger = {self.realtime_trigger!r}: must be one "
                f"of ['states', 'timer']")
        diag_period = declare_plain(
            self, "diagnostics_period", 0.5,
            "period of /diagnostics [s] (also sent on a level change)",
            lo=0.01)
        self.ts_ns = int(round(ctrl.ts * 1e9))
        self.diag_period_ns = int(diag_period * 1e9)
        self.states: dict[str, tuple | None] = {"leader": None,
                                                "follower": None}
        self.rejected: dict[str, int] = {}
        #: Odometry messages that reached the callback, per stream:
        #: every one is either held or counted in ``rejected``.
        self.received = {"leader": 0, "follower": 0}
        self.step_errors = 0
        self.steps = 0
        self.last_step_ns: int | None = None
        self.last_result = None
        self.level = st.OK
        self.level_msg = "waiting for leader"
        self.readiness = st.WAITING_FOR_LEADER
        self.engaged_once = False
        self._last_diag_ns: int | None = None
        self._last_level_sent = None
        self._last_readiness_sent = None
        self.torque_pub = self.create_publisher(
            Float64MultiArray, "follower/wheel_torques", 100)
        self.status_pub = self.create_publisher(Float64MultiArray,
                                                "~/status", 100)
        self.diag_pub = self.create_publisher(DiagnosticArray,
                                              "/diagnostics", 10)
        # Raw CDR bytes, decoded by carry_follower.ros.cdr.odometry_state:
        # a typed Odometry costs ~8x more to take than the bytes.
        self.create_subscription(Odometry, "leader/odom",
                                 lambda m: self._on_odom("leader", m), 100,
                                 raw=True)
        self.create_subscription(Odometry, "follower/odom",
                                 lambda m: self._on_odom("follower", m), 100,
                                 raw=True)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.watchdog = CycleWatchdog(self.ts_ns)
        self._due_ns: int | None = None  # instant the running cycle was due
        self._next_due_ns: int | None = None
        self._timer = None
        #: phase-locked trigger: the stamps of the states the last step
        #: used, and how early in its period a state may trigger a step
        self.phase_lock = PhaseLockedTrigger(self.ts_ns, PHASE_TOLERANCE)
        if not self.lockstep:
            # phase-locked, the timer is the deadline: it fires only when
            # no state has triggered a step for DEADLINE_PERIODS periods
            period = ctrl.ts * (DEADLINE_PERIODS
                                if self.realtime_trigger == "states" else 1)
            self._timer = self.create_timer(period, self._on_timer)
        elif self.lockstep_trigger == "tick":
            self.create_subscription(Clock, "lockstep/tick", self._on_tick,
                                     100)

    # -- inputs -------------------------------------------------------------
    def _reject(self, which: str, exc: Rejected) -> None:
        key = f"{which}_{exc.reason}"
        self.rejected[key] = self.rejected.get(key, 0) + 1
        self.get_logger().warn(f"{which}/odom rejected: {exc}",
                               throttle_duration_sec=1.0)

    def _on_odom(self, which: str, msg: Odometry | bytes) -> None:
        self.received[which] += 1
        try:
            stamp, pose, twist = odometry_state(msg, self.frame_id)
        except Rejected as exc:
            self._reject(which, exc)
            return
        now = self.get_clock().now().nanoseconds
        if not self.lockstep and stamp - now > self.future_tolerance * 1e9:
            self._reject(which, Rejected(
                "future_stamp", f"{(stamp - now) * 1e-9:.3f} s ahead"))
            return
        held = self.states[which]
        if held is not None and stamp <= held[0] and self._fresh(which, now):
            # A newer, still valid state is held: never step back to an
            # older one.  (Once the held one is stale, e.g. after the
            # source restarted its clock, the new stream takes over.)
            self._reject(which, Rejected(
                "duplicate" if stamp == held[0] else "out_of_order",
                f"stamp {(stamp - held[0]) * 1e-9:+.3f} s from the held "
                f"state"))
            return
        if held is not None and stamp <= held[0]:
            # The held state went stale and the stream restarted behind
            # it: the conditioner starts over with the new stream.
            self.inputs.reset(which)
        self.inputs.ingest(which, stamp, pose, twist)
        self.states[which] = (stamp, pose, twist)
        if self.lockstep and self.lockstep_trigger == "states":
            self._maybe_lockstep_step()
        elif not self.lockstep and self.realtime_trigger == "states":
            self._maybe_phase_locked_step(now)

    def _maybe_phase_locked_step(self, now_ns: int) -> None:
        """Step as soon as both robots' new states are in and a period has
        passed (:class:`~carry_follower.watchdog.PhaseLockedTrigger`)."""
        lead, foll = self.states["leader"], self.states["follower"]
        lock = self.phase_lock
        if not lock.ready(now_ns, lead and lead[0], foll and foll[0]):
            return
        due = lock.stepped(now_ns, lead[0], foll[0])
        self.watchdog.fire(now_ns, due, None)
        self._due_ns = now_ns       # the cycle's latency runs from here
        self.control_step(now_ns)
        self._timer.reset()

    def _maybe_lockstep_step(self) -> None:
        lead, foll = self.states["leader"], self.states["follower"]
        if lead is None or foll is None or lead[0] != foll[0]:
            return
        stamp = lead[0]
        if stamp % self.ts_ns != 0:
            return
        if self.last_step_ns is not None and stamp <= self.last_step_ns:
            return
        self.control_step(stamp)

    def _on_tick(self, msg: Clock) -> None:
        stamp = stamp_to_ns(msg.clock)
        if self.last_step_ns is None or stamp > self.last_step_ns:
            self.control_step(stamp)

    def _on_timer(self) -> None:
        now = self.get_clock().now().nanoseconds
        if self.realtime_trigger == "states":
            # the deadline: no new states for DEADLINE_PERIODS periods
            # (a late cycle once engaged; before, the states are awaited)
            due = self.phase_lock.stepped(now)
            if self.engaged_once:
                self.watchdog.fire(now, due, None)
            self._due_ns = now
            self.control_step(now)
            return
        until = self._timer.time_until_next_call()
        due, self._next_due_ns = self._next_due_ns, (
            None if until is None else now + until)
        self.watchdog.fire(now, due, self._next_due_ns)
        self._due_ns = due if due is not None else now
        self.control_step(now)

    def _cycle_timing(self, now_ns: int) -> dict:
        """The latency budget of the step at ``now_ns`` whose torque was
        just published: the age of each state it used at that moment, the
        time from the instant the timer was due to the publish, and the
        watchdog's counters."""
        pub_ns = self.get_clock().now().nanoseconds
        due = self._due_ns if self._due_ns is not None else now_ns
        self._due_ns = None
        out = {"cycle_latency_s": (pub_ns - due) * 1e-9,
               "late_cycles": self.watchdog.late_cycles,
               "skipped_cycles": self.watchdog.skipped_cycles}
        for which in ("leader", "follower"):
            s = self.states[which]
            out[f"state_age_{which}_s"] = (
                (pub_ns - s[0]) * 1e-9 if s is not None else 0.0)
        return out

    # -- the step -----------------------------------------------------------
    def _fresh(self, which: str, now_ns: int) -> bool:
        s = self.states[which]
        if s is None or now_ns - s[0] > self.stale_timeout * 1e9:
            return False
        # After the clock went back, a held state can lie in the future:
        # it says nothing about now.
        return self.lockstep or s[0] - now_ns <= self.future_tolerance * 1e9

    def control_step(self, now_ns: int) -> None:
        self.last_step_ns = now_ns
        self.steps += 1
        c = self.core.ctrl
        rec = {"stamp_s": now_ns * 1e-9, "d_min": c.d_min, "d_des": c.d_des,
               "d_max": c.d_max}
        foll_ok = self._fresh("follower", now_ns)
        lead_ok = self._fresh("leader", now_ns)
        readiness = st.readiness_of(lead_ok, foll_ok)
        self._set_readiness(readiness, now_ns)
        # Before the first engagement, missing data is start-up (WARN);
        # losing it afterwards is a fault (ERROR).
        lost = st.ERROR if self.engaged_once else st.WARN
        res = None
        try:
            # The conditioned states through the QP, or the defined brake
            # (the same code as the core simulator's).
            dec = self.inputs.decide(self.core, now_ns, self.stale_timeout,
                                     fresh=(lead_ok, foll_ok))
        except ValueError as exc:
            # Inputs passed the checks yet the core refused them (e.g.
            # QP data it cannot represent): brake, count, carry on.
            dec = None
            self.step_errors += 1
            self.get_logger().error(f"controller step failed: {exc}",
                                    throttle_duration_sec=1.0)
        rec.update(band_margin=dec.margin if dec is not None else 0.0,
                   discarded_states=self._discarded_total())
        if not foll_ok:
            torque = dec.torque
            source, level = "stale_zero", lost
            msg = (f"{st.READINESS[readiness]}: follower state stale or "
                   f"missing: zero torque")
        elif not lead_ok:
            ft = dec.follower[1]
            torque = dec.torque
            source, level = "stale_brake", lost
            msg = (f"{st.READINESS[readiness]}: leader state stale or "
                   f"missing: braking")
            rec.update(v=ft[0], omega=ft[1])
        else:
            if dec is not None:
                res = dec.result
                ft = dec.follower[1]
            else:
                _, _, ft = self.states["follower"]
        if foll_ok and lead_ok and res is None:
            torque = self.core.brake(ft)
            self.inputs.applied(now_ns, torque)
            source, level = "brake", st.ERROR
            msg = (f"{st.READINESS[readiness]}: controller step failed: "
                   f"braking")
            rec.update(v=ft[0], omega=ft[1])
        elif foll_ok and lead_ok:
            self.last_result = res
            torque, source = res.torque, res.source
            rec.update(
                distance=res.distance, v_ref=res.reference.v,
                omega_ref=res.reference.omega, v_min=res.bounds.v_min,
                v_max=res.bounds.v_max, omega_min=res.bounds.omega_min,
                omega_max=res.bounds.omega_max, v=ft[0], omega=ft[1],
                slack_max=res.slack_max if res.success else 0.0,
                qp_success=float(res.success), qp_status_val=res.status_val,
                iterations=res.iterations, solve_time_s=res.solve_time_s,
                step_time_s=res.step_time_s,
                dist_v=res.disturbance[0], dist_omega=res.disturbance[1])
            if res.success:
                d = res.d_pred
                rec.update(d_pred_min=float(np.min(d)),
                           d_pred_max=float(np.max(d)))
            level, msg = self._assess(res)
            msg = f"{st.READINESS[readiness]}: {msg}"
        rec.update(torque_right=torque[0], torque_left=torque[1],
                   source=st.SOURCE_CODE[source], level=level,
                   readiness=readiness)
        self.level, self.level_msg = level, msg
        self.torque_pub.publish(torques_to_msg(torque, self.order))
        rec.update(self._cycle_timing(now_ns))
        self.status_pub.publish(_status_msg(st.encode(rec)))
        self._maybe_diagnostics(now_ns)

    def _set_readiness(self, readiness: int, now_ns: int) -> None:
        if readiness == self.readiness:
            return
        self.readiness = readiness
        if readiness == st.ENGAGED and not self.engaged_once:
            self.engaged_once = True
            self.get_logger().info(
                "engaged: leader and follower states fresh, stepping the QP "
                f"({time.monotonic() - self._created_s:.2f} s after the "
                "node was created)")
        elif readiness != st.ENGAGED and self.engaged_once:
            self.get_logger().warn(f"disengaged: {st.READINESS[readiness]}",
                                   throttle_duration_sec=1.0)

    def _assess(self, res) -> tuple[int, str]:
        c = self.core.ctrl
        if res.source == "brake":
            return st.ERROR, f"QP failed ({res.status}): braking"
        if res.source == "previous_plan":
            return st.WARN, f"QP failed ({res.status}): previous plan"
        if not c.d_min <= res.distance <= c.d_max:
            return st.WARN, f"D = {res.distance:.3f} m outside band"
        if c.constraint_mode == "predictive":
            # Slack on the barrier rows is the follower being asked to
            # approach an edge more slowly than it can: not a fault.  The
            # band itself predicted to break is.
            d = res.d_pred
            if np.any(d < c.d_min) or np.any(d > c.d_max):
                return st.WARN, (f"D predicted to leave the band "
                                 f"([{np.min(d):.3f}, {np.max(d):.3f}] m)")
        elif res.slack_max > 1e-6:
            return st.WARN, f"bounds softened (slack {res.slack_max:.3g})"
        return st.OK, "following"

    def _discarded_total(self) -> int:
        """Duplicate and out-of-order states (counted in ``rejected``)."""
        return sum(v for k, v in self.rejected.items()
                   if k.endswith(("_duplicate", "_out_of_order")))

    def _maybe_diagnostics(self, now_ns: int) -> None:
        due = (self._last_diag_ns is None
               or now_ns - self._last_diag_ns >= self.diag_period_ns
               or self.level != self._last_level_sent
               or self.readiness != self._last_readiness_sent)
        if due:
            self.publish_diagnostics(now_ns)

    def publish_diagnostics(self, now_ns: int) -> None:
        self._last_diag_ns = now_ns
        self._last_level_sent = self.level
        self._last_readiness_sent = self.readiness
        s = DiagnosticStatus(level=bytes([self.level]),
                             name=f"{self.get_name()}: rhc follower",
                             message=self.level_msg,
                             hardware_id=self.get_fully_qualified_name())
        c = self.core.ctrl
        kv = {"readiness": st.READINESS[self.readiness],
              "late_cycles": str(self.watchdog.late_cycles),
              "skipped_cycles": str(self.watchdog.skipped_cycles),
              "band": f"[{c.d_min}, {c.d_max}]", "d_des": str(c.d_des),
              "steps": str(self.steps),
              "constraint_mode": c.constraint_mode}
        r = self.last_result
        if r is not None:
            kv.update(distance=f"{r.distance:.4f}", solver_status=r.status,
                      iterations=str(r.iterations),
                      slack_max=f"{r.slack_max:.3g}" if r.success else "-",
                      step_time_us=f"{r.step_time_s * 1e6:.0f}",
                      source=r.source)
        for k, v in sorted(self.rejected.items()):
            kv[f"rejected_{k}"] = str(v)
        kv["rejected_total"] = str(sum(self.rejected.values()))
        kv["discarded_states"] = str(self._discarded_total())
        kv["band_margin"] = f"{self.core.band_margin:.4f}"
        for k, v in self.received.items():
            kv[f"received_{k}"] = str(v)
        if self.step_errors:
            kv["step_errors"] = str(self.step_errors)
        s.values = [KeyValue(key=k, value=v) for k, v in kv.items()]
        arr = DiagnosticArray(status=[s])
        arr.header.stamp = ns_to_stamp(now_ns)
        self.diag_pub.publish(arr)

    # -- parameters -----------------------------------------------------------
    def _on_set_parameters(self, params) -> SetParametersResult:
        c = self.core.ctrl
        band = {"controller.d_min": c.d_min, "controller.d_des": c.d_des,
                "controller.d_max": c.d_max}
        try:
            for p in params:
                if p.name in band:
                    band[p.name] = float(p.value)
            check_band(band["controller.d_min"], band["controller.d_des"],
                       band["controller.d_max"])
            # Every field rule too (d_min > 0, finite, ...), as at start-up.
            c.replace(d_min=band["controller.d_min"],
                      d_des=band["controller.d_des"],
                      d_max=band["controller.d_max"])
        except (ParameterError, TypeError, ValueError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        if any(p.name in band for p in params):
            self.core.set_band(band["controller.d_min"],
                               band["controller.d_des"],
                               band["controller.d_max"])
        return SetParametersResult(successful=True)

    def publish_zero(self) -> None:
        self.torque_pub.publish(torques_to_msg(np.zeros(2), self.order))

    def destroy_node(self):
        try:
            if rclpy.ok(context=self.context):
                self.publish_zero()
        finally:
            return super().destroy_node()


def _status_msg(values) -> Float64MultiArray:
    m = Float64MultiArray(data=values)
    m.layout.dim = [MultiArrayDimension(label=st.STATUS_LABEL,
                                        size=len(values), stride=len(values))]
    return m


def main(args=None) -> int:
    return run_node(FollowerControllerNode, "follower_controller", args,
                    executor="events")


if __name__ == "__main__":
    sys.exit(main())
