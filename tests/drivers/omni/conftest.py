"""Fixtures: the compiled libHD stub (built once into tests/_build/omni) and a
reset of its global state around every test."""

from __future__ import annotations

from pathlib import Path

import pytest

from hapbridge.sim_devices.omni_stub.build import build
from hapbridge.sim_devices.omni_stub.control import StubControl

BUILD_DIR = Path(__file__).resolve().parents[2] / "_build" / "omni"


@pytest.fixture(scope="session")
def stub_path() -> Path:
    return build(BUILD_DIR)


@pytest.fixture
def stub(stub_path):
    control = StubControl(stub_path)
    control.reset()
    yield control
    control.reset()


@pytest.fixture
def make_device(stub, stub_path):
    """Build OmniDevices on the stub; whatever a test leaves open is closed."""
    from hapbridge.drivers import registry

    made = []

    def make(**options):
        dev = registry.create("phantom-omni", {"library_path": str(stub_path), "stall_timeout_s": 0.5, **options})
        made.append(dev)
        return dev

    yield make
    for dev in made:
        dev.close()
