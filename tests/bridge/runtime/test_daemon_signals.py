"""The daemon's SIGTERM/SIGINT handlers: installed before any device is built or
opened, chained to the previous handler, and the previous ones restored at exit
even when a driver installs (and restores) its own handler."""

from __future__ import annotations

import json
import os
import signal
import tempfile
import threading
import time
from pathlib import Path

from hapbridge.bridge.config import parse_site_config
from hapbridge.bridge.runtime import daemon
from hapbridge.drivers import registry

from .harness import load_template, seconds_to_honour_sigterm


def _cfg(out: Path, sock_dir: str):
    d = load_template("master")
    d["link"] = {"kind": "inproc", "name": f"sigtest-{os.getpid()}-{out.name}"}
    d["loop"].update(wait_peer_s=0.0, priority=0, duration_s=20.0)  # 20 s: a backstop only
    d["monitor"] = {"rerun": "off", "record": False}
    d.pop("delay", None)
    return parse_site_config(d, source=Path("sig.toml"),
                             overrides={"out_dir": str(out), "control_socket": f"{sock_dir}/c.sock"})


def test_sigterm_chains_and_every_handler_is_restored_around_a_driver_that_installs_its_own(tmp_path, monkeypatch):
    assert threading.current_thread() is threading.main_thread()
    calls = {"outer": 0, "driver": 0}
    seen_during_build: list = []
    closed = []
    opened = []
    all_open = threading.Event()

    def outer(signum, frame):  # the embedding application's own handler
        calls["outer"] += 1

    real_create = registry.create

    def create_with_a_signal_installing_driver(type_name, options, **kw):
        """Like a driver that installs a cleanup handler when built, chaining to the
        previous one, and puts the previous back when closed if its own is still there."""
        dev = real_create(type_name, options, **kw)
        prev = signal.getsignal(signal.SIGTERM)
        seen_during_build.append(prev)

        def driver_handler(signum, frame):
            calls["driver"] += 1
            if callable(prev):
                prev(signum, frame)

        signal.signal(signal.SIGTERM, driver_handler)
        real_close, real_open = dev.close, dev.open

        def open_():
            real_open()
            opened.append(dev)
            if len(opened) == 2:
                all_open.set()

        def close():
            real_close()
            closed.append(dev)
            if signal.getsignal(signal.SIGTERM) is driver_handler:
                signal.signal(signal.SIGTERM, prev)

        dev.open, dev.close = open_, close
        return dev

    monkeypatch.setattr(registry, "create", create_with_a_signal_installing_driver)
    old_term = signal.signal(signal.SIGTERM, outer)
    old_int = signal.getsignal(signal.SIGINT)
    sock_dir = tempfile.mkdtemp(prefix="hbsig")
    def send_sigterm_once_devices_are_open():
        if all_open.wait(30.0):
            time.sleep(0.2)
        os.kill(os.getpid(), signal.SIGTERM)

    timer = threading.Thread(target=send_sigterm_once_devices_are_open, daemon=True)
    try:
        cfg = _cfg(tmp_path / "out", sock_dir)
        timer.start()
        assert daemon.main(cfg, quiet=True) == 0
        after_term, after_int = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    finally:
        timer.join(35.0)
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)
    stats = json.loads((tmp_path / "out" / "stats.json").read_text())
    assert stats["stop_reason"] == "SIGTERM"
    assert len(opened) == 2  # the signal came while the devices were open
    # the daemon's handler was in place before the devices were built
    assert len(seen_during_build) == 2 and all(h is not outer for h in seen_during_build)
    # the signal went driver -> daemon (clean stop) -> the application's handler, once each per device layer
    assert calls["driver"] == 2 and calls["outer"] == 1
    assert len(closed) == 2
    # and afterwards everything is as before the run
    assert after_term is outer and after_int is old_int
    assert "sensor_missing" in stats["safety"]


def test_install_and_restore_handlers_leave_sigint_default_handler_alone():
    """Chaining skips Python's default SIGINT handler (it would raise KeyboardInterrupt mid-shutdown)."""
    stops = []
    before = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        old = daemon.install_stop_handlers(stops.append)
        h = signal.getsignal(signal.SIGINT)
        assert h is not signal.default_int_handler
        h(signal.SIGINT, None)  # would raise KeyboardInterrupt if it chained to the default handler
        assert stops == ["SIGINT"]
        daemon.restore_handlers(old)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, before)


def test_sigterm_is_honoured_within_a_second_at_the_slowest_allowed_rate(tmp_path):
    """At 100 Hz (the lowest loop rate a config may ask for) a SIGTERM still ends the run,
    forces ramped out, within a second."""
    import tomli_w

    d = load_template("master")
    d["loop"].update(rate_hz=100.0, spin_us=200.0, wait_peer_s=0.0, priority=0)
    d["link"] = {"kind": "tcp", "listen": "127.0.0.1:0"}
    d["monitor"] = {"rerun": "off"}
    d.pop("delay", None)
    d["control_socket"] = tempfile.mktemp(prefix="hb-", suffix=".sock", dir="/tmp")
    cfg = tmp_path / "slow.toml"
    cfg.write_text(tomli_w.dumps(d))
    code, took, stderr = seconds_to_honour_sigterm(cfg, tmp_path / "o")
    assert code == 0, stderr
    assert took < 1.0, took
    st = json.loads((tmp_path / "o" / "stats.json").read_text())
    assert st["stop_reason"] == "SIGTERM" and st["loop"]["rate_hz"] == 100.0
