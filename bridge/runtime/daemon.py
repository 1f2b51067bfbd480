"""One site's daemon (``hapbridge run --config SITE.toml``).

A :class:`Daemon` goes through one lifecycle, each phase a method:

1. :meth:`~Daemon.build` -- the start-up checks first (:mod:`hapbridge.bridge.preflight`:
   the output folder writable, the control socket free, the listening ports
   free), so a daemon that cannot run creates no file and opens no device;
   then every device from the registry (no device is special-cased), the link,
   the site (devices, channel half, supervisor, receiver), the monitor and the
   control socket; a bad value is a :class:`~hapbridge.errors.ConfigError`;
2. :meth:`~Daemon.open_devices` -- configured (talking, no forces), so a missing
   library or an unplugged device is reported at once;
3. :meth:`~Daemon.connect` -- open the link, then the records file and rerun,
   and wait up to ``loop.wait_peer_s`` for the peer (the loop starts in the
   safe state either way);
4. :meth:`~Daemon.run` -- run the 1 kHz loop on its own thread (SCHED_FIFO
   and CPU affinity where permitted; the devices are activated on that thread
   right before its first step) until the
   duration, a signal, ``hapbridge stop`` or a safety rule ends it: every
   force is ramped out over ``safety.ramp_ms`` first (the loop keeps stepping
   while it does);
5. :meth:`~Daemon.stop` -- zero forces, goodbye to the peer, devices closed,
   the sender drained, the link closed;
6. :meth:`~Daemon.flush` -- the last records, ``stats.json`` (written
   atomically; the monitor rewrites it every 2 s during the run, so a killed
   daemon leaves a recent one) and ``timing.npz``;
7. :meth:`~Daemon.report` -- the summary line.

The records are streamed to ``records.arrow`` during the run (bounded memory;
after a ``kill -9`` everything up to the last half second or so is readable
and ``hapbridge audit`` runs on it). A disk that fills up stops the records
with an event; the loop goes on safely, and the run ends with exit status 6
and a message saying what was lost.

Threads: the loop thread (:meth:`hapbridge.bridge.runtime.site.Site.step`
each period); the link's receive thread(s) (decode, answer pings:
``Receiver.on_frame``); the sender thread draining the bounded outbox into
``link.send``; the monitor thread (records, rerun batches, clock pings); the
control-socket thread (``hapbridge stop``).

Signal handlers: :func:`main` installs its SIGINT/SIGTERM handlers first,
before any device is built or opened, and puts the previous handlers back
last, after every device is closed (LIFO). A driver that installs its own
handler only when none is set (the Omni driver's SIGTERM cleanup) so leaves
the daemon's alone, and one that installs and restores its own around
open/close restores the daemon's. The daemon's handler chains: after asking
for a clean stop it calls the previous handler when that was a Python function
other than Python's default SIGINT handler (which would raise
KeyboardInterrupt in the middle of the shutdown).
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
import time

import numpy as np

from hapbridge.bridge import preflight
from hapbridge.bridge.config import SiteConfig, check_controller_weights, make_delay_profile
from hapbridge.bridge.net.clock_sync import ClockOffsetEstimator
from hapbridge.bridge.net.links import make_link, psk_of
from hapbridge.bridge.runtime.control_socket import ControlServer
from hapbridge.bridge.runtime.monitor import Monitor
from hapbridge.bridge.runtime.notify import Notifier
from hapbridge.bridge.runtime.rt_loop import LoopStats, RtLoop
from hapbridge.bridge.runtime.sender import Outbox, Sender
from hapbridge.bridge.runtime.site import Site
from hapbridge.bridge.runtime.site_log import SiteLog
from hapbridge.bridge.runtime.stats import site_stats
from hapbridge.drivers import registry
from hapbridge.errors import ConfigError, DeviceError, HapbridgeError, OutputError, SafetyError
from hapbridge.outputs import write_json
from hapbridge.realtime import GcWatch, freeze_gc, setup_thread

log = logging.getLogger(__name__)

SWITCH_INTERVAL_S = 1e-4
"""A thread waiting for the GIL gets it after at most this long (CPython's default is
5 ms, which would make the loop thread late by up to 5 ms whenever the monitor or a
link thread holds it)."""


class Daemon:
    """One site's daemon (see the module docstring).

    Parameters
    ----------
    cfg : SiteConfig
    stop_event : threading.Event, optional
        Set it (from any thread) to stop the run.
    notifier : Notifier, optional
        systemd notifications (:mod:`~hapbridge.bridge.runtime.notify`); default from
        ``NOTIFY_SOCKET``, which does nothing outside a service.
    """

    def __init__(self, cfg: SiteConfig, *, stop_event: threading.Event | None = None,
                 notifier: Notifier | None = None) -> None:
        self.cfg = cfg
        self.notifier = notifier if notifier is not None else Notifier.from_environ()
        self.stop_event = stop_event if stop_event is not None else threading.Event()
        """Set to ask for a stop (any thread); the loop ramps the forces out, then ends."""
        self.loop_stop = threading.Event()
        """Set when the loop must end now (the ramp is done, or the loop failed)."""
        self.stop_reason = "duration"
        self.warnings: list[str] = []
        self.devices: list = []
        self.site: Site | None = None
        self.link = None
        self.sender: Sender | None = None
        self.monitor: Monitor | None = None
        self.control: ControlServer | None = None
        self.site_log: SiteLog | None = None
        self.loop: RtLoop | None = None
        self.loop_thread: threading.Thread | None = None
        self.loop_stats: LoopStats | None = None
        self.loop_error: BaseException | None = None
        self.realtime: list = []
        self.link_stats: dict = {}
        self._shutdown_started_ns: int | None = None
        self.stats: dict | None = None
        self.gc_watch = GcWatch()
        self.t_start_ns = time.perf_counter_ns()
        self._deadline_ns = 0
        self._t_loop0_ns = 0

    def request_stop(self, why: str) -> None:
        """Ask the run to end (any thread); the first reason given is kept."""
        if not self.stop_event.is_set():
            self.stop_reason = why
        self.stop_event.set()

    # --- 1. build -----------------------------------------------------------------------

    def build(self) -> None:
        """Check, then build (and so validate) everything; nothing is opened yet."""
        cfg = self.cfg
        preflight.check_site(cfg)
        if cfg.channel == "tdpc":
            self.warnings += check_controller_weights(cfg.controller, cfg.role)
        profile = None
        if cfg.delay is not None:
            profile = make_delay_profile(cfg.delay, key="delay")
            if cfg.channel == "tdpc" and profile.max_rate() > cfg.controller.eps:
                msg = (f"emulated delay rate bound {profile.max_rate():.3g} exceeds controller.eps = "
                       f"{cfg.controller.eps} (the varying-delay observers need eps >= |dT/dt|)")
                if cfg.safety.on_delay_rate == "refuse":
                    raise ConfigError("controller.eps", cfg.controller.eps, msg)
                self.warnings.append(msg)
        for i, d in enumerate(cfg.devices):
            try:
                self.devices.append(registry.create(d.type, d.options))
            except ConfigError as exc:
                raise ConfigError(f"devices[{i}].options ({d.name})", exc.value, f"{exc.key}: {exc.rule}") from None
        link_cfg = {"session_id": cfg.session, **cfg.link}
        self.link = make_link(link_cfg, role=cfg.role)
        outbox = Outbox()
        self.site = Site(cfg, self.devices, outbox, delay_profile=profile, clock_sync=ClockOffsetEstimator(),
                         key=psk_of(cfg.link))
        self.link.set_handler(self.site.receiver.on_frame)
        self.link.set_handshake(self._hello_bytes, self.site.receiver.check_hello)
        self.site.receiver.where = self.link.where
        self.site_log = SiteLog(self.site, self.link)
        cfg.out_dir.mkdir(parents=True, exist_ok=True)
        self.control = ControlServer(cfg.control_socket, self.request_stop, self.status)
        self.monitor = Monitor(self.site, cfg.monitor, cfg.out_dir, meta=self.site.meta(), refresh=self._refresh)
        # With SCHED_FIFO for the loop, the threads it shares the GIL with get a lower
        # FIFO priority too: a normal thread holding the GIL while preempted by other
        # processes would otherwise make the loop wait (priority inversion).
        helper = max(1, cfg.loop.priority - 10) if cfg.loop.priority > 0 else 0
        self.monitor.priority = helper
        if helper:
            self.site.receiver.on_link_thread = lambda: setup_thread(helper)
        self.sender = Sender(outbox, self.link, helper)

    def _hello_bytes(self, peer_boot: int | None = None) -> bytes:
        """This site's HELLO, for the link's handshake (naming ``peer_boot`` when given)."""
        return self.site.hello_bytes(time.perf_counter_ns(), peer_boot=peer_boot)

    def status(self) -> dict:
        """What ``hapbridge status`` shows: the peer sentence (paired with whom, or why not)
        is the one the site's log says (:meth:`SiteLog.story`)."""
        site, sup = self.site, self.site.sup
        rx = site.receiver
        return {"role": self.cfg.role, "peer": self.site_log.story()[1], "paired": rx.paired,
                "steps": site.steps, "safe": sup.safe, "watchdog_trips": sup.watchdog_trips,
                "connected": self.link.connected(), "session": self.cfg.session, "boot": f"{site.boot:08x}",
                "peer_boot": f"{rx.peer_boot:08x}" if rx.peer_boot is not None else None,
                "refused": {k: v for k, v in rx.refused.items() if v}, "remote": list(rx.values),
                "local_energy_j": site.energy_j}

    # --- 2. open devices ----------------------------------------------------------------

    def open_devices(self) -> None:
        """Open every device (configured: it talks, forces are not applied)."""
        for dev in self.devices:
            dev.open()

    # --- 3. connect ---------------------------------------------------------------------

    def connect(self) -> None:
        """Start the control socket, open the link and wait for the peer."""
        cfg = self.cfg
        self.control.start()
        self.link.open()
        self.warnings += self.monitor.open()  # the records file and rerun, once the link could open
        self._refresh()  # a complete stats.json from the start: a crash or a full disk never leaves none
        self.sender.start()
        self.monitor.start()
        self.site_log.start()
        self.notifier.ready(self)  # READY=1: devices open and configured; the watchdog thread starts
        t_wait = time.monotonic() + cfg.loop.wait_peer_s
        while not self.stop_event.is_set() and not self.link.connected() and time.monotonic() < t_wait:
            self.stop_event.wait(0.02)
        if not self.link.connected() and cfg.loop.wait_peer_s > 0 and not self.stop_event.is_set():
            self.warnings.append(f"no peer after {cfg.loop.wait_peer_s:g} s (loop.wait_peer_s): "
                                 f"{self.site_log.story()[1]}; starting in the safe state")

    # --- 4. run -------------------------------------------------------------------------

    def run(self) -> None:
        """Run the loop until it is stopped (the loop thread activates the devices just
        before its first step: a device under gravity is never left uncommanded while
        the loop thread starts)."""
        cfg, site = self.cfg, self.site
        for w in self.warnings:
            log.warning("%s", w)
        site.sup.event(time.perf_counter_ns(), "start",
                       f"{cfg.role} site, {cfg.channel} channel, {cfg.n_local} port(s), link {cfg.link['kind']}")
        site.hello(time.perf_counter_ns())
        self.gc_watch.__enter__()
        self.loop = RtLoop(cfg.loop.period_ns, self._step, spin_ns=cfg.loop.spin_ns(fifo=False), stop=self.loop_stop)
        self.loop_thread = threading.Thread(target=self._loop_main, name=f"hapbridge-rt-{cfg.role}", daemon=True)
        self.loop_thread.start()
        while self.loop_thread.is_alive():
            self.loop_thread.join(0.2)

    def _loop_main(self) -> None:
        cfg = self.cfg
        self.realtime = setup_thread(cfg.loop.priority, cfg.loop.cpu, lock=cfg.loop.priority > 0)
        for r in self.realtime:  # said once, before the loop starts
            if not r.ok:
                log.warning("%s", r.detail)
        self.loop.spin_ns = cfg.loop.spin_ns(fifo=any(r.what == "fifo" and r.ok for r in self.realtime))
        duration_ns = int(cfg.loop.duration_s * 1e9)
        self._t_loop0_ns = time.perf_counter_ns()
        self._deadline_ns = self._t_loop0_ns + duration_ns if duration_ns else 0
        freeze_gc()
        try:
            for dev in self.devices:
                dev.activate()
            self.loop_stats = self.loop.run()
        except BaseException as exc:  # noqa: BLE001 - reported after a clean shutdown
            self.loop_error = exc
            self.stop_event.set()
            self.loop_stop.set()

    def _step(self, now_ns: int, late_ns: int) -> None:
        site = self.site
        if self.stop_event.is_set() and not site.shutdown_requested:
            site.shutdown_requested = True  # ramp every force out before the loop ends
            self._shutdown_started_ns = now_ns
        site.step(now_ns, late_ns)
        if self._deadline_ns and now_ns >= self._deadline_ns:
            self.stop_event.set()
        if site.sup.stop_reason is not None:
            self.request_stop(site.sup.stop_reason)
        if site.shutdown_requested and (site.sup.forces_out or
                                        now_ns - self._shutdown_started_ns > self._shutdown_limit_ns):
            self.loop_stop.set()

    @property
    def _shutdown_limit_ns(self) -> int:
        """The longest a stop waits for the ramp (the ramp time and a few periods)."""
        return int(self.cfg.safety.ramp_ms * 1e6) + 10 * self.cfg.loop.period_ns

    # --- 5. stop ------------------------------------------------------------------------

    def stop(self) -> None:
        """Zero forces, say goodbye, close devices, drain the sender, close the link."""
        self.notifier.stopping(self.stop_reason)
        self.stop_event.set()
        if self.loop_thread is not None and self.loop_thread.is_alive():
            self.loop_thread.join(2.0)
        self.loop_stop.set()  # a loop that did not end by itself (hung): stop it; forces are zeroed below
        if self.loop_thread is not None and self.loop_thread.is_alive():
            self.loop_thread.join(1.0)
        self.gc_watch.__exit__()
        site = self.site
        if site is None:
            return
        now = time.perf_counter_ns()
        if self.stop_reason != "duration":
            site.sup.estop(now, self.stop_reason)
        site.zero_forces()
        site.hello(now, bye=True)
        for dev in self.devices:
            try:
                dev.close()
            except DeviceError:
                pass
        site.recorder.flush_partial()
        if self.sender is not None and self.sender.is_alive():
            self.sender.finish(1.0)  # everything queued, the goodbye included, is sent first
        if self.monitor is not None:
            self.monitor.finish()
        if self.site_log is not None:
            self.site_log.finish()  # the last events (the goodbye, the shutdown) are said too
        if self.link is not None:
            self.link_stats = self.link.stats
            self.link.close()
        if self.control is not None:
            self.control.close()

    # --- 6. flush -----------------------------------------------------------------------

    def flush(self) -> None:
        """Write ``stats.json`` (atomically) and ``timing.npz``.

        Raises
        ------
        OutputError
            When the records or the stats could not be written (what is on disk
            stays readable: the records up to the failure, the last stats).
        """
        cfg = self.cfg
        self.stats = self._stats()
        problems = []
        if self.monitor is not None and self.monitor.recording_error is not None:
            problems.append(f"recording stopped during the run ({self.monitor.recording_error}): records.arrow "
                            "holds every step before that")
        try:
            write_json(cfg.out_dir / "stats.json", self.stats)
            if self.monitor is not None:
                # when the loop's neighbours held the GIL: for finding where late steps come from
                np.savez_compressed(cfg.out_dir / "timing.npz",
                                    monitor_drains_ns=np.array(self.monitor.drain_windows, np.int64).reshape(-1, 2),
                                    gc_ns=np.array(self.gc_watch.windows, dtype=np.int64).reshape(-1, 3))
        except OSError as exc:
            problems.append(f"the final stats could not be written ({exc.strerror or exc}): the last complete "
                            "stats.json written during the run is kept")
        if problems:
            raise OutputError(f"outputs in {cfg.out_dir}: " + "; ".join(problems))

    def _refresh(self) -> None:
        """The monitor thread's periodic stats.json (recent delay percentiles only: cheap)."""
        write_json(self.cfg.out_dir / "stats.json", self._stats(recent=10_000))

    def _stats(self, recent: int | None = None) -> dict:
        cfg, site, mon = self.cfg, self.site, self.monitor
        rx = site.receiver
        if self.loop_stats is not None:
            loop_d = self.loop_stats.as_dict()
        elif self.loop is not None:
            loop_d = self.loop.stats().as_dict()
        else:
            loop_d = {"rate_hz": cfg.loop.rate_hz, "steps": 0, "overruns": 0,
                      "period_error_us": {"p50": None, "p99": None, "max": None}}
        loop_d["missed_remote_samples"] = mon.missed_remote if mon is not None else 0
        loop_d["realtime"] = [r.detail for r in self.realtime]
        loop_d["spin_us"] = self.loop.spin_ns * 1e-3 if self.loop is not None else None  # None: not started
        loop_d["records_dropped"] = site.recorder.dropped_rows
        loop_d["records_written"] = mon.writer.rows if (mon is not None and mon.writer is not None) else 0
        loop_d["recording_error"] = mon.recording_error if mon is not None else None
        loop_d["rerun_chunks_skipped"] = mon.rerun_chunks_skipped if mon is not None else 0
        loop_d["dt_bounded_steps"] = site.dt_bounded_steps
        loop_d["max_step_ms"] = site.max_step_ns * 1e-6
        loop_d["samples_held_back"] = site.samples_held_back
        loop_d["gc"] = self.gc_watch.summary()
        drains = [(e - s) * 1e-6 for s, e in list(mon.drain_windows)] if mon is not None else []
        loop_d["monitor_drain_ms"] = {"count": len(drains), "p50": float(np.median(drains)) if drains else None,
                                      "max": max(drains) if drains else None}
        link_stats = self.link_stats
        rej = rx.decoder.counts["rejected"]
        link_d = {
            "kind": cfg.link["kind"], "sent": link_stats.get("sent", 0),
            "send_dropped": link_stats.get("send_dropped", 0), "received": link_stats.get("received", 0),
            "rejected": sum(rej.values()), "rejected_reasons": {k: v for k, v in rej.items() if v},
            "samples_received": rx.samples_received,
            "lost": rx.seq.lost, "reordered": rx.seq.reordered, "duplicates": rx.seq.duplicates,
            "accepted": rx.seq.accepted, "too_old": rx.seq.too_old, "stale": rx.dropped["stale"],
            "dropped_reasons": {**{k: v for k, v in rx.dropped.items() if k != "stale"},
                                "seq_jump": rx.seq.seq_jumps, "invalid": site.sup.remote_invalid,
                                "after_last_step": rx.unprocessed},
            "resyncs": rx.seq.resyncs, "peer_boot": rx.peer_boot, "peer_restarts": rx.peer_restarts,
            "peer_refused": rx.boot_rejected, "peer_mismatch": rx.peer_mismatch,
            "refused": {k: v for k, v in rx.refused.items() if v}, "paired": rx.paired,
            "peer_pairs": rx.peer_pairs or None, "diagnosis": self.site_log.story()[1] if self.site_log else None,
            "outbox_dropped": site.outbox.dropped,
            "pings_sent": site.ping_seq, "pings_answered": rx.pings_answered, "pongs": rx.pongs,
            "peer_bye": rx.bye_seen, "link_stats": link_stats,
        }
        cs = rx.clock_sync
        unc = cs.uncertainty_ns if cs is not None else None
        clock_d = {"offset_us": rx.offset_ns * 1e-3 if rx.offset_valid else None,
                   "uncertainty_us": unc * 1e-3 if (unc is not None and rx.offset_valid) else None,
                   "offset_valid": rx.offset_valid, "estimator": type(cs).__name__ if cs is not None else None}
        return site_stats(
            role=cfg.role, duration_s=(time.perf_counter_ns() - self.t_start_ns) * 1e-9, loop=loop_d, link=link_d,
            clock=clock_d, delay=site.delay_summary(recent), safety=site.sup.summary(site.t0_ns or 0),
            extra={"stop_reason": self.stop_reason, "warnings": self.warnings, "session": cfg.session,
                   "boot": site.boot, "complete": recent is None,
                   "channel": {"local_energy_final_j": site.energy_j,
                               "local_energy_min_j": mon.energy_min_j if mon is not None else None},
                   "limits": {"devices": [d.name for d in cfg.devices], "max_position_m": cfg.safety.max_position_m,
                              "max_velocity_m_s": cfg.safety.max_velocity_m_s, "watchdog_ms": cfg.safety.watchdog_ms,
                              "force_limit_n": [io.limit_n for io in site.io]},
                   "records_abs_max": ({c: float(v) for c, v in zip(site.columns, mon.abs_max) if np.isfinite(v)}
                                       if mon is not None else {}),
                   "error": repr(self.loop_error) if self.loop_error is not None else None},
        )

    # --- 7. report ----------------------------------------------------------------------

    def report(self) -> str:
        """The one-line summary of the run."""
        st = self.stats
        d, lp = st["delay_ms"]["total"], st["loop"]
        pe = lp["period_error_us"]
        delay = (f"total delay p50 {_fmt(d['p50'])} ms" if d.get("p50") is not None
                 else "no remote sample received (no delay to measure)")
        return (f"hapbridge run ({self.cfg.role}): {lp['steps']} steps in {st['duration_s']:.1f} s, overruns "
                f"{lp['overruns']}, period error p99 {_fmt(pe['p99'])} us, {delay}, "
                f"watchdog trips {st['safety']['watchdog_trips']}, stop: {self.stop_reason}; "
                f"{self.cfg.out_dir / 'stats.json'}")

    # --- the whole lifecycle ----------------------------------------------------------------

    def execute(self, *, quiet: bool = False) -> int:
        """build, open devices, connect, run, stop, flush, report; 0 after a clean stop.

        Raises
        ------
        HapbridgeError
            A configuration (exit 2), device (3) or link (4) that cannot start, or the
            loop stopped on an error or by a safety rule (5; forces zeroed and records
            saved first).
        """
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        self.build()
        try:
            self.open_devices()
            self.connect()
            self.run()
        finally:
            self.stop()
        self.flush()
        if self.loop_error is not None:
            exc = self.loop_error
            if isinstance(exc, HapbridgeError):
                raise exc
            raise SafetyError(f"the control loop stopped on {type(exc).__name__}: {exc} "
                              "(forces zeroed, records saved)") from exc
        if self.site.sup.stop_reason is not None:  # a safety rule refused to go on: exit 5, not 0
            raise SafetyError(f"a safety rule stopped the run: {self.site.sup.stop_reason} (forces ramped out, "
                              "records saved)")
        if not quiet:
            print(self.report())
        return 0


