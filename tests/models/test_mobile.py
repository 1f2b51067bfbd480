"""The Pinocchio mobile-manipulator model against closed forms and the
identities of chapter 4: (4.24)-(4.30) and appendix A (corrected, see
docs/mobile_model.md)."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hapbridge.errors import ConfigError
from hapbridge.models.mobile import MobileManipulatorModel, MobileManipulatorParams

P51 = MobileManipulatorParams.table_5_1()
P61 = MobileManipulatorParams.table_6_1()
MODELS = {"5.1": MobileManipulatorModel(P51), "6.1": MobileManipulatorModel(P61)}
angle = st.floats(-math.pi, math.pi)
rate = st.floats(-2.0, 2.0)


def _state(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    q = np.concatenate([rng.uniform(-2, 2, 2), rng.uniform(-math.pi, math.pi, 3)])
    return q, rng.uniform(-1.5, 1.5, 4), rng.uniform(-3, 3, 4)


@pytest.fixture(params=sorted(MODELS))
def model(request) -> MobileManipulatorModel:
    return MODELS[request.param]


@settings(max_examples=40, deadline=None)
@given(th_b=angle, th1=angle, th2=angle, x=st.floats(-5, 5), y=st.floats(-5, 5))
def test_mass_matrix_matches_appendix_entries_in_our_convention(th_b, th1, th2, x, y):
    """(A.8) entries with theta_2 measured from the horizontal (A.3) and the
    appendix' typos fixed: M_25 gets its sin(theta_2), M_55 = I_2 + m_2 L_2^2."""
    p = P61
    m = MODELS["6.1"].mass_matrix([x, y, th_b, th1, th2])
    mb, m1, m2 = p.platform_mass_kg, p.link1_mass_kg, p.link2_mass_kg
    ib, i1, i2, l2c = p.platform_inertia_kgm2, p.link1_inertia_kgm2, p.link2_inertia_kgm2, p.lc2_m
    psi = th_b + th1
    c2, s2 = math.cos(th2), math.sin(th2)
    expected = {
        (0, 0): mb + m1 + m2, (1, 1): mb + m1 + m2, (0, 1): 0.0,
        (0, 2): -m2 * l2c * c2 * math.sin(psi), (0, 3): -m2 * l2c * c2 * math.sin(psi),
        (0, 4): -m2 * l2c * s2 * math.cos(psi),
        (1, 2): m2 * l2c * c2 * math.cos(psi), (1, 3): m2 * l2c * c2 * math.cos(psi),
        (1, 4): -m2 * l2c * s2 * math.sin(psi),
        (2, 2): ib + i1 + i2 + m2 * l2c**2 * c2**2, (2, 3): i1 + i2 + m2 * l2c**2 * c2**2,
        (3, 3): i1 + i2 + m2 * l2c**2 * c2**2, (2, 4): 0.0, (3, 4): 0.0,
        (4, 4): i2 + m2 * l2c**2,
    }
    for (i, j), value in expected.items():
        assert m[i, j] == pytest.approx(value, abs=1e-12), (i, j)
        assert m[j, i] == pytest.approx(value, abs=1e-12), (j, i)
    g = MODELS["6.1"].gravity([x, y, th_b, th1, th2])
    np.testing.assert_allclose(g, [0, 0, 0, 0, m2 * p.gravity_mps2 * l2c * c2], atol=1e-12)


