"""FalconDevice end to end over the wire-level double: pty + pyserial, and a fake pyusb back end.

Timing is real (the driver's I/O thread and the double run on the monotonic
clock), so the assertions are about order and direction with wide margins,
never about speed.
"""

import os
import time

import numpy as np
import pytest

from hapbridge.drivers import registry
from hapbridge.drivers.base import Status
from hapbridge.drivers.falcon import kinematics as K
from hapbridge.drivers.falcon import protocol as P
from hapbridge.drivers.falcon.device import FalconDevice
from hapbridge.errors import (
    ConfigError,
    DeviceBusyError,
    DeviceDisconnectedError,
    DeviceFaultError,
    DeviceNotFoundError,
    DevicePermissionError,
    DeviceStateError,
    DeviceTimeoutError,
)
from hapbridge.sim_devices.falcon import FakeFtdiBackend, FalconWire, PtyFalcon

FAST = {"probe_cycles": 3, "homing_timeout_s": 10.0, "disconnect_timeout_s": 1.0}


def _wait(pred, timeout_s=3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.002)
    return pred()


class Rig:
    """One double and one device talking to it."""

    def __init__(self, kind, firmware_file, wire=None, **options):
        self.kind = kind
        if kind == "serial":
            self.double = PtyFalcon(wire=wire) if wire else PtyFalcon()
            opts = {"transport": "serial", "serial_port": self.double.slave_path}
        else:
            self.double = FakeFtdiBackend(wire=wire)
            opts = {"transport": "usb", "usb_backend": self.double}
        self.wire = self.double.wire
        opts.update(FAST)
        if firmware_file is not None:
            opts["firmware_file"] = firmware_file
        opts.update(options)
        self.dev = FalconDevice(**opts)

    def close(self):
        self.dev.close()
        self.double.disconnect()
        assert getattr(self.double, "error", None) is None, self.double.error


@pytest.fixture(params=["serial", "usb"])
def kind(request):
    return request.param


@pytest.fixture
def rigs():
    made = []
    yield made
    for r in made:
        r.close()


def make(rigs, *args, **kw):
    r = Rig(*args, **kw)
    rigs.append(r)
    return r


def test_firmware_load_with_flaky_device(kind, rigs, firmware_file, firmware_bytes):
    wire = FalconWire(fail_handshakes=2, echo_mismatches=1, modem_lines_observable=(kind == "usb"))
    r = make(rigs, kind, firmware_file, wire=wire)
    r.dev.open()
    rep = r.dev.firmware_report
    assert rep.attempts == 2 and rep.echo_mismatches == 1 and rep.handshake1_tries >= 3
    assert bytes(r.wire.firmware_received) == firmware_bytes
    assert r.wire.firmware_loads == 1
    assert r.dev.homed


def test_reopen_does_not_reload_firmware(kind, rigs, firmware_file):
    r = make(rigs, kind, firmware_file)
    r.dev.open()
    r.dev.close()
    r.dev.open()
    assert r.dev.firmware_report is None  # the probe found running firmware
    assert r.wire.firmware_loads == 1
    assert r.dev.read().is_finite()


def test_usb_sends_ftdi_vendor_requests_like_libnifalcon(rigs, firmware_file):
    r = make(rigs, "usb", firmware_file)
    r.dev.open()
    log = r.double.ctrl_log
    seq = [(req, val) for req, val, idx in log]
    i = seq.index((P.SIO_SET_LATENCY_TIMER, 16))
    assert seq[i:i + 7] == [(9, 16), (3, 0x4138), (4, 8), (2, 0), (1, 0x0200), (1, 0x0100), (1, 0x0101)]
    assert (1, 0x0100) in seq[i + 7:] and (3, 0x15) in seq[i + 7:]
    j = seq.index((3, 0x15), i)
    assert (9, 1) in seq[j:] and (3, 0x2) in seq[j:]
    assert all(idx == 0 for _, _, idx in log)


def test_homing_procedure_leds_and_refusal(kind, rigs, firmware_file):
    r = make(rigs, kind, firmware_file, home_on_open=False)
    r.wire.homing_duration_s = 0.1
    r.dev.open()
    s = r.dev.read()
    assert s.status & Status.NOT_HOMED
    assert _wait(lambda: r.wire.packets_in > 5)
    assert r.wire.leds == P.LED_RED and not r.wire.homing_mode
    with pytest.raises(DeviceStateError, match="not homed"):
        r.dev.activate()
    r.dev.calibrate()
    assert r.dev.homed
    assert _wait(lambda: r.wire.leds == P.LED_GREEN and not r.wire.homing_mode)
    assert _wait(lambda: not (r.dev.read().status & Status.NOT_HOMED))
    r.dev.activate()


