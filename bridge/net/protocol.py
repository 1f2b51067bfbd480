"""The hapbridge wire protocol: one versioned, CRC-checked binary frame format.

Every message between two sites is one *frame* (the byte layout is in
``docs/protocol.md``)::

    offset size  field
    0      2     magic     b"HB"
    2      1     version   PROTOCOL_VERSION (4)
    3      1     type      MsgType
    4      4     session   u32, experiment/session id (both sites must agree)
    8      1     site      u8, sender site (0 = master site, 1 = slave site, ...)
    9      1     port      u8, sender port
    10     1     count     u8, payload words (8 bytes each, 0..MAX_VALUES)
    11     1     flags     u8, bit 0: an authentication tag follows the payload; others 0
    12     1     channel   u8, the channel kind of the payload (CHANNELS: 0 tdpc, 1 arc)
    13     3     reserved  must be 0
    16     4     seq       u32, sender's sequence number (wraps at 2**32)
    20     4     boot      u32, the sender's incarnation: random at each daemon start, never 0
    24     4     peer_boot u32, the incarnation the sender has adopted as its peer (0: none)
    28     8     send_ns   i64, send time on the sender's monotonic clock (ns)
    36     8*n   payload   n little-endian float64 (SAMPLES), int64 (PING, PONG: exact
                           nanosecond timestamps) or the HELLO body (HELLO, BYE)
    36+8n  16    tag       (flags bit 0 only) HMAC-SHA256(key, bytes [0, 36+8n)), first 16 bytes
    ...    4     crc       u32, zlib.crc32 of every byte before it

All integers are little-endian. Any other version is refused with the
reason ``version``: version 1 (24-byte header), 2 (a HELLO naming only the
port count) and 3 (no ``peer_boot``, a HELLO of three floats without the role).

Payloads (SAMPLES, in :data:`LAYOUTS` order, SI units)::

    tdpc  master -> slave  v_m,i of every master port (m/s)
    tdpc  slave -> master  f_s,j of every slave port (N)
    arc   master -> slave  x_m (2, m): the master position on its two axes
    arc   slave -> master  theta_e_hat (6: B_e0, B_e1, K_e0, K_e1, C_e0, C_e1), the
                           estimator state bits, F_e (2, N) and x_o (2, m) for
                           monitoring only (the master law never reads them)

Pairing: ``peer_boot`` names, in every frame, the incarnation the sender has
adopted. A site uses a peer's samples only while they are addressed to it
(``peer_boot`` = its own boot): a second site that hears a stream meant for
another incarnation drops it at once.

HELLO and BYE carry a :class:`Hello` body (4 words, then optional blocks)::

    offset size  field
    0      1     roles      bit 0: the site hosts master ports, bit 1: slave ports
    1      1     n_masters  master ports of the session, as the sender is configured
    2      1     n_slaves   slave ports of the session
    3      1     n_values   values per SAMPLES frame the sender sends
    4      1     n_expect   values per SAMPLES frame the sender expects to receive
    5      3     reserved   must be 0
    8      8     parameter  f64, the channel parameter (k_m for ARC, 0 for TDPC)
    16     16    digest     SHA-256 of the session agreement (:func:`agreement_digest`), first 16 bytes
    32     ...   blocks     each: u8 kind (1..255), u8 flags (bit 0: critical), u16 length,
                            ``length`` bytes, zero padding to a multiple of 8

A receiver compares the fields one by one (so a refusal names the difference:
role, port layout, parameter) and then the digest (everything else the two
sites must agree on; the N-site session of a later issue hashes its weight
matrices and port map into it). Blocks are the room to grow (capabilities,
codecs): a block of a kind this build does not know is skipped unless it is
critical, then the HELLO is refused (``hello``). No block kind is defined in
version 4.

``encode`` builds a frame; ``decode`` checks length, magic, version, CRC,
authentication, type, session, channel, per-type value count, finiteness,
ranges and the HELLO body and raises :class:`~hapbridge.errors.FrameError`
whose ``reason`` is one of :data:`REASONS`; :class:`Decoder` wraps ``decode``
for a receive loop: it never raises, it counts.

Authentication (optional, a pre-shared key of at least 32 bytes): every frame
carries a truncated HMAC-SHA256 of its bytes, so only a holder of the key
makes frames a site accepts; the sequence window and the freshness of
``send_ns`` (the receiver's age rule) turn replayed frames away.

API (the daemon codes against it)::

    from hapbridge.bridge.net import protocol
    f = protocol.Frame(type=protocol.MsgType.SAMPLES, session=0x1234ABCD, site=0,
                       port=1, seq=7, send_ns=time.perf_counter_ns(),
                       payload=(0.1, -2.0, 0.05), boot=0x5EED, channel=0, peer_boot=0xB00F)
    data = protocol.encode(f, key=None)
    f2 = protocol.decode(data, session=0x1234ABCD)      # FrameError(reason)
    dec = protocol.Decoder(session=0x1234ABCD, channel=0, key=None, max_abs=1e6)
    frame_or_none = dec.feed(data); dec.counts  # {"accepted": n, "rejected": {reason: n}}

    h = protocol.Hello(roles=protocol.ROLE_BITS["master"], n_masters=2, n_slaves=2, n_values=2,
                       n_expect=2, parameter=0.0, digest=protocol.agreement_digest({...}))
    hello = protocol.Frame(protocol.MsgType.HELLO, session, 0, 0, 0, now_ns, h, boot, 0, peer_boot)

    # clock ping/pong (NTP-style, see hapbridge.bridge.net.clock_sync)
    p = protocol.ping(session, site, port, seq, t1_ns, boot=b)   # a PING frame
    q = protocol.pong(p, site, port, t2_ns, t3_ns, boot=b)       # the answer
    t1, t2, t3 = protocol.pong_times(q)                          # exact ints
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import struct
import zlib
from collections.abc import Mapping
from enum import IntEnum
from typing import NamedTuple

from hapbridge.control.arc.estimator import THETA_E_COLUMNS
from hapbridge.errors import FrameError

MAGIC = b"HB"
PROTOCOL_VERSION = 4
MAX_VALUES = 32
"""Largest payload word count of one frame (values of a SAMPLES frame, words of a HELLO)."""

CHANNELS = {"tdpc": 0, "arc": 1}
"""Channel kind byte: which control scheme's values a frame carries."""
CHANNEL_NAMES = {v: k for k, v in CHANNELS.items()}
ARC_MASTER_VALUES = ("x_m0_m", "x_m1_m")
"""An ARC master site's SAMPLES payload."""
ARC_SLAVE_VALUES = (*THETA_E_COLUMNS, "estimator_state", "f_e0_n", "f_e1_n", "x_o0_m", "x_o1_m")
"""An ARC slave site's SAMPLES payload (theta_e_hat, its state bits, then monitoring only)."""
LAYOUTS = {("tdpc", "master"): "v_m_s per master port", ("tdpc", "slave"): "f_n per slave port",
           ("arc", "master"): ARC_MASTER_VALUES, ("arc", "slave"): ARC_SLAVE_VALUES}