def test_end_effector_and_task_jacobian_match_thesis_kinematics(model):
    """(4.3)-(4.5) after converting theta_2: ours = -theta_2(4.3) - pi/2."""
    rng = np.random.default_rng(1)
    l1, l2 = model.params.link1_length_m, model.params.link2_length_m
    for _ in range(20):
        q, eta, _ = _state(rng)
        x, y, tb, t1, t2 = q
        t2t = -t2 - math.pi / 2          # the thesis' (4.3) angle
        psi = tb + t1
        np.testing.assert_allclose(model.ee_position(q), [x - l2 * math.sin(t2t) * math.cos(psi),
                                                          y - l2 * math.sin(t2t) * math.sin(psi),
                                                          l1 - l2 * math.cos(t2t)], atol=1e-12)
        v, w, t1d, t2d = eta
        t2dt = -t2d
        s, c = math.sin(t2t), math.cos(t2t)
        expected = [v * math.cos(tb), v * math.sin(tb),  # (4.5)
                    v * math.cos(tb) + l2 * s * math.sin(psi) * (w + t1d) - l2 * c * math.cos(psi) * t2dt,
                    v * math.sin(tb) - l2 * s * math.cos(psi) * (w + t1d) - l2 * c * math.sin(psi) * t2dt,
                    l2 * s * t2dt]
        np.testing.assert_allclose(model.task_jacobian(q) @ eta, expected, atol=1e-12)


def test_constraint_basis_and_input_map(model):
    rng = np.random.default_rng(2)
    r, d = model.params.wheel_radius_m, model.params.half_track_m
    for _ in range(10):
        q, eta, _ = _state(rng)
        h = model.H(q)
        np.testing.assert_allclose(model.A(q) @ h, 0.0, atol=1e-15)          # (4.18)
        assert np.linalg.matrix_rank(h) == 4
        qd = h @ eta
        assert qd[0] * math.sin(q[2]) - qd[1] * math.cos(q[2]) == pytest.approx(0.0, abs=1e-15)  # (4.13)
        np.testing.assert_allclose(h.T @ model.input_matrix(q), model.E_bar(), atol=1e-15)
        # (4.23): wheel rates -> (v, omega)
        wheels = np.array([1.3, -0.4, 0.2, 0.1])
        v_w = model.wheel_to_eta() @ wheels
        assert v_w[0] == pytest.approx(r * (wheels[0] + wheels[1]) / 2)
        assert v_w[1] == pytest.approx(r * (wheels[0] - wheels[1]) / (2 * d))
        # power balance: tau . wheel_rates == tau_bar . eta
        tau = rng.normal(size=4)
        assert tau @ wheels == pytest.approx((model.E_bar() @ tau) @ v_w, rel=1e-12)
        # H_dot by finite differences along q_dot = H eta
        eps = 1e-6
        fd = (model.H(q + eps * qd) - model.H(q - eps * qd)) / (2 * eps)
        np.testing.assert_allclose(model.H_dot(q, eta), fd, atol=1e-8)


def test_mass_matrix_spd_and_coriolis_skew(model):
    """Property 1 and M_dot - 2C skew-symmetric (full and reduced (4.29)),
    M_dot by central differences along the motion."""
    rng = np.random.default_rng(3)
    eps = 1e-6
    for _ in range(15):
        q, eta, _ = _state(rng)
        m = model.mass_matrix(q)
        np.testing.assert_allclose(m, m.T, atol=1e-14)
        assert np.min(np.linalg.eigvalsh(m)) > 0
        qd = rng.normal(size=5)
        mdot = (model.mass_matrix(q + eps * qd) - model.mass_matrix(q - eps * qd)) / (2 * eps)
        s = mdot - 2 * model.coriolis_matrix(q, qd)
        np.testing.assert_allclose(s + s.T, 0.0, atol=1e-7)
        # reduced: q moves along H eta
        qd = model.H(q) @ eta
        red = model.reduced(q, eta)
        assert np.min(np.linalg.eigvalsh(red.M_bar)) > 0
        mb = lambda qq: model.H(qq).T @ model.mass_matrix(qq) @ model.H(qq)  # noqa: E731
        mbdot = (mb(q + eps * qd) - mb(q - eps * qd)) / (2 * eps)
        s = mbdot - 2 * red.C_bar
        np.testing.assert_allclose(s + s.T, 0.0, atol=1e-7)


