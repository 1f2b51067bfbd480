"""End to end through the daemon: a slave site whose device is a "sensorized"
point mass + "force-sensor-serial" load cell on the pty DAQ double (in this
process), against a point-mass master site over TCP (two daemon processes)."""

from __future__ import annotations

import json
import time

import numpy as np

from hapbridge.sim_devices.daq import PtyDaqDouble

DURATION_S = 2.0
UNPLUG_AT_S = 1.0


def test_slave_site_with_a_sensorized_point_mass_on_the_pty_daq(tmp_path, two_sites):
    dbl = PtyDaqDouble(n_channels=1, rate_hz=1000.0, force_n=lambda t: [0.5 + 0.2 * np.sin(t)],
                       noise_counts=5.0, seed=8)
    cal_file = tmp_path / "llb130.toml"
    from hapbridge.drivers.force_sensor.calibration import save_calibration

    save_calibration(dbl.calibration, cal_file)
    two_sites.write(two_sites.held_master('{ kind = "sine", amplitude_m = 0.02, omega_rad_per_s = 3.0 }'), f"""
        [[devices]]
        name = "slave"
        type = "sensorized"
        port = 0
        axis = 0
        [devices.options]
        on_sensor_fault = "raise"
        device = {{ type = "point-mass", mass_kg = 0.5, environment = {{ kind = "wall", position_m = 0.02, stiffness_n_per_m = 3000.0 }} }}
        force_sensor = {{ type = "force-sensor-serial", port = "{dbl.port}", n_channels = 1, stale_ms = 500.0, calibration_file = "{cal_file}" }}
        """)
    two_sites.start(DURATION_S)
    try:
        # wait until the daemon's driver drains the pty (before it opens, unread bytes pile up), run, pull the cable
        t0 = time.monotonic()
        while time.monotonic() - t0 < 30 and two_sites.running("slave"):
            if dbl.frames_sent > 300 and dbl.unread_bytes() < 200:
                break
            time.sleep(0.01)
        dropped_at_open = dbl.frames_dropped
        sent_at_open = dbl.frames_sent
        time.sleep(UNPLUG_AT_S)
        dropped_before_unplug = dbl.frames_dropped - dropped_at_open
        sent_before_unplug = dbl.frames_sent - sent_at_open
        dbl.unplug()
        two_sites.finish()
    finally:
        dbl.close()
    assert sent_before_unplug > 0.5 * UNPLUG_AT_S * 1000, (sent_before_unplug, dropped_before_unplug)

    stats = json.loads((two_sites.out["slave"] / "stats.json").read_text())
    safety = stats["safety"]
    faults = [e for e in safety["events"] if e["kind"] == "device_fault"]
    assert faults, safety
    # with on_sensor_fault = "raise" any bad sensor read is a device fault: the first one is the cable pull,
    # so the load cell gave valid, fresh (< stale_ms) forces to the daemon's loop until then
    assert "DeviceDisconnectedError" in faults[0]["detail"] and "port 0" in faults[0]["detail"], faults

    cols, data = two_sites.records("slave")
    t_s = (data[:, cols.index("t_ns")] - data[0, cols.index("t_ns")]) * 1e-9
    fault_t = faults[0]["t_s"]
    # the sensorized slave ran healthy before the cable was pulled (the loop starts a variable
    # time after the driver opened, once the link is up)
    assert fault_t > 0.15
    before = data[t_s < fault_t - 0.05]
    assert before.shape[0] > 100
    assert np.isfinite(before[:, cols.index("pos_m[0]")]).all()
    # ...and the load cell's force (0.5 + 0.2 sin t N, noise 5 counts) reached the records as valid readings
    assert (before[:, cols.index("fsens[0]")] == 1).all()
    f = before[:, cols.index("fmeas_n[0]")]
    assert 0.25 < f.min() and f.max() < 0.75, (f.min(), f.max())
