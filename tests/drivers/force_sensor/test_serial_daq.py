"""The serial DAQ driver against the pty microcontroller double (real time)."""

import time

import numpy as np
import pytest

from hapbridge.drivers import registry
from hapbridge.drivers.base import Status
from hapbridge.drivers.force_sensor.serial_daq import SerialForceSensor
from hapbridge.errors import (
    ConfigError,
    DeviceBusyError,
    DeviceDataError,
    DeviceDisconnectedError,
    DeviceFaultError,
    DeviceNotFoundError,
    DeviceTimeoutError,
)
from hapbridge.sim_devices.daq import PtyDaqDouble

NOISE_COUNTS = 20.0
# Generous staleness where staleness is not under test: a loaded CI machine stalls threads for tens of ms.
RELAXED_STALE_MS = 500.0


@pytest.fixture
def daq():
    dbl = PtyDaqDouble(n_channels=2, rate_hz=1000.0, force_n=[2.0, -1.0], noise_counts=NOISE_COUNTS, seed=3)
    yield dbl
    dbl.close()


def _sensor(dbl, **kw):
    opts = {"port": dbl.port, "n_channels": dbl.n_channels, "calibration": dbl.calibration.to_table(),
            "stale_ms": RELAXED_STALE_MS}
    opts.update(kw)
    return registry.create("force-sensor-serial", opts)


def _wait_frames(dev, n, timeout_s=3.0):
    t_end = time.monotonic() + timeout_s
    start = dev.decoder.stats.frames
    while dev.decoder.stats.frames < start + n and time.monotonic() < t_end:
        time.sleep(0.005)