def test_reduced_dynamics_and_regressor_reproduce_rnea(model):
    """(4.24)-(4.26) and (4.30): H^T rnea(q, H eta, H eta_dot + H_dot eta) equals
    M_bar eta_dot + C_bar eta + G_bar equals Y_bar p."""
    rng = np.random.default_rng(4)
    p = model.parameters()
    assert p.shape == (model.n_params,)
    for _ in range(15):
        q, eta, eta_dot = _state(rng)
        h, hd = model.H(q), model.H_dot(q, eta)
        tau_full = pin.rnea(model.pin_model, model.pin_data, q, h @ eta, h @ eta_dot + hd @ eta)
        red = model.reduced(q, eta)
        lhs = red.M_bar @ eta_dot + red.C_bar @ eta + red.G_bar
        np.testing.assert_allclose(h.T @ tau_full, lhs, atol=1e-10)
        np.testing.assert_allclose(model.regressor(q, eta, eta_dot) @ p, lhs, atol=1e-10)
        np.testing.assert_allclose(model.reduced_bias(q, eta), red.C_bar @ eta + red.G_bar, atol=1e-10)
        np.testing.assert_allclose(red.M_bar, h.T @ model.mass_matrix(q) @ h, atol=1e-12)
        # forward dynamics inverts the reduced dynamics
        tau = rng.normal(size=4) * 10
        ed = model.forward_dynamics(q, eta, tau)
        np.testing.assert_allclose(red.M_bar @ ed + red.C_bar @ eta + red.G_bar, red.E_bar @ tau, atol=1e-9)
    # p changes with the inertias: a heavier link 2 changes p and the dynamics
    heavier = MobileManipulatorModel(MobileManipulatorParams(link2_mass_kg=6.0))
    assert not np.allclose(heavier.parameters(), MODELS["5.1"].parameters())


def test_jdot_eta_matches_finite_difference(model):
    rng = np.random.default_rng(5)
    eps = 1e-6
    for _ in range(10):
        q, eta, _ = _state(rng)
        qd = model.H(q) @ eta
        fd = (model.task_jacobian(q + eps * qd) @ eta - model.task_jacobian(q - eps * qd) @ eta) / (2 * eps)
        np.testing.assert_allclose(model.task_jdot_eta(q, eta), fd, atol=1e-7)
        np.testing.assert_allclose(model.ee_jdot_eta(q, eta), fd[2:], atol=1e-7)
        np.testing.assert_allclose(model.platform_jacobian_eta(q) @ eta, qd[:2], atol=1e-15)
        j = model.ee_jacobian(q)
        fdj = np.column_stack([(model.ee_position(q + eps * e) - model.ee_position(q - eps * e)) / (2 * eps)
                               for e in np.eye(5)])
        np.testing.assert_allclose(j, fdj, atol=1e-8)


@pytest.mark.parametrize("key,value", [("platform_mass_kg", 0.0), ("link2_length_m", -1.0),
                                       ("link1_inertia_kgm2", -0.1), ("half_track_m", float("nan")),
                                       ("wheel_radius_m", "0.5"), ("link2_com_m", 5.0)])
def test_bad_parameters_name_key_and_rule(key, value):
    with pytest.raises(ConfigError) as err:
        MobileManipulatorParams(**{key: value})
    assert err.value.key == key
    assert err.value.rule


def test_wrong_shapes_are_refused():
    with pytest.raises(ValueError, match="q must have shape"):
        MODELS["5.1"].mass_matrix([0.0, 0.0, 0.0])


def test_terms_agree_with_the_single_purpose_methods(model):
    rng = np.random.default_rng(6)
    for _ in range(10):
        q, eta, _ = _state(rng)
        t = model.terms(q, eta)
        red = model.reduced(q, eta)
        np.testing.assert_allclose(t.M_bar, red.M_bar, atol=1e-12)
        np.testing.assert_allclose(t.bias, red.C_bar @ eta + red.G_bar, atol=1e-10)
        np.testing.assert_allclose(t.G_bar, red.G_bar, atol=1e-12)
        np.testing.assert_allclose(t.ee_pos, model.ee_position(q), atol=1e-12)
        np.testing.assert_allclose(t.task_jacobian, model.task_jacobian(q), atol=1e-12)
        np.testing.assert_allclose(t.task_jdot_eta, model.task_jdot_eta(q, eta), atol=1e-12)
        np.testing.assert_allclose(t.H, model.H(q), atol=0)