"""What a site of each channel and role sends in SAMPLES."""

ROLE_BITS = {"master": 0x01, "slave": 0x02}
"""The HELLO's ``roles`` bits: which kinds of port a site hosts (a two-site session: exactly one)."""

FLAG_TAG = 0x01
TAG_SIZE = 16
KEY_MIN_BYTES = 32
DIGEST_SIZE = 16

HEADER = struct.Struct("<2sBBIBBBBB3sIIIq")
"""magic, version, type, session, site, port, count, flags, channel, reserved, seq, boot, peer_boot, send_ns."""
CRC = struct.Struct("<I")
HEADER_SIZE = HEADER.size  # 36
CRC_SIZE = CRC.size  # 4
MIN_FRAME_SIZE = HEADER_SIZE + CRC_SIZE
MAX_FRAME_SIZE = HEADER_SIZE + 8 * MAX_VALUES + TAG_SIZE + CRC_SIZE
"""Largest valid frame in bytes (312); links may refuse anything longer."""
_RESERVED = b"\x00\x00\x00"
_BOOT_AT = 20
"""Byte offset of ``boot`` in the header (:func:`peek_boot`)."""

HELLO_FIXED = struct.Struct("<BBBBB3sd16s")
"""roles, n_masters, n_slaves, n_values, n_expect, reserved, parameter, digest: 32 bytes."""
HELLO_BLOCK = struct.Struct("<BBH")
"""A HELLO block's head: kind, flags, length in bytes."""
BLOCK_CRITICAL = 0x01
KNOWN_BLOCKS: frozenset = frozenset()
"""HELLO block kinds this build understands (none in version 4)."""

