"""SensorizedDevice: the point-mass double with the pty DAQ double as its load cell."""

import time

import numpy as np
import pytest

from hapbridge.drivers import registry
from hapbridge.drivers.base import DeviceState, Status
from hapbridge.drivers.force_sensor.attach import SensorizedDevice
from hapbridge.errors import ConfigError, DeviceDisconnectedError, DeviceTimeoutError
from hapbridge.sim_devices.daq import PtyDaqDouble

WALL_M = 0.002
WALL_K = 2000.0


def _build(dbl, **extra):
    dev = registry.create("sensorized", {
        "device": {"type": "point-mass", "dof": 1, "mass_kg": 0.05, "friction_ns_per_m": 2.0, "max_force_n": 5.0,
                   "environment": {"kind": "wall", "position_m": WALL_M, "stiffness_n_per_m": WALL_K}},
        "force_sensor": {"type": "force-sensor-serial", "port": dbl.port, "n_channels": 1,
                         "calibration": dbl.calibration.to_table(), "stale_ms": 300.0},
        **extra,
    })
    pm = dev.device
    # the load cell sits between the slave and the wall: it reads the wall's push on the plant
    dbl.set_force(lambda t: pm.external.contact_force(t, pm.x, pm.v))
    return dev


@pytest.fixture
def daq():
    dbl = PtyDaqDouble(n_channels=1, rate_hz=1000.0, noise_counts=5.0, seed=11)
    yield dbl
    dbl.close()


def test_spec_and_lifecycle_drive_both(daq):
    dev = _build(daq)
    assert isinstance(dev, SensorizedDevice)
    assert dev.spec.has_force_sensor and dev.spec.actuated_dof == 1 and dev.spec.max_force_n == 5.0
    dev.open()
    assert dev.device.state is DeviceState.CONFIGURED and dev.sensor.state is DeviceState.CONFIGURED
    dev.activate()
    assert dev.device.is_active
    dev.close()
    assert dev.device.state is DeviceState.CLOSED and dev.sensor.state is DeviceState.CLOSED


def test_samples_carry_the_measured_contact_force(daq):
    dev = _build(daq)
    with dev:
        dev.activate()
        s = dev.read()
        assert s.force_n.shape == (1,) and s.force_n[0] == pytest.approx(0.0, abs=1e-3)  # free space
        # push into the wall until the plant settles: 1 N against 2000 N/m -> 0.5 mm into it
        t_end = time.monotonic() + 1.5
        while time.monotonic() < t_end:
            dev.command_force([1.0])
            time.sleep(0.002)
        s = dev.read()
        x = float(s.position_m[0])
    assert dev.last_sensor_error is None
    assert x > WALL_M
    expected = WALL_K * (x - WALL_M)
    assert s.force_n[0] == pytest.approx(expected, abs=0.15)
    assert s.force_n[0] == pytest.approx(1.0, abs=0.2)  # static balance with the commanded push


def test_sensor_fault_is_flagged_never_a_zero_force(daq):
    dev = _build(daq)
    with dev:
        dev.read()
        daq.unplug()
        deadline = time.monotonic() + 2.0
        s = dev.read()
        while not s.status & Status.SENSOR_MISSING and time.monotonic() < deadline:
            time.sleep(0.005)
            s = dev.read()
        assert s.status & Status.SENSOR_MISSING
        assert s.force_n is None
        assert isinstance(dev.last_sensor_error, DeviceDisconnectedError)
        assert s.position_m.shape == (1,)  # the device itself still works


def test_sensor_fault_raises_when_configured(daq):
    dev = _build(daq, on_sensor_fault="raise")
    with dev:
        dev.read()
        daq.freeze()
        deadline = time.monotonic() + 2.0
        with pytest.raises(DeviceTimeoutError):
            while time.monotonic() < deadline:
                dev.read()
                time.sleep(0.005)


def test_sensor_that_cannot_open_leaves_nothing_open(daq, tmp_path):
    dev = registry.create("sensorized", {
        "device": {"type": "point-mass", "dof": 1},
        "force_sensor": {"type": "force-sensor-serial", "port": str(tmp_path / "nope"), "raw_counts": True},
    })
    with pytest.raises(Exception):
        dev.open()
    assert dev.state is DeviceState.CLOSED and dev.device.state is DeviceState.CLOSED


@pytest.mark.parametrize("opts, key", [
    ({"device": {"type": "point-mass"}}, "device.force_sensor"),
    ({"force_sensor": {"type": "force-sensor-serial", "port": "/dev/x", "raw_counts": True}}, "device.device"),
    ({"device": {"type": "point-mass"}, "force_sensor": {"type": "point-mass"}}, "device.force_sensor"),
    ({"device": {"type": "point-mass"}, "force_sensor": {"type": "force-sensor-serial", "port": "/dev/x", "raw_counts": True},
      "on_sensor_fault": "ignore"}, "device.on_sensor_fault"),
    ({"device": {"type": "point-mass", "dof": 2}, "force_sensor": {"type": "force-sensor-serial", "port": "/dev/x", "raw_counts": True},
      "force_axes": [0]}, "device.force_axes"),
    ({"device": {"type": "point-mass"}, "force_sensor": {"type": "force-sensor-serial", "port": "/dev/x", "raw_counts": True},
      "extra": 1}, "device.extra"),
])
def test_config_errors_name_the_key(opts, key):
    with pytest.raises(ConfigError) as ei:
        registry.create("sensorized", opts)
    assert ei.value.key == key


def test_force_axes_pick_sensor_axes(daq):
    dbl = PtyDaqDouble(n_channels=3, force_n=[1.0, 2.0, 3.0])
    try:
        dev = registry.create("sensorized", {
            "device": {"type": "point-mass", "dof": 2},
            "force_sensor": {"type": "force-sensor-serial", "port": dbl.port, "n_channels": 3,
                             "calibration": dbl.calibration.to_table(), "stale_ms": 300.0},
            "force_axes": [2, 0],
        })
        with dev:
            np.testing.assert_allclose(dev.read().force_n, [3.0, 1.0], atol=1e-3)
    finally:
        dbl.close()
