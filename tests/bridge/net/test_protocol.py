"""Wire protocol: round trips, every rejection reason, decoder counters, fuzzing."""

from __future__ import annotations

import math
import random
import struct
import time
import zlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hapbridge.bridge.net import protocol as p
from hapbridge.errors import FrameError

SESSION = 0x1234ABCD

u8 = st.integers(0, 255)
u32 = st.integers(0, 2**32 - 1)
ns = st.integers(0, 2**63 - 1)
finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


@st.composite
def hellos(draw):
    blocks = tuple(draw(st.lists(st.tuples(st.integers(1, 255), st.just(0), st.binary(max_size=40)), max_size=3)))
    return p.Hello(draw(st.sampled_from([1, 2, 3])), draw(u8), draw(u8), draw(st.integers(0, p.MAX_VALUES)),
                   draw(st.integers(0, p.MAX_VALUES)), draw(finite), draw(st.binary(min_size=16, max_size=16)), blocks)


@st.composite
def frames(draw):
    mtype = draw(st.sampled_from(list(p.MsgType)))
    if mtype is p.MsgType.PING:
        payload = (draw(ns),)
    elif mtype is p.MsgType.PONG:
        t2 = draw(ns)
        payload = (draw(ns), t2, draw(st.integers(t2, 2**63 - 1)))
    elif mtype in (p.MsgType.HELLO, p.MsgType.BYE):
        payload = draw(hellos())
    else:
        payload = tuple(draw(st.lists(finite, max_size=p.MAX_VALUES)))
    return p.Frame(mtype, draw(u32), draw(u8), draw(u8), draw(u32), draw(ns), payload,
                   draw(st.integers(1, 2**32 - 1)), draw(st.sampled_from(sorted(p.CHANNELS.values()))), draw(u32))


