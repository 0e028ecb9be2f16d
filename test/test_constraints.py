"""The distance band turned into (v, omega) bounds (paper eqs. 14-21)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from carry_follower.control.constraints import (
    compute_bounds,
    motor_bounds,
    paper_geometry,
    predict_leader,
)
from carry_follower.control.geometry import tangent_points, wrap_angle

PI = math.pi
TS = 0.05


def _cross(a, b):
    return a[0] * b[1] - a[1] * b[0]


def _ang_close(a, b, tol=1e-9):
    return abs(wrap_angle(a - b)) < tol


# ------------------------------------------------------------ strategies

@st.composite
def situations(draw, d_lo=None, d_hi=None):
    """Leader pose+twist, a band, and a follower placed at a drawn distance
    and bearing from the *predicted* leader (eq. 14), any heading."""
    xl = draw(st.floats(-5, 5))
    yl = draw(st.floats(-5, 5))
    thl = draw(st.floats(-PI, PI))
    vl = draw(st.floats(-1.5, 1.5))
    wl = draw(st.floats(-3, 3))
    ts = draw(st.sampled_from([0.01, 0.05, 0.1]))
    d_min = draw(st.floats(0.1, 1.0))
    d_max = d_min + draw(st.floats(0.01, 1.0))
    lo = d_min * 1.001 if d_lo is None else d_lo(d_min, d_max)
    hi = 3.0 * d_max if d_hi is None else d_hi(d_min, d_max)
    d = draw(st.floats(lo, hi))
    bearing = draw(st.floats(-PI, PI))
    thf = draw(st.floats(-PI, PI))
    cx = xl + vl * math.cos(thl) * ts
    cy = yl + vl * math.sin(thl) * ts
    follower = np.array([cx + d * math.cos(bearing),
                         cy + d * math.sin(bearing), thf])
    return dict(leader=np.array([xl, yl, thl]), twist=np.array([vl, wl]),
                follower=follower, d_min=d_min, d_max=d_max, ts=ts,
                c=np.array([cx, cy]))


def _geom(s):
    return paper_geometry(s["leader"], s["twist"], s["follower"], s["d_min"],
                          s["d_max"], s["ts"])


# ------------------------------------------------------------------ eq. 14

def test_predict_leader_is_euler_step():
    lp = predict_leader([1.0, 2.0, 0.3], [0.8, -0.5], 0.1)
    assert_allclose(lp, [1.0 + 0.08 * math.cos(0.3),
                         2.0 + 0.08 * math.sin(0.3), 0.3 - 0.05],
                    rtol=1e-15)


# ----------------------------------------------------- hand-worked points

def test_hand_case_points():
    # Leader at rest at the origin; follower 0.5 behind facing it; band
    # [0.4, 0.6].  A 3-4-5 triangle: tangent length L = 0.3, cone half-angle
    # gamma = asin(0.8), tangent direction (0.6, +-0.8).
    g = paper_geometry([0.0, 0.0, 0.0], [0.0, 0.0], [-0.5, 0.0, 0.0],
                       0.4, 0.6, TS)
    assert g.case == "band"
    assert_allclose(g.d_pred, 0.5, rtol=1e-15)
    assert_allclose(g.p1, [-0.4, 0.0], atol=1e-15)
    assert_allclose(g.p_left, [-0.5 + 0.18, 0.24], atol=1e-14)
    assert_allclose(g.p_right, [-0.5 + 0.18, -0.24], atol=1e-14)
    s_near = 0.3 - math.sqrt(0.2)
    assert_allclose(g.p2, [-0.5 + 0.6 * s_near, 0.8 * s_near], atol=1e-14)
    assert_allclose(g.p3, [-0.5 + 0.6 * s_near, -0.8 * s_near], atol=1e-14)
    assert_allclose(g.gamma, math.asin(0.8), rtol=1e-14)
    assert g.delta == 0.0
    assert_allclose(g.v_fmax, 0.1 / TS, rtol=1e-12)
    assert_allclose(g.v_fmin, s_near / TS, rtol=1e-12)
    assert_allclose(g.omega_fmax, math.asin(0.8) / TS, rtol=1e-12)
    assert_allclose(g.omega_fmin, -math.asin(0.8) / TS, rtol=1e-12)


def test_tangent_points_hand_case_and_order():
    # p = origin, circle centre (1, 0), r = 0.5: tangents at +-30 deg,
    # tangent length sqrt(0.75); the left one (CCW) has y > 0.
    left, right = tangent_points(np.array([0.0, 0.0]), np.array([1.0, 0.0]),
                                 0.5)
    assert_allclose(left, [0.75, math.sqrt(0.75) * 0.5], atol=1e-15)
    assert_allclose(right, [0.75, -math.sqrt(0.75) * 0.5], atol=1e-15)
    assert tangent_points(np.array([0.0, 0.0]), np.array([0.5, 0.0]),
                          0.5) is None


# ---------------------------------------------------- geometric properties

@settings(max_examples=300, deadline=None)
@given(s=situations())
def test_p1_on_c1_and_on_segment(s):
    g = _geom(s)
    c, pf = s["c"], s["follower"][:2]
    d = np.linalg.norm(c - pf)
    p1 = np.array(g.p1)
    assert_allclose(g.d_pred, d, rtol=1e-12)
    assert_allclose(np.linalg.norm(p1 - c), s["d_min"], rtol=1e-9, atol=1e-9)
    assert_allclose(np.linalg.norm(p1 - pf), d - s["d_min"], rtol=1e-9,
                    atol=1e-9)
    # Between the follower and the predicted leader (smaller root).
    assert abs(_cross(c - pf, p1 - pf)) < 1e-9
    assert np.dot(c - pf, p1 - pf) >= 0.0
    assert_allclose(g.v_fmax, (d - s["d_min"]) / s["ts"], rtol=1e-9)


@settings(max_examples=300, deadline=None)
@given(s=situations())
def test_tangent_points_and_p2_p3(s):
    g = _geom(s)
    c, pf = s["c"], s["follower"][:2]
    d_min, d_max = s["d_min"], s["d_max"]
    d = np.linalg.norm(c - pf)
    if abs(d - d_max) > 1e-9:  # on the circle itself rounding decides
        assert g.case == ("band" if d <= d_max else "outside_c2")
    for p in (np.array(g.p_left), np.array(g.p_right)):
        assert_allclose(np.linalg.norm(p - c), d_min, rtol=1e-9)
        # Tangency: radius perpendicular to the line from the follower.
        assert abs(np.dot(p - c, p - pf)) < 1e-9 * max(1.0, d * d)
    # Left is counter-clockwise of the direction to the leader.
    assert _cross(c - pf, np.array(g.p_left) - pf) > 0.0
    assert _cross(c - pf, np.array(g.p_right) - pf) < 0.0
    # P2 / P3 lie on C2 and on the lines follower -> P' / P''.
    for p_t, p_c in ((g.p_left, g.p2), (g.p_right, g.p3)):
        p_t, p_c = np.array(p_t), np.array(p_c)
        assert_allclose(np.linalg.norm(p_c - c), d_max, rtol=1e-9)
        t_hat = (p_t - pf) / np.linalg.norm(p_t - pf)
        assert abs(_cross(t_hat, p_c - pf)) < 1e-9
    # eq. 19, read as a signed length along the tangent line.
    expect = (math.sqrt(d * d - d_min ** 2)
              - math.sqrt(d_max ** 2 - d_min ** 2)) / s["ts"]
    assert_allclose(g.v_fmin, expect, rtol=1e-9, atol=1e-9)
    t_left = (np.array(g.p_left) - pf)
    assert_allclose(np.dot(np.array(g.p2) - pf, t_left)
                    / np.linalg.norm(t_left), g.v_fmin * s["ts"], rtol=1e-9,
                    atol=1e-9)
    # v_fmin < 0 inside C2 (may reverse), > 0 outside (must advance).
    if d < d_max - 1e-9:
        assert g.v_fmin < 0.0
    elif d > d_max + 1e-9:
        assert g.v_fmin > 0.0
    # eq. 21: the omega bounds point along the tangent lines.
    thf = s["follower"][2]
    ang_l = math.atan2(*(np.array(g.p_left) - pf)[::-1])
    ang_r = math.atan2(*(np.array(g.p_right) - pf)[::-1])
    assert _ang_close(g.omega_fmax * s["ts"], ang_l - thf, 1e-9)
    assert _ang_close(g.omega_fmin * s["ts"], ang_r - thf, 1e-9)
    assert_allclose(g.gamma, math.asin(d_min / d), rtol=1e-12)


pose = st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-PI, PI))


@settings(max_examples=500, deadline=None)
@given(leader=pose, follower=pose, vl=st.floats(-1.5, 1.5),
       wl=st.floats(-3, 3), d_min=st.floats(0.05, 1.0),
       width=st.floats(0.001, 1.0))
def test_omega_bounds_always_ordered(leader, follower, vl, wl, d_min, width):
    g = paper_geometry(np.array(leader), np.array([vl, wl]),
                       np.array(follower), d_min, d_min + width, TS)
    assert math.isfinite(g.omega_fmin) and math.isfinite(g.omega_fmax)
    assert g.omega_fmin <= g.omega_fmax
    assert 0.0 < g.gamma <= PI / 2
    assert math.isfinite(g.v_fmin) and math.isfinite(g.v_fmax)


@settings(max_examples=300, deadline=None)
@given(s=situations(d_hi=lambda lo, hi: hi))
def test_v_bounds_ordered_in_band(s):
    g = _geom(s)
    assert g.v_fmin <= g.v_fmax


# ---------------------------------------------------------- the promises

@settings(max_examples=500, deadline=None)
@given(s=situations(), heading=st.floats(-PI, PI), frac=st.floats(0.0, 1.0))
def test_v_fmax_promise(s, heading, frac):
    """Any straight move no longer than v_fmax*Ts, in any direction, keeps
    the follower at least D_min from the predicted leader."""
    g = _geom(s)
    assume(g.v_fmax >= 0.0)
    step = frac * g.v_fmax * s["ts"]
    end = s["follower"][:2] + step * np.array([math.cos(heading),
                                               math.sin(heading)])
    assert np.linalg.norm(end - s["c"]) >= s["d_min"] - 1e-12


@settings(max_examples=300, deadline=None)
@given(s=situations(d_hi=lambda lo, hi: hi), frac=st.floats(0.0, 1.0),
       left=st.booleans())
def test_v_fmin_holds_along_the_tangent_lines_only(s, frac, left):
    """What the construction does promise: reversing up to |v_fmin|*Ts along
    a tangent line (where the follower faces P' or P'') stays within C2."""
    g = _geom(s)
    pf = s["follower"][:2]
    p_t = np.array(g.p_left if left else g.p_right)
    t_hat = (p_t - pf) / np.linalg.norm(p_t - pf)
    end = pf + frac * g.v_fmin * s["ts"] * t_hat
    assert np.linalg.norm(end - s["c"]) <= s["d_max"] + 1e-9


def test_paper_vmin_breaks_its_promise():
    """The paper: "if v_f is not smaller than v_fmin, the follower does not
    part from D_max at next step".  Counter-example:

    leader at rest at the origin, follower at D = 0.5 directly behind and
    facing it, band [0.4, 0.6], Ts = 0.05.  Tangent length
    sqrt(0.5^2 - 0.4^2) = 0.3, sqrt(0.6^2 - 0.4^2) = 0.4472, so
    v_fmin = (0.3 - 0.4472)/0.05 = -2.944 m/s.  Reversing at v_fmin for one
    Ts moves 0.1472 m straight back, ending at D = 0.5 + 0.1472 = 0.6472 >
    D_max = 0.6: the bound lets the follower leave the band.  (Along the
    tangent direction it would end exactly on C2; straight back, only
    0.1 m of reversing is allowed.)
    """
    leader, twist = np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0])
    follower = np.array([-0.5, 0.0, 0.0])
    g = paper_geometry(leader, twist, follower, 0.4, 0.6, 0.05)
    assert g.case == "band"
    v_fmin_hand = (0.3 - math.sqrt(0.2)) / 0.05
    assert_allclose(g.v_fmin, v_fmin_hand, rtol=1e-12)
    assert_allclose(g.v_fmin, -2.944272, atol=1e-6)
    # Drive straight (omega = 0) at v = v_fmin for one Ts.
    end_x = follower[0] + g.v_fmin * 0.05 * math.cos(follower[2])
    d_end = math.hypot(end_x, 0.0)
    assert_allclose(d_end, 0.5 + 0.1472136, atol=1e-6)
    assert d_end > 0.6 + 0.04          # leaves the band by 4.7 cm
    # The largest straight reverse that would keep the promise: D_max - D.
    assert -g.v_fmin * 0.05 > (0.6 - 0.5) + 0.04
    # With motor limits loose enough not to mask it, the controller's
    # lower bound is exactly this v_fmin.
    b = compute_bounds("paper", leader, twist, follower, 0.4, 0.6, 0.05, 3,
                       v_max=5.0, omega_max=100.0)
    assert_allclose(b.lower[:, 0], v_fmin_hand, rtol=1e-12)


