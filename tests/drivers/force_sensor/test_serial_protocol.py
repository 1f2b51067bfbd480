"""The serial DAQ frame codec and stream decoder (pure, no I/O)."""

import binascii

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hapbridge.drivers.force_sensor import serial_protocol as sp
from hapbridge.errors import ProtocolError

counts_st = st.lists(st.integers(-(1 << 31), (1 << 31) - 1), min_size=1, max_size=8)


def test_crc_is_ccitt_false_check_value():
    # The catalogue check value of CRC-16/CCITT-FALSE.
    assert sp.crc16_ccitt(b"123456789") == 0x29B1


def test_frame_layout_matches_the_documented_table():
    f = sp.encode_frame(0x1234, 0xDEADBEEF, [-2, 5], status=sp.STATUS_SATURATED)
    assert len(f) == sp.frame_size(2) == 10 + 8 + 2
    assert f[:2] == b"\xa5\x5a" and f[2] == 2 and f[3] == 1
    assert f[4:6] == b"\x34\x12" and f[6:10] == b"\xef\xbe\xad\xde"
    assert f[10:14] == (-2).to_bytes(4, "little", signed=True)
    assert int.from_bytes(f[-2:], "little") == binascii.crc_hqx(f[2:-2], 0xFFFF)


@given(seq=st.integers(0, 2**20), ts=st.integers(0, 2**40), counts=counts_st, status=st.integers(0, 255))
def test_round_trip(seq, ts, counts, status):
    fr = sp.decode_frame(sp.encode_frame(seq, ts, counts, status))
    assert fr == sp.Frame(seq & 0xFFFF, ts & 0xFFFFFFFF, status, tuple(counts))


@pytest.mark.parametrize("mutate, words", [
    (lambda b: b[:-1], "short"),
    (lambda b: b + b"\x00", "long"),
    (lambda b: b"\x00" + b[1:], "sync"),
    (lambda b: b[:2] + b"\x09" + b[3:], "channel count"),
    (lambda b: b[:12] + bytes([b[12] ^ 1]) + b[13:], "CRC"),
])
def test_decode_frame_refuses_corruption(mutate, words):
    good = sp.encode_frame(1, 2, [3, 4])
    with pytest.raises(ProtocolError, match=words):
        sp.decode_frame(mutate(good))


def test_encode_refuses_out_of_range():
    with pytest.raises(ProtocolError):
        sp.encode_frame(0, 0, [1 << 31])
    with pytest.raises(ProtocolError):
        sp.encode_frame(0, 0, [])


@settings(max_examples=60, deadline=None)
@given(data=st.data(), n=st.integers(1, 4), frames=st.integers(1, 30))
def test_any_chunking_gives_the_same_frames(data, n, frames):
    rng = np.random.default_rng(frames)
    stream = b"".join(sp.encode_frame(k, 1000 * k, rng.integers(-2**23, 2**23, n).tolist()) for k in range(frames))
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=10)))
    dec = sp.StreamDecoder(n)
    out = []
    prev = 0
    for c in cuts + [len(stream)]:
        out += dec.feed(stream[prev:c])
        prev = c
    assert [f.seq for f in out] == list(range(frames))
    assert dec.stats.bytes_discarded == 0 and dec.stats.seq_gaps == 0


def test_resync_after_garbage_counts_the_bytes():
    dec = sp.StreamDecoder(1)
    garbage = b"\x00\xa5\x13\x5a\xa5\xff" * 5 + b"\xa5"  # includes lone sync bytes
    stream = sp.encode_frame(0, 0, [1]) + garbage + sp.encode_frame(1, 10, [2])
    out = dec.feed(stream)
    assert [f.counts for f in out] == [(1,), (2,)]
    assert dec.stats.bytes_discarded == len(garbage)
    assert dec.stats.frames == 2


def test_sync_split_across_chunks_is_kept():
    dec = sp.StreamDecoder(1)
    f = sp.encode_frame(3, 0, [9])
    assert dec.feed(b"zz" + f[:1]) == []
    assert [x.seq for x in dec.feed(f[1:])] == [3]
    assert dec.stats.bytes_discarded == 2


def test_bad_crc_is_counted_and_the_next_frame_recovered():
    dec = sp.StreamDecoder(2)
    bad = bytearray(sp.encode_frame(0, 0, [5, 6]))
    bad[11] ^= 0x40
    out = dec.feed(bytes(bad) + sp.encode_frame(1, 0, [7, 8]))
    assert [f.seq for f in out] == [1]
    assert dec.stats.bad_crc == 1 and dec.stats.short_frames == 0


def test_short_frame_followed_by_a_good_one():
    dec = sp.StreamDecoder(3)
    full = sp.encode_frame(0, 0, [1, 2, 3])
    out = dec.feed(full[:9] + sp.encode_frame(1, 0, [4, 5, 6]) + sp.encode_frame(2, 0, [7, 8, 9]))
    assert [f.seq for f in out] == [1, 2]
    assert dec.stats.short_frames == 1
    assert dec.stats.seq_gaps == 0  # the first good frame starts the history


def test_wrong_channel_count_is_a_bad_header():
    dec = sp.StreamDecoder(1)
    out = dec.feed(sp.encode_frame(0, 0, [1, 2]) + sp.encode_frame(1, 0, [3]))
    assert [f.counts for f in out] == [(3,)]
    assert dec.stats.bad_header >= 1


def test_sequence_gaps_wrap_and_repeats():
    dec = sp.StreamDecoder(1)
    seqs = [65533, 65534, 65535, 0, 1, 5, 5, 6]
    dec.feed(b"".join(sp.encode_frame(s, 0, [0]) for s in seqs))
    assert dec.stats.frames == len(seqs)
    assert dec.stats.seq_gaps == 1 and dec.stats.frames_lost == 3
    assert dec.stats.repeated == 1


def test_buffer_is_bounded():
    dec = sp.StreamDecoder(1, max_buffer=64)
    dec.feed(b"\xa5\x5a\x01" + b"\x00" * 5)  # a header start, then silence
    dec.feed(b"\xa5" * 1000)
    assert len(dec._buf) <= 64


@settings(max_examples=60, deadline=None)
@given(data=st.data(), n_frames=st.integers(1, 20))
def test_every_intact_frame_survives_garbage_between_frames(data, n_frames):
    frames = [sp.encode_frame(k, 7 * k, [k, -k]) for k in range(n_frames)]
    junk = [data.draw(st.binary(max_size=40)) for _ in range(n_frames + 1)]
    stream = junk[0] + b"".join(f + j for f, j in zip(frames, junk[1:]))
    dec = sp.StreamDecoder(2)
    out = []
    step = data.draw(st.integers(1, 64))
    for i in range(0, len(stream), step):
        out += dec.feed(stream[i:i + step])
    # every real frame is recovered in order (garbage could add a frame only by passing the CRC by chance)
    ours = [f.seq for f in out if f.counts == (f.seq, -f.seq) and f.timestamp_us == 7 * f.seq]
    assert ours == list(range(n_frames))
    assert dec.stats.bytes_discarded >= sum(len(j) for j in junk) - 40  # junk is counted (a tail may wait)
