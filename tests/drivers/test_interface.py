"""The device interface, error tree, registry and the point-mass double's physics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hapbridge import errors
from hapbridge.drivers import registry
from hapbridge.drivers.base import DeviceSpec, clamp_force
from hapbridge.sim_devices.clock import FakeClock
from hapbridge.sim_devices.models import Ramp, Sine, Step, Trace, Wall, make_environment, make_operator, make_reference
from hapbridge.sim_devices.point_mass import PointMassDevice


@pytest.mark.parametrize(
    "cls, builtin",
    [
        (errors.ConfigError, ValueError),
        (errors.DeviceStateError, RuntimeError),
        (errors.DeviceCommandError, ValueError),
        (errors.DeviceDisconnectedError, ConnectionError),
        (errors.DeviceTimeoutError, TimeoutError),
        (errors.DevicePermissionError, PermissionError),
        (errors.DeviceNotFoundError, FileNotFoundError),
        (errors.DeviceBusyError, BlockingIOError),
        (errors.UnknownDeviceTypeError, LookupError),
        (errors.LinkError, ConnectionError),
    ],
)
def test_errors_inherit_matching_builtin(cls, builtin):
    assert issubclass(cls, errors.HapbridgeError)
    assert issubclass(cls, builtin)


def test_config_error_names_key_value_rule():
    e = errors.ConfigError("masters.mass_kg", -1.0, "must be > 0")
    assert str(e) == "masters.mass_kg = -1.0: must be > 0"


def test_fault_error_carries_vendor_code():
    e = errors.DeviceFaultError("servo fault", code=0x0300, vendor_message="Device fault")
    assert e.code == 0x300 and "0x0300" in str(e) and "Device fault" in str(e)


def test_registry_unknown_type_lists_known():
    with pytest.raises(errors.UnknownDeviceTypeError, match="point-mass"):
        registry.create("no-such-device")


def test_registry_rejects_unknown_option():
    with pytest.raises(errors.ConfigError, match="device.bogus"):
        registry.create("point-mass", {"bogus": 1})


@pytest.mark.parametrize("opts, key", [({"mass_kg": -1.0}, "mass_kg"), ({"dof": 4}, "dof"), ({"substeps": 0}, "substeps"),
                                        ({"mass_kg": float("nan")}, "mass_kg")])
def test_point_mass_rejects_impossible_config(opts, key):
    with pytest.raises(errors.ConfigError, match=key):
        registry.create("point-mass", opts)


def test_spec_rejects_bad_limits():
    with pytest.raises(errors.ConfigError):
        DeviceSpec("m", "x", 3, 3, float("nan"), 1, 1, 1, 1000)


def test_clamp_keeps_direction():
    f, c = clamp_force(np.array([3.0, 4.0]), 2.5)
    assert c and np.allclose(f, [1.5, 2.0])
    f, c = clamp_force(np.array([0.3, 0.4]), 2.5)
    assert not c and np.allclose(f, [0.3, 0.4])


def test_constant_force_closed_form():
    """Free mass under constant force: x = F t^2 / (2 m); v = F t / m."""
    clock = FakeClock()
    dev = PointMassDevice(dof=2, mass_kg=0.5, substeps=10, clock=clock)
    with dev:
        dev.activate()
        dev.command_force([1.0, -2.0])
        for _ in range(1000):
            clock.advance(0.001)
            s = dev.read()
    t = 1.0
    np.testing.assert_allclose(s.velocity_m_s, [t / 0.5, -2 * t / 0.5], rtol=1e-9)
    # semi-implicit Euler overshoots x by F h t / (2 m) with h = 1e-4 s
    np.testing.assert_allclose(s.position_m, [t * t / 1.0, -2 * t * t / 1.0], rtol=2e-4)


def test_viscous_friction_decay_closed_form():
    clock = FakeClock()
    dev = PointMassDevice(dof=1, mass_kg=0.1, friction_ns_per_m=1.0, clock=clock)
    with dev:
        dev.activate()
        dev.command_force([1.0])
        for _ in range(2000):
            clock.advance(0.001)
            s = dev.read()
    # terminal velocity F/c = 1 m/s, time constant m/c = 0.1 s: after 2 s fully settled
    assert s.velocity_m_s[0] == pytest.approx(1.0, rel=1e-6)


def test_wall_equilibrium_and_sensor():
    clock = FakeClock()
    wall = Wall(position_m=0.04, stiffness_n_per_m=30000.0, damping_ns_per_m=50.0)
    dev = PointMassDevice(dof=1, mass_kg=0.1, friction_ns_per_m=2.0, external=wall, force_sensor=True, clock=clock)
    with dev:
        dev.activate()
        dev.command_force([3.0])
        for _ in range(3000):
            clock.advance(0.001)
            s = dev.read()
    assert s.position_m[0] == pytest.approx(0.04 + 3.0 / 30000.0, abs=1e-7)
    assert s.force_n[0] == pytest.approx(3.0, rel=1e-4)


def test_wall_never_pulls():
    w = Wall(position_m=0.0, stiffness_n_per_m=1000.0, damping_ns_per_m=100.0)
    # inside the wall but moving out fast: damping would pull; the wall only pushes
    assert w.normal_force(0.001, -10.0) == 0.0
    assert w.normal_force(-0.001, 10.0) == 0.0
    assert w.normal_force(0.001, 0.0) == pytest.approx(1.0)


def test_operator_pulls_mass_to_reference():
    clock = FakeClock()
    op = make_operator({"stiffness_n_per_m": 75.0, "damping_ns_per_m": 50.0, "reference": {"kind": "step", "value_m": 0.2}})
    dev = PointMassDevice(dof=1, mass_kg=0.1, external=op, clock=clock)
    with dev:
        for _ in range(5000):
            clock.advance(0.001)
            s = dev.read()
    # overdamped second order m s^2 + B s + K, step of 0.2 m, from rest at 0
    m, b, k, t = 0.1, 50.0, 75.0, 5.0
    disc = math.sqrt(b * b - 4 * m * k)
    s1, s2 = (-b + disc) / (2 * m), (-b - disc) / (2 * m)
    x = 0.2 * (1 - (s2 * math.exp(s1 * t) - s1 * math.exp(s2 * t)) / (s2 - s1))
    assert s.position_m[0] == pytest.approx(x, abs=1e-6)
    assert 0.199 < x < 0.2


def test_references():
    assert Ramp(0.1)(2.0) == pytest.approx(0.2)
    assert Sine(1.0, 1.0)(math.pi / 2) == pytest.approx(1.0)
    assert Step(0.3, at_s=1.0)(0.5) == 0.0 and Step(0.3, at_s=1.0)(1.0) == 0.3
    with pytest.raises(errors.ConfigError, match="reference.kind"):
        make_reference({"kind": "square"})
    with pytest.raises(errors.ConfigError, match="reference"):
        make_reference({"kind": "sine", "amplitude_m": 1.0})
    with pytest.raises(errors.ConfigError, match="finite"):
        make_reference({"kind": "ramp", "slope_m_per_s": float("inf")})


def test_trace_reference(tmp_path):
    p = tmp_path / "ref.csv"
    p.write_text("t_s,x_m\n0,0\n1,0.5\n2,0.5\n")
    tr = Trace(p)
    assert tr(0.5) == pytest.approx(0.25) and tr(10.0) == 0.5 and tr(-1.0) == 0.0
    bad = tmp_path / "bad.csv"
    bad.write_text("0,0\n0,1\n")
    with pytest.raises(errors.ConfigError, match="increasing"):
        Trace(bad)
    with pytest.raises(errors.ConfigError, match="cannot be read"):
        Trace(tmp_path / "missing.csv")


def test_environment_presets_and_validation():
    w = make_environment({"kind": "wall", "preset": "aluminium-plate", "position_m": 0.01})
    assert isinstance(w, Wall) and w.k == Wall.PRESETS["aluminium-plate"]["stiffness_n_per_m"]
    with pytest.raises(errors.ConfigError, match="stiffness"):
        make_environment({"kind": "wall", "position_m": 0.0, "stiffness_n_per_m": -5.0})
    with pytest.raises(errors.ConfigError, match="preset"):
        make_environment({"kind": "wall", "preset": "jelly", "position_m": 0.0})
    with pytest.raises(errors.ConfigError, match="kind"):
        make_environment({"kind": "lava"})


def test_double_stall_does_not_integrate_forever():
    clock = FakeClock()
    dev = PointMassDevice(clock=clock)
    with dev:
        clock.advance(5.0)  # a stalled process: the plant jumps instead of integrating 50 000 sub-steps
        dev.read()
    assert dev.catch_up_skips == 1


class _NanForce:
    """An external force model that returns NaN."""

    def axis_force(self, t_s, axis, x_m, v_m):
        return float("nan")

    def force(self, t_s, x_m, v_m):
        return np.full(len(x_m), np.nan)

    def contact_force(self, t_s, x_m, v_m):
        return np.zeros(len(x_m))


def test_nonfinite_sample_is_refused():
    clock = FakeClock()
    dev = PointMassDevice(clock=clock)
    with dev:
        dev.external = _NanForce()      # an environment model gone bad: the state turns NaN
        clock.advance(0.001)
        with pytest.raises(errors.DeviceDataError):
            dev.read()
