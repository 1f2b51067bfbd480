"""End to end through the daemon: a master site whose device is
``type = "phantom-omni"`` on the compiled libHD stub, against a point-mass
slave site over TCP (two processes, as in a lab)."""

from __future__ import annotations

import os

import numpy as np

DURATION_S = 1.5


def test_master_site_runs_on_the_omni_stub(stub_path, tmp_path, two_sites):
    two_sites.write(f"""
        [[devices]]
        name = "omni"
        type = "phantom-omni"
        port = 0
        axis = 0
        [devices.options]
        library_path = "{stub_path}"
        """, """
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
        """)
    report = tmp_path / "stub_report.txt"
    env = dict(os.environ, LIBHD_STUB_REPORT=str(report), LIBHD_STUB_HAND_FORCE="0.3,0,0")
    two_sites.start(DURATION_S, env={"master": env})
    two_sites.finish()

    cols, data = two_sites.records("master")
    x_all = data[:, cols.index("pos_m[0]")]
    assert data.shape[0] > 100  # ~1500 steps; a loaded machine skips deadlines, so only a loose bound
    # A step whose read raised is recorded as NaN (a servo thread starved on a
    # loaded machine is a stall); most steps must carry readings.
    x = x_all[np.isfinite(x_all)]
    assert x.size > 0.5 * x_all.size
    # The stub's hand pushes the stylus from the origin (where the stub starts it) along +x
    # to its +100 mm stop (mm inside the stub, m in the records): quiet, the first record
    # is at 2.5-3.3 mm; in a CI run the site started late and the stylus was at the stop
    # (99.3 mm) by its first record, so the end is asserted, not the distance recorded.
    assert x[-1] > 0.05 and x[-1] >= x[0] - 1e-3, (x[0], x[-1])
    assert np.abs(x).max() < 0.2  # metres, not millimetres or centimetres

    counts = dict(line.split("=") for line in report.read_text().split())
    assert counts["hdInitDevice"] == "1"
    assert counts["hdStopScheduler"] == "1" and counts["hdUnschedule"] == "1" and counts["hdDisableDevice"] == "1"
    assert counts["scheduler_running"] == "0" and counts["initialized"] == "0"
