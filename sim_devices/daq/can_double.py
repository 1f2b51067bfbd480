"""CAN strain-gauge amplifiers emulated on a python-can bus (see the package docstring)."""

from __future__ import annotations

import threading
from collections.abc import Sequence

from hapbridge.drivers.force_sensor import can_protocol
from hapbridge.drivers.force_sensor.calibration import Calibration
from hapbridge.sim_devices.daq.signal import (
    ForceProfile,
    LoadCellSignal,
    example_calibration,
)
from hapbridge.sim_devices.daq.stream import FrameStream


class CanAmplifierDouble(FrameStream):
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
