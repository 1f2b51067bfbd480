"""The serial DAQ microcontroller emulated on a pty (see the package docstring)."""

from __future__ import annotations

import os
import pty
import threading
import time
import tty
from collections.abc import Sequence

import numpy as np

from hapbridge.drivers.force_sensor import serial_protocol
from hapbridge.drivers.force_sensor.calibration import Calibration
from hapbridge.sim_devices.daq.signal import (
    ForceProfile,
    LoadCellSignal,
    example_calibration,
)
from hapbridge.sim_devices.daq.stream import FrameStream


class PtyDaqDouble(FrameStream):
    """The serial DAQ's microcontroller, emulated on a pty (see the module doc).

    Parameters
    ----------
    n_channels : int
    rate_hz : float
        Frames per second (1-2 kHz like the firmware).
    force_n : callable or float or sequence
        Channel forces (N) over device time (s).
    calibration : Calibration, optional
        Default :func:`example_calibration`.
    noise_counts : float
    seed : int
    start : bool
        Start streaming at once.

    Attributes
    ----------
    port : str
        Path of the pty's slave side, for the driver's ``port`` option.
    """

    def __init__(self, n_channels: int = 1, rate_hz: float = 1000.0,
                 force_n: ForceProfile | float | Sequence[float] = 0.0, calibration: Calibration | None = None,
                 noise_counts: float = 0.0, seed: int = 0, start: bool = True) -> None:
        super().__init__(rate_hz)
        self.calibration = calibration if calibration is not None else example_calibration(n_channels)
        self.signal = LoadCellSignal(self.calibration, force_n, noise_counts, seed)
        self.n_channels = self.calibration.n_channels
        self.master_fd, self.slave_fd = pty.openpty()
        tty.setraw(self.slave_fd)
        os.set_blocking(self.master_fd, False)
        self.port = os.ttyname(self.slave_fd)
        self._wlock = threading.Lock()
        self._corrupt = 0
        self._status = 0
        self.plugged = True
        self.write_ns = np.zeros(1 << 16, dtype=np.int64)  # host time each seq was written (latency benchmark)
        if start:
            self.start()

    # --- the firmware loop --------------------------------------------------------

    def _emit(self, k: int, t_s: float) -> bool:
        counts, clipped = self.signal.counts(t_s)
        status = self._status | (serial_protocol.STATUS_SATURATED if clipped else 0)
        frame = serial_protocol.encode_frame(k, int(t_s * 1e6), counts, status)
        if self._corrupt > 0:
            self._corrupt -= 1
            frame = frame[:-1] + bytes([frame[-1] ^ 0x5A])
        self.write_ns[k & 0xFFFF] = time.perf_counter_ns()  # stamped before the bytes can be read
        return self._write(frame, frame_count=1)

    def _write(self, data: bytes, frame_count: int = 0) -> bool:
        with self._wlock:
            if not self.plugged:
                return False
            try:
                os.write(self.master_fd, data)
            except BlockingIOError:
                self.frames_dropped += frame_count  # nobody reads: the USB buffer is full
                return True
            except OSError:
                return False
        self.frames_sent += frame_count
        return True

    def unread_bytes(self) -> int:
        """Bytes written but not yet read by whoever holds the port (``FIONREAD``)."""
        import fcntl
        import struct
        import termios

        with self._wlock:
            if not self.plugged:
                return 0
            buf = fcntl.ioctl(self.slave_fd, termios.FIONREAD, b"\0\0\0\0")
        return struct.unpack("i", buf)[0]

    # --- faults -------------------------------------------------------------------

    def inject_garbage(self, data: bytes) -> None:
        """Write arbitrary bytes between frames."""
        self._write(bytes(data))

    def corrupt_next(self, n: int = 1) -> None:
        """Flip bits in the CRC of the next ``n`` frames."""
        self._corrupt += int(n)

    def saturate(self, on: bool = True) -> None:
        """Overload: counts stuck at the ADC's full scale."""
        self.signal.saturated = on

    def set_status(self, bits: int) -> None:
        """Status bits sent with every frame (e.g. ADC fault 0x02)."""
        self._status = int(bits)

    def set_force(self, force_n) -> None:
        self.signal.set_force(force_n)

    def unplug(self) -> None:
        """The USB cable is pulled: the pty goes away (driver reads fail)."""
        self.stop()
        with self._wlock:
            if self.plugged:
                self.plugged = False
                for fd in (self.master_fd, self.slave_fd):
                    try:
                        os.close(fd)
                    except OSError:
                        pass

    def close(self) -> None:
        self.unplug()

    def __enter__(self) -> "PtyDaqDouble":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
