"""``hapbridge devices`` through cli.main (in process) and one subprocess run."""

import subprocess
import sys

import numpy as np
import pytest

from hapbridge import cli, errors
from hapbridge.cli import devices as devices_cmd
from hapbridge.drivers.base import DeviceSpec, HapticDevice, Sample, Status
from hapbridge.drivers.force_sensor.calibration import load_calibration, save_calibration
from hapbridge.sim_devices.daq import PtyDaqDouble


@pytest.fixture
def daq():
    dbl = PtyDaqDouble(n_channels=1, rate_hz=1000.0, force_n=0.0, noise_counts=5.0, seed=21)
    yield dbl
    dbl.close()


def test_list_shows_types_modules_and_load_state(capsys):
    assert cli.main(["devices", "list"]) == 0
    out = capsys.readouterr().out
    lines = {line.split()[0]: line for line in out.splitlines()}
    for name in ("point-mass", "force-sensor-serial", "force-sensor-can", "sensorized"):
        assert name in lines and lines[name].rstrip().endswith("ok")
    assert "hapbridge.drivers.force_sensor.serial_daq:SerialForceSensor" in lines["force-sensor-serial"]


def test_list_reports_a_type_that_cannot_load(capsys, monkeypatch):
    from hapbridge.drivers import registry

    monkeypatch.setitem(registry.BUILTIN_DEVICES, "broken-thing", "hapbridge.no_such_module:Nothing")
    assert cli.main(["devices", "list"]) == 0
    line = [x for x in capsys.readouterr().out.splitlines() if x.startswith("broken-thing")][0]
    assert "cannot load" in line and "no_such_module" in line


