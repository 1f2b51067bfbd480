"""Live monitoring and records of one site, all off the real-time thread.

The monitor thread wakes every ``batch_ms``: it takes the filled record chunks
from the site's :class:`~hapbridge.bridge.runtime.recorder.Recorder` (returning
them to the pool), appends them to ``records.arrow``
(:mod:`~hapbridge.bridge.runtime.record_file`: streamed, so a crash loses only
the last fraction of a second, and nothing is kept in memory), hands them to
rerun, logs new safety events as text, sends the clock-offset pings and the
periodic HELLO, and every ``refresh_s`` lets the daemon rewrite ``stats.json``.
A write that fails (disk full) stops the records with an event and an error;
monitoring never stops the loop.

rerun runs in a process of its own (:mod:`~hapbridge.bridge.runtime.rerun_feeder`:
its calls, up to ~2 ms each, competed for the loop's GIL): this thread hands each
chunk, after writing it to the records file, to the feeder, which never blocks;
the feeder's backlog is the one place where rerun may fall behind (chunks beyond
it are left out of the rerun recording and counted, never out of the records).
What rerun shows of a site is the monitor's choice,
:func:`~hapbridge.bridge.runtime.rerun_layout.for_site` (from the columns the
channel half names); the sink that draws it is
:class:`~hapbridge.bridge.runtime.rerun_sink.RerunSink`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from hapbridge.bridge.config import MonitorConfig
from hapbridge.bridge.runtime import rerun_layout
from hapbridge.bridge.runtime.rerun_sink import recording_id
from hapbridge.realtime import setup_thread

log = logging.getLogger(__name__)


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
        self.sink = None
        """The rerun feeder (:class:`~hapbridge.bridge.runtime.rerun_feeder.FeederSink`), None when off."""
        self.writer = None
        self.messages: list[str] = []
        self.errors = 0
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
        return self.sink.skipped if self.sink is not None else 0

    def open(self) -> list[str]:
        """Create the records file and the rerun sinks (after the start-up checks)."""
        cfg, site = self.cfg, self.site
        if cfg.record:
            from hapbridge.bridge.runtime.record_file import RecordWriter

            self.writer = RecordWriter(self.out_dir / "records.arrow", site.columns, self.meta)
        if cfg.rerun != "off":
            try:
                from hapbridge.bridge.runtime.rerun_feeder import FeederSink

                self.sink = FeederSink(cfg, rerun_layout.for_site(site), site.columns, self.out_dir / "run.rrd",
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
            chunks = self._record(site.recorder.take())
            sink = self.sink
            if sink is not None:
                if sink.t0_ns == 0.0 and site.t0_ns is not None:
                    sink.t0_ns = float(site.t0_ns)
                for c in chunks:  # the records file has them already; the feeder never blocks
                    sink.log_chunk(c)
                events = site.sup.events
                while self._events_sent < len(events):
                    t, kind, detail = events[self._events_sent]
                    sink.log_event((t - (site.t0_ns or 0)) * 1e-9, kind, detail)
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
        if self.writer is not None:
            self.writer.close()
        if self.sink is not None:
            try:
                self.sink.close()
            except Exception:  # noqa: BLE001
                pass
