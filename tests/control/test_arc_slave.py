"""Slave side of chapter 7: distribution (7.60)/(7.61), object state from the grasp (7.5), the
reference H_r (7.51), the object law (7.51)-(7.58) and the null-space bases."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hapbridge.control.arc.bases import NULL_DIRECTION, NullSpaceBases
from hapbridge.control.arc.distribution import (
    alternating_internal_force,
    internal_force,
    slave_weights,
    squeeze_forces,
    weighted_pseudo_inverse,
)
from hapbridge.control.arc.slave import ObjectARC, ObjectReference, object_state_from_grasps
from hapbridge.control.cooperative import (
    batched_null_space,
    batched_null_space_inertia,
    batched_platform_inverse,
    grasp_matrix,
    inertia_along,
    null_space_inertia_along,
    platform_inverse_rows,
)
from hapbridge.control.graph import graph_from_laplacian
from hapbridge.models.mobile import MobileManipulatorModel, MobileManipulatorParams, TeamModel

DT = 1e-3


def random_grasp(rng, n):
    pts = rng.uniform(-1, 1, (n, 3))
    pts[:, 2] *= 0.2
    return pts - pts.mean(axis=0)


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(2, 5))
def test_distribution_7_60_is_a_weighted_right_inverse_with_internal_forces_in_its_null_space(seed, n):
    """A_s A_s^+ = I, A_s F_int = 0, and the object receives u_S to rounding; A_s^+ u_S is the input
    of least Q-norm among all that produce u_S."""
    rng = np.random.default_rng(seed)
    a = grasp_matrix(random_grasp(rng, n), rng.uniform(-3, 3))
    if np.linalg.matrix_rank(a) < 4:
        return
    q = slave_weights(rng.uniform(0.2, 5.0, n))
    a_pinv = weighted_pseudo_inverse(a, q)
    np.testing.assert_allclose(a @ a_pinv, np.eye(4), atol=1e-10)
    f_int = internal_force(a, a_pinv, rng.normal(size=3 * n) * 50)
    np.testing.assert_allclose(a @ f_int, 0.0, atol=1e-9)
    u = rng.normal(size=4) * 100
    forces = a_pinv @ u + f_int                       # (7.60)
    np.testing.assert_allclose(a @ forces, u, rtol=1e-12, atol=1e-9)
    base = a_pinv @ u
    for _ in range(20):                               # least Q-norm: adding any internal force costs more
        other = base + internal_force(a, a_pinv, rng.normal(size=3 * n))
        assert other @ (q * other) >= base @ (q * base) - 1e-9


def test_unit_weights_give_the_moore_penrose_inverse():
    rng = np.random.default_rng(2)
    a = grasp_matrix(random_grasp(rng, 3))
    np.testing.assert_allclose(weighted_pseudo_inverse(a, np.ones(9)), np.linalg.pinv(a), atol=1e-12)


def test_printed_7_61_cancels_only_for_an_even_number_of_slaves():
    """(7.61) F_int = [A_1^T, -A_2^T, A_3^T, ...] f_d with the thesis' square maps (x_o = x_1 = diag(-1, 1) x_2):
    A_s F_int = sum_i A_i^-T (+-A_i^T f_d) = (1 - 1 + 1 ...) f_d."""
    blocks = [np.eye(2), np.diag([-1.0, 1.0]), np.diag([1.0, -1.0])]
    f_d = np.array([3.0, -2.0])
    a_s = lambda bs: np.hstack([np.linalg.inv(b).T for b in bs])
    np.testing.assert_allclose(a_s(blocks[:2]) @ alternating_internal_force(blocks[:2], f_d), 0.0, atol=1e-12)
    assert np.linalg.norm(a_s(blocks) @ alternating_internal_force(blocks, f_d)) == pytest.approx(np.linalg.norm(f_d))


def test_squeeze_is_inward_and_internal():
    pts = np.array([[0.57735, 0.0, 0.0], [-0.288675, 0.5, 0.0], [-0.288675, -0.5, 0.0]])
    h = squeeze_forces(pts, 10.0).reshape(3, 3)
    np.testing.assert_allclose(np.linalg.norm(h, axis=1), 10.0)
    assert np.all(np.sum(h * pts, axis=1) < 0)
    a = grasp_matrix(pts)
    np.testing.assert_allclose(a @ h.reshape(-1), 0.0, atol=1e-4)     # equilateral (to the 6 digits given): internal already


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**31))
def test_object_state_from_grasps_recovers_a_rigid_pose_and_twist(seed):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-1, 1, (3, 3))
    pose = np.append(rng.uniform(-2, 2, 3), rng.uniform(-3, 3))
    twist = rng.normal(size=4)
    c, s = math.cos(pose[3]), math.sin(pose[3])
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    arms = pts @ rot.T
    ee = pose[:3] + arms
    ee_vel = twist[:3] + np.cross([0.0, 0.0, twist[3]], arms)
    p, w = object_state_from_grasps(ee.tolist(), ee_vel.tolist(), pts.tolist())
    d = (p[3] - pose[3] + math.pi) % (2 * math.pi) - math.pi
    assert abs(d) < 1e-9
    np.testing.assert_allclose(p[:3], pose[:3], atol=1e-9)
    np.testing.assert_allclose(w, twist, atol=1e-8)


def test_sampled_h_r_acceleration_is_biased_and_the_step_mean_is_not():
    """A held input that steps by dr every period: the sampled acceleration of H_r = 1/(tau s + 1)^2
    right after each step is of the order of dr / tau^2 (20 m/s^2 here), where the mean acceleration of
    a ramp is 0. (The velocity sampled at the step carries the staircase's ripple, -0.3 % here.)"""
    tau, rate = 0.005, 0.5                          # ramp 0.5 m/s, steps of dr = 0.5 mm at 1 kHz
    mean, sampled = ObjectReference(tau, DT, 1.0, "step-mean"), ObjectReference(tau, DT, 1.0, "sampled")
    for k in range(200):
        x = [rate * k * DT, 0.0]
        _, v_m, a_m = mean.step(x)
        _, v_s, a_s = sampled.step(x)
    assert v_m[0] == pytest.approx(rate, rel=5e-3) and v_s == v_m
    assert abs(a_m[0]) < 1e-6
    bias = rate * DT / tau ** 2
    assert a_s[0] > 0.5 * bias                      # ~ 14 m/s^2 on a ramp, where the true value is 0


def test_step_mean_acceleration_integrates_to_the_velocity_exactly():
    ref = ObjectReference(0.005, DT, 10.0)
    v_prev, acc_prev = None, None
    for k in range(2000):
        x = [0.01 * math.sin(math.pi * k * DT), 0.02 * math.cos(2 * k * DT)]
        _, v, a = ref.step(x)
        if v_prev is not None:
            np.testing.assert_allclose(v, np.add(v_prev, np.multiply(acc_prev, DT)), atol=1e-12)
        v_prev, acc_prev = v, a


def test_object_law_lyapunov_function_decreases_on_the_combined_dynamics_with_exact_parameters():
    """(7.56)-(7.58) on M_S x_dd + G_S = u_S - F_e (constant M_S, G_S) with exact theta_o, no
    adaptation: V = 1/2 s^T M_S s never grows, beyond O(dt) at the start."""
    m_s, g_s = np.array([12.0, 17.0]), np.array([0.0, 93.0])
    law = ObjectARC([50, 150], [250, 375], [*m_s, *g_s], [1, 1, -50, 0], [100, 100, 50, 300], [0.0] * 4, 100.0, 250.0)
    ref = ObjectReference(0.005, DT, 10.0)
    x, v = np.array([0.01, -0.02]), np.zeros(2)
    vs = []
    for k in range(2000):
        t = k * DT
        xd, vd, ad = ref.step([0.003 * math.sin(math.pi * t), 0.015 * math.sin(math.pi * t)])
        fe = [50 * v[0] + 50 * x[0], -30 * v[1] + 10 * x[1]]
        u = np.array(law.step(x.tolist(), v.tolist(), xd, vd, ad, fe, DT))
        s = np.array(law.s)
        vs.append(0.5 * s @ (m_s * s))
        acc = (u - fe - g_s) / m_s
        v = v + DT * acc
        x = x + DT * v
    vs = np.array(vs)
    assert vs[-1] < 1e-4 * vs[0]
    growth = np.diff(vs)
    above = vs[:-1] > 1e-4 * vs[0]
    assert np.all(growth[above] <= 2e-3 * vs[:-1][above])


def test_object_law_adaptation_finds_mass_and_weight():
    """Theta_o moves to [M_S, G_S] on the same plant under persistent excitation (the sign of (7.53))."""
    m_s, g_s = np.array([12.0, 17.0]), np.array([0.0, 93.0])
    law = ObjectARC([50, 150], [250, 375], [5, 5, 0, 49], [1, 1, -50, 0], [100, 100, 50, 300], [20, 20, 200, 200],
                    100.0, 250.0)
    ref = ObjectReference(0.005, DT, 10.0)
    x, v = np.zeros(2), np.zeros(2)
    for k in range(20000):
        t = k * DT
        xd, vd, ad = ref.step([0.015 * math.sin(math.pi * t) + 0.005 * math.sin(3.3 * t),
                               0.015 * math.sin(math.pi * t) + 0.005 * math.sin(4.7 * t)])
        u = np.array(law.step(x.tolist(), v.tolist(), xd, vd, ad, [0.0, 0.0], DT))
        v = v + DT * (u - g_s) / m_s
        x = x + DT * v
    m_err = np.abs(np.array(law.theta[:2]) - m_s)
    assert np.all(m_err < 0.5 * np.abs(np.array([5.0, 5.0]) - m_s))   # the masses are found (slowly) ...
    assert law.theta[3] == pytest.approx(93.0, rel=0.01)                # ... the weight quickly
    assert law.theta[2] == pytest.approx(0.0, abs=0.5)


def test_null_space_bases_do_not_accelerate_the_end_effectors():
    """J M_hat^-1 tau_N = 0: the platform torques act in the dynamically consistent null space (6.39),
    both through the closed form for d = [0, 1, -1, 0] and the general projector."""
    params = MobileManipulatorParams.table_6_1()
    team, model = TeamModel(params, 3), MobileManipulatorModel(params)
    graph = graph_from_laplacian([[1, 0, -1], [-1, 1, 0], [0, -1, 1]], delay_s=0.2)
    bases = NullSpaceBases(graph, DT, 10.0, 14.0, 1.0)
    rng = np.random.default_rng(4)
    for _ in range(10):
        q = np.column_stack((rng.uniform(-2, 2, (3, 2)), rng.uniform(-3, 3, 2 * 3).reshape(3, 2),
                             rng.uniform(-0.8, 0.8, 3)))
        eta = rng.normal(size=(3, 4))
        _, j, jp = team.kinematics(q)
        m = np.array([model.H(qi).T @ model.mass_matrix(qi) @ model.H(qi) for qi in q])
        bases.set_inertia(m, np.linalg.inv(m), j)
        tau = bases.torque(eta=eta, j=j, jp=jp, xp_m=q[:, :2], xp_d_m=q[:, :2] + 0.1, xp_d_mps=np.array([0.1, 0.0]))
        acc = np.matmul(j, np.linalg.solve(m, tau[:, :, None]))[:, :, 0]
        np.testing.assert_allclose(acc, 0.0, atol=1e-9 * np.abs(tau).max())
        _, n_proj = batched_null_space(j, np.linalg.inv(m))
        np.testing.assert_allclose(null_space_inertia_along(inertia_along(m, NULL_DIRECTION), eta),
                                   batched_null_space_inertia(n_proj, m, eta), atol=1e-10)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31))
