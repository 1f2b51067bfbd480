"""Fixtures of the command tests: the compiled libHD stub (reset around each test)."""

from __future__ import annotations

from pathlib import Path

import pytest

from hapbridge.sim_devices.omni_stub.build import build
from hapbridge.sim_devices.omni_stub.control import StubControl

BUILD_DIR = Path(__file__).resolve().parents[1] / "_build" / "omni"


@pytest.fixture
def stub():
    """``(library path, StubControl)`` of the libHD stub."""
    path = build(BUILD_DIR)
    control = StubControl(path)
    control.reset()
    yield path, control
    control.reset()
