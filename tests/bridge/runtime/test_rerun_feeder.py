"""rerun in a process of its own (bridge/runtime/rerun_feeder.py): what the site's process
feels when that process dies or hangs (nothing: no call blocks, the chunks it could not take
are counted), what the recording keeps when the site's process is killed (everything the child
had received), and what a bad layout gets (the in-process sink's error, raised in the parent)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from hapbridge.bridge.config import MonitorConfig
from hapbridge.bridge.runtime import rerun_feeder
from hapbridge.bridge.runtime.rerun_feeder import FeederSink
from hapbridge.bridge.runtime.rerun_layout import RerunLayout, Series

rerun_chunk = pytest.importorskip("rerun.chunk")

COLUMNS = ["t_ns", "pos_m[0]"]
LAYOUT = RerunLayout("master", [Series("/master/port0/pos_m", "pos_m[0]")])


def _chunk(k: int, n: int = 500, width: int = 2) -> np.ndarray:
    """Rows of ``t_ns`` and ``pos_m[0]``, and ``width - 2`` more columns nothing draws."""
    data = np.zeros((n, width))
    data[:, 0] = 1e9 + (k * n + np.arange(n)) * 1e6
    data[:, 1] = k
    return data


def _rows(path: Path, entity: str = "/master/port0/pos_m") -> int:
    warnings.simplefilter("ignore")  # a streamed .rrd has no footer
    return sum(c.num_rows for c in rerun_chunk.RrdReader(str(path)).stream().to_chunks()
               if str(c.entity_path) == entity)


def test_a_dead_rerun_process_blocks_nothing_and_its_chunks_are_counted(tmp_path):
    sink = FeederSink(MonitorConfig(rerun="save"), LAYOUT, COLUMNS, tmp_path / "run.rrd")
    sink.t0_ns = 1e9
    sink.log_chunk(_chunk(0))
    time.sleep(0.5)
    sink.proc.kill()
    sink.proc.wait()
    t0 = time.perf_counter()
    for k in range(1, 50):
        sink.log_chunk(_chunk(k))
        sink.log_event(0.1 * k, "watchdog_trip", "x")
    handed_over = time.perf_counter() - t0
    deadline = time.monotonic() + 10.0
    while sink.failed is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert sink.failed is not None and "Pipe" in sink.failed, sink.failed
    assert handed_over < 1.0  # 49 chunks handed over without waiting for anyone
    t0 = time.perf_counter()
    sink.close()
    assert time.perf_counter() - t0 < 5.0
    assert 48 <= sink.skipped <= 49  # all but at most the one the writer was sending when the pipe broke


def test_a_hung_rerun_process_holds_back_at_most_the_backlog(tmp_path):
    sink = FeederSink(MonitorConfig(rerun="save"), LAYOUT, COLUMNS, tmp_path / "run.rrd")
    os.kill(sink.proc.pid, signal.SIGSTOP)
    try:
        t0 = time.perf_counter()
        for k in range(40):  # 0.4 MB each, as an ARC slave's (91 columns): a pipe holds 64 KiB
            sink.log_chunk(_chunk(k, width=100))
        assert time.perf_counter() - t0 < 1.0
        time.sleep(0.3)
        with sink._cond:
            queued = sum(1 for x in sink._queue if x[0] == "chunk")
        assert queued <= rerun_feeder.BACKLOG and sink.skipped >= 40 - rerun_feeder.BACKLOG - 1
    finally:
        os.kill(sink.proc.pid, signal.SIGCONT)
    sink.close()
    assert sink.proc.returncode == 0
    # what was not left out reached the recording
    assert _rows(tmp_path / "run.rrd") == (40 - sink.skipped) * 500


def test_a_rerun_process_that_never_resumes_is_killed_at_close_within_the_timeout(tmp_path, monkeypatch):
    monkeypatch.setattr(rerun_feeder, "CLOSE_TIMEOUT_S", 1.0)
    sink = FeederSink(MonitorConfig(rerun="save"), LAYOUT, COLUMNS, tmp_path / "run.rrd")
    os.kill(sink.proc.pid, signal.SIGSTOP)
    for k in range(10):
        sink.log_chunk(_chunk(k, width=100))
    t0 = time.perf_counter()
    sink.close()
    assert time.perf_counter() - t0 < 4.0
    assert sink.proc.returncode == -signal.SIGKILL and not sink._writer.is_alive()


def test_the_recording_keeps_what_the_child_received_when_the_site_is_killed(tmp_path):
    """kill -9 of the site's process: the child reads to the end of its input and flushes."""
    script = textwrap.dedent(f"""
        import os, signal, time
        import numpy as np
        from pathlib import Path
        from hapbridge.bridge.config import MonitorConfig
        from hapbridge.bridge.runtime.rerun_feeder import FeederSink
        from hapbridge.bridge.runtime.rerun_layout import RerunLayout, Series
        sink = FeederSink(MonitorConfig(rerun="save"), RerunLayout("master", [Series("/master/port0/pos_m", "pos_m[0]")]),
                          ["t_ns", "pos_m[0]"], Path({str(tmp_path / "run.rrd")!r}))
        print(sink.proc.pid, flush=True)
        for k in range(6):  # one chunk at a time, as the monitor hands them over (2 per second)
            d = np.zeros((500, 2)); d[:, 0] = 1e9 + (k * 500 + np.arange(500)) * 1e6
            sink.log_chunk(d)
            t_end = time.monotonic() + 20.0
            while sink.sent <= k and time.monotonic() < t_end:
                time.sleep(0.01)
        os.kill(os.getpid(), signal.SIGKILL)
        """)
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert p.returncode == -signal.SIGKILL, p.stderr
    child = int(p.stdout.split()[0])
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        pytest.fail("the rerun process outlived the site by 20 s")
    assert _rows(tmp_path / "run.rrd") == 6 * 500


def test_a_ctrl_c_to_the_process_group_does_not_end_the_recording(tmp_path):
    sink = FeederSink(MonitorConfig(rerun="save"), LAYOUT, COLUMNS, tmp_path / "run.rrd")
    sink.log_chunk(_chunk(0))
    os.kill(sink.proc.pid, signal.SIGINT)
    os.kill(sink.proc.pid, signal.SIGTERM)
    time.sleep(0.3)
    sink.log_chunk(_chunk(1))
    sink.close()
    assert sink.proc.returncode == 0 and sink.failed is None
    assert _rows(tmp_path / "run.rrd") == 1000


def test_a_layout_naming_an_unrecorded_column_is_refused_in_the_parent(tmp_path):
    bad = RerunLayout("master", [Series("/master/port0/x", "no_such_column")])
    with pytest.raises(ValueError, match="no_such_column"):
        FeederSink(MonitorConfig(rerun="save"), bad, COLUMNS, tmp_path / "run.rrd")


def test_a_layout_that_does_not_pickle_is_a_clear_error_and_leaves_no_process(tmp_path, monkeypatch):
    import threading

    started = []
    real_popen = subprocess.Popen

    def popen(*a, **k):
        started.append(real_popen(*a, **k))
        return started[-1]

    monkeypatch.setattr(rerun_feeder.subprocess, "Popen", popen)
    lock_scene = type("Scene", (), {"hz": 25.0, "lock": threading.Lock()})()  # a lock does not pickle
    bad = RerunLayout("master", [Series("/master/port0/pos_m", "pos_m[0]")], scene=lock_scene)
    with pytest.raises(RuntimeError, match="did not start"):
        FeederSink(MonitorConfig(rerun="save"), bad, COLUMNS, tmp_path / "run.rrd")
    assert len(started) == 1 and started[0].poll() is not None  # killed and reaped