def build(**kw) -> bytes:
    """Encode a SAMPLES frame with header fields overridden, re-computing the CRC
    (``body`` gives a payload's raw bytes instead of ``payload``)."""
    fields = dict(magic=p.MAGIC, version=p.PROTOCOL_VERSION, type=int(p.MsgType.SAMPLES), session=SESSION,
                  site=0, port=1, flags=0, channel=0, reserved=b"\0\0\0", seq=7, boot=9, peer_boot=5, send_ns=1000,
                  payload=(0.1, -2.0, 0.05), kind="d", tag=b"", body=None)
    fields.update(kw)
    raw = fields["body"]
    if raw is None:
        raw = struct.pack(f"<{len(fields['payload'])}{fields['kind']}", *fields["payload"])
    n = fields.get("count", len(raw) // 8)
    body = p.HEADER.pack(fields["magic"], fields["version"], fields["type"], fields["session"], fields["site"],
                         fields["port"], n, fields["flags"], fields["channel"], fields["reserved"], fields["seq"],
                         fields["boot"], fields["peer_boot"], fields["send_ns"])
    body += raw + fields["tag"]
    return body + p.CRC.pack(zlib.crc32(body))


HELLO = p.Hello(p.ROLE_BITS["slave"], 2, 2, 2, 2, 0.0, p.agreement_digest(p.two_site_agreement("tdpc", 0, 2, 2, 2, 2)))


def hello_body(roles=2, reserved=b"\0\0\0", blocks=b"", n_values=2) -> bytes:
    return p.HELLO_FIXED.pack(roles, 2, 2, n_values, 2, reserved, 0.0, HELLO.digest) + blocks


def build_hello(body: bytes, **kw) -> bytes:
    return build(type=int(p.MsgType.HELLO), body=body, **kw)


@settings(max_examples=300, deadline=None)
@given(frames())
def test_round_trip_is_exact(frame):
    data = p.encode(frame)
    if isinstance(frame.payload, p.Hello):
        assert len(data) == p.HEADER_SIZE + len(p.pack_hello(frame.payload)) + p.CRC_SIZE
    else:
        assert len(data) == p.HEADER_SIZE + 8 * len(frame.payload) + p.CRC_SIZE
    back = p.decode(data, session=frame.session)
    assert back == frame
    assert back.type is p.MsgType(frame.type)
    # ints stay ints (exact ns), floats are bit-exact
    assert all(type(a) is type(b) for a, b in zip(back.payload, frame.payload))
    assert p.peek_boot(data) == frame.boot


def test_documented_example_and_layout():
    f = p.Frame(type=p.MsgType.SAMPLES, session=SESSION, site=0, port=1, seq=7, send_ns=123456789,
                payload=(0.1, -2.0, 0.05), boot=9, peer_boot=5)
    data = p.encode(f)
    assert data[:2] == b"HB" and data[2] == 4 and data[3] == p.MsgType.SAMPLES
    assert struct.unpack_from("<I", data, 4)[0] == SESSION
    assert data[11] == 0 and data[12] == p.CHANNELS["tdpc"] and data[13:16] == b"\0\0\0"
    assert struct.unpack_from("<III", data, 16) == (7, 9, 5)
    assert struct.unpack_from("<q", data, 28)[0] == 123456789
    assert struct.unpack_from("<3d", data, 36) == (0.1, -2.0, 0.05)
    assert struct.unpack_from("<I", data, len(data) - 4)[0] == zlib.crc32(data[:-4])
    assert data == build(send_ns=123456789)
    assert len(data) == 64 and p.HEADER_SIZE == 36 and p.MAX_FRAME_SIZE == 312


def test_the_hello_layout_and_its_blocks():
    """A HELLO's body: 32 bytes (roles, the port layout, values each way, the parameter, the
    digest), then blocks padded to 8 bytes; an unknown block is kept unless critical."""
    h = HELLO._replace(blocks=((7, 0, b"abc"),))
    data = p.encode(p.Frame(p.MsgType.HELLO, SESSION, 1, 0, 0, 99, h, boot=3, peer_boot=4))
    body = data[p.HEADER_SIZE:-p.CRC_SIZE]
    assert data[10] == len(body) // 8 == 5  # 4 fixed words and one block word
    assert body[:5] == bytes([2, 2, 2, 2, 2]) and body[5:8] == b"\0\0\0"
    assert struct.unpack_from("<d", body, 8)[0] == 0.0 and body[16:32] == HELLO.digest
    assert body[32:36] == bytes([7, 0, 3, 0]) and body[36:39] == b"abc" and body[39:] == b"\0"
    back = p.decode(data, session=SESSION)
    assert back.payload == h and back.peer_boot == 4
    # the same block marked critical: this build does not know kind 7, so it is refused
    critical = HELLO._replace(blocks=((7, p.BLOCK_CRITICAL, b"abc"),))
    with pytest.raises(FrameError) as e:
        p.decode(p.encode(p.Frame(p.MsgType.HELLO, SESSION, 1, 0, 0, 99, critical, boot=3)), session=SESSION)
    assert e.value.reason == "hello" and "critical" in str(e.value)
    # the digest: the same agreement gives the same bytes, any difference others
    a = p.two_site_agreement("arc", 1.5, 1, 1, 2, 11)
    assert p.agreement_digest(a) == p.agreement_digest(dict(reversed(list(a.items()))))
    assert p.agreement_digest(a) != p.agreement_digest({**a, "parameter": 1.5000001})
    with pytest.raises(FrameError):
        p.encode(p.Frame(p.MsgType.HELLO, SESSION, 1, 0, 0, 99, (1.0, 2.0), boot=3))  # floats are no HELLO


def test_ping_pong_helpers_exact_ns():
    t1 = 2**62 + 12345  # beyond float64's exact integer range
    ping = p.ping(SESSION, site=1, port=0, seq=42, t1_ns=t1)
    ping_back = p.decode(p.encode(ping), session=SESSION)
    assert p.ping_time(ping_back) == t1
    pong = p.pong(ping_back, site=0, port=0, t2_ns=t1 + 7, t3_ns=t1 + 9)
    pong_back = p.decode(p.encode(pong), session=SESSION)
    assert p.pong_times(pong_back) == (t1, t1 + 7, t1 + 9)
    assert pong_back.seq == 42 and pong_back.send_ns == t1 + 9
    with pytest.raises(FrameError) as e:
        p.pong_times(ping_back)
    assert e.value.reason == "type"
    with pytest.raises(FrameError):
        p.pong(pong_back, 0, 0, 1, 2)


def rejections() -> dict[str, bytes]:
    good = build()
    crc_bad = bytearray(good)
    crc_bad[40] ^= 0x01
    pong_bad = build(type=int(p.MsgType.PONG), payload=(1, 10, 5), kind="q")
    return {
        "short": good[:10],
        "magic": build(magic=b"XX"),
        "version": build(version=1),
        "version_future": build(version=p.PROTOCOL_VERSION + 1),
        "version_2": build(version=2),
        "length": good + b"\0",
        "crc": bytes(crc_bad),
        "type": build(type=99),
        "session": build(session=0xDEADBEEF),
        "count": build(type=int(p.MsgType.PING), payload=(1, 2), kind="q"),
        "nonfinite": build(payload=(0.0, math.nan)),
        "range": build(payload=(2e6,)),
        "flags": build(flags=4),
        "flags_reserved": build(reserved=b"\0\x01\0"),
        "range_boot": build(boot=0),
        "channel": build(channel=1),
        "auth": build(flags=p.FLAG_TAG, tag=b"\0" * p.TAG_SIZE),
        "range_pong": pong_bad,
        "range_negative_ts": build(type=int(p.MsgType.PING), payload=(-5,), kind="q"),
        "nonfinite_inf": build(payload=(math.inf,)),
        "length_count": build(count=33, payload=()),
        "hello_short": build_hello(hello_body()[:24]),
        "hello_roles": build_hello(hello_body(roles=0)),
        "hello_roles_bits": build_hello(hello_body(roles=4)),
        "hello_reserved": build_hello(hello_body(reserved=b"\0\1\0")),
        "hello_values": build_hello(hello_body(n_values=33)),
        "hello_block_overrun": build_hello(hello_body(blocks=bytes([9, 0, 200, 0, 0, 0, 0, 0]))),
        "hello_block_kind0": build_hello(hello_body(blocks=bytes([0, 0, 0, 0, 0, 0, 0, 0]))),
        "hello_block_flags": build_hello(hello_body(blocks=bytes([9, 2, 0, 0, 0, 0, 0, 0]))),
        "hello_block_padding": build_hello(hello_body(blocks=bytes([9, 0, 1, 0, 5, 0, 1, 0]))),
        "hello_block_critical": build_hello(hello_body(blocks=bytes([9, 1, 0, 0, 0, 0, 0, 0]))),
        "nonfinite_hello": build_hello(p.HELLO_FIXED.pack(2, 2, 2, 2, 2, b"\0\0\0", math.nan, HELLO.digest)),
    }


@pytest.mark.parametrize("name,data", sorted(rejections().items()))
def test_every_reason_raises_and_is_counted(name, data):
    reason = name.split("_")[0]
    assert reason in p.REASONS
    with pytest.raises(FrameError) as e:
        p.decode(data, session=SESSION, channel=0)
    assert e.value.reason == reason
    dec = p.Decoder(session=SESSION, max_abs=1e6, channel=0)
    assert dec.feed(data) is None
    assert dec.counts["accepted"] == 0
    assert dec.counts["rejected"][reason] == 1
    assert dec.rejected == 1
    assert dec.last_error.reason == reason


def test_wrong_session_and_version_are_ignored_and_counted_amid_good_frames():
    dec = p.Decoder(session=SESSION)
    good = [p.encode(p.Frame(p.MsgType.SAMPLES, SESSION, 1, 0, i, 1000 + i, (float(i),))) for i in range(10)]
    other = p.encode(p.Frame(p.MsgType.SAMPLES, SESSION + 1, 1, 0, 99, 1, (1.0,)))
    future = build(version=p.PROTOCOL_VERSION + 1)
    v2 = build(version=3)   # the previous version: no peer_boot, a HELLO without the role
    accepted = []
    for i, g in enumerate(good):
        accepted.append(dec.feed(g))
        if i % 2:
            assert dec.feed(other) is None
        if i % 3 == 0:
            assert dec.feed(future) is None
            assert dec.feed(v2) is None
    assert [f.seq for f in accepted] == list(range(10))
    assert dec.counts["accepted"] == 10
    assert dec.counts["rejected"]["session"] == 5
    assert dec.counts["rejected"]["version"] == 8
    assert dec.rejected == 13
    # session=None accepts any session
    assert p.Decoder(session=None).feed(other).session == SESSION + 1


def test_decoder_max_abs_is_configurable():
    data = p.encode(p.Frame(p.MsgType.SAMPLES, SESSION, 0, 0, 0, 0, (50.0,)))
    assert p.Decoder(SESSION, max_abs=10.0).feed(data) is None
    assert p.Decoder(SESSION, max_abs=100.0).feed(data).payload == (50.0,)
    with pytest.raises(ValueError):
        p.Decoder(SESSION, max_abs=math.nan)


@pytest.mark.parametrize("bad,reason", [
    (dict(payload=(math.nan,)), "nonfinite"),
    (dict(payload=tuple([0.0] * 33)), "length"),
    (dict(seq=2**32), "range"),
    (dict(site=256), "range"),
    (dict(send_ns=-1), "range"),
    (dict(type=p.MsgType.PING, payload=(1, 2)), "count"),
    (dict(type=p.MsgType.PING, payload=(-1,)), "range"),
    (dict(type=77), "type"),
])
def test_encode_refuses_bad_frames(bad, reason):
    fields = dict(type=p.MsgType.SAMPLES, session=SESSION, site=0, port=0, seq=0, send_ns=0, payload=(1.0,))
    fields.update(bad)
    with pytest.raises(FrameError) as e:
        p.encode(p.Frame(**fields))
    assert e.value.reason == reason


def test_fuzz_random_and_mutated_frames_never_crash():
    """100 000 random and mutated inputs: each is accepted (then it re-encodes to
    the same bytes) or rejected with a known reason; the counters add up."""
    rng = random.Random(20261213)
    dec = p.Decoder(session=SESSION)
    seeds = []
    for i in range(64):
        t = list(p.MsgType)[i % 5]
        if t is p.MsgType.PING:
            payload = (rng.randrange(2**62),)
        elif t is p.MsgType.PONG:
            a = rng.randrange(2**61)
            payload = (rng.randrange(2**62), a, a + rng.randrange(10**9))
        elif t in (p.MsgType.HELLO, p.MsgType.BYE):
            payload = HELLO._replace(roles=rng.choice([1, 2]), blocks=((rng.randrange(1, 256), 0, rng.randbytes(5)),)
                                     if rng.random() < 0.5 else ())
        else:
            payload = tuple(rng.uniform(-100, 100) for _ in range(rng.randrange(p.MAX_VALUES + 1)))
        seeds.append(p.encode(p.Frame(t, SESSION, rng.randrange(256), rng.randrange(256),
                                      rng.randrange(2**32), rng.randrange(2**62), payload, 1 + rng.randrange(2**31),
                                      0, rng.randrange(2**32))))
    n_total = 100_000
    accepted_valid = 0
    t0 = time.perf_counter()
    for i in range(n_total):
        mode = i % 4
        if mode == 0:  # random bytes of random length
            data = rng.randbytes(rng.randrange(0, 2 * p.MAX_FRAME_SIZE))
        else:
            data = bytearray(rng.choice(seeds))
            if mode == 1:  # flip 1-4 bits
                for _ in range(rng.randrange(1, 5)):
                    j = rng.randrange(len(data))
                    data[j] ^= 1 << rng.randrange(8)
            elif mode == 2:  # truncate or extend
                data = data[: rng.randrange(len(data))] if rng.random() < 0.5 else data + rng.randbytes(rng.randrange(1, 16))
            else:  # mutate a header field and fix the CRC (reaches the semantic checks)
                j = rng.randrange(min(p.HEADER_SIZE + 8, len(data) - 4))
                data[j] = rng.randrange(256)
                if j >= p.HEADER_SIZE and len(data) > p.HEADER_SIZE + 8:
                    data[j:j + 8] = struct.pack("<d", rng.choice([math.nan, math.inf, -1e9, 1.0]))
                body = bytes(data[:-4])
                data[-4:] = p.CRC.pack(zlib.crc32(body))
            data = bytes(data)
        frame = dec.feed(data)
        if frame is not None:
            assert p.encode(frame) == data
            accepted_valid += 1
    elapsed = time.perf_counter() - t0
    counts = dec.counts
    assert counts["accepted"] == accepted_valid
    assert counts["accepted"] + sum(counts["rejected"].values()) == n_total
    assert counts["rejected"]["internal"] == 0
    assert set(counts["rejected"]) == set(p.REASONS)
    # the fuzzer really reaches the checks behind the CRC
    for reason in ("short", "magic", "version", "length", "crc", "type", "session", "nonfinite", "range", "hello"):
        assert counts["rejected"][reason] > 0, (reason, counts)
    assert counts["accepted"] > 0
    print(f"fuzz: {n_total} inputs in {elapsed:.1f} s, {counts}")


KEY = bytes(range(32))


def test_authenticated_frames_round_trip_and_every_forgery_is_refused():
    f = p.Frame(p.MsgType.SAMPLES, SESSION, 1, 0, 11, 5000, (1.0, -2.0), boot=77)
    data = p.encode(f, key=KEY)
    assert len(data) == p.HEADER_SIZE + 16 + p.TAG_SIZE + p.CRC_SIZE and data[11] == p.FLAG_TAG
    assert p.decode(data, session=SESSION, key=KEY) == f
    reasons = {}
    for name, frame_bytes, key in (
        ("wrong key", data, bytes(32)),
        ("no tag where one is required", p.encode(f), KEY),
        ("a tag where none is expected", data, None),
    ):
        with pytest.raises(FrameError) as e:
            p.decode(frame_bytes, session=SESSION, key=key)
        reasons[name] = e.value.reason
    # a changed value with the CRC made good again: only the tag tells
    forged = bytearray(data)
    forged[p.HEADER_SIZE] ^= 0x40
    forged[-4:] = p.CRC.pack(zlib.crc32(bytes(forged[:-4])))
    with pytest.raises(FrameError) as e:
        p.decode(bytes(forged), session=SESSION, key=KEY)
    reasons["changed value"] = e.value.reason
    assert set(reasons.values()) == {"auth"}, reasons
    with pytest.raises(FrameError):
        p.Decoder(session=SESSION, key=b"short")


def test_a_version_1_frame_is_refused_by_its_version():
    """The layout of version 1 (24-byte header: no flags bits, channel, boot) is counted as 'version'."""
    body = struct.pack("<2sBBIBBBBIq2d", b"HB", 1, int(p.MsgType.SAMPLES), SESSION, 1, 0, 2, 0, 5, 1000, 0.5, 0.25)
    v1 = body + p.CRC.pack(zlib.crc32(body))
    dec = p.Decoder(session=SESSION)
    assert dec.feed(v1) is None and dec.counts["rejected"]["version"] == 1
    assert dec.feed(body[:3]) is None and dec.counts["rejected"]["version"] == 2  # said even when cut short


def test_a_version_3_hello_is_refused_by_its_version():
    """Version 3's HELLO (32-byte header, three floats: ports, values, parameter; no role, no
    peer_boot) would pair two masters: it is refused as 'version', not read."""
    body = struct.pack("<2sBBIBBBBB3sIIq3d", b"HB", 3, int(p.MsgType.HELLO), SESSION, 0, 0, 3, 0, 0, b"\0\0\0", 0,
                       7, 1000, 2.0, 2.0, 0.0)
    v3 = body + p.CRC.pack(zlib.crc32(body))
    with pytest.raises(FrameError) as e:
        p.decode(v3, session=SESSION)
    assert e.value.reason == "version" and "version 3" in str(e.value)


@settings(max_examples=100, deadline=None)
@given(st.lists(finite, min_size=0, max_size=p.MAX_VALUES), u32, ns, st.integers(1, 2**32 - 1),
       st.booleans())
def test_sample_encoder_writes_the_bytes_encode_writes(values, seq, send_ns, boot, keyed):
    key = KEY if keyed else None
    enc = p.SampleEncoder(SESSION, 1, 0, len(values), boot=boot, channel=1, key=key)
    peer = boot ^ 0x5A5A5A5A
    ref = p.encode(p.Frame(p.MsgType.SAMPLES, SESSION, 1, 0, seq, send_ns, tuple(values), boot, 1, peer), key=key)
    assert enc.encode(seq, send_ns, values, peer) == ref
    if values:
        with pytest.raises(FrameError):
            enc.encode(seq, send_ns, [math.nan] + values[1:])
