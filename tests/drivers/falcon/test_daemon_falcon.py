"""End to end through the daemon: a slave site whose device is ``type = "novint-falcon"``
with the serial transport pointed at the pty double (served from this test
process), against a point-mass master site over TCP; both run as
``hapbridge run`` processes, as in a lab."""

from __future__ import annotations

import socket
import subprocess
import sys
import textwrap

import numpy as np

from hapbridge.drivers.falcon import protocol as P
from hapbridge.sim_devices.falcon_double import FalconPlant, FalconWire, PtyFalcon

DURATION_S = 1.5


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _site(role: str, device: str, link: str) -> str:
    slave_gains = "p_n_per_m = 370.0\nd_ns_per_m = 2.5\n" if role == "slave" else ""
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
        """) + slave_gains + device + link + textwrap.dedent("""
        [monitor]
        rerun = "off"
        """)


def test_slave_site_runs_a_falcon_on_the_pty_double(tmp_path, firmware_file, firmware_bytes):
    # a loose grip (soft hand) so the slave's small forces show as motion
    plant = FalconPlant(mass_kg=0.1, hand_stiffness_n_per_m=5.0, hand_damping_ns_per_m=0.5, friction_ns_per_m=1.0)
    double = PtyFalcon(wire=FalconWire(modem_lines_observable=False, fail_handshakes=1, plant=plant))
    port = _free_port()
    master_cfg = tmp_path / "master.toml"
    slave_cfg = tmp_path / "slave.toml"
    master_cfg.write_text(_site("master", textwrap.dedent("""
        [[devices]]
        name = "master"
        type = "point-mass"
        port = 0
        axis = 0
        max_force_n = 10.0
        [devices.options]
        mass_kg = 0.1
        [devices.options.operator]
        stiffness_n_per_m = 75.0
        damping_ns_per_m = 50.0
        reference = { kind = "step", value_m = 0.02, at_s = 0.1 }
        """), f'\n[link]\nkind = "tcp"\nlisten = "127.0.0.1:{port}"\n'))
    slave_cfg.write_text(_site("slave", textwrap.dedent(f"""
        [[devices]]
        name = "falcon"
        type = "novint-falcon"
        port = 0
        axis = 0
        max_force_n = 8.0
        [devices.options]
        transport = "serial"
        serial_port = "{double.slave_path}"
        firmware_file = "{firmware_file}"
        probe_cycles = 3
        homing_timeout_s = 10.0
        disconnect_timeout_s = 2.0
        """), f'\n[link]\nkind = "tcp"\nconnect = "127.0.0.1:{port}"\n'))
    cmd = [sys.executable, "-m", "hapbridge.bridge.cli", "run", "--duration", str(DURATION_S), "--quiet"]
    master = subprocess.Popen(cmd + ["--config", str(master_cfg), "--out", str(tmp_path / "m")],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    slave = subprocess.Popen(cmd + ["--config", str(slave_cfg), "--out", str(tmp_path / "s")],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        m_out, m_err = master.communicate(timeout=60)
        s_out, s_err = slave.communicate(timeout=60)
    finally:
        for p in (master, slave):
            if p.poll() is None:
                p.kill()
        double.disconnect()
    assert master.returncode == 0, m_err
    assert slave.returncode == 0, s_err

    wire = double.wire
    # the daemon's driver loaded our image, homed, and cycled packets for the run
    assert bytes(wire.firmware_received) == firmware_bytes and wire.firmware_loads == 1
    assert wire.plant.homed
    assert wire.packets_in > 100  # nominal 1500; wide margin for a loaded CI machine
    # closing left the motors off and the LEDs dark
    assert not np.any(wire.plant.commands) and wire.leds == 0

    rec = np.load(tmp_path / "s" / "records.npz", allow_pickle=False)
    cols = [str(c) for c in rec["columns"]]
    data = rec["data"]
    x = data[:, cols.index("x0")]
    assert data.shape[0] > 0.2 * DURATION_S * 1000
    assert np.isfinite(x).all()
    # the master's operator ramps +x; the slave Falcon follows it that way
    assert x.max() > x[0] + 1e-3
    assert np.abs(x).max() < 0.05
