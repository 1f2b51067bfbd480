"""The constrained multi-robot simulator: constraints hold, forces balance the
object, the passive system conserves energy, runs are deterministic, bad input
is refused."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hapbridge.errors import ConfigError, DeviceCommandError
from hapbridge.models.mobile import MobileManipulatorModel, MobileManipulatorParams
from hapbridge.sim_devices.mobile import MobileSim, ObjectSetup, RobotSetup, WallContact

P = MobileManipulatorParams.table_6_1()
Q0 = [[-1.2, 0.0, 0.0, 0.0, 0.2], [1.0, 1.2, math.pi, 0.3, 0.1], [1.0, -1.2, math.pi / 2, 0.5, 0.3]]
ETA0 = [[0.3, 0.1, 0.2, -0.1], [0.1, -0.2, 0.1, 0.2], [0.2, 0.1, -0.2, 0.0]]


def team(n: int = 3, params: MobileManipulatorParams = P, with_object: bool = True, moving: bool = True, **kw) -> MobileSim:
    robots = [RobotSetup(params, Q0[i], ETA0[i] if moving else (0, 0, 0, 0)) for i in range(n)]
    obj = None
    if with_object:
        model = MobileManipulatorModel(params)
        c = np.mean([model.ee_position(q) for q in Q0[:n]], axis=0)
        obj = ObjectSetup(20.0, 4.0, [c[0], c[1], c[2], 0.3])
    return MobileSim(robots, obj, **kw)


def torques(t_s: float, n: int) -> np.ndarray:
    """Smooth, varied inputs (N m): wheels drive and turn, arms hold roughly against gravity."""
    out = np.empty((n, 4))
    for i in range(n):
        out[i] = [8 * math.sin(1.3 * t_s + i), 6 * math.cos(0.9 * t_s + 2 * i),
                  3 * math.sin(2.1 * t_s + i), 40 + 10 * math.sin(1.7 * t_s)]
    return out


def test_nonholonomic_constraint_holds_along_trajectories():
    sim = team(3)
    qs = [sim.output().q.copy()]
    for k in range(1500):
        out = sim.step(torques(k * sim.dt_s, 3))
        qs.append(out.q.copy())
        assert np.max(np.abs(out.nonholonomic_violation_mps)) < 1e-9
    qs = np.array(qs)                        # (K, N, 5)
    dq = np.diff(qs, axis=0) / sim.dt_s
    th_mid = 0.5 * (qs[1:, :, 2] + qs[:-1, :, 2])
    lateral = dq[..., 0] * np.sin(th_mid) - dq[..., 1] * np.cos(th_mid)
    forward = dq[..., 0] * np.cos(th_mid) + dq[..., 1] * np.sin(th_mid)
    assert np.max(np.abs(forward)) > 0.05    # the bases really moved
    assert np.max(np.abs(lateral)) < 1e-9


def test_free_robot_matches_the_controllers_model():
    """One robot without object: the simulator's eta_dot equals the reduced
    forward dynamics of control.mobile_model (a separate Pinocchio model)."""
    model = MobileManipulatorModel(P)
    sim = MobileSim([RobotSetup(P, Q0[0], ETA0[0])])
    for k in range(50):
        q, eta = sim.output().q[0].copy(), sim.output().eta[0].copy()
        tau = torques(k * sim.dt_s, 1)
        out = sim.step(tau)
        np.testing.assert_allclose(out.eta_dot[0], model.forward_dynamics(q, eta, tau[0]), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(out.eta[0], eta + sim.dt_s * out.eta_dot[0], atol=1e-12)
        np.testing.assert_allclose(out.ee_pos_m[0], model.ee_position(out.q[0]), atol=1e-12)
        np.testing.assert_allclose(out.ee_vel_mps[0], model.ee_jacobian_eta(out.q[0]) @ out.eta[0], atol=1e-12)
    assert out.grasp_force_n.shape == (1, 3) and not np.any(out.grasp_force_n)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_object_dynamics_balanced_by_grasp_forces(n):
    """m_o a = sum f_i + m_o g + f_ext and I_o psi_dd = sum (r_i x f_i)_z + m_z,
    with r_i from the object pose and grasp points (closed form, not the
    simulator's grasp matrix)."""
    z0 = team(n).output().object_pose[2]
    floor = WallContact([0, 0, -1], -(z0 - 0.02), 5000.0, 50.0)   # a floor 2 cm below the object
    sim = team(n, environment=floor)
    g = sim.gravity_mps2
    prev = sim.output()
    pushed = False
    for k in range(1200):
        ext = [0.0, 5.0 * math.sin(k * 1e-2), 0.0, 1.0]
        out = sim.step(torques(k * sim.dt_s, n), external_wrench=ext)
        f = out.grasp_force_n
        c, s = math.cos(prev.object_pose[3]), math.sin(prev.object_pose[3])
        r = sim.grasp_points_m @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
        wrench = out.object_external_wrench
        pushed |= wrench[2] > 1.0
        m_o, i_o = sim.object_mass_kg, sim.object_inertia_kgm2
        np.testing.assert_allclose(m_o * out.object_accel[:3], f.sum(axis=0) + [0, 0, -m_o * g] + wrench[:3],
                                   atol=1e-6 * (1 + np.abs(f).sum()))
        moment = float(np.sum(r[:, 0] * f[:, 1] - r[:, 1] * f[:, 0]))
        assert i_o * out.object_accel[3] == pytest.approx(moment + wrench[3], abs=1e-6 * (1 + np.abs(f).sum()))
        np.testing.assert_allclose(out.ee_force_n, -f)
        # the internal part is invisible to the object: G h_int = 0, and G h is the object's net wrench
        gm = out.grasp_matrix
        np.testing.assert_allclose(gm @ out.internal_force_n, 0.0, atol=1e-6 * (1 + np.abs(f).sum()))
        if n == 1:
            assert not np.any(out.internal_force_n)
        assert out.grasp_drift_max_m < 1e-5
        prev = out
    assert np.max(np.abs(f)) > 1.0                # the grasps really carry load
    assert pushed, "the object should have landed on the floor"


def test_passive_energy_is_conserved_without_gravity():
    sim = team(3, params=MobileManipulatorParams.table_6_1(gravity_mps2=0.0))
    e0 = sum(sim.energy())
    assert e0 > 1.0
    worst = 0.0
    for _ in range(3000):                        # 3 s
        out = sim.step(np.zeros((3, 4)))
        worst = max(worst, abs(sum(sim.energy()) - e0))
    assert worst < 5e-6 * e0                     # measured 7e-7 relative
    assert out.grasp_drift_max_m < 1e-8


def test_passive_energy_with_gravity_drifts_first_order():
    """Free fall of the held object (arms collapse): kinetic + potential stays
    within 2 % of the energy exchanged, and 4 sub-steps shrink the drift ~4x."""
    drifts = []
    for sub in (1, 4):
        sim = team(3, substeps=sub)
        k0, p0 = sim.energy()
        worst, kmax = 0.0, 0.0
        for _ in range(2000):
            sim.step(np.zeros((3, 4)))
            k, p = sim.energy()
            worst, kmax = max(worst, abs(k + p - k0 - p0)), max(kmax, k)
        assert kmax > 100.0                      # a lot of potential energy was converted
        assert worst < 0.01 * kmax               # measured 0.33 % (1 sub-step)
        drifts.append(worst)
    assert drifts[1] < 0.4 * drifts[0]


def test_initial_grasp_error_is_corrected():
    """Explicit grasp points 0.5 mm off: the drift correction removes the
    error geometrically, phi_next ~ (1 - beta) phi."""
    base = team(2, moving=False)
    pts = base.grasp_points_m + np.array([[0.0005, 0.0, 0.0], [0.0, -0.0003, 0.0002]])
    model = MobileManipulatorModel(P)
    c = np.mean([model.ee_position(q) for q in Q0[:2]], axis=0)
    sim = MobileSim([RobotSetup(P, Q0[i]) for i in range(2)], ObjectSetup(20.0, 4.0, [c[0], c[1], c[2], 0.3], pts),
                    drift_beta=0.3)
    d0 = sim.output().grasp_drift_max_m
    assert d0 == pytest.approx(5e-4, rel=1e-6)
    drift = [sim.step(np.zeros((2, 4))).grasp_drift_max_m for _ in range(60)]
    assert drift[0] < 0.75 * d0 and drift[9] < 0.06 * d0   # (0.7)^10 = 0.028
    assert drift[-1] < 1e-7


def test_same_inputs_same_outputs():
    runs = []
    for _ in range(2):
        sim = team(3)
        outs = [sim.step(torques(k * 1e-3, 3)) for k in range(300)]
        runs.append((np.array([o.q for o in outs]), np.array([o.grasp_force_n for o in outs])))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])


