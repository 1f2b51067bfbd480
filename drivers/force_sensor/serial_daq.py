"""A force-sensor DAQ on USB serial: a microcontroller ADC streaming the
frames of :mod:`.serial_protocol` (registry type ``force-sensor-serial``).

Example site config::

    [slave.device.force_sensor]
    type = "force-sensor-serial"
    port = "/dev/ttyACM0"
    n_channels = 1
    rate_hz = 1000.0
    stale_ms = 20.0
    calibration_file = "llb130_slave1.toml"

Staleness, saturation and disconnect rules: see :mod:`.sensor_base`.
"""

from __future__ import annotations

import errno

from hapbridge.drivers.base import monotonic_ns
from hapbridge.drivers.force_sensor.calibration import Calibration
from hapbridge.drivers.force_sensor.sensor_base import StreamingForceSensor
from hapbridge.drivers.force_sensor.serial_protocol import Frame, StreamDecoder
from hapbridge.errors import (
    ConfigError,
    DeviceBusyError,
    DeviceDisconnectedError,
    DeviceIOError,
    DeviceNotFoundError,
    DevicePermissionError,
)
from hapbridge.validate import check_integer

_NOT_FOUND = {errno.ENOENT, errno.ENODEV, errno.ENXIO}
_PERMISSION = {errno.EACCES, errno.EPERM}
_BUSY = {errno.EBUSY, errno.EAGAIN, errno.EWOULDBLOCK}


def open_error(port: str, exc: BaseException) -> DeviceIOError:
    """Map an exception from opening a serial port to the project's tree."""
    code = getattr(exc, "errno", None)
    if code in _NOT_FOUND:
        return DeviceNotFoundError(f"serial port {port} not found ({exc})")
    if code in _PERMISSION:
        return DevicePermissionError(f"no permission to open {port} ({exc})")
    if code in _BUSY:
        return DeviceBusyError(f"{port} is held by another process or driver ({exc})")
    return DeviceIOError(f"cannot open {port}: {exc}")


class SerialForceSensor(StreamingForceSensor):
    """Load cell(s) read by a microcontroller ADC on a serial port.

    Parameters
    ----------
    port : str
        Serial device (``/dev/ttyACM0``; a pty for the double).
    n_channels : int
        Channels per frame (must match the firmware).
    baudrate : int
        Ignored by USB CDC-ACM, used by a UART bridge.
    exclusive : bool
        Lock the port (``flock``) so a second process gets a busy error.
    calibration, rate_hz, stale_ms, open_timeout_s, saturation_counts, raw_counts
        See :class:`~.sensor_base.StreamingForceSensor`.
    """

    type_name = "force-sensor-serial"
    timestamp_bits = 32

    def __init__(self, port: str, n_channels: int = 1, baudrate: int = 115200, exclusive: bool = True,
                 calibration: Calibration | None = None, rate_hz: float = 1000.0, stale_ms: float = 20.0,
                 open_timeout_s: float = 1.0, saturation_counts: int = (1 << 23) - 1,
                 raw_counts: bool = False) -> None:
        if not isinstance(port, str) or not port:
            raise ConfigError("device(force-sensor-serial).port", port, "must be a serial device path")
        check_integer("device(force-sensor-serial).baudrate", baudrate, minimum=1)
        super().__init__(n_channels=n_channels, calibration=calibration, rate_hz=rate_hz, stale_ms=stale_ms,
                         open_timeout_s=open_timeout_s, saturation_counts=saturation_counts, raw_counts=raw_counts,
                         model="FUTEK LLB-130 via serial DAQ")
        self.port = port
        self.baudrate = baudrate
        self.exclusive = bool(exclusive)
        self._serial = None
        self.decoder = StreamDecoder(n_channels)

    def _connect(self) -> None:
        import serial

        self.decoder = StreamDecoder(self.n_channels)
        try:
            self._serial = serial.Serial(self.port, self.baudrate, timeout=self.poll_timeout_s,
                                         exclusive=self.exclusive)
        except (serial.SerialException, OSError) as exc:
            raise open_error(self.port, exc) from exc
        self._serial.reset_input_buffer()

    def _disconnect(self) -> None:
        s, self._serial = self._serial, None
        if s is not None:
            try:
                s.close()
            except Exception:
                pass

    def _on_frame(self, frame: Frame) -> None:
        now = monotonic_ns()
        with self._lock:
            for c, counts in enumerate(frame.counts):
                self._ingest_locked(c, counts, frame.seq, frame.timestamp_us, frame.status, now)

    def _poll(self) -> None:
        s = self._serial
        if s is None:
            raise DeviceDisconnectedError(f"{self.port}: port closed")
        try:
            data = s.read(max(1, s.in_waiting))
        except Exception as exc:  # serial.SerialException, OSError (EIO when unplugged)
            raise DeviceDisconnectedError(f"{self.port}: read failed, device unplugged? ({exc})") from exc
        if data:
            self.decoder.feed_into(data, self._on_frame)

    def transport_stats(self) -> dict[str, int]:
        return self.decoder.stats.as_dict()


__all__ = ["SerialForceSensor", "open_error"]
