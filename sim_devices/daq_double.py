"""Wire-level doubles of the force-sensor DAQs, so the real drivers run against them.

- :class:`PtyDaqDouble`: the microcontroller ADC of :mod:`...drivers.force_sensor.serial_protocol`
  on a pseudo-terminal (``pty.openpty()``, raw mode): a thread writes frames at
  ``rate_hz`` to the master side; the driver opens :attr:`PtyDaqDouble.port`.
- :class:`CanAmplifierDouble`: CAN strain-gauge amplifiers of
  :mod:`...drivers.force_sensor.can_protocol` on any python-can bus (``virtual``
  in one process, ``udp_multicast`` across processes).

Both produce a simulated load-cell signal, per channel ``c`` and frame ``k`` at
device time ``t_k = k / rate_hz``::

    counts_c = round(offset_c + f_c(t_k) / (sign_c * scale_c) + noise_counts * N(0, 1))

(the inverse of the driver's calibration; noise from a seeded generator),
clipped to the 24-bit ADC range with the saturation bit set when clipped.

Faults, as in the lab: :meth:`freeze` (firmware stops streaming, port stays
open), :meth:`repeat` (firmware keeps resending the same frame),
:meth:`unplug` (USB gone: the pty closes), :meth:`inject_garbage`,
:meth:`corrupt_next` (bad CRC), :meth:`saturate` (overload). NaN cannot
appear on the wire (integer counts), saturated counts can.

Run standalone for manual tests of the CLI::

    python -m hapbridge.sim_devices.daq_double serial --force-n 2.5
    hapbridge devices probe force-sensor-serial --option port=/dev/pts/7 --option raw_counts=true
"""

from __future__ import annotations

import argparse
import os
import pty
import sys
import threading
import time
import tty
from collections.abc import Callable, Sequence

import numpy as np

from ..drivers.force_sensor import can_protocol, serial_protocol
from ..drivers.force_sensor.calibration import Calibration, ChannelCalibration

ForceProfile = Callable[[float], Sequence[float]]
"""Channel forces (N), shape (n_channels,), as a function of device time (s)."""

ADC_MAX = serial_protocol.COUNTS_24BIT_MAX
ADC_MIN = serial_protocol.COUNTS_24BIT_MIN


def example_calibration(n_channels: int = 1, offset_counts: float = 12000.0) -> Calibration:
    """The double's default calibration: an LLB-130-like chain with example values.

    10 lb (44.48 N) capacity, 1 mV/V, 5 V excitation, gain 128, a bipolar 24-bit
    ADC with 2.5 V full scale (2**23 / 2.5 counts/V). These are *examples*, not
    the lab's sheet (which is unconfirmed): scale ~ 2.07e-5 N/count.
    """
    from ..drivers.force_sensor.calibration import sheet_scale_n_per_count

    scale = sheet_scale_n_per_count(44.48, 1.0, 5.0, 128.0, 2 ** 23 / 2.5)
    return Calibration(tuple(ChannelCalibration(axis=c % 3, sign=1, offset_counts=offset_counts + 500.0 * c,
                                                scale_n_per_count=scale, source="sheet")
                             for c in range(n_channels)))


class LoadCellSignal:
    """Counts a DAQ would read for a given force profile.

    Parameters
    ----------
    calibration : Calibration
        The chain's true calibration (the double inverts it).
    force_n : callable or float or sequence
        Channel forces (N) as a function of time, or constant.
    noise_counts : float
        Standard deviation of the Gaussian noise (counts).
    seed : int
    """

    def __init__(self, calibration: Calibration, force_n: ForceProfile | float | Sequence[float] = 0.0,
                 noise_counts: float = 0.0, seed: int = 0) -> None:
        self.calibration = calibration
        self.n_channels = calibration.n_channels
        self.noise_counts = float(noise_counts)
        self.rng = np.random.default_rng(seed)
        self.set_force(force_n)
        self.saturated = False

    def set_force(self, force_n: ForceProfile | float | Sequence[float]) -> None:
        """Change the force profile (callable of time, or a constant)."""
        if callable(force_n):
            self._profile = force_n
        else:
            const = np.broadcast_to(np.asarray(force_n, dtype=float), (self.n_channels,)).copy()
            self._profile = lambda t, c=const: c

    def counts(self, t_s: float) -> tuple[list[int], bool]:
        """Counts per channel at device time ``t_s`` and whether any saturated."""
        f = np.asarray(self._profile(t_s), dtype=float).reshape(self.n_channels)
        c = self.calibration.counts_for(f)
        if self.noise_counts > 0:
            c = c + self.noise_counts * self.rng.standard_normal(self.n_channels)
        if self.saturated:
            c = np.full(self.n_channels, float(ADC_MAX))
        c = np.rint(np.nan_to_num(c, nan=0.0, posinf=ADC_MAX, neginf=ADC_MIN))
        clipped = bool(((c >= ADC_MAX) | (c <= ADC_MIN)).any())
        c = np.clip(c, ADC_MIN, ADC_MAX)
        return [int(x) for x in c], clipped


