"""Novint Falcon wire protocol: pure codecs and the firmware-loading state machine.

Facts (libnifalcon, ``FalconFirmwareNovintSDK.cpp``, ``FalconCommLibUSB.cpp``,
``FalconFirmware.cpp``; summarised in docs/falcon.md) — the code is ours.

Runtime packets are 16 bytes, ``'<'`` + 14 body bytes + ``'>'``. Body bytes
1-12 carry one nibble each plus 0x41 (``'A'``..``'P'``): three 16-bit values,
least-significant nibble first, in bytes 1-4, 5-8 and 9-12.

- host -> device: three signed motor commands; byte 13 = LED bits
  (green 0x2, blue 0x4, red 0x8) | 0x1 in homing mode, + 0x41; byte 14 = 0x41.
- device -> host: three signed encoder counts; byte 13 - 0x41 holds the
  buttons in its low nibble (plus 0x1, forward 0x2, centre 0x4, minus 0x8)
  and the per-motor homing status in bits 4-6 (0x70 = all three homed).

Every value read is validated (libnifalcon does not): framing bytes, nibble
ranges, the status byte's spare bit. Since every valid body byte is >= 0x41
and the frame bytes are 0x3C/0x3E, a stream resynchronises on the next ``'<'``
(:class:`PacketAssembler`), counting what it drops.

Firmware loading (:func:`load_firmware`) runs against the small
:class:`Transport` interface so the same steps drive the USB (pyusb) and the
serial (pyserial) transports and the doubles.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol

from hapbridge.errors import DeviceTimeoutError, ProtocolError

PACKET_LEN = 16
START, END = 0x3C, 0x3E  # '<', '>'
NIBBLE_BASE = 0x41       # 'A'

LED_GREEN = 0x2
LED_BLUE = 0x4
LED_RED = 0x8
HOMING_MODE = 0x1

BUTTON_PLUS = 0x1
BUTTON_FORWARD = 0x2
BUTTON_CENTRE = 0x4
BUTTON_MINUS = 0x8
HOMED_ALL = 0x7
"""Homing status with all three motors referenced."""

# FTDI vendor requests (libftdi names, as libnifalcon's libusb back end sends them)
FTDI_VID, FALCON_PID = 0x0403, 0xCB48
EP_OUT, EP_IN = 0x02, 0x81
FTDI_REQTYPE_OUT = 0x40
SIO_RESET, SIO_MODEM_CTRL, SIO_SET_FLOW_CTRL, SIO_SET_BAUD_RATE, SIO_SET_DATA = 0, 1, 2, 3, 4
SIO_SET_LATENCY_TIMER = 0x09
SIO_RESET_PURGE_RX, SIO_RESET_PURGE_TX = 1, 2
SIO_DTR_HIGH, SIO_DTR_LOW = 0x0101, 0x0100
SIO_RTS_HIGH, SIO_RTS_LOW = 0x0202, 0x0200
SIO_DATA_8N1 = 8
FTDI_STATUS_BYTES = 2
FTDI_BASE_CLOCK_HZ = 3_000_000

# firmware-loading constants
BAUD_DIVISOR_9600 = 0x4138
"""FTDI encoding of 9600 baud (312.5 = 312 + fraction code 1)."""
BAUD_DIVISOR_FIRMWARE = 0x15
"""About 142 857 baud, used while the firmware streams."""
BAUD_DIVISOR_NORMAL = 0x2
"""1.5 Mbaud, the runtime rate."""
LATENCY_FIRMWARE_MS = 16
LATENCY_NORMAL_MS = 1
HANDSHAKE1_SEND = bytes([0x0A, 0x43, 0x0D])
HANDSHAKE1_REPLY = bytes([0x0A, 0x44, 0x2C, 0x0D])
HANDSHAKE2_SEND = bytes([0x41])
HANDSHAKE2_REPLY = bytes([0x41])
FIRMWARE_CHUNK = 62
"""Bytes per firmware write: a 64-byte full-speed packet less the 2 FTDI status bytes."""
FIRMWARE_SIZE = 8492
"""Size of Novint's ``nvent_firmware.bin`` (never shipped; the user points at it)."""

_FRACTION = (0.0, 0.5, 0.25, 0.125)


def ftdi_divisor_to_baud(divisor: int) -> float:
    """Baud rate (bit/s) an FTDI chip runs at for a SIO_SET_BAUD_RATE value.

    ``baud = 3 MHz / (integer part + fraction)``, integer part in bits 0-13,
    fraction code in bits 14-15 (0, 1/2, 1/4, 1/8). 0x4138 -> 9600,
    0x15 -> 142 857, 0x2 -> 1 500 000.
    """
    if not (isinstance(divisor, int) and 0 < (divisor & 0x3FFF) and 0 <= divisor <= 0xFFFF):
        raise ValueError(f"divisor = {divisor!r}: must be a 16-bit FTDI divisor with a non-zero integer part")
    return FTDI_BASE_CLOCK_HZ / ((divisor & 0x3FFF) + _FRACTION[(divisor >> 14) & 0x3])


