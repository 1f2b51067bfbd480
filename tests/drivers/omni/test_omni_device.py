"""OmniDevice on the compiled libHD stub: units, servo rate, clamp, faults, cleanup.

Everything here runs against a real servo pthread at 1 kHz, so waits are polls
with generous deadlines, never tight timing assertions.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from hapbridge.drivers.base import DeviceState, Status
from hapbridge.drivers.omni import libhd as hd
from hapbridge.drivers.omni.device import OmniDevice
from hapbridge.errors import (
    ConfigError,
    DeviceBusyError,
    DeviceDisconnectedError,
    DeviceFaultError,
    DeviceIOError,
    DeviceStateError,
    DeviceTimeoutError,
)


def wait_for(predicate, timeout_s=2.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.002)
    return predicate()


def fresh_sample(dev, timeout_s=2.0):
    """A sample published after this call (skips the one already buffered)."""
    start = dev.device_sequence
    assert wait_for(lambda: dev.device_sequence >= start + 2, timeout_s)
    return dev.read()


def first_error(dev, timeout_s=2.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            dev.read()
        except Exception as exc:  # noqa: BLE001 - the test inspects what came out
            return exc
        time.sleep(0.001)
    return None


def assert_cleaned_up(stub):
    assert stub.calls("hdStopScheduler") == 1
    assert stub.calls("hdUnschedule") == 1
    assert stub.calls("hdDisableDevice") == 1
    assert not stub.scheduler_running()
    assert stub.scheduled_count() == 0


def test_positions_and_velocities_are_converted_from_mm_to_m(stub, make_device):
    stub.set_plant(1e6, 0.0)  # a heavy, frictionless stylus keeps its velocity
    stub.set_state_mm((12.5, -30.0, 47.0), (10.0, 0.0, -20.0))
    stub.set_gimbal((0.1, -0.2, 0.3))
    stub.set_buttons(0b10)
    dev = make_device()
    dev.open()
    s = fresh_sample(dev)
    pos_now_mm, _ = stub.state_mm()
    np.testing.assert_allclose(s.velocity_m_s, [0.01, 0.0, -0.02], rtol=1e-9)
    assert abs(s.position_m[1] - (-0.030)) < 1e-12  # the axis at rest is exact
    # the moving axes lie between where they started and where they are now
    assert 0.0125 <= s.position_m[0] <= pos_now_mm[0] * 1e-3
    assert pos_now_mm[2] * 1e-3 <= s.position_m[2] <= 0.047
    np.testing.assert_allclose(s.gimbal_rad, [0.1, -0.2, 0.3])
    assert s.buttons == 0b10
    assert s.status == Status.OK


def test_sample_timestamps_use_the_monotonic_clock(stub, make_device):
    dev = make_device()
    dev.open()
    before = time.perf_counter_ns()
    s = fresh_sample(dev)
    after = time.perf_counter_ns()
    assert before - 10_000_000 <= s.timestamp_ns <= after


def count_ticks(stub, dev, interval_s=0.2):
    """(ticks, missed deadlines, publications, elapsed s) over about ``interval_s``."""
    t0, m0, s0, w0 = stub.ticks(), stub.missed_ticks(), dev.device_sequence, time.monotonic()
    time.sleep(interval_s)
    t1, m1, s1, w1 = stub.ticks(), stub.missed_ticks(), dev.device_sequence, time.monotonic()
    return t1 - t0, m1 - m0, s1 - s0, w1 - w0


def assert_rate(stub, dev, rate_hz):
    ticks, missed, published, elapsed = count_ticks(stub, dev)
    expected = rate_hz * elapsed
    # Absolute deadlines never tick faster than the rate; a loaded machine makes
    # the thread late, and the stub counts every deadline it skipped, so ticks
    # plus missed deadlines account for the elapsed time.
    assert 0.1 * expected <= ticks <= expected + 3, (ticks, expected)
    # (the lower bound is loose: the thread may not have woken since the last deadlines)
    assert 0.5 * expected - 3 <= ticks + missed <= expected + 3, (ticks, missed, expected)
    assert 0.5 * ticks - 3 <= published <= ticks + 3


def test_callback_runs_at_about_1khz(stub, make_device):
    dev = make_device()
    dev.open()
    assert dev.spec.nominal_rate_hz == 1000.0
    assert_rate(stub, dev, 1000.0)


def test_no_force_until_active_then_forces_reach_the_motors(stub, make_device):
    dev = make_device()
    dev.open()
    assert not stub.force_output_enabled()  # libHD enables it at init; the driver turns it off
    with pytest.raises(DeviceStateError):
        dev.command_force([1.0, 0.0, 0.0])
    dev.activate()
    assert stub.force_output_enabled()
    dev.command_force([1.0, 0.5, -0.25])
    assert wait_for(lambda: np.allclose(stub.applied_force_n(), [1.0, 0.5, -0.25]))
    dev.deactivate()
    assert not stub.force_output_enabled()
    np.testing.assert_array_equal(stub.applied_force_n(), 0.0)


def test_pushing_moves_the_stylus_the_right_way(stub, make_device):
    stub.set_plant(0.5, 2.0)
    dev = make_device()
    dev.open()
    dev.activate()
    x0 = fresh_sample(dev).position_m
    dev.command_force([0.0, 0.0, 1.0])
    assert wait_for(lambda: dev.read().position_m[2] - x0[2] > 1e-3)
    s = dev.read()
    assert s.velocity_m_s[2] > 0 and abs(s.position_m[0] - x0[0]) < 1e-9


@pytest.mark.parametrize("direction", [(1.0, 0.0, 0.0), (1.0, 1.0, 1.0), (-0.3, 0.9, -0.2)])
def test_force_is_clamped_to_the_nominal_max_read_from_the_device(stub, make_device, direction):
    stub.set_nominal_max_force(2.0)  # below the Omni table's 3.3 N: the device's figure wins
    dev = make_device()
    dev.open()
    assert dev.spec.max_force_n == 2.0 and dev.nominal_max_force_n == 2.0
    dev.activate()
    d = np.asarray(direction) / np.linalg.norm(direction)
    res = dev.command_force(7.0 * d)
    assert res.clamped
    assert np.linalg.norm(res.applied_n) == pytest.approx(2.0)
    assert wait_for(lambda: np.linalg.norm(stub.applied_force_n()) > 1.99)
    assert np.linalg.norm(stub.applied_force_n()) <= 2.0
    time.sleep(0.01)
    dev.read()  # no HD_EXCEEDED_MAX_FORCE: the clamp kept us under the device's limit


def test_option_max_force_lowers_the_limit(stub, make_device):
    dev = make_device(max_force_n=1.0)
    dev.open()
    assert dev.spec.max_force_n == 1.0


@pytest.mark.parametrize("model,family,k,b,r", [
    ("PHANTOM Omni", "omni", 700.0, 5.0, 0.10),
    ("Touch", "touch", 400.0, 4.0, 0.075),
    ("Geomagic Touch", "touch", 400.0, 4.0, 0.075),
    ("PHANTOM Premium 1.5", "unknown", 400.0, 4.0, 0.075),
])
def test_spec_limits_follow_the_model_string(stub, make_device, model, family, k, b, r):
    stub.set_model(model)
    dev = make_device()
    dev.open()
    assert dev.model == model and dev.model_family == family
    assert (dev.spec.max_stiffness_n_per_m, dev.spec.max_damping_ns_per_m, dev.spec.workspace_radius_m) == (k, b, r)
    assert dev.spec.max_force_n == 3.3
    assert dev.spec.sensed_rotation_dof == 3


@pytest.mark.parametrize("code,cls", [
    (hd.HD_DEVICE_FAULT, DeviceFaultError),
    (hd.HD_COMM_ERROR, DeviceDisconnectedError),
    (hd.HD_EXCEEDED_MAX_FORCE, DeviceFaultError),
])
def test_faults_give_typed_errors_and_zero_force(stub, make_device, code, cls):
    dev = make_device()
    dev.open()
    dev.activate()
    dev.command_force([1.0, 0.0, 0.0])
    assert wait_for(lambda: stub.applied_force_n()[0] == 1.0)
    stub.inject_error(code)
    err = first_error(dev)
    assert isinstance(err, cls), repr(err)
    assert err.code == code
    assert err.vendor_message == hd.LibHD(stub.path).error_string(code)
    assert wait_for(lambda: not stub.applied_force_n().any())
    time.sleep(0.01)
    np.testing.assert_array_equal(stub.applied_force_n(), 0.0)  # stays zero (the callback commands zero)
    with pytest.raises(cls):
        dev.command_force([0.5, 0.0, 0.0])
    with pytest.raises(cls):
        dev.read()  # the fault is latched until close
    dev.close()
    np.testing.assert_array_equal(dev.last_force_n, 0.0)
    assert_cleaned_up(stub)


def test_exceeding_the_device_limit_is_a_fault(stub, make_device):
    dev = make_device()
    dev.open()
    dev.activate()
    stub.set_nominal_max_force(0.5)  # the device's limit drops below what the driver read at open
    dev.command_force([1.0, 0.0, 0.0])
    err = first_error(dev)
    assert isinstance(err, DeviceFaultError) and err.code == hd.HD_EXCEEDED_MAX_FORCE
    np.testing.assert_array_equal(stub.applied_force_n(), 0.0)


def test_stalled_scheduler_times_out_and_disables_force(stub, make_device):
    dev = make_device(stall_timeout_s=0.02)
    dev.open()
    dev.activate()
    dev.command_force([1.0, 0.0, 0.0])
    assert wait_for(lambda: stub.applied_force_n()[0] == 1.0)
    stub.stall(True)
    err = first_error(dev)
    assert isinstance(err, DeviceTimeoutError) and isinstance(err, DeviceIOError)
    assert not stub.force_output_enabled()
    np.testing.assert_array_equal(stub.applied_force_n(), 0.0)
    with pytest.raises(DeviceTimeoutError):
        dev.command_force([1.0, 0.0, 0.0])  # refused while stalled
    stub.stall(False)
    assert wait_for(lambda: _reads_ok(dev))  # ticks again: reads recover
    assert wait_for(stub.force_output_enabled)  # the callback turns it back on
    np.testing.assert_array_equal(stub.applied_force_n(), 0.0)  # resumed at zero, not at the old 1 N
    dev.command_force([0.5, 0.0, 0.0])
    assert wait_for(lambda: stub.applied_force_n()[0] == 0.5)
    dev.close()
    assert_cleaned_up(stub)


def _reads_ok(dev):
    try:
        dev.read()
        return True
    except DeviceTimeoutError:
        return False


def test_reads_between_ticks_are_marked_stale_not_failed(stub, make_device):
    dev = make_device(stall_timeout_s=1.0)
    dev.open()
    stub.stall(True)
    time.sleep(0.01)
    a, b = dev.read(), dev.read()
    assert Status.STALE in b.status and b.seq > a.seq


def test_cleanup_when_open_fails_after_scheduling(stub, make_device):
    stub.stall(True)  # the scheduler starts but never calls back
    dev = make_device(start_timeout_s=0.1)
    with pytest.raises(DeviceTimeoutError):
        dev.open()
    assert dev.state is DeviceState.CLOSED
    assert_cleaned_up(stub)


def test_cleanup_when_the_body_of_a_with_block_raises(stub, make_device):
    dev = make_device()
    with pytest.raises(RuntimeError, match="boom"):
        with dev:
            dev.activate()
            dev.command_force([0.5, 0.0, 0.0])
            raise RuntimeError("boom")
    assert dev.state is DeviceState.CLOSED
    assert_cleaned_up(stub)
    np.testing.assert_array_equal(stub.applied_force_n(), 0.0)


def test_init_failure_leaves_nothing_running(stub, make_device):
    stub.inject_error(hd.HD_COMM_ERROR)  # unplugged before open
    dev = make_device()
    with pytest.raises(DeviceDisconnectedError):
        dev.open()
    assert stub.calls("hdInitDevice") == 1
    assert stub.calls("hdStartScheduler") == 0 and not stub.scheduler_running()


def test_the_same_configuration_twice_is_busy(stub, make_device):
    a = make_device()
    a.open()
    b = make_device()
    with pytest.raises(DeviceBusyError) as info:
        b.open()
    assert info.value.code == hd.HD_DEVICE_ALREADY_INITIATED
    assert fresh_sample(a).is_finite()  # the first one still runs (scheduler restarted for it)
    a.close()
    b.open()
    assert b.read().is_finite()


def test_two_devices_share_one_scheduler(stub, make_device):
    stub.add_device("Right Omni")  # a second configuration; selected
    stub.set_plant(1e6, 0.0)
    stub.set_state_mm((0.0, 20.0, 0.0))
    stub.select(0)
    stub.set_plant(1e6, 0.0)
    stub.set_state_mm((0.0, -20.0, 0.0))
    left, right = make_device(), make_device(device_name="Right Omni")
    left.open()
    right.open()
    assert fresh_sample(left).position_m[1] == pytest.approx(-0.020)
    assert fresh_sample(right).position_m[1] == pytest.approx(0.020)
    left.activate()
    right.activate()
    left.command_force([0.5, 0.0, 0.0])
    right.command_force([0.0, 0.0, -0.7])
    stub.select(0)
    assert wait_for(lambda: np.allclose(stub.applied_force_n(), [0.5, 0.0, 0.0]))
    stub.select(1)
    assert wait_for(lambda: np.allclose(stub.applied_force_n(), [0.0, 0.0, -0.7]))
    assert stub.force_output_enabled()

    left.close()  # the other keeps running on the restarted scheduler
    stub.select(0)
    np.testing.assert_array_equal(stub.applied_force_n(), 0.0)
    assert stub.scheduler_running() and stub.scheduled_count() == 1
    s0 = right.device_sequence
    assert wait_for(lambda: right.device_sequence > s0 + 5)
    stub.select(1)
    assert wait_for(lambda: np.allclose(stub.applied_force_n(), [0.0, 0.0, -0.7]))
    assert right.read().position_m[1] == pytest.approx(0.020)

    right.close()
    assert stub.calls("hdUnschedule") == 2 and stub.calls("hdDisableDevice") == 2
    assert not stub.scheduler_running() and stub.scheduled_count() == 0
    np.testing.assert_array_equal(stub.applied_force_n(), 0.0)


def test_reopen_and_calibrate(stub, make_device):
    dev = make_device()
    dev.open()
    dev.close()
    stub.set_calibration_needed(True)
    dev.open()
    dev.calibrate()
    assert stub.lib.hdCheckCalibration() == hd.HD_CALIBRATION_OK
    assert stub.calls("hdInitDevice") == 2 and stub.calls("hdDisableDevice") == 1


@pytest.mark.parametrize("key,value", [
    ("scheduler_rate_hz", 5), ("max_force_n", -1.0), ("stall_timeout_s", 0.0),
    ("calibration_style", "wave"), ("scheduler_priority", 70000), ("library_path", 3),
])
def test_bad_options_are_config_errors_naming_the_key(stub_path, key, value):
    from hapbridge.drivers import registry

    with pytest.raises(ConfigError) as info:
        registry.create("phantom-omni", {"library_path": str(stub_path), key: value})
    assert key in str(info.value)


def test_unknown_option_is_a_config_error(stub_path):
    from hapbridge.drivers import registry

    with pytest.raises(ConfigError, match="device.port"):
        registry.create("phantom-omni", {"library_path": str(stub_path), "port": "/dev/ttyACM0"})


def test_scheduler_rate_option_is_applied(stub, make_device):
    dev = make_device(scheduler_rate_hz=500)
    dev.open()
    assert dev.spec.nominal_rate_hz == 500.0
    assert_rate(stub, dev, 500.0)


def test_sigterm_runs_the_cleanup(stub_path, tmp_path):
    report = tmp_path / "report.txt"
    child = textwrap.dedent(f"""
        import sys, time
        from hapbridge.drivers import registry
        dev = registry.create("phantom-omni", {{"library_path": {str(stub_path)!r}}})
        dev.open(); dev.activate(); dev.command_force([0.5, 0.0, 0.0])
        print("ready", flush=True)
        while True:
            dev.read(); time.sleep(0.001)
    """)
    env = dict(os.environ, LIBHD_STUB_REPORT=str(report))
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env=env, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
        proc.terminate()
        rc = proc.wait(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == 128 + 15
    counts = dict(line.split("=") for line in report.read_text().split())
    assert counts["hdStopScheduler"] == "1" and counts["hdUnschedule"] == "1" and counts["hdDisableDevice"] == "1"
    assert counts["scheduler_running"] == "0" and counts["initialized"] == "0" and counts["scheduled"] == "0"


def test_is_a_haptic_device():
    from hapbridge.drivers import registry

    assert registry.device_class("phantom-omni") is OmniDevice


def test_an_exception_inside_the_servo_callback_is_a_fault_with_zero_force(stub, make_device, monkeypatch):
    import hapbridge.drivers.omni.device as omni_device

    def broken_clock(*_args):
        raise ZeroDivisionError("a bug in the callback")

    monkeypatch.setattr(omni_device, "_clock_gettime", broken_clock)  # bound into the callback at open()
    dev = make_device()
    with pytest.raises(DeviceFaultError, match="servo callback raised ZeroDivisionError"):
        dev.open()
    assert isinstance(dev._callback_exc, ZeroDivisionError)
    np.testing.assert_array_equal(stub.applied_force_n(), 0.0)
    # the callback closed its frame: begin and end calls pair up
    assert stub.calls("hdBeginFrame") == stub.calls("hdEndFrame") >= 1
    assert_cleaned_up(stub)
