"""Shared test set-up: headless plotting, rerun analytics off, and the
``two_sites`` fixture that runs a master and a slave daemon as two processes."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("RERUN_ANALYTICS", "0")


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class TwoSites:
    """A 1x1 TDPC master site and slave site over TCP on loopback, each a
    ``hapbridge run`` process, with the device tables the test gives.

    ``write(master_devices, slave_devices)`` writes both configs; ``start()``
    launches both daemons; ``finish()`` waits for them (killing leftovers) and
    returns their stderr; ``records(site)`` loads a site's per-step records.
    """

    def __init__(self, tmp_path: Path, session: int = 4343) -> None:
        self.tmp = tmp_path
        self.session = session
        self.port = free_port()
        self.cfg = {"master": tmp_path / "master.toml", "slave": tmp_path / "slave.toml"}
        self.out = {"master": tmp_path / "m", "slave": tmp_path / "s"}
        self.procs: dict[str, subprocess.Popen] = {}

    def site_toml(self, role: str, devices: str) -> str:
        gains = "p_n_per_m = 370.0\nd_ns_per_m = 2.5\n" if role == "slave" else ""
        end = "listen" if role == "master" else "connect"
        return textwrap.dedent(f"""\
            version = 1
            role = "{role}"
            session = {self.session}

            [loop]
            rate_hz = 1000.0

            [controller]
            mode = "switching"
            b_ns_per_m = 2.5
            eps = 1.0
            alpha_v = [[1.0]]
            alpha_f = [[1.0]]
            """) + gains + textwrap.dedent(devices) + textwrap.dedent(f"""
            [link]
            kind = "tcp"
            {end} = "127.0.0.1:{self.port}"

            [monitor]
            rerun = "off"
            """)

    @staticmethod
    def held_master(reference: str, extra: str = "") -> str:
        """A point-mass master (0.1 kg) held by the table-3.1 hand (75 N/m,
        50 Ns/m) following ``reference`` (a TOML inline table)."""
        return textwrap.dedent("""
            [[devices]]
            name = "master"
            type = "point-mass"
            port = 0
            axis = 0
            """) + textwrap.dedent(extra) + textwrap.dedent(f"""
            [devices.options]
            mass_kg = 0.1
            [devices.options.operator]
            stiffness_n_per_m = 75.0
            damping_ns_per_m = 50.0
            reference = {reference}
            """)

    def write(self, master_devices: str, slave_devices: str) -> None:
        self.cfg["master"].write_text(self.site_toml("master", master_devices))
        self.cfg["slave"].write_text(self.site_toml("slave", slave_devices))

    def start(self, duration_s: float, env: dict[str, dict[str, str]] | None = None) -> None:
        cmd = [sys.executable, "-m", "hapbridge.cli", "run", "--duration", str(duration_s), "--quiet"]
        for role in ("master", "slave"):
            self.procs[role] = subprocess.Popen(
                cmd + ["--config", str(self.cfg[role]), "--out", str(self.out[role])],
                env=(env or {}).get(role), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def running(self, role: str) -> bool:
        return self.procs[role].poll() is None

    def finish(self, timeout_s: float = 60.0) -> dict[str, str]:
        """Wait for both daemons; assert each exited 0; return their stderr."""
        errs = {}
        try:
            for role, p in self.procs.items():
                errs[role] = p.communicate(timeout=timeout_s)[1]
        finally:
            self.kill()
        for role, p in self.procs.items():
            assert p.returncode == 0, f"{role} exited {p.returncode}: {errs.get(role)}"
        return errs

    def kill(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()

    def records(self, role: str) -> tuple[list[str], np.ndarray]:
        from hapbridge.analysis.records import load_records

        data, col, _ = load_records(self.out[role])
        return sorted(col, key=col.get), data


REAL_TIME_MODULES = {
    # site daemons at 1 kHz as OS processes
    "bridge/runtime/test_arc_faults.py", "bridge/runtime/test_arc_monitor.py", "bridge/runtime/test_arc_two_process.py",
    "bridge/runtime/test_faults.py", "bridge/runtime/test_netns.py", "bridge/net/test_netns.py",
    "bridge/runtime/test_notify.py", "bridge/runtime/test_rerun_sites.py", "bridge/runtime/test_two_process.py",
    "bridge/runtime/test_misconfigured_sites.py",
    "drivers/falcon/test_daemon_falcon.py", "drivers/force_sensor/test_daemon_force.py",
    "drivers/omni/test_daemon_omni.py", "test_exit_codes.py", "bridge/runtime/test_daemon_signals.py",
    "test_service_unit.py",
    # device doubles and pre-flight checks at 1 kHz in threads, with rate bounds and timeouts
    "cli/test_check.py", "cli/test_devices.py", "cli/test_scan.py", "drivers/falcon/test_device.py",
    "drivers/omni/test_omni_device.py",
    "drivers/force_sensor/test_serial_daq.py", "drivers/force_sensor/test_attach.py",
    "bridge/runtime/test_arc_real_masters.py",
}
"""Test modules (paths under tests/) that run 1 kHz loops in real time and bound their timing."""

TESTS = Path(__file__).resolve().parent


def pytest_collection_modifyitems(config, items):
    """With ``--dist loadgroup`` (``make test``) the real-time modules run one after the other
    on one worker and every other module stays whole on one worker, as ``--dist loadfile``
    would keep it. Two pairs of 1 kHz daemons at once on a 2-core machine made each other's
    watchdogs trip, and a daemon pair's SCHED_FIFO loops (the ARC pair keeps ~1.5 of the two
    cores busy) starved the device doubles of the other worker below their rate bounds; the
    real-time modules take about as long as all the others, so the wall time is unchanged."""
    missing = sorted(m for m in REAL_TIME_MODULES if not (TESTS / m).is_file())
    if missing:
        raise pytest.UsageError(f"tests/conftest.py: REAL_TIME_MODULES names no such module: {missing}")
    for item in items:
        rel = item.path.resolve().relative_to(TESTS).as_posix()
        item.add_marker(pytest.mark.xdist_group("real-time" if rel in REAL_TIME_MODULES else rel))


@pytest.fixture(autouse=True)
def _no_site_daemon_outlives_its_test(monkeypatch):
    """Every site daemon a test starts through :class:`hapbridge.bridge.launch.SiteProcess` is
    killed when the test ends, whatever the test did: one that fails between starting and
    stopping its sites (a connect timeout on a loaded runner) must not leave two 1 kHz
    daemons loading the machine for the rest of the suite (seen: 3 minutes, 9 tests failed)."""
    from hapbridge.bridge import launch

    started = []
    init = launch.SiteProcess.__init__

    def tracked(self, *args, **kwargs):
        init(self, *args, **kwargs)
        started.append(self)

    monkeypatch.setattr(launch.SiteProcess, "__init__", tracked)
    yield
    for site in started:
        if site.proc.poll() is None:
            try:
                os.kill(site.proc.pid, signal.SIGCONT)  # a test that froze it
            except OSError:
                pass
            site.proc.kill()
            site.proc.wait(10.0)


@pytest.fixture
def two_sites(tmp_path):
    sites = TwoSites(tmp_path)
    yield sites
    sites.kill()
