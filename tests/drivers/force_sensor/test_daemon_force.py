"""End to end through the daemon: a slave site whose device is a "sensorized"
point mass + "force-sensor-serial" load cell on the pty DAQ double (in this
process), against a point-mass master site over TCP (two daemon processes)."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import textwrap
import time

import numpy as np

from hapbridge.sim_devices.daq_double import PtyDaqDouble

DURATION_S = 2.0
UNPLUG_AT_S = 1.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _site(role: str, device: str, link: str) -> str:
    slave_gains = 'p_n_per_m = 370.0\nd_ns_per_m = 2.5\n' if role == "slave" else ""
    return textwrap.dedent(f"""\
        version = 1
        role = "{role}"
        session = 4343

        [loop]
        rate_hz = 1000.0

        [controller]
        mode = "switching"
        b_ns_per_m = 2.5
        eps = 1.0
        alpha_v = [[1.0]]
        alpha_f = [[1.0]]
        """) + slave_gains + device + link + '\n[monitor]\nrerun = "off"\n'


def test_slave_site_with_a_sensorized_point_mass_on_the_pty_daq(tmp_path):
    dbl = PtyDaqDouble(n_channels=1, rate_hz=1000.0, force_n=lambda t: [0.5 + 0.2 * np.sin(t)],
                       noise_counts=5.0, seed=8)
    cal_file = tmp_path / "llb130.toml"
    from hapbridge.drivers.force_sensor.calibration import save_calibration

    save_calibration(dbl.calibration, cal_file)
    port = _free_port()
    master_cfg = tmp_path / "master.toml"
    slave_cfg = tmp_path / "slave.toml"
    master_cfg.write_text(_site("master", textwrap.dedent("""
        [[devices]]
        name = "master"
        type = "point-mass"
        port = 0
        axis = 0
        [devices.options]
        mass_kg = 0.1
        [devices.options.operator]
        stiffness_n_per_m = 75.0
        damping_ns_per_m = 50.0
        reference = { kind = "sine", amplitude_m = 0.02, omega_rad_per_s = 3.0 }
        """), f'\n[link]\nkind = "tcp"\nlisten = "127.0.0.1:{port}"\n'))
    slave_cfg.write_text(_site("slave", textwrap.dedent(f"""
        [[devices]]
        name = "slave"
        type = "sensorized"
        port = 0
        axis = 0
        [devices.options]
        on_sensor_fault = "raise"
        device = {{ type = "point-mass", mass_kg = 0.5, environment = {{ kind = "wall", position_m = 0.02, stiffness_n_per_m = 3000.0 }} }}
        force_sensor = {{ type = "force-sensor-serial", port = "{dbl.port}", n_channels = 1, stale_ms = 500.0, calibration_file = "{cal_file}" }}
        """), f'\n[link]\nkind = "tcp"\nconnect = "127.0.0.1:{port}"\n'))
    cmd = [sys.executable, "-m", "hapbridge.bridge.cli", "run", "--duration", str(DURATION_S), "--quiet"]
    master = subprocess.Popen(cmd + ["--config", str(master_cfg), "--out", str(tmp_path / "m")],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    slave = subprocess.Popen(cmd + ["--config", str(slave_cfg), "--out", str(tmp_path / "s")],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # wait until the daemon's driver drains the pty (before it opens, unread bytes pile up), run, pull the cable
        t0 = time.monotonic()
        while time.monotonic() - t0 < 30 and slave.poll() is None:
            if dbl.frames_sent > 300 and dbl.unread_bytes() < 200:
                break
            time.sleep(0.01)
        dropped_at_open = dbl.frames_dropped
        sent_at_open = dbl.frames_sent
        time.sleep(UNPLUG_AT_S)
        dropped_before_unplug = dbl.frames_dropped - dropped_at_open
        sent_before_unplug = dbl.frames_sent - sent_at_open
        dbl.unplug()
        m_out, m_err = master.communicate(timeout=60)
        s_out, s_err = slave.communicate(timeout=60)
    finally:
        for p in (master, slave):
            if p.poll() is None:
                p.kill()
        dbl.close()
    assert master.returncode == 0, m_err
    assert slave.returncode == 0, s_err
    assert sent_before_unplug > 0.5 * UNPLUG_AT_S * 1000, (sent_before_unplug, dropped_before_unplug)

    stats = json.loads((tmp_path / "s" / "stats.json").read_text())
    safety = stats["safety"]
    faults = [e for e in safety["events"] if e["kind"] == "device_fault"]
    assert faults, safety
    # with on_sensor_fault = "raise" any bad sensor read is a device fault: the first one is the cable pull,
    # so the load cell gave valid, fresh (< stale_ms) forces to the daemon's loop until then
    assert "DeviceDisconnectedError" in faults[0]["detail"] and "port 0" in faults[0]["detail"], faults

    rec = np.load(tmp_path / "s" / "records.npz", allow_pickle=False)
    cols = [str(c) for c in rec["columns"]]
    data = rec["data"]
    t_s = (data[:, cols.index("t_ns")] - data[0, cols.index("t_ns")]) * 1e-9
    fault_t = faults[0]["t_s"]
    # the sensorized slave ran healthy before the cable was pulled (the loop starts a variable
    # time after the driver opened, once the link is up)
    assert fault_t > 0.15
    before = data[t_s < fault_t - 0.05]
    assert before.shape[0] > 100
    assert np.isfinite(before[:, cols.index("x0")]).all()
