"""The measured contact force of force-sensing devices reaches the records, the
monitor, stats and the audit; a missing sensor value is flagged and counted,
never recorded as a zero force."""

from __future__ import annotations

import numpy as np
import pytest

from hapbridge.analysis.audit import audit
from hapbridge.analysis.records import load_records
from hapbridge.bridge.config import MonitorConfig
from hapbridge.bridge.runtime.device_io import FSENS_MISSING, FSENS_NONE, FSENS_VALID
from hapbridge.bridge.runtime.monitor import Monitor
from hapbridge.drivers.base import DeviceSpec, HapticDevice, Sample
from hapbridge.drivers.force_sensor.attach import SensorizedDevice
from hapbridge.drivers.registry import create
from hapbridge.errors import DeviceDisconnectedError
from hapbridge.sim_devices.clock import FakeClock

from .harness import Pair, load_template, save_old_npz_records, save_site_records

MS = 1_000_000
WALL_X_M = 0.01
WALL_K_N_PER_M = 3000.0  # configs/sim_slave.toml, no wall damping


def _wall_force(x_m: np.ndarray, v_m: np.ndarray) -> np.ndarray:
    """Closed form of the sim wall (models.Wall, damping 0): K (x - x_w) inside, else 0."""
    return np.where(x_m > WALL_X_M, WALL_K_N_PER_M * (x_m - WALL_X_M), 0.0)


class LoadCellDouble(HapticDevice):
    """A load cell between a point-mass double and its wall: it reads the wall's
    contact force at the point mass's current state; unplugged, its read fails
    like a DAQ that stopped streaming."""

    type_name = "test-load-cell"

    def __init__(self, mass) -> None:
        super().__init__()
        self.mass = mass
        self.unplugged = False
        self.spec = DeviceSpec("load cell double", "test", 0, 0, 0.0, 0.0, 0.0, 0.0, 1000.0, has_force_sensor=True)
        self._seq = 0

    def _open(self): pass
    def _close(self): pass
    def _activate(self): pass
    def _deactivate(self): pass
    def _apply_force(self, force_n): pass

    def _read(self) -> Sample:
        if self.unplugged:
            raise DeviceDisconnectedError("load cell DAQ stopped streaming")
        self._seq += 1
        m = self.mass
        f = np.zeros(3)
        f[0] = _wall_force(np.array([m.x[0]]), np.array([m.v[0]]))[0]
        return Sample(timestamp_ns=0, seq=self._seq, position_m=np.zeros(0), velocity_m_s=np.zeros(0), force_n=f)


def _pair(steps=0) -> Pair:
    m, s = load_template("master"), load_template("slave")
    m["delay"] = {"backward": {"kind": "constant", "value_s": 0.01}}
    s["delay"] = {"forward": {"kind": "constant", "value_s": 0.01}}
    p = Pair(m, s, net_delay_ns=MS)
    p.step(steps)
    return p


def _sensorized_slaves(clock: FakeClock):
    s = load_template("slave")
    devs, cells = [], []
    for d in s["devices"]:
        opts = dict(d["options"], force_sensor=False)  # the force comes from the attached cell only
        pm = create("point-mass", opts, clock=clock)
        cell = LoadCellDouble(pm)
        devs.append(SensorizedDevice(pm, cell))
        cells.append(cell)
    return devs, cells


def test_measured_wall_force_is_recorded_per_port_and_masters_have_none():
    p = _pair(steps=3000)  # the masters push the slaves into the wall
    ds, cs = p.records("slave")
    dm, cm = p.records("master")
    for i in range(2):
        assert np.all(ds[:, cs[f"fsens[{i}]"]] == FSENS_VALID)
        f = ds[:, cs[f"fmeas_n[{i}]"]]
        np.testing.assert_allclose(f, _wall_force(ds[:, cs[f"pos_m[{i}]"]], ds[:, cs[f"vel_m_s[{i}]"]]), rtol=1e-12, atol=1e-12)
        assert f.max() > 0.5  # real contact, so the comparison above is not 0 == 0
        assert np.all(dm[:, cm[f"fsens[{i}]"]] == FSENS_NONE) and np.all(dm[:, cm[f"fmeas_n[{i}]"]] == 0.0)
    assert p.slave.sup.sensor_missing == 0 and p.slave.sup.summary()["sensor_missing"] == 0