def test_homing_timeout_is_a_clear_error(rigs, firmware_file):
    r = make(rigs, "serial", firmware_file, home_on_open=False, homing_timeout_s=0.1)
    r.wire.homing_duration_s = None  # nobody moves the grip
    r.dev.open()
    with pytest.raises(DeviceTimeoutError, match="pull the grip fully out"):
        r.dev.calibrate()
    assert r.wire.leds == P.LED_RED


def test_cycles_continuously_as_keep_alive(kind, rigs, firmware_file):
    r = make(rigs, kind, firmware_file)
    r.dev.open()  # configured only: no reads, no commands from us
    n0 = r.wire.packets_in
    time.sleep(0.5)
    n1 = r.wire.packets_in
    assert n1 - n0 > 25  # nominal 500; 5 % is plenty under CPU load
    assert r.dev.stats["malformed"] == 0
    seq = [r.dev.read().seq for _ in range(3)]
    assert seq == sorted(seq) and len(set(seq)) == 3


@pytest.mark.parametrize("axis, sign", [(0, 1.0), (1, -1.0), (2, 1.0)])
def test_force_pushes_the_end_effector_the_right_way(kind, rigs, firmware_file, axis, sign):
    r = make(rigs, kind, firmware_file)
    r.dev.open()
    r.dev.activate()
    p0 = r.dev.read().position_m.copy()
    f = np.zeros(3)
    f[axis] = 2.0 * sign
    r.dev.command_force(f)
    # the double's hand spring is 200 N/m: 2 N settles at 1 cm
    assert _wait(lambda: sign * (r.dev.read().position_m[axis] - p0[axis]) > 0.007)
    moved = r.dev.read().position_m - p0
    others = [k for k in range(3) if k != axis]
    assert np.all(np.abs(moved[others]) < 0.002)
    assert sign * r.wire.plant.position_m[axis] > sign * p0[axis]  # the double agrees
    r.dev.command_force(np.zeros(3))
    assert _wait(lambda: abs(r.dev.read().position_m[axis] - p0[axis]) < 0.002)


def test_one_packet_in_flight(rigs, firmware_file):
    r = make(rigs, "usb", firmware_file)
    r.dev.open()
    r.dev.activate()
    n0 = r.wire.packets_in
    for _ in range(100):
        r.dev.read()
        r.dev.command_force([0.5, 0.0, 0.0])
        time.sleep(0.002)
    assert r.wire.packets_in > n0 + 20
    # a write before the reply was read happens only after a lost reply (a resend)
    assert r.double.writes_while_reply_pending <= r.dev.stats["resends"]


def test_cycle_never_runs_faster_than_the_rate(kind, rigs, firmware_file):
    """Absolute deadlines: at 250 Hz a 0.6 s window holds at most ~150 cycles (no burst, no free-running)."""
    r = make(rigs, kind, firmware_file, rate_hz=250.0)
    r.dev.open()
    n0, t0 = r.wire.packets_in, time.monotonic()
    time.sleep(0.6)
    n1, t1 = r.wire.packets_in, time.monotonic()
    assert 10 < n1 - n0 <= (t1 - t0) * 250.0 + 3


def test_missed_deadlines_are_skipped_not_sent_in_a_burst(rigs, firmware_file):
    """A stall of ~0.3 s misses ~300 deadlines; afterwards the loop goes back to the
    nominal rate instead of catching up with a burst of packets."""
    r = make(rigs, "serial", firmware_file, rate_hz=500.0)
    r.dev.open()
    r.wire.stall()
    time.sleep(0.3)
    r.wire.stall(False)
    assert _wait(lambda: r.dev.stats["skipped_deadlines"] > 50)
    assert r.dev.stats["overruns"] >= 1 and r.dev.stats["resends"] >= 1
    n0, t0 = r.wire.packets_in, time.monotonic()
    time.sleep(0.2)
    n1, t1 = r.wire.packets_in, time.monotonic()
    assert n1 - n0 <= (t1 - t0) * 500.0 + 3
    assert r.dev.read().is_finite()


