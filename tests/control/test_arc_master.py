"""Master side of chapter 7: the arm's regressor (7.27), the ARC law's Lyapunov function (7.47)-(7.50),
the sign of (7.44) and the target impedance (7.40)."""

import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hapbridge.control.arc.master import MasterARC, PlanarArm, TargetImpedance
from hapbridge.sim_devices.clock import FakeClock
from hapbridge.sim_devices.master_arm import MasterArmDevice, build_arm_model

DT = 1e-3
TRUE = [1.0, 1.0, 0.2, 0.2]
HOME = (0.0, math.pi / 2)
ARM = PlanarArm()


def pin_terms(theta, q, qd):
    model, _ = build_arm_model(theta[:2], theta[2:], (0.05, 0.05), (0.1, 0.1), 9.8)
    data = model.createData()
    m = pin.crba(model, data, q)
    m = np.triu(m) + np.triu(m, 1).T
    return m, pin.computeCoriolisMatrix(model, data, q, qd), pin.computeGeneralizedGravity(model, data, q)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31))
def test_joint_regressor_is_linear_in_theta_m_and_matches_pinocchio(seed):
    """Property 2: Y(q, q_dot, a, b) theta = M(q) b + C(q, q_dot) a + G(q) for any [m1, m2, I1, I2]."""
    rng = np.random.default_rng(seed)
    theta = rng.uniform([0.1, 0.1, 0.0, 0.0], [5.0, 5.0, 1.0, 1.0])
    q, qd, a, b = (rng.uniform(-3, 3, 2) for _ in range(4))
    m, c, g = pin_terms(theta, q, qd)
    y1, y2 = ARM.joint_regressor(q, qd, a, b)
    np.testing.assert_allclose([np.dot(y1, theta), np.dot(y2, theta)], m @ b + c @ a + g, atol=1e-12)
    np.testing.assert_allclose(ARM.joint_inertia(q, theta), (m[0, 0], m[0, 1], m[1, 1]), atol=1e-14)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31))
def test_cartesian_regressor_is_7_27(seed):
    """phi_m^T theta = M_c x_r_dd + C_c x_r_d + G_c with M_c, C_c, G_c of (7.2) built from Pinocchio."""
    rng = np.random.default_rng(seed)
    law = MasterARC(ARM, HOME, TRUE, [0.1] * 4, [5.0] * 4, [1.0] * 4, [150, 150], [75, 37.5], 1.0, 1e9)
    x = rng.uniform(-0.03, 0.03, 2)
    xd, xr_d, xr_dd = (rng.normal(size=2) for _ in range(3))
    q, qd, jac = law.joint_state(x, xd)
    r1, r2 = law.regressor(q, qd, jac, xr_d, xr_dd)
    m, c, g = pin_terms(TRUE, np.array(q), np.array(qd))
    j = np.array(jac).reshape(2, 2)
    h = 1e-7                                            # J_dot by a central difference along q_dot
    jdot = (np.array(ARM.jacobian(np.array(q) + h * np.array(qd))) - np.array(ARM.jacobian(np.array(q) - h * np.array(qd)))
            ).reshape(2, 2) / (2 * h)
    ji = np.linalg.inv(j)
    mc = ji.T @ m @ ji
    cc = ji.T @ (c - m @ ji @ jdot) @ ji
    gc = ji.T @ g
    np.testing.assert_allclose([np.dot(r1, TRUE), np.dot(r2, TRUE)], mc @ xr_dd + cc @ xr_d + gc,
                               rtol=1e-6, atol=1e-6)
    # to rounding relative to the matrix's size (an off-diagonal entry can be a near-cancellation)
    np.testing.assert_allclose(np.array(ARM.cartesian_inertia(q, TRUE))[[0, 1, 2]], [mc[0, 0], mc[0, 1], mc[1, 1]],
                               rtol=1e-12, atol=1e-12 * float(np.abs(mc).max()))