def test_sensors_show_encoders_and_wrist_force_only():
    sim = team(2)
    out = sim.step(torques(0.0, 2))
    sens = sim.sensors()
    assert len(sens) == 2
    for i, s in enumerate(sens):
        r, d = P.wheel_radius_m, P.half_track_m
        assert r * (s.wheel_rates_rps[0] + s.wheel_rates_rps[1]) / 2 == pytest.approx(s.eta[0])
        assert r * (s.wheel_rates_rps[0] - s.wheel_rates_rps[1]) / (2 * d) == pytest.approx(s.eta[1])
        np.testing.assert_array_equal(s.base_pose, out.q[i, :3])
        np.testing.assert_array_equal(s.arm_q, out.q[i, 3:])
        np.testing.assert_array_equal(s.ee_force_n, out.ee_force_n[i])
        assert s.t_s == out.t_s
        assert not hasattr(s, "object_pose")
        with pytest.raises(ValueError):        # read-only: a controller cannot alter the simulator's record
            s.q[0] = 1.0
    with pytest.raises(ValueError):
        out.eta[0, 0] = 1.0
    # the next step gives new readings, the old output is untouched
    q_before = out.q.copy()
    sim.step(torques(1e-3, 2))
    np.testing.assert_array_equal(out.q, q_before)
    assert sim.sensors()[0].t_s == pytest.approx(2e-3)


