"""The carry guard's core (no ROS): status records, the health decision
and its reasons, the stop profile, release, rejected inputs, slow-down."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carry_follower.control import status as st
from carry_follower.control.guard import (LIFECYCLE_ACTIVE, PASS, REASONS, SLOW,
                                  STOP, CarryGuard, GuardInputError,
                                  parse_status, removed_fraction)
from carry_follower.params import (Config, GuardParams, LeaderParams,
                                   ParameterError, load_config, overlay)

MS = 1_000_000


def record(t_ns, **kw):
    rec = {"stamp_s": t_ns * 1e-9, "d_min": 0.4, "d_max": 0.6,
           "readiness": st.ENGAGED, "source": st.SOURCE_CODE["qp"],
           "d_pred_min": 0.49, "d_pred_max": 0.51}
    rec.update(kw)
    return parse_status(st.STATUS_LABEL, st.encode(rec))


def with_lifecycle(t_ns, state, **kw):
    """A record of the lifecycle controller: one more field at the end."""
    label = st.STATUS_LABEL + ",lifecycle_state"
    rec = {"stamp_s": t_ns * 1e-9, "readiness": st.ENGAGED,
           "source": st.SOURCE_CODE["qp"], "d_min": 0.4, "d_max": 0.6}
    rec.update(kw)
    return parse_status(label, st.encode(rec) + [float(state)])


def make(accel=2.0, alpha=4.0, **kw):
    return CarryGuard(GuardParams(**kw),
                      LeaderParams(accel_max=accel, alpha_max=alpha),
                      0.4, 0.6)


def feed(g, t_ns, d=0.5, status=True, leader=True, follower=True,
         yaw=math.pi / 2, v_follower=0.0, y0=0.5, **rec):
    """Both robots on the y axis, the leader ``d`` ahead, heading +y."""
    if follower:
        g.on_state("follower", t_ns, t_ns, 1.0, y0, yaw, v_follower)
    if leader:
        g.on_state("leader", t_ns, t_ns, 1.0, y0 + d, yaw)
    if status:
        g.on_status(t_ns, record(t_ns, **rec))


# -- parameters -----------------------------------------------------------------

def test_defaults_are_the_config_file_and_in_seconds():
    cfg = load_config()
    assert cfg.guard == GuardParams() == Config().guard
    # in seconds: 3 periods of the 20 Hz follower, 15 of the default
    assert cfg.guard.status_timeout == pytest.approx(
        3 * cfg.with_overrides(overlay("20hz")).controller.ts)
    assert cfg.guard.status_timeout == pytest.approx(15 * cfg.controller.ts)


@pytest.mark.parametrize("name, value", [
    ("status_timeout", 0.0), ("state_timeout", -1.0),
    ("band_margin", math.nan), ("slowdown_zone", 0.0),
    ("slowdown_accel", 0.0), ("slowdown", 1), ("release_time", "x")])
def test_bad_parameters_name_the_parameter(name, value):
    with pytest.raises(ParameterError) as err:
        GuardParams(**{name: value})
    assert f"guard.{name}" in str(err.value)


def test_band_must_be_ordered():
    with pytest.raises(ValueError):
        CarryGuard(GuardParams(), LeaderParams(), 0.6, 0.4)


# -- status records -------------------------------------------------------------

def test_status_record_of_the_controller_is_read():
    r = record(1500 * MS, readiness=st.WAITING_FOR_FOLLOWER,
               source=st.SOURCE_CODE["brake"])
    assert r.stamp_ns == 1500 * MS
    assert (r.readiness, r.source) == (st.WAITING_FOR_FOLLOWER,
                                       st.SOURCE_CODE["brake"])
    assert (r.d_min, r.d_max) == (0.4, 0.6)
    assert r.lifecycle_state is None


@pytest.mark.parametrize("label, data, reason", [
    ("distance,readiness", [0.5, 2.0], "bad_label"),
    ("stamp_s,readiness,source", [1.0, 2.0], "wrong_length"),
    ("stamp_s,readiness,source", [math.nan, 2.0, 0.0], "non_finite"),
    ("stamp_s,readiness,source", [1.0, math.inf, 0.0], "non_finite"),
    ("stamp_s,readiness,source", [-1.0, 2.0, 0.0], "bad_stamp"),
    ("stamp_s,readiness,source", [1.0, 7.0, 0.0], "bad_value"),
    ("stamp_s,readiness,source", [1.0, 2.0, 99.0], "bad_value"),
    ("stamp_s,readiness,source,lifecycle_state", [1.0, 2.0, 0.0, 9.0],
     "bad_value"),
    ("", [], "bad_label"),
])
def test_bad_status_records_are_refused_with_a_reason(label, data, reason):
    with pytest.raises(GuardInputError) as err:
        parse_status(label, data)
    assert err.value.reason == reason


def test_lifecycle_state_field_decides_when_present():
    # Active (3): healthy; unconfigured, inactive, finalized: not active.
    for state, healthy in ((LIFECYCLE_ACTIVE, True), (1, False), (2, False),
                           (4, False)):
        g = make()
        feed(g, 0, status=False)
        g.on_status(0, with_lifecycle(0, state))
        assert g.status.lifecycle_state == state
        reasons = g.reasons(0)
        assert ("controller_inactive" in reasons) is (not healthy), state
        out = g.command(0, 0.5, 0.1)
        assert (out.mode == PASS) is healthy
    # Without the field: readiness alone judges.
    g = make()
    feed(g, 0)
    assert g.status.lifecycle_state is None and g.reasons(0) == ()
    feed(g, 50 * MS, readiness=st.WAITING_FOR_LEADER)
    assert g.reasons(50 * MS) == ("controller_not_engaged",)


# -- the decision ---------------------------------------------------------------

def test_healthy_pair_passes_the_command_bit_for_bit():
    g = make()
    for k in range(20):
        t = k * 50 * MS
        feed(g, t)
        v, w = 0.1 * math.sin(k) + 1e-17, -0.3 * k / 7
        out = g.command(t, v, w)
        assert (out.v, out.omega, out.mode) == (v, w, PASS)
    assert sum(g.counts.values()) == 0 and sum(g.trips.values()) == 0


def test_heartbeat_timeout_then_stop_at_the_leaders_limits():
    g = make(accel=2.0, alpha=4.0)
    feed(g, 0)
    assert g.command(0, 0.5, 1.0).mode == PASS
    # Odometry keeps coming, the status does not.
    seen = []
    for k in range(1, 10):
        t = k * 50 * MS
        feed(g, t, status=False)
        seen.append(g.command(t, 0.5, 1.0))
    # 150 ms of silence is allowed, 200 ms is not.
    assert [o.mode for o in seen[:3]] == [PASS] * 3
    assert seen[3].mode == STOP and seen[3].reasons == ("controller_silent",)
    # From the last command sent, toward zero at 2 m/s^2 and 4 rad/s^2.
    v = [o.v for o in seen[3:]]
    w = [o.omega for o in seen[3:]]
    np.testing.assert_allclose(v, [0.4, 0.3, 0.2, 0.1, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(w, [0.8, 0.6, 0.4, 0.2, 0.0, 0.0], atol=1e-12)
    assert g.trips["controller_silent"] == 1
    assert g.counts["controller_silent"] == 6


def test_a_human_command_nearer_rest_is_taken_during_the_stop():
    g = make(accel=1.0, match_follower=False)
    feed(g, 0)
    g.command(0, 0.5, 0.0)
    feed(g, 50 * MS, readiness=st.WAITING_FOR_FOLLOWER)
    assert g.command(50 * MS, 0.5, 0.0).v == pytest.approx(0.45)
    feed(g, 100 * MS, readiness=st.WAITING_FOR_FOLLOWER)
    assert g.command(100 * MS, 0.1, 0.0).v == 0.1
    # A reversal is not: the ramp goes on toward rest.
    feed(g, 150 * MS, readiness=st.WAITING_FOR_FOLLOWER)
    assert g.command(150 * MS, -0.5, 0.0).v == pytest.approx(0.05)


@pytest.mark.parametrize("kw, reason", [
    ({"readiness": st.WAITING_FOR_LEADER}, "controller_not_engaged"),
    ({"readiness": st.WAITING_FOR_FOLLOWER}, "controller_not_engaged"),
    ({"d": 0.6 + 0.021}, "band_exceeded"),
    ({"d": 0.4 - 0.021}, "band_exceeded"),
    ({"follower": False}, "follower_stale"),
    ({"leader": False}, "leader_stale"),
])
def test_each_reason_stops_the_leader(kw, reason):
    g = make()
    feed(g, 0)
    g.command(0, 0.5, 0.0)
    t = 200 * MS
    feed(g, t, **kw)
    out = g.command(t, 0.5, 0.0)
    assert out.mode == STOP and reason in out.reasons
    assert g.trips[reason] == 1 and g.counts[reason] == 1
    assert set(REASONS) >= set(out.reasons)


def test_inside_the_margin_is_not_a_stop():
    g = make()
    for d in (0.6 + 0.019, 0.4 - 0.019):
        feed(g, 0, d=d)
        assert "band_exceeded" not in g.reasons(0)


def test_fallback_is_tolerated_for_fallback_time():
    g = make(fallback_time=0.25)
    feed(g, 0)
    modes = []
    for k in range(1, 10):
        t = k * 50 * MS
        feed(g, t, source=st.SOURCE_CODE["previous_plan"])
        modes.append(g.command(t, 0.3, 0.0).mode)
    # Off the QP since 50 ms: 250 ms later (at 300 ms) that is too long.
    assert modes[:5] == [PASS] * 5 and modes[5:] == [STOP] * 4
    assert g.trips["controller_fallback"] == 1
    # One QP step ends the fallback clock.
    feed(g, 500 * MS)
    assert "controller_fallback" not in g.reasons(500 * MS)


def test_release_only_after_release_time_healthy():
    g = make(release_time=0.2)
    feed(g, 0, readiness=st.WAITING_FOR_FOLLOWER)
    assert g.command(0, 0.5, 0.0).mode == STOP
    modes = []
    for k in range(1, 8):
        t = k * 50 * MS
        feed(g, t)     # engaged again
        modes.append(g.command(t, 0.5, 0.0).mode)
    # Healthy from 50 ms: released at 250 ms.
    assert modes == [STOP] * 4 + [PASS] * 3
    # Reasons during the hold are counted only while they held.
    assert g.counts["controller_not_engaged"] == 1


def test_held_leader_moves_with_a_rolling_follower():
    """Controller dead, follower coasting at 0.4 m/s: the leader is not
    stopped dead in its way but kept at the follower's speed."""
    g = make(accel=10.0, status_timeout=0.15)
    feed(g, 0, v_follower=0.5)
    g.command(0, 0.5, 0.3)
    y = 0.5
    outs = []
    for k in range(1, 10):
        t = k * 50 * MS
        y += 0.02
        feed(g, t, status=False, v_follower=0.4, y0=y)
        outs.append(g.command(t, 0.5, 0.3))
    held = [o for o in outs if o.mode == STOP]
    assert held and all(o.v == pytest.approx(0.4) for o in held)
    assert held[-1].omega == 0.0      # turning stops at the leader's limit
    # D outside the inner half [0.45, 0.55] is brought back: at 0.58 the
    # leader goes 3 cm/s slower than the follower.
    feed(g, 500 * MS, status=False, v_follower=0.4, d=0.58, y0=y)
    assert g.command(500 * MS, 0.5, 0.0).v == pytest.approx(0.4 - 0.03)
    # A stale follower odometry gives nothing to match: a plain stop.
    g2 = make(accel=1.0)
    feed(g2, 0, v_follower=0.5)
    g2.command(0, 0.5, 0.0)
    g2.on_state("leader", 300 * MS, 300 * MS, 1.0, 1.0, math.pi / 2)
    g2.on_status(300 * MS, record(300 * MS))
    out = g2.command(300 * MS, 0.5, 0.0)
    assert "follower_stale" in out.reasons and out.v == pytest.approx(0.2)
    # Off by parameter: the plain stop.
    g3 = make(accel=10.0, match_follower=False)
    feed(g3, 0, v_follower=0.4)
    g3.command(0, 0.5, 0.0)
    feed(g3, 200 * MS, status=False, v_follower=0.4)
    assert g3.command(200 * MS, 0.5, 0.0).v == 0.0