def closed_loop(theta_hat, gain, *, seconds, sign="corrected", sigma=20.0, cap=100.0, offset_m=(0.004, -0.006)):
    """The master double under the ARC law (shipped sigma and cap) tracking a moving target that starts
    off the arm. Returns V = 1/2 s^T M_c s (true M_c) per step, the parameter errors per step, the
    largest M_c eigenvalue met and the number of commands the device clamped."""
    clock = FakeClock()
    dev = MasterArmDevice(clock=clock, operator={"kind": "sines", "amplitude_n": [0.5, 1.0],
                                                 "omega_rad_per_s": [math.pi, math.pi]})
    law = MasterARC(ARM, HOME, theta_hat, [0.1, 0.1, 0.01, 0.01], [5.0, 5.0, 1.0, 1.0], gain, [150, 150],
                    [75, 37.5], sigma, cap, sign)
    dev.open()
    dev.activate()
    v, err, mu, clamped = [], [], 0.0, 0
    for k in range(int(seconds / DT)):
        t = k * DT
        s = dev.read()
        xd = [offset_m[0] + 0.01 * math.sin(2 * t), offset_m[1] + 0.01 * math.cos(3 * t)]
        vd = [0.02 * math.cos(2 * t), -0.03 * math.sin(3 * t)]
        ad = [-0.04 * math.sin(2 * t), -0.09 * math.cos(3 * t)]
        u = law.step(s.position_m.tolist(), s.velocity_m_s.tolist(), s.force_n.tolist(), xd, vd, ad, DT)
        q, _, _ = law.joint_state(s.position_m.tolist(), s.velocity_m_s.tolist())
        m11, m12, m22 = ARM.cartesian_inertia(q, TRUE)
        sm = law.s
        v.append(0.5 * (m11 * sm[0] ** 2 + 2 * m12 * sm[0] * sm[1] + m22 * sm[1] ** 2))
        mu = max(mu, 0.5 * (m11 + m22) + math.sqrt(0.25 * (m11 - m22) ** 2 + m12 ** 2))
        err.append(np.subtract(law.theta, TRUE))
        clamped += dev.command_force(u).clamped
        clock.advance(DT)
    dev.close()
    return np.array(v), np.array(err), mu, clamped


def test_lyapunov_function_does_not_grow_with_exact_parameters():
    """(7.48) with theta_tilde = 0: V_dot = -s^T (K_p + k) s <= 0. On the double at 1 kHz, V never
    grows by more than the O(dt) effect of the held command (relative 2e-3 in a step, a few steps)
    until it reaches the discretisation floor, and ends 1e-4 of where it started."""
    v, _, _, _ = closed_loop(TRUE, [0.0] * 4, seconds=1.0)
    assert v[0] > 1.0
    above = v[:-1] > 1e-4 * v[0]
    growth = np.diff(v)[above]
    assert np.all(growth <= 2e-3 * v[:-1][above])
    assert growth[growth > 0].sum() <= 1e-2 * v[0]
    assert v[-1] < 1e-4 * v[0]


def test_lyapunov_function_falls_beyond_the_robust_bound_with_wrong_fixed_parameters():
    """(7.48)-(7.50): theta_hat wrong and not adapted, so V_dot <= -lambda_m V + sigma_m with
    lambda_m = 2 sigma_min(K_p) / mu_m2: V falls whenever V > sigma_m / lambda_m and ends below it.
    (The cap voids (7.46a) in the capped steps; the decrease holds here anyway, but for the O(dt)
    start-up steps.)"""
    sigma = 20.0
    v, _, mu, _ = closed_loop([0.5, 0.5, 0.1, 0.1], [0.0] * 4, seconds=1.0, sigma=sigma)
    bound = sigma / (2 * 37.5 / mu)
    assert v[0] > bound
    beyond = v[:-1] > bound
    growth = np.diff(v)[beyond]
    assert np.count_nonzero(growth > 0) <= 5 and np.all(growth <= 2e-3 * v[:-1][beyond])
    assert v[-200:].max() < bound