# -------------------------------------------------------------- degenerate

def test_inside_c1():
    leader, twist = np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0])
    follower = np.array([-0.3, 0.0, 0.5])
    g = paper_geometry(leader, twist, follower, 0.4, 0.6, TS)
    assert g.case == "inside_c1"
    assert_allclose(g.v_fmax, (0.3 - 0.4) / TS, rtol=1e-12)
    assert g.v_fmax < 0.0                         # must back away
    assert_allclose(g.v_fmin, (0.3 - 0.6) / TS, rtol=1e-12)
    assert g.gamma == PI / 2
    for p in (g.p_left, g.p_right, g.p2, g.p3):
        assert all(math.isnan(x) for x in p)
    assert_allclose(g.delta, -0.5, atol=1e-15)
    assert_allclose([g.omega_fmin, g.omega_fmax],
                    [(-0.5 - PI / 2) / TS, (-0.5 + PI / 2) / TS], rtol=1e-12)
    assert g.v_fmin < g.v_fmax and g.omega_fmin < g.omega_fmax


def test_on_c1_is_inside_case():
    g = paper_geometry([0.0, 0.0, 0.0], [0.0, 0.0], [-0.4, 0.0, 0.0], 0.4,
                       0.6, TS)
    assert g.case == "inside_c1"
    assert g.v_fmax == 0.0