# --- packets -----------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class HostPacket:
    """What the host sends: motor commands (int16 each), LED bits, homing flag."""

    commands: tuple[int, int, int]
    leds: int = 0
    homing: bool = False


@dataclass(frozen=True, slots=True)
class DevicePacket:
    """What the device sends: encoder counts (int16 each), buttons, homing status bits (0..7)."""

    encoders: tuple[int, int, int]
    buttons: int = 0
    homing_status: int = 0

    @property
    def homed(self) -> bool:
        return self.homing_status == HOMED_ALL


def _put_int16(buf: bytearray, start: int, value: int) -> None:
    u = value & 0xFFFF
    for k in range(4):
        buf[start + k] = NIBBLE_BASE + ((u >> (4 * k)) & 0xF)


def _get_int16(data: bytes, start: int) -> int:
    u = 0
    for k in range(4):
        u |= (data[start + k] - NIBBLE_BASE) << (4 * k)
    return u - 0x10000 if u & 0x8000 else u


def _check_int16(name: str, values) -> tuple[int, int, int]:
    if len(values) != 3:
        raise ValueError(f"{name} needs 3 values; got {len(values)}")
    out = []
    for v in values:
        iv = int(v)
        if iv != v or not -32768 <= iv <= 32767:
            raise ValueError(f"{name} value {v!r} is not an int16 (clamp before packing; no 16-bit wrap)")
        out.append(iv)
    return out[0], out[1], out[2]


def encode_command(commands, leds: int = 0, homing: bool = False) -> bytes:
    """Pack a host packet.

    Parameters
    ----------
    commands : sequence of 3 int
        Motor commands, each within int16 (out of range raises, never wraps).
    leds : int
        OR of LED_GREEN, LED_BLUE, LED_RED.
    homing : bool

    Returns
    -------
    bytes, length 16
    """
    c = _check_int16("motor command", commands)
    if leds & ~(LED_GREEN | LED_BLUE | LED_RED):
        raise ValueError(f"leds = {leds:#x}: only the green 0x2, blue 0x4 and red 0x8 bits exist")
    buf = bytearray(PACKET_LEN)
    buf[0], buf[15] = START, END
    for i in range(3):
        _put_int16(buf, 1 + 4 * i, c[i])
    buf[13] = NIBBLE_BASE + (leds | (HOMING_MODE if homing else 0))
    buf[14] = NIBBLE_BASE
    return bytes(buf)


def _check_frame(data: bytes, what: str, byte13_max: int) -> None:
    if len(data) != PACKET_LEN:
        raise ProtocolError(f"{what}: packet of {len(data)} bytes; must be {PACKET_LEN}")
    if data[0] != START or data[15] != END:
        raise ProtocolError(f"{what}: framing bytes {data[0]:#04x}..{data[15]:#04x}; must be '<' (0x3c) .. '>' (0x3e)")
    for i in (*range(1, 13), 14):
        if not NIBBLE_BASE <= data[i] <= NIBBLE_BASE + 0xF:
            raise ProtocolError(f"{what}: byte {i} = {data[i]:#04x}; must be a nibble 0x41..0x50")
    if not NIBBLE_BASE <= data[13] <= NIBBLE_BASE + byte13_max:
        raise ProtocolError(f"{what}: byte 13 = {data[13]:#04x}; must be 0x41..{NIBBLE_BASE + byte13_max:#04x}")


def decode_command(data: bytes) -> HostPacket:
    """Unpack a host packet (the double's side). Raises :class:`ProtocolError`."""
    _check_frame(data, "host packet", 0xF)
    flags = data[13] - NIBBLE_BASE
    return HostPacket(
        commands=(_get_int16(data, 1), _get_int16(data, 5), _get_int16(data, 9)),
        leds=flags & (LED_GREEN | LED_BLUE | LED_RED),
        homing=bool(flags & HOMING_MODE),
    )


def encode_status(encoders, buttons: int = 0, homing_status: int = 0) -> bytes:
    """Pack a device packet (the double's side): encoders int16, buttons 0..15, homing status 0..7."""
    e = _check_int16("encoder", encoders)
    if not 0 <= buttons <= 0xF:
        raise ValueError(f"buttons = {buttons!r}: must be 0..15")
    if not 0 <= homing_status <= HOMED_ALL:
        raise ValueError(f"homing_status = {homing_status!r}: must be 0..7")
    buf = bytearray(PACKET_LEN)
    buf[0], buf[15] = START, END
    for i in range(3):
        _put_int16(buf, 1 + 4 * i, e[i])
    buf[13] = NIBBLE_BASE + (buttons | (homing_status << 4))
    buf[14] = NIBBLE_BASE
    return bytes(buf)