U32 = 1 << 32
I64_MAX = (1 << 63) - 1

REASONS = ("short", "magic", "version", "length", "crc", "auth", "type", "session", "channel", "count",
           "nonfinite", "range", "flags", "hello", "internal")
"""Every reason key :func:`decode` may put in a :class:`FrameError`.

``short``  fewer bytes than an empty frame; ``magic`` not a hapbridge frame;
``version`` another protocol version; ``length`` byte count disagrees with the
word count (or count > MAX_VALUES); ``crc`` checksum mismatch; ``auth`` a
missing, unexpected or wrong authentication tag; ``type`` unknown message
type; ``session`` another experiment's frame; ``channel`` another channel
kind (a TDPC site hearing an ARC site); ``count`` wrong number of values for
the message type; ``nonfinite`` a NaN/inf value; ``range`` a value beyond
``max_abs``, a negative timestamp, boot 0 or an impossible ping/pong;
``flags`` reserved bits or bytes set; ``hello`` a malformed HELLO/BYE body
(too short, reserved bits, a block that overruns, an unknown critical block);
``internal`` a bug (should never be counted).
"""


class MsgType(IntEnum):
    """Message type byte."""

    HELLO = 1
    """A site announces itself (at start, then every second, and at once to a newly
    adopted peer); payload a :class:`Hello`. The header's boot identifies the
    incarnation, its peer_boot the incarnation it has adopted."""
    BYE = 2
    """A site leaves on purpose (payload a :class:`Hello`); the peer may stop without a timeout."""
    SAMPLES = 3
    """A site's channel values for one period (the layout is the channel kind's)."""
    PING = 4
    """Clock ping: payload (t1,) int64 ns, the sender's send time."""
    PONG = 5
    """Clock pong: payload (t1, t2, t3) int64 ns: ping send time (peer clock),
    ping receive time and pong send time (responder's clock)."""


_INT_TYPES = frozenset((MsgType.PING, MsgType.PONG))
_HELLO_TYPES = frozenset((MsgType.HELLO, MsgType.BYE))
_FIXED_COUNT = {MsgType.PING: 1, MsgType.PONG: 3}
_TYPE_VALUES = frozenset(int(t) for t in MsgType)
_BY_VALUE: tuple = tuple(MsgType(i) if i in _TYPE_VALUES else None for i in range(256))
"""Byte -> MsgType (None if unknown): a tuple index, not an Enum call, on the hot path."""

# Precompiled payload layouts, one per value count and kind.
_FLOATS = tuple(struct.Struct(f"<{n}d") for n in range(MAX_VALUES + 1))
_INTS = tuple(struct.Struct(f"<{n}q") for n in range(MAX_VALUES + 1))
_FULL_FLOATS = tuple(struct.Struct(f"<2sBBIBBBBB3sIIIq{n}d") for n in range(MAX_VALUES + 1))
_FULL_INTS = tuple(struct.Struct(f"<2sBBIBBBBB3sIIIq{n}q") for n in range(MAX_VALUES + 1))


class Hello(NamedTuple):
    """The body of a HELLO or BYE: who the sender is and what it expects.

    Attributes
    ----------
    roles : int
        :data:`ROLE_BITS` of the ports the sender hosts (exactly one bit on a two-site session).
    n_masters, n_slaves : int
        The session's master and slave ports as the sender is configured (0..255).
    n_values : int
        Values per SAMPLES frame the sender sends (0..MAX_VALUES).
    n_expect : int
        Values per SAMPLES frame it expects to receive (0..MAX_VALUES).
    parameter : float
        The channel parameter (``k_m`` for ARC, 0 for TDPC); finite.
    digest : bytes
        :data:`DIGEST_SIZE` bytes, :func:`agreement_digest` of what both sites must agree on.
    blocks : tuple of (kind, flags, bytes)
        Extension blocks (none are defined in version 4; unknown non-critical ones a
        receiver kept are here).
    """

    roles: int
    n_masters: int
    n_slaves: int
    n_values: int
    n_expect: int
    parameter: float
    digest: bytes = bytes(DIGEST_SIZE)
    blocks: tuple = ()


