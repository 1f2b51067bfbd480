"""The DAQ's binary streaming protocol on USB serial (pure bytes <-> frames).

A microcontroller with an external 24-bit ADC (ADS1256 / ADS1220 class)
streams one frame per conversion. All multi-byte fields are little-endian
(see ``docs/force_daq.md`` for the byte table and the firmware sketch in
``firmware/force_daq/force_daq.ino``)::

    offset  size  field
    0       2     sync            0xA5 0x5A
    2       1     n_channels      1..8
    3       1     status          bit 0 ADC saturated, bit 1 ADC fault, bit 2 reset since boot
    4       2     seq             uint16, +1 per frame, wraps
    6       4     timestamp_us    uint32, device clock (us), wraps
    10      4*n   counts          int32 per channel (24-bit ADC counts sign-extended)
    10+4n   2     crc             CRC-16/CCITT-FALSE over bytes 2 .. 10+4n-1

CRC-16/CCITT-FALSE is polynomial 0x1021, initial value 0xFFFF, no
reflection, no final XOR (check value 0x29B1 for ``b"123456789"``); it is
:func:`binascii.crc_hqx` started at 0xFFFF, so no CRC code is hand-written.

:class:`StreamDecoder` is pure (no I/O, no clock): feed it whatever bytes the
port returns, in any chunking, and it returns the complete frames; it
resynchronises after garbage and counts what it threw away.
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass, field

import numpy as np

from hapbridge.errors import ProtocolError

SYNC = b"\xa5\x5a"
HEADER = struct.Struct("<2sBBHI")
HEADER_SIZE = HEADER.size  # 10
CRC = struct.Struct("<H")
CRC_INIT = 0xFFFF
MAX_CHANNELS = 8

STATUS_SATURATED = 0x01
STATUS_ADC_FAULT = 0x02
STATUS_RESET = 0x04

COUNTS_24BIT_MAX = (1 << 23) - 1
COUNTS_24BIT_MIN = -(1 << 23)

_COUNTS = {n: struct.Struct(f"<{n}i") for n in range(1, MAX_CHANNELS + 1)}


def crc16_ccitt(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (poly 0x1021, init 0xFFFF)."""
    return binascii.crc_hqx(data, CRC_INIT)


def frame_size(n_channels: int) -> int:
    """Bytes in one frame with ``n_channels`` channels."""
    return HEADER_SIZE + 4 * n_channels + CRC.size


@dataclass(frozen=True, slots=True)
class Frame:
    """One decoded frame.

    Attributes
    ----------
    seq : int
        uint16 frame counter.
    timestamp_us : int
        uint32 device clock (us).
    status : int
        Status bits (``STATUS_*``).
    counts : tuple of int, length n_channels
        Signed ADC counts.
    """

    seq: int
    timestamp_us: int
    status: int
    counts: tuple[int, ...]


def encode_frame(seq: int, timestamp_us: int, counts, status: int = 0) -> bytes:
    """Pack one frame (what the firmware sends).

    Parameters
    ----------
    seq : int
        Taken modulo 2**16.
    timestamp_us : int
        Taken modulo 2**32.
    counts : sequence of int, length 1..8
        Signed counts; each must fit in int32.
    status : int
        Status bits, 0..255.
    """
    counts = [int(c) for c in counts]
    n = len(counts)
    if not 1 <= n <= MAX_CHANNELS:
        raise ProtocolError(f"a frame carries 1..{MAX_CHANNELS} channels; got {n}")
    for c in counts:
        if not -(1 << 31) <= c < (1 << 31):
            raise ProtocolError(f"count {c} does not fit in int32")
    body = HEADER.pack(SYNC, n, status & 0xFF, seq & 0xFFFF, timestamp_us & 0xFFFFFFFF) + _COUNTS[n].pack(*counts)
    return body + CRC.pack(crc16_ccitt(body[2:]))


def decode_frame(data: bytes | bytearray | memoryview) -> Frame:
    """Decode exactly one frame (no leading garbage, no trailing bytes).

    Raises
    ------
    ProtocolError
        On a wrong sync, a bad channel count, a short or long buffer, or a
        CRC mismatch (the message says which).
    """
    data = bytes(data)
    if len(data) < HEADER_SIZE:
        raise ProtocolError(f"short frame: {len(data)} bytes < header {HEADER_SIZE}")
    sync, n, status, seq, ts = HEADER.unpack_from(data)
    if sync != SYNC:
        raise ProtocolError(f"bad sync {sync.hex()} (expected {SYNC.hex()})")
    if not 1 <= n <= MAX_CHANNELS:
        raise ProtocolError(f"bad channel count {n} (1..{MAX_CHANNELS})")
    size = frame_size(n)
    if len(data) != size:
        kind = "short" if len(data) < size else "long"
        raise ProtocolError(f"{kind} frame: {len(data)} bytes, {n} channels need {size}")
    (crc,) = CRC.unpack_from(data, size - 2)
    want = crc16_ccitt(data[2:size - 2])
    if crc != want:
        raise ProtocolError(f"CRC mismatch: frame says 0x{crc:04x}, computed 0x{want:04x}")
    return Frame(seq, ts, status, _COUNTS[n].unpack_from(data, HEADER_SIZE))