def test_initial_velocity_is_projected_onto_the_grasps():
    sim = team(3)
    out = sim.output()
    model = MobileManipulatorModel(P)
    # after projection every end-effector moves with its grasp point (rigid object motion)
    v_o, psid = out.object_twist[:3], out.object_twist[3]
    for i in range(3):
        r = out.ee_pos_m[i] - out.object_pose[:3]
        expected = v_o + psid * np.array([-r[1], r[0], 0.0])
        np.testing.assert_allclose(model.ee_jacobian_eta(out.q[i]) @ out.eta[i], expected, atol=1e-9)
    assert np.linalg.norm(out.eta) > 0.05


def test_bad_commands_leave_the_state_alone():
    sim = team(2)
    before = sim.output().q.copy()
    with pytest.raises(DeviceCommandError):
        sim.step([[0, 0, 0, float("nan")], [0, 0, 0, 0]])
    with pytest.raises(DeviceCommandError):
        sim.step(np.zeros((3, 4)))
    with pytest.raises(DeviceCommandError):
        sim.step(np.zeros((2, 4)), external_wrench=[0, 0, float("inf"), 0])
    np.testing.assert_array_equal(sim.output().q, before)
    assert sim.t_s == 0.0


@pytest.mark.parametrize("make,key", [
    (lambda: MobileSim([]), "robots"),
    (lambda: MobileSim([RobotSetup(P, [0, 0, 0])]), "robots[0].q0"),
    (lambda: MobileSim([RobotSetup(P, Q0[0])], ObjectSetup(0.0, 1.0, [0, 0, 1, 0])), "object.mass_kg"),
    (lambda: MobileSim([RobotSetup(P, Q0[0])], ObjectSetup(1.0, 1.0, [0, 0, 1, 0], [[0.0, 0.0, 0.0]])),
     "object.grasp_points_m[0]"),
    (lambda: MobileSim([RobotSetup(P, Q0[0])], dt_s=0.0), "dt_s"),
    (lambda: MobileSim([RobotSetup(P, Q0[0])], substeps=0), "substeps"),
    (lambda: MobileSim([RobotSetup(P, Q0[0]), RobotSetup(MobileManipulatorParams(gravity_mps2=9.81), Q0[1])]),
     "robots[1].params.gravity_mps2"),
])
def test_bad_setups_name_the_key(make, key):
    with pytest.raises(ConfigError) as err:
        make()
    assert err.value.key == key