def test_at_the_predicted_leader():
    # Leader at (0,0) moving at 1 m/s along +x: predicted at (0.05, 0).
    leader, twist = np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.0])
    follower = np.array([0.05, 0.0, 1.2])
    g = paper_geometry(leader, twist, follower, 0.4, 0.6, TS)
    assert g.d_pred == 0.0
    assert g.case == "inside_c1"
    vals = [g.v_fmin, g.v_fmax, g.omega_fmin, g.omega_fmax, g.gamma, g.delta]
    assert all(math.isfinite(x) for x in vals)
    assert_allclose([g.v_fmin, g.v_fmax], [-0.6 / TS, -0.4 / TS], rtol=1e-12)
    assert g.delta == 0.0   # heading used as the bearing
    assert_allclose([g.omega_fmin, g.omega_fmax], [-PI / 2 / TS, PI / 2 / TS],
                    rtol=1e-12)
    # P1 is D_min back along the heading.
    assert_allclose(g.p1, [0.05 - 0.4 * math.cos(1.2), -0.4 * math.sin(1.2)],
                    atol=1e-15)
    b = compute_bounds("paper", leader, twist, follower, 0.4, 0.6, TS, 4,
                       1.0, 3.0)
    assert np.all(np.isfinite(b.lower)) and np.all(np.isfinite(b.upper))


