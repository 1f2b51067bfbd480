"""Shared fixtures of the Falcon tests: a random firmware image (never Novint's file)."""

import numpy as np
import pytest


@pytest.fixture
def firmware_bytes():
    """8492 random bytes, the size of nvent_firmware.bin, seeded."""
    return np.random.default_rng(1234).integers(0, 256, 8492, dtype=np.uint8).tobytes()


@pytest.fixture
def firmware_file(tmp_path, firmware_bytes):
    path = tmp_path / "test_firmware.bin"
    path.write_bytes(firmware_bytes)
    return str(path)