def test_idle_sends_the_stop_profile_only_while_held():
    g = make(accel=1.0)
    feed(g, 0)
    g.command(0, 0.5, 0.0)
    assert g.idle(10 * MS) is None          # healthy: nothing to send
    out = g.idle(300 * MS)                  # status 300 ms old
    assert out.mode == STOP and out.v == pytest.approx(0.5 - 1.0 * 0.3)
    assert g.idle(400 * MS).v == pytest.approx(0.1)
    assert g.idle(600 * MS).v == 0.0


def test_stale_and_future_inputs_are_rejected_and_counted():
    g = make()
    feed(g, 100 * MS)
    assert not g.on_status(100 * MS, record(50 * MS))        # older
    assert not g.on_status(100 * MS, record(300 * MS))       # 200 ms ahead
    assert not g.on_state("leader", 100 * MS, 50 * MS, 1.0, 1.0, 0.0)
    assert not g.on_state("follower", 100 * MS, 400 * MS, 1.0, 1.0, 0.0)
    assert not g.on_state("leader", 100 * MS, 100 * MS, math.nan, 1.0, 0.0)
    assert g.rejected == {"status_out_of_order": 1, "status_future_stamp": 1,
                          "leader_out_of_order": 1,
                          "follower_future_stamp": 1, "leader_non_finite": 1}
    # Refused inputs change nothing.
    assert g.status.stamp_ns == 100 * MS
    assert g.states["leader"][0] == 100 * MS
    # Once the held state is stale, a stream that restarted behind it is
    # taken again.
    assert g.on_state("leader", 2000 * MS, 60 * MS, 1.0, 1.0, 0.0)


