"""The modified Astolfi reference law (paper eqs. 11-13)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from carry_follower.control.geometry import wrap_angle
from carry_follower.control.reference import (
    RHO_EPS,
    leader_frame,
    paper_reference,
    polar,
)

PI = math.pi


def _behind(leader, dist):
    xl, yl, th = leader
    return np.array([xl - dist * math.cos(th), yl - dist * math.sin(th), th])


def _ang_close(a, b, tol=1e-12):
    return abs(wrap_angle(a - b)) < tol


# ---------------------------------------------------------- hand cases

@pytest.mark.parametrize("th", [PI / 2, 0.0, -2.3, 3.0])
def test_follower_directly_behind(th):
    leader = np.array([1.0, -2.0, th])
    follower = _behind(leader, 0.5)
    xp, yp, thp = leader_frame(leader, follower)
    # The leader moves to the origin facing +y: the follower is at (0, -D).
    assert_allclose([xp, yp], [0.0, -0.5], atol=1e-12)
    assert _ang_close(thp, PI / 2)
    rho, alpha, phi = polar(leader, follower)
    assert_allclose(rho, 0.5, rtol=1e-12)
    assert abs(alpha) < 1e-12
    assert abs(phi) < 1e-12


def test_paper_initial_poses():
    # Section V: leader (1, 1, pi/2), follower (1, 0.5, pi/2): D = D^d.
    rho, alpha, phi = polar([1.0, 1.0, PI / 2], [1.0, 0.5, PI / 2])
    assert_allclose([rho, alpha, phi], [0.5, 0.0, 0.0], atol=1e-15)
    ref = paper_reference([1.0, 1.0, PI / 2], [0.5, 0.0],
                          [1.0, 0.5, PI / 2], 0.5, 1.5, 1.5, -0.3)
    assert_allclose([ref.v, ref.omega], [0.5, 0.0], atol=1e-14)


def test_follower_to_the_right_side():
    # Leader at origin facing +y; follower 0.5 to its right (+x), heading
    # also +y.  Frame is unchanged (theta_l = pi/2).
    leader = np.array([0.0, 0.0, PI / 2])
    follower = np.array([0.5, 0.0, PI / 2])
    xp, yp, thp = leader_frame(leader, follower)
    assert_allclose([xp, yp], [0.5, 0.0], atol=1e-15)
    rho, alpha, phi = polar(leader, follower)
    assert_allclose(rho, 0.5)
    # Leader is at bearing pi (to -x) seen from the follower, which faces
    # pi/2: alpha' = pi - pi/2 = +pi/2 (turn left towards the leader).
    assert_allclose(alpha, PI / 2, atol=1e-12)
    assert abs(phi) < 1e-12


def test_follower_to_the_left_side_rotated_frame():
    # Leader facing +x (theta_l = 0), follower at (0, 0.5): on the leader's
    # left.  In the leader frame that is x' = -0.5.
    leader = np.array([0.0, 0.0, 0.0])
    follower = np.array([0.0, 0.5, 0.0])
    xp, yp, thp = leader_frame(leader, follower)
    assert_allclose([xp, yp], [-0.5, 0.0], atol=1e-15)
    assert _ang_close(thp, PI / 2)
    rho, alpha, phi = polar(leader, follower)
    # Leader is straight to the follower's right: alpha' = -pi/2.
    assert_allclose([rho, alpha, phi], [0.5, -PI / 2, 0.0], atol=1e-12)


@pytest.mark.parametrize("thl,thf", [(0.3, -0.2), (PI / 2, 0.0),
                                     (3.0, -3.0), (-3.0, 3.0),
                                     (0.1, 0.1 + PI)])
def test_heading_mismatch_phi_is_wrapped_difference(thl, thf):
    leader = np.array([0.2, 0.4, thl])
    follower = np.array([0.2 - 0.5 * math.cos(thl),
                         0.4 - 0.5 * math.sin(thl), thf])
    _, _, phi = polar(leader, follower)
    assert -PI <= phi < PI
    assert _ang_close(phi, thl - thf)
    # Wrapped, not the raw difference, when that leaves [-pi, pi).
    if abs(thl - thf) > PI:
        assert abs(phi - (thl - thf)) > PI


def test_alpha_uses_the_quadrant_correct_bearing():
    # Follower in front of the leader, facing the same way: the leader is
    # behind it, so alpha' is +-pi (arctan(-y/-x) alone would say 0).
    leader = np.array([0.0, 0.0, PI / 2])
    follower = np.array([0.0, 0.5, PI / 2])
    _, alpha, _ = polar(leader, follower)
    assert _ang_close(alpha, PI)
    assert -PI <= alpha < PI


# ----------------------------------------------------- rigid invariance

pose = st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-PI, PI))


@settings(max_examples=200, deadline=None)
@given(leader=pose, follower=pose, tx=st.floats(-10, 10),
       ty=st.floats(-10, 10), rot=st.floats(-PI, PI))
def test_invariant_under_rigid_motion(leader, follower, tx, ty, rot):
    def move(p):
        c, s = math.cos(rot), math.sin(rot)
        return np.array([c * p[0] - s * p[1] + tx, s * p[0] + c * p[1] + ty,
                         p[2] + rot])

    rho0, a0, p0 = polar(np.array(leader), np.array(follower))
    rho1, a1, p1 = polar(move(leader), move(follower))
    assert_allclose(rho1, rho0, rtol=1e-9, atol=1e-9)
    assert _ang_close(p1, p0, 1e-9)
    if rho0 > 1e-6:
        assert _ang_close(a1, a0, 1e-6)


# ------------------------------------------------------------- eq. 12/13

def test_v_ref_is_eq12():
    leader = np.array([0.0, 0.0, 0.4])
    for dist, vl in [(0.5, 0.5), (0.6, 0.5), (0.42, -0.2), (1.3, 0.0)]:
        follower = _behind(leader, dist)
        ref = paper_reference(leader, [vl, 0.7], follower, 0.5, 1.5, 1.5,
                              -0.3)
        assert_allclose(ref.v, 1.5 * (dist - 0.5) + vl, rtol=1e-12,
                        atol=1e-14)
        # Behind and aligned: alpha' = phi' = 0, so omega^d = 0.
        assert abs(ref.omega) < 1e-12


def test_omega_ref_is_eq13():
    leader = np.array([0.0, 0.0, PI / 2])
    follower = np.array([0.5, 0.0, PI / 2 - 0.3])   # alpha'=pi/2+0.3, phi'=0.3
    ref = paper_reference(leader, [0.0, 0.0], follower, 0.5, 2.0, 1.7, -0.4)
    assert_allclose([ref.alpha, ref.phi], [PI / 2 + 0.3, 0.3], atol=1e-12)
    assert_allclose(ref.omega, 1.7 * (PI / 2 + 0.3) - 0.4 * 0.3, rtol=1e-12)
    assert_allclose(ref.rho, 0.5, rtol=1e-12)
    assert_allclose(ref.v, 0.0, atol=1e-12)


@pytest.mark.parametrize("offset", [0.0, RHO_EPS / 10, 1e-300])
def test_rho_to_zero_is_finite(offset):
    leader = np.array([1.0, 1.0, 0.3])
    follower = np.array([1.0 + offset, 1.0, -1.0])
    ref = paper_reference(leader, [0.2, 0.0], follower, 0.5, 1.5, 1.5, -0.3)
    assert all(math.isfinite(x) for x in
               (ref.v, ref.omega, ref.rho, ref.alpha, ref.phi))
    assert ref.alpha == 0.0
    assert_allclose(ref.v, 1.5 * (0.0 - 0.5) + 0.2, atol=1e-12)
    assert _ang_close(ref.phi, 0.3 - (-1.0))


# --------------------------------------------------------------- wrapping

@pytest.mark.parametrize("a,expected", [
    (PI, -PI), (-PI, -PI), (PI - 1e-12, PI - 1e-12),
    (3 * PI, -PI), (-PI - 0.1, PI - 0.1), (2 * PI + 0.2, 0.2),
    (0.0, 0.0)])
def test_wrap_angle(a, expected):
    w = wrap_angle(a)
    assert -PI <= w < PI
    assert_allclose(w, expected, atol=1e-12)


def test_angles_near_pi_stay_wrapped():
    # Headings just either side of +-pi: phi' must come out small, not ~2 pi.
    leader = np.array([0.0, 0.0, PI - 1e-6])
    follower = _behind(leader, 0.5)
    follower[2] = -PI + 1e-6
    rho, alpha, phi = polar(leader, follower)
    assert_allclose(rho, 0.5, rtol=1e-12)
    assert_allclose(phi, -2e-6, atol=1e-12)
    # The follower is rotated 2e-6 left of the leader direction, so the
    # leader appears 2e-6 to its right.
    assert_allclose(alpha, -2e-6, atol=1e-9)


def test_ff_phi_axis_aligns_with_the_line_of_motion():
    from carry_follower.control.reference import feedforward_reference
    lp = np.array([0.0, 0.5, -math.pi / 2 + 0.5])   # facing the follower
    fp = np.array([0.0, 0.0, math.pi / 2])
    args = (lp, np.array([-0.5, 0.0]), fp, 0.5, 1.5, 1.5, -0.3, 0.5)
    a = feedforward_reference(*args)
    b = feedforward_reference(*args, phi_axis=True)
    assert a.v == b.v
    # phi = 0.5 - pi -> 0.5 modulo pi: K_phi pi less omega
    assert b.omega - a.omega == pytest.approx(-0.3 * math.pi, abs=1e-9)
    # |phi| <= pi/2: the same bits
    lp2 = np.array([0.0, 0.5, math.pi / 2 + 0.4])
    args2 = (lp2,) + args[1:]
    assert feedforward_reference(*args2) == feedforward_reference(
        *args2, phi_axis=True)
