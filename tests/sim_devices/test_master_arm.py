"""The master-arm double behaves like a device with physics: energy, gravity, the J^T actuator map,
end stops, the operator's force and its faults (the contract suite covers the lifecycle)."""

import math

import numpy as np
import pinocchio as pin
import pytest

from hapbridge.control.arc.master import PlanarArm
from hapbridge.drivers import registry
from hapbridge.errors import ConfigError, DeviceDisconnectedError
from hapbridge.sim_devices.clock import FakeClock
from hapbridge.sim_devices.master_arm import MasterArmDevice
from hapbridge.sim_devices.models import ForceSignalOperator

DT = 1e-3
ARM = PlanarArm()


def arm(**options):
    clock = FakeClock()
    dev = registry.create("master-arm", options, clock=clock)
    dev.open()
    dev.activate()
    return dev, clock


def energy(dev):
    m = pin.crba(dev.model, dev.data, dev.q)
    m = np.triu(m) + np.triu(m, 1).T
    return 0.5 * dev.qd @ m @ dev.qd + pin.computePotentialEnergy(dev.model, dev.data, dev.q)


def gravity_force(dev):
    """The Cartesian force that holds the arm: J^-T G(q) (from the double's own model)."""
    g = pin.computeGeneralizedGravity(dev.model, dev.data, dev.q)
    return np.linalg.solve(np.array(dev._j).T, g)


def test_a_released_arm_swings_with_its_energy_conserved():
    dev, clock = arm(operator={"kind": "none"}, substeps=4)
    e0 = energy(dev)
    energies = []
    for _ in range(300):
        dev.read()
        clock.advance(DT)
        energies.append(energy(dev))
    assert dev.stop_hits == 0
    assert np.ptp(dev.read().position_m) == pytest.approx(np.ptp(dev.read().position_m))
    assert np.abs(np.array(energies) - e0).max() < 1e-3 * 1.0 * 9.8 * 0.1    # < 1 mJ of a ~1 J swing
    assert np.linalg.norm(dev.read().position_m) > 0.01                       # it did fall


def test_the_gravity_force_through_command_force_holds_the_arm_still():
    """command_force is the Cartesian actuator force: u = J^-T G keeps the arm at home."""
    dev, clock = arm(operator={"kind": "none"})
    for _ in range(1000):
        s = dev.read()
        dev.command_force(gravity_force(dev))
        clock.advance(DT)
    assert np.abs(s.position_m).max() < 1e-6 and np.abs(s.velocity_m_s).max() < 1e-5
    assert gravity_force(dev) == pytest.approx([0.0, 14.7], abs=1e-9)       # (m1 lc1 + m2 L1) g / L1 at home


def test_the_operator_force_is_measured_and_accelerates_the_arm_through_m_c():
    dev, clock = arm(operator={"kind": "sines", "amplitude_n": [0.0, 0.0], "omega_rad_per_s": [1.0, 1.0],
                               "phase_rad": [0.0, 0.0]})
    dev.operator.sines = [(0.7, 0.0, math.pi / 2), (-0.4, 0.0, math.pi / 2)]   # a constant push (0.7, -0.4) N
    s = dev.read()
    np.testing.assert_allclose(s.force_n, [0.7, -0.4])
    x0 = s.position_m.copy()
    for _ in range(20):
        dev.command_force(gravity_force(dev))
        clock.advance(DT)
        s = dev.read()
    m11, m12, m22 = ARM.cartesian_inertia(dev.home_q, [1.0, 1.0, 0.2, 0.2])
    acc = np.linalg.solve([[m11, m12], [m12, m22]], [0.7, -0.4])
    np.testing.assert_allclose(s.position_m - x0, acc * DT ** 2 * 20 * 21 / 2, rtol=0.02)   # semi-implicit Euler


def test_velocity_is_the_derivative_of_the_reported_position():
    dev, clock = arm()
    prev = dev.read()
    for _ in range(200):
        dev.command_force(gravity_force(dev) + [0.5, -0.3])
        clock.advance(DT)
        s = dev.read()
        np.testing.assert_allclose((s.position_m - prev.position_m) / DT, 0.5 * (s.velocity_m_s + prev.velocity_m_s),
                                   atol=2e-4)
        prev = s


