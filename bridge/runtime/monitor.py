"""Live monitoring and records of one site, all off the real-time thread.

The monitor thread wakes every ``batch_ms``: it takes the filled record chunks
from the site's :class:`~hapbridge.bridge.runtime.recorder.Recorder` (returning
them to the pool), appends them to ``records.arrow``
(:mod:`~hapbridge.bridge.runtime.record_file`: streamed, so a crash loses only
the last fraction of a second, and nothing is kept in memory), hands them to
rerun, logs new safety events as text, sends the
clock-offset pings and the periodic HELLO, and every ``refresh_s`` lets the
daemon rewrite ``stats.json``. A write that fails (disk full) stops the
records with an event and an error; monitoring never stops the loop.

rerun runs in a process of its own (:mod:`~hapbridge.bridge.runtime.rerun_feeder`:
its calls, up to ~2 ms each, competed for the loop's GIL); this thread only pickles
each chunk into a pipe, and :class:`RerunSink` -- the series in batches
(``send_columns``, ~0.1-1.4 us per sample instead of ~42 us per ``rr.log``,
docs/realtime.md) -- is what that process runs.

rerun sinks (``[monitor] rerun``): ``off``; ``save`` (``run.rrd`` in the output
folder); ``spawn`` (a local viewer, plus the file); ``connect`` (a viewer at
``url``, plus the file); ``serve`` (a gRPC server bound to ``bind`` -- 127.0.0.1
unless configured, because rerun's own ``serve_grpc`` binds 0.0.0.0 -- plus the
file). ``spawn`` needs the ``rerun`` viewer binary on PATH and a display: on
Linux without ``DISPLAY``/``WAYLAND_DISPLAY`` it does not try (the viewer would
die after a 6 s wait) and falls back to the file with a message saying so.

What goes to rerun is the channel half's :class:`~hapbridge.bridge.runtime.rerun_layout.RerunLayout`
(``site.half.rerun_layout()``): which record columns go to which entity paths,
reference lines, the 3-D scene (ARC slave) and the shipped blueprint. The sink
treats every channel alike: a series is sent only for the steps where its value
is finite and its validity flag (if any) holds -- a missing value is a gap in the
plot, never a zero; a scene is drawn from the record rows at most ``scene.hz``
frames per second of the ``t`` timeline. TDPC (:mod:`~hapbridge.bridge.runtime.ports`):
every per-port column ``name[i]`` is ``/<role>/port<i>/<name>``; ARC
(:mod:`~hapbridge.bridge.runtime.arc`, docs/arc_bridge.md "Monitoring"):
``/<role>/<group>/<column>``.

Across sites: both sites of one session record under one application id
(:data:`APP_ID`) and one recording id (:func:`recording_id`, from ``session``),
so their two ``.rrd`` files open as one recording in one viewer
(``rerun master/run.rrd slave/run.rrd``), each site's entities under
``/<role>/``, and both ship the same blueprint, one tab per site. Three
timelines: ``t`` (duration since the site's first step, as the records),
``step`` (the site's record row) and ``time`` (wall clock: ``t_ns`` moved onto
``time.time_ns()`` once at start), on which the two sites line up as well as the
two PCs' clocks agree (NTP: a millisecond or so; the audit aligns them exactly,
with the estimated offset).
"""

from __future__ import annotations

import logging
import os
import shutil
import sys
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from hapbridge.bridge.config import MonitorConfig
from hapbridge.bridge.runtime.rerun_layout import RerunLayout
from hapbridge.realtime import setup_thread

log = logging.getLogger(__name__)

APP_ID = "hapbridge"
"""The rerun application id of every site (the recording id tells sessions apart)."""


def recording_id(session: int) -> str:
    """The rerun recording id both sites of ``session`` use."""
    return f"hapbridge-session-{int(session)}"


RERUN_BACKLOG = 4
"""Record chunks (500 steps each) rerun may fall behind the records file before the oldest
are left out of the rerun recording (``loop.rerun_chunks_skipped``): on a starved machine
the live view skips ahead instead of holding the records back."""