def _read_until(dev, exc_type, timeout_s=2.0):
    """Read until ``exc_type`` is raised; return the time it took."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        try:
            dev.read()
        except exc_type:
            return time.monotonic() - t0
        time.sleep(0.002)
    raise AssertionError(f"no {exc_type.__name__} within {timeout_s} s")


def test_spec_is_a_sensor(daq):
    dev = _sensor(daq)
    assert dev.spec.actuated_dof == 0 and dev.spec.sensed_dof == 0 and dev.spec.has_force_sensor


def test_values_match_the_simulated_force_within_noise(daq):
    scale = daq.calibration.channels[0].scale_n_per_count
    with _sensor(daq) as dev:
        forces = []
        for _ in range(40):
            forces.append(dev.read().force_n.copy())
            time.sleep(0.002)
    f = np.array(forces)
    assert f.shape == (40, 3)
    # channel 0 on x, channel 1 on y (the double's example mapping); z carries nothing
    tol = 6 * NOISE_COUNTS * scale
    np.testing.assert_allclose(f[:, 0], 2.0, atol=tol)
    np.testing.assert_allclose(f[:, 1], -1.0, atol=tol)
    np.testing.assert_array_equal(f[:, 2], 0.0)
    assert f[:, 0].std() > 0  # the noise is really there: these are fresh frames, not one value echoed


def test_force_follows_a_time_profile():
    # 10 N/s ramp on device time, from the first frame on
    dbl = PtyDaqDouble(n_channels=1, force_n=lambda t: [10.0 * t], noise_counts=NOISE_COUNTS, seed=2)
    try:
        with _sensor(dbl) as dev:
            t_a = time.monotonic()
            a = dev.read().force_n[0]
            time.sleep(0.2)
            t_b = time.monotonic()
            b = dev.read().force_n[0]
            diag = (dev.transport_stats(), dbl.k, dbl.frames_sent, dbl.frames_dropped)
    finally:
        dbl.close()
    # device time keeps up with wall time (the double skips ahead when starved), within a burst + stale_ms
    assert b - a == pytest.approx(10.0 * (t_b - t_a), abs=10.0 * 0.08), diag


def test_repeated_read_without_new_frame_is_flagged_stale(daq):
    with _sensor(daq) as dev:
        dev.read()
        daq.freeze()
        time.sleep(0.01)
        dev.read()  # drains whatever was in flight
        s = dev.read()
        assert s.status & Status.STALE


@pytest.mark.parametrize("fault", ["freeze", "repeat"])
def test_frozen_stream_is_an_error_within_stale_ms(daq, fault):
    stale_ms = 100.0
    with _sensor(daq, stale_ms=stale_ms) as dev:
        dev.read()
        getattr(daq, fault)()
        took = _read_until(dev, DeviceTimeoutError)
        assert took >= 0.8 * stale_ms * 1e-3  # not before stale_ms (minus the in-flight frame)
        assert took < 2.0  # and promptly after (generous under CPU load)
        daq.resume() if fault == "freeze" else daq.repeat(False)
        _wait_frames(dev, 5)
        assert np.isfinite(dev.read().force_n).all()  # recovers when the stream comes back


def test_unplug_is_a_disconnect_error_on_every_call(daq):
    with _sensor(daq) as dev:
        dev.read()
        daq.unplug()
        _read_until(dev, DeviceDisconnectedError)
        with pytest.raises(DeviceDisconnectedError):
            dev.read()


def test_garbage_and_bad_crc_are_skipped_and_counted(daq):
    with _sensor(daq) as dev:
        _wait_frames(dev, 20)
        daq.inject_garbage(b"\xa5\x5a\x02" + b"\x11" * 40)
        daq.corrupt_next(3)
        _wait_frames(dev, 50)
        st = dev.transport_stats()
        assert st["bad_crc"] + st["short_frames"] >= 3
        assert st["bytes_discarded"] >= 40
        assert dev.read().force_n[0] == pytest.approx(2.0, abs=0.01)


def _read_ok(dev, timeout_s=2.0):
    """Read until a sample comes back (the double's next frames may take a while under load)."""
    t0 = time.monotonic()
    while True:
        try:
            return dev.read()
        except (DeviceDataError, DeviceFaultError):
            if time.monotonic() - t0 > timeout_s:
                raise
            time.sleep(0.005)


def test_saturation_is_a_data_error(daq):
    with _sensor(daq) as dev:
        daq.saturate()
        _read_until(dev, DeviceDataError)
        with pytest.raises(DeviceDataError, match="saturated"):
            dev.read()
        daq.saturate(False)
        assert _read_ok(dev).force_n[0] == pytest.approx(2.0, abs=0.01)


def test_adc_fault_bit_is_a_fault_error(daq):
    with _sensor(daq) as dev:
        daq.set_status(0x02)
        _read_until(dev, DeviceFaultError)
        daq.set_status(0)
        assert _read_ok(dev).force_n[0] == pytest.approx(2.0, abs=0.01)


def test_open_times_out_when_nothing_streams():
    dbl = PtyDaqDouble(n_channels=1, start=False)
    try:
        dev = _sensor(dbl, open_timeout_s=0.2)
        with pytest.raises(DeviceTimeoutError, match="no frames"):
            dev.open()
        assert dev.state.value == "closed"
    finally:
        dbl.close()


def test_wrong_channel_count_times_out_with_bad_headers(daq):
    dev = registry.create("force-sensor-serial", {"port": daq.port, "n_channels": 3, "open_timeout_s": 0.2,
                                                  "raw_counts": True})
    with pytest.raises(DeviceTimeoutError, match="bad_header"):
        dev.open()


def test_missing_port_and_busy_port(daq, tmp_path):
    with pytest.raises(DeviceNotFoundError):
        SerialForceSensor(str(tmp_path / "ttyNONE"), raw_counts=True).open()
    with _sensor(daq):
        with pytest.raises(DeviceBusyError):
            _sensor(daq).open()


def test_tare_zeroes_the_reading_at_rest(daq):
    with _sensor(daq) as dev:
        offsets = dev.tare(200, timeout_s=10.0)  # 0.2 s of samples; a starved runner took > 1.4 s
        assert offsets.shape == (2,)
        np.testing.assert_allclose(dev.calibration.counts_for([0.0, 0.0]), offsets)
        time.sleep(0.02)
        f = dev.read().force_n
    scale = daq.calibration.channels[0].scale_n_per_count
    np.testing.assert_allclose(f[:2], 0.0, atol=6 * NOISE_COUNTS * scale)


def test_low_pass_on_the_device_smooths_noise():
    dbl = PtyDaqDouble(n_channels=1, force_n=1.0, noise_counts=2000.0, seed=9)
    table = dbl.calibration.to_table()
    try:
        spread = {}
        for cutoff in (0.0, 5.0):
            table["cutoff_hz"] = cutoff
            with _sensor(dbl, calibration=table) as dev:
                time.sleep(0.3)
                vals = []
                for _ in range(30):
                    vals.append(dev.read().force_n[0])
                    time.sleep(0.003)
            spread[cutoff] = np.std(vals)
        assert spread[5.0] < 0.3 * spread[0.0]
    finally:
        dbl.close()


def test_config_errors_name_the_key(tmp_path):
    with pytest.raises(ConfigError, match="stale_ms"):
        registry.create("force-sensor-serial", {"port": "/dev/x", "stale_ms": 0})
    with pytest.raises(ConfigError, match="n_channels"):
        registry.create("force-sensor-serial", {"port": "/dev/x", "n_channels": 9})
    with pytest.raises(ConfigError, match="unknown option"):
        registry.create("force-sensor-serial", {"port": "/dev/x", "prot": 1})
    with pytest.raises(ConfigError, match="does not exist"):
        registry.create("force-sensor-serial", {"port": "/dev/x", "calibration_file": str(tmp_path / "none.toml")})
    with pytest.raises(ConfigError, match="raw_counts") as ei:  # never counts as newtons by accident
        registry.create("force-sensor-serial", {"port": "/dev/x"})
    assert ei.value.key == "device(force-sensor-serial).calibration"
    assert registry.create("force-sensor-serial", {"port": "/dev/x", "raw_counts": True}).calibration.n_channels == 1
    cal = {"channels": [{"scale_n_per_count": 1.0}]}
    with pytest.raises(ConfigError, match="calibration has 1 channels"):
        registry.create("force-sensor-serial", {"port": "/dev/x", "n_channels": 2, "calibration": cal})


def test_zero_length_command_is_the_only_valid_one(daq):
    with _sensor(daq) as dev:
        dev.activate()
        assert dev.command_force(np.zeros(0)).applied_n.shape == (0,)
        from hapbridge.errors import DeviceCommandError

        with pytest.raises(DeviceCommandError):
            dev.command_force([0.0])