class _StreamThread:
    """Paces frames to absolute deadlines ``t0 + k / rate_hz``; when late, sends the
    frames due in one burst (up to ``max_burst``; beyond that conversions are
    skipped and the seq jumps, as an ADC whose FIFO overflowed)."""

    max_burst = 50

    def __init__(self, rate_hz: float) -> None:
        if not rate_hz > 0:
            raise ValueError("rate_hz must be > 0")
        self.rate_hz = float(rate_hz)
        self.k = 0
        self.frames_sent = 0
        self.frames_dropped = 0
        self._streaming = threading.Event()
        self._streaming.set()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.repeat_frames = False

    def start(self) -> None:
        self._t0 = time.perf_counter()
        self._thread = threading.Thread(target=self._loop, name=type(self).__name__, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        while not self._stop.is_set():
            if not self._streaming.is_set() or self.repeat_frames:
                if self.repeat_frames and self._streaming.is_set() and self.k > 0:
                    self._emit(self.k - 1, (self.k - 1) * period)  # the same seq again
                    time.sleep(period)
                else:
                    self._streaming.wait(0.01)
                self._t0 = time.perf_counter() - self.k * period  # resume without a burst
                continue
            now = time.perf_counter()
            due = int((now - self._t0) * self.rate_hz) + 1
            if due - self.k > self.max_burst:
                skipped = due - self.k - self.max_burst
                self.k += skipped
                self.frames_dropped += skipped
            while self.k < due and not self._stop.is_set():
                if not self._emit(self.k, self.k * period):
                    return
                self.k += 1
            delay = self._t0 + self.k * period - time.perf_counter()
            time.sleep(min(max(delay, 0.0002), 0.01))

    def _emit(self, k: int, t_s: float) -> bool:
        raise NotImplementedError

    def freeze(self) -> None:
        """Stop streaming (the firmware hangs; the transport stays up)."""
        self._streaming.clear()

    def resume(self) -> None:
        self._streaming.set()

    def repeat(self, on: bool = True) -> None:
        """Keep resending the current frame (same seq) instead of new ones."""
        self.repeat_frames = on

    def stop(self) -> None:
        self._stop.set()
        self._streaming.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=1.0)
        self._thread = None


class PtyDaqDouble(_StreamThread):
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


class CanAmplifierDouble(_StreamThread):
    """CAN strain-gauge amplifiers on a python-can bus (see the module doc).

    Parameters
    ----------
    interface, channel : str
        python-can bus to send on (``"virtual"``, ``"udp_multicast"``, ...).
    can_ids : sequence of int
        One id per channel.
    rate_hz, force_n, calibration, noise_counts, seed, start
        As :class:`PtyDaqDouble`.
    """

    def __init__(self, interface: str, channel: str, can_ids: Sequence[int], rate_hz: float = 1000.0,
                 force_n: ForceProfile | float | Sequence[float] = 0.0, calibration: Calibration | None = None,
                 noise_counts: float = 0.0, seed: int = 0, start: bool = True) -> None:
        import can

        super().__init__(rate_hz)
        self.can_ids = list(can_ids)
        self.calibration = calibration if calibration is not None else example_calibration(len(self.can_ids))
        if self.calibration.n_channels != len(self.can_ids):
            raise ValueError("one CAN id per calibrated channel")
        self.signal = LoadCellSignal(self.calibration, force_n, noise_counts, seed)
        self.bus = can.Bus(interface=interface, channel=channel)
        self._status = 0
        self._block = threading.Lock()
        self.plugged = True
        if start:
            self.start()

    def _emit(self, k: int, t_s: float) -> bool:
        import can

        counts, clipped = self.signal.counts(t_s)
        status = self._status | (can_protocol.STATUS_SATURATED if clipped else 0)
        t_us = int(t_s * 1e6)
        with self._block:
            if not self.plugged:
                return False
            for cid, c in zip(self.can_ids, counts):
                msg = can.Message(arbitration_id=cid, is_extended_id=cid > 0x7FF,
                                  data=can_protocol.encode_payload(c, k, status, t_us))
                try:
                    self.bus.send(msg)
                except can.CanError:
                    self.frames_dropped += 1
                    continue
                self.frames_sent += 1
        return True

    def saturate(self, on: bool = True) -> None:
        self.signal.saturated = on

    def set_force(self, force_n) -> None:
        self.signal.set_force(force_n)

    def unplug(self) -> None:
        """The amplifiers lose power: nothing more on the bus."""
        self.stop()
        with self._block:
            if self.plugged:
                self.plugged = False
                self.bus.shutdown()

    def close(self) -> None:
        self.unplug()

    def __enter__(self) -> "CanAmplifierDouble":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def main(argv: list[str] | None = None) -> int:
    """Run a DAQ double until interrupted (or ``--duration-s``)."""
    p = argparse.ArgumentParser(prog="python -m hapbridge.sim_devices.daq_double", description=main.__doc__)
    p.add_argument("transport", choices=["serial", "can"])
    p.add_argument("--channels", type=int, default=1)
    p.add_argument("--rate-hz", type=float, default=1000.0)
    p.add_argument("--force-n", type=float, default=0.0, help="constant force on every channel (N)")
    p.add_argument("--noise-counts", type=float, default=0.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--interface", default="virtual", help="python-can interface (can)")
    p.add_argument("--channel", default="hapbridge-daq", help="python-can channel (can)")
    p.add_argument("--can-ids", default="0x180", help="comma-separated ids (can)")
    p.add_argument("--duration-s", type=float, default=0.0, help="stop after this long (0: run until Ctrl-C)")
    a = p.parse_args(argv)
    if a.transport == "serial":
        dbl = PtyDaqDouble(a.channels, a.rate_hz, a.force_n, noise_counts=a.noise_counts, seed=a.seed)
        print(dbl.port, flush=True)
    else:
        ids = [int(x, 0) for x in a.can_ids.split(",")]
        dbl = CanAmplifierDouble(a.interface, a.channel, ids, a.rate_hz, a.force_n,
                                 noise_counts=a.noise_counts, seed=a.seed)
        print(f"{a.interface}:{a.channel} ids {[hex(i) for i in ids]}", flush=True)
    try:
        if a.duration_s > 0:
            time.sleep(a.duration_s)
        else:
            while True:
                time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        dbl.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
