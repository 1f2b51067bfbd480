"""Mistakes a new lab makes, as real daemon processes on loopback: a second slave started
with the slave's config while the pair runs (a twin), two master sites, two sessions, a
slave pointed at a port where no master listens. In each case a person's hand may be on a
device: a site without a mutual pairing feels zero remote force and holds its position,
never a step; and each site says in its log and in ``hapbridge status`` what is wrong and
what to change. Also the log of a healthy pair that loses its peer and recovers."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from hapbridge.analysis.records import load_records
from hapbridge.bridge import launch

from .harness import freeze, stop_sites

pytestmark = pytest.mark.slow

WATCHDOG_MS = 100.0


def _variant(cfg: Path, name: str, edit=None) -> Path:
    """A copy of a site config with its own output folder and control socket (``edit(dict)``
    changes the rest), as a second PC booted from the same image would run it."""
    data = tomllib.loads(cfg.read_text())
    if edit is not None:
        edit(data)
    out = cfg.parent
    data["out_dir"] = str(out / name)
    data["control_socket"] = str(Path(data["control_socket"]).parent / f"{name}.sock")
    path = out / f"{name}.toml"
    path.write_text(tomli_w.dumps(data))
    return path


def _site(cfg: Path) -> launch.SiteProcess:
    data = tomllib.loads(cfg.read_text())
    return launch.SiteProcess(cfg, Path(data["out_dir"]), Path(data["control_socket"]))


def _status_when(site: launch.SiteProcess, pred, timeout_s: float) -> dict | None:
    """The site's status once ``pred(status)`` holds (None if it never did in time)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        st = site.status()
        if st is not None and pred(st):
            return st
        time.sleep(0.1)
    return None


def _log_lines(site: launch.SiteProcess, part: str) -> list[str]:
    return [line for line in site.log_text().splitlines() if part in line]


