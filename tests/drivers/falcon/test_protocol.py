"""Falcon wire protocol: packet codecs, stream reassembly, FTDI baud, firmware loader."""

import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hapbridge.drivers.falcon import protocol as P
from hapbridge.errors import DeviceTimeoutError, ProtocolError
from hapbridge.sim_devices.falcon import FalconWire

int16 = st.integers(-32768, 32767)


def test_command_bytes_match_the_documented_layout():
    pkt = P.encode_command((0x1234, -1, 0), P.LED_GREEN, homing=True)
    # '<', 0x1234 least-significant nibble first (4,3,2,1), -1 = 0xffff, 0, LEDs|homing, spare, '>'
    assert pkt == b"<EDCB" + b"PPPP" + b"AAAA" + bytes([0x41 + 0x3, 0x41]) + b">"


def test_status_bytes_match_the_documented_layout():
    raw = b"<" + b"BAAA" + b"PPPP" + b"AAAI" + bytes([0x41 + 0x74, 0x41]) + b">"
    pkt = P.decode_status(raw)
    assert pkt.encoders == (1, -1, -32768)  # 0x8000 in the last motor
    assert pkt.buttons == P.BUTTON_CENTRE
    assert pkt.homing_status == 0x7 and pkt.homed


@given(st.tuples(int16, int16, int16), st.sampled_from([0, 2, 4, 8, 10, 14]), st.booleans())
def test_command_round_trip(cmds, leds, homing):
    pkt = P.decode_command(P.encode_command(cmds, leds, homing))
    assert pkt.commands == cmds and pkt.leds == leds and pkt.homing == homing


@given(st.tuples(int16, int16, int16), st.integers(0, 15), st.integers(0, 7))
def test_status_round_trip(enc, buttons, homing):
    pkt = P.decode_status(P.encode_status(enc, buttons, homing))
    assert (pkt.encoders, pkt.buttons, pkt.homing_status) == (enc, buttons, homing)


@pytest.mark.parametrize("bad", [32768, -32769, 100000, 1.5])
def test_out_of_range_commands_are_refused_not_wrapped(bad):
    with pytest.raises(ValueError, match="int16|no 16-bit wrap"):
        P.encode_command((0, bad, 0))


def test_unknown_led_bits_refused():
    with pytest.raises(ValueError, match="leds"):
        P.encode_command((0, 0, 0), leds=0x1)


GOOD = P.encode_status((100, -200, 300), 1, 7)


@pytest.mark.parametrize("mutate, match", [
    (lambda b: b[:15], "15 bytes"),
    (lambda b: b"[" + b[1:], "framing"),
    (lambda b: b[:15] + b"]", "framing"),
    (lambda b: b[:3] + b"Q" + b[4:], "byte 3"),          # 0x51 is not a nibble
    (lambda b: b[:7] + b"\x00" + b[8:], "byte 7"),
    (lambda b: b[:13] + b"\xc1" + b[14:], "byte 13"),    # beyond 7 bits of status
    (lambda b: b[:14] + b"z" + b[15:], "byte 14"),
])
def test_corrupt_status_packets_raise_protocol_error(mutate, match):
    with pytest.raises(ProtocolError, match=match):
        P.decode_status(mutate(GOOD))


def test_assembler_resyncs_after_garbage_and_counts_it():
    a = P.PacketAssembler()
    stream = b"\x00\xff>>xy" + GOOD + b"<<AB" + GOOD + GOOD[:7]
    got = a.feed(stream)
    assert [p.encoders for p in got] == [(100, -200, 300)] * 2
    assert a.packets == 2
    assert a.garbage_bytes >= 6 + 4
    assert a.malformed >= 1
    assert a.pending == 7                 # the partial packet waits for its tail
    assert len(a.feed(GOOD[7:])) == 1


def test_assembler_handles_byte_by_byte_and_short_reads():
    a = P.PacketAssembler()
    out = []
    for i in range(len(GOOD) * 3):
        out += a.feed(bytes([(GOOD * 3)[i]]))
    assert len(out) == 3 and a.garbage_bytes == 0 and a.malformed == 0


def test_assembler_drops_a_packet_with_a_bad_nibble_and_keeps_the_next():
    a = P.PacketAssembler()
    bad = GOOD[:5] + b"\x7f" + GOOD[6:]
    got = a.feed(bad + GOOD)
    assert len(got) == 1 and a.malformed == 1


@pytest.mark.parametrize("divisor, baud", [(0x4138, 9600.0), (0x15, 3e6 / 21), (0x2, 1.5e6), (0x8001, 3e6 / 1.25)])
def test_ftdi_divisor_to_baud(divisor, baud):
    assert P.ftdi_divisor_to_baud(divisor) == pytest.approx(baud)


def test_ftdi_divisor_zero_refused():
    with pytest.raises(ValueError):
        P.ftdi_divisor_to_baud(0x4000)


# --- the firmware loader against the wire behaviour, in memory ---------------------------