def has_display() -> bool:
    """True when a GUI viewer could open a window (always outside Linux)."""
    if not sys.platform.startswith("linux"):
        return True
    return any(os.environ.get(k) for k in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"))


class RerunSink:
    """One site's rerun recording stream with the configured sinks.

    Parameters
    ----------
    cfg : MonitorConfig
    layout : RerunLayout
        What to send (the channel half's ``rerun_layout()``).
    columns : list of str
        Record column names (the site's ``columns``).
    rrd_path : Path
        The .rrd every mode except ``off`` also writes.
    recording_id : str, optional
        :func:`recording_id` of the session (both sites give the same); default a new one.
    period_ns : int
        The loop period (the ``step`` of an event).

    Raises
    ------
    ValueError
        When the layout names a column the site does not record.
    """

    def __init__(self, cfg: MonitorConfig, layout: RerunLayout, columns: list[str], rrd_path: Path,
                 *, recording_id: str | None = None, period_ns: int = 1_000_000) -> None:
        import rerun as rr

        self.rr = rr
        self.role = role = layout.role
        self.col = col = {c: k for k, c in enumerate(columns)}
        missing = sorted({c for s in layout.series for c in (s.column, *(s.valid or ())[:1], s.with_finite)
                          if c is not None and c not in col})
        if missing:
            raise ValueError(f"the rerun layout of the {role} site names columns it does not record: {missing}")
        self.period_ns = int(period_ns)
        self.messages: list[str] = []
        self.wall_minus_mono_ns = time.time_ns() - time.perf_counter_ns()
        """``time.time_ns() - time.perf_counter_ns()`` at start: moves ``t_ns`` onto the wall clock."""
        self.rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
        sinks = [rr.FileSink(str(rrd_path))]
        if cfg.rerun == "spawn":
            if not has_display():
                self.messages.append(f"rerun = \"spawn\" needs a display (DISPLAY / WAYLAND_DISPLAY unset): no viewer "
                                     f"spawned; saving {rrd_path} only (rerun = \"serve\" lets a viewer elsewhere connect)")
            elif shutil.which("rerun") is None:
                self.messages.append(f"rerun = \"spawn\" needs the rerun viewer binary on PATH (pip's rerun-sdk installs "
                                     f"it next to python): no viewer spawned; saving {rrd_path} only")
            else:
                try:
                    self.rec.spawn(connect=False, port=cfg.port)
                    sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{cfg.port}/proxy"))
                except Exception as exc:  # noqa: BLE001 - the viewer failed to start: keep the file
                    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                    self.messages.append(f"rerun viewer could not be spawned ({first}); saving {rrd_path} only")
        elif cfg.rerun == "connect":
            sinks.append(rr.GrpcSink(cfg.url))
        elif cfg.rerun == "serve":
            sinks.append(rr.GrpcServerSink(bind_ip=cfg.bind, port=cfg.port))
            url = f"rerun+http://{cfg.bind}:{cfg.port}/proxy"
            if cfg.bind not in ("127.0.0.1", "localhost", "::1"):
                self.messages.append(f"rerun server bound to {cfg.bind}:{cfg.port}: reachable from other hosts "
                                     f"(monitor.bind; 127.0.0.1 unless configured); open it: hapbridge view {url}")
            else:
                self.messages.append(f"rerun server on {url} (loopback only); open it: hapbridge view {url}")
        self.rec.set_sinks(*sinks, default_blueprint=layout.blueprint() if layout.blueprint is not None else None)
        self.samples = 0
        self._scalars = rr.Scalars.descriptor_scalars()
        self._k_t = col["t_ns"]
        # (entity, column, flag column or -1, flag value, column that must be finite or -1, scale)
        self._series = [(s.entity, col[s.column], col[s.valid[0]] if s.valid else -1, s.valid[1] if s.valid else 0.0,
                         col[s.with_finite] if s.with_finite else -1, float(s.scale)) for s in layout.series]
        self._constants = [(c.entity, float(c.value)) for c in layout.constants if np.isfinite(c.value)]
        self.scene = layout.scene
        self._scene_frame = -np.inf
        if self.scene is not None:
            self.scene.log_static(self.rec)

    def log_chunk(self, data: np.ndarray) -> None:
        """Send one chunk of records (rows = steps): ``send_columns`` per series, the
        reference lines over the chunk, the scene's frames."""
        n = data.shape[0]
        if n == 0:
            return
        t_ns = data[:, self._k_t]
        t_s = (t_ns - self.t0_ns) * 1e-9
        times = (t_s, np.arange(self.samples, self.samples + n, dtype=np.int64),
                 (t_ns + self.wall_minus_mono_ns).astype(np.int64).astype("datetime64[ns]"))
        t_all = None  # one set of time columns for every series without a gap in this chunk
        for entity, k, kf, valid, kn, scale in self._series:
            v = data[:, k]
            ok = np.isfinite(v)
            if kf >= 0:
                ok &= data[:, kf] == valid
            if kn >= 0:
                ok &= np.isfinite(data[:, kn])
            if scale != 1.0:
                v = v * scale
            if ok.all():
                if t_all is None:
                    t_all = self._time_columns(times)
                self._send(entity, t_all, v)
            elif ok.any():
                self._send(entity, self._time_columns(times, ok), v[ok])
        if self._constants:
            ends = self._time_columns(times, [0, -1])
            for entity, value in self._constants:
                self._send(entity, ends, np.full(2, value))
        if self.scene is not None:
            frame = np.floor(t_s * self.scene.hz)
            first = np.empty(n, dtype=bool)   # the first row of every frame period not drawn yet
            first[0] = frame[0] > self._scene_frame
            first[1:] = frame[1:] > frame[:-1]
            self._scene_frame = frame[-1]
            if first.any():
                self.scene.send(self.rec, t_s[first], data[first], self.col, step=times[1][first],
                                wall_ns=times[2][first].astype(np.int64))
        self.samples += n

    def _time_columns(self, times: tuple, rows=None) -> list:
        """The ``t``, ``step`` and ``time`` (wall clock) columns of ``rows`` (all by default)."""
        rr = self.rr
        t_s, step, wall = times if rows is None else (x[rows] for x in times)
        return [rr.TimeColumn("t", duration=t_s), rr.TimeColumn("step", sequence=step),
                rr.TimeColumn("time", timestamp=wall)]

    def _send(self, entity: str, indexes: list, values: np.ndarray) -> None:
        # a ComponentColumn of a ScalarBatch: the same data as Scalars.columns(), half its Python cost
        rr = self.rr
        self.rec.send_columns(entity, indexes=indexes, columns=[rr.ComponentColumn(self._scalars,
                                                                               rr.components.ScalarBatch(values))])

    def log_event(self, t_s: float, kind: str, detail: str) -> None:
        """A safety event at ``t_s`` after the first step (its ``step`` is the nominal one: t / period)."""
        rr = self.rr
        self.rec.set_time("t", duration=float(t_s))
        self.rec.set_time("step", sequence=int(round(t_s * 1e9 / self.period_ns)))
        self.rec.set_time("time", timestamp=np.datetime64(int(self.t0_ns + t_s * 1e9 + self.wall_minus_mono_ns), "ns"))
        level = "WARN" if kind in ("watchdog_trip", "device_fault", "nonfinite_input", "remote_invalid",
                                   "delay_rate", "estop", "sensor_missing") else "INFO"
        self.rec.log(f"/{self.role}/events", rr.TextLog(f"{kind}: {detail}", level=level))

    t0_ns = 0.0
    """Local clock time (ns) of the site's first step: the origin of the ``t`` timeline."""

    def close(self) -> None:
        try:
            self.rec.flush()
        finally:
            self.rec.disconnect()


class Monitor(threading.Thread):
    """The monitor thread of a site (see the module docstring).

    Parameters
    ----------
    site : hapbridge.bridge.runtime.site.Site
    cfg : MonitorConfig
    out_dir : Path
    meta : mapping
        Run metadata stored with the records (role, session, period, ports ...).
    clock : callable
        Monotonic ns clock (ping send times).
    refresh : callable, optional
        Called every ``refresh_s`` on this thread (the daemon rewrites stats.json).
    """

    def __init__(self, site, cfg: MonitorConfig, out_dir: Path, *, meta: dict | None = None,
                 clock=time.perf_counter_ns, refresh=None, refresh_s: float = 2.0, hello_s: float = 1.0) -> None:
        super().__init__(name=f"hapbridge-monitor-{site.role}", daemon=True)
        self.site = site
        self.cfg = cfg
        self.out_dir = out_dir
        self.meta = dict(meta or {})
        self.clock = clock
        self.refresh = refresh
        self.refresh_s = refresh_s
        self.hello_s = hello_s
        self.stop_event = threading.Event()
        self.sink: RerunSink | None = None
        self.writer = None
        self.messages: list[str] = []
        self.errors = 0
        self._skipped_here = 0  # left out of rerun by this thread's backlog rule
        self._rerun_pending: deque = deque()  # written to the records file, not yet sent to rerun
        self.recording_error: str | None = None
        """Why the records stopped being written (disk full ...), None while they are."""
        self._events_sent = 0
        self.drain_windows: deque = deque(maxlen=200_000)
        """(start_ns, end_ns) of every drain: when this thread held the GIL for batch work."""
        # running aggregates of the records (nothing of them is kept in memory)
        self.rows = 0
        self.energy_min_j: float | None = None
        self.abs_max = np.full(len(site.columns), np.nan)
        """The largest finite |value| of each record column so far (NaN: none yet), for the verdict."""
        self.missed_remote = 0
        self._seen_fresh = False
        cols = site.columns
        self._k_energy, self._k_fresh = cols.index("energy_j"), cols.index("fresh_samples")

    priority = 0
    """SCHED_FIFO priority of this thread and of the rerun writer's (0: normal scheduler)."""

    @property
    def rerun_chunks_skipped(self) -> int:
        """Record chunks left out of the rerun recording (never out of the records file)."""
        return self._skipped_here + getattr(self.sink, "skipped", 0)

    def open(self) -> list[str]:
        """Create the records file and the rerun sinks (after the start-up checks)."""
        cfg, site = self.cfg, self.site
        if cfg.record:
            from hapbridge.bridge.runtime.record_file import RecordWriter

            self.writer = RecordWriter(self.out_dir / "records.arrow", site.columns, self.meta)
        if cfg.rerun != "off":
            try:
                from hapbridge.bridge.runtime.rerun_feeder import FeederSink

                self.sink = FeederSink(cfg, site.half.rerun_layout(), site.columns, self.out_dir / "run.rrd",
                                       recording_id=recording_id(site.cfg.session), period_ns=site.cfg.loop.period_ns,
                                       priority=self.priority)
                self.messages.extend(self.sink.messages)
            except Exception as exc:  # noqa: BLE001 - monitoring must never stop a run
                self.messages.append(f"rerun monitoring disabled: {type(exc).__name__}: {exc}")
                self.sink = None
        return self.messages

    def run(self) -> None:
        if self.priority > 0:
            setup_thread(self.priority)
        period = self.cfg.batch_ms * 1e-3
        ping_every_ns = int(1e9 / self.cfg.ping_hz)
        hello_every_ns = int(self.hello_s * 1e9)
        refresh_every_ns = int(self.refresh_s * 1e9)
        now = self.clock()
        next_ping = next_hello = now
        next_refresh = now + refresh_every_ns
        while not self.stop_event.wait(min(period, ping_every_ns * 1e-9)):
            now = self.clock()
            if now >= next_ping:
                self.site.ping(now)
                next_ping = now + ping_every_ns
            if now >= next_hello:
                self.site.hello(now)
                next_hello = now + hello_every_ns
            self.drain()
            if self.refresh is not None and now >= next_refresh:
                next_refresh = now + refresh_every_ns
                try:
                    self.refresh()
                except Exception as exc:  # noqa: BLE001 - a failed refresh must not stop monitoring
                    self.errors += 1
                    log.warning("stats refresh failed: %s: %s", type(exc).__name__, exc)

    def drain(self) -> None:
        """Take the filled chunks: aggregates, records file, rerun; then the new events."""
        t_start = self.clock()
        site = self.site
        try:
            pending = self._rerun_pending
            pending.extend(self._record(site.recorder.take()))
            if self.sink is None:
                pending.clear()
            else:
                if self.sink.t0_ns == 0.0 and site.t0_ns is not None:
                    self.sink.t0_ns = float(site.t0_ns)
                # the records file first: what fills while rerun works is written before the
                # next chunk goes to rerun, so the file trails the loop by about one chunk
                # however slow rerun is; a rerun backlog beyond RERUN_BACKLOG chunks is left
                # out of rerun (counted), never out of the records; at most that many chunks
                # per drain, so events and stats.json still come round
                for _ in range(RERUN_BACKLOG):
                    while len(pending) > RERUN_BACKLOG:
                        pending.popleft()
                        self._skipped_here += 1
                    if not pending:
                        break
                    self.sink.log_chunk(pending.popleft())
                    pending.extend(self._record(site.recorder.take()))
                events = site.sup.events
                while self._events_sent < len(events):
                    t, kind, detail = events[self._events_sent]
                    self.sink.log_event((t - (site.t0_ns or 0)) * 1e-9, kind, detail)
                    self._events_sent += 1
        except Exception as exc:  # noqa: BLE001 - monitoring must never stop a run
            self.errors += 1
            if self.errors == 1:
                log.error("monitoring failed (the run goes on): %s: %s", type(exc).__name__, exc)
        self.drain_windows.append((t_start, self.clock()))

    def _record(self, chunks: list[np.ndarray]) -> list[np.ndarray]:
        """Aggregate ``chunks`` and append them to the records file; returns them."""
        for c in chunks:
            self._aggregate(c)
            if self.writer is not None and self.recording_error is None:
                try:
                    self.writer.write(c)
                except OSError as exc:
                    self._recording_failed(exc)
        return chunks

    def _aggregate(self, c: np.ndarray) -> None:
        self.rows += c.shape[0]
        if c.shape[0]:
            a = np.abs(c)
            a[~np.isfinite(a)] = np.nan
            np.fmax(self.abs_max, np.fmax.reduce(a, axis=0), out=self.abs_max)
        e = c[:, self._k_energy]
        e = e[np.isfinite(e)]
        if e.size:
            m = float(e.min())
            self.energy_min_j = m if self.energy_min_j is None else min(self.energy_min_j, m)
        fresh = c[:, self._k_fresh]
        if not self._seen_fresh:
            first = np.flatnonzero(fresh)
            if not first.size:
                return
            self._seen_fresh = True
            fresh = fresh[first[0]:]
        self.missed_remote += int((fresh == 0).sum())

    def _recording_failed(self, exc: OSError) -> None:
        self.recording_error = f"{exc.strerror or exc} writing {self.out_dir / 'records.arrow'}"
        self.site.sup.event(self.clock(), "recording_failed",
                            f"{self.recording_error}; records stop here, the loop goes on")
        log.error("recording stopped: %s (the loop goes on; the file holds everything written before)",
                  self.recording_error)
        self.writer.close()

    def finish(self) -> None:
        """Stop the thread, drain what is left, close the records file and rerun."""
        self.stop_event.set()
        if self.is_alive():
            self.join(timeout=5.0)
        self.drain()
        for _ in range(len(self._rerun_pending)):  # the loop has stopped: rerun catches up
            if not self._rerun_pending:
                break
            self.drain()
        if self.writer is not None:
            self.writer.close()
        if self.sink is not None:
            try:
                self.sink.close()
            except Exception:  # noqa: BLE001
                pass