def test_outside_c2():
    g = paper_geometry([0.0, 0.0, 0.0], [0.0, 0.0], [-0.7, 0.0, 0.0], 0.4,
                       0.6, TS)
    assert g.case == "outside_c2"
    assert_allclose(g.v_fmin, (math.sqrt(0.49 - 0.16) - math.sqrt(0.2)) / TS,
                    rtol=1e-12)
    assert g.v_fmin > 0.0                      # must advance
    assert g.v_fmin < g.v_fmax


@pytest.mark.parametrize("thf", [PI - 1e-9, -PI, PI / 2 + 0.3, -2.0])
def test_facing_away_from_leader(thf):
    # Leader ahead (+x); follower at (-0.5, tiny y) facing roughly -x.
    for y in (1e-7, -1e-7, 0.0):
        g = paper_geometry([0.0, 0.0, 0.0], [0.0, 0.0], [-0.5, y, thf], 0.4,
                           0.6, TS)
        assert g.v_fmin <= g.v_fmax
        assert g.omega_fmin <= g.omega_fmax
        # The bounds are (delta -+ gamma)/Ts, delta the wrapped bearing.
        assert _ang_close(g.delta, math.atan2(-y, 0.5) - thf, 1e-12)
        assert -PI <= g.delta < PI


# ------------------------------------------------------------ compute_bounds