@pytest.mark.parametrize("link", ["zenoh", "tcp"])
def test_a_twin_slave_stays_safe_says_why_and_takes_over_only_when_the_slave_is_gone(tmp_path, link):
    """The defect: over zenoh the twin adopted the master's stream and moved its slaves (5.9 cm
    in 8 s); over TCP it was refused but reconnected ~1300 times a second and said nothing."""
    out = tmp_path / "run"
    m_cfg, s_cfg = launch.site_configs(out, link=link, rerun="off", watchdog_ms=WATCHDOG_MS)
    master, slave = _site(m_cfg), _site(s_cfg)
    twin = None
    try:
        assert launch.wait_connected([master, slave], 30.0), master.log_text() + slave.log_text()
        slave_boot = slave.status()["boot"]
        twin = _site(_variant(s_cfg, "twin"))
        t_twin = time.monotonic()
        st = _status_when(twin, lambda s: "is paired with another slave" in s["peer"], 20.0)
        assert st is not None, twin.log_text()
        t_said = time.monotonic()
        at = "the master at 127.0.0.1:" if link == "tcp" else "the master at tcp/127.0.0.1:"
        assert at in st["peer"] and f"another slave, boot {slave_boot}" in st["peer"], st
        assert st["safe"] and not st["paired"] and st["remote"] == [0.0, 0.0]
        shown = subprocess.run([sys.executable, "-m", "hapbridge.cli", "status", "--socket", str(twin.socket_path)],
                               capture_output=True, text=True, timeout=30)
        assert shown.returncode == 0 and f"is paired with another slave, boot {slave_boot}" in shown.stdout, shown
        t_end = time.monotonic() + 10.0  # the log says it once the reason has lasted a second
        while not _log_lines(twin, "is paired with another slave") and time.monotonic() < t_end:
            time.sleep(0.1)
        time.sleep(max(0.0, 3.0 - (time.monotonic() - t_said)))
        ms = master.status()
        # the master keeps its slave (its safe state at one instant is a loaded machine's business)
        assert ms["paired"] and ms["peer_boot"] == slave_boot, ms
        busy = ms["refused"].get("busy", 0)
        # TCP: the twin backs off (50 ms doubling to 2 s: 7 attempts in the first 4 s, fewer on
        # a busy machine), zenoh: one refused HELLO a second
        waited = time.monotonic() - t_twin
        assert 1 <= busy <= 8 + waited / 2.0, (ms, waited)
        # the slave is killed: after the watchdog the twin is adopted and teleoperated
        t_kill = time.perf_counter_ns()
        os.kill(slave.proc.pid, signal.SIGKILL)
        slave.wait(10)
        assert _status_when(twin, lambda s: s["paired"] and not s["safe"], 15.0) is not None, twin.log_text()
        time.sleep(0.5)
    finally:
        codes = stop_sites(*[s for s in (master, twin) if s is not None])
    assert codes == [0, 0], master.log_text() + twin.log_text()
    data, c, _ = load_records(out / "twin")
    before = data[:, c["t_ns"]] < t_kill
    assert before.sum() > 100 or link == "tcp"  # over TCP its loop waits for a peer (loop.wait_peer_s)
    # before the slave died the twin took no remote sample, its remote gain stayed 0 and its
    # slaves held their position; after, it ramped in
    assert data[before, c["fresh_samples"]].sum() == 0 and np.all(data[before, c["remote_gain"]] == 0.0)
    if before.any():
        for i in range(2):
            assert np.ptp(data[before, c[f"pos_m[{i}]"]]) < 1e-6
    assert data[:, c["remote_gain"]].max() == 1.0
    assert np.max(np.abs(np.diff(data[:, c["remote_gain"]]))) <= 1.0 / 20.0 + 1e-9  # ramp_ms = 20: no step
    # said once in its log (then repeated only at the slow rate: after 10 s, if it lasts that
    # long on a loaded machine); the master named the second slave
    said = _log_lines(twin, "is paired with another slave")
    assert len([line for line in said if "no peer: the master at" in line]) == 1, twin.log_text()
    assert all("no peer for " in line for line in said[1:]), twin.log_text()
    twin_boot = json.loads((out / "twin" / "stats.json").read_text())["boot"]
    assert any(f"{twin_boot:08x}" in line for line in _log_lines(master, "second slave site")), master.log_text()
    assert _log_lines(master, "a new slave incarnation is adopted")
    assert _log_lines(twin, "paired with the master site at")


def _two_masters(c: dict) -> None:
    """The slave PC given the master's config: role master, the link pointed at the master."""
    c["link"] = dict(c["link"])
    c["link"]["connect"] = c["link"].pop("listen")


def _other_session(c: dict) -> None:
    c["session"] = c["session"] + 1