def find_channel_count(data: bytes | bytearray | memoryview) -> int | None:
    """The channel count of the first complete frame (CRC checked) anywhere in ``data``,
    None when there is none: how a port is recognised as the DAQ's without knowing
    its configuration."""
    data = bytes(data)
    at = data.find(SYNC)
    while at >= 0:
        if at + HEADER_SIZE <= len(data):
            n = data[at + 2]
            end = at + frame_size(n) if 1 <= n <= MAX_CHANNELS else -1
            if 0 < end <= len(data):
                try:
                    decode_frame(data[at:end])
                    return n
                except ProtocolError:
                    pass
        at = data.find(SYNC, at + 1)
    return None


@dataclass
class DecoderStats:
    """What a :class:`StreamDecoder` saw.

    Attributes
    ----------
    frames : int
        Good frames returned.
    bytes_in, bytes_discarded : int
        Bytes fed, and bytes thrown away while hunting for a frame.
    bad_crc : int
        Complete frames whose CRC did not match.
    short_frames : int
        Frames cut short: a new sync started inside them and the CRC failed.
    bad_header : int
        Sync found but the channel count differs from the expected one.
    seq_gaps, frames_lost : int
        Number of jumps in ``seq``, and the frames those jumps skipped.
    repeated : int
        Frames whose ``seq`` equals the previous one (sent twice).
    """

    frames: int = 0
    bytes_in: int = 0
    bytes_discarded: int = 0
    bad_crc: int = 0
    short_frames: int = 0
    bad_header: int = 0
    seq_gaps: int = 0
    frames_lost: int = 0
    repeated: int = 0

    def as_dict(self) -> dict[str, int]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass
class StreamDecoder:
    """Incremental decoder of a byte stream of frames with ``n_channels`` channels.

    Parameters
    ----------
    n_channels : int
        Channels every frame must carry (a frame with another count is
        garbage: the firmware and the config disagree).
    max_buffer : int
        Bytes kept while waiting for the rest of a frame; beyond that the
        oldest bytes are discarded.

    Example
    -------
    >>> dec = StreamDecoder(1)
    >>> f = encode_frame(7, 1000, [42])
    >>> [fr.counts for fr in dec.feed(b"junk" + f)]
    [(42,)]
    >>> dec.stats.bytes_discarded
    4
    """

    n_channels: int
    max_buffer: int = 65536
    stats: DecoderStats = field(default_factory=DecoderStats)

    def __post_init__(self) -> None:
        if not (isinstance(self.n_channels, int) and 1 <= self.n_channels <= MAX_CHANNELS):
            raise ProtocolError(f"n_channels must be 1..{MAX_CHANNELS}; got {self.n_channels!r}")
        self._buf = bytearray()
        self._size = frame_size(self.n_channels)
        self._counts = _COUNTS[self.n_channels]
        self._last_seq: int | None = None

    def reset(self) -> None:
        """Forget buffered bytes and the sequence history (after a reconnect)."""
        self._buf.clear()
        self._last_seq = None

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Add bytes; return the complete, valid frames they finish, in order."""
        out: list[Frame] = []
        self.feed_into(data, out.append)
        return out

    def feed_into(self, data, sink) -> int:
        """Like :meth:`feed` but hand each frame to ``sink(frame)``; return how many."""
        st = self.stats
        buf = self._buf
        buf += data
        st.bytes_in += len(data)
        size, n = self._size, self.n_channels
        pos = 0
        got = 0
        end = len(buf)
        while True:
            i = buf.find(SYNC, pos)
            if i < 0:
                # keep a trailing 0xA5: it may be the first sync byte
                keep = 1 if end > pos and buf[end - 1] == SYNC[0] else 0
                st.bytes_discarded += end - pos - keep
                pos = end - keep
                break
            st.bytes_discarded += i - pos
            pos = i
            if end - pos < HEADER_SIZE:
                break
            if buf[pos + 2] != n:
                st.bad_header += 1
                st.bytes_discarded += 1
                pos += 1
                continue
            if end - pos < size:
                break
            (crc,) = CRC.unpack_from(buf, pos + size - 2)
            if crc != binascii.crc_hqx(buf[pos + 2:pos + size - 2], CRC_INIT):
                if buf.find(SYNC, pos + 2, pos + size) >= 0:
                    st.short_frames += 1
                else:
                    st.bad_crc += 1
                st.bytes_discarded += 1
                pos += 1
                continue
            _, _, status, seq, ts = HEADER.unpack_from(buf, pos)
            frame = Frame(seq, ts, status, self._counts.unpack_from(buf, pos + HEADER_SIZE))
            last = self._last_seq
            if last is not None:
                gap = (seq - last - 1) & 0xFFFF
                if gap == 0xFFFF:
                    st.repeated += 1
                elif gap:
                    st.seq_gaps += 1
                    st.frames_lost += gap
            self._last_seq = seq
            st.frames += 1
            got += 1
            sink(frame)
            pos += size
        del buf[:pos]
        if len(buf) > self.max_buffer:
            drop = len(buf) - self.max_buffer
            st.bytes_discarded += drop
            del buf[:drop]
        return got


def counts_array(frame: Frame) -> np.ndarray:
    """The frame's counts as a float array, shape (n_channels,)."""
    return np.asarray(frame.counts, dtype=float)


__all__ = [
    "COUNTS_24BIT_MAX",
    "COUNTS_24BIT_MIN",
    "CRC_INIT",
    "DecoderStats",
    "Frame",
    "HEADER_SIZE",
    "MAX_CHANNELS",
    "STATUS_ADC_FAULT",
    "STATUS_RESET",
    "STATUS_SATURATED",
    "SYNC",
    "StreamDecoder",
    "counts_array",
    "crc16_ccitt",
    "decode_frame",
    "encode_frame",
    "frame_size",
]
