"""``hapbridge check --config SITE.toml`` against the doubles: point masses, the
libHD stub, the Falcon on a pty and the DAQ on a pty (one sensorized slave), with
what makes a site fail (a taken port, a running daemon's socket, a missing
library, a silent DAQ, an unreachable router, a placeholder address) and what only
makes it worse (no SCHED_FIFO, no memory lock, a slow clock source)."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

import pytest
import tomli_w

from hapbridge import cli
from hapbridge.bridge import preflight
from hapbridge.bridge.launch import CONFIG_DIR, free_port
from hapbridge.drivers.force_sensor.calibration import save_calibration
from hapbridge.sim_devices.daq import PtyDaqDouble
from hapbridge.sim_devices.falcon import FalconWire, PtyFalcon

LINE = re.compile(r"^  (ok|warn|FAIL)\s+(.+?): (.*)$")


def _template(role: str) -> dict:
    with (CONFIG_DIR / f"sim_{role}.toml").open("rb") as fh:
        return tomllib.load(fh)


def _write(tmp_path: Path, data: dict, name: str = "site.toml") -> Path:
    sock_dir = tempfile.mkdtemp(prefix="hbk")
    data.setdefault("control_socket", f"{sock_dir}/c.sock")
    data.setdefault("out_dir", str(tmp_path / "out"))
    p = tmp_path / name
    p.write_text(tomli_w.dumps(data))
    return p


def _check(capsys, path: Path, *extra: str) -> tuple[int, dict[str, list[tuple[str, str]]], str]:
    code = cli.main(["check", "--config", str(path), "--seconds", "0.5", *extra])
    out = capsys.readouterr().out
    lines: dict[str, list[tuple[str, str]]] = {}
    for line in out.splitlines():
        m = LINE.match(line)
        if m:
            lines.setdefault(m.group(2), []).append((m.group(1), m.group(3)))
    return code, lines, out


def test_a_simulated_master_could_run(tmp_path, capsys):
    d = _template("master")
    d["link"] = {"kind": "tcp", "listen": f"127.0.0.1:{free_port()}"}
    code, lines, out = _check(capsys, _write(tmp_path, d))
    assert code == 0, out
    for i in (0, 1):
        ((level, detail),) = lines[f"devices[{i}] master-{i} (point-mass)"]
        assert level == "ok" or (level == "warn" and "fewer than half" in detail), detail  # a starved runner
        rate = float(re.search(r"= (\d+) Hz", detail).group(1))
        assert 300 <= rate <= 1100, detail  # read at the loop's 1 kHz, for 0.5 s; a loaded machine is slower
        assert "position x [" in detail
    assert lines["out_dir"][0][0] == "ok" and lines["link.listen"][0][0] == "ok"
    assert out.strip().splitlines()[-1].startswith("result: the site could run")
    assert not (tmp_path / "out").exists()  # a check creates nothing


def test_the_arc_sites_could_run_and_the_slave_s_simulated_team_is_timed(tmp_path, capsys):
    """The ARC master reads its master-arm double like any device; the ARC slave has no device
    but its simulated team, stepped for the check's time against the loop period."""
    with (CONFIG_DIR / "arc_master.toml").open("rb") as fh:
        m = tomllib.load(fh)
    m["link"]["listen"] = [f"tcp/127.0.0.1:{free_port()}"]
    code, lines, out = _check(capsys, _write(tmp_path, m, "m.toml"))
    assert code == 0, out
    ((level, detail),) = lines["devices[0] master-arm (master-arm)"]
    assert (level == "ok" or (level == "warn" and "fewer than half" in detail)) and "Hz" in detail, detail
    with (CONFIG_DIR / "arc_slave.toml").open("rb") as fh:
        s = tomllib.load(fh)
    s["out_dir"] = str(tmp_path / "s_out")
    code, lines, out = _check(capsys, _write(tmp_path, s, "s.toml"))
    assert code == 0, out
    assert "a simulated mobile-team plant" in out.splitlines()[0]
    ((level, detail),) = lines["plant mobile-team (3 robots)"]
    p50, p99 = (float(x) for x in re.search(r"p50 (\d+) us, p99 (\d+) us of the 1000 us period", detail).groups())
    assert 0 < p50 <= p99 and level == ("ok" if p99 < 800 else "warn"), detail


