"""The force-sensor DAQs and the sensorized wrapper in the contract suite.

Real time (the DAQ doubles stream on their own threads): ``advance`` sleeps.
``daq-hardware`` runs the suite on a real serial DAQ when
``HAPBRIDGE_HARDWARE=1`` and ``HAPBRIDGE_DAQ_PORT`` names its port; the
disconnect test then needs the cable pulled within its 20 periods, so it is
expected to fail unattended.
"""

import os
import time

import pytest

from hapbridge.drivers import registry
from hapbridge.sim_devices.daq import CanAmplifierDouble, PtyDaqDouble

from .harness import DeviceFactory, Harness

_PERIOD_S = 0.002


def _serial_pty():
    dbl = PtyDaqDouble(n_channels=3, rate_hz=1000.0, force_n=[0.5, -0.25, 1.0], noise_counts=3.0, seed=4)
    dev = registry.create("force-sensor-serial", {"port": dbl.port, "n_channels": 3,
                                                  "calibration": dbl.calibration.to_table(), "stale_ms": 300.0})
    return dev, Harness(advance=time.sleep, disconnect=dbl.unplug, cleanup=dbl.close, period_s=_PERIOD_S)


_can_bus_counter = [0]


def _can_virtual():
    _can_bus_counter[0] += 1
    bus = f"contract-daq-{os.getpid()}-{_can_bus_counter[0]}"
    ids = [0x180, 0x181]
    dbl = CanAmplifierDouble("virtual", bus, ids, rate_hz=1000.0, force_n=[1.5, -0.5], noise_counts=3.0, seed=5)
    dev = registry.create("force-sensor-can", {"interface": "virtual", "channel": bus, "can_ids": ids,
                                               "calibration": dbl.calibration.to_table(), "stale_ms": 500.0})
    # A silent CAN node is seen only through staleness: 20 periods of 30 ms outlast stale_ms, which is
    # generous so that CPU stalls on a loaded CI machine (150 ms seen) do not trip the other tests.
    return dev, Harness(advance=time.sleep, disconnect=dbl.unplug, cleanup=dbl.close, period_s=0.03)


def _sensorized_point_mass():
    dbl = PtyDaqDouble(n_channels=1, rate_hz=1000.0, force_n=0.0, noise_counts=3.0, seed=6)
    dev = registry.create("sensorized", {
        "device": {"type": "point-mass", "dof": 1, "mass_kg": 0.1, "max_force_n": 5.0, "friction_ns_per_m": 0.5,
                   "environment": {"kind": "wall", "position_m": 0.001, "stiffness_n_per_m": 3000.0}},
        "force_sensor": {"type": "force-sensor-serial", "port": dbl.port, "n_channels": 1,
                         "calibration": dbl.calibration.to_table(), "stale_ms": 300.0},
    })
    pm = dev.device
    dbl.set_force(lambda t: pm.external.contact_force(t, pm.x, pm.v))  # the load cell reads the wall's push
    return dev, Harness(advance=time.sleep, disconnect=pm.disconnect, cleanup=dbl.close, period_s=_PERIOD_S)


def _hardware():
    port = os.environ.get("HAPBRIDGE_DAQ_PORT", "/dev/ttyACM0")
    n = int(os.environ.get("HAPBRIDGE_DAQ_CHANNELS", "1"))
    opts = {"port": port, "n_channels": n}
    if os.environ.get("HAPBRIDGE_DAQ_CALIBRATION"):
        opts["calibration_file"] = os.environ["HAPBRIDGE_DAQ_CALIBRATION"]
    else:
        opts["raw_counts"] = True  # the contract needs no newtons
    dev = registry.create("force-sensor-serial", opts)
    return dev, Harness(advance=time.sleep, period_s=_PERIOD_S)


_hw = pytest.mark.skipif(os.environ.get("HAPBRIDGE_HARDWARE") != "1",
                         reason="needs HAPBRIDGE_HARDWARE=1 and a serial DAQ on HAPBRIDGE_DAQ_PORT")

FACTORIES = [
    DeviceFactory("daq-serial-pty", _serial_pty),
    DeviceFactory("daq-can-virtual", _can_virtual),
    DeviceFactory("sensorized-point-mass", _sensorized_point_mass),
    DeviceFactory("daq-hardware", _hardware, marks=[pytest.mark.hardware, _hw]),
]