def decode_status(data: bytes) -> DevicePacket:
    """Unpack and validate a device packet. Raises :class:`ProtocolError`."""
    _check_frame(data, "device packet", 0x7F)
    flags = data[13] - NIBBLE_BASE
    return DevicePacket(
        encoders=(_get_int16(data, 1), _get_int16(data, 5), _get_int16(data, 9)),
        buttons=flags & 0xF,
        homing_status=(flags >> 4) & HOMED_ALL,
    )


class PacketAssembler:
    """Cut a byte stream into validated packets, resynchronising on ``'<'``.

    Parameters
    ----------
    decode : callable(bytes) -> packet
        :func:`decode_status` on the host, :func:`decode_command` in the double.

    Attributes
    ----------
    packets : int
        Valid packets delivered.
    malformed : int
        Packets with a start and length that failed validation.
    garbage_bytes : int
        Bytes dropped while looking for a start byte or inside bad packets.
    """

    def __init__(self, decode=decode_status) -> None:
        self._decode = decode
        self._buf = bytearray()
        self.packets = 0
        self.malformed = 0
        self.garbage_bytes = 0

    def feed(self, data: bytes) -> list:
        """Add bytes; return the packets completed by them (oldest first)."""
        self._buf += data
        out = []
        buf = self._buf
        while True:
            start = buf.find(START)
            if start < 0:
                self.garbage_bytes += len(buf)
                buf.clear()
                break
            if start:
                self.garbage_bytes += start
                del buf[:start]
            if len(buf) < PACKET_LEN:
                break
            # a '<' inside the candidate means the first one began a short packet
            nxt = buf.find(START, 1, PACKET_LEN)
            if nxt > 0:
                self.malformed += 1
                self.garbage_bytes += nxt
                del buf[:nxt]
                continue
            frame = bytes(buf[:PACKET_LEN])
            try:
                pkt = self._decode(frame)
            except ProtocolError:
                self.malformed += 1
                self.garbage_bytes += 1
                del buf[:1]
                continue
            del buf[:PACKET_LEN]
            self.packets += 1
            out.append(pkt)
        return out

    def clear(self) -> None:
        """Drop any partial packet (after a purge or a resend)."""
        self._buf.clear()

    @property
    def pending(self) -> int:
        return len(self._buf)


# --- the transport interface ----------------------------------------------------------


class Transport(Protocol):
    """What the firmware loader and the device need from a byte pipe to the FTDI chip.

    ``read`` returns up to ``size`` payload bytes (FTDI status bytes already
    stripped), fewer or none when ``timeout_s`` passes; it raises
    :class:`~hapbridge.errors.DeviceDisconnectedError` when the device
    is gone. Every setter raises a ``DeviceIOError`` subclass on failure.
    """

    def write(self, data: bytes) -> None: ...

    def read(self, size: int, timeout_s: float) -> bytes: ...

    def set_baud_divisor(self, divisor: int) -> None: ...

    def set_dtr(self, high: bool) -> None: ...

    def set_rts(self, high: bool) -> None: ...

    def set_line_8n1_no_flow(self) -> None: ...

    def purge(self) -> None: ...

    def set_latency_ms(self, ms: int) -> None: ...

    def close(self) -> None: ...


def read_exact(transport: Transport, size: int, timeout_s: float) -> bytes:
    """Read until ``size`` bytes or ``timeout_s`` (monotonic) has passed; may return fewer."""
    deadline = time.monotonic() + timeout_s
    out = bytearray()
    while len(out) < size:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        out += transport.read(size - len(out), left)
    return bytes(out)


# --- firmware loading --------------------------------------------------------------------


@dataclass
class FirmwareLoadReport:
    """What happened during :func:`load_firmware` (for logs and tests).

    Attributes
    ----------
    attempts : int
        Whole-load attempts made (1 when the first one worked).
    handshake1_tries : int
        ``0a 43 0d`` sent, over all attempts.
    echo_mismatches : int
        Chunks whose echo differed from what was sent.
    chunks : int
        Chunks written in the successful attempt.
    errors : list of str
        Why each failed attempt failed.
    """

    attempts: int = 0
    handshake1_tries: int = 0
    echo_mismatches: int = 0
    chunks: int = 0
    errors: list = field(default_factory=list)