def test_a_taken_port_and_a_running_daemons_socket_fail_with_exit_2(tmp_path, capsys):
    d = _template("master")
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen(1)
    d["link"] = {"kind": "tcp", "listen": f"127.0.0.1:{taken.getsockname()[1]}"}
    path = _write(tmp_path, d)
    daemon_sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    daemon_sock.bind(d["control_socket"])
    daemon_sock.listen(1)
    try:
        code, lines, out = _check(capsys, path)
    finally:
        taken.close()
        daemon_sock.close()
    assert code == 2
    assert lines["link.listen"][0][0] == "FAIL" and "another daemon or program holds the port" in out
    assert lines["control socket"][0][0] == "FAIL" and "in use by a running daemon" in out
    assert "result: the site would not run (exit 2)" in out


def test_a_slave_whose_master_is_not_up_yet_could_run_and_one_whose_master_answers_is_ok(tmp_path, capsys):
    d = _template("slave")
    port = free_port()
    d["link"] = {"kind": "tcp", "connect": f"127.0.0.1:{port}"}
    path = _write(tmp_path, d)
    code, lines, _ = _check(capsys, path)
    assert code == 0
    ((level, detail),) = lines[f"link peer 127.0.0.1:{port}"]
    assert level == "warn" and "wait for it in the safe state" in detail
    master = socket.socket()
    master.bind(("127.0.0.1", port))
    master.listen(1)
    try:
        code, lines, _ = _check(capsys, path)
    finally:
        master.close()
    assert code == 0 and lines[f"link peer 127.0.0.1:{port}"][0][0] == "ok"


def test_a_zenoh_client_whose_router_is_unreachable_fails_with_exit_4(tmp_path, capsys):
    d = _template("slave")
    port = free_port()
    d["link"] = {"kind": "zenoh", "mode": "client", "connect": [f"tcp/127.0.0.1:{port}"]}
    code, lines, out = _check(capsys, _write(tmp_path, d))
    assert code == 4, out
    assert lines[f"link peer 127.0.0.1:{port}"][0][0] == "FAIL" and "hapbridge router" in out


def test_the_lab_configs_placeholder_address_fails_and_is_never_contacted(tmp_path, capsys, monkeypatch):
    contacted = []
    real = socket.create_connection
    monkeypatch.setattr(socket, "create_connection", lambda addr, *a, **k: contacted.append(addr) or real(addr, *a, **k))
    d = _template("slave")
    d["link"] = {"kind": "zenoh", "mode": "peer", "connect": ["tcp/192.0.2.10:7447"]}
    code, lines, out = _check(capsys, _write(tmp_path, d))
    assert code == 2 and contacted == []
    assert lines["link peer 192.0.2.10:7447"][0][0] == "FAIL" and "documentation address" in out


def _omni_master(tmp_path: Path, library_path: str) -> Path:
    d = _template("master")
    d["link"] = {"kind": "tcp", "listen": f"127.0.0.1:{free_port()}"}
    for dev, name in zip(d["devices"], ("Left Omni", "Right Omni")):
        dev["type"] = "phantom-omni"
        dev["max_force_n"] = 3.0
        dev["options"] = {"library_path": library_path, "device_name": name}
    return _write(tmp_path, d)