def test_closed_form_ee_kinematics_equal_pinocchio():
    """ee_kinematics (A.3), the one closed form the simulator and TeamModel share, for
    robots of two geometries at once: position, J_eta, H entries, velocity, classical
    acceleration J_eta_dot eta and the base rows of H_dot eta, against each robot's
    Pinocchio model."""
    from hapbridge.models.mobile import ee_kinematics

    models = [MODELS["5.1"], MODELS["6.1"], MODELS["5.1"]]
    geometry = [(m.params.link1_length_m, m.params.link2_length_m) for m in models]
    rng = np.random.default_rng(5)
    for _ in range(20):
        states = [_state(rng) for _ in models]
        q = np.concatenate([s[0] for s in states])
        eta = np.concatenate([s[1] for s in states])
        ee, j_eta, cs, vel, acc, base_acc = ee_kinematics(geometry, q.tolist(), eta.tolist())
        assert (len(ee), len(j_eta), len(cs), len(vel), len(acc), len(base_acc)) == (9, 27, 6, 9, 9, 6)
        for i, (m, (qi, ei, _)) in enumerate(zip(models, states)):
            jq = m.ee_jacobian_eta(qi)
            np.testing.assert_allclose(ee[3 * i:3 * i + 3], m.ee_position(qi), atol=1e-12)
            np.testing.assert_allclose(j_eta[9 * i:9 * i + 9], np.concatenate([jq[:2].ravel(), jq[2, 3:]]), atol=1e-12)
            np.testing.assert_allclose(jq[2, :3], 0.0, atol=1e-12)     # the entries left out are zero
            np.testing.assert_allclose(cs[2 * i:2 * i + 2], m.H(qi)[:2, 0], atol=0)
            np.testing.assert_allclose(vel[3 * i:3 * i + 3], jq @ ei, atol=1e-12)
            np.testing.assert_allclose(acc[3 * i:3 * i + 3], m.ee_jdot_eta(qi, ei), atol=1e-11)
            np.testing.assert_allclose(base_acc[2 * i:2 * i + 2], m.task_jdot_eta(qi, ei)[:2], atol=1e-12)
        # without eta: the same positions and Jacobians, no rates
        ee0, j0, cs0, vel0, acc0, base0 = ee_kinematics(geometry, q.tolist())
        assert (ee0, j0, cs0) == (ee, j_eta, cs) and vel0 == acc0 == base0 == []


@pytest.mark.parametrize("table", sorted(MODELS))
def test_team_model_equals_each_robots_model(table):
    """TeamModel (closed-form kinematics, one regressor call for N robots) gives each
    robot's MobileManipulatorModel values: EE position, J_eta, J_p, Y_bar (4.30)."""
    from hapbridge.models.mobile import TeamModel

    single = MODELS[table]
    team = TeamModel(single.params, 3)
    rng = np.random.default_rng(11)
    for _ in range(20):
        states = [_state(rng) for _ in range(3)]
        q = np.array([s[0] for s in states])
        eta = np.array([s[1] for s in states])
        eta_dot = np.array([s[2] for s in states])
        x, j, jp = team.kinematics(q)
        y = team.regressor(q, eta, eta_dot)
        assert y.shape == (3, 4, single.n_params)
        for i in range(3):
            np.testing.assert_allclose(x[i], single.ee_position(q[i]), atol=1e-12)
            np.testing.assert_allclose(j[i], single.ee_jacobian_eta(q[i]), atol=1e-12)
            np.testing.assert_allclose(jp[i], single.platform_jacobian_eta(q[i]), atol=1e-12)
            np.testing.assert_allclose(y[i], single.regressor(q[i], eta[i], eta_dot[i]), atol=1e-10)


def test_team_model_refuses_a_bad_robot_count():
    from hapbridge.models.mobile import TeamModel

    for bad in (0, -1, 2.0, True):
        with pytest.raises(ConfigError, match="n_robots"):
            TeamModel(P61, bad)
