"""The CAN amplifier driver on python-can's virtual bus, and across processes."""

import itertools
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from hapbridge.drivers import registry
from hapbridge.errors import ConfigError, DeviceDataError, DeviceNotFoundError, DeviceTimeoutError
from hapbridge.sim_devices.daq import CanAmplifierDouble, example_calibration

NOISE_COUNTS = 10.0
_n = itertools.count()


@pytest.fixture
def bus_name():
    return f"test-can-daq-{os.getpid()}-{next(_n)}"


def _sensor(interface, channel, ids, cal, **kw):
    opts = {"interface": interface, "channel": channel, "can_ids": ids, "calibration": cal.to_table(),
            "stale_ms": 500.0}  # generous unless under test: a loaded CI machine stalls threads
    opts.update(kw)
    return registry.create("force-sensor-can", opts)


def test_values_on_the_virtual_bus(bus_name):
    ids = [0x180, 0x181, 0x182]
    with CanAmplifierDouble("virtual", bus_name, ids, force_n=[1.0, 2.0, -3.0], noise_counts=NOISE_COUNTS,
                            seed=1) as dbl:
        # a foreign node on the same bus must not disturb us
        import can

        other = can.Bus(interface="virtual", channel=bus_name)
        try:
            with _sensor("virtual", bus_name, ids, dbl.calibration) as dev:
                other.send(can.Message(arbitration_id=0x7E0, data=b"\x01\x02", is_extended_id=False))
                time.sleep(0.05)
                f = np.array([dev.read().force_n for _ in range(5)])
                stats = dev.transport_stats()
        finally:
            other.shutdown()
    tol = 6 * NOISE_COUNTS * dbl.calibration.channels[0].scale_n_per_count
    np.testing.assert_allclose(f, np.tile([1.0, 2.0, -3.0], (5, 1)), atol=tol)
    assert stats["malformed"] == 0


def test_silent_amplifier_is_a_timeout_within_stale_ms(bus_name):
    ids = [0x100]
    dbl = CanAmplifierDouble("virtual", bus_name, ids, force_n=0.5)
    try:
        with _sensor("virtual", bus_name, ids, dbl.calibration, stale_ms=30.0) as dev:
            dev.read()
            dbl.unplug()
            t0 = time.monotonic()
            with pytest.raises(DeviceTimeoutError, match="channel 0"):
                while time.monotonic() - t0 < 2.0:
                    dev.read()
                    time.sleep(0.002)
            assert time.monotonic() - t0 >= 0.025
    finally:
        dbl.close()


def test_one_missing_channel_is_named(bus_name):
    cal = example_calibration(2)
    with CanAmplifierDouble("virtual", bus_name, [0x100], calibration=example_calibration(1)):
        dev = _sensor("virtual", bus_name, [0x100, 0x101], cal, open_timeout_s=0.2)
        with pytest.raises(DeviceTimeoutError, match=r"channel\(s\) \[1\]"):
            dev.open()


def test_saturation_on_can(bus_name):
    ids = [0x100]
    with CanAmplifierDouble("virtual", bus_name, ids, force_n=0.5) as dbl:
        with _sensor("virtual", bus_name, ids, dbl.calibration) as dev:
            dbl.saturate()
            t0 = time.monotonic()
            with pytest.raises(DeviceDataError, match="saturated"):
                while time.monotonic() - t0 < 2.0:
                    dev.read()
                    time.sleep(0.005)


def test_unknown_interface_is_not_found():
    cal = example_calibration(1)
    with pytest.raises(DeviceNotFoundError):
        _sensor("no-such-interface", "x", [0x100], cal).open()


def test_config_errors():
    with pytest.raises(ConfigError, match="can_ids"):
        registry.create("force-sensor-can", {"interface": "virtual", "channel": "x", "can_ids": [0x100, 0x100]})
    with pytest.raises(ConfigError, match="n_channels"):
        registry.create("force-sensor-can", {"interface": "virtual", "channel": "x", "can_ids": [1], "n_channels": 1})
    with pytest.raises(ConfigError, match="bitrate"):
        registry.create("force-sensor-can", {"interface": "virtual", "channel": "x", "can_ids": [1], "bitrate": -5})


def _udp_multicast_unavailable() -> str | None:
    import can

    try:
        bus = can.Bus(interface="udp_multicast", channel="239.74.163.7")
    except can.CanInterfaceNotImplementedError as exc:
        return f"python-can's udp_multicast interface is unavailable here: {exc}"
    except OSError as exc:
        return f"IP multicast is unavailable in this sandbox: {exc}"
    bus.shutdown()
    return None


def test_across_two_processes_with_udp_multicast():
    reason = _udp_multicast_unavailable()
    if reason:
        pytest.skip(reason)
    group = "239.74.163.7"
    child = subprocess.Popen(
        [sys.executable, "-m", "hapbridge.sim_devices.daq", "can", "--interface", "udp_multicast",
         "--channel", group, "--can-ids", "0x300", "--force-n", "4.0", "--duration-s", "5"],
        stdout=subprocess.PIPE, text=True)
    try:
        child.stdout.readline()  # the double is up
        with _sensor("udp_multicast", group, [0x300], example_calibration(1), open_timeout_s=3.0) as dev:
            f = dev.read().force_n
        assert f[0] == pytest.approx(4.0, abs=1e-3)
    finally:
        child.terminate()
        child.wait(5)