def test_band_follows_the_controllers_record():
    g = make()
    feed(g, 0, d=0.53, d_min=0.45, d_max=0.55)
    assert (g.d_min, g.d_max) == (0.45, 0.55)
    feed(g, 50 * MS, d=0.58, d_min=0.45, d_max=0.55)
    assert "band_exceeded" in g.reasons(50 * MS)


# -- slow-down --------------------------------------------------------------------

def test_slowdown_scales_only_the_speed_toward_the_near_edge():
    g = make(slowdown=True, slowdown_zone=0.02, slowdown_accel=100.0)
    # D 10 mm from D_max (predicted D extremes inside): moving away from
    # the follower is halved, moving toward it passes.
    feed(g, 0, d=0.59, d_pred_min=0.585, d_pred_max=0.59)
    out = g.command(0, 0.4, 0.2)
    assert out.mode == SLOW and out.v == pytest.approx(0.2)
    assert out.omega == 0.2 and out.scale == pytest.approx(0.5)
    feed(g, 50 * MS, d=0.59, d_pred_min=0.585, d_pred_max=0.59)
    out = g.command(50 * MS, -0.4, 0.0)
    assert (out.mode, out.v) == (PASS, -0.4)
    # The leader heading away from the follower's side: sign flips.
    g2 = make(slowdown=True, slowdown_zone=0.02, slowdown_accel=100.0)
    feed(g2, 0, d=0.59, yaw=-math.pi / 2, d_pred_min=0.585, d_pred_max=0.59)
    assert g2.command(0, 0.4, 0.0).mode == PASS
    assert g2.command(50 * MS, -0.4, 0.0).v == pytest.approx(-0.2)