def two_site_agreement(channel: str, parameter: float, n_masters: int, n_slaves: int, values_m2s: int,
                       values_s2m: int) -> dict:
    """What the two sites of a session must agree on (version 4): the protocol, the
    channel and its parameter, the port layout and the values per sample each way.
    Its :func:`agreement_digest` travels in every HELLO."""
    return {"protocol": PROTOCOL_VERSION, "channel": channel, "parameter": float(parameter),
            "master_ports": int(n_masters), "slave_ports": int(n_slaves), "values_m2s": int(values_m2s),
            "values_s2m": int(values_s2m)}


def agreement_digest(agreement: Mapping) -> bytes:
    """The first :data:`DIGEST_SIZE` bytes of SHA-256 over a canonical JSON of ``agreement``
    (keys sorted, no spaces, floats as Python's shortest round-trip repr): two sites
    whose agreements are equal as JSON values have equal digests."""
    text = json.dumps(agreement, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).digest()[:DIGEST_SIZE]


def pack_hello(h: Hello) -> bytes:
    """A :class:`Hello` as its body bytes (a multiple of 8); FrameError('hello') if a field is out of range."""
    if not (isinstance(h.roles, int) and 0 < h.roles <= 0x03 and all(0 <= x <= 255 for x in (h.n_masters, h.n_slaves))
            and 0 <= h.n_values <= MAX_VALUES and 0 <= h.n_expect <= MAX_VALUES):
        raise FrameError("hello", f"HELLO field out of range in {h!r}")
    if not math.isfinite(h.parameter):
        raise FrameError("nonfinite", f"HELLO parameter {h.parameter!r}")
    if not isinstance(h.digest, (bytes, bytearray)) or len(h.digest) != DIGEST_SIZE:
        raise FrameError("hello", f"the digest must be {DIGEST_SIZE} bytes")
    parts = [HELLO_FIXED.pack(h.roles, h.n_masters, h.n_slaves, h.n_values, h.n_expect, _RESERVED,
                              float(h.parameter), bytes(h.digest))]
    for kind, flags, data in h.blocks:
        if not (1 <= kind <= 255 and flags & ~BLOCK_CRITICAL == 0 and len(data) <= 0xFFFF):
            raise FrameError("hello", f"HELLO block kind {kind!r}, flags {flags!r}, {len(data)} bytes")
        pad = bytes(-(HELLO_BLOCK.size + len(data)) % 8)
        parts.append(HELLO_BLOCK.pack(kind, flags, len(data)) + bytes(data) + pad)
    body = b"".join(parts)
    if len(body) > 8 * MAX_VALUES:
        raise FrameError("length", f"a HELLO of {len(body)} bytes > {8 * MAX_VALUES}")
    return body


def unpack_hello(body) -> Hello:
    """Parse a HELLO/BYE body (strict: every byte accounted for); FrameError('hello') otherwise."""
    size = len(body)
    if size < HELLO_FIXED.size:
        raise FrameError("hello", f"a HELLO body of {size} bytes < {HELLO_FIXED.size}")
    roles, n_m, n_s, n_values, n_expect, reserved, parameter, digest = HELLO_FIXED.unpack_from(body, 0)
    if roles == 0 or roles & ~0x03 or reserved != _RESERVED:
        raise FrameError("hello", f"roles 0x{roles:02x}, reserved {bytes(reserved)!r}")
    if n_values > MAX_VALUES or n_expect > MAX_VALUES:
        raise FrameError("hello", f"{n_values} values sent / {n_expect} expected > MAX_VALUES={MAX_VALUES}")
    if not math.isfinite(parameter):
        raise FrameError("nonfinite", f"HELLO parameter {parameter}")
    blocks = []
    pos = HELLO_FIXED.size
    while pos < size:
        if size - pos < HELLO_BLOCK.size:
            raise FrameError("hello", f"a HELLO block head cut at byte {pos}")
        kind, flags, length = HELLO_BLOCK.unpack_from(body, pos)
        end = pos + HELLO_BLOCK.size + length
        padded = end + (-end % 8)
        if kind == 0 or flags & ~BLOCK_CRITICAL or padded > size:
            raise FrameError("hello", f"HELLO block kind {kind}, flags 0x{flags:02x}, {length} bytes at byte {pos} "
                                      f"of {size}")
        if any(body[end:padded]):
            raise FrameError("hello", f"nonzero padding after HELLO block kind {kind}")
        if kind not in KNOWN_BLOCKS:
            if flags & BLOCK_CRITICAL:
                raise FrameError("hello", f"a critical HELLO block of kind {kind}, which this build (protocol "
                                          f"{PROTOCOL_VERSION}) does not know")
        blocks.append((kind, flags, bytes(body[pos + HELLO_BLOCK.size:end])))
        pos = padded
    return Hello(roles, n_m, n_s, n_values, n_expect, parameter, bytes(digest), tuple(blocks))


