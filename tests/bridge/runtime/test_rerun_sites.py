"""Monitoring across sites: the two sites of one session write .rrd files of one
recording (same application and recording id, each site under its own entity root,
one blueprint with a tab per site), on the ``t``, ``step`` and ``time`` timelines;
the offline runners ship a blueprint and the ``step`` timeline too."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from hapbridge.bridge.config import MonitorConfig
from hapbridge.bridge.runtime.rerun_sink import APP_ID, RerunSink, recording_id
from hapbridge.bridge.runtime.rerun_layout import tdpc_blueprint
from hapbridge.bridge.runtime.rerun_feeder import FeederSink
from hapbridge.bridge.runtime.rerun_layout import Constant, RerunLayout, Series

rerun_chunk = pytest.importorskip("rerun.chunk")

COLUMNS = ["t_ns", "late_us", "energy_j", "pos_m[0]", "cmd_n[0]", "fmeas_n[0]", "fsens[0]"]


def _reader(path: Path):
    warnings.simplefilter("ignore")  # a streamed .rrd has no footer ("legacy format")
    return rerun_chunk.RrdReader(str(path))


def _write_site(tmp_path: Path, role: str, session: int, t0_ns: float, n: int = 50, sink_cls=RerunSink) -> Path:
    path = tmp_path / f"{role}.rrd"
    layout = RerunLayout(role, [Series(f"/{role}/port0/{c[:-3]}", c) for c in ("pos_m[0]", "cmd_n[0]")]
                         + [Series(f"/{role}/port0/fmeas_n", "fmeas_n[0]", valid=("fsens[0]", 1.0))],
                         [Constant(f"/{role}/delay_rate/eps", 1.0)],
                         blueprint=lambda: tdpc_blueprint({"master": 1 if role == "master" else 2,
                                                           "slave": 1 if role == "slave" else 2}))
    sink = sink_cls(MonitorConfig(rerun="save"), layout, COLUMNS, path, recording_id=recording_id(session))
    data = np.zeros((n, len(COLUMNS)))
    data[:, 0] = t0_ns + np.arange(n) * 1e6
    data[:, 3] = np.linspace(0.0, 0.01, n)
    data[:, 6] = 1.0
    sink.t0_ns = t0_ns
    sink.log_chunk(data[:20])
    sink.log_chunk(data[20:])
    sink.log_event(0.010, "watchdog_trip", "no fresh sample")
    sink.close()
    return path


def test_the_two_sites_of_a_session_write_one_recording(tmp_path):
    m = _reader(_write_site(tmp_path, "master", 77, 5e9))
    s = _reader(_write_site(tmp_path, "slave", 77, 5.3e9))
    (tmp_path / "other").mkdir()
    other = _reader(_write_site(tmp_path / "other", "slave", 78, 5e9))
    (rec_m,), (rec_s,), (rec_o,) = m.recordings(), s.recordings(), other.recordings()
    assert rec_m.application_id == rec_s.application_id == APP_ID
    assert rec_m.recording_id == rec_s.recording_id == "hapbridge-session-77"
    assert rec_o.recording_id != rec_m.recording_id  # another session is another recording
    entities = {str(c.entity_path) for c in m.stream().to_chunks()} | {str(c.entity_path) for c in s.stream().to_chunks()}
    assert {"/master/port0/pos_m", "/slave/port0/pos_m", "/master/events"} <= entities
    assert len(m.blueprints()) == 1 and len(s.blueprints()) == 1


def test_every_series_is_on_the_time_step_and_wall_clock_timelines(tmp_path):
    chunks = [c for c in _reader(_write_site(tmp_path, "master", 1, 2e9)).stream().to_chunks() if not c.is_static]
    assert chunks
    for c in chunks:
        assert {"t", "step", "time"} <= set(c.timeline_names), (c.entity_path, c.timeline_names)
    pos = [c for c in chunks if str(c.entity_path) == "/master/port0/pos_m"]
    assert sum(c.num_rows for c in pos) == 50
    batch = pos[-1].to_record_batch()
    names = batch.schema.names
    step = batch.column(names.index("step")).to_pylist()
    assert step == list(range(50 - len(step), 50))  # the record row index, across chunks


def test_the_step_of_an_event_is_its_nominal_loop_step(tmp_path):
    chunks = _reader(_write_site(tmp_path, "master", 1, 2e9)).stream().to_chunks()
    (ev,) = [c for c in chunks if str(c.entity_path) == "/master/events"]
    batch = ev.to_record_batch()
    assert batch.column(batch.schema.names.index("step")).to_pylist() == [10]  # 10 ms at 1 kHz


def test_the_blueprint_has_a_tab_per_site_with_the_remote_site_s_ports():
    import rerun.blueprint as rrb

    bp = tdpc_blueprint({"master": 2, "slave": 3})
    assert isinstance(bp.root_container, rrb.Tabs)
    names = [t.name for t in bp.root_container.contents]
    assert names == ["master site", "slave site"]
    master_tab, slave_tab = bp.root_container.contents
    assert len(master_tab.contents) == 2 + 1 and len(slave_tab.contents) == 3 + 1  # ports + the site column


def test_the_offline_tdpc_recording_ships_a_blueprint_and_the_step_timeline(tmp_path):
    from hapbridge import cli

    assert cli.main(["sim", "table3_2_case1", "--out", str(tmp_path), "--duration", "0.2", "--no-figures"]) == 0
    r = _reader(tmp_path / "run.rrd")
    assert len(r.blueprints()) == 1
    chunks = [c for c in r.stream().to_chunks() if not c.is_static]
    assert chunks and all({"t", "step"} <= set(c.timeline_names) for c in chunks)


@pytest.mark.slow
def test_a_demo_s_two_rrd_files_are_one_recording(tmp_path):
    from hapbridge.cli import demo

    demo.main(tmp_path / "d", duration_s=1.0, link="tcp", rerun="save", quiet=True)
    recs = [_reader(tmp_path / "d" / role / "run.rrd").recordings()[0] for role in ("master", "slave")]
    assert recs[0].recording_id == recs[1].recording_id and recs[0].recording_id.startswith("hapbridge-session-")
    assert recs[0].application_id == recs[1].application_id == APP_ID


def _content(path: Path) -> dict:
    """entity -> (rows, the t and step timelines, every component's values) of a recording's
    chunks; the wall-clock timeline is left out (each sink reads the wall clock when it starts)."""
    import pyarrow as pa

    out: dict = {}
    for c in _reader(path).stream().to_chunks():
        batch = c.to_record_batch()
        cols = []
        for name in sorted(batch.schema.names):
            col = batch.column(name)
            if "RowId" in name or name == "time" or pa.types.is_timestamp(col.type):
                continue
            if pa.types.is_duration(col.type):
                col = col.cast(pa.int64())
            cols.append((name, repr(col.to_pylist())))
        out.setdefault(str(c.entity_path), []).append((c.num_rows, c.is_static, tuple(cols)))
    return {k: sorted(v) for k, v in out.items() if k != "/__properties"}  # its start time: a wall clock too


def test_the_rerun_process_writes_what_the_in_process_sink_writes(tmp_path):
    """The daemon's sink (a child process fed through a pipe) and the in-process sink give the
    same recording: the same entities, rows, timelines and values, and the blueprint."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = _write_site(tmp_path / "a", "slave", 9, 3e9)
    b = _write_site(tmp_path / "b", "slave", 9, 3e9, sink_cls=FeederSink)
    ca, cb = _content(a), _content(b)
    assert "/slave/port0/pos_m" in ca and "/slave/events" in ca
    assert ca == cb
    assert len(_reader(b).blueprints()) == 1 and _reader(b).recordings()[0].recording_id == "hapbridge-session-9"