def enter_firmware_mode(transport: Transport, report: FirmwareLoadReport, *, handshake_tries: int = 100,
                        reply_timeout_s: float = 0.05) -> None:
    """Steps 1-3 of the loader: purge, 16 ms latency, 9600 8N1, modem lines, two handshakes.

    Raises
    ------
    DeviceTimeoutError
        When no handshake answer came back at all.
    ProtocolError
        When answers came back but never the expected ones.
    """
    transport.purge()
    transport.set_latency_ms(LATENCY_FIRMWARE_MS)
    transport.set_baud_divisor(BAUD_DIVISOR_9600)
    transport.set_line_8n1_no_flow()
    transport.set_rts(False)
    transport.set_dtr(False)
    transport.set_dtr(True)
    got_anything = False
    for _ in range(handshake_tries):
        report.handshake1_tries += 1
        transport.write(HANDSHAKE1_SEND)
        reply = read_exact(transport, len(HANDSHAKE1_REPLY), reply_timeout_s)
        if reply == HANDSHAKE1_REPLY:
            break
        got_anything = got_anything or bool(reply)
        transport.purge()  # a late or partial answer must not shift the next try
    else:
        cls = ProtocolError if got_anything else DeviceTimeoutError
        raise cls(f"firmware handshake 1 (0a 43 0d -> 0a 44 2c 0d) failed {handshake_tries} times"
                  + ("" if got_anything else " with no answer at all"))
    transport.set_dtr(False)
    transport.set_baud_divisor(BAUD_DIVISOR_FIRMWARE)
    transport.write(HANDSHAKE2_SEND)
    reply = read_exact(transport, 1, reply_timeout_s * 4)
    if reply != HANDSHAKE2_REPLY:
        cls = ProtocolError if reply else DeviceTimeoutError
        raise cls(f"firmware handshake 2 (41 -> 41) got {reply.hex() or 'nothing'}")


def enter_normal_mode(transport: Transport) -> None:
    """Step 5: 1 ms latency, 1.5 Mbaud, purge."""
    transport.set_latency_ms(LATENCY_NORMAL_MS)
    transport.set_baud_divisor(BAUD_DIVISOR_NORMAL)
    transport.purge()


def load_firmware(transport: Transport, firmware: bytes, *, attempts: int = 5, handshake_tries: int = 100,
                  reply_timeout_s: float = 0.05, chunk_timeout_s: float = 0.5) -> FirmwareLoadReport:
    """Load the firmware image, retrying whole attempts: steps 1-3
    (:func:`enter_firmware_mode`), step 4 (the image in chunks, each echoed),
    step 5 (:func:`enter_normal_mode`).

    Each chunk of :data:`FIRMWARE_CHUNK` bytes is written and its echo read
    back and compared byte for byte; a mismatch or a short echo fails the
    attempt (the real device is flaky on the first load).

    Parameters
    ----------
    transport : Transport
    firmware : bytes
        The image the user pointed at (Novint's file is 8492 bytes).
    attempts : int
        Whole-load attempts before giving up.

    Returns
    -------
    FirmwareLoadReport

    Raises
    ------
    ProtocolError, DeviceTimeoutError
        The last attempt's error when all attempts failed (the report of every
        attempt is attached as ``exc.report``).
    """
    if not firmware:
        raise ValueError("firmware image is empty")
    report = FirmwareLoadReport()
    last: Exception | None = None
    for _ in range(attempts):
        report.attempts += 1
        try:
            enter_firmware_mode(transport, report, handshake_tries=handshake_tries, reply_timeout_s=reply_timeout_s)
            report.chunks = 0
            for off in range(0, len(firmware), FIRMWARE_CHUNK):
                chunk = firmware[off:off + FIRMWARE_CHUNK]
                transport.write(chunk)
                echo = read_exact(transport, len(chunk), chunk_timeout_s)
                if echo != chunk:
                    report.echo_mismatches += 1
                    where = next((i for i, (x, y) in enumerate(zip(echo, chunk)) if x != y), len(echo))
                    raise ProtocolError(f"firmware chunk at byte {off}: echo differs at offset {where} "
                                        f"({len(echo)} of {len(chunk)} bytes came back)")
                report.chunks += 1
        except (ProtocolError, DeviceTimeoutError) as exc:
            report.errors.append(str(exc))
            last = exc
            continue
        enter_normal_mode(transport)
        return report
    assert last is not None
    last.report = report  # type: ignore[attr-defined]
    raise last


__all__ = [
    "DevicePacket",
    "FirmwareLoadReport",
    "HostPacket",
    "PacketAssembler",
    "Transport",
    "decode_command",
    "decode_status",
    "encode_command",
    "encode_status",
    "enter_firmware_mode",
    "enter_normal_mode",
    "ftdi_divisor_to_baud",
    "load_firmware",
    "read_exact",
]
