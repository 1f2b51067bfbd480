"""The rerun recording stream of one site: the series in batches, the events, the scene.

:class:`RerunSink` is what the rerun process of a site runs
(:mod:`~hapbridge.bridge.runtime.rerun_feeder`: the site's own process never
calls into rerun): it sends each record chunk as the site's
:class:`~hapbridge.bridge.runtime.rerun_layout.RerunLayout` says, the series in
batches (``send_columns``, ~0.1-1.4 us per sample instead of ~42 us per
``rr.log``, docs/realtime.md), and treats every channel alike: a series is sent
only for the steps where its value is finite and its validity flag (if any)
holds -- a missing value is a gap in the plot, never a zero; a scene is drawn
from the record rows at most ``scene.hz`` frames per second of the ``t``
timeline.

rerun sinks (``[monitor] rerun``): ``off``; ``save`` (``run.rrd`` in the output
folder); ``spawn`` (a local viewer, plus the file); ``connect`` (a viewer at
``url``, plus the file); ``serve`` (a gRPC server bound to ``bind`` -- 127.0.0.1
unless configured, because rerun's own ``serve_grpc`` binds 0.0.0.0 -- plus the
file). ``spawn`` needs the ``rerun`` viewer binary on PATH and a display: on
Linux without ``DISPLAY``/``WAYLAND_DISPLAY`` it does not try (the viewer would
die after a 6 s wait) and falls back to the file with a message saying so.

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

import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from hapbridge.bridge.config import MonitorConfig
from hapbridge.bridge.runtime.rerun_layout import RerunLayout

APP_ID = "hapbridge"
"""The rerun application id of every site (the recording id tells sessions apart)."""


def recording_id(session: int) -> str:
    """The rerun recording id both sites of ``session`` use."""
    return f"hapbridge-session-{int(session)}"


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
        What to send (:func:`~hapbridge.bridge.runtime.rerun_layout.for_site` of the site).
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
        level = "WARN" if kind in ("watchdog_trip", "device_fault", "nonfinite_input", "nonfinite_command", "remote_invalid",
                                   "delay_rate", "estop", "sensor_missing") else "INFO"
        self.rec.log(f"/{self.role}/events", rr.TextLog(f"{kind}: {detail}", level=level))

    t0_ns = 0.0
    """Local clock time (ns) of the site's first step: the origin of the ``t`` timeline."""

    def close(self) -> None:
        try:
            self.rec.flush()
        finally:
            self.rec.disconnect()
