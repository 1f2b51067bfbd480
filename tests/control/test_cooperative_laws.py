"""The pure control laws of chapters 5 and 6 against closed forms and invariants."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from hapbridge.control.adaptive import parameter_box, projected_gradient_step
from hapbridge.control.backstepping import (
    TURN_COUNTER_TURN,
    BacksteppingController,
    BacksteppingGains,
    heading_rate_target,
    kinematic_control,
    kinematic_target,
    set_rate_along,
    set_rate_in_null_space,
    wrap_angle,
)
from hapbridge.control.cooperative import (
    check_grasp,
    damped_pinv_apply,
    decoupled_torque,
    dynamically_consistent_inverse,
    force_feedback_reference,
    grasp_matrix,
    load_distribution,
    null_space_projector,
    object_desired_wrench,
)
from hapbridge.errors import ConfigError
from hapbridge.models.mobile import MobileManipulatorModel, MobileManipulatorParams


def spd(rng, n):
    a = rng.normal(size=(n, n))
    return a @ a.T + n * np.eye(n)


# --- chapter 5 -------------------------------------------------------------------

def test_kinematic_law_without_damping_applies_the_right_pseudo_inverse():
    rng = np.random.default_rng(1)
    d = rng.normal(size=(3, 4))
    for _ in range(5):
        r = rng.normal(size=3)
        eta = kinematic_control(d, r, 0.0)
        np.testing.assert_allclose(eta, np.linalg.pinv(d) @ r, atol=1e-10)   # minimum-norm solution
        np.testing.assert_allclose(d @ eta, r, atol=1e-10)


@settings(max_examples=60, deadline=None)
@given(arrays(float, (5, 4), elements=st.floats(-3, 3)), st.floats(0.1, 2.0))
def test_dls_solution_is_bounded_by_the_damping(delta, k):
    # each singular direction gets s / (s^2 + k^2) <= 1 / (2k) (5.25)
    r = np.ones(5)
    eta = kinematic_control(delta, r, k)
    assert np.linalg.norm(eta) <= np.linalg.norm(r) / (2 * k) + 1e-9


def test_kinematic_law_gives_exponential_error_decay_when_delta_is_invertible():
    # (5.24): e_dot = -K e for a square invertible Delta and k = 0
    rng = np.random.default_rng(2)
    delta = rng.normal(size=(3, 3)) + 3 * np.eye(3)
    K, dt = 4.0, 1e-4
    p_d = np.array([1.0, -2.0, 0.5])
    p = np.zeros(3)
    for _ in range(5000):  # 0.5 s
        target = np.zeros(3) + K * (p_d - p)
        p = p + dt * (delta @ kinematic_control(delta, target, 0.0))
    np.testing.assert_allclose(p_d - p, p_d * np.exp(-K * 0.5), rtol=1e-3)


def test_kinematic_target_bounds_only_the_correction():
    r = kinematic_target([0.1, 0.2], [10.0, 0, 0], [0.3, 0, 0], [0, 0, 0], 250.0, max_correction_mps=1.0)
    np.testing.assert_allclose(r[:2], [0.1, 0.2])
    np.testing.assert_allclose(r[2:], [1.3, 0, 0])
    r = kinematic_target([0, 0], [0.001, 0, 0], [0, 0, 0], [0, 0, 0], 250.0, max_correction_mps=1.0)
    np.testing.assert_allclose(r[2:], [0.25, 0, 0])  # small errors: exactly K e


def test_adaptive_backstepping_on_a_known_linear_plant():
    """A plant M eta_dot + c eta + g = tau with Y = [eta_c_dot, eta_c, 1] per axis:
    the law (5.38) starting from wrong parameters tracks eta_c and keeps p_hat bounded."""
    m_true, c_true, g_true = 3.0, 0.5, 9.8
    p_true = np.array([m_true, c_true, g_true])
    ctrl = BacksteppingController(np.array([1.0, 0.0, 0.0]), BacksteppingGains(damping=0.0, k1=20.0, gamma=0.02))
    dt = 1e-3
    eta = np.zeros(1)
    x = np.zeros(1)
    errs = []
    norms = []
    for k in range(20000):
        t = k * dt
        target = np.array([np.sin(t) + 2.0 * (np.sin(t) * 0 + (1 - np.cos(t)) - x[0])])
        tau = ctrl.step(delta=np.eye(1), target=target, eta=eta,
                        regressor=lambda xi, xid: np.array([[xid[0], xi[0], 1.0]]), dt_s=dt)
        eta_dot = (tau - c_true * eta - g_true) / m_true
        eta = eta + dt * eta_dot
        x = x + dt * eta
        errs.append(abs(ctrl.eta_e[0]))
        norms.append(np.linalg.norm(ctrl.p_hat - p_true))
    assert max(errs[-2000:]) < 0.1 * max(errs)
    assert max(norms) < 3 * norms[0]  # V_3 (5.39) does not grow: the estimate error stays bounded


@settings(max_examples=40, deadline=None)
@given(arrays(float, 5, elements=st.floats(-3, 3)), arrays(float, 5, elements=st.floats(-1, 1)))
def test_printed_kinematic_stage_never_turns_the_base_against_the_arm(q, r):
    # Delta of (5.18): base rows [cos th, 0, 0, 0], [sin th, 0, 0, 0]; omega and theta_1_dot
    # enter the end-effector rows only as their sum, so Delta has rank 3 with null space
    # [0, 1, -1, 0]. The minimum-norm DLS solution (5.25) has no component along it:
    # omega = theta_1_dot, whatever the desired base velocity -- the heading is not steered.
    model = MobileManipulatorModel(MobileManipulatorParams.table_5_1(half_track_m=0.5))
    delta = model.task_jacobian(q)
    np.testing.assert_allclose(delta[0:2, 1:], 0.0, atol=1e-12)
    np.testing.assert_allclose(delta[:, 1], delta[:, 2], atol=1e-12)
    assert np.linalg.matrix_rank(delta) <= 3
    eta_c = kinematic_control(delta, r, 1.01)
    assert abs(eta_c[1] - eta_c[2]) < 1e-9
    # the heading task sets omega in that null space and leaves every printed row unchanged
    fixed = set_rate_in_null_space(delta, eta_c, 0.7, index=1)
    assert fixed[1] == pytest.approx(0.7, abs=1e-9)
    np.testing.assert_allclose(delta @ fixed, delta @ eta_c, atol=1e-9)
    np.testing.assert_allclose(fixed - eta_c, (0.7 - eta_c[1]) * np.array([0, 1, -1, 0]), atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(arrays(float, 5, elements=st.floats(-3, 3)), arrays(float, 5, elements=st.floats(-1, 1)),
       st.floats(-2, 2))
def test_closed_form_null_direction_is_in_null_of_delta_and_matches_the_svd(q, r, rate):
    # the closed form used by BacksteppingController is valid only because Delta [0,1,-1,0] = 0
    # for the model at every q; check that, then that it gives the SVD route's vector
    model = MobileManipulatorModel(MobileManipulatorParams.table_5_1(half_track_m=0.5))
    delta = model.task_jacobian(q)
    np.testing.assert_allclose(delta @ TURN_COUNTER_TURN, 0.0, atol=1e-12)
    eta_c = kinematic_control(delta, r, 1.01)
    fast = set_rate_along(delta, eta_c, rate, TURN_COUNTER_TURN, index=1)
    s = np.linalg.svd(delta, compute_uv=False)
    if s[2] > 1e-6 * s[0]:  # rank 3: the null space is exactly span([0,1,-1,0])
        np.testing.assert_allclose(fast, set_rate_in_null_space(delta, eta_c, rate, index=1), rtol=0, atol=1e-12)
    assert fast[1] == pytest.approx(rate, abs=1e-12)
    np.testing.assert_allclose(delta @ fast, delta @ eta_c, atol=1e-12)


def test_closed_form_falls_back_to_the_svd_when_the_direction_is_not_null():
    delta = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # null space is e_2; [0,1,-1] is not in it
    eta_c = np.array([0.1, 0.2, 0.3])
    d = np.array([0.0, 1.0, -1.0])
    np.testing.assert_array_equal(set_rate_along(delta, eta_c, 5.0, d, index=1), eta_c)
    np.testing.assert_allclose(set_rate_along(delta, eta_c, 5.0, d, index=2), [0.1, 0.2, 5.0])


def test_rate_is_not_set_when_the_null_space_has_no_such_component():
    delta = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # null space is e_2 only
    eta_c = np.array([0.1, 0.2, 0.3])
    np.testing.assert_array_equal(set_rate_in_null_space(delta, eta_c, 5.0, index=1), eta_c)
    np.testing.assert_allclose(set_rate_in_null_space(delta, eta_c, 5.0, index=2), [0.1, 0.2, 5.0])


def test_heading_rate_target_is_the_derivative_of_the_direction_of_travel_plus_feedback():
    # thesis trajectory: x_d_dot = 0.1 + 0.05 sin t, y_d_dot = 0.1 + 0.05 cos t
    def vel(t):
        return np.array([0.1 + 0.05 * np.sin(t), 0.1 + 0.05 * np.cos(t)])

    def acc(t):
        return np.array([0.05 * np.cos(t), -0.05 * np.sin(t)])

    for t in (0.0, 0.7, 2.0, 4.5):
        h = 1e-6
        th_d = np.arctan2(*vel(t)[::-1])
        th_d_dot = (np.arctan2(*vel(t + h)[::-1]) - np.arctan2(*vel(t - h)[::-1])) / (2 * h)
        assert heading_rate_target(vel(t), acc(t), th_d, 2.0) == pytest.approx(th_d_dot, rel=1e-6)
        assert heading_rate_target(vel(t), acc(t), th_d - 0.1, 2.0) == pytest.approx(th_d_dot + 0.2, rel=1e-6)
    # the error is wrapped: travel along -x (theta_d = -pi + 1e-9) from a heading of pi - 0.1
    # is a 0.1 rad turn to the left, not 2 pi - 0.1 to the right
    assert heading_rate_target([-1.0, -1e-9], [0.0, 0.0], np.pi - 0.1, 1.0) == pytest.approx(0.1, abs=1e-6)
    assert wrap_angle(3 * np.pi / 2) == pytest.approx(-np.pi / 2)
    # no desired motion: no direction of travel, hold the heading
    assert heading_rate_target([0.0, 0.0], [1.0, 1.0], 1.0, 2.0) == 0.0


# --- adaptation ------------------------------------------------------------------

@settings(max_examples=100, deadline=None)
@given(arrays(float, (4, 6), elements=st.floats(-50, 50)), arrays(float, 4, elements=st.floats(-5, 5)),
       st.floats(1e-4, 1e-1))
def test_projection_keeps_estimates_in_the_box(y, e, gamma_inv):
    lower, upper = parameter_box(np.array([1.0, 0.0, -2.0, 5.0, 0.3, 0.0]), rel=1.0, abs_min=0.5)
    th = (lower + upper) / 2
    for _ in range(50):
        th = projected_gradient_step(th, y, e, gamma_inv, 0.01, lower, upper)
        assert np.all(th >= lower) and np.all(th <= upper)


def test_projection_is_the_plain_gradient_law_inside_the_box():
    rng = np.random.default_rng(3)
    y = rng.normal(size=(4, 6))
    e = rng.normal(size=4) * 1e-3
    th = np.zeros(6)
    new = projected_gradient_step(th, y, e, 0.1, 0.001, -np.ones(6), np.ones(6))
    np.testing.assert_allclose(new, th - 0.001 * 0.1 * y.T @ e)


# --- chapter 6: decoupling -------------------------------------------------------

@settings(max_examples=50, deadline=None)
@given(st.integers(0, 10_000))
def test_dynamically_consistent_inverse_decouples(seed):
    rng = np.random.default_rng(seed)
    m = spd(rng, 4)
    j = rng.normal(size=(3, 4))
    j_o, lam = dynamically_consistent_inverse(m, j)
    n = null_space_projector(j_o, j)
    np.testing.assert_allclose(j @ j_o, np.eye(3), atol=1e-8)
    np.testing.assert_allclose(n @ n, n, atol=1e-8)
    # null-space torques make no task acceleration: J M^-1 N^T = 0 (6.34), T_3 = 0
    np.testing.assert_allclose(j @ np.linalg.solve(m, n.T), 0.0, atol=1e-8)
    np.testing.assert_allclose(lam, j_o.T @ m @ j_o, atol=1e-8)


def test_decoupled_torque_gives_the_commanded_task_acceleration():
    """(6.36) into M eta_dot + b = tau gives J eta_dot + J_dot eta = u_O (6.37) whatever u_N is."""
    rng = np.random.default_rng(4)
    m = spd(rng, 4)
    j = rng.normal(size=(3, 4))
    jdot_eta = rng.normal(size=3)
    bias = rng.normal(size=4)
    u_o = rng.normal(size=3)
    x_dot = rng.normal(size=3)
    accs = []
    for u_n in (np.zeros(4), rng.normal(size=4) * 10):
        tau = decoupled_torque(m, j, jdot_eta, bias, u_o, u_n, x_dot)
        eta_dot = np.linalg.solve(m, tau - bias)
        np.testing.assert_allclose(j @ eta_dot + jdot_eta, u_o, atol=1e-9)
        accs.append(eta_dot)
    assert np.linalg.norm(accs[1] - accs[0]) > 1e-3  # u_N does move the robot, in the null space


def test_damped_platform_inverse_of_a_rank_one_jacobian():
    th = 0.7
    jp = np.array([[np.cos(th), 0, 0, 0], [np.sin(th), 0, 0, 0]])
    v = np.array([0.3, -0.1])
    np.testing.assert_allclose(damped_pinv_apply(jp, v, 1e-4), np.linalg.pinv(jp) @ v, atol=1e-6)


# --- chapter 6: load distribution ------------------------------------------------

def triangle():
    s3 = np.sqrt(3)
    return np.array([[1 / (2 * s3), 0.5, 0], [-1 / s3, 0, 0], [1 / (2 * s3), -0.5, 0]])


def test_load_distribution_has_no_internal_force_and_produces_the_object_wrench():
    g = grasp_matrix(triangle())
    h_o_d = object_desired_wrench(20.0, 4.0, [0.05, -0.02, 0.0, 0.1], 9.8)
    np.testing.assert_allclose(h_o_d, [1.0, -0.4, 196.0, 0.4])
    h_d = load_distribution(g, h_o_d)
    np.testing.assert_allclose(g @ h_d, h_o_d, atol=1e-9)                 # (6.54): G G^+ = I
    internal = h_d - np.linalg.pinv(g) @ (g @ h_d)
    np.testing.assert_allclose(internal, 0.0, atol=1e-9)
    np.testing.assert_allclose(h_d.reshape(3, 3)[:, 2], 196.0 / 3, rtol=1e-9)  # equal share of the weight


def test_grasp_matrix_moment_row_is_r_cross_f():
    r = np.array([[0.3, -0.2, 0.0]])
    f = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose((grasp_matrix(r) @ f)[3], np.cross(r[0], f)[2])
    g_rot = grasp_matrix(r, yaw=np.pi / 2)  # point rotated to (0.2, 0.3)
    np.testing.assert_allclose((g_rot @ f)[3], np.cross([0.2, 0.3, 0.0], f)[2])


@pytest.mark.parametrize("pts", [
    [[0.0, 0.0, 0.0]],                         # one point: no yaw moment
    [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]],        # two grasps at the centre
    [[0.0, 0.0, 0.5], [0.0, 0.0, -0.5]],       # on the vertical through the centre
])
def test_singular_grasp_is_refused(pts):
    with pytest.raises(ConfigError, match="singular") as exc:
        check_grasp(pts, key="formation.ee_offsets_m")
    assert exc.value.key == "formation.ee_offsets_m"
    check_grasp(triangle())  # the shipped triangle is fine


def test_force_feedback_reference_moves_away_from_excess_force():
    v = force_feedback_reference([0.1, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0], [2.0, 0, 0], 2.0, 0.01)
    np.testing.assert_allclose(v, [0.1 - 0.03, 0, 0])


def test_batched_team_reproduces_independent_agents():
    from hapbridge.control.cooperative import CooperativeController, CooperativeGains, CooperativeTeam

    rng = np.random.default_rng(11)
    n_ag, p = 3, 7
    gains = CooperativeGains(k_b=0.01, force_filter_s=0.02, ref_filter_s=0.005, sync_gain=5.0)
    th0 = rng.normal(size=(n_ag, p))
    lower, upper = -2.0 * np.ones(p), 2.0 * np.ones(p)
    singles = [CooperativeController(th0[i], gains, bounds=(lower, upper)) for i in range(n_ag)]
    team = CooperativeTeam(th0, gains, bounds=(lower, upper))
    ys = rng.normal(size=(n_ag, 4, p))
    for _ in range(40):
        eta = rng.normal(size=(n_ag, 4))
        j = rng.normal(size=(n_ag, 3, 4))
        th = rng.uniform(-3, 3, size=n_ag)
        jp = np.zeros((n_ag, 2, 4))
        jp[:, 0, 0], jp[:, 1, 0] = np.cos(th), np.sin(th)
        m = np.array([spd(rng, 4) for _ in range(n_ag)])
        x, xd, xdd, h, hd = (rng.normal(size=(n_ag, 3)) for _ in range(5))
        vp, tsm = rng.normal(size=(n_ag, 2)), rng.normal(size=(n_ag, 3))
        ex_team = team.sliding(eta=eta, j=j, x_ma=x, x_ma_d=xd, x_ma_d_dot=xdd, h=h, h_d=hd, dt_s=1e-3)
        tau_team = team.torque(eta=eta, j=j, jp=jp, m_hat=m, m_hat_inv=np.linalg.inv(m), h_d=hd, vp_ref=vp,
                               tau_sm=tsm, regressor=lambda xi, xid: ys * (1.0 + xi.sum(axis=1))[:, None, None],
                               dt_s=1e-3)
        for i, c in enumerate(singles):
            ex = c.sliding(eta=eta[i], j=j[i], x_ma=x[i], x_ma_d=xd[i], x_ma_d_dot=xdd[i], h=h[i], h_d=hd[i], dt_s=1e-3)
            tau = c.torque(eta=eta[i], j=j[i], jp=jp[i], m_hat=m[i], h_d=hd[i], vp_ref=vp[i], tau_sm=tsm[i],
                           regressor=lambda xi, xid, i=i: ys[i] * (1.0 + xi.sum()), dt_s=1e-3)
            np.testing.assert_allclose(ex_team[i], ex, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(tau_team[i], tau, rtol=1e-7, atol=1e-7)
            np.testing.assert_allclose(team.theta_hat[i], c.theta_hat, rtol=1e-9, atol=1e-9)
