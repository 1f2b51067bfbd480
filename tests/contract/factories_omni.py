"""The Omni driver in the contract suite: on the compiled libHD stub, and on
real hardware behind the ``hardware`` marker (HAPBRIDGE_HARDWARE=1)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from hapbridge.drivers import registry
from hapbridge.sim_devices.omni_stub.build import build
from hapbridge.sim_devices.omni_stub.control import StubControl

from .harness import DeviceFactory, Harness

HD_COMM_ERROR = 0x0302
BUILD_DIR = Path(__file__).resolve().parents[1] / "_build" / "omni"


def _make_stub():
    path = build(BUILD_DIR)
    stub = StubControl(path)
    stub.reset()
    dev = registry.create("phantom-omni", {"library_path": str(path), "stall_timeout_s": 0.5})

    def disconnect():
        # Unplug, then let two servo ticks pass so the driver's callback has met the error.
        ticks = stub.ticks()
        stub.inject_error(HD_COMM_ERROR)
        deadline = time.monotonic() + 2.0
        while stub.scheduler_running() and stub.ticks() < ticks + 2 and time.monotonic() < deadline:
            time.sleep(0.001)

    return dev, Harness(advance=time.sleep, disconnect=disconnect, cleanup=stub.reset, period_s=0.001)


def _make_hardware():
    if os.environ.get("HAPBRIDGE_HARDWARE") != "1":
        pytest.skip("real Phantom Omni / Touch tests need HAPBRIDGE_HARDWARE=1 and the device connected")
    options = {}
    if os.environ.get("HAPBRIDGE_OMNI_LIBRARY"):
        options["library_path"] = os.environ["HAPBRIDGE_OMNI_LIBRARY"]
    dev = registry.create("phantom-omni", options)

    def disconnect():
        # Pulling the cable needs a person; the stub case covers the code path.
        pytest.skip("disconnecting a real Omni / Touch cannot be automated")

    return dev, Harness(advance=time.sleep, disconnect=disconnect, period_s=0.001)


FACTORIES = [
    DeviceFactory("omni-stub", _make_stub),
    DeviceFactory("omni-hardware", _make_hardware, marks=[pytest.mark.hardware]),
]