def test_probe_the_serial_sensor_on_the_pty(daq, capsys, tmp_path):
    daq.set_force(1.25)
    cal_file = tmp_path / "true.toml"
    save_calibration(daq.calibration, cal_file)
    rc = cli.main(["devices", "probe", "force-sensor-serial", "--option", f"port={daq.port}",
                   "--option", f"calibration_file={cal_file}", "--option", "stale_ms=500.0"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "actuated_dof 0" in out and "force sensor True" in out
    force_line = [x for x in out.splitlines() if x.strip().startswith("force_n")][0]
    fx = float(force_line.split("[")[1].split(",")[0])
    assert fx == pytest.approx(1.25, abs=1e-3)  # 5 counts of noise ~ 1e-4 N
    assert "transport {'frames'" in out


def test_probe_a_sensorized_device_with_dotted_options(daq, capsys, tmp_path):
    daq.set_force(0.75)
    cal_file = tmp_path / "true.toml"
    save_calibration(daq.calibration, cal_file)
    rc = cli.main(["devices", "probe", "sensorized", "-o", "device.type=point-mass", "-o", "device.dof=1",
                   "-o", "force_sensor.type=force-sensor-serial", "-o", f"force_sensor.port={daq.port}",
                   "-o", f"force_sensor.calibration_file={cal_file}", "-o", "force_sensor.stale_ms=500.0"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "type sensorized" in out and "actuated_dof 1" in out and "force sensor True" in out
    force_line = [x for x in out.splitlines() if x.strip().startswith("force_n")][0]
    assert float(force_line.split("[")[1].split("]")[0]) == pytest.approx(0.75, abs=1e-3)


def test_probe_a_double_with_options(capsys):
    assert cli.main(["devices", "probe", "point-mass", "-o", "dof=2", "-o", "mass_kg=0.2", "--samples", "2"]) == 0
    assert "sensed_dof 2" in capsys.readouterr().out


@pytest.mark.parametrize("argv, code, words", [
    (["devices", "probe", "no-such-type"], 2, ["unknown device type", "hint: `hapbridge devices list`"]),
    (["devices", "probe", "force-sensor-serial", "-o", "port=/dev/hapbridge-none", "-o", "raw_counts=true"], 3,
     ["not found", "ls /dev/ttyACM*"]),
    (["devices", "probe", "force-sensor-serial", "-o", "port=/dev/hapbridge-none"], 2,
     ["calibration", "is required", "raw_counts = true"]),
    (["devices", "probe", "point-mass", "-o", "dof=7"], 2, ["device.dof = 7"]),
    (["devices", "probe", "point-mass", "-o", "dof"], 2, ["--option = 'dof': must be key=value"]),
    (["devices", "calibrate", "force-sensor", "-o", "port=/dev/x", "--out", "x.toml"], 2, ["no scale"]),
])
def test_failures_are_messages_with_the_exit_code_of_the_table(argv, code, words, capsys):
    """2 for a usage or configuration problem, 3 for a device that cannot be reached (docs/lab.md)."""
    assert cli.main(argv) == code
    err = capsys.readouterr().err
    for w in words:
        assert w in err
    assert "Traceback" not in err


def test_busy_port_names_the_process_that_holds_it(daq, capsys):
    import os

    from hapbridge.drivers import registry

    holder = registry.create("force-sensor-serial", {"port": daq.port, "stale_ms": 500.0,
                                                     "calibration": daq.calibration.to_table()})
    with holder:
        rc = cli.main(["devices", "probe", "force-sensor-serial", "-o", f"port={daq.port}", "-o", "raw_counts=true"])
    err = capsys.readouterr().err
    assert rc == 3 and "held by another process" in err
    assert f"pid {os.getpid()} (" in err  # this test process holds it


def test_hints_follow_the_error_class_and_device_type():
    assert "udev" in devices_cmd.hint_for(errors.DevicePermissionError("x"), "novint-falcon")
    busy = devices_cmd.hint_for(errors.DeviceBusyError("x"), "novint-falcon")
    assert "fuser" in busy and "ftdi_sio" in busy
    assert "OpenHaptics" in devices_cmd.hint_for(errors.DeviceNotFoundError("x"), "phantom-omni")
    assert devices_cmd.hint_for(ValueError("x")) is None


def test_option_values_are_toml_or_strings():
    opts = devices_cmd.parse_options(["a=3", "b=1.5", "c=true", "d=[1, 2]", "e=/dev/ttyACM0", "f.g=x", "f.h=2"])
    assert opts == {"a": 3, "b": 1.5, "c": True, "d": [1, 2], "e": "/dev/ttyACM0", "f": {"g": "x", "h": 2}}


def test_calibrate_tare_and_two_point_writes_the_true_calibration(daq, tmp_path, monkeypatch, capsys):
    true = daq.calibration.channels[0]
    loads = iter([1.0, 11.0, 0.0])  # F1, F2, then unloaded for the tare

    def fake_input(text):
        daq.set_force(next(loads))
        import time

        time.sleep(0.03)  # let frames of the new load arrive
        return ""

    monkeypatch.setattr("builtins.input", fake_input)
    out = tmp_path / "calib.toml"
    rc = cli.main(["devices", "calibrate", "force-sensor", "--type", "force-sensor-serial",
                   "--option", f"port={daq.port}", "--out", str(out), "--tare-samples", "100",
                   "--two-point", "1.0", "11.0", "--samples-per-point", "100", "--axes", "z", "--cutoff-hz", "100"])
    assert rc == 0, capsys.readouterr().err
    cal = load_calibration(out)
    ch = cal.channels[0]
    assert ch.source == "two-point" and ch.axis == 2 and ch.sign == 1 and cal.cutoff_hz == 100.0
    assert ch.scale_n_per_count == pytest.approx(true.scale_n_per_count, rel=2e-3)
    assert ch.offset_counts == pytest.approx(true.offset_counts, abs=3.0)  # 100 samples of 5-count noise
    assert out.read_text().startswith("# hapbridge force-sensor calibration")


def test_calibrate_tare_only_with_the_sheet(daq, tmp_path, monkeypatch):
    monkeypatch.setattr("builtins.input", lambda text: "")
    out = tmp_path / "c.toml"
    rc = cli.main(["devices", "calibrate", "force-sensor", "-o", f"port={daq.port}", "--out", str(out),
                   "--tare-samples", "50", "--sheet", "44.48", "1.0", "5.0", "128", str(2 ** 23 / 2.5),
                   "--signs", "-1"])
    assert rc == 0
    ch = load_calibration(out).channels[0]
    assert ch.source == "sheet" and ch.sign == -1
    assert ch.scale_n_per_count == pytest.approx(daq.calibration.channels[0].scale_n_per_count, rel=1e-12)
    assert ch.offset_counts == pytest.approx(daq.calibration.channels[0].offset_counts, abs=4.0)


def test_calibrate_end_of_input_is_not_a_traceback(daq, tmp_path, monkeypatch, capsys):
    def eof(text):
        raise EOFError

    monkeypatch.setattr("builtins.input", eof)
    rc = cli.main(["devices", "calibrate", "force-sensor", "-o", f"port={daq.port}", "--out",
                   str(tmp_path / "c.toml"), "--two-point", "0", "5"])
    assert rc == 130 and "interrupted" in capsys.readouterr().err
    assert not (tmp_path / "c.toml").exists()


def test_console_script_exits_3_for_a_missing_port_without_a_traceback():
    p = subprocess.run([sys.executable, "-m", "hapbridge.cli", "devices", "probe", "force-sensor-serial",
                        "--option", "port=/dev/hapbridge-none", "--option", "raw_counts=true"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 3
    assert "not found" in p.stderr and "Traceback" not in p.stderr


def test_home_falcon_reports_what_is_missing(capsys):
    rc = cli.main(["devices", "home", "falcon"])
    err = capsys.readouterr().err
    # no Falcon (or no libusb) on a CI machine: one message and exit 3 (a device error), or 2 when the
    # error is in the options (no firmware_file), whichever the driver meets first
    assert rc in (2, 3) and "hapbridge devices home: error:" in err and "Traceback" not in err


class _HomingFalcon(HapticDevice):
    """A stand-in for the Falcon driver: NOT_HOMED until calibrate() runs."""

    type_name = "novint-falcon"

    def __init__(self):
        super().__init__()
        self.spec = DeviceSpec("falcon-stand-in", "test", 3, 3, 8.0, 3000.0, 20.0, 0.04, 1000.0)
        self.homed = False
        self.calls = []

    def _open(self):
        self.calls.append("open")

    def _close(self):
        self.calls.append("close")

    def _read(self):
        return Sample(0, self._next_seq(), np.zeros(3), np.zeros(3),
                      status=Status.OK if self.homed else Status.NOT_HOMED)

    def _apply_force(self, f):
        pass

    def calibrate(self):
        self.calls.append("calibrate")
        self.homed = True


def test_home_falcon_opens_calibrates_and_closes(monkeypatch, capsys):
    made = []

    def create(type_name, options=None, *, clock=None):
        assert type_name == "novint-falcon" and options == {"firmware_file": "fw.bin", "home_on_open": False}
        made.append(_HomingFalcon())
        return made[-1]

    monkeypatch.setattr(devices_cmd.registry, "create", create)
    assert cli.main(["devices", "home", "falcon", "-o", "firmware_file=fw.bin"]) == 0
    assert made[0].calls == ["open", "calibrate", "close"]
    out = capsys.readouterr().out
    assert "pull the grip" in out and "homed" in out and "NOT_HOMED" not in out
