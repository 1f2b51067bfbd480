"""End to end through the daemon: a master site whose device is
``type = "phantom-omni"`` on the compiled libHD stub, against a point-mass
slave site over TCP (two processes, as in a lab)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

DURATION_S = 1.5


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _site(role: str, device: str, link: str) -> str:
    slave_gains = 'p_n_per_m = 370.0\nd_ns_per_m = 2.5\n' if role == "slave" else ""
    return textwrap.dedent(f"""\
        version = 1
        role = "{role}"
        session = 4242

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


def test_master_site_runs_on_the_omni_stub(stub_path, tmp_path):
    port = _free_port()
    master_cfg = tmp_path / "master.toml"
    slave_cfg = tmp_path / "slave.toml"
    master_cfg.write_text(_site("master", textwrap.dedent(f"""
        [[devices]]
        name = "omni"
        type = "phantom-omni"
        port = 0
        axis = 0
        [devices.options]
        library_path = "{stub_path}"
        """), f'\n[link]\nkind = "tcp"\nlisten = "127.0.0.1:{port}"\n'))
    slave_cfg.write_text(_site("slave", textwrap.dedent("""
        [[devices]]
        name = "slave"
        type = "point-mass"
        port = 0
        axis = 0
        [devices.options]
        mass_kg = 0.5
        force_sensor = true
        [devices.options.environment]
        kind = "wall"
        position_m = 0.02
        stiffness_n_per_m = 3000.0
        """), f'\n[link]\nkind = "tcp"\nconnect = "127.0.0.1:{port}"\n'))
    report = tmp_path / "stub_report.txt"
    env = dict(os.environ, LIBHD_STUB_REPORT=str(report), LIBHD_STUB_HAND_FORCE="0.3,0,0")
    cmd = [sys.executable, "-m", "hapbridge.bridge.cli", "run", "--duration", str(DURATION_S), "--quiet"]
    master = subprocess.Popen(cmd + ["--config", str(master_cfg), "--out", str(tmp_path / "m")], env=env,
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
    assert master.returncode == 0, m_err
    assert slave.returncode == 0, s_err

    rec = np.load(tmp_path / "m" / "records.npz", allow_pickle=False)
    cols = [str(c) for c in rec["columns"]]
    data = rec["data"]
    x_all = data[:, cols.index("x0")]
    assert data.shape[0] > 100  # ~1500 steps; a loaded machine skips deadlines, so only a loose bound
    # A step whose read raised is recorded as NaN (a servo thread starved on a
    # loaded machine is a stall); most steps must carry readings.
    x = x_all[np.isfinite(x_all)]
    assert x.size > 0.5 * x_all.size
    # The stub's hand pushes the stylus along +x (mm inside the stub, m in the records).
    assert x[-1] > x[0] + 1e-3
    assert np.abs(x).max() < 0.2  # metres, not millimetres or centimetres

    counts = dict(line.split("=") for line in report.read_text().split())
    assert counts["hdInitDevice"] == "1"
    assert counts["hdStopScheduler"] == "1" and counts["hdUnschedule"] == "1" and counts["hdDisableDevice"] == "1"
    assert counts["scheduler_running"] == "0" and counts["initialized"] == "0"