def test_misconfigured_pairs_refuse_each_other_and_say_why(tmp_path):
    """Two masters (TCP and zenoh) and two sessions (TCP and zenoh), four pairs at once (none
    gets a peer, so none runs its loop before loop.wait_peer_s): each site names the mistake
    and the fix in its log and its status, counts the refusal, and no sample flows. The
    defect: two masters exchanged ~6800 samples each in 7 s, each displaying the other's
    velocities as forces; a session mismatch was 2418 silent reconnects."""
    cases = {}
    for link in ("tcp", "zenoh"):
        for mistake, edit, role in (("masters", _two_masters, "master"), ("sessions", _other_session, "slave")):
            out = tmp_path / f"{mistake}_{link}"
            m_cfg, s_cfg = launch.site_configs(out, link=link, rerun="off", watchdog_ms=WATCHDOG_MS)
            other = _variant(m_cfg if role == "master" else s_cfg, "other", edit)
            cases[(mistake, link)] = (out, _site(m_cfg), _site(other), other)
    try:
        t_end = time.monotonic() + 30.0
        pending = dict(cases)
        statuses = {}
        phrases = {("masters", "tcp"): "this site is a master too", ("masters", "zenoh"): "this site is a master too",
                   ("sessions", "tcp"): "is in session", ("sessions", "zenoh"): "in sight: a"}
        while pending and time.monotonic() < t_end:
            for key, (_, a, b, _) in list(pending.items()):
                sa, sb = a.status(), b.status()
                if sa and sb and all(phrases[key] in s["peer"] for s in (sa, sb)):
                    statuses[key] = (sa, sb)
                    del pending[key]
            time.sleep(0.2)
        time.sleep(1.5)  # the log says a reason once it has lasted a second
    finally:
        codes = stop_sites(*[s for _, a, b, _ in cases.values() for s in (a, b)])
    assert not pending, {k: (v[1].log_text(), v[2].log_text()) for k, v in pending.items()}
    assert codes == [0] * 8
    for (mistake, link), (out, a, b, other_cfg) in cases.items():
        sa, sb = statuses[(mistake, link)]
        for site, st, cfg in ((a, sa, out / "master.toml"), (b, sb, other_cfg)):
            assert st["safe"] and not st["paired"] and st["remote"] == [0.0, 0.0], st
            stats = json.loads((site.out / "stats.json").read_text())
            assert stats["link"]["samples_received"] == 0, (mistake, link, stats["link"])
            phrase = phrases[(mistake, link)]
            if mistake == "masters":
                assert phrase in st["peer"] and f"check role in {cfg}" in st["peer"], st
                assert stats["link"]["refused"].get("role", 0) >= 1
                if link == "tcp":
                    assert "the peer at 127.0.0.1:" in st["peer"] and "is a master site" in st["peer"]
            elif link == "tcp":  # the handshake names the other session on both sides
                assert stats["link"]["refused"].get("session", 0) >= 1
                assert phrase in st["peer"] and f"set the same session in {cfg}" in st["peer"], st
            else:  # zenoh: the key expressions differ, so the sites never hear each other: the tokens say it
                assert phrase in st["peer"] and f"set the same session and [link] namespace in {cfg}" in st["peer"]
            assert _log_lines(site, phrase), (mistake, link, site.log_text())
        if link == "tcp":
            connects = json.loads((b.out / "stats.json").read_text())["link"]["link_stats"]["connects"]
            assert connects <= 12, connects  # backed off, not ~1300 a second


@pytest.mark.parametrize("link", ["tcp", "zenoh"])
def test_a_slave_without_its_master_says_why_then_pairs(tmp_path, link):
    """The master not started yet (or the slave pointed at the wrong port): the slave says
    what it tried and how it went, with the fix, once; when the master comes, it pairs."""
    out = tmp_path / "run"
    m_cfg, s_cfg = launch.site_configs(out, link=link, rerun="off", watchdog_ms=WATCHDOG_MS)
    slave = _site(s_cfg)
    master = None
    try:
        expect = "connection refused at 127.0.0.1:" if link == "tcp" else "no zenoh session reachable at tcp/127.0.0.1:"
        st = _status_when(slave, lambda s: expect in s["peer"], 20.0)
        assert st is not None, slave.log_text()
        assert "is the master site started" in st["peer"] and f"hapbridge check --config {s_cfg}" in st["peer"]
        time.sleep(2.5)
        master = _site(m_cfg)
        assert launch.wait_connected([master, slave], 30.0), master.log_text() + slave.log_text()
        time.sleep(0.3)
    finally:
        codes = stop_sites(*[s for s in (slave, master) if s is not None])
    assert codes == [0, 0], slave.log_text()
    said = _log_lines(slave, expect)
    assert len(said) == 1 and "WARNING" in said[0] and "no peer:" in said[0], slave.log_text()
    assert _log_lines(slave, "paired with the master site at")
    if link == "tcp":  # the attempts backed off: 50 ms doubling up to reconnect_max_s = 2 s
        stats = json.loads((out / "slave" / "stats.json").read_text())
        assert stats["link"]["link_stats"]["connects"] == 1