def main(cfg: SiteConfig, *, stop_event: threading.Event | None = None, quiet: bool = False,
         install_signals: bool = True) -> int:
    """Run one site until its duration, a signal, ``hapbridge stop`` or ``stop_event``.

    Returns 0 after a clean stop; raises :class:`HapbridgeError` otherwise (its
    ``exit_code``: the table in docs/lab.md).
    """
    daemon = Daemon(cfg, stop_event=stop_event)
    old = {}
    # before any device is built or opened (see the module docstring)
    if install_signals and threading.current_thread() is threading.main_thread():
        old = install_stop_handlers(daemon.request_stop)
    try:
        return daemon.execute(quiet=quiet)
    finally:
        restore_handlers(old)


def install_stop_handlers(on_stop) -> dict:
    """Install SIGINT/SIGTERM handlers calling ``on_stop(signal name)`` and then
    chaining to the previous handler where that is a Python function (not
    ``signal.default_int_handler``). Returns ``{signal: previous handler}`` for
    :func:`restore_handlers`. Main thread only."""
    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        prev = signal.getsignal(sig)

        def handler(signum, frame, _prev=prev):
            on_stop(signal.Signals(signum).name)
            if callable(_prev) and _prev is not signal.default_int_handler:
                _prev(signum, frame)

        old[sig] = prev
        signal.signal(sig, handler)
    return old


def restore_handlers(old: dict) -> None:
    """Put back the handlers :func:`install_stop_handlers` replaced (in reverse order)."""
    for sig in reversed(list(old)):
        prev = old[sig]
        signal.signal(sig, prev if prev is not None else signal.SIG_DFL)


def _fmt(x) -> str:
    return "n/a" if x is None else f"{x:.3g}"


__all__ = ["Daemon", "install_stop_handlers", "main", "restore_handlers"]
