"""Plant model (eq. 5), its exact ZOH (eq. 22) and the RK4 plant integrator."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose
from scipy.linalg import expm

from carry_follower.control.model import (
    DiffDriveModel,
    deadbeat_brake,
    integrate_plant,
    wheel_speeds,
)
from carry_follower.params import RobotParams

PAPER = RobotParams()
# A robot unlike the paper's, so that formula slips cannot cancel out.
OTHER = RobotParams(mass=7.3, wheel_inertia=0.012, yaw_inertia=0.21,
                    half_track=0.17, viscous_friction=0.11, wheel_radius=0.08)


# ------------------------------------------------------------ coefficients

def test_paper_coefficients_by_hand():
    # M r^2 + 2 I_w = 4 * 0.0025 + 0.01 = 0.02
    # I_v r^2 + 2 I_w l^2 = 0.05 * 0.0025 + 2 * 0.005 * 0.01 = 0.000225
    m = DiffDriveModel.from_params(PAPER)
    assert_allclose(m.a1, -2 * 0.05 / 0.02, rtol=1e-12)          # -5
    assert_allclose(m.b1, 0.05 / 0.02, rtol=1e-12)               # 2.5
    assert_allclose(m.a2, -2 * 0.05 * 0.01 / 0.000225, rtol=1e-12)  # -40/9
    assert_allclose(m.b2, 0.05 * 0.1 / 0.000225, rtol=1e-12)     # 200/9
    assert_allclose([m.a1, m.b1, m.a2, m.b2], [-5.0, 2.5, -40 / 9, 200 / 9],
                    rtol=1e-12)


def test_other_coefficients_by_formula():
    p = OTHER
    M, Iw, Iv, l, c, r = (p.mass, p.wheel_inertia, p.yaw_inertia,
                          p.half_track, p.viscous_friction, p.wheel_radius)
    m = DiffDriveModel.from_params(p)
    assert_allclose(m.a1, -2 * c / (M * r ** 2 + 2 * Iw), rtol=1e-12)
    assert_allclose(m.a2, -2 * c * l ** 2 / (Iv * r ** 2 + 2 * Iw * l ** 2),
                    rtol=1e-12)
    assert_allclose(m.b1, r / (M * r ** 2 + 2 * Iw), rtol=1e-12)
    assert_allclose(m.b2, r * l / (Iv * r ** 2 + 2 * Iw * l ** 2),
                    rtol=1e-12)
    assert_allclose(m.A, np.diag([m.a1, m.a2]), rtol=0, atol=0)
    assert_allclose(m.B, [[m.b1, m.b1], [m.b2, -m.b2]], rtol=0, atol=0)


# ------------------------------------------------------------------- ZOH

@pytest.mark.parametrize("params", [PAPER, OTHER], ids=["paper", "other"])
@pytest.mark.parametrize("ts", [0.001, 0.05, 0.3, 2.0])
def test_zoh_closed_form(params, ts):
    m = DiffDriveModel.from_params(params)
    ad, bd = m.discretize(ts)
    a = np.array([m.a1, m.a2])
    ad_ref = np.diag(np.exp(a * ts))
    bd_ref = np.diag((np.exp(a * ts) - 1.0) / a) @ m.B
    assert_allclose(ad, ad_ref, rtol=1e-12, atol=0)
    assert_allclose(bd, bd_ref, rtol=1e-12, atol=0)


@pytest.mark.parametrize("params", [PAPER, OTHER], ids=["paper", "other"])
@pytest.mark.parametrize("ts", [0.001, 0.05, 0.3, 2.0])
def test_zoh_against_augmented_expm(params, ts):
    # exp([[A, B], [0, 0]] ts) = [[A_d, B_d], [0, I]]: independent of the
    # diagonal structure the implementation exploits.
    m = DiffDriveModel.from_params(params)
    aug = np.zeros((4, 4))
    aug[:2, :2] = m.A
    aug[:2, 2:] = m.B
    e = expm(aug * ts)
    ad, bd = m.discretize(ts)
    assert_allclose(ad, e[:2, :2], rtol=1e-12, atol=1e-15)
    assert_allclose(bd, e[:2, 2:], rtol=1e-12, atol=1e-15)


def test_zoh_frictionless_limit():
    p = PAPER.replace(viscous_friction=0.0)
    m = DiffDriveModel.from_params(p)
    assert m.a1 == 0.0 and m.a2 == 0.0
    ad, bd = m.discretize(0.05)
    assert_allclose(ad, np.eye(2), rtol=0, atol=0)
    assert_allclose(bd, 0.05 * m.B, rtol=1e-15, atol=0)


def test_zoh_tiny_friction_is_continuous():
    # Near c = 0 the series branch of phi(a) must agree with expm1(a)/a.
    ts = 0.05
    m0 = DiffDriveModel.from_params(PAPER.replace(viscous_friction=1e-9))
    m1 = DiffDriveModel.from_params(PAPER.replace(viscous_friction=1e-5))
    for m in (m0, m1):
        a = np.array([m.a1, m.a2])
        _, bd = m.discretize(ts)
        assert_allclose(bd, np.diag(np.expm1(a * ts) / a) @ m.B, rtol=1e-12)


@pytest.mark.parametrize("ts", [0.0, -0.1])
def test_zoh_rejects_nonpositive_ts(ts):
    with pytest.raises(ValueError, match="ts"):
        DiffDriveModel.from_params(PAPER).discretize(ts)


def test_velocity_response_is_the_zoh_step():
    m = DiffDriveModel.from_params(PAPER)
    z0, u = np.array([0.3, -0.2]), np.array([0.4, -0.1])
    ad, bd = m.discretize(0.05)
    z1 = m.velocity_response(z0, u, 0.05)
    assert_allclose(z1, ad @ z0 + bd @ u, rtol=1e-14)
    # Two half steps are one step (semigroup property of the exact ZOH).
    zh = m.velocity_response(m.velocity_response(z0, u, 0.025), u, 0.025)
    assert_allclose(zh, z1, rtol=1e-13)
    assert_allclose(m.velocity_response(z0, u, 0.0), z0, rtol=0)


# ------------------------------------------------------------ integrator

def _v_closed(a, b_sum, v0, t):
    v_inf = -b_sum / a
    return v_inf + (v0 - v_inf) * math.exp(a * t)


def _s_closed(a, b_sum, v0, t):
    """Integral of the closed-form velocity from 0 to t."""
    v_inf = -b_sum / a
    return v_inf * t + (v0 - v_inf) * math.expm1(a * t) / a


def test_straight_line_under_symmetric_torque():
    m = DiffDriveModel.from_params(PAPER)
    th0, v0 = 0.7, 0.2
    x0 = np.array([0.3, -1.2, th0, v0, 0.0])
    u = np.array([0.6, 0.6])
    b_sum = m.b1 * 1.2
    for t in (0.05, 0.5, 2.0):
        n = int(round(t / 0.005))
        s = integrate_plant(m, x0, u, t, n)
        # omega stays 0 (to round-off: numpy's B @ u may fuse b2 u - b2 u)
        assert abs(s[4]) < 1e-15
        assert abs(s[2] - th0) < 1e-14
        assert_allclose(s[3], _v_closed(m.a1, b_sum, v0, t), rtol=0,
                        atol=1e-9)
        # On the line through (x0, y0) with heading th0 ...
        dx, dy = s[0] - x0[0], s[1] - x0[1]
        assert abs(dx * math.sin(th0) - dy * math.cos(th0)) < 1e-12
        # ... at the arc length the closed-form velocity integrates to.
        along = dx * math.cos(th0) + dy * math.sin(th0)
        assert_allclose(along, _s_closed(m.a1, b_sum, v0, t), rtol=0,
                        atol=1e-9)


def test_spin_in_place_under_opposite_torque():
    m = DiffDriveModel.from_params(PAPER)
    x0 = np.array([0.5, 0.25, -0.4, 0.0, 0.0])
    u = np.array([0.3, -0.3])
    t = 1.0
    s = integrate_plant(m, x0, u, t, 200)
    # v stays 0 to round-off (B @ u may fuse b1 u - b1 u), so x, y stay.
    assert abs(s[3]) < 1e-15
    assert_allclose(s[:2], x0[:2], rtol=0, atol=1e-14)
    b_diff = m.b2 * 0.6
    assert_allclose(s[4], _v_closed(m.a2, b_diff, 0.0, t), rtol=0, atol=1e-9)
    assert_allclose(s[2] - x0[2], _s_closed(m.a2, b_diff, 0.0, t), rtol=0,
                    atol=1e-9)
    assert s[2] - x0[2] > 1.0  # it really turned


def test_rk4_fourth_order_on_a_turning_case():
    m = DiffDriveModel.from_params(PAPER)
    x0 = np.array([0.0, 0.0, 0.2, 0.3, 1.5])
    u = np.array([0.9, -0.2])
    duration = 1.0
    ref = integrate_plant(m, x0, u, duration, 4096)
    errs = [np.linalg.norm(integrate_plant(m, x0, u, duration, n) - ref)
            for n in (16, 32, 64)]
    assert errs[-1] > 1e-9  # well above round-off: the ratios mean something
    for coarse, fine in zip(errs, errs[1:]):
        # Halving h divides the error of a 4th-order method by ~2^4 = 16.
        assert 13.0 < coarse / fine < 19.0, errs


def test_integrator_substep_callback_and_input_untouched():
    m = DiffDriveModel.from_params(PAPER)
    x0 = np.array([0.0, 0.0, 0.0, 0.1, 0.1])
    keep = x0.copy()
    seen = []
    out = integrate_plant(m, x0, [0.2, 0.1], 0.05, 5,
                          on_substep=lambda i, t, s: seen.append(
                              (i, t, s.copy())))
    assert_allclose(x0, keep, rtol=0, atol=0)
    assert [i for i, _, _ in seen] == [0, 1, 2, 3, 4]
    assert_allclose([t for _, t, _ in seen], [0.01, 0.02, 0.03, 0.04, 0.05],
                    rtol=1e-12)
    assert_allclose(seen[-1][2], out, rtol=0, atol=0)
    with pytest.raises(ValueError, match="substeps"):
        integrate_plant(m, x0, [0.0, 0.0], 0.05, 0)


def _rk4_on_arrays(m, state, u, duration, substeps):
    """RK4 on numpy arrays, as integrate_plant was written before it ran
    on Python floats."""
    def rhs(s, acc_a, acc_b):
        _, _, th, v, w = s
        return np.array([v * math.cos(th), v * math.sin(th), w,
                         acc_a[0] * v + acc_b[0], acc_a[1] * w + acc_b[1]])
    state = np.asarray(state, dtype=float).copy()
    acc_a = np.array([m.a1, m.a2])
    bu = m.B @ np.asarray(u, dtype=float)
    h = duration / substeps
    seen = []
    for _ in range(substeps):
        k1 = rhs(state, acc_a, bu)
        k2 = rhs(state + 0.5 * h * k1, acc_a, bu)
        k3 = rhs(state + 0.5 * h * k2, acc_a, bu)
        k4 = rhs(state + h * k3, acc_a, bu)
        state = state + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        seen.append(state)
    return state, seen


def test_integrator_gives_the_bits_of_the_array_form():
    """Bit for bit, on random states, torques, durations and sub-step
    counts, both for the end state and every sub-step's: the paper mode's
    reproduction rests on these bits."""
    rng = np.random.default_rng(3)
    for params in (PAPER, RobotParams(mass=5.2, viscous_friction=0.065)):
        m = DiffDriveModel.from_params(params)
        for _ in range(300):
            x0 = rng.normal(size=5) * [1.0, 1.0, 3.0, 0.5, 2.0]
            u = rng.uniform(-1.5, 1.5, size=2)
            n = int(rng.integers(1, 12))
            t = float(rng.uniform(1e-4, 0.1))
            seen = []
            out = integrate_plant(m, x0, u, t, n, on_substep=lambda i, _t, s:
                                  seen.append(s))
            ref, ref_seen = _rk4_on_arrays(m, x0, u, t, n)
            assert out.tobytes() == ref.tobytes(), (x0, u, t, n)
            assert [s.tobytes() for s in seen] \
                == [s.tobytes() for s in ref_seen]


def test_wheel_speeds():
    wr, wl = wheel_speeds(PAPER, 0.5, 1.0)
    assert_allclose([wr, wl], [(0.5 + 0.1) / 0.05, (0.5 - 0.1) / 0.05],
                    rtol=1e-12)


# ----------------------------------------------------------------- brake

AD, BD = DiffDriveModel.from_params(PAPER).discretize(0.05)


def test_brake_unsaturated_is_deadbeat():
    z = np.array([0.02, -0.03])
    u = deadbeat_brake(AD, BD, z, -1.5, 1.5)
    assert np.all(np.abs(u) < 1.5)          # really unsaturated
    assert_allclose(AD @ z + BD @ u, [0.0, 0.0], rtol=0, atol=1e-15)


def test_brake_at_rest_is_zero():
    assert_allclose(deadbeat_brake(AD, BD, [0.0, 0.0], -1.5, 1.5), [0, 0],
                    rtol=0, atol=0)


@settings(max_examples=200, deadline=None)
# Subnormal speeds excluded: there lim/u overflows to inf inside
# deadbeat_brake (harmless, min() discards it, but numpy warns).
@given(v=st.floats(-3.0, 3.0, allow_subnormal=False),
       w=st.floats(-10.0, 10.0, allow_subnormal=False),
       tmin=st.floats(-3.0, -0.05), tmax=st.floats(0.05, 3.0))
@example(v=-7.649918427322618e-06, w=2.5, tmin=-2.0, tmax=2.0)  # tiny v
@example(v=3.0, w=-10.0, tmin=-0.05, tmax=0.05)                  # saturated
def test_brake_within_limits_and_opposes_motion(v, w, tmin, tmax):
    z = np.array([v, w])
    u = deadbeat_brake(AD, BD, z, tmin, tmax)
    assert np.all(np.isfinite(u))
    assert np.all(u >= tmin) and np.all(u <= tmax)
    z1 = AD @ z + BD @ u
    # The velocity change opposes each component of the motion ...
    dz = BD @ u
    for i in range(2):
        if abs(z[i]) > 1e-9:
            assert dz[i] * z[i] < 0.0
    # ... and uniformly: z1 = (1 - s) A_d z with one s in (0, 1], so no
    # component is over-braked into reverse or left untouched.
    free = AD @ z
    nf = float(free @ free)
    if nf > 1e-12:
        keep = float(z1 @ free) / nf          # 1 - s
        assert -1e-9 <= keep < 1.0
        assert_allclose(z1, keep * free, rtol=0, atol=1e-12)