class Frame(NamedTuple):
    """One decoded or to-be-encoded frame.

    Attributes
    ----------
    type : MsgType
    session : int
        Experiment/session id, 0 <= session < 2**32.
    site : int
        Sender site, 0..255.
    port : int
        Sender port, 0..255.
    seq : int
        Sequence number, 0 <= seq < 2**32 (the sender wraps it).
    send_ns : int
        Send time on the sender's monotonic clock (ns), 0 <= send_ns < 2**63.
    payload : tuple of float, tuple of int for PING/PONG, a Hello for HELLO/BYE
        At most :data:`MAX_VALUES` values (words), SI units in the channel kind's order.
    boot : int
        The sender's incarnation, 1 <= boot < 2**32.
    channel : int
        Channel kind (:data:`CHANNELS`).
    peer_boot : int
        The incarnation the sender has adopted as its peer (0: none), 0 <= peer_boot < 2**32.
    """

    type: MsgType
    session: int
    site: int
    port: int
    seq: int
    send_ns: int
    payload: tuple = ()
    boot: int = 1
    channel: int = 0
    peer_boot: int = 0


def check_key(key: bytes | None) -> bytes | None:
    """A pre-shared key for frame authentication (None: frames carry no tag)."""
    if key is None:
        return None
    if not isinstance(key, (bytes, bytearray)) or len(key) < KEY_MIN_BYTES:
        raise FrameError("auth", f"the key must be at least {KEY_MIN_BYTES} bytes")
    return bytes(key)


def _seal(body: bytes, key: bytes | None) -> bytes:
    if key is not None:
        body = body + hmac.digest(key, body, "sha256")[:TAG_SIZE]
    return body + CRC.pack(zlib.crc32(body))


def encode(frame: Frame, key: bytes | None = None) -> bytes:
    """Encode a frame to bytes (with an authentication tag when ``key`` is given).

    Raises
    ------
    FrameError
        If a field is out of its range, a float is non-finite, or the value
        count does not fit the message type (a programming error on the
        sending side; the same reason keys as :func:`decode`).
    """
    t = frame.type
    t = _BY_VALUE[t] if t.__class__ is MsgType or (isinstance(t, int) and 0 <= t < 256) else None
    if t is None:
        raise FrameError("type", f"unknown message type {frame.type!r}")
    payload = frame.payload
    if not (0 <= frame.session < U32 and 0 <= frame.site < 256 and 0 <= frame.port < 256
            and 0 <= frame.seq < U32 and 0 <= frame.send_ns <= I64_MAX and 0 < frame.boot < U32
            and 0 <= frame.channel < 256 and 0 <= frame.peer_boot < U32):
        raise FrameError("range", f"header field out of range in {frame!r}")
    flags = FLAG_TAG if key is not None else 0
    if t in _HELLO_TYPES:
        if not isinstance(payload, Hello):
            raise FrameError("hello", f"a {t.name} carries a Hello, got {payload!r}")
        words = pack_hello(payload)
        head = HEADER.pack(MAGIC, PROTOCOL_VERSION, t, frame.session, frame.site, frame.port, len(words) // 8, flags,
                           frame.channel, _RESERVED, frame.seq, frame.boot, frame.peer_boot, frame.send_ns)
        return _seal(head + words, key)
    n = len(payload)
    if n > MAX_VALUES:
        raise FrameError("length", f"{n} values > MAX_VALUES={MAX_VALUES}")
    fixed = _FIXED_COUNT.get(t)
    if fixed is not None and n != fixed:
        raise FrameError("count", f"{t.name} carries {fixed} values, got {n}")
    try:
        if t in _INT_TYPES:
            for v in payload:
                if not 0 <= v <= I64_MAX:
                    raise FrameError("range", f"timestamp {v!r} outside [0, 2**63)")
            body = _FULL_INTS[n].pack(MAGIC, PROTOCOL_VERSION, t, frame.session, frame.site, frame.port, n, flags,
                                      frame.channel, _RESERVED, frame.seq, frame.boot, frame.peer_boot, frame.send_ns,
                                      *payload)
        else:
            for v in payload:
                if not math.isfinite(v):
                    raise FrameError("nonfinite", f"payload value {v!r}")
            body = _FULL_FLOATS[n].pack(MAGIC, PROTOCOL_VERSION, t, frame.session, frame.site, frame.port, n,
                                        flags, frame.channel, _RESERVED, frame.seq, frame.boot, frame.peer_boot,
                                        frame.send_ns, *payload)
    except struct.error as exc:
        raise FrameError("range", str(exc)) from None
    return _seal(body, key)