def test_two_omnis_on_the_libhd_stub_could_run(tmp_path, capsys, stub):
    path, control = stub
    control.add_device("Left Omni")
    control.add_device("Right Omni")
    code, lines, out = _check(capsys, _omni_master(tmp_path, str(path)))
    assert code == 0, out
    for i, name in ((0, "master-0"), (1, "master-1")):
        ((level, detail),) = lines[f"devices[{i}] {name} (phantom-omni)"]
        # a starved runner reads fewer samples in the second, and the check says so (331 Hz seen
        # beside the ARC daemon pair): a rate warning, never another one
        assert level == "ok" or (level == "warn" and "fewer than half" in detail), detail
        assert float(re.search(r"= (\d+) Hz", detail).group(1)) > 300  # the stub's servo thread at 1 kHz
    assert not control.scheduler_running()  # closed again
    assert not control.force_output_enabled()  # never activated


def test_a_missing_libhd_fails_with_exit_3_and_the_openhaptics_hint(tmp_path, capsys):
    code, lines, out = _check(capsys, _omni_master(tmp_path, str(tmp_path / "libHD.so")))
    assert code == 3
    assert lines["devices[0] master-0 (phantom-omni)"][0][0] == "FAIL"
    assert "fix:" in out and "OpenHaptics" in out


def _falcon_slave(tmp_path: Path, falcon_port: str, daq_port: str, firmware: Path, cal: Path) -> Path:
    d = _template("slave")
    d["link"] = {"kind": "tcp", "connect": f"127.0.0.1:{free_port()}"}
    d["controller"]["alpha_v"] = [[1.0]]
    d["controller"]["alpha_f"] = [[1.0]]
    d["devices"] = [{
        "name": "falcon-0", "type": "sensorized", "port": 0, "axis": 0, "max_force_n": 8.0,
        "options": {
            "on_sensor_fault": "flag",
            "device": {"type": "novint-falcon", "transport": "serial", "serial_port": falcon_port,
                       "firmware_file": str(firmware), "probe_cycles": 3, "homing_timeout_s": 10.0,
                       "disconnect_timeout_s": 2.0},
            "force_sensor": {"type": "force-sensor-serial", "port": daq_port, "calibration_file": str(cal),
                             "stale_ms": 500.0, "open_timeout_s": 0.5}}}]
    return _write(tmp_path, d)


def test_a_falcon_with_its_load_cell_on_the_pty_doubles_reports_rate_position_and_force(tmp_path, capsys):
    firmware = tmp_path / "fw.bin"
    firmware.write_bytes(os.urandom(8492))
    falcon = PtyFalcon(wire=FalconWire(modem_lines_observable=False))
    daq = PtyDaqDouble(n_channels=1, rate_hz=1000.0, force_n=1.5, seed=5)
    cal = tmp_path / "cal.toml"
    save_calibration(daq.calibration, cal)
    try:
        code, lines, out = _check(capsys, _falcon_slave(tmp_path, falcon.slave_path, daq.port, firmware, cal))
        assert code == 0, out
        ((level, detail),) = lines["devices[0] falcon-0 (sensorized)"]
        # a starved runner reads fewer samples in the second, and the check says so (331 Hz seen
        # beside the ARC daemon pair): a rate warning, never another one
        assert level == "ok" or (level == "warn" and "fewer than half" in detail), detail
        assert float(re.search(r"= (\d+) Hz", detail).group(1)) > 300
        fx = re.search(r"force x \[([-+0-9.e]+), ([-+0-9.e]+)\]", detail)
        assert float(fx.group(1)) == pytest.approx(1.5, abs=0.01) and float(fx.group(2)) == pytest.approx(1.5, abs=0.01)
        assert abs(float(re.search(r"position x \[([-+0-9.e]+),", detail).group(1))) < 0.1
        assert not falcon.wire.plant.commands.any()  # configured, never active: no force
        # the DAQ stops streaming: its open times out -> a device failure, exit 3, with the hint
        daq.close()
        daq = PtyDaqDouble(n_channels=1, rate_hz=1000.0, start=False)
        code, lines, out = _check(capsys, _falcon_slave(tmp_path, falcon.slave_path, daq.port, firmware, cal,),
                                  "--out", str(tmp_path / "o2"))
        assert code == 3, out
        assert lines["devices[0] falcon-0 (sensorized)"][0][0] == "FAIL" and "fix:" in out
    finally:
        daq.close()
        falcon.disconnect()


