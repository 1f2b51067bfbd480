"""The CAN amplifier payload and id map (pure)."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hapbridge.drivers.force_sensor import can_protocol as cp
from hapbridge.errors import ConfigError, ProtocolError


@given(c=st.integers(-(1 << 31), (1 << 31) - 1), seq=st.integers(0, 1000), status=st.integers(0, 255),
       ts=st.integers(0, 10**6))
def test_payload_round_trip(c, seq, status, ts):
    data = cp.encode_payload(c, seq, status, ts)
    assert len(data) == 8
    assert cp.decode_payload(data) == (c, seq & 0xFF, status, ts & 0xFFFF)


def test_payload_layout():
    data = cp.encode_payload(-1, 7, 1, 0x1234)
    assert data == b"\xff\xff\xff\xff\x07\x01\x34\x12"
    with pytest.raises(ProtocolError):
        cp.decode_payload(data[:7])


def test_id_map_decodes_ours_and_counts_the_rest():
    m = cp.CanIdMap([0x180, 0x181])
    r = m.decode(0x181, cp.encode_payload(42, 3, 0, 100))
    assert r == cp.CanReading(1, 42, 3, 0, 100)
    assert m.decode(0x200, cp.encode_payload(1, 0)) is None and m.foreign == 1
    assert m.decode(0x180, b"\x00" * 4) is None and m.malformed == 1
    assert m.decode(0x180, cp.encode_payload(1, 0), is_remote_frame=True) is None and m.malformed == 2
    assert m.decode(0x180, cp.encode_payload(1, 0), is_extended_id=True) is None and m.foreign == 2


def test_per_channel_sequence_gaps_wrap_at_256():
    m = cp.CanIdMap([0x10, 0x11])
    for s in (254, 255, 0, 3, 3):
        m.decode(0x10, cp.encode_payload(0, s))
    for s in (9, 10):
        m.decode(0x11, cp.encode_payload(0, s))
    assert m.seq_gaps == 1 and m.frames_lost == 2 and m.repeated == 1


@pytest.mark.parametrize("ids", [[], [0x800], [1, 1], ["a"], [True]])
def test_bad_id_maps_are_config_errors(ids):
    with pytest.raises(ConfigError, match="can_ids"):
        cp.CanIdMap(ids)


def test_filters_select_exactly_the_ids():
    m = cp.CanIdMap([0x1ABCDE01], extended=True)
    assert m.filters() == [{"can_id": 0x1ABCDE01, "can_mask": 0x1FFFFFFF, "extended": True}]