class SampleEncoder:
    """Encodes one site's SAMPLES frames without building a :class:`Frame` each period.

    The same bytes as ``encode(Frame(SAMPLES, session, site, port, seq, send_ns,
    values, boot, channel, peer_boot), key)``, with the layout precompiled for the
    value count, for the 1 kHz send path.

    Parameters
    ----------
    session, site, port : int
    n_values : int
        Values per frame, 0..MAX_VALUES.
    boot, channel : int
    key : bytes or None
    """

    __slots__ = ("session", "site", "port", "n_values", "boot", "channel", "key", "_pack", "_flags")

    def __init__(self, session: int, site: int, port: int, n_values: int, *, boot: int, channel: int = 0,
                 key: bytes | None = None) -> None:
        if not (0 <= session < U32 and 0 <= site < 256 and 0 <= port < 256 and 0 <= n_values <= MAX_VALUES
                and 0 < boot < U32 and 0 <= channel < 256):
            raise FrameError("range", f"session {session}, site {site}, port {port}, {n_values} values, boot {boot}")
        self.session, self.site, self.port, self.n_values = session, site, port, n_values
        self.boot, self.channel, self.key = boot, channel, check_key(key)
        self._pack = _FULL_FLOATS[n_values].pack
        self._flags = FLAG_TAG if key is not None else 0

    def encode(self, seq: int, send_ns: int, values, peer_boot: int = 0) -> bytes:
        """One SAMPLES frame addressed to ``peer_boot``; raises :class:`FrameError` like :func:`encode`."""
        if len(values) != self.n_values:
            raise FrameError("count", f"{len(values)} values, this encoder sends {self.n_values}")
        if not all(map(math.isfinite, values)):
            raise FrameError("nonfinite", f"payload {list(values)!r}")
        if not (0 <= seq < U32 and 0 <= send_ns <= I64_MAX and 0 <= peer_boot < U32):
            raise FrameError("range", f"seq {seq}, send_ns {send_ns}, peer_boot {peer_boot}")
        body = self._pack(MAGIC, PROTOCOL_VERSION, MsgType.SAMPLES, self.session, self.site, self.port,
                          self.n_values, self._flags, self.channel, _RESERVED, seq, self.boot, peer_boot, send_ns,
                          *values)
        return _seal(body, self.key)


def peek_boot(data) -> int | None:
    """The ``boot`` of a frame's header without checking anything else (a link's
    handshake answer names it); None when ``data`` is too short or not a hapbridge frame."""
    if len(data) < HEADER_SIZE or bytes(data[0:2]) != MAGIC:
        return None
    return struct.unpack_from("<I", data, _BOOT_AT)[0]