def test_realtime_priority_is_applied_to_the_io_thread_or_explained(rigs, firmware_file):
    main_before = os.sched_getscheduler(0)
    r = make(rigs, "usb", firmware_file, realtime_priority=5)
    r.dev.open()
    got = r.dev.io_thread_scheduler
    policy = os.sched_getscheduler(r.dev._thread.native_id)
    if policy == os.SCHED_FIFO:
        assert got == "SCHED_FIFO priority 5"
    else:
        assert "not applied" in got
    assert os.sched_getscheduler(0) == main_before  # only the I/O thread
    assert r.dev.read().is_finite()


def test_fk_failure_is_flagged_not_hidden(rigs, firmware_file):
    """Encoders that no pose explains (an absurd offset before homing) give FAULT samples."""
    wire = FalconWire(homing_duration_s=None)
    wire.plant.offset = np.array([20000, -20000, 20000])
    r = make(rigs, "usb", firmware_file, wire=wire, home_on_open=False)
    r.dev.open()
    assert _wait(lambda: r.dev.stats["fk_failures"] > 3)
    s = r.dev.read()
    assert s.status & Status.FAULT and s.status & Status.NOT_HOMED


def test_velocity_estimate_follows_motion(rigs, firmware_file):
    r = make(rigs, "usb", firmware_file)
    r.dev.open()
    r.dev.activate()
    r.dev.command_force([3.0, 0.0, 0.0])
    assert _wait(lambda: r.dev.read().velocity_m_s[0] > 0.02, 1.0)


def test_velocity_filter_is_the_exact_first_order_step():
    """The I/O thread's velocity estimate, fed packets by hand at irregular steps:
    each update uses the exact gain ``1 - exp(-2 pi f_c dt)`` for the measured
    ``dt`` (control.filters.low_pass_coefficient), not a forward-Euler gain
    (at 50 Hz and 1 ms: 0.270 against 0.239)."""
    cutoff_hz = 50.0
    dev = FalconDevice(velocity_cutoff_hz=cutoff_hz)

    def feed(position_m, t_ns):
        enc = K.angles_to_encoders(K.inverse_kinematics(np.asarray(position_m) + K.WORKSPACE_ORIGIN_M))
        dev._update(P.DevicePacket(tuple(int(e) for e in enc), homing_status=P.HOMED_ALL), t_ns,
                    np.zeros(3, dtype=np.int64), cutoff_hz)
        return dev._p_dev.copy()

    t_ns, v = 0, np.zeros(3)
    p = feed([0.0, 0.0, 0.0], t_ns)
    for k, h_ns in enumerate([1_000_000, 700_000, 1_300_000, 1_000_000, 2_500_000, 400_000], start=1):
        t_ns += h_ns
        p_next = feed([0.002 * k, -0.001 * k, 0.0], t_ns)   # encoder-quantised positions
        dt = h_ns * 1e-9
        v = v + (1.0 - np.exp(-2 * np.pi * cutoff_hz * dt)) * ((p_next - p) / dt - v)
        p = p_next
        np.testing.assert_allclose(dev._v_dev, v, rtol=1e-12, atol=1e-12)
    assert dev._v_dev[0] > 0.5 and dev._v_dev[1] < -0.25   # 2 and -1 m/s through the filter


def test_buttons_reach_the_samples(kind, rigs, firmware_file):
    r = make(rigs, kind, firmware_file)
    r.dev.open()
    r.wire.buttons = P.BUTTON_CENTRE | P.BUTTON_PLUS
    assert _wait(lambda: r.dev.read().buttons == 0x5)


def test_huge_force_is_clamped_and_keeps_direction(rigs, firmware_file):
    r = make(rigs, "serial", firmware_file)
    r.dev.open()
    r.dev.activate()
    res = r.dev.command_force([0.0, 0.0, 1e6])
    assert res.clamped and res.applied_n[2] == pytest.approx(8.0)
    assert _wait(lambda: np.any(r.dev.motor_commands != 0))
    cmds = r.dev.motor_commands
    assert np.all(np.abs(cmds) <= 4096)
    # +z at the centre pulls every arm the same way: all commands share one sign
    assert len(set(np.sign(cmds).tolist())) == 1
    p0 = r.dev.read().position_m[2]
    assert _wait(lambda: r.dev.read().position_m[2] > p0 + 0.005)


