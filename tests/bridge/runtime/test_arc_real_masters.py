"""A Phantom Omni or a Novint Falcon as the ARC master, named in the site config: the
shipped ``configs/arc_master.toml`` with its device swapped for ``type = "sensorized"``
around the real driver -- the Omni on the compiled libHD stub, the Falcon on the pty
wire double -- and a serial load cell on the DAQ's pty double (what the commented
example in the config describes). The site is built from the config, opened, and
stepped on the real clock for a second without a slave site (no estimate yet: the
predicted force is zero, the master law tracks the target the operator's force
drives). What the driver received is read back from the double."""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from hapbridge.bridge.config import parse_site_config
from hapbridge.bridge.runtime.sender import Outbox
from hapbridge.bridge.runtime.site import Site
from hapbridge.drivers import registry
from hapbridge.realtime import wait_until_ns
from hapbridge.sim_devices.daq import PtyDaqDouble

from .harness import load_template

STEPS = 1000
PUSH_N = 0.4
"""The operator's force on the handle the 3-axis load cell reads (N): this along x, -half along y."""


def _omni():
    from hapbridge.sim_devices.omni_stub.build import build
    from hapbridge.sim_devices.omni_stub.control import StubControl

    path = build(Path(__file__).resolve().parents[2] / "_build" / "omni")
    stub = StubControl(path)
    stub.reset()
    return {"type": "phantom-omni", "library_path": str(path), "stall_timeout_s": 0.5}, \
        (lambda: np.asarray(stub.applied_force_n())), stub.reset


def _falcon():
    from hapbridge.sim_devices.falcon import PtyFalcon

    fd, fw = tempfile.mkstemp(prefix="falcon-test-firmware-", suffix=".bin")
    os.write(fd, np.random.default_rng(7).integers(0, 256, 8492, dtype=np.uint8).tobytes())
    os.close(fd)
    double = PtyFalcon(fail_handshakes=1)

    def cleanup():
        double.disconnect()
        os.unlink(fw)

    return {"type": "novint-falcon", "transport": "serial", "serial_port": double.slave_path, "firmware_file": fw,
            "probe_cycles": 3, "homing_timeout_s": 10.0, "disconnect_timeout_s": 1.0}, \
        (lambda: np.asarray(double.wire.plant.commands, dtype=float)), cleanup


@pytest.mark.parametrize("make_device, max_force_n", [(_omni, 3.0), (_falcon, 8.0)], ids=["omni-stub", "falcon-pty"])
def test_an_omni_or_a_falcon_with_a_load_cell_is_the_arc_master(make_device, max_force_n):
    device, applied, cleanup = make_device()
    daq = PtyDaqDouble(n_channels=3, rate_hz=1000.0, force_n=[PUSH_N, -0.5 * PUSH_N, 0.0], noise_counts=2.0, seed=3)
    m = load_template("master", "arc")
    m["monitor"] = {"rerun": "off"}
    m["controller"]["master"] = {"model": "cartesian", "mass_initial_kg": [0.1, 0.1], "mass_min_kg": [0.01, 0.01],
                                 "mass_max_kg": [2.0, 2.0], "gravity_initial_n": [0.0, 0.0],
                                 "gravity_min_n": [-2.0, -2.0], "gravity_max_n": [2.0, 2.0],
                                 "k_p_ns_per_m": [5.0, 5.0], "k_m1_per_s": [50.0, 50.0]}
    m["devices"] = [{"name": "master", "type": "sensorized", "axes": [0, 1], "signs": [1, 1],
                     "max_force_n": max_force_n,
                     "options": {"device": device,
                                 "force_sensor": {"type": "force-sensor-serial", "port": daq.port, "n_channels": 3,
                                                  "calibration": daq.calibration.to_table(), "stale_ms": 300.0}}}]
    try:
        cfg = parse_site_config(m, source=Path("arc_master.toml"), overrides={"out_dir": "/tmp/hb-unused"})
        assert cfg.channel == "arc" and cfg.devices[0].type == "sensorized"
        devices = [registry.create(d.type, d.options) for d in cfg.devices]
        site = Site(cfg, devices, Outbox())
        dev = devices[0]
        dev.open()
        dev.activate()
        try:
            period = cfg.loop.period_ns
            deadline = time.perf_counter_ns()
            seen = []
            for _ in range(STEPS):
                deadline += period
                wait_until_ns(deadline, 200_000, time.perf_counter_ns)
                site.step(time.perf_counter_ns(), 0)
                seen.append(np.abs(applied()).max())
        finally:
            dev.close()
        site.recorder.flush_partial()
        data = np.concatenate(site.recorder.take())
        c = {n: k for k, n in enumerate(site.columns)}
    finally:
        daq.close()
        cleanup()
    assert data.shape[0] == STEPS
    # a read that failed (the double's I/O thread starved on a loaded runner: seen once in CI,
    # Falcon on the pty) is a device fault and a NaN gap in that step's state, never a value;
    # every step that read the device records finite values
    read = np.isfinite(data[:, c["x_m0_m"]])
    assert read.mean() > 0.9 and np.isfinite(data[read][:, [c[n] for n in site.half.columns]]).all()
    assert read.all() or site.sup.device_faults >= 1
    fh = data[:, c["f_h0_n"]]
    ok = data[:, c["fsens"]] == 1
    assert ok[STEPS // 2:].all() and abs(np.median(fh[ok]) - PUSH_N) < 0.1  # the load cell's push is F_h
    assert abs(np.median(data[ok, c["f_h1_n"]]) + 0.5 * PUSH_N) < 0.1
    assert np.all(data[:, c["f_env0_n"]] == 0.0)  # no estimate received: no predicted force
    cmd = data[:, [c["cmd0_n"], c["cmd1_n"]]]
    assert np.all(np.abs(cmd) <= max_force_n + 1e-9) and np.abs(cmd).max() > 1e-3  # the law drives the device ...
    assert max(seen) > 1e-3                                                         # ... and the driver sent it
