"""Typed handle on the stub's ``stub_*`` functions (they do not exist in libHD).

Per-device controls act on the selected device (:meth:`StubControl.select`;
device 0, configuration ``"Default Device"``, after a reset).

Tests, the contract factory and the benchmark drive the simulated stylus and
inject faults through this; the driver itself never uses it.
"""

from __future__ import annotations

import ctypes
import os
from ctypes import c_char_p, c_double, c_int, c_long, c_uint, c_uint32, c_ulonglong
from pathlib import Path

import numpy as np

_SIGNATURES = (
    ("stub_reset", None, []),
    ("stub_set_model", None, [c_char_p]),
    ("stub_set_nominal_max_force", None, [c_double]),
    ("stub_set_plant", None, [c_double, c_double]),
    ("stub_set_hand_force", None, [c_double, c_double, c_double]),
    ("stub_set_state_mm", None, [c_double] * 6),
    ("stub_get_state_mm", None, [ctypes.POINTER(c_double), ctypes.POINTER(c_double)]),
    ("stub_get_applied_force", None, [ctypes.POINTER(c_double)]),
    ("stub_set_gimbal", None, [c_double, c_double, c_double]),
    ("stub_set_buttons", None, [c_int]),
    ("stub_set_calibration_needed", None, [c_int]),
    ("stub_inject_error", None, [c_uint]),
    ("stub_clear_errors", None, []),
    ("stub_stall_scheduler", None, [c_int]),
    ("stub_get_tick_count", c_ulonglong, []),
    ("stub_missed_ticks", c_ulonglong, []),
    ("stub_scheduler_running", c_int, []),
    ("stub_scheduled_count", c_int, []),
    ("stub_call_count", c_long, [c_char_p]),
    ("stub_callback_durations", c_int, [ctypes.POINTER(c_uint32), c_int]),
    ("stub_callback_calls", c_ulonglong, []),
    ("stub_add_device", c_int, [c_char_p]),
    ("stub_select", c_int, [c_int]),
    ("stub_force_output_enabled", c_int, []),
)


class StubControl:
    """The stub library's test controls.

    Parameters
    ----------
    library_path : path
        The compiled stub (:func:`hapbridge.sim_devices.omni_stub.build.build`).
        Loading the same path as the driver gives the same library instance
        (the dynamic loader shares it), so both see one simulated device.
    """

    def __init__(self, library_path: str | os.PathLike) -> None:
        self.path = Path(library_path)
        self.lib = ctypes.CDLL(os.fspath(library_path))
        for name, restype, argtypes in _SIGNATURES:
            fn = getattr(self.lib, name)
            fn.restype = restype
            fn.argtypes = argtypes

    def reset(self) -> None:
        """Stop the servo thread and restore every default and counter."""
        self.lib.stub_reset()

    def set_model(self, model: str) -> None:
        self.lib.stub_set_model(model.encode())

    def set_nominal_max_force(self, force_n: float) -> None:
        self.lib.stub_set_nominal_max_force(force_n)

    def set_plant(self, mass_kg: float, damping_ns_per_m: float) -> None:
        self.lib.stub_set_plant(mass_kg, damping_ns_per_m)

    def set_hand_force(self, force_n) -> None:
        fx, fy, fz = (float(v) for v in force_n)
        self.lib.stub_set_hand_force(fx, fy, fz)

    def set_state_mm(self, position_mm, velocity_mm_s=(0.0, 0.0, 0.0)) -> None:
        self.lib.stub_set_state_mm(*(float(v) for v in position_mm), *(float(v) for v in velocity_mm_s))

    def state_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """(position mm, velocity mm/s) of the simulated stylus now."""
        p, v = (c_double * 3)(), (c_double * 3)()
        self.lib.stub_get_state_mm(p, v)
        return np.array(p), np.array(v)

    def applied_force_n(self) -> np.ndarray:
        """The force the simulated motors exert now (N)."""
        f = (c_double * 3)()
        self.lib.stub_get_applied_force(f)
        return np.array(f)

    def set_gimbal(self, angles_rad) -> None:
        self.lib.stub_set_gimbal(*(float(a) for a in angles_rad))

    def set_buttons(self, mask: int) -> None:
        self.lib.stub_set_buttons(mask)

    def set_calibration_needed(self, needed: bool) -> None:
        self.lib.stub_set_calibration_needed(int(needed))

    def inject_error(self, code: int) -> None:
        """HD_COMM_ERROR / HD_DEVICE_FAULT persist; other codes fail the next hdEndFrame."""
        self.lib.stub_inject_error(code)

    def clear_errors(self) -> None:
        self.lib.stub_clear_errors()

    def stall(self, stalled: bool = True) -> None:
        self.lib.stub_stall_scheduler(int(stalled))

    def ticks(self) -> int:
        return int(self.lib.stub_get_tick_count())

    def missed_ticks(self) -> int:
        return int(self.lib.stub_missed_ticks())

    def scheduler_running(self) -> bool:
        return bool(self.lib.stub_scheduler_running())

    def scheduled_count(self) -> int:
        return int(self.lib.stub_scheduled_count())

    def calls(self, name: str) -> int:
        """How many times the libHD function ``name`` was called since the last reset."""
        n = int(self.lib.stub_call_count(name.encode()))
        if n < 0:
            raise KeyError(f"the stub does not count {name!r}")
        return n

    def force_output_enabled(self) -> bool:
        """HD_FORCE_OUTPUT of the selected device."""
        return bool(self.lib.stub_force_output_enabled())

    def add_device(self, name: str) -> int:
        """Add a device configuration (like PHANToMConfiguration) and select it."""
        k = int(self.lib.stub_add_device(name.encode()))
        if k < 0:
            raise ValueError(f"the stub has no room for device {name!r}")
        return k

    def select(self, index: int) -> None:
        """Direct the per-device controls to device ``index`` (0: the default device)."""
        if self.lib.stub_select(index) < 0:
            raise ValueError(f"the stub has no device {index}")

    def callback_durations_ns(self, n: int = 65536) -> np.ndarray:
        """Durations (ns) of the last ``n`` asynchronous callback calls, oldest first."""
        buf = (c_uint32 * n)()
        got = self.lib.stub_callback_durations(buf, n)
        return np.frombuffer(buf, dtype=np.uint32, count=got).copy()

    def callback_calls(self) -> int:
        return int(self.lib.stub_callback_calls())