def test_wall_contact_closed_form():
    wall = WallContact([0, 2, 0], 1.0, 1000.0, 20.0)
    np.testing.assert_array_equal(wall.wrench(np.array([0, 0.9, 0, 0]), np.array([0, 1.0, 0, 0])), 0.0)
    w = wall.wrench(np.array([0, 1.01, 0, 0]), np.array([0, 0.2, 0, 0]))
    np.testing.assert_allclose(w, [0, -(1000 * 0.01 + 20 * 0.2), 0, 0])
    # moving out fast: the damper would pull, the wall does not
    np.testing.assert_array_equal(wall.wrench(np.array([0, 1.01, 0, 0]), np.array([0, -5.0, 0, 0])), 0.0)
    assert wall.potential_energy_j(np.array([0, 1.01, 0, 0])) == pytest.approx(0.5 * 1000 * 1e-4)
    with pytest.raises(ConfigError):
        WallContact([0, 0, 0], 0.0, 1.0)
    with pytest.raises(ConfigError):
        WallContact([1, 0, 0], 0.0, -1.0)


def test_grasp_kinematics_match_pinocchio_frames():
    """The step's closed-form grasp points agree with Pinocchio frames fixed on the object."""
    import pinocchio as pin

    sim = team(3)
    for k in range(200):
        out = sim.step(torques(k * 1e-3, 3))
    data = sim.model.createData()
    h = sim._update_H(sim.q)
    pin.forwardKinematics(sim.model, data, sim.q, h @ sim.nu)
    pin.updateFramePlacements(sim.model, data)
    for i in range(3):
        ee = sim.model.getFrameId(f"r{i}_ee")
        gf = sim.grasp_frames[i]
        np.testing.assert_allclose(out.grasp_residual_m[i], data.oMf[ee].translation - data.oMf[gf].translation,
                                   atol=1e-12)
        np.testing.assert_allclose(out.grasp_arm_m[i], data.oMf[gf].translation - out.object_pose[:3], atol=1e-12)
        np.testing.assert_allclose(out.ee_vel_mps[i], pin.getFrameVelocity(sim.model, data, ee, pin.LOCAL_WORLD_ALIGNED).linear,
                                   atol=1e-12)


def test_end_effectors_move_with_their_grasp_points_to_first_order():
    """The end-of-step velocity mismatch of a grasp is O(dt) (the scheme aims the
    constraint at mid-step): small, and it shrinks with sub-steps."""
    mismatch = []
    for sub in (1, 4):
        sim = team(3, substeps=sub)
        worst = 0.0
        for k in range(300):
            out = sim.step(torques(k * 1e-3, 3))
            r = out.grasp_arm_m
            v_grasp = out.object_twist[:3] + out.object_twist[3] * np.column_stack([-r[:, 1], r[:, 0], 0 * r[:, 0]])
            worst = max(worst, float(np.max(np.abs(out.ee_vel_mps - v_grasp))))
        mismatch.append(worst)
    assert mismatch[0] < 5e-3                    # m/s (measured 1.2e-3), end-effector speeds up to 1.8 m/s
    assert mismatch[1] < 0.4 * mismatch[0]


