"""Live monitoring and records of one site, all off the real-time thread.

The monitor thread wakes every ``batch_ms``: it takes the filled record chunks
from the site's :class:`~hapbridge.bridge.runtime.site.Recorder` (returning them to the
pool), keeps them for ``records.npz``, sends them to rerun in batches
(``send_columns``, ~0.1-1.4 us per sample instead of ~42 us per ``rr.log``,
docs/realtime.md), logs new safety events as text, and sends the clock-offset pings.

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
timing and safety.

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


def blueprint(role: str, n_ports: int):
    """The shipped rerun blueprint of a site."""
    import rerun.blueprint as rrb

    port_views = []
    for i in range(n_ports):
        base = f"/{role}/port{i}"
        port_views.append(rrb.Vertical(*(
            rrb.TimeSeriesView(origin=base, contents=[f"{base}/{c}" for c in cols], name=f"{role} {i}: {name}")
            for name, cols in _PORT_VIEWS[role])))
    site_views = rrb.Vertical(
        rrb.TimeSeriesView(origin=f"/{role}/channel", name="local channel energy / power"),
        rrb.TimeSeriesView(origin=f"/{role}/delay", name="delays (ms)"),
        rrb.TimeSeriesView(origin=f"/{role}/delay_rate", name="delay rate |dT/dt| and eps"),
        rrb.TimeSeriesView(origin=f"/{role}/loop", name="loop lateness (us)"),
        rrb.TimeSeriesView(origin=f"/{role}/safety", name="safety"),
        rrb.TextLogView(origin=f"/{role}/events", name="safety events"),
    )
    return rrb.Blueprint(rrb.Horizontal(*port_views, site_views), collapse_panels=True)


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
    """

    def __init__(self, cfg: MonitorConfig, role: str, n_ports: int, columns: list[str], rrd_path: Path,
                 *, recording_id: str | None = None, eps: float | None = None) -> None:
        import rerun as rr

        self.rr = rr
        self.role = role
        self.col = {c: k for k, c in enumerate(columns)}
        self.n_ports = n_ports
        self.eps = eps
        self.messages: list[str] = []
        self.rec = rr.RecordingStream(f"hapbridge-{role}", recording_id=recording_id)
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
        self.rec.set_sinks(*sinks, default_blueprint=blueprint(role, n_ports))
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
        if data.shape[0] == 0:
            return
        t_s = (data[:, self.col["t_ns"]] - self.t0_ns) * 1e-9
        for entity, c in _SITE_SERIES.items():
            if c in self.col:
                self._send(f"/{self.role}/{entity}", t_s, data[:, self.col[c]])
        if self.eps is not None and "delay_rate" in self.col:
            self._send(f"/{self.role}/delay_rate/eps", t_s[[0, -1]], np.full(2, float(self.eps)))
        for (entity, k) in self._port_series:
            self._send(entity, t_s, data[:, k])
        for (entity, k, kf, valid) in self._port_masked:
            self._send(entity, t_s, data[:, k], data[:, kf] == valid)
        self.samples += data.shape[0]

    def _send(self, entity: str, t_s: np.ndarray, values: np.ndarray, mask: np.ndarray | None = None) -> None:
        ok = np.isfinite(values)
        if mask is not None:
            ok &= mask
        if not ok.any():
            return
        rr = self.rr
        self.rec.send_columns(entity, indexes=[rr.TimeColumn("t", duration=t_s[ok])],
                              columns=rr.Scalars.columns(scalars=values[ok]))

    def log_event(self, t_s: float, kind: str, detail: str) -> None:
        rr = self.rr
        self.rec.set_time("t", duration=float(t_s))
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
    clock : callable
        Monotonic ns clock (ping send times).
    """

    def __init__(self, site, cfg: MonitorConfig, out_dir: Path, *, clock=time.perf_counter_ns) -> None:
        super().__init__(name=f"hapbridge-monitor-{site.role}", daemon=True)
        self.site = site
        self.cfg = cfg
        self.out_dir = out_dir
        self.clock = clock
        self.chunks: list[np.ndarray] = []
        self.stop_event = threading.Event()
        self.sink: RerunSink | None = None
        self.messages: list[str] = []
        self.errors = 0
        self._events_sent = 0
        self.offset_history: list[tuple[int, int, int]] = []  # (t_ns, offset_ns, uncertainty_ns)
        self.drain_windows: deque = deque(maxlen=200_000)
        """(start_ns, end_ns) of every drain: when this thread held the GIL for batch work."""
        if cfg.rerun != "off":
            try:
                self.sink = RerunSink(cfg, site.role, site.n, site.columns, out_dir / "run.rrd",
                                      eps=site.cfg.controller.eps)
                self.messages.extend(self.sink.messages)
            except Exception as exc:  # noqa: BLE001 - monitoring must never stop a run
                self.messages.append(f"rerun monitoring disabled: {type(exc).__name__}: {exc}")
                self.sink = None

    priority = 0
    """SCHED_FIFO priority of this thread (0: normal scheduler)."""

    def run(self) -> None:
        if self.priority > 0:
            setup_thread(self.priority)
        period = self.cfg.batch_ms * 1e-3
        ping_every_ns = int(1e9 / self.cfg.ping_hz)
        next_ping = 0
        while not self.stop_event.wait(min(period, ping_every_ns * 1e-9)):
            now = self.clock()
            if now >= next_ping:
                self.site.ping(now)
                next_ping = now + ping_every_ns
                rx = self.site.receiver
                cs = rx.clock_sync
                if rx.offset_valid and cs is not None:
                    self.offset_history.append((now, rx.offset_ns, int(cs.uncertainty_ns or 0)))
            self.drain()

    def drain(self) -> None:
        """Take the filled chunks and the new events (also called once after the loop)."""
        t_start = self.clock()
        try:
            chunks = self.site.recorder.take()
            self.chunks.extend(chunks)
            if self.sink is not None:
                if self.sink.t0_ns == 0.0 and self.site.t0_ns is not None:
                    self.sink.t0_ns = float(self.site.t0_ns)
                for c in chunks:
                    self.sink.log_chunk(c)
                events = self.site.sup.events
                while self._events_sent < len(events):
                    t, kind, detail = events[self._events_sent]
                    self.sink.log_event((t - (self.site.t0_ns or 0)) * 1e-9, kind, detail)
                    self._events_sent += 1
        except Exception as exc:  # noqa: BLE001 - monitoring must never stop a run
            self.errors += 1
            if self.errors == 1:
                log.error("monitoring failed (the run goes on): %s: %s", type(exc).__name__, exc)
        self.drain_windows.append((t_start, self.clock()))

    def finish(self) -> np.ndarray:
        """Stop the thread, drain what is left, close rerun; return all records (rows x columns)."""
        self.stop_event.set()
        if self.is_alive():
            self.join(timeout=5.0)
        self.drain()
        if self.sink is not None:
            try:
                self.sink.close()
            except Exception:  # noqa: BLE001
                pass
        if self.chunks:
            return np.concatenate(self.chunks, axis=0)
        return np.zeros((0, len(self.site.columns)))


def save_records(path: Path, site, records: np.ndarray, offset_history, extra: dict) -> None:
    """Write the per-step port records of a site (``records.npz``) for the audit.

    Arrays: ``data`` (steps x columns), ``columns`` (names), ``offset`` (rows of
    t_ns, offset_ns = remote - local, uncertainty_ns), scalars ``role``,
    ``dt_s``, ``n_ports``, ``session``, ``t0_ns``, ``records_format``
    (:data:`~hapbridge.bridge.runtime.recorder.RECORDS_FORMAT`).
    """
    from hapbridge.bridge.runtime.recorder import RECORDS_FORMAT

    off = np.array(offset_history, dtype=np.int64).reshape(-1, 3)
    np.savez_compressed(
        path, data=records, columns=np.array(site.columns), offset=off, role=np.array(site.role),
        dt_s=np.array(site.dt_s), n_ports=np.array(site.n), session=np.array(site.cfg.session),
        t0_ns=np.array(site.t0_ns or 0, dtype=np.int64),
        final_offset_ns=np.array(extra.get("offset_ns", 0), dtype=np.int64),
        offset_valid=np.array(bool(extra.get("offset_valid", False))),
        records_format=np.array(RECORDS_FORMAT),
    )
