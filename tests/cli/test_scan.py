"""``hapbridge devices scan`` against the doubles: the Falcon behind the fake pyusb back
end, the DAQ double on a pty (listed as pyserial lists a port), python-can's virtual
bus and a fake /sys/class/net, the compiled libHD stub. Every snippet it prints is
taken back through the driver: it must build (and where a double stands behind it,
open) the very device it was found as. And the one udev rules file."""

from __future__ import annotations

import os
import pty
import re
import tomllib

import pytest
from serial.tools.list_ports_common import ListPortInfo

from hapbridge import cli
from hapbridge.drivers import discovery, registry
from hapbridge.drivers.falcon import protocol as P
from hapbridge.drivers.force_sensor import serial_protocol as sp
from hapbridge.drivers.force_sensor.calibration import save_calibration
from hapbridge.drivers.hints import HINTS, UDEV_RULES_FILE, udev_rules
from hapbridge.sim_devices.daq import PtyDaqDouble
from hapbridge.sim_devices.falcon import FakeFtdiBackend

FAST_FALCON = {"probe_cycles": 3, "homing_timeout_s": 10.0, "disconnect_timeout_s": 1.0}


@pytest.fixture
def firmware_file(tmp_path):
    """8492 seeded random bytes: the size of Novint's file, never its content."""
    import numpy as np

    path = tmp_path / "test_firmware.bin"
    path.write_bytes(np.random.default_rng(1234).integers(0, 256, 8492, dtype=np.uint8).tobytes())
    return str(path)


def _options_of(snippet: str) -> dict:
    """The device options a snippet gives, read back as TOML (as a site config would)."""
    data = tomllib.loads(snippet)
    if "device" in data:
        return data["device"]
    if "force_sensor" in data:
        return data["force_sensor"]
    return {"type": data["type"], **data["devices"]["options"]}


def _port(path: str, vid: int | None, pid: int | None, **kw) -> ListPortInfo:
    info = ListPortInfo(path, skip_link_detection=True)
    info.vid, info.pid = vid, pid
    for k, v in kw.items():
        setattr(info, k, v)
    return info


# --- Falcons on USB ---------------------------------------------------------------------


def test_a_falcon_on_usb_is_found_and_its_snippet_opens_it(firmware_file):
    backend = FakeFtdiBackend()
    found, notes = discovery.scan_falcons_usb(backend)
    assert notes == [] and len(found) == 1
    f = found[0]
    assert f.kind == "novint-falcon" and f.problem == "" and "usb_index 0" in f.detail
    options = _options_of(f.snippet)
    assert options == {"type": "novint-falcon", "usb_index": 0, "firmware_file": discovery.FIRMWARE_PLACEHOLDER}
    options.pop("type")
    dev = registry.create("novint-falcon", {**options, "firmware_file": firmware_file, "usb_backend": backend,
                                            **FAST_FALCON})
    with dev:
        assert dev.read().position_m.shape == (3,)
    backend.disconnect()


@pytest.mark.parametrize("fault, words", [
    ({"kernel_driver_active": True}, ["ftdi_sio", "detach_kernel_driver = true"]),
    ({"permission_denied": True}, ["permission denied", UDEV_RULES_FILE, "plugdev"]),
])
def test_a_falcon_that_cannot_be_used_says_why(fault, words):
    (f,), _ = discovery.scan_falcons_usb(FakeFtdiBackend(**fault))
    assert all(w in f.problem for w in words), f.problem


def test_no_falcon_no_finding():
    backend = FakeFtdiBackend()
    backend.disconnect()  # unplugged: it no longer enumerates
    assert discovery.scan_falcons_usb(backend) == ([], [])


# --- serial ports -------------------------------------------------------------------------