def test_energy_with_an_elastic_floor_is_conserved():
    """The object falls onto a spring floor (no damping): kinetic + gravity +
    spring energy stays put while energy moves between them."""
    z0 = team(3).output().object_pose[2]
    floor = WallContact([0, 0, -1], -(z0 - 0.3), 20000.0, 0.0)
    sim = team(3, environment=floor)
    e0 = sum(sim.energy())
    worst, spring_max = 0.0, 0.0
    for _ in range(2000):
        out = sim.step(np.zeros((3, 4)))
        spring_max = max(spring_max, floor.potential_energy_j(out.object_pose))
        worst = max(worst, abs(sum(sim.energy()) - e0))
    assert spring_max > 10.0                    # the floor really was compressed
    assert worst < 0.01 * spring_max + 0.005 * e0


def test_discrete_drift_correction_beats_classical_baumgarte():
    drift = {}
    for name, kw in (("discrete", {}), ("baumgarte", {"baumgarte_omega_rps": 50.0})):
        sim = team(3, **kw)
        drift[name] = max(sim.step(np.zeros((3, 4))).grasp_drift_max_m for _ in range(800))
    assert drift["baumgarte"] > 1e-4           # O(dt gamma / w): a visible drift
    assert drift["discrete"] < drift["baumgarte"] / 100


@pytest.mark.parametrize("kw,key", [({"drift_beta": 1.5}, "drift_beta"), ({"baumgarte_omega_rps": -1.0},
                                                                          "baumgarte_omega_rps")])
def test_bad_drift_settings(kw, key):
    with pytest.raises(ConfigError) as err:
        team(1, **kw)
    assert err.value.key == key


def test_substeps_equal_a_finer_step_with_held_inputs():
    coarse = team(2, substeps=2)                  # 1 ms steps of two 0.5 ms sub-steps
    fine = team(2, dt_s=0.5e-3)
    for k in range(100):
        tau = torques(k * 1e-3, 2)
        a = coarse.step(tau)
        fine.step(tau)
        b = fine.step(tau)
    np.testing.assert_allclose(a.q, b.q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.object_pose, b.object_pose, rtol=0, atol=1e-12)
    assert a.t_s == pytest.approx(b.t_s)


@pytest.mark.parametrize("with_object", [False, True])
def test_closed_form_grasp_kinematics_equal_pinocchio_frames(with_object):
    """The step's closed-form end-effector terms ((A.3): position, J_eta, classical
    acceleration for eta_dot = 0, and with an object the grasp Jacobian Jc) equal
    Pinocchio's frame placement / Jacobian / classical acceleration of the same model,
    on random states, two geometries (different robots in one team)."""
    import pinocchio as pin

    other = MobileManipulatorParams.table_5_1(link2_length_m=0.8, link1_length_m=1.2)
    robots = [RobotSetup(P if i != 1 else other, Q0[i]) for i in range(3)]
    obj = None
    if with_object:
        ee = np.array([MobileManipulatorModel(r.params).ee_position(r.q0) for r in robots])
        c = ee.mean(axis=0)
        obj = ObjectSetup(20.0, 4.0, [c[0], c[1], c[2], 0.3])
    sim = MobileSim(robots, obj)
    rng = np.random.default_rng(3)
    lwa = pin.LOCAL_WORLD_ALIGNED
    for _ in range(10):
        sim.q = sim.q + rng.normal(scale=0.5, size=sim.q.shape)
        sim.nu = rng.normal(size=sim.nu.shape)
        sim._evaluate()
        ev = sim._ev
        h = sim._update_H(sim.q).copy()
        qd = h @ sim.nu
        a0 = np.zeros(sim.nq)
        for i in range(3):
            th, v, w = sim.q[5 * i + 2], sim.nu[4 * i], sim.nu[4 * i + 1]
            a0[5 * i], a0[5 * i + 1] = -math.sin(th) * v * w, math.cos(th) * v * w
        data = sim.model.createData()
        pin.computeJointJacobians(sim.model, data, sim.q)
        pin.forwardKinematics(sim.model, data, sim.q, qd, a0)
        pin.updateFramePlacements(sim.model, data)
        jq = np.zeros((9, sim.nq))
        for i, fe in enumerate(sim._ee_frames):
            np.testing.assert_allclose(ev["ee_pos"][i], data.oMf[fe].translation, atol=1e-12)
            jq[3 * i:3 * i + 3] = pin.getFrameJacobian(sim.model, data, fe, lwa)[:3]
            acc = pin.getFrameClassicalAcceleration(sim.model, data, fe, lwa).linear
            if not with_object:
                np.testing.assert_allclose(ev["gamma_l"][3 * i:3 * i + 3], acc, atol=1e-10)
            np.testing.assert_allclose(ev["ee_vel"][i], jq[3 * i:3 * i + 3] @ qd, atol=1e-12)
        if with_object:
            # phi_i = p_EE_i - p_grasp_i, with the object's grasp frames placed by Pinocchio
            jg = np.zeros((9, sim.nq))
            gam = np.zeros(9)
            for i, (fe, fg) in enumerate(zip(sim._ee_frames, sim.grasp_frames)):
                jg[3 * i:3 * i + 3] = pin.getFrameJacobian(sim.model, data, fg, lwa)[:3]
                gam[3 * i:3 * i + 3] = (pin.getFrameClassicalAcceleration(sim.model, data, fe, lwa).linear
                                        - pin.getFrameClassicalAcceleration(sim.model, data, fg, lwa).linear)
                np.testing.assert_allclose(ev["phi"][3 * i:3 * i + 3],
                                           data.oMf[fe].translation - data.oMf[fg].translation, atol=1e-12)
            np.testing.assert_allclose(ev["jc"], (jq - jg) @ h, atol=1e-12)
            np.testing.assert_allclose(ev["jcnu_l"], (jq - jg) @ qd, atol=1e-12)
            np.testing.assert_allclose(ev["gamma_l"], gam, atol=1e-10)


