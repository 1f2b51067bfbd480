"""Live monitoring and records of one site, all off the real-time thread.

The monitor thread wakes every ``batch_ms``: it takes the filled record chunks
from the site's :class:`~hapbridge.bridge.runtime.recorder.Recorder` (returning
them to the pool), appends them to ``records.arrow``
(:mod:`~hapbridge.bridge.runtime.record_file`: streamed, so a crash loses only
the last fraction of a second, and nothing is kept in memory), sends them to
rerun in batches (``send_columns``, ~0.1-1.4 us per sample instead of ~42 us per
``rr.log``, docs/realtime.md), logs new safety events as text, sends the
clock-offset pings and the periodic HELLO, and every ``refresh_s`` lets the
daemon rewrite ``stats.json``. A write that fails (disk full) stops the
records with an event and an error; monitoring never stops the loop.

rerun sinks (``[monitor] rerun``): ``off``; ``save`` (``run.rrd`` in the output
folder); ``spawn`` (a local viewer, plus the file); ``connect`` (a viewer at
``url``, plus the file); ``serve`` (a gRPC server bound to ``bind`` -- 127.0.0.1
unless configured, because rerun's own ``serve_grpc`` binds 0.0.0.0 -- plus the
file). ``spawn`` needs the ``rerun`` viewer binary on PATH and a display: on
Linux without ``DISPLAY``/``WAYLAND_DISPLAY`` it does not try (the viewer would
die after a 6 s wait) and falls back to the file with a message saying so.

A shipped blueprint lays out per-port positions, forces (with the measured
contact force where a sensor is attached), PO and dissipation, local channel
energy, delays and the measured delay rate ``|dT/dt|`` against ``eps``, loop
timing and safety -- one tab per site, the same blueprint from both sites.

Across sites: both sites of one session record under one application id
(:data:`APP_ID`) and one recording id (:func:`recording_id`, from ``session``),
so their two ``.rrd`` files open as one recording in one viewer
(``rerun master/run.rrd slave/run.rrd``), each site's entities under
``/<role>/``. Three timelines: ``t`` (duration since the site's first step, as
the records), ``step`` (the site's loop step index) and ``time`` (wall clock:
``t_ns`` moved onto ``time.time_ns()`` once at start), on which the two sites
line up as well as the two PCs' clocks agree (NTP: a millisecond or so; the
audit aligns them exactly, with the estimated offset).

Per port every record column ``name[i]`` is the entity ``/<role>/port<i>/<name>``
(units in the name). The measured contact force (``/<role>/port<i>/fmeas_n``) is
sent only for steps whose sensor flag is valid: a missing sensor value is a gap
in the plot, never a zero; ``/<role>/port<i>/fsens`` shows the flag (1 valid,
0 none, -1 missing).
"""

from __future__ import annotations

import os
import shutil
import sys
import logging
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from hapbridge.bridge.config import MonitorConfig
from hapbridge.realtime import setup_thread

log = logging.getLogger(__name__)

APP_ID = "hapbridge"
"""The rerun application id of every site (the recording id tells sessions apart)."""
TIMELINE = "t"


def recording_id(session: int) -> str:
    """The rerun recording id both sites of ``session`` use."""
    return f"hapbridge-session-{int(session)}"

# entity path (under /<role>/) -> record column
_SITE_SERIES = {
    "channel/power_w": "power_w",
    "channel/energy_local_j": "energy_j",
    "delay/network_ms": "delay_net_ms",
    "delay/emulated_ms": "delay_emul_ms",
    "delay/total_ms": "delay_total_ms",
    "delay_rate/abs_dT_dt": "delay_rate",
    "loop/late_us": "late_us",
    "safety/remote_gain": "remote_gain",
    "safety/safe": "safe",
}
# per port the entity is /<role>/port<i>/<column name>; these are sent only where the
# flag column says the value is valid (column -> (flag column, valid flag value))
_PORT_MASKED = {"fmeas_n": ("fsens", 1.0)}
# what the shipped blueprint shows per port, by role: (view name, columns)
_PORT_VIEWS = {
    "master": (("motion", ("pos_m", "vel_m_s")), ("forces", ("cmd_n", "f_m_n", "f_mc_n", "fmeas_n")),
               ("PO / PC", ("pobs_w", "diss_j", "pc_active"))),
    "slave": (("motion", ("pos_m", "vel_m_s", "v_sc_m_s", "v_pc_m_s")), ("forces", ("cmd_n", "f_s_n", "fmeas_n")),
              ("PO / PC", ("pobs_w", "diss_j", "pc_active"))),
}