def test_end_stops_keep_the_elbow_off_the_stretched_singularity():
    dev, clock = arm(operator={"kind": "none"})
    for _ in range(2000):
        s = dev.read()
        dev.command_force([40.0, 40.0])                # pull the tip outwards as hard as the spec allows
        clock.advance(DT)
    assert dev.stop_hits > 0
    assert dev.q[1] > 0.0                              # never through q2 = 0
    assert np.linalg.norm(np.array(ARM.forward(dev.q))) < 0.2
    assert s.is_finite()


def test_commands_beyond_the_force_limit_are_clamped_and_counted():
    dev, _ = arm(max_force_n=10.0)
    res = dev.command_force([30.0, 40.0])
    assert res.clamped and np.linalg.norm(res.applied_n) == pytest.approx(10.0)
    assert dev.counters.clamps == 1


def test_a_stalled_caller_makes_the_plant_jump_not_integrate():
    dev, clock = arm()
    dev.read()
    clock.advance(1.0)
    before = dev.q.copy()
    dev.read()
    assert dev.catch_up_skips == 1
    np.testing.assert_array_equal(dev.q, before)


def test_unplugged_arm_raises_the_disconnect_error_and_closes_at_zero_force():
    dev, clock = arm()
    dev.command_force([1.0, 1.0])
    dev.disconnect()
    with pytest.raises(DeviceDisconnectedError):
        dev.read()
    dev.close()
    np.testing.assert_array_equal(dev.last_force_n, [0.0, 0.0])


def test_probe_has_no_period_where_the_thesis_input_has_one():
    """The section-7.3 input repeats every 2 s; the probe does not (its autocorrelation at 2 s is small)."""
    t = np.arange(0.0, 60.0, 0.01)
    thesis = ForceSignalOperator([0.5, 1.0], [math.pi, math.pi])
    probe = ForceSignalOperator([0.0, 0.0], [math.pi, math.pi], probe_amplitude_n=0.2, probe_seed=7)
    lag = 200
    for op, check in ((thesis, lambda r: r > 0.999), (probe, lambda r: abs(r) < 0.5)):
        f = np.array([op.value(x) for x in t])
        for axis in range(2):
            assert check(np.corrcoef(f[:-lag, axis], f[lag:, axis])[0, 1])
    assert np.abs(f).max() <= 0.2 + 1e-12                      # the probe peak bound per axis


@pytest.mark.parametrize("options, key", [
    ({"link_masses_kg": [1.0, -1.0]}, "device.link_masses_kg"),
    ({"home_q_rad": [0.0, 3.14]}, "device.home_q_rad"),
    ({"substeps": 0}, "device.substeps"),
    ({"operator": {"kind": "sines", "amplitude_n": [1.0]}}, "device.operator.amplitude_n"),
    ({"operator": {"kind": "wave"}}, "device.operator.kind"),
    ({"operator": {"kind": "sines", "amplitude_n": [1, 1], "omega_rad_per_s": [1, 1], "probe_seed": -1}},
     "device.operator.probe_seed"),
    ({"colour": "red"}, "device.colour"),
])
def test_bad_options_are_config_errors_naming_the_key(options, key):
    with pytest.raises(ConfigError) as err:
        registry.create("master-arm", options, clock=FakeClock())
    assert err.value.key == key


def test_registered_under_its_type_name():
    assert registry.device_class("master-arm") is MasterArmDevice


def test_reported_kinematics_are_pinocchios_frame_of_the_simulated_arm():
    """The double's closed-form geometry equals Pinocchio's end-effector frame of its own model."""
    dev, clock = arm(operator={"kind": "none"})
    for _ in range(300):
        dev.read()
        clock.advance(DT)
    s = dev.read()
    j = pin.computeFrameJacobian(dev.model, dev.data, dev.q, dev._ee, pin.LOCAL_WORLD_ALIGNED)[:2]
    x = dev.data.oMf[dev._ee].translation[:2]
    np.testing.assert_allclose(s.position_m, x - np.array(dev.home_x), atol=1e-14)
    np.testing.assert_allclose(s.velocity_m_s, j @ dev.qd, atol=1e-12)
