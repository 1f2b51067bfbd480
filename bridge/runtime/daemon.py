"""``hapbridge run --config SITE.toml``: one site's daemon.

Builds the site's devices from the registry (no device is special-cased), the
link, the TDPC ports and the safety supervisor from one config file
(:mod:`hapbridge.bridge.config`), then runs the 1 kHz loop
(:mod:`hapbridge.bridge.runtime.rt_loop`) on its own thread with SCHED_FIFO and CPU
affinity where permitted. Threads:

- the loop thread: :meth:`hapbridge.bridge.runtime.site.Site.step` each period;
- the link's receive thread(s): decode, answer pings (``Site.on_frame``);
- a sender thread draining the bounded outbox into ``link.send``;
- the monitor thread: records, rerun batches, clock pings;
- the control-socket thread (``hapbridge stop``).

SIGINT, SIGTERM and ``hapbridge stop`` stop it cleanly: zero forces, devices
closed, records (``records.npz``, ``run.rrd``) and ``stats.json`` written, exit 0.

Signal handlers: the daemon installs its SIGINT/SIGTERM handlers first, before
any device is built or opened, and puts the previous handlers back last, after
every device is closed (LIFO). A driver that installs its own handler only when
none is set (the Omni driver's SIGTERM cleanup) so leaves the daemon's alone,
and one that installs and restores its own around open/close restores the
daemon's. The daemon's handler chains: after asking for a clean stop it calls
the previous handler when that was a Python function other than Python's
default SIGINT handler (which would raise KeyboardInterrupt in the middle of
the shutdown).

Example::

    hapbridge run --config configs/sim_master.toml --out out/master --duration 10
"""

from __future__ import annotations

import signal
import sys
import threading
import time

from hapbridge.bridge.config import SiteConfig, check_controller_weights, make_delay_profile
from hapbridge.bridge.runtime.control_socket import ControlServer
from hapbridge.bridge.runtime.monitor import Monitor, save_records
from hapbridge.bridge.runtime.rt_loop import RtLoop, freeze_gc, setup_realtime
from hapbridge.bridge.runtime.site import Outbox, Site
from hapbridge.bridge.runtime.stats import site_stats
from hapbridge.drivers import registry
from hapbridge.errors import ConfigError, DeviceError, HapbridgeError, SafetyError
from hapbridge.outputs import write_json

SWITCH_INTERVAL_S = 1e-4


def _make_clock_sync():
    try:
        from hapbridge.bridge.net import clock_sync
    except ImportError:
        return None
    cls = getattr(clock_sync, "ClockSync", None) or getattr(clock_sync, "ClockOffsetEstimator", None)
    return cls() if cls is not None else None


class _Sender(threading.Thread):
    """Drains the outbox into the link (the loop never waits on the network)."""

    def __init__(self, outbox: Outbox, link, priority: int = 0) -> None:
        super().__init__(name="hapbridge-sender", daemon=True)
        self.outbox = outbox
        self.link = link
        self.priority = priority
        self.stop_event = threading.Event()

    def run(self) -> None:
        if self.priority > 0:
            setup_realtime(self.priority)
        q = self.outbox.q
        ev = self.outbox.event
        while True:
            ev.wait(0.1)
            ev.clear()
            while q:
                item = q.popleft()
                self.link.send(item() if callable(item) else item)
            if self.stop_event.is_set():
                break


def main(cfg: SiteConfig, *, stop_event: threading.Event | None = None, quiet: bool = False,
         install_signals: bool = True) -> int:
    """Run one site until its duration, a signal, ``hapbridge stop`` or ``stop_event``.

    Returns 0 after a clean stop; raises :class:`HapbridgeError` (exit 2) for a
    configuration or device that cannot start.
    """
    stop = stop_event if stop_event is not None else threading.Event()
    reason = {"why": "duration"}

    def on_stop(why: str) -> None:
        if not stop.is_set():
            reason["why"] = why
        stop.set()

    # Before any device is built or opened (see the module docstring).
    old_handlers = {}
    if install_signals and threading.current_thread() is threading.main_thread():
        old_handlers = install_stop_handlers(on_stop)
    try:
        return _run_site(cfg, stop, reason, on_stop, quiet)
    finally:
        restore_handlers(old_handlers)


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