def test_garbage_on_the_line_is_survived_and_counted(kind, rigs, firmware_file):
    r = make(rigs, kind, firmware_file)
    r.dev.open()
    for _ in range(5):
        r.wire.inject_garbage(7)
        time.sleep(0.01)
    assert _wait(lambda: r.dev.stats["garbage_bytes"] >= 35)
    n = r.wire.packets_in
    assert _wait(lambda: r.wire.packets_in > n + 10)
    assert r.dev.read().is_finite()


def test_disconnect_mid_run(kind, rigs, firmware_file):
    r = make(rigs, kind, firmware_file)
    r.dev.open()
    r.dev.activate()
    r.dev.command_force([1.0, 0.0, 0.0])
    time.sleep(0.02)
    r.double.disconnect()
    err = None
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline:
        try:
            r.dev.read()
            r.dev.command_force([1.0, 0.0, 0.0])
        except DeviceDisconnectedError as exc:
            err = exc
            break
        time.sleep(0.001)
    assert isinstance(err, DeviceDisconnectedError)
    r.dev.close()
    np.testing.assert_array_equal(r.dev.last_force_n, np.zeros(3))


def test_stall_becomes_disconnect_and_motors_were_zeroed(rigs, firmware_file):
    r = make(rigs, "serial", firmware_file, disconnect_timeout_s=0.1)
    r.dev.open()
    r.dev.activate()
    r.wire.stall()
    with pytest.raises(DeviceDisconnectedError, match="no valid packet"):
        assert _wait(lambda: r.dev.read() is None, 2.0)
    assert r.dev.stats["resends"] >= 1


def test_usb_kernel_driver_holding_interface_is_named():
    backend = FakeFtdiBackend(kernel_driver_active=True)
    dev = FalconDevice(transport="usb", usb_backend=backend, **FAST)
    with pytest.raises(DeviceBusyError, match="ftdi_sio"):
        dev.open()
    dev2 = FalconDevice(transport="usb", usb_backend=backend, detach_kernel_driver=True, skip_firmware=True, **FAST)
    with pytest.raises(DeviceFaultError, match="skip_firmware"):
        dev2.open()  # detached and talking, but no firmware and not allowed to load
    assert backend.kernel_driver_active is False


def test_usb_permission_denied_mentions_udev():
    dev = FalconDevice(transport="usb", usb_backend=FakeFtdiBackend(permission_denied=True), **FAST)
    with pytest.raises(DevicePermissionError, match="udev"):
        dev.open()


def test_usb_no_device():
    b = FakeFtdiBackend()
    b.disconnect()
    with pytest.raises(DeviceNotFoundError, match="0403:cb48"):
        FalconDevice(transport="usb", usb_backend=b, **FAST).open()


def test_serial_missing_port():
    with pytest.raises(DeviceNotFoundError, match="ftdi_sio"):
        FalconDevice(transport="serial", serial_port="/dev/does-not-exist-falcon", **FAST).open()


def test_firmware_needed_but_not_configured(rigs):
    r = make(rigs, "serial", None)
    with pytest.raises(ConfigError, match="firmware_file"):
        r.dev.open()


@pytest.mark.parametrize("options, key", [
    ({"transport": "bluetooth"}, "device.transport"),
    ({"transport": "serial"}, "device.serial_port"),
    ({"firmware_file": "/nonexistent/nvent_firmware.bin"}, "device.firmware_file"),
    ({"max_force_n": 20.0}, "device.max_force_n"),
    ({"reply_timeout_s": -1}, "device.reply_timeout_s"),
    ({"motor_command_limit": 70000}, "device.motor_command_limit"),
    ({"pacing_spin_s": 0.001}, "device.pacing_spin_s"),
    ({"pacing_spin_s": -1e-4}, "device.pacing_spin_s"),
    ({"realtime_priority": 100}, "device.realtime_priority"),
    ({"realtime_priority": True}, "device.realtime_priority"),
    ({"skip_firmware": "yes"}, "device.skip_firmware"),
    ({"colour": "red"}, "device.colour"),
    ({"usb_backend": "libusb1"}, "device.usb_backend"),
])
def test_config_errors_name_the_key(options, key):
    with pytest.raises(ConfigError) as info:
        registry.create("novint-falcon", options)
    assert info.value.key == key