def test_slowdown_uses_the_predicted_extremes_and_limits_acceleration():
    g = make(slowdown=True, slowdown_zone=0.02, slowdown_accel=2.0)
    # Measured D mid-band and predicted to stay inside: untouched.
    feed(g, 0, d=0.5, d_pred_min=0.5, d_pred_max=0.595)
    assert g.command(0, 0.4, 0.0).mode == PASS
    # D predicted to leave the band by 15 mm in one record (the one before
    # stayed inside): untouched; in two in a row: a quarter of the zone
    # left, reached at 2 m/s^2 at most.
    feed(g, 50 * MS, d=0.5, d_pred_min=0.5, d_pred_max=0.615)
    assert g.command(50 * MS, 0.4, 0.0).mode == PASS
    feed(g, 100 * MS, d=0.5, d_pred_min=0.5, d_pred_max=0.615)
    out = g.command(100 * MS, 0.4, 0.0)
    assert out.mode == SLOW and out.scale == pytest.approx(0.25)
    assert out.v == pytest.approx(0.4 - 0.1)
    feed(g, 150 * MS, d=0.5, d_pred_min=0.5, d_pred_max=0.615)
    assert g.command(150 * MS, 0.4, 0.0).v == pytest.approx(0.2)
    feed(g, 200 * MS, d=0.5, d_pred_min=0.5, d_pred_max=0.615)
    assert g.command(200 * MS, 0.4, 0.0).v == pytest.approx(0.1)
    # Predicted 10 mm beyond: half the zone; the speed rises at 2 m/s^2.
    feed(g, 250 * MS, d=0.5, d_pred_min=0.5, d_pred_max=0.61)
    assert g.command(250 * MS, 0.4, 0.0).v == pytest.approx(0.2)
    # Off by parameter: the prediction is not used.
    g2 = make(slowdown=True, slowdown_predicted=False)
    for k in range(3):
        feed(g2, k * 50 * MS, d=0.5, d_pred_min=0.5, d_pred_max=0.615)
        assert g2.command(k * 50 * MS, 0.4, 0.0).mode == PASS


def test_removed_fraction():
    assert removed_fraction([0.5, 0.5], [0.5, 0.5], 0.05) == 0.0
    assert removed_fraction([0.5, 0.5], [0.25, 0.5], 0.05) == 0.25
    assert removed_fraction([0.0, 0.0], [0.0, 0.0], 0.05) == 0.0