def _run_site(cfg: SiteConfig, stop: threading.Event, reason: dict, on_stop, quiet: bool) -> int:
    """The body of :func:`main`, with the signal handlers already installed."""
    # A thread waiting for the GIL gets it after at most this long (default 5 ms,
    # which would make the loop thread late by up to 5 ms whenever the monitor or
    # link thread holds it).
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    warnings = check_controller_weights(cfg.controller, cfg.role)
    out = cfg.out_dir
    out.mkdir(parents=True, exist_ok=True)

    profile = None
    if cfg.delay is not None:
        profile = make_delay_profile(cfg.delay, key="delay")
        if profile.max_rate() > cfg.controller.eps:
            msg = (f"emulated delay rate bound {profile.max_rate():.3g} exceeds controller.eps = {cfg.controller.eps} "
                   "(the varying-delay observers need eps >= |dT/dt|)")
            if cfg.safety.on_delay_rate == "refuse":
                raise ConfigError("controller.eps", cfg.controller.eps, msg)
            warnings.append(msg)

    # Build (and so validate) every device now; open them only once the peer is
    # there, so that both sites' devices -- and the operator models of the
    # doubles -- start together.
    devices = []
    for i, d in enumerate(cfg.devices):
        try:
            devices.append(registry.create(d.type, d.options))
        except ConfigError as exc:
            raise ConfigError(f"devices[{i}].options ({d.name})", exc.value, f"{exc.key}: {exc.rule}") from None

    link_cfg = dict(cfg.link)
    link_cfg.setdefault("session_id", cfg.session)
    from hapbridge.bridge.net.links import make_link

    link = make_link(link_cfg, role=cfg.role)
    outbox = Outbox()
    site = Site(cfg, devices, outbox, delay_profile=profile, clock_sync=_make_clock_sync())
    link.set_handler(site.on_frame)
    monitor = Monitor(site, cfg.monitor, out)
    for m in monitor.messages:
        warnings.append(m)
    # With SCHED_FIFO for the loop, the threads it shares the GIL with get a lower
    # FIFO priority too: a normal thread holding the GIL while preempted by other
    # processes would otherwise make the loop wait (priority inversion).
    helper_priority = max(1, cfg.loop.priority - 10) if cfg.loop.priority > 0 else 0
    site.helper_priority = helper_priority
    monitor.priority = helper_priority
    sender = _Sender(outbox, link, helper_priority)
    t_start = time.perf_counter_ns()
    control = None
    loop_thread = None
    rt_messages: list[str] = []
    loop_box: dict = {}
    try:
        control = ControlServer(cfg.control_socket, on_stop, lambda: {
            "role": cfg.role, "steps": site.steps, "safe": site.sup.safe,
            "watchdog_trips": site.sup.watchdog_trips, "connected": link.connected(),
            "remote": list(site.remote), "local_energy_j": site.energy_j})
        control.start()
        link.open()
        sender.start()
        monitor.start()
        t_wait = time.monotonic() + cfg.loop.wait_peer_s
        while not stop.is_set() and not link.connected() and time.monotonic() < t_wait:
            time.sleep(0.02)
        if not link.connected() and cfg.loop.wait_peer_s > 0 and not stop.is_set():
            warnings.append(f"no peer after {cfg.loop.wait_peer_s:g} s (loop.wait_peer_s); starting in the safe state")
        for dev in devices:
            dev.open()
        for dev in devices:
            dev.activate()
        for w in warnings:
            print(f"hapbridge run ({cfg.role}): warning: {w}", file=sys.stderr)
        site.sup.event(time.perf_counter_ns(), "start", f"{cfg.role} site, {cfg.n_local} port(s), link {link_cfg['kind']}")
        site.hello(time.perf_counter_ns())

        duration_ns = int(cfg.loop.duration_s * 1e9)

        def loop_main() -> None:
            rt_messages.extend(setup_realtime(cfg.loop.priority, cfg.loop.cpu))
            for m in rt_messages:
                if "not" in m:  # said once, before the loop starts
                    print(f"hapbridge run ({cfg.role}): {m}", file=sys.stderr)
            loop = RtLoop(cfg.loop.period_ns, lambda now, k: None, spin_ns=int(cfg.loop.spin_us * 1e3), stop=stop)
            t0 = time.perf_counter_ns()

            def step(now: int, k: int) -> None:
                site.step(now, loop.late_ns)
                if duration_ns and now - t0 >= duration_ns:
                    stop.set()
                if site.refuse:
                    reason["why"] = "delay rate above eps (on_delay_rate = refuse)"
                    stop.set()

            loop.step = step
            loop_box["loop"] = loop
            freeze_gc()
            try:
                loop_box["stats"] = loop.run()
            except BaseException as exc:  # noqa: BLE001 - reported after a clean shutdown
                loop_box["error"] = exc
                stop.set()

        loop_thread = threading.Thread(target=loop_main, name=f"hapbridge-rt-{cfg.role}", daemon=True)
        loop_thread.start()
        while loop_thread.is_alive():
            loop_thread.join(0.2)
    finally:
        stop.set()
        if loop_thread is not None and loop_thread.is_alive():
            loop_thread.join(2.0)
        now = time.perf_counter_ns()
        if reason["why"] != "duration":
            site.sup.estop(now, reason["why"])
        site.zero_forces()
        site.hello(now, bye=True)
        for dev in devices:
            try:
                dev.close()
            except DeviceError:
                pass
        site.recorder.flush_partial()
        time.sleep(0.05)  # let the sender pass on the BYE
        sender.stop_event.set()
        outbox.event.set()
        if sender.is_alive():
            sender.join(1.0)
        records = monitor.finish()
        link_stats = link.stats
        link.close()
        if control is not None:
            control.close()

    loop = loop_box.get("loop")
    lstats = loop_box.get("stats") or (loop.stats() if loop is not None else None)
    cs = site.clock_sync
    unc = getattr(cs, "uncertainty_ns", None) if cs is not None else None
    fresh_col = site.columns.index("fresh")
    if records.shape[0]:
        first = records[:, fresh_col].nonzero()[0]
        missed = int((records[first[0]:, fresh_col] == 0).sum()) if first.size else int(records.shape[0])
    else:
        missed = 0
    loop_d = lstats.as_dict() if lstats is not None else {"rate_hz": cfg.loop.rate_hz, "steps": 0, "overruns": 0,
                                                          "period_error_us": {"p50": None, "p99": None, "max": None}}
    loop_d["missed_remote_samples"] = missed
    loop_d["realtime"] = rt_messages
    loop_d["records_dropped"] = site.recorder.dropped_rows
    rej = site.decoder.counts["rejected"]
    link_d = {
        "kind": link_cfg["kind"], "sent": link_stats.get("sent", 0), "send_dropped": link_stats.get("send_dropped", 0),
        "received": link_stats.get("received", 0), "rejected": sum(rej.values()),
        "rejected_reasons": {k: v for k, v in rej.items() if v},
        "lost": site.seq_in.lost, "reordered": site.seq_in.reordered, "duplicates": site.seq_in.duplicates,
        "accepted": site.seq_in.accepted, "inbox_dropped": site.inbox_dropped, "outbox_dropped": outbox.dropped,
        "pings_sent": site.ping_seq, "pings_answered": site.pings_answered, "pongs": site.pongs,
        "peer_bye": site.bye_seen,
        "link_stats": link_stats,
    }
    clock_d = {"offset_us": site.offset_ns * 1e-3 if site.offset_valid else None,
               "uncertainty_us": unc * 1e-3 if (unc is not None and site.offset_valid) else None,
               "offset_valid": site.offset_valid, "estimator": type(cs).__name__ if cs is not None else None}
    duration_s = (time.perf_counter_ns() - t_start) * 1e-9
    stats = site_stats(
        role=cfg.role, duration_s=duration_s, loop=loop_d, link=link_d, clock=clock_d,
        delay=site.delay_summary(), safety=site.sup.summary(site.t0_ns or 0),
        extra={"stop_reason": reason["why"], "warnings": warnings, "session": cfg.session,
               "channel": {"local_energy_final_j": site.energy_j,
                           "local_energy_min_j": float(records[:, site.columns.index("energy_j")].min()) if records.shape[0] else None},
               "error": repr(loop_box["error"]) if "error" in loop_box else None},
    )
    write_json(out / "stats.json", stats)
    if cfg.monitor.record:
        save_records(out / "records.npz", site, records, monitor.offset_history,
                     {"offset_ns": site.offset_ns, "offset_valid": site.offset_valid})
    if "error" in loop_box:
        exc = loop_box["error"]
        if isinstance(exc, HapbridgeError):
            raise exc
        raise SafetyError(f"the control loop stopped on {type(exc).__name__}: {exc} (forces zeroed, records saved)") from exc
    if not quiet:
        d = stats["delay_ms"]["total"]
        pe = loop_d["period_error_us"]
        print(f"hapbridge run ({cfg.role}): {loop_d['steps']} steps in {duration_s:.1f} s, overruns {loop_d['overruns']}, "
              f"period error p99 {_fmt(pe['p99'])} us, total delay p50 {_fmt(d['p50'])} ms, "
              f"watchdog trips {site.sup.watchdog_trips}, stop: {reason['why']}; {out / 'stats.json'}")
    return 0


def _fmt(x) -> str:
    return "n/a" if x is None else f"{x:.3g}"


__all__ = ["add_arguments", "main", "run"]
