"""The Falcon double behaves like the device: physics, homing, FTDI framing."""

import array
import time

import numpy as np
import pytest

from hapbridge.drivers.falcon import kinematics as K
from hapbridge.drivers.falcon import protocol as P
from hapbridge.sim_devices.falcon import FakeFtdiBackend, FalconPlant, FalconWire, PtyFalcon


def _drive(plant, force_n, seconds, dt=0.001):
    for _ in range(int(seconds / dt)):
        plant.commands = K.force_to_motor_commands(plant.p, force_n).commands
        plant.advance(dt)


@pytest.mark.parametrize("force", [[1.0, 0.0, 0.0], [0.0, -1.5, 0.0], [0.0, 0.0, 2.0]])
def test_steady_state_is_force_over_hand_stiffness(force):
    plant = FalconPlant(hand_stiffness_n_per_m=200.0)
    x0 = plant.position_m.copy()
    _drive(plant, np.array(force), 1.0)
    # the wire command is rounded to integers: about 1 % of a 1 N force
    np.testing.assert_allclose(plant.position_m - x0, np.array(force) / 200.0, atol=2.5e-4)
    assert np.linalg.norm(plant.v) < 1e-3


def test_motor_force_is_j_minus_t_tau():
    plant = FalconPlant()
    f = np.array([0.3, -0.2, 1.0])
    plant.commands = K.force_to_motor_commands(plant.p, f).commands
    np.testing.assert_allclose(plant.motor_force_n(plant.p), f, atol=0.01)


def test_huge_commands_hit_the_end_stop_not_an_exception():
    plant = FalconPlant(hand_stiffness_n_per_m=0.0)
    plant.commands = np.array([32767, -32768, 32767])
    for _ in range(500):
        plant.advance(0.002)
        K.inverse_kinematics(plant.p)  # always reachable
        plant.encoder_counts()
    assert np.isfinite(plant.p).all()


def test_encoders_carry_an_offset_until_homed():
    plant = FalconPlant(encoder_offset_counts=(100, -50, 25))
    raw = np.array(K.angles_to_encoders(K.inverse_kinematics(plant.p)))
    np.testing.assert_array_equal(np.array(plant.encoder_counts()) - raw, [100, -50, 25])
    plant.homed = True
    np.testing.assert_array_equal(plant.encoder_counts(), raw)


def test_homing_bits_come_on_one_by_one_while_in_homing_mode():
    wire = FalconWire(firmware_loaded=True, latency_s=0.0, homing_duration_s=0.06)
    wire.set_baud(1.5e6)
    seen = []
    a = P.PacketAssembler()
    t_end = time.monotonic() + 5.0
    wire.on_bytes(P.encode_command((0, 0, 0), homing=False))
    for _ in range(20):  # not in homing mode: nothing happens
        (_, data), = wire.on_bytes(P.encode_command((0, 0, 0), P.LED_RED, homing=False))
        assert a.feed(data)[0].homing_status == 0
    while time.monotonic() < t_end:
        (_, data), = wire.on_bytes(P.encode_command((0, 0, 0), P.LED_RED, homing=True))
        st = a.feed(data)[0].homing_status
        if not seen or seen[-1] != st:
            seen.append(st)
        if st == P.HOMED_ALL:
            break
        time.sleep(0.002)
    assert seen == [0, 1, 3, 7]
    assert wire.plant.homed and wire.leds == P.LED_RED


def test_fake_backend_sends_status_bytes_even_without_data():
    b = FakeFtdiBackend(firmware_loaded=True)
    buf = array.array("B", [0] * 64)
    b.latency_ms = 2
    t0 = time.monotonic()
    n = b.bulk_read(None, P.EP_IN, 0, buf, 100)
    assert n == 2 and bytes(buf[:2]) == FakeFtdiBackend.STATUS
    assert time.monotonic() - t0 >= 0.0015  # waited for the latency timer


def test_fake_backend_rejects_unknown_requests_and_endpoints():
    import usb.core

    b = FakeFtdiBackend()
    with pytest.raises(usb.core.USBError):
        b.ctrl_transfer(None, 0x40, 0x77, 0, 0, None, 100)
    with pytest.raises(usb.core.USBError):
        b.bulk_write(None, 0x03, 0, b"x", 100)


def _first_reply_times(write, read, n):
    """Seconds from each command written to the first byte of its reply."""
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        write(P.encode_command((0, 0, 0)))
        got = b""
        while not got:
            got = read()
        out.append(time.perf_counter() - t0)
        time.sleep(0.001)
    return out


def test_pty_double_never_replies_before_its_latency():
    from hapbridge.drivers.falcon.transport import SerialTransport

    dbl = PtyFalcon(firmware_loaded=True, latency_s=0.004)
    t = SerialTransport(dbl.slave_path)
    try:
        P.enter_normal_mode(t)
        time.sleep(0.05)  # the double polls the baud every 20 ms at most
        times = _first_reply_times(t.write, lambda: t.read(64, 0.5), 15)
    finally:
        t.close()
        dbl.disconnect()
    assert dbl.error is None
    assert min(times) >= 0.004


def test_usb_double_never_releases_a_reply_before_its_latency():
    b = FakeFtdiBackend(firmware_loaded=True, latency_s=0.004)
    b.ctrl_transfer(None, P.FTDI_REQTYPE_OUT, P.SIO_SET_BAUD_RATE, P.BAUD_DIVISOR_NORMAL, 0, None, 100)
    b.latency_ms = 1
    buf = array.array("B", [0] * 64)

    def read():
        n = b.bulk_read(None, P.EP_IN, 0, buf, 100)
        return bytes(buf[2:n])

    times = _first_reply_times(lambda d: b.bulk_write(None, P.EP_OUT, 0, d, 100), read, 15)
    assert min(times) >= 0.004