def decode(data: bytes, session: int | None = None, max_abs: float = 1e6, *, channel: int | None = None,
           key: bytes | None = None) -> Frame:
    """Decode and validate one frame.

    Parameters
    ----------
    data : bytes-like
        Exactly one frame.
    session : int or None
        Expected session id; ``None`` accepts any.
    max_abs : float
        Largest accepted magnitude of a float payload value (SI units).
    channel : int or None
        Expected channel kind; ``None`` accepts any.
    key : bytes or None
        With a key every frame must carry a valid tag; without one, none may.

    Returns
    -------
    Frame

    Raises
    ------
    FrameError
        With ``reason`` one of :data:`REASONS`.
    """
    size = len(data)
    if size >= 3:
        if bytes(data[0:2]) != MAGIC:
            raise FrameError("magic", f"{bytes(data[0:2])!r}")
        if data[2] != PROTOCOL_VERSION:
            raise FrameError("version", f"version {data[2]}, this build speaks {PROTOCOL_VERSION}")
    if size < MIN_FRAME_SIZE:
        raise FrameError("short", f"{size} bytes < {MIN_FRAME_SIZE}")
    (magic, version, mtype, sess, site, port, n, flags, chan, reserved, seq, boot, peer_boot,
     send_ns) = HEADER.unpack_from(data, 0)
    tagged = bool(flags & FLAG_TAG)
    body_end = HEADER_SIZE + 8 * n
    if n > MAX_VALUES or size != body_end + (TAG_SIZE if tagged else 0) + CRC_SIZE:
        raise FrameError("length", f"{size} bytes for {n} values")
    end = size - CRC_SIZE
    (crc,) = CRC.unpack_from(data, end)
    view = memoryview(data)
    if zlib.crc32(view[:end]) != crc:
        raise FrameError("crc", "checksum mismatch")
    if key is not None:
        if not tagged:
            raise FrameError("auth", "frame without an authentication tag (this site requires one)")
        want = hmac.digest(key, view[:body_end], "sha256")[:TAG_SIZE]
        if not hmac.compare_digest(want, bytes(view[body_end:body_end + TAG_SIZE])):
            raise FrameError("auth", "authentication tag mismatch")
    elif tagged:
        raise FrameError("auth", "frame carries an authentication tag but this site has no key")
    mt = _BY_VALUE[mtype]
    if mt is None:
        raise FrameError("type", f"unknown message type {mtype}")
    if session is not None and sess != session:
        raise FrameError("session", f"session 0x{sess:08x}, expected 0x{session:08x}")
    if channel is not None and chan != channel:
        raise FrameError("channel", f"channel kind {chan}, expected {channel}")
    if flags & ~FLAG_TAG or reserved != _RESERVED:
        raise FrameError("flags", f"reserved flags 0x{flags:02x} / bytes {bytes(reserved)!r}")
    if send_ns < 0 or boot == 0:
        raise FrameError("range", f"send_ns {send_ns}, boot {boot}")
    mtype = mt
    if mtype in _HELLO_TYPES:
        payload = unpack_hello(view[HEADER_SIZE:body_end])
        return Frame(mtype, sess, site, port, seq, send_ns, payload, boot, chan, peer_boot)
    fixed = _FIXED_COUNT.get(mtype)
    if fixed is not None:
        if n != fixed:
            raise FrameError("count", f"{mtype.name} carries {fixed} values, got {n}")
        payload = _INTS[n].unpack_from(data, HEADER_SIZE)
        for v in payload:
            if v < 0:
                raise FrameError("range", f"timestamp {v} < 0")
        if mtype is MsgType.PONG and payload[2] < payload[1]:
            raise FrameError("range", "pong t3 before t2 on the same clock")
    else:
        payload = _FLOATS[n].unpack_from(data, HEADER_SIZE)
        for v in payload:
            if not -max_abs <= v <= max_abs:
                if math.isfinite(v):
                    raise FrameError("range", f"|{v}| > max_abs={max_abs}")
                raise FrameError("nonfinite", f"value {v}")
    return Frame(mtype, sess, site, port, seq, send_ns, payload, boot, chan, peer_boot)


