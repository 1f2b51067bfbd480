"""CAN mapping of strain-gauge amplifiers (pure payload <-> reading).

Each amplifier channel sends one classic CAN data frame per conversion on its
own arbitration id (configurable per channel, 11-bit by default). The 8-byte
payload, little-endian (see ``docs/force_daq.md``)::

    byte  size  field
    0     4     counts        int32, ADC counts (24-bit sign-extended)
    4     1     seq           uint8, +1 per conversion, wraps
    5     1     status        bit 0 saturated, bit 1 ADC fault, bit 2 reset
    6     2     timestamp_us  uint16, amplifier clock (us), wraps every 65.536 ms

The CAN controller's own CRC-15 protects the frame on the wire, so the payload
carries no checksum of its own; a frame with DLC != 8, a remote frame or an
error frame is refused.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass

from hapbridge.errors import ConfigError, ProtocolError
from hapbridge.validate import check_integer

PAYLOAD = struct.Struct("<iBBH")
DLC = PAYLOAD.size  # 8

STATUS_SATURATED = 0x01
STATUS_ADC_FAULT = 0x02
STATUS_RESET = 0x04


@dataclass(frozen=True, slots=True)
class CanReading:
    """One decoded amplifier frame.

    Attributes
    ----------
    channel : int
        Index of the channel (position of its id in the id map).
    counts : int
    seq : int
        uint8.
    status : int
    timestamp_us : int
        uint16 amplifier clock (us).
    """

    channel: int
    counts: int
    seq: int
    status: int
    timestamp_us: int


def encode_payload(counts: int, seq: int, status: int = 0, timestamp_us: int = 0) -> bytes:
    """Pack the 8-byte payload (what an amplifier sends)."""
    counts = int(counts)
    if not -(1 << 31) <= counts < (1 << 31):
        raise ProtocolError(f"count {counts} does not fit in int32")
    return PAYLOAD.pack(counts, seq & 0xFF, status & 0xFF, timestamp_us & 0xFFFF)


def decode_payload(data: bytes | bytearray | memoryview) -> tuple[int, int, int, int]:
    """Unpack a payload into ``(counts, seq, status, timestamp_us)``.

    Raises
    ------
    ProtocolError
        When the payload is not exactly 8 bytes.
    """
    if len(data) != DLC:
        raise ProtocolError(f"payload has {len(data)} bytes; the amplifier frame has {DLC}")
    return PAYLOAD.unpack(bytes(data))


class CanIdMap:
    """Arbitration id -> channel index, with per-channel sequence tracking.

    Parameters
    ----------
    can_ids : sequence of int
        One id per channel, all different; 11-bit (<= 0x7FF) unless
        ``extended``, then 29-bit.
    extended : bool

    Attributes
    ----------
    seq_gaps, frames_lost, repeated, foreign, malformed : int
        Counters: jumps in a channel's seq and the frames skipped, repeated
        seq, frames on ids not ours, and our ids with a bad payload.
    """

    def __init__(self, can_ids: Sequence[int], *, extended: bool = False) -> None:
        limit = 0x1FFFFFFF if extended else 0x7FF
        ids = list(can_ids)
        if not ids:
            raise ConfigError("device.can_ids", ids, "needs one CAN id per channel")
        for i in ids:
            check_integer("device.can_ids", i, minimum=0, maximum=limit)
        if len(set(ids)) != len(ids):
            raise ConfigError("device.can_ids", ids, "ids must all be different")
        self.can_ids = tuple(ids)
        self.extended = extended
        self._index = {cid: k for k, cid in enumerate(ids)}
        self._last_seq: list[int | None] = [None] * len(ids)
        self.seq_gaps = 0
        self.frames_lost = 0
        self.repeated = 0
        self.foreign = 0
        self.malformed = 0

    @property
    def n_channels(self) -> int:
        return len(self.can_ids)

    def filters(self) -> list[dict]:
        """python-can ``can_filters`` accepting exactly our ids."""
        mask = 0x1FFFFFFF if self.extended else 0x7FF
        return [{"can_id": cid, "can_mask": mask, "extended": self.extended} for cid in self.can_ids]

    def decode(self, arbitration_id: int, data, *, is_extended_id: bool = False,
               is_remote_frame: bool = False, is_error_frame: bool = False) -> CanReading | None:
        """Decode one CAN frame; ``None`` (and a counter) when it is not a reading of ours."""
        k = self._index.get(arbitration_id)
        if k is None or is_extended_id != self.extended:
            self.foreign += 1
            return None
        if is_remote_frame or is_error_frame or len(data) != DLC:
            self.malformed += 1
            return None
        counts, seq, status, ts = PAYLOAD.unpack(bytes(data))
        last = self._last_seq[k]
        if last is not None:
            gap = (seq - last - 1) & 0xFF
            if gap == 0xFF:
                self.repeated += 1
            elif gap:
                self.seq_gaps += 1
                self.frames_lost += gap
        self._last_seq[k] = seq
        return CanReading(k, counts, seq, status, ts)

    def decode_message(self, msg) -> CanReading | None:
        """Decode a :class:`can.Message`."""
        return self.decode(msg.arbitration_id, msg.data, is_extended_id=msg.is_extended_id,
                           is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame)

    def stats(self) -> dict[str, int]:
        return {"seq_gaps": self.seq_gaps, "frames_lost": self.frames_lost, "repeated": self.repeated,
                "foreign": self.foreign, "malformed": self.malformed}


__all__ = ["CanIdMap", "CanReading", "DLC", "PAYLOAD", "STATUS_ADC_FAULT", "STATUS_RESET",
           "STATUS_SATURATED", "decode_payload", "encode_payload"]