def test_find_channel_count_needs_a_whole_frame_with_a_good_crc():
    frame = sp.encode_frame(7, 1000, [1, 2, 3])
    assert sp.find_channel_count(b"\x00\xa5garbage" + frame + frame[:5]) == 3
    assert sp.find_channel_count(frame[:-1]) is None  # cut short
    bad = bytearray(frame)
    bad[12] ^= 0xFF
    assert sp.find_channel_count(bytes(bad)) is None
    assert sp.find_channel_count(b"") is None


def test_the_daq_on_a_port_is_recognised_by_its_frames_and_its_snippet_reads_it(tmp_path):
    dbl = PtyDaqDouble(n_channels=2, rate_hz=1000.0, force_n=[0.5, -0.25], seed=3)
    silent_master, silent_slave = pty.openpty()
    try:
        ports = [_port(dbl.port, 0x16C0, 0x0483, manufacturer="Teensyduino", serial_number="123"),
                 _port(os.ttyname(silent_slave), 0x1A86, 0x7523),
                 _port("/dev/hapbridge-ttyS-none", None, None)]
        found = discovery.scan_serial_ports(ports, probe=True, probe_s=0.5,
                                            by_id={dbl.port: "/dev/serial/by-id/usb-Teensyduino-123-if00"})
        daq, other = found  # the UART without a USB id and without frames is left out
        assert daq.kind == "force DAQ" and "Teensy" in daq.detail and daq.problem == ""
        assert "2 channel(s)" in daq.detail
        rate = float(re.search(r"(\d+) Hz by its clock", daq.detail).group(1))
        assert 900 <= rate <= 1100
        options = _options_of(daq.snippet)
        assert options["port"] == "/dev/serial/by-id/usb-Teensyduino-123-if00" and options["n_channels"] == 2
        assert other.kind == "serial port" and "no DAQ frames heard" in other.detail
        # the snippet, with the real port and a calibration, reads the double
        cal = tmp_path / "cal.toml"
        save_calibration(dbl.calibration, cal)
        options.pop("type")
        dev = registry.create("force-sensor-serial", {**options, "port": dbl.port, "calibration_file": str(cal),
                                                      "stale_ms": 500.0})
        with dev:
            assert dev.read().force_n[0] == pytest.approx(0.5, abs=1e-3)
    finally:
        dbl.close()
        os.close(silent_master)
        os.close(silent_slave)


def test_without_probing_usb_ports_are_listed_by_id_and_a_falcon_tty_gets_the_serial_transport():
    ports = [_port("/dev/ttyACM0", 0x0483, 0x5740), _port("/dev/ttyUSB0", P.FTDI_VID, P.FALCON_PID),
             _port("/dev/ttyS0", None, None)]
    daq, falcon = discovery.scan_serial_ports(ports, by_id={})
    assert daq.kind == "force DAQ" and "STM32" in daq.detail
    assert _options_of(falcon.snippet) == {"type": "novint-falcon", "transport": "serial",
                                          "serial_port": "/dev/ttyUSB0",
                                          "firmware_file": discovery.FIRMWARE_PLACEHOLDER}


def test_a_port_that_cannot_be_opened_says_why():
    (f,) = discovery.scan_serial_ports([_port("/dev/hapbridge-none", 0x16C0, 0x0483)], probe=True, probe_s=0.1,
                                       by_id={})
    assert "not found" in f.problem


# --- CAN --------------------------------------------------------------------------------------


def test_can_channels_python_can_detects_get_a_snippet_the_driver_accepts(tmp_path):
    found = discovery.scan_can(["virtual"], sys_class_net=tmp_path / "none")
    assert found and all(f.kind == "CAN" for f in found)
    options = _options_of(found[0].snippet)
    assert options["interface"] == "virtual"
    options.pop("type")
    options.pop("calibration_file")
    registry.create("force-sensor-can", {**options, "raw_counts": True})  # validates every key


def test_a_socketcan_interface_that_is_down_is_listed_with_the_command_to_bring_it_up(tmp_path):
    for name, kind, state in (("can0", "280", "down"), ("eth0", "1", "up")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "type").write_text(kind + "\n")
        (tmp_path / name / "operstate").write_text(state + "\n")
    (f,) = discovery.scan_can(["socketcan"], sys_class_net=tmp_path)
    assert f.where == "socketcan can0" and "ip link set can0 up type can" in f.problem