class Decoder:
    """A receive-side decoder that never raises and counts every outcome.

    Parameters
    ----------
    session : int or None
        Expected session id (None: any).
    max_abs : float
        Largest accepted float magnitude (see :func:`decode`).
    channel : int or None
        Expected channel kind (None: any).
    key : bytes or None
        Pre-shared key: every frame must carry a valid tag (None: no tags).

    Attributes
    ----------
    counts : dict
        ``{"accepted": n, "rejected": {reason: n}}``; the ``rejected`` dict
        holds every key of :data:`REASONS` (zeros included), so a monitor can
        plot them without guessing.
    last_error : FrameError or None
        The most recent rejection (for a log line off the loop).
    """

    def __init__(self, session: int | None = None, max_abs: float = 1e6, *, channel: int | None = None,
                 key: bytes | None = None) -> None:
        if session is not None and not 0 <= session < U32:
            raise ValueError(f"session {session!r} must be a u32")
        if not (max_abs > 0 and math.isfinite(max_abs)):
            raise ValueError(f"max_abs {max_abs!r} must be finite and > 0")
        self.session = session
        self.channel = channel
        self.key = check_key(key)
        self.max_abs = float(max_abs)
        self.counts: dict = {"accepted": 0, "rejected": {r: 0 for r in REASONS}}
        self.last_error: FrameError | None = None

    def check(self, data) -> Frame | None:
        """Decode ``data`` without counting (a link's handshake): the frame, or None."""
        try:
            return decode(data, self.session, self.max_abs, channel=self.channel, key=self.key)
        except Exception:  # noqa: BLE001 - a handshake frame is either good or not
            return None

    def feed(self, data) -> Frame | None:
        """Decode ``data``; return the frame, or None if rejected (and counted)."""
        try:
            frame = decode(data, self.session, self.max_abs, channel=self.channel, key=self.key)
        except FrameError as exc:
            self.last_error = exc
            rej = self.counts["rejected"]
            rej[exc.reason] = rej.get(exc.reason, 0) + 1
            return None
        except Exception as exc:  # noqa: BLE001 - the loop must never see a decoder bug
            self.last_error = FrameError("internal", f"{type(exc).__name__}: {exc}")
            self.counts["rejected"]["internal"] += 1
            return None
        self.counts["accepted"] += 1
        return frame

    @property
    def rejected(self) -> int:
        """Total number of rejected frames."""
        return sum(self.counts["rejected"].values())


# --- clock ping/pong ----------------------------------------------------------


def ping(session: int, site: int, port: int, seq: int, t1_ns: int, *, boot: int = 1, channel: int = 0,
         peer_boot: int = 0) -> Frame:
    """A PING frame sent at ``t1_ns`` (sender's monotonic clock, int ns)."""
    return Frame(MsgType.PING, session, site, port, seq, t1_ns, (int(t1_ns),), boot, channel, peer_boot)


def pong(ping_frame: Frame, site: int, port: int, t2_ns: int, t3_ns: int, *, boot: int = 1,
         peer_boot: int = 0) -> Frame:
    """The PONG answering ``ping_frame``.

    Parameters
    ----------
    ping_frame : Frame
        The received PING (its ``seq`` is echoed so the pinger can match).
    site, port : int
        The responder's site and port.
    t2_ns : int
        When the PING was received (responder's clock, ns).
    t3_ns : int
        When this PONG is sent (responder's clock, ns), >= t2_ns.
    boot : int
        The responder's incarnation.
    peer_boot : int
        The incarnation the responder has adopted (0: none).
    """
    if ping_frame.type != MsgType.PING:
        raise FrameError("type", f"pong() needs a PING, got {ping_frame.type!r}")
    return Frame(MsgType.PONG, ping_frame.session, site, port, ping_frame.seq, t3_ns,
                 (int(ping_frame.payload[0]), int(t2_ns), int(t3_ns)), boot, ping_frame.channel, peer_boot)


def ping_time(frame: Frame) -> int:
    """t1 (ns) of a PING frame."""
    if frame.type != MsgType.PING:
        raise FrameError("type", f"not a PING: {frame.type!r}")
    return frame.payload[0]


def pong_times(frame: Frame) -> tuple[int, int, int]:
    """(t1, t2, t3) in ns of a PONG frame; add the local receive time t4 for
    :meth:`hapbridge.bridge.net.clock_sync.ClockOffsetEstimator.add`."""
    if frame.type != MsgType.PONG:
        raise FrameError("type", f"not a PONG: {frame.type!r}")
    t1, t2, t3 = frame.payload
    return t1, t2, t3
