"""Stamper delta kinematics: closed forms, invariants and finite differences."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hapbridge.drivers.falcon import kinematics as K

ORIGIN = K.WORKSPACE_ORIGIN_M


def _grid():
    xs = np.linspace(-0.04, 0.04, 9)
    zs = np.linspace(0.07, 0.18, 12)
    pts = []
    for x in xs:
        for y in xs:
            for z in zs:
                p = np.array([x, y, z])
                try:
                    K.jacobian(p)
                except K.KinematicsError:
                    continue
                pts.append(p)
    return pts


GRID = _grid()


def test_grid_covers_the_workspace():
    # the reachable part of the box is most of it; a broken IK would leave few points
    assert len(GRID) > 0.6 * 9 * 9 * 12


def test_fk_of_ik_is_identity_over_the_grid_cold_start():
    worst = 0.0
    for p in GRID:
        fk = K.forward_kinematics(K.inverse_kinematics(p))
        assert fk.converged, p
        worst = max(worst, float(np.max(np.abs(fk.position_m - p))))
    assert worst < 1e-6


@settings(max_examples=200, deadline=None)
@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1))
def test_fk_of_ik_within_one_micrometre_in_the_sphere(a, b, c):
    # the 0.04 m sphere about the double's rest point, 0.125 m out
    v = np.array([a, b, c])
    n = np.linalg.norm(v)
    p = np.array([0.0, 0.0, 0.125]) + (v / n * 0.04 * min(n, 1.0) if n > 0 else 0.0)
    theta = K.inverse_kinematics(p)
    warm = K.forward_kinematics(theta, p + 0.002)
    assert warm.converged and np.max(np.abs(warm.position_m - p)) < 1e-6
    assert warm.iterations <= 6


def test_jacobian_matches_finite_differences():
    h = 1e-7
    for p in GRID[::7]:
        num = np.empty((3, 3))
        for k in range(3):
            e = np.zeros(3)
            e[k] = h
            num[:, k] = (K.inverse_kinematics(p + e) - K.inverse_kinematics(p - e)) / (2 * h)
        jinv = K.jacobian_inverse(K.leg_angles(p))
        np.testing.assert_allclose(jinv, num, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(K.jacobian(p) @ num, np.eye(3), atol=1e-5)


def test_libnifalcon_z_column_would_fail_the_same_check():
    """The correction documented in the module: sin(theta2)^2 in the z column is wrong."""
    p = np.array([0.01, -0.005, 0.12])
    a = K.leg_angles(p)
    den = -K.A_M * np.sin(a.theta3) * np.sin(a.theta1 - a.theta2)
    theirs = np.sin(a.theta2) ** 2 / den
    h = 1e-7
    e = np.array([0, 0, h])
    num = (K.inverse_kinematics(p + e) - K.inverse_kinematics(p - e)) / (2 * h)
    assert np.max(np.abs(theirs - num)) > 1.0
    np.testing.assert_allclose(K.jacobian_inverse(a)[:, 2], num, rtol=1e-6)


def test_symmetric_axis_gives_equal_angles():
    th = K.inverse_kinematics([0.0, 0.0, 0.12])
    assert th[0] == pytest.approx(th[1]) == pytest.approx(th[2])


def test_encoder_angle_closed_form():
    assert K.encoders_to_angles([0, 0, 0]) == pytest.approx(np.radians([35.0] * 3))
    # one motor turn (1280 counts) moves the arm by 360 * 0.01425 / 0.110 degrees
    d = K.encoders_to_angles([1280, 0, 0])[0] - K.encoders_to_angles([0, 0, 0])[0]
    assert math.degrees(d) == pytest.approx(360 * 0.01425 / 0.110)
    counts = np.array([-3000, 15, 2700])
    np.testing.assert_array_equal(K.angles_to_encoders(K.encoders_to_angles(counts)), counts)


def test_unreachable_is_an_error_not_nan():
    with pytest.raises(K.KinematicsError):
        K.inverse_kinematics([0.0, 0.0, 0.3])
    with pytest.raises(K.KinematicsError):
        K.jacobian([0.5, 0.0, 0.1])


@pytest.mark.parametrize("theta", [[3.0, 3.0, 3.0], [-3.0, 0.5, 0.5], [np.nan, 0.1, 0.1]])
def test_fk_reports_non_convergence(theta):
    fk = K.forward_kinematics(theta)
    assert not fk.converged
    assert fk.residual_rad > 1e-6


def test_small_force_torque_is_jt_f_and_not_scaled():
    p = np.array([0.01, 0.0, 0.13])
    f = np.array([0.5, -1.0, 2.0])
    mc = K.force_to_motor_commands(p, f)
    tau = K.jacobian(p).T @ f
    np.testing.assert_allclose(mc.torque, tau)
    assert not mc.scaled and not mc.clamped
    np.testing.assert_array_equal(mc.commands, np.rint(-10000 * tau).astype(int))


def test_virtual_work_power_balance():
    """tau . dtheta = F . dp for a small motion (what J^T F means)."""
    p = np.array([-0.02, 0.01, 0.11])
    f = np.array([1.0, 2.0, -0.5])
    dp = np.array([1e-6, -2e-6, 1.5e-6])
    dtheta = K.inverse_kinematics(p + dp) - K.inverse_kinematics(p)
    tau = K.jacobian(p).T @ f
    assert float(tau @ dtheta) == pytest.approx(float(f @ dp), rel=1e-4)


@pytest.mark.parametrize("limit", [4096, 32767])
@pytest.mark.parametrize("direction", [[0, 0, 1], [1, 0, 0], [0, -1, 0], [1, 1, -1]])
def test_huge_force_is_scaled_and_clamped_never_wrapped(limit, direction):
    p = np.array([0.0, 0.005, 0.12])
    d = np.asarray(direction, dtype=float)
    small = K.force_to_motor_commands(p, 0.5 * d / np.linalg.norm(d), limit=limit)
    huge = K.force_to_motor_commands(p, 1e9 * d, limit=limit)
    assert huge.scaled and huge.clamped
    assert np.max(np.abs(huge.commands)) == limit
    assert np.all(np.abs(huge.commands) <= limit)
    # same signs as the small force: no 16-bit wrap to the opposite direction
    nz = np.abs(small.commands) > 2
    assert np.all(np.sign(huge.commands[nz]) == np.sign(small.commands[nz]))
    # the three were scaled together: ratios kept (to rounding)
    k = np.argmax(np.abs(small.commands))
    np.testing.assert_allclose(huge.commands / huge.commands[k], small.torque / small.torque[k], atol=2e-3)


def test_torque_scaling_keeps_the_max_at_thirty():
    p = np.array([0.0, 0.0, 0.12])
    mc = K.force_to_motor_commands(p, [0, 0, 5000.0], limit=32767)
    assert mc.scaled
    # 30 torque units are 300000 command units: the cap binds after scaling
    assert np.max(np.abs(mc.commands)) == 32767


@pytest.mark.parametrize("bad", [0, 40000, 2.5, True])
def test_bad_limit_refused(bad):
    with pytest.raises(ValueError):
        K.force_to_motor_commands([0, 0, 0.12], [0, 0, 1], limit=bad)


def test_nonfinite_force_refused():
    with pytest.raises(ValueError):
        K.force_to_motor_commands([0, 0, 0.12], [0, np.inf, 1])


def test_torque_to_force_inverts_j_transpose_over_the_grid():
    """F = J^-T tau (the double's motor model) against J from the numerical inverse."""
    rng = np.random.default_rng(3)
    for p in _grid()[::7]:
        f = rng.normal(size=3)
        tau = K.jacobian(p).T @ f
        np.testing.assert_allclose(K.torque_to_force(p, tau), f, rtol=1e-9, atol=1e-9)


def test_torque_to_force_out_of_reach_is_an_error():
    with pytest.raises(K.KinematicsError):
        K.torque_to_force([0.0, 0.0, 0.5], [0.1, 0.1, 0.1])
