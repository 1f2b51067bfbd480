"""Force sensing through CAN strain-gauge amplifiers (registry type
``force-sensor-can``), one arbitration id per channel, payload of
:mod:`.can_protocol`, any python-can interface.

Example site config::

    [slave.device.force_sensor]
    type = "force-sensor-can"
    interface = "socketcan"      # "slcan", "pcan", "virtual", "udp_multicast", ...
    channel = "can0"
    bitrate = 1000000
    can_ids = [0x180, 0x181, 0x182]
    calibration_file = "amp_calibration.toml"

A silent amplifier (unplugged from a live bus) shows as
:class:`DeviceTimeoutError` after ``stale_ms``; a bus that fails (adapter
gone) as :class:`DeviceDisconnectedError`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from hapbridge.drivers.base import monotonic_ns
from hapbridge.drivers.force_sensor.calibration import Calibration
from hapbridge.drivers.force_sensor.can_protocol import CanIdMap
from hapbridge.drivers.force_sensor.sensor_base import StreamingForceSensor
from hapbridge.drivers.force_sensor.serial_daq import open_error
from hapbridge.errors import ConfigError, DeviceDisconnectedError, DeviceNotFoundError
from hapbridge.validate import check_integer


class CanForceSensor(StreamingForceSensor):
    """Load cells behind CAN strain-gauge amplifiers.

    Parameters
    ----------
    interface : str
        python-can interface name.
    channel : str
        Interface channel (``can0``, ``/dev/ttyACM0@115200`` for slcan,
        ``PCAN_USBBUS1``, a virtual bus name, a multicast group).
    can_ids : list of int
        Arbitration id of each channel (the channel count).
    bitrate : int, optional
        Bus bit rate (bit/s); omitted for interfaces that do not take it.
    extended_id : bool
        29-bit ids.
    bus_options : table
        Extra keyword arguments for ``can.Bus`` (e.g. ``tty_baudrate``).
    calibration, rate_hz, stale_ms, open_timeout_s, saturation_counts, raw_counts
        See :class:`~.sensor_base.StreamingForceSensor`.
    """

    type_name = "force-sensor-can"
    timestamp_bits = 16

    def __init__(self, interface: str, channel: str, can_ids: list[int], bitrate: int | None = None,
                 extended_id: bool = False, bus_options: Mapping[str, Any] | None = None,
                 calibration: Calibration | None = None, rate_hz: float = 1000.0, stale_ms: float = 20.0,
                 open_timeout_s: float = 1.0, saturation_counts: int = (1 << 23) - 1,
                 raw_counts: bool = False) -> None:
        key = "device(force-sensor-can)"
        if not isinstance(interface, str) or not interface:
            raise ConfigError(f"{key}.interface", interface, "must be a python-can interface name")
        if not isinstance(channel, (str, int)) or isinstance(channel, bool):
            raise ConfigError(f"{key}.channel", channel, "must be a string")
        if bitrate is not None:
            check_integer(f"{key}.bitrate", bitrate, minimum=1)     # bit/s
        if bus_options is not None and not isinstance(bus_options, Mapping):
            raise ConfigError(f"{key}.bus_options", bus_options, "must be a table")
        if not isinstance(can_ids, (list, tuple)):
            raise ConfigError(f"{key}.can_ids", can_ids, "must be an array of CAN ids, one per channel")
        self.ids = CanIdMap(can_ids, extended=bool(extended_id))
        super().__init__(n_channels=self.ids.n_channels, calibration=calibration, rate_hz=rate_hz,
                         stale_ms=stale_ms, open_timeout_s=open_timeout_s, saturation_counts=saturation_counts,
                         raw_counts=raw_counts,
                         model="FUTEK LLB-130 via CAN amplifier")
        self.interface = interface
        self.channel = channel
        self.bitrate = bitrate
        self.bus_options = dict(bus_options or {})
        self._bus = None

    @classmethod
    def from_config(cls, options, *, clock=None, base_dir=None):
        opts = dict(options)
        if "n_channels" in opts:
            raise ConfigError("device(force-sensor-can).n_channels", opts["n_channels"],
                              "is given by the length of can_ids")
        return super().from_config(opts, clock=clock, base_dir=base_dir)

    def _connect(self) -> None:
        import can

        self.ids = CanIdMap(self.ids.can_ids, extended=self.ids.extended)
        kwargs = dict(self.bus_options)
        if self.bitrate is not None:
            kwargs["bitrate"] = self.bitrate
        where = f"CAN {self.interface}:{self.channel}"
        try:
            self._bus = can.Bus(interface=self.interface, channel=self.channel,
                                can_filters=self.ids.filters(), **kwargs)
        except can.CanInterfaceNotImplementedError as exc:
            raise DeviceNotFoundError(f"{where}: python-can interface not available ({exc})") from exc
        except (can.CanError, OSError, ValueError) as exc:
            cause = exc.__cause__ if isinstance(exc.__cause__, OSError) else exc
            err = open_error(where, cause)
            raise err from exc

    def _disconnect(self) -> None:
        b, self._bus = self._bus, None
        if b is not None:
            try:
                b.shutdown()
            except Exception:
                pass

    def _poll(self) -> None:
        import can

        b = self._bus
        if b is None:
            raise DeviceDisconnectedError(f"CAN {self.interface}:{self.channel}: bus closed")
        try:
            msg = b.recv(self.poll_timeout_s)
        except (can.CanError, OSError) as exc:
            raise DeviceDisconnectedError(f"CAN {self.interface}:{self.channel}: receive failed ({exc})") from exc
        while msg is not None:
            r = self.ids.decode_message(msg)
            if r is not None:
                now = monotonic_ns()
                with self._lock:
                    self._ingest_locked(r.channel, r.counts, r.seq, r.timestamp_us, r.status, now)
            try:
                msg = b.recv(0.0)
            except (can.CanError, OSError) as exc:
                raise DeviceDisconnectedError(f"CAN {self.interface}:{self.channel}: receive failed ({exc})") from exc

    def transport_stats(self) -> dict[str, int]:
        return self.ids.stats()


__all__ = ["CanForceSensor"]