def test_compute_bounds_intersects_motor_limits():
    leader, twist = np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0])
    follower = np.array([-0.5, 0.0, 0.0])
    g = paper_geometry(leader, twist, follower, 0.4, 0.6, TS)
    # Defaults: |v| <= 1, |omega| <= 3 bind (v_fmax = 2, v_fmin = -2.94,
    # omega = +-18.5).
    b = compute_bounds("paper", leader, twist, follower, 0.4, 0.6, TS, 7,
                       1.0, 3.0)
    assert b.lower.shape == (7, 2) and b.upper.shape == (7, 2)
    assert_allclose(b.lower, np.tile([-1.0, -3.0], (7, 1)), rtol=0)
    assert_allclose(b.upper, np.tile([1.0, 3.0], (7, 1)), rtol=0)
    assert b.geometry == g
    # Tight band and loose motor limits: the geometry binds.
    b = compute_bounds("paper", leader, twist, [-0.5, 0.0, 0.3], 0.49, 0.51,
                       TS, 7, 10.0, 100.0)
    g = b.geometry
    assert_allclose(b.upper[:, 0], g.v_fmax, rtol=0)
    assert_allclose(b.lower[:, 0], g.v_fmin, rtol=0)
    assert_allclose(b.upper[:, 1], g.omega_fmax, rtol=0)
    assert_allclose(b.lower[:, 1], g.omega_fmin, rtol=0)
    assert g.v_fmax < 10.0 and g.v_fmin > -10.0
    assert (b.v_min, b.v_max, b.omega_min, b.omega_max) == (
        g.v_fmin, g.v_fmax, g.omega_fmin, g.omega_fmax)
    assert not b.contradictory


@settings(max_examples=200, deadline=None)
@given(s=situations(d_lo=lambda lo, hi: 0.0, d_hi=lambda lo, hi: 4 * hi),
       h=st.integers(1, 20), vmax=st.floats(0.1, 3.0),
       wmax=st.floats(0.1, 6.0))
def test_compute_bounds_shape_and_intersection(s, h, vmax, wmax):
    b = compute_bounds("paper", s["leader"], s["twist"], s["follower"],
                       s["d_min"], s["d_max"], s["ts"], h, vmax, wmax)
    g = b.geometry
    assert b.lower.shape == (h, 2) and b.upper.shape == (h, 2)
    assert np.all(np.isfinite(b.lower)) and np.all(np.isfinite(b.upper))
    assert_allclose(b.lower, np.tile([max(g.v_fmin, -vmax),
                                      max(g.omega_fmin, -wmax)], (h, 1)))
    assert_allclose(b.upper, np.tile([min(g.v_fmax, vmax),
                                      min(g.omega_fmax, wmax)], (h, 1)))
    assert b.contradictory == bool(np.any(b.lower > b.upper))


def test_mode_none_is_motor_limits_only():
    b = compute_bounds("none", [0.0, 0.0, 0.0], [0.0, 0.0],
                       [-0.3, 0.0, 0.0], 0.4, 0.6, TS, 5, 1.2, 2.5)
    assert b.geometry is None
    assert_allclose(b.lower, np.tile([-1.2, -2.5], (5, 1)), rtol=0)
    assert_allclose(b.upper, np.tile([1.2, 2.5], (5, 1)), rtol=0)
    mb = motor_bounds(1.2, 2.5, 5)
    assert_allclose(mb.lower, b.lower, rtol=0)
    assert_allclose(mb.upper, b.upper, rtol=0)


def test_unknown_mode_raises():
    with pytest.raises(ValueError, match="improved"):
        compute_bounds("improved", [0.0, 0.0, 0.0], [0.0, 0.0],
                       [-0.5, 0.0, 0.0], 0.4, 0.6, TS, 5, 1.0, 3.0)