def test_platform_inverse_on_floats_is_the_batched_one_exactly(seed):
    rng = np.random.default_rng(seed)
    jp, vp = rng.normal(size=(3, 2, 4)), rng.normal(size=(3, 2))
    assert np.array_equal(np.array(platform_inverse_rows(jp.tolist(), vp.tolist())), batched_platform_inverse(jp, vp))


def test_team_inertia_estimate_is_each_robots_h_t_m_h_exactly():
    """SlaveTeamARC's stacked inertia estimate gives, robot by robot, the floats of
    ``H.T @ M @ H`` of that robot's own model (mass_matrix mirrors only where crba needs it)."""
    from hapbridge.bridge.config import load_site_config
    from hapbridge.bridge.launch import CONFIG_DIR
    from hapbridge.control.arc import settings as arc_settings

    cfg = load_site_config(CONFIG_DIR / "arc_slave.toml", overrides={"out_dir": "/tmp/hb-test-unused"})
    c = cfg.controller
    laws = arc_settings.make_team_laws(estimator=c.estimator, slave=c.slave, bases=c.bases, k_m=c.k_m,
                                       team=cfg.plant.team, dt_s=cfg.loop.dt_s)
    rng = np.random.default_rng(5)
    for _ in range(200):
        q = rng.uniform(-3.0, 3.0, (laws.n, 5))
        q.flags.writeable = False
        _, j, _ = laws.team_model.kinematics(q)
        laws._update_inertia(q, j)
        for i, model in enumerate(laws.m_hat_models):
            h = model.H(q[i])
            m = model.mass_matrix(q[i])
            assert np.array_equal(m, m.T)
            assert np.array_equal(laws.m_hat[i], h.T @ m @ h)
        assert np.array_equal(laws.m_hat_inv, np.linalg.inv(laws.m_hat))