def test_a_device_beyond_the_safety_position_limit_is_a_warning(tmp_path, capsys):
    d = _template("master")
    d["link"] = {"kind": "tcp", "listen": f"127.0.0.1:{free_port()}"}
    d["devices"][1]["options"]["initial_position_m"] = 2.0  # safety.max_position_m = 1.0
    code, lines, out = _check(capsys, _write(tmp_path, d))
    assert code == 0
    ((level, detail),) = lines["devices[1] master-1 (point-mass)"]
    assert level == "warn" and "max_position_m" in detail


@pytest.mark.skipif(os.geteuid() != 0 or not Path("/usr/bin/setpriv").exists(), reason="needs root and setpriv")
def test_without_the_real_time_capabilities_fifo_and_memlock_are_warnings_with_the_fix(tmp_path):
    d = _template("master")
    d["link"] = {"kind": "tcp", "listen": f"127.0.0.1:{free_port()}"}
    path = _write(tmp_path, d)
    r = subprocess.run(["/usr/bin/setpriv", "--bounding-set", "-sys_nice,-ipc_lock", sys.executable, "-m",
                        "hapbridge.cli", "check", "--config", str(path), "--seconds", "0.3"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr  # it could run, on the normal scheduler
    lines = {m.group(2): (m.group(1), m.group(3)) for m in map(LINE.match, r.stdout.splitlines()) if m}
    assert lines["realtime"][0] == "warn" and "not applied" in lines["realtime"][1]
    assert lines["memlock"][0] == "warn"
    assert "LimitRTPRIO=90" in r.stdout and "LimitMEMLOCK=infinity" in r.stdout


def test_a_slow_clock_source_is_a_warning_naming_the_fast_one(tmp_path):
    (tmp_path / "current_clocksource").write_text("hpet\n")
    (tmp_path / "available_clocksource").write_text("tsc hpet acpi_pm\n")
    (f,) = preflight.clock_findings(tmp_path)
    assert f.level == "warn" and "clock source hpet" in f.detail and "echo tsc" in f.fix
    (tmp_path / "current_clocksource").write_text("tsc\n")
    assert preflight.clock_findings(tmp_path)[0].level == "ok"


def test_the_exit_status_is_that_of_the_first_failure_the_daemon_would_meet():
    F = preflight.Finding
    assert preflight.exit_code([F("ok", "a", "")]) == 0
    assert preflight.exit_code([F("warn", "a", "")]) == 0
    assert preflight.exit_code([F("FAIL", "link", "", exit_code=4), F("FAIL", "dev", "", exit_code=3)]) == 3
    assert preflight.exit_code([F("FAIL", "dev", "", exit_code=3), F("FAIL", "out", "", exit_code=2)]) == 2


@pytest.mark.parametrize("argv, words", [
    (["--seconds", "0"], ["--seconds", "must be > 0"]),
    (["--peer-timeout", "nan"], ["--peer-timeout"]),
])
def test_bad_options_are_one_line_and_exit_2(tmp_path, capsys, argv, words):
    path = _write(tmp_path, _template("master"))
    assert cli.main(["check", "--config", str(path), *argv]) == 2
    err = capsys.readouterr().err
    assert all(w in err for w in words) and len(err.strip().splitlines()) == 1


def test_a_broken_config_is_one_line_and_exit_2(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text("version = 1\nrole = \"boss\"\n")
    assert cli.main(["check", "--config", str(p)]) == 2
    err = capsys.readouterr().err
    assert "role" in err and "Traceback" not in err