class WireTransport:
    """A transport straight into the double's protocol core (no pty, no USB)."""

    def __init__(self, wire, drop_echo_bytes=0, hold_dtr_low=False):
        self.wire = wire
        self.rx = bytearray()
        self.drop = drop_echo_bytes
        self.hold_dtr_low = hold_dtr_low
        self.calls = []

    def write(self, data):
        for _, reply in self.wire.on_bytes(bytes(data)):
            if self.drop and len(reply) == P.FIRMWARE_CHUNK:
                reply, self.drop = reply[:-1], self.drop - 1
            self.rx += reply

    def read(self, size, timeout_s):
        if not self.rx:
            time.sleep(min(timeout_s, 0.0005))
        out = bytes(self.rx[:size])
        del self.rx[:size]
        return out

    def set_baud_divisor(self, divisor):
        self.calls.append(("baud", divisor))
        self.wire.set_baud(P.ftdi_divisor_to_baud(divisor))
        self.wire.baud_changed()

    def set_dtr(self, high):
        self.calls.append(("dtr", high))
        self.wire.set_modem(dtr=False if self.hold_dtr_low else high)

    def set_rts(self, high):
        self.calls.append(("rts", high))
        self.wire.set_modem(rts=high)

    def set_line_8n1_no_flow(self):
        self.calls.append(("8n1",))

    def purge(self):
        self.calls.append(("purge",))
        self.rx.clear()
        self.wire.purge()

    def set_latency_ms(self, ms):
        self.calls.append(("latency", ms))

    def close(self):
        pass


FAST = dict(handshake_tries=5, reply_timeout_s=0.01, chunk_timeout_s=0.05)


def test_firmware_load_follows_the_documented_steps(firmware_bytes):
    wire = FalconWire()
    t = WireTransport(wire)
    report = P.load_firmware(t, firmware_bytes, **FAST)
    assert report.attempts == 1 and report.chunks == -(-8492 // 62) == 137
    assert bytes(wire.firmware_received) == firmware_bytes
    assert wire.mode == "running"
    # 16 ms latency, 9600, 8N1, RTS low, DTR low then high ... 0x15 ... normal: 1 ms, 0x2, purge
    steps = [c for c in t.calls if c[0] != "purge"]
    assert steps[:5] == [("latency", 16), ("baud", 0x4138), ("8n1",), ("rts", False), ("dtr", False)]
    assert steps[5:8] == [("dtr", True), ("dtr", False), ("baud", 0x15)]
    assert steps[-2:] == [("latency", 1), ("baud", 0x2)]
    assert t.calls[-1] == ("purge",)


def test_flaky_first_handshakes_are_retried(firmware_bytes):
    wire = FalconWire(fail_handshakes=3)
    report = P.load_firmware(WireTransport(wire), firmware_bytes, **FAST)
    assert report.handshake1_tries == 4 and report.attempts == 1
    assert wire.mode == "running"


def test_echo_mismatch_fails_the_attempt_and_the_next_attempt_succeeds(firmware_bytes):
    wire = FalconWire(echo_mismatches=1)
    report = P.load_firmware(WireTransport(wire), firmware_bytes, attempts=3, **FAST)
    assert report.attempts == 2 and report.echo_mismatches == 1
    assert "echo differs" in report.errors[0]
    assert bytes(wire.firmware_received) == firmware_bytes


def test_persistent_echo_mismatch_gives_protocol_error_with_report(firmware_bytes):
    wire = FalconWire(echo_mismatches=100)
    with pytest.raises(ProtocolError, match="echo differs") as info:
        P.load_firmware(WireTransport(wire), firmware_bytes, attempts=3, **FAST)
    assert info.value.report.attempts == 3 and info.value.report.echo_mismatches == 3
    assert wire.mode != "running"


def test_short_echo_is_a_protocol_error(firmware_bytes):
    wire = FalconWire()
    with pytest.raises(ProtocolError, match="61 of 62 bytes"):
        P.load_firmware(WireTransport(wire, drop_echo_bytes=100), firmware_bytes, attempts=1, **FAST)


def test_silent_device_times_out():
    wire = FalconWire()
    wire.stall()  # irrelevant in the boot loader; a device that never answers:
    wire.fail_handshakes = 10**6
    with pytest.raises(DeviceTimeoutError, match="no answer"):
        P.load_firmware(WireTransport(wire), b"\x01" * 100, attempts=2, **FAST)


def test_handshake_needs_dtr_high(firmware_bytes):
    """The double answers handshake 1 only with DTR raised: a loader skipping the step fails."""
    wire = FalconWire()
    with pytest.raises(DeviceTimeoutError):
        P.load_firmware(WireTransport(wire, hold_dtr_low=True), firmware_bytes, attempts=1, **FAST)
    assert wire.handshake1_seen == FAST["handshake_tries"]


def test_wrong_image_size_never_starts(firmware_bytes):
    wire = FalconWire()
    P.load_firmware(WireTransport(wire), firmware_bytes[:-62], **FAST)
    assert wire.mode == "loading"  # still waiting for the rest: no packets will come back
    assert wire.on_bytes(P.encode_command((0, 0, 0))) == []


def test_running_wire_replies_once_per_packet_and_ignores_garbage():
    wire = FalconWire(firmware_loaded=True, latency_s=0.0)
    wire.set_baud(1.5e6)
    replies = wire.on_bytes(b"junk" + P.encode_command((0, 0, 0)) + P.encode_command((1, 2, 3))[:9])
    assert len(replies) == 1
    assert len(wire.on_bytes(P.encode_command((1, 2, 3))[9:])) == 1
    assert wire.assembler.garbage_bytes == 4
    wire.inject_garbage(5)
    (delay, data), = wire.on_bytes(P.encode_command((0, 0, 0)))
    a = P.PacketAssembler()
    assert len(a.feed(data)) == 1 and len(data) == 21


@settings(max_examples=30)
@given(st.binary(max_size=80))
def test_random_bytes_never_crash_the_assembler(data):
    a = P.PacketAssembler()
    pkts = a.feed(data + GOOD)
    assert pkts and pkts[-1].encoders == (100, -200, 300)