def test_team_sensors_are_the_stacked_robot_sensors():
    """team_sensors() carries exactly the per-robot sensors() readings, read-only."""
    sim = team()
    for k in range(30):
        sim.step(torques(k * 1e-3, 3))
    ts = sim.team_sensors()
    assert ts is sim.team_sensors()          # built once per step
    per_robot = sim.sensors()
    for i, s in enumerate(per_robot):
        np.testing.assert_array_equal(ts.q[i], s.q)
        np.testing.assert_array_equal(ts.eta[i], s.eta)
        np.testing.assert_array_equal(ts.ee_force_n[i], s.ee_force_n)
        np.testing.assert_allclose(ts.wheel_rates_rps[i], s.wheel_rates_rps, rtol=1e-15, atol=0)
        assert ts.t_s == s.t_s
    assert np.any(ts.ee_force_n != 0.0)      # the object really pushes on the wrists
    for a in (ts.q, ts.eta, ts.ee_force_n, ts.wheel_rates_rps):
        with pytest.raises(ValueError):
            a[0, 0] = 1.0
    sim.step(torques(0.05, 3))
    assert sim.team_sensors() is not ts and sim.team_sensors().t_s > ts.t_s


@pytest.mark.parametrize("arms", ["measured", "all_equal"])
def test_internal_force_is_the_pseudo_inverse_projection(arms):
    """internal_force_n takes a 4 x 4 solve when G G^T is invertible and pinv when it is
    not (every grasp arm the same); both must equal (I - G^+ G) h by the SVD."""
    import dataclasses
    sim = team(3)
    out = sim.step(torques(0.0, 3))
    rng = np.random.default_rng(1)
    h = rng.normal(size=(3, 3)) * 20.0
    arm = out.grasp_arm_m if arms == "measured" else np.tile([[0.3, -0.2, 0.1]], (3, 1))
    o = dataclasses.replace(out, grasp_force_n=h, ee_force_n=-h, grasp_arm_m=arm)
    g = o.grasp_matrix
    want = h.reshape(-1) - np.linalg.pinv(g) @ (g @ h.reshape(-1))
    np.testing.assert_allclose(o.internal_force_n, want, rtol=0, atol=1e-10)
    assert np.linalg.norm(want) > 1.0   # a non-trivial internal part to compare
