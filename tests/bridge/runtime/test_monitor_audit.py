"""Records, rerun output (off the loop) and the two-site audit."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from hapbridge.analysis.records import load_records
from hapbridge.bridge.config import MonitorConfig
from hapbridge.bridge.runtime.monitor import Monitor
from hapbridge.bridge.runtime.rerun_sink import RerunSink
from hapbridge.bridge.runtime.rerun_layout import RerunLayout

from .harness import delayed_pair

MS = 1_000_000


def _run_pair(steps=1500):
    p = delayed_pair()
    p.step(steps)
    return p


def _monitor(site, cfg, out: Path) -> Monitor:
    mon = Monitor(site, cfg, out, meta=site.meta())
    mon.open()
    return mon


def test_monitor_writes_an_rrd_with_every_series(tmp_path):
    import rerun.chunk

    p = _run_pair(steps=10)  # a site; the monitor reads its recorder
    site = p.master
    mon = _monitor(site, MonitorConfig(rerun="save", batch_ms=50.0), tmp_path)
    for k in range(1200):
        site.step(p.clock(), 0)
        p.clock.advance_ns(MS)
        if k % 400 == 0:
            mon.drain()
    site.recorder.flush_partial()
    mon.finish()
    rows, _, meta = load_records(tmp_path)  # streamed to records.arrow as it went
    assert rows.shape[0] >= 1200 and site.recorder.dropped_rows == 0 and meta["role"] == "master"
    chunks = rerun.chunk.RrdReader(str(tmp_path / "run.rrd")).stream().to_chunks()
    paths = {str(c.entity_path) for c in chunks}
    for want in ("/master/port0/pos_m", "/master/port1/pobs_w", "/master/channel/energy_local_j",
                 "/master/delay/total_ms", "/master/loop/late_us", "/master/safety/remote_gain"):
        assert want in paths, sorted(paths)


def test_a_stalled_rerun_never_holds_the_records_back(tmp_path):
    """The site's rerun process stopped (SIGSTOP: it takes nothing): every drain still writes
    every filled chunk to records.arrow, the feeder's backlog -- the one place where rerun may
    fall behind -- keeps at most its BACKLOG chunks and counts the rest as skipped (in
    ``loop.rerun_chunks_skipped``), and nothing is lost from the records."""
    import os
    import signal

    from hapbridge.bridge.runtime import rerun_feeder
    from hapbridge.bridge.runtime.recorder import CHUNK_STEPS

    p = _run_pair(steps=10)
    site = p.master
    mon = _monitor(site, MonitorConfig(rerun="save", batch_ms=50.0), tmp_path)
    os.kill(mon.sink.proc.pid, signal.SIGSTOP)
    try:
        for _ in range(12):
            for _ in range(CHUNK_STEPS):
                site.step(p.clock(), 0)
                p.clock.advance_ns(MS)
            mon.drain()
            assert mon.writer.rows == site.steps // CHUNK_STEPS * CHUNK_STEPS     # the file kept up
        assert rerun_feeder.BACKLOG - 1 <= 12 - mon.rerun_chunks_skipped <= rerun_feeder.BACKLOG + 1
    finally:
        os.kill(mon.sink.proc.pid, signal.SIGCONT)
    site.recorder.flush_partial()
    mon.finish()
    rows, _, _ = load_records(tmp_path)
    assert rows.shape[0] == site.steps and site.recorder.dropped_rows == 0


def _listening(port: int) -> set[str]:
    addrs = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        ip_hex, port_hex = local.split(":")
        if int(port_hex, 16) == port and state == "0A":
            addrs.add(socket.inet_ntoa(bytes.fromhex(ip_hex)[::-1]))
    return addrs


def test_serve_binds_loopback_unless_configured(tmp_path):
    if not Path("/proc/net/tcp").exists():
        pytest.skip("no /proc/net/tcp to inspect listening sockets")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    sink = RerunSink(MonitorConfig(rerun="serve", port=port), RerunLayout("master"), ["t_ns"], tmp_path / "run.rrd")
    try:
        import time

        for _ in range(50):
            if _listening(port):
                break
            time.sleep(0.05)
        assert _listening(port) == {"127.0.0.1"}
    finally:
        sink.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _entities(rrd: Path) -> set[str]:
    import warnings

    import rerun.chunk

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a streamed .rrd has no footer ("legacy format")
        return {str(c.entity_path) for c in rerun.chunk.RrdReader(str(rrd)).stream().to_chunks()}


def _step_with_monitor(p, site, mon, steps=1200):
    for k in range(steps):
        site.step(p.clock(), 0)
        p.clock.advance_ns(MS)
        if k % 400 == 0:
            mon.drain()
    site.recorder.flush_partial()
    mon.finish()
    return load_records(mon.out_dir)[0]


def test_connect_mode_streams_to_a_real_grpc_server(tmp_path):
    """A real rerun gRPC server (the rerun CLI in a subprocess, bound to 127.0.0.1,
    saving what it receives): the monitor's data must arrive there."""
    import signal
    import subprocess
    import time

    import rerun_cli

    binary = Path(rerun_cli.__file__).parent / "rerun"
    assert binary.is_file(), binary  # shipped with rerun-sdk
    port = _free_port()
    received = tmp_path / "received.rrd"
    server = subprocess.Popen([str(binary), "--bind", "127.0.0.1", "--port", str(port), "--save", str(received)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 20.0
        while "127.0.0.1" not in _listening(port):
            assert server.poll() is None, server.stderr.read().decode()
            assert time.monotonic() < deadline, "rerun server did not listen"
            time.sleep(0.05)
        p = _run_pair(steps=10)
        site = p.master
        (tmp_path / "site").mkdir()
        mon = _monitor(site, MonitorConfig(rerun="connect", url=f"rerun+http://127.0.0.1:{port}/proxy", batch_ms=50.0),
                       tmp_path / "site")
        assert mon.sink is not None, mon.messages
        rows = _step_with_monitor(p, site, mon)
        assert rows.shape[0] >= 1200 and mon.errors == 0 and mon.sink is not None
        want = {"/master/port0/pos_m", "/master/port1/pobs_w", "/master/channel/energy_local_j",
                "/master/port0/fsens"}
        got: set[str] = set()
        while time.monotonic() < deadline:
            try:
                got = _entities(received)
            except Exception:  # noqa: BLE001 - the server may be mid-write
                got = set()
            if want <= got:
                break
            time.sleep(0.2)
        assert want <= got, sorted(got)
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(5.0)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait(5.0)


def test_spawn_without_a_display_says_so_and_keeps_the_file(tmp_path, monkeypatch):
    for k in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(k, raising=False)
    p = _run_pair(steps=10)
    site = p.master
    mon = _monitor(site, MonitorConfig(rerun="spawn", port=_free_port(), batch_ms=50.0), tmp_path)
    assert any("needs a display" in m and "run.rrd" in m for m in mon.messages), mon.messages
    _step_with_monitor(p, site, mon, steps=600)
    assert "/master/port0/pos_m" in _entities(tmp_path / "run.rrd")


def test_spawn_without_the_viewer_binary_says_so(tmp_path, monkeypatch):
    monkeypatch.setenv("DISPLAY", ":99")
    empty = tmp_path / "empty-bin"
    empty.mkdir()
    monkeypatch.setenv("PATH", str(empty))
    sink = RerunSink(MonitorConfig(rerun="spawn", port=_free_port()), RerunLayout("master"), ["t_ns"],
                     tmp_path / "run.rrd")
    try:
        assert any("needs the rerun viewer binary" in m for m in sink.messages), sink.messages
    finally:
        sink.close()