def test_sensor_missing_is_flagged_and_counted_never_a_zero_force():
    m, s = load_template("master"), load_template("slave")
    m["delay"] = {"backward": {"kind": "constant", "value_s": 0.01}}
    s["delay"] = {"forward": {"kind": "constant", "value_s": 0.01}}
    clock = FakeClock(1_000_000_000)
    devs, cells = _sensorized_slaves(clock)
    p = Pair(m, s, net_delay_ns=MS, slave_devices=devs, clock=clock)
    p.step(2000)
    cells[0].unplugged = True
    p.step(200)
    cells[0].unplugged = False
    p.step(500)
    ds, cs = p.records("slave")
    fs0, f0 = ds[:, cs["fsens[0]"]], ds[:, cs["fmeas_n[0]"]]
    missing = fs0 == FSENS_MISSING
    assert missing.sum() == 200 and np.all(missing[2000:2200]) and not missing[:2000].any() and not missing[2200:].any()
    assert np.all(f0[missing] == 0.0)  # the placeholder, flagged invalid
    valid = fs0 == FSENS_VALID
    assert valid.sum() == ds.shape[0] - 200
    x0, v0 = ds[:, cs["pos_m[0]"]], ds[:, cs["vel_m_s[0]"]]
    np.testing.assert_allclose(f0[valid], _wall_force(x0, v0)[valid], rtol=1e-12, atol=1e-12)
    assert f0[valid].max() > 0.5
    assert np.all(ds[:, cs["fsens[1]"]] == FSENS_VALID)
    assert np.isfinite(ds[:, [cs["fmeas_n[0]"], cs["fsens[0]"], cs["fmeas_n[1]"], cs["fsens[1]"]]]).all()
    sup = p.slave.sup
    summ = sup.summary()
    assert summ["sensor_missing"] == 200 and summ["sensor_missing_per_port"] == [200, 0]
    ev = [e for e in summ["events"] if e["kind"] == "sensor_missing"]
    assert len(ev) == 1 and "port 0" in ev[0]["detail"]
    # monitoring only: the port kept running (no device fault, the channel went on)
    assert sup.device_faults == 0 and not sup.faulted[0]
    assert np.isfinite(ds[2000:2200, cs["f_s_n[0]"]]).all()


def test_audit_reports_measured_force_and_reads_old_records_without_the_columns(tmp_path):
    p = _pair(steps=2500)
    for role, site in (("master", p.master), ("slave", p.slave)):
        data, _ = p.records(role)
        save_site_records(site, data, tmp_path / role)
        save_old_npz_records(site, data, tmp_path / f"npz_{role}", records_format=2)
    res, _, _ = audit(tmp_path / "master", tmp_path / "slave")
    slave_ports = [q for q in res["ports"] if q["site"] == "slave"]
    ds, cs = p.records("slave")
    assert slave_ports[0]["measured_force_max_abs_n"] == pytest.approx(np.abs(ds[:, cs["fmeas_n[0]"]]).max())
    assert slave_ports[0]["sensor_valid_steps"] == ds.shape[0] and slave_ports[0]["sensor_missing_steps"] == 0
    assert all(q["measured_force_max_abs_n"] is None for q in res["ports"] if q["site"] == "master")

    # records from before the columns existed: drop delay_rate, fmeas*, fsens*
    for role in ("master", "slave"):
        z = np.load(tmp_path / f"npz_{role}" / "records.npz")
        cols = [str(c) for c in z["columns"]]
        keep = [k for k, c in enumerate(cols) if not (c.startswith(("fmeas_n", "fsens")) or c == "delay_rate")]
        arrays = {k: z[k] for k in z.files}
        arrays["data"] = z["data"][:, keep]
        arrays["columns"] = np.array([cols[k] for k in keep])
        (tmp_path / f"old_{role}").mkdir()
        np.savez_compressed(tmp_path / f"old_{role}" / "records.npz", **arrays)
    old, _, _ = audit(tmp_path / "old_master", tmp_path / "old_slave")
    assert old["channel_energy_min_j"] == res["channel_energy_min_j"]
    assert all(q["measured_force_recorded"] is False and q["measured_force_max_abs_n"] is None for q in old["ports"])


def test_monitor_plots_contact_force_only_where_valid_and_the_delay_rate(tmp_path):
    import rerun.chunk

    clock = FakeClock(1_000_000_000)
    devs, cells = _sensorized_slaves(clock)
    m, s = load_template("master"), load_template("slave")
    s["delay"] = {"forward": {"kind": "constant", "value_s": 0.01}}
    p = Pair(m, s, net_delay_ns=MS, slave_devices=devs, clock=clock)
    site = p.slave
    mon = Monitor(site, MonitorConfig(rerun="save", batch_ms=50.0), tmp_path, meta=site.meta())
    mon.open()
    for k in range(1500):  # Pair.step, but the monitor (not the Pair) takes the slave's records
        cells[0].unplugged = 600 <= k < 900
        p.m2s.deliver()
        p.s2m.deliver()
        now = clock()
        p.master.step(now, 0)
        site.step(now, 0)
        p.m2s.enqueue()
        p.s2m.enqueue()
        clock.advance_ns(p.period_ns)
        p.master.recorder.take()
        if k % 400 == 0:
            mon.drain()
    site.recorder.flush_partial()
    mon.finish()
    rows, _, _ = load_records(tmp_path)
    assert rows.shape[0] == 1500
    chunks = rerun.chunk.RrdReader(str(tmp_path / "run.rrd")).stream().to_chunks()
    n_rows: dict[str, int] = {}
    for c in chunks:
        if not c.is_static:
            n_rows[str(c.entity_path)] = n_rows.get(str(c.entity_path), 0) + c.num_rows
    col = {c: k for k, c in enumerate(site.columns)}
    # the gap is a gap: 300 fewer contact-force points on port 0 than steps, none missing on port 1
    assert n_rows["/slave/port0/fmeas_n"] == 1500 - 300
    assert n_rows["/slave/port1/fmeas_n"] == 1500
    assert n_rows["/slave/port0/fsens"] == 1500
    rate_rows = int(np.isfinite(rows[:, col["delay_rate"]]).sum())
    assert rate_rows > 1000 and n_rows["/slave/delay_rate/abs_dT_dt"] == rate_rows
    assert "/slave/delay_rate/eps" in n_rows
    # a constant emulated delay: the measured rate is small, far below eps = 1
    assert np.nanmax(rows[:, col["delay_rate"]]) < 0.1
