"""The Novint Falcon driver in the contract suite: over the pty double (pyserial),
over the fake pyusb back end, and on real hardware behind an opt-in marker.

The doubles run in real time (the driver's I/O thread keeps cycling packets),
so ``advance`` sleeps. The firmware is random bytes made here, never Novint's.
"""

import os
import tempfile
import time

import numpy as np
import pytest

from hapbridge.drivers import registry
from hapbridge.drivers.falcon.device import FalconDevice
from hapbridge.sim_devices.falcon import FakeFtdiBackend, PtyFalcon

from .harness import DeviceFactory, Harness

_FAST = {"probe_cycles": 3, "homing_timeout_s": 10.0, "disconnect_timeout_s": 1.0}


def _firmware_file() -> str:
    fd, path = tempfile.mkstemp(prefix="falcon-test-firmware-", suffix=".bin")
    os.write(fd, np.random.default_rng(7).integers(0, 256, 8492, dtype=np.uint8).tobytes())
    os.close(fd)
    return path


def _cleanup(double, path):
    def run():
        double.disconnect()
        try:
            os.unlink(path)
        except OSError:
            pass
    return run


def _make_pty():
    path = _firmware_file()
    double = PtyFalcon(fail_handshakes=1)
    dev = registry.create("novint-falcon", {"transport": "serial", "serial_port": double.slave_path,
                                            "firmware_file": path, **_FAST})
    return dev, Harness(advance=time.sleep, disconnect=double.disconnect, cleanup=_cleanup(double, path), period_s=0.002)


def _make_usb():
    path = _firmware_file()
    double = FakeFtdiBackend(echo_mismatches=1)
    dev = FalconDevice(transport="usb", firmware_file=path, usb_backend=double, **_FAST)
    return dev, Harness(advance=time.sleep, disconnect=double.disconnect, cleanup=_cleanup(double, path), period_s=0.002)


def _make_hardware():
    """A real Falcon: HAPBRIDGE_FALCON_TRANSPORT (usb|serial), HAPBRIDGE_FALCON_PORT,
    HAPBRIDGE_FALCON_FIRMWARE (path to your nvent_firmware.bin). The user homes it
    when the LED is red. "Disconnect" closes the host side of the transport."""
    opts = {"transport": os.environ.get("HAPBRIDGE_FALCON_TRANSPORT", "usb"), "homing_timeout_s": 60.0}
    if os.environ.get("HAPBRIDGE_FALCON_PORT"):
        opts["serial_port"] = os.environ["HAPBRIDGE_FALCON_PORT"]
    if os.environ.get("HAPBRIDGE_FALCON_FIRMWARE"):
        opts["firmware_file"] = os.environ["HAPBRIDGE_FALCON_FIRMWARE"]
    dev = registry.create("novint-falcon", opts)

    def pull():
        t = dev._transport
        if t is not None:
            t.close()

    return dev, Harness(advance=time.sleep, disconnect=pull, period_s=0.002)


_NO_HW = os.environ.get("HAPBRIDGE_HARDWARE") != "1"

FACTORIES = [
    DeviceFactory("falcon-serial-pty", _make_pty),
    DeviceFactory("falcon-usb-fake", _make_usb),
    DeviceFactory("falcon-hardware", _make_hardware, marks=[
        pytest.mark.hardware,
        pytest.mark.skipif(_NO_HW, reason="real Novint Falcon: set HAPBRIDGE_HARDWARE=1 with the device plugged in"),
    ]),
]