def test_uncapped_robust_gain_loses_the_decrease_to_the_discrete_loop():
    """Without the cap, h^2 / (4 sigma) follows |phi_m|^2 up to ~1e6 N s/m in this transient
    (k dt / M_c ~ 90): the law is discretely unstable, the device's 40 N limit clamps a large part of
    the commands and V grows in many steps -- the pitfall the cap avoids (docs/arc.md)."""
    v, _, _, clamped = closed_loop(TRUE, [0.0] * 4, seconds=1.0, cap=1e12)
    above = v[:-1] > 1e-4 * v[0]
    growth = np.diff(v)[above]
    assert clamped > 200
    assert np.count_nonzero(growth > 0) > 50 and (growth / v[:-1][above]).max() > 0.5   # up to +100 % in a step
    _, _, _, clamped_capped = closed_loop(TRUE, [0.0] * 4, seconds=1.0)
    assert clamped_capped < 0.2 * clamped


def test_printed_sign_of_7_44_drives_the_estimate_the_wrong_way():
    """Starting on the target with theta_tilde(0) != 0: V_theta = 1/2 theta_tilde^T Gamma^-1 theta_tilde
    shrinks with the corrected adaptation and grows with the printed one (7.44 without the minus),
    which runs the estimates onto the box."""
    gain = np.array([2.0, 2.0, 4.0, 4.0])
    start = np.array([0.8, 0.8, 0.25, 0.15])
    vt = lambda e: 0.5 * np.sum(e * e / gain, axis=-1)
    v0 = vt(start - TRUE)
    v_c, err_c, _, _ = closed_loop(start, gain, seconds=1.5, offset_m=(0.0, -0.01))
    v_p, err_p, _, _ = closed_loop(start, gain, seconds=1.5, sign="printed", offset_m=(0.0, -0.01))
    assert vt(err_c[-1]) < 0.2 * v0 and (v_c + vt(err_c))[-1] < 0.2 * (v_c[0] + v0)
    assert vt(err_p[-1]) > 10.0 * v0
    on_box = np.isclose(err_p[-1] + TRUE, [0.1, 0.1, 0.01, 0.01]) | np.isclose(err_p[-1] + TRUE, [5.0, 5.0, 1.0, 1.0])
    assert on_box.sum() >= 2


def target_roots(m, c, b, k):
    return np.roots([m, c + b, k])


def test_printed_target_impedance_is_unstable_with_the_printed_environment():
    """Axis 2 of (7.40) with k_f k_m = 1: M_d s^2 + (C_d + B_e2) s + K_e2 = 2 s^2 - 30 s + 10 (C_d = 0)."""
    assert target_roots(2.0, 0.0, -30.0, 10.0).real.max() > 0
    # C_d2 = 50 keeps it stable for every B_e2_hat of the box [-40, 100] and K_e2_hat in (0, 80]
    for b in np.linspace(-40.0, 100.0, 29):
        for k in (1e-3, 3.0, 10.0, 80.0):
            assert target_roots(2.0, 50.0, b, k).real.max() < 0


def test_printed_gravity_term_drives_the_target_out_of_the_workspace_within_a_second():
    """G_d = [0, 2 g] is a constant force the zero-mean operator input cannot hold."""
    tgt = TargetImpedance([2.0, 2.0], [0.0, 0.0], [0.0, 2 * 9.8], k_f=0.1)
    t = 0.0
    while t < 1.0 and abs(tgt.x[1]) < 0.2:
        env = [10.0 * (80 * tgt.v[0] + 80 * tgt.x[0]), 10.0 * (0.0 * tgt.v[1] + 3.0 * tgt.x[1])]   # theta_e(0)
        tgt.step([0.5 * math.sin(math.pi * t), math.sin(math.pi * t)], env, DT)
        t += DT
    assert abs(tgt.x[1]) >= 0.2 and t < 0.5


def test_target_integrates_7_40():
    """Semi-implicit Euler of M_d x_dd + C_d x_d + G_d = F_h - k_f F_env against the closed form of a
    constant force on a damped mass."""
    tgt = TargetImpedance([2.0, 2.0], [10.0, 50.0], [0.0, 0.0], k_f=0.1)
    for _ in range(3000):
        tgt.step([1.0, 1.0], [0.0, 0.0], DT)
    for axis, c in enumerate((10.0, 50.0)):
        exact = (1.0 / c) * (3.0 - (2.0 / c) * (1 - math.exp(-c / 2.0 * 3.0)))
        assert tgt.x[axis] == pytest.approx(exact, rel=2e-3)