def has_display() -> bool:
    """True when a GUI viewer could open a window (always outside Linux)."""
    if not sys.platform.startswith("linux"):
        return True
    return any(os.environ.get(k) for k in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"))


def blueprint(ports: dict[str, int]):
    """The shipped rerun blueprint: one tab per site, ``ports`` = ``{role: number of ports}``."""
    import rerun.blueprint as rrb

    tabs = []
    for role, n_ports in ports.items():
        port_views = []
        for i in range(n_ports):
            base = f"/{role}/port{i}"
            port_views.append(rrb.Vertical(*(
                rrb.TimeSeriesView(origin=base, contents=[f"{base}/{c}" for c in cols], name=f"{role} {i}: {name}")
                for name, cols in _PORT_VIEWS[role])))
        site_views = rrb.Vertical(
            rrb.TimeSeriesView(origin=f"/{role}/channel", name=f"{role}: local channel energy / power"),
            rrb.TimeSeriesView(origin=f"/{role}/delay", name=f"{role}: delays (ms)"),
            rrb.TimeSeriesView(origin=f"/{role}/delay_rate", name=f"{role}: delay rate |dT/dt| and eps"),
            rrb.TimeSeriesView(origin=f"/{role}/loop", name=f"{role}: loop lateness (us)"),
            rrb.TimeSeriesView(origin=f"/{role}/safety", name=f"{role}: safety"),
            rrb.TextLogView(origin=f"/{role}/events", name=f"{role}: safety events"),
        )
        tabs.append(rrb.Horizontal(*port_views, site_views, name=f"{role} site"))
    return rrb.Blueprint(rrb.Tabs(*tabs), rrb.TimePanel(timeline=TIMELINE), collapse_panels=True)


class RerunSink:
    """One site's rerun recording stream with the configured sinks.

    Parameters
    ----------
    cfg : MonitorConfig
    role : str
    n_ports : int
    columns : list of str
        Record column names (see :func:`hapbridge.bridge.runtime.recorder.record_columns`).
    rrd_path : Path
        The .rrd every mode except ``off`` also writes.
    recording_id : str, optional
        :func:`recording_id` of the session (both sites give the same); default a new one.
    eps : float, optional
        Drawn beside the measured delay rate.
    n_remote_ports : int
        The other site's ports, for its tab of the blueprint.
    period_ns : int
        The loop period (the ``step`` of an event).
    """

    def __init__(self, cfg: MonitorConfig, role: str, n_ports: int, columns: list[str], rrd_path: Path,
                 *, recording_id: str | None = None, eps: float | None = None, n_remote_ports: int = 0,
                 period_ns: int = 1_000_000) -> None:
        import rerun as rr

        self.rr = rr
        self.role = role
        self.col = {c: k for k, c in enumerate(columns)}
        self.n_ports = n_ports
        self.eps = eps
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
            if cfg.bind not in ("127.0.0.1", "localhost", "::1"):
                self.messages.append(f"rerun server bound to {cfg.bind}:{cfg.port}: reachable from other hosts")
            else:
                self.messages.append(f"rerun server on rerun+http://{cfg.bind}:{cfg.port}/proxy")
        other = "slave" if role == "master" else "master"
        ports = {"master": n_ports, "slave": n_remote_ports} if role == "master" else \
            {"master": n_remote_ports, "slave": n_ports}
        if not ports[other]:
            del ports[other]
        self.rec.set_sinks(*sinks, default_blueprint=blueprint(ports))
        self.samples = 0
        # per-port series: every column named "<name>[<i>]" goes to /<role>/port<i>/<name>
        self._port_series, self._port_masked = [], []
        for c, k in self.col.items():
            if "[" not in c:
                continue
            name, i = c[:-1].split("[")
            entity = f"/{role}/port{i}/{name}"
            if name in _PORT_MASKED:
                flag, valid = _PORT_MASKED[name]
                self._port_masked.append((entity, k, self.col[f"{flag}[{i}]"], valid))
            else:
                self._port_series.append((entity, k))

    def log_chunk(self, data: np.ndarray) -> None:
        """Send one chunk of records (rows = steps) with ``send_columns``."""
        n = data.shape[0]
        if n == 0:
            return
        t_ns = data[:, self.col["t_ns"]]
        times = ((t_ns - self.t0_ns) * 1e-9, np.arange(self.samples, self.samples + n, dtype=np.int64),
                 (t_ns + self.wall_minus_mono_ns).astype(np.int64).astype("datetime64[ns]"))
        for entity, c in _SITE_SERIES.items():
            if c in self.col:
                self._send(f"/{self.role}/{entity}", times, data[:, self.col[c]])
        if self.eps is not None and "delay_rate" in self.col:
            ends = tuple(t[[0, -1]] for t in times)
            self._send(f"/{self.role}/delay_rate/eps", ends, np.full(2, float(self.eps)))
        for (entity, k) in self._port_series:
            self._send(entity, times, data[:, k])
        for (entity, k, kf, valid) in self._port_masked:
            self._send(entity, times, data[:, k], data[:, kf] == valid)
        self.samples += n

    def _send(self, entity: str, times: tuple, values: np.ndarray, mask: np.ndarray | None = None) -> None:
        """``values`` on the three timelines ``times`` = (t_s, step, wall datetime64); non-finite
        and masked-out samples are gaps, never sent."""
        ok = np.isfinite(values)
        if mask is not None:
            ok &= mask
        if not ok.any():
            return
        rr = self.rr
        t_s, step, wall = times
        self.rec.send_columns(entity, indexes=[rr.TimeColumn(TIMELINE, duration=t_s[ok]),
                                               rr.TimeColumn("step", sequence=step[ok]),
                                               rr.TimeColumn("time", timestamp=wall[ok])],
                              columns=rr.Scalars.columns(scalars=values[ok]))

    def log_event(self, t_s: float, kind: str, detail: str) -> None:
        """A safety event at ``t_s`` after the first step (its ``step`` is the nominal one: t / period)."""
        rr = self.rr
        self.rec.set_time(TIMELINE, duration=float(t_s))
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
        self.recording_error: str | None = None
        """Why the records stopped being written (disk full ...), None while they are."""
        self._events_sent = 0
        self.drain_windows: deque = deque(maxlen=200_000)
        """(start_ns, end_ns) of every drain: when this thread held the GIL for batch work."""
        # running aggregates of the records (nothing of them is kept in memory)
        self.rows = 0
        self.energy_min_j: float | None = None
        self.missed_remote = 0
        self._seen_fresh = False
        cols = site.columns
        self._k_energy, self._k_fresh = cols.index("energy_j"), cols.index("fresh_samples")

    priority = 0
    """SCHED_FIFO priority of this thread (0: normal scheduler)."""

    def open(self) -> list[str]:
        """Create the records file and the rerun sinks (after the start-up checks)."""
        cfg, site = self.cfg, self.site
        if cfg.record:
            from hapbridge.bridge.runtime.record_file import RecordWriter

            self.writer = RecordWriter(self.out_dir / "records.arrow", site.columns, self.meta)
        if cfg.rerun != "off":
            try:
                self.sink = RerunSink(cfg, site.role, site.n, site.columns, self.out_dir / "run.rrd",
                                      recording_id=recording_id(site.cfg.session), eps=site.cfg.controller.eps,
                                      n_remote_ports=site.cfg.n_remote, period_ns=site.cfg.loop.period_ns)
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
            chunks = site.recorder.take()
            for c in chunks:
                self._aggregate(c)
                if self.writer is not None and self.recording_error is None:
                    try:
                        self.writer.write(c)
                    except OSError as exc:
                        self._recording_failed(exc)
            if self.sink is not None:
                if self.sink.t0_ns == 0.0 and site.t0_ns is not None:
                    self.sink.t0_ns = float(site.t0_ns)
                for c in chunks:
                    self.sink.log_chunk(c)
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

    def _aggregate(self, c: np.ndarray) -> None:
        self.rows += c.shape[0]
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
