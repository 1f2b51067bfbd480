"""Environment estimator (7.33)-(7.37), its filter and the force predictor (7.39), against the theory."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hapbridge.control.arc.estimator import EnvironmentEstimator, environment_force, lambda_max_sym, predict_force
from hapbridge.control.arc.projection import projected_step, projected_step2
from hapbridge.control.filters import CriticalLowPass2
from hapbridge.errors import ConfigError

DT = 1e-3
TRUE = [50.0, -30.0, 50.0, 10.0, 0.0, 0.0]           # section 7.3
THETA0 = [80.0, 0.0, 80.0, 3.0, 0.0, 0.0]
LO = [0.0, -40.0, 0.0, 0.0, 0.0, 0.0]
HI = [100.0, 100.0, 80.0, 80.0, 0.0, 0.0]


def estimator(**kw):
    args = dict(covariance0=5000.0, forgetting_per_s=0.02, covariance_bound=5000.0, normalisation=0.1,
                filter_time_constant_s=0.005, dt_s=DT)
    args.update(kw)
    theta0, lo, hi = args.pop("theta0", THETA0), args.pop("lower", LO), args.pop("upper", HI)
    return EnvironmentEstimator(theta0, lo, hi, **args)


def excitation(t):
    """Object motion of both axes: a few incommensurate sines (persistently exciting for [x_dot, x])."""
    x = [0.05 * math.sin(math.pi * t) + 0.03 * math.sin(1.3 * t + 1.0),
         0.15 * math.sin(math.pi * t + 0.3) + 0.02 * math.sin(4.1 * t)]
    v = [0.05 * math.pi * math.cos(math.pi * t) + 0.039 * math.cos(1.3 * t + 1.0),
         0.15 * math.pi * math.cos(math.pi * t + 0.3) + 0.082 * math.cos(4.1 * t)]
    return x, v


def run(est, seconds, signal, theta_true=TRUE):
    lam_max = 0.0
    inside = True
    for k in range(int(round(seconds / DT))):
        x, v = signal(k * DT)
        th = est.update(x, v, environment_force(theta_true, x, v))
        lam_max = max(lam_max, est.covariance_max_eig())
        inside &= all(lo <= t <= hi for lo, t, hi in zip(est.lower, th, est.upper))
    return np.array(est.theta), lam_max, inside


def test_filter_is_the_exact_zero_order_hold_of_the_double_pole():
    tau = 0.005
    f = CriticalLowPass2(tau, DT, 1)
    a = np.array([[0.0, 1.0], [-1 / tau ** 2, -2 / tau]])
    m = np.zeros((3, 3))
    m[:2, :2], m[:2, 2] = a * DT, np.array([0.0, 1 / tau ** 2]) * DT
    e, term = np.eye(3), np.eye(3)
    for k in range(1, 40):                              # exp(M) by its series
        term = term @ m / k
        e = e + term
    np.testing.assert_allclose([[f.p11, f.p12, f.g1], [f.p21, f.p22, f.g2]], e[:2], atol=1e-13)


def test_filtering_both_sides_keeps_the_linear_relation_exactly():
    """(7.33): F_f = phi_f^T theta when both sides go through the same H_f from consistent states."""
    f = CriticalLowPass2(0.005, DT, 4)
    theta = [7.0, -3.0, 2.0]
    for k in range(3000):
        x, v = excitation(k * DT)
        y, _, _ = f.step([v[0], x[0], 1.0, theta[0] * v[0] + theta[1] * x[0] + theta[2]])
        assert y[3] == pytest.approx(theta[0] * y[0] + theta[1] * y[1] + theta[2] * y[2], abs=1e-12)


def test_converges_to_the_true_parameters_under_persistent_excitation():
    est = estimator()
    theta, _, inside = run(est, 20.0, excitation)
    assert inside
    np.testing.assert_allclose(theta, TRUE, atol=0.5)
    assert max(abs(e) for e in est.prediction_error_n) < 1e-2


def test_a_constant_regressor_fits_the_data_without_finding_the_parameters():
    """No persistent excitation (7.38): with the object at rest the damping is not seen at all and
    stiffness and offset cannot be told apart; the prediction error vanishes anyway."""
    est = estimator(theta0=[80.0, 0.0, 80.0, 3.0, 5.0, 5.0], lower=[0.0, -40.0, 0.0, 0.0, -50.0, -50.0],
                    upper=[100.0, 100.0, 80.0, 80.0, 50.0, 50.0])
    theta, _, _ = run(est, 10.0, lambda t: ([0.02, 0.1], [0.0, 0.0]))
    assert max(abs(e) for e in est.prediction_error_n) < 1e-3        # the data are fitted ...
    assert theta[0] == pytest.approx(80.0, abs=1e-9)                 # ... B_e never moves (phi = 0) ...
    assert theta[1] == pytest.approx(0.0, abs=1e-9)
    assert abs(theta[2] - TRUE[2]) > 5.0 or abs(theta[4] - TRUE[4]) > 5.0   # ... and K, C stay wrong
    # the same estimator with the section-7.3 box (C_e = 0 known) gets K_e from a constant x
    known = estimator()
    theta, _, _ = run(known, 10.0, lambda t: ([0.1, 0.1], [0.0, 0.0]))
    assert theta[2] == pytest.approx(TRUE[2], abs=0.5) and theta[0] == pytest.approx(80.0, abs=1e-9)


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**31), bound=st.floats(20.0, 5000.0))
def test_covariance_never_exceeds_zeta_m(seed, bound):
    """Corrected (7.36): forgetting stops at the bound, so lambda_max(Gamma_e) <= zeta_M at every step,
    also from Gamma_e(0) on the bound and with long stretches without excitation."""
    rng = np.random.default_rng(seed)
    amp = rng.uniform(0.0, 0.05)
    est = estimator(covariance0=bound, covariance_bound=bound, forgetting_per_s=rng.uniform(0.02, 2.0))

    def signal(t):
        if int(t) % 2 == 0:                             # excited seconds and idle seconds
            x, v = excitation(t)
            return [amp * x[0] / 0.03, amp * x[1] / 0.15], [amp * v[0] / 0.03, amp * v[1] / 0.15]
        return [0.0, 0.0], [0.0, 0.0]

    _, lam_max, _ = run(est, 2.0, signal)
    assert lam_max <= bound * (1 + 1e-12)


def test_printed_covariance_rule_locks_up_and_the_corrected_one_does_not():
    """(7.36) as printed: once lambda_max passes zeta_M, Gamma_dot = 0 for good (the estimator is
    then a plain normalised gradient); the corrected rule keeps learning."""
    idle_then_excited = lambda t: ([0.0, 0.0], [0.0, 0.0]) if t < 1.0 else excitation(t)
    printed = estimator(covariance0=5000.0, covariance_rule="printed")
    run(printed, 1.0, idle_then_excited)
    frozen = [row[:] for row in printed.gamma[0]]
    assert printed.covariance_max_eig() > 5000.0
    run(printed, 5.0, lambda t: excitation(t + 1.0))
    assert printed.gamma[0] == frozen and printed.frozen_steps == 5999    # every step after the first
    corrected = estimator(covariance0=5000.0)
    run(corrected, 1.0, idle_then_excited)
    run(corrected, 5.0, lambda t: excitation(t + 1.0))
    assert corrected.covariance_max_eig() < 1000.0
    assert corrected.forgetting_capped_steps > 0


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**31), sign=st.sampled_from(["corrected", "printed"]))
def test_estimates_never_leave_their_bounds(seed, sign):
    rng = np.random.default_rng(seed)
    lo = rng.uniform(-60, 0, 6)
    hi = lo + rng.uniform(0.0, 60, 6)
    theta0 = rng.uniform(lo, hi)
    true = rng.uniform(-100, 100, 6)                      # possibly outside the box
    est = estimator(theta0=theta0.tolist(), lower=lo.tolist(), upper=hi.tolist(), sign=sign)
    _, _, inside = run(est, 0.5, lambda t: ([5 * rng.normal(), rng.normal()], [rng.normal(), 5 * rng.normal()]),
                       theta_true=true.tolist())
    assert inside


def test_printed_sign_of_7_37_fails_where_the_corrected_sign_converges():
    corrected, _, _ = run(estimator(), 5.0, excitation)
    printed, _, _ = run(estimator(sign="printed"), 5.0, excitation)
    assert np.abs(corrected - TRUE).max() < 1.0
    assert np.abs(printed - TRUE).max() > 20.0
    # the printed law drives the estimates away from the truth onto the box
    assert sum(p in (lo, hi) for p, lo, hi in zip(printed[:4], LO, HI)) >= 2


def test_gamma_weighted_projection_keeps_the_estimator_right_on_the_box():
    """With the truth on a face (K_e1 = 80 = its upper bound) the Gamma-weighted projection lets the
    other estimates converge; the component-wise stop with the full covariance does not."""
    true = [50.0, -30.0, 80.0, 10.0, 0.0, 0.0]
    gamma, _, _ = run(estimator(theta0=[20.0, 0.0, 80.0, 3.0, 0.0, 0.0]), 10.0, excitation, theta_true=true)
    comp, _, _ = run(estimator(theta0=[20.0, 0.0, 80.0, 3.0, 0.0, 0.0], projection="componentwise"), 10.0,
                     excitation, theta_true=true)
    assert abs(gamma[0] - 50.0) < 0.5
    assert abs(comp[0] - 50.0) > abs(gamma[0] - 50.0)


def test_lambda_max_closed_forms_match_numpy():
    rng = np.random.default_rng(5)
    for n in (1, 2, 3):
        for _ in range(50):
            a = rng.normal(size=(n, n))
            g = a @ a.T
            assert lambda_max_sym(g.tolist()) == pytest.approx(np.linalg.eigvalsh(g).max(), rel=1e-9, abs=1e-12)


def test_force_predictor_is_the_environment_at_the_scaled_master_motion():
    """(7.39) with Phi_o = identity, L = I: F_e_hat = theta^T phi_e(k_m x_m, k_m x_m_dot)."""
    theta = [50.0, -30.0, 50.0, 10.0, 1.0, -2.0]
    f = predict_force(theta, [0.01, -0.02], [0.1, 0.3], 10.0)
    assert f == pytest.approx([50 * 1.0 + 50 * 0.1 + 1.0, -30 * 3.0 + 10 * -0.2 - 2.0])


def test_bad_estimator_settings_are_config_errors_naming_the_key():
    with pytest.raises(ConfigError, match="theta_initial"):
        estimator(theta0=[200.0, 0.0, 80.0, 3.0, 0.0, 0.0])
    with pytest.raises(ConfigError, match="covariance_bound"):
        estimator(covariance_bound=0.0)
    with pytest.raises(ConfigError, match="sign"):
        estimator(sign="minus")


def test_unrolled_blocks_equal_the_generic_code():
    """The 2 x 2 fast path (the section-7.3 box) computes what the generic block code computes."""
    fast, generic = estimator(), estimator()
    generic._fast = False
    for est in (fast, generic):
        run(est, 3.0, excitation)
    np.testing.assert_allclose(fast.theta, generic.theta, rtol=1e-13, atol=1e-13)
    for gf, gg in zip(fast.gamma, generic.gamma):
        np.testing.assert_allclose(gf, gg, rtol=1e-12)
    assert fast.forgetting_capped_steps == generic.forgetting_capped_steps


finite_or_not = st.one_of(st.floats(-1e3, 1e3), st.sampled_from([math.inf, -math.inf, math.nan]))


@settings(max_examples=300, deadline=None)
@given(t=st.lists(st.floats(-50.0, 150.0), min_size=2, max_size=2), d=st.lists(finite_or_not, min_size=2, max_size=2),
       dt=st.sampled_from([1e-3, 0.1, 1.0]))
def test_two_entry_projected_step_is_projected_step_exactly(t, d, dt):
    lo, hi = [0.0, -40.0], [100.0, 80.0]
    assert list(projected_step2(t[0], t[1], d[0], d[1], dt, lo, hi)) == projected_step(t, d, dt, lo, hi)


def test_inlined_eigenvalue_is_lambda_max_sym_of_the_blocks_exactly():
    est = estimator()
    for k in range(3000):
        x, v = excitation(k * DT)
        est.update(x, v, environment_force(TRUE, x, v))
        assert est.covariance_max_eig() == max(lambda_max_sym(g) for g in est.gamma)


def test_what_the_lock_up_costs_is_averaging_of_measurement_noise():
    """The printed rule freezes Gamma_e at zeta_M: a constant-gain normalised gradient. Without noise it
    converges fast; with 0.2 N of force-sensor noise its estimates jitter many times more than least
    squares, whose covariance keeps shrinking (docs/arc.md)."""
    spread = {}
    for rule in ("corrected", "printed"):
        rng = np.random.default_rng(3)
        est = estimator(covariance_rule=rule)
        tail = []
        for k in range(15000):
            x, v = excitation(k * DT)
            f = environment_force(TRUE, x, v)
            est.update(x, v, [f[0] + 0.2 * rng.normal(), f[1] + 0.2 * rng.normal()])
            if k >= 10000:
                tail.append(est.theta[:4])
        tail = np.array(tail)
        trend = np.polynomial.polynomial.polyfit(np.arange(len(tail)), tail, 1)      # least squares still converges:
        fit = np.polynomial.polynomial.polyval(np.arange(len(tail)), trend).T       # compare the jitter about the trend
        spread[rule] = np.std(tail - fit, axis=0)
    assert np.all(spread["printed"] > 5.0 * spread["corrected"])            # 40x for B_e, 8-12x for K_e