# --- OpenHaptics --------------------------------------------------------------------------


def test_omni_devices_are_opened_through_libhd_and_named_ones_too(stub):
    path, control = stub
    control.add_device("Right Omni")
    found, notes = discovery.scan_openhaptics(str(path), [None, "Right Omni", "No Such Omni"])
    assert notes == []
    default, right, missing = found
    assert default.problem == "" and right.problem == "" and "servo" in default.detail
    assert _options_of(right.snippet) == {"type": "phantom-omni", "library_path": str(path),
                                         "device_name": "Right Omni"}
    assert "could not be opened" in missing.detail and missing.problem
    assert not control.scheduler_running()  # everything closed again


def test_no_libhd_is_a_note(tmp_path):
    found, notes = discovery.scan_openhaptics(str(tmp_path / "libHD.so"))
    assert found == [] and "libHD not found" in notes[0]


def test_the_scan_command_prints_each_device_with_its_snippet(stub, capsys):
    path, _ = stub
    assert cli.main(["devices", "scan", "--libhd", str(path), "--can-interface", "virtual"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"found \d+ device\(s\):", out)
    assert f'library_path = "{path}"' in out and "phantom-omni" in out
    assert 'force_sensor = { type = "force-sensor-can", interface = "virtual"' in out
    assert "hapbridge check --config SITE.toml" in out


def test_a_bad_probe_time_is_one_line_and_exit_2(capsys):
    assert cli.main(["devices", "scan", "--probe-seconds", "0"]) == 2
    err = capsys.readouterr().err
    assert "--probe-seconds" in err and "Traceback" not in err


# --- the udev rules -----------------------------------------------------------------------

RULE = re.compile(r'^(\w+(?:\{[^}]+\})?)(==|!=|\+=|=|:=)"([^"]*)"$')


def _rules() -> list[dict[str, tuple[str, str]]]:
    out = []
    for line in udev_rules().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        parts = {}
        for item in (x.strip() for x in line.split(", ")):
            m = RULE.match(item)
            assert m, f"not udev syntax: {item!r} in {line!r}"
            parts[m.group(1)] = (m.group(2), m.group(3))
        out.append(parts)
    return out


def test_one_rules_file_covers_the_falcon_and_the_daq_boards_and_keeps_modemmanager_away():
    rules = _rules()
    falcon = [r for r in rules if r.get("ATTR{idVendor}", r.get("ATTRS{idVendor}"))[1] == f"{P.FTDI_VID:04x}"]
    assert {r["SUBSYSTEM"][1] for r in falcon} == {"usb", "tty"}
    for r in falcon:
        assert r.get("ATTR{idProduct}", r.get("ATTRS{idProduct}"))[1] == f"{P.FALCON_PID:04x}"
        assert r["MODE"] == ("=", "0660") and r["GROUP"] == ("=", "plugdev")
    for (vid, pid) in discovery.DAQ_BOARDS:
        (r,) = [r for r in rules if r.get("ATTRS{idVendor}", ("", ""))[1] == f"{vid:04x}"
                and r.get("ATTRS{idProduct}", ("", ""))[1] == f"{pid:04x}"]
        assert r["ENV{ID_MM_DEVICE_IGNORE}"] == ("=", "1") and r["GROUP"] == ("=", "dialout")
        assert r["MODE"] == ("=", "0660")


def test_the_permission_hint_names_the_file_and_quotes_no_rule_of_its_own(capsys):
    text = dict((cls.__name__, t) for cls, t in HINTS)["DevicePermissionError"]
    assert UDEV_RULES_FILE in text and "udev-rules" in text and "ATTR" not in text
    assert cli.main(["devices", "udev-rules"]) == 0
    assert capsys.readouterr().out == udev_rules()