def test_the_log_of_a_pair_that_connects_loses_its_peer_and_recovers(tmp_path):
    """Every change of state is a line in daemon.log (INFO or WARNING, off the loop thread):
    paired with the peer (role, address, boot), the clock offset first estimated, the
    delay-rate policy acting, the peer going quiet and the safe state, the recovery, a loop
    stall, the peer saying goodbye, why there is no peer, a new peer adopted. The defect: a
    healthy run left daemon.log empty."""
    out = tmp_path / "run"
    eps = {"controller": {"eps": 0.05}}  # the slave's emulated delay varies faster than that
    m_cfg, s_cfg = launch.site_configs(out, link="tcp", rerun="off", watchdog_ms=WATCHDOG_MS,
                                       overrides={"master": eps, "slave": {
                                           **eps, "delay": {"forward": {"kind": "sines", "offset_s": 0.02,
                                                                        "terms": [[0.01, 10.0]]}}}})
    master, slave = _site(m_cfg), _site(s_cfg)
    slave2 = None
    try:
        assert launch.wait_connected([master, slave], 30.0), master.log_text() + slave.log_text()
        time.sleep(1.5)
        freeze(slave, 0.3)
        assert _status_when(master, lambda s: not s["safe"], 10.0) is not None
        time.sleep(0.5)
        slave.stop()
        assert slave.wait(20) == 0
        time.sleep(2.0)  # no peer, said after a second
        slave2 = _site(_variant(s_cfg, "slave2"))
        assert launch.wait_connected([master, slave2], 30.0), master.log_text() + slave2.log_text()
        time.sleep(0.5)
    finally:
        codes = stop_sites(*[s for s in (master, slave2) if s is not None])
    assert codes == [0, 0], master.log_text()
    m_text, s_text = master.log_text(), slave.log_text()
    s_boot = f"{json.loads((out / 'slave' / 'stats.json').read_text())['boot']:08x}"
    s2_boot = f"{json.loads((out / 'slave2' / 'stats.json').read_text())['boot']:08x}"
    for part in (f"INFO bridge.runtime.site_log: paired with the slave site at 127.0.0.1:",
                 f"(boot {s_boot}): its samples drive this site's devices now",
                 "INFO bridge.runtime.site_log: clock offset to the slave site first estimated:",
                 "WARNING bridge.runtime.site_log: the slave site went quiet: the newest remote sample is",
                 "(watchdog_ms = 100): safe state (zero remote force",
                 "INFO bridge.runtime.site_log: fresh samples from the slave site again: leaving the safe state",
                 "WARNING bridge.runtime.site_log: the slave site said goodbye: safe state",
                 f"WARNING bridge.runtime.site_log: no peer: the slave site (boot {s_boot}) said goodbye",
                 f"INFO bridge.runtime.site_log: a new slave incarnation is adopted (a restart, or a second site "
                 f"taking over): boot {s2_boot} (was {s_boot})",
                 f"(boot {s2_boot}): its samples drive this site's devices now"):
        assert part in m_text, (part, m_text)
    for part in ("INFO bridge.runtime.site_log: started: slave site, tdpc channel, 2 port(s), link tcp",
                 "INFO bridge.runtime.site_log: paired with the master site at 127.0.0.1:",
                 "WARNING bridge.runtime.site_log: delay-rate policy (safety.on_delay_rate = warn): |dT/dt| =",
                 "WARNING bridge.runtime.site_log: this site's loop stalled: no loop step for",
                 "INFO bridge.runtime.site_log: after the stall:",
                 "INFO bridge.runtime.site_log: stopping: ramping every force out"):
        assert part in s_text, (part, s_text)
    assert m_text.index("went quiet") < m_text.index("fresh samples from the slave site again") \
        < m_text.index("said goodbye") < m_text.index("a new slave incarnation")
