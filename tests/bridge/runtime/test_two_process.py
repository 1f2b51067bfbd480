"""End to end: the master and slave sites as two OS processes on loopback."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from hapbridge import cli
from hapbridge.analysis.audit import audit
from hapbridge.analysis.records import load_records
from hapbridge.bridge import launch
from hapbridge.cli import demo

from .harness import freeze

pytestmark = pytest.mark.slow  # end-to-end runs of several seconds each

PERIOD_MS = 1.0


def _check_flow_and_delay(result, delay_ms):
    for role in ("master", "slave"):
        st = result["stats"][role]
        assert st["loop"]["steps"] > 500
        # samples flowed into this site for most of its steps
        other_steps = result["stats"]["slave" if role == "master" else "master"]["loop"]["steps"]
        assert st["link"]["accepted"] > 0.25 * other_steps, st["link"]
        assert st["link"]["rejected"] == 0
        d = st["delay_ms"]
        assert d["emulated"]["p50"] == pytest.approx(delay_ms, abs=1e-6)
        assert d["total"]["p50"] >= d["emulated"]["p50"]
        # per released sample: total seen by the controller = network + emulated + the
        # wait for the next loop step (never negative, median within one period)
        data, c = _records(result["out"] / role)
        rel = np.isfinite(data[:, c["delay_total_ms"]])
        gap = data[rel, c["delay_total_ms"]] - data[rel, c["delay_net_ms"]] - data[rel, c["delay_emul_ms"]]
        other = result["stats"]["slave" if role == "master" else "master"]
        assert rel.sum() > 0.2 * min(st["loop"]["steps"], other["loop"]["steps"])
        assert gap.min() >= -1e-6
        # on steps the loop ran on time (most of them), the controller got each sample
        # within one period of network + emulated; stalls of a loaded machine add to it
        on_time = data[rel, c["late_us"]] < 200.0
        assert on_time.sum() > 100
        assert np.median(gap[on_time]) <= PERIOD_MS, (np.median(gap[on_time]), np.median(gap), d)
        assert np.median(gap) <= 3 * PERIOD_MS, (np.median(gap), d)
        assert st["clock"]["offset_valid"]
        # one host: the true offset is 0; the estimate must know it within its bound + 0.5 ms
        assert abs(st["clock"]["offset_us"]) <= st["clock"]["uncertainty_us"] + 500.0
        assert st["safety"]["watchdog_trips"] == 0
        assert st["safety"]["nonfinite_inputs"] == 0
    for st in result["stats"].values():  # the documented stats.json keys
        assert {"role", "duration_s", "loop", "link", "clock", "delay_ms", "safety"} <= set(st)
        assert {"rate_hz", "steps", "overruns", "period_error_us"} <= set(st["loop"])
        assert {"p50", "p99", "max"} == set(st["loop"]["period_error_us"])
        # the shipped configs leave the spin window to the scheduler the loop thread got
        fifo = any(r.startswith("SCHED_FIFO priority") and "not applied" not in r for r in st["loop"]["realtime"])
        assert st["loop"]["spin_us"] == (50.0 if fifo else 200.0), st["loop"]["realtime"]
        assert {"kind", "sent", "received", "rejected", "rejected_reasons", "lost", "reordered"} <= set(st["link"])
        assert {"offset_us", "uncertainty_us"} <= set(st["clock"])
        assert {"network", "emulated", "total", "rate_abs_max"} <= set(st["delay_ms"])
        assert {"watchdog_trips", "nonfinite_inputs", "force_clamps", "events"} <= set(st["safety"])
    a = result["audit"]
    assert {"channel_energy_min_j", "channel_energy_final_j", "ports"} <= set(a) and len(a["ports"]) == 4
    assert a["overlap_s"] > 1.5
    assert a["channel_energy_min_j"] >= -1e-9 and a["passive"]


@pytest.mark.parametrize("link,delay_ms", [("tcp", 0.0), ("tcp", 40.0), ("zenoh", 0.0), ("zenoh", 40.0)])
def test_two_sites_end_to_end(tmp_path, link, delay_ms):
    rerun = "save" if (link, delay_ms) == ("tcp", 40.0) else "off"
    # a long watchdog: this test is about flow and delays, not about trips under CPU load
    result = demo.main(tmp_path / "run", duration_s=2.5, link=link, delay_ms=delay_ms, rerun=rerun, quiet=True,
                       watchdog_ms=1000.0)
    result["out"] = tmp_path / "run"
    _check_flow_and_delay(result, delay_ms)
    assert (tmp_path / "run" / "audit.json").is_file()
    if rerun == "save":
        import rerun.chunk

        for role in ("master", "slave"):
            path = tmp_path / "run" / role / "run.rrd"
            chunks = rerun.chunk.RrdReader(str(path)).stream().to_chunks()
            assert len(chunks) > 10


def _start(tmp_path, **kw):
    out = tmp_path / "run"
    m_cfg, s_cfg = launch.site_configs(out, rerun="off", **kw)
    master = launch.SiteProcess(m_cfg, out / "master", launch.control_socket_of(m_cfg))
    slave = launch.SiteProcess(s_cfg, out / "slave", launch.control_socket_of(s_cfg))
    assert launch.wait_connected([master, slave], 30.0), master.log_text() + slave.log_text()
    return out, master, slave


def _records(folder: Path):
    data, cols, _ = load_records(folder)
    return data, cols


def _trip_checks(out, watchdog_ms, ramp_ms=20.0):
    st = json.loads((out / "master" / "stats.json").read_text())
    assert st["error"] is None
    assert st["safety"]["watchdog_trips"] >= 1
    trip = [e for e in st["safety"]["events"] if e["kind"] == "watchdog_trip"][0]
    data, c = _records(out / "master")
    t = data[:, c["t_ns"]]
    i_trip = int(np.searchsorted(t, trip["t_ns"]))
    late_ms = data[i_trip, c["late_us"]] * 1e-3
    # safe state in the first step whose remote sample is older than the watchdog: within one
    # period of the timeout (plus that step's own scheduling lateness)
    age = data[:, c["remote_age_ms"]]
    assert watchdog_ms < age[i_trip] <= watchdog_ms + PERIOD_MS + late_ms + 1e-6, (age[i_trip], late_ms)
    assert age[i_trip - 1] <= watchdog_ms + 1e-6
    # the remote force at both masters is ramped to exactly zero within the ramp after the trip;
    # a step moves the ramp by at most one period, so a loaded machine's late steps stretch it
    # by their lateness (a stall never steps the force), and by nothing more
    recover = [e["t_ns"] for e in st["safety"]["events"] if e["kind"] == "watchdog_recover" and e["t_ns"] > trip["t_ns"]]
    end = recover[0] if recover else t[-1] + 1
    g = data[:, c["remote_gain"]]
    zero = np.flatnonzero((g == 0.0) & (t >= trip["t_ns"]) & (t < end))
    assert zero.size > 5, zero.size  # steps in the safe window (few when the machine is loaded)
    i_zero = zero[0]
    stretch_ns = np.sum(np.maximum(np.diff(t[i_trip - 1:i_zero + 1]) - PERIOD_MS * 1e6, 0.0))
    assert t[i_zero] - trip["t_ns"] <= (ramp_ms + 2 * PERIOD_MS) * 1e6 + stretch_ns, (t[i_zero] - trip["t_ns"], stretch_ns)
    window = (t >= t[i_zero]) & (t < end)
    for i in range(2):
        assert np.all(data[window, c[f"f_mc_n[{i}]"]] == 0.0)
    # ramped, never stepped
    assert np.all(np.abs(np.diff(g)) <= np.diff(t) * 1e-6 / ramp_ms + 1e-9)
    for i in range(2):
        assert np.all(np.isfinite(data[:, c[f"cmd_n[{i}]"]]))
    return st, recover


def test_slave_frozen_then_resumed_trips_and_recovers(tmp_path):
    out, master, slave = _start(tmp_path, link="tcp", watchdog_ms=100.0)
    try:
        time.sleep(1.0)
        freeze(slave, 0.5)
        time.sleep(1.2)
    finally:
        os.kill(slave.proc.pid, signal.SIGCONT)
        stop_code = cli.main(["stop", "--config", str(out / "master.toml")])  # e-stop by its config
        slave.stop()
        codes = [master.wait(20), slave.wait(20)]
    assert stop_code == 0
    assert codes == [0, 0], master.log_text() + slave.log_text()
    st, recover = _trip_checks(out, 100.0)
    assert st["stop_reason"].startswith("hapbridge stop")
    assert recover, st["safety"]["events"]
    data, c = _records(out / "master")
    t = data[:, c["t_ns"]]
    after = t > recover[0]
    assert data[after, c["remote_gain"]].max() == 1.0  # back to full remote force after the ramp-in


def test_slave_killed_mid_contact_master_goes_safe_and_stops_cleanly_on_sigterm(tmp_path):
    out, master, slave = _start(tmp_path, link="tcp", watchdog_ms=100.0)
    try:
        t_end = time.monotonic() + 8.0  # wait for contact: the slaves' wall force comes back
        while time.monotonic() < t_end:
            st = master.status()
            if st and max(st["remote"]) > 0.15:
                break
            time.sleep(0.05)
        os.kill(slave.proc.pid, signal.SIGKILL)
        time.sleep(0.8)
        os.kill(master.proc.pid, signal.SIGTERM)
        code = master.wait(20)
    finally:
        slave.wait(5)
        if master.proc.poll() is None:
            master.stop()
            master.wait(10)
    assert code == 0, master.log_text()
    st, recover = _trip_checks(out, 100.0)
    assert not recover
    assert st["stop_reason"] == "SIGTERM"
    # it was mid contact: the slaves' wall force came back through the channel just before the kill
    data, c = _records(out / "master")
    trip = [e for e in st["safety"]["events"] if e["kind"] == "watchdog_trip"][0]["t_ns"]
    before = data[:, c["t_ns"]] < trip - 100e6
    assert data[before, c["f_mc_n[0]"]].max() > 0.1  # N (the wall force weighted 0.5 + 0.5)
    assert "Traceback" not in master.log_text()


def test_loss_duplication_reordering_on_the_link(tmp_path):
    faults = {"loss": 0.05, "duplicate": 0.03, "reorder": 0.03, "seed": 11, "direction": "send"}
    out, master, slave = _start(tmp_path, link="tcp", delay_ms=10.0, faults=faults)
    try:
        time.sleep(2.5)
    finally:
        master.stop()
        slave.stop()
        codes = [master.wait(20), slave.wait(20)]
    assert codes == [0, 0]
    sm = json.loads((out / "master" / "stats.json").read_text())
    ss = json.loads((out / "slave" / "stats.json").read_text())
    inj = ss["link"]["link_stats"]
    other = ss["link"]["pings_sent"] + ss["link"]["pings_answered"] + 2  # non-sample frames (+ HELLO, BYE)
    got = sm["link"]
    assert inj["fault_lost"] > 30 and inj["fault_duplicated"] > 20 and inj["fault_reordered"] > 20
    assert inj["fault_lost"] - other <= got["lost"] <= inj["fault_lost"]
    assert inj["fault_duplicated"] - other <= got["duplicates"] <= inj["fault_duplicated"]
    assert inj["fault_reordered"] - 2 * other <= got["reordered"] <= inj["fault_reordered"]
    # bounded, finite forces and a passive channel despite the faults
    for role in ("master", "slave"):
        data, c = _records(out / role)
        for i in range(2):
            cmd = data[:, c[f"cmd_n[{i}]"]]
            assert np.all(np.isfinite(cmd)) and np.abs(cmd).max() <= 10.0
    a, _, _ = audit(out / "master", out / "slave")
    assert a["passive"], a["channel_energy_min_j"]
