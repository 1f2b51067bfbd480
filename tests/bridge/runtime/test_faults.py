"""The bridge under real faults, as two daemon processes: a stalled site, a restarted
peer, a forged frame, stray TCP connections, a crash. A person's hand is on the
device in every case: the command never steps by more than the slew limit in one
period, and a stale remote sample never drives the channel."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hapbridge.analysis.audit import audit
from hapbridge.analysis.records import load_records
from hapbridge.bridge import launch

from .harness import freeze, master_on_a_full_disk, stop_sites

pytestmark = pytest.mark.slow

WATCHDOG_MS = 100.0
SLEW_N = 1.0  # default max_force_step_n: 10 % of the 10 N limit of the sim configs


def _start(tmp_path, link="tcp", rerun="off", **kw):
    out = tmp_path / "run"
    m_cfg, s_cfg = launch.site_configs(out, link=link, rerun=rerun, watchdog_ms=WATCHDOG_MS, **kw)
    master = launch.SiteProcess(m_cfg, out / "master", launch.control_socket_of(m_cfg))
    slave = launch.SiteProcess(s_cfg, out / "slave", launch.control_socket_of(s_cfg))
    assert launch.wait_connected([master, slave], 30.0), master.log_text() + slave.log_text()
    return out, m_cfg, s_cfg, master, slave


def _wait_contact(master, timeout_s=20.0):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        st = master.status()
        if st and max(st["remote"]) > 0.15:
            return True
        time.sleep(0.05)
    return False


def _command_steps(data, c, n_ports=2):
    return max(float(np.nanmax(np.abs(np.diff(data[:, c[f"cmd_n[{i}]"]])))) for i in range(n_ports))


def _stale_used(data, c, watchdog_ms=WATCHDOG_MS):
    """Steps that used a remote sample older than the watchdog while not in the safe state."""
    age = data[:, c["remote_age_ms"]]
    return int(np.sum((data[:, c["safe"]] == 0) & (data[:, c["remote_gain"]] > 0) & (age > watchdog_ms + 1.0)))


def test_a_site_resumed_after_a_stall_never_steps_its_command(tmp_path):
    """SIGSTOP the slave for 150 ms mid contact and continue it: the step after the gap
    uses no old sample as fresh, the stall is a fault (safe state, then recovery), and
    the command moves by at most the slew limit per period."""
    out, _, _, master, slave = _start(tmp_path)
    try:
        assert _wait_contact(master), master.log_text()
        time.sleep(0.3)
        freeze(slave, 0.15)
        time.sleep(0.2)
        t_end = time.monotonic() + 5.0  # the recovery takes a ramp time of fresh samples (~0.1 s
        while time.monotonic() < t_end:  # here); a starved runner may take longer
            st = slave.status()
            if st is not None and not st["safe"]:
                break
            time.sleep(0.05)
        time.sleep(0.5)  # the ramp-in
    finally:
        codes = stop_sites(master, slave)
    assert codes == [0, 0], master.log_text() + slave.log_text()
    data, c, _ = load_records(out / "slave")
    assert _command_steps(data, c) <= SLEW_N + 1e-9
    assert _stale_used(data, c) == 0
    st = json.loads((out / "slave" / "stats.json").read_text())
    kinds = [e["kind"] for e in st["safety"]["events"]]
    # the stall is a fault and it ends: whether the watchdog also tripped depends on whether the
    # receiver or the loop thread ran first after SIGCONT, so only the stall's own recovery is certain
    t = data[:, c["t_ns"]]
    t_resumed = t[int(np.argmax(np.diff(t))) + 1]  # the first step after the longest gap: the freeze
    ev = st["safety"]["events"]
    assert any(e["kind"] == "loop_stall" and e["t_ns"] == t_resumed for e in ev), kinds
    assert any(e["kind"] == "stall_recover" and e["t_ns"] > t_resumed for e in ev), kinds
    after = t > t_resumed
    assert np.any(after & (data[:, c["safe"]] == 0) & (data[:, c["remote_gain"]] == 1.0))  # fully back in
    assert st["loop"]["dt_bounded_steps"] >= 1


def test_a_restarted_peer_is_followed_at_once(tmp_path):
    """Kill the slave after a few seconds and start a new one: the master follows the new
    slave within a second (not for as long as the old one had run), and every frame it
    dropped is in a counter with its reason."""
    out, _, s_cfg, master, slave = _start(tmp_path)
    try:
        time.sleep(4.0)
        os.kill(slave.proc.pid, signal.SIGKILL)
        slave.wait(5)
        time.sleep(0.5)
        slave2 = launch.SiteProcess(s_cfg, out / "slave2", launch.control_socket_of(s_cfg))
        assert launch.wait_connected([master, slave2], 20.0), master.log_text() + slave2.log_text()
        time.sleep(2.0)
    finally:
        codes = stop_sites(master, slave2)
    assert codes == [0, 0], master.log_text()
    data, c, _ = load_records(out / "master")
    d2, c2, _ = load_records(out / "slave2")
    t_restart = d2[0, c2["t_ns"]]  # the new slave's first step (one host: one clock)
    t = data[:, c["t_ns"]]
    # the master follows the new slave within a second of its first step (not for as long as the old one ran)
    back = t[(t > t_restart) & (data[:, c["safe"]] == 0) & (data[:, c["remote_gain"]] == 1.0)]
    assert back.size and (back[0] - t_restart) * 1e-9 < 1.0, (back[:1] - t_restart) * 1e-9
    st = json.loads((out / "master" / "stats.json").read_text())
    link = st["link"]
    assert link["peer_restarts"] >= 1
    # frames the master received but did not use are all counted by reason
    used_or_counted = (link["accepted"] + link["duplicates"] + link["reordered"] + link["too_old"]
                       + link["stale"] + sum(link["dropped_reasons"].values()))
    assert used_or_counted >= link["samples_received"]


def _forge(session: int, seq: int, value: float, boot: int = 0x1234, peer_boot: int = 0) -> bytes:
    """A slave's SAMPLES frame from incarnation ``boot`` addressed to ``peer_boot``."""
    from hapbridge.bridge.net import protocol

    return protocol.encode(protocol.Frame(protocol.MsgType.SAMPLES, session, 1, 0, seq, time.perf_counter_ns(),
                                          (value, value), boot=boot, peer_boot=peer_boot))


def _fresh(data, c, rows) -> int:
    """Remote samples the site took as fresh on the steps ``rows``."""
    return int(np.sum(data[rows, c["fresh_samples"]]))


def test_one_forged_frame_does_not_lock_out_the_peer(tmp_path):
    """A rogue zenoh session publishes one right-session SAMPLES frame with seq 2**31 - 1:
    the master is not kept safe, and the forged value never reaches its ports."""
    import tomllib

    import zenoh

    from hapbridge.bridge.net.links.zenoh_link import build_config, key_prefix

    out, m_cfg, _, master, slave = _start(tmp_path, link="zenoh")
    cfg = tomllib.loads(m_cfg.read_text())
    try:
        t_end = time.monotonic() + 10.0  # both incarnations, as a sniffer of the wire would learn them
        while not all((out / r / "stats.json").is_file() for r in ("master", "slave")) and time.monotonic() < t_end:
            time.sleep(0.1)
        boot = json.loads((out / "slave" / "stats.json").read_text())["boot"]
        m_boot = json.loads((out / "master" / "stats.json").read_text())["boot"]
        rogue = zenoh.open(build_config(mode="peer", listen=[], connect=cfg["link"]["listen"]))
        try:
            pub = rogue.declare_publisher(f"{key_prefix('demo', cfg['session'])}/s2m")
            time.sleep(0.5)
            t_forged = time.perf_counter_ns()
            pub.put(_forge(cfg["session"], 2**31 - 1, 77.0, boot=boot, peer_boot=m_boot))  # seq far ahead
            pub.put(_forge(cfg["session"], 2**31 - 1, 77.0, boot=boot ^ 1, peer_boot=m_boot))  # another incarnation
            pub.put(_forge(cfg["session"], 2**31 - 1, 77.0, boot=boot))  # the peer's, addressed to no one
            time.sleep(2.0)
        finally:
            rogue.close()
    finally:
        codes = stop_sites(master, slave)
    assert codes == [0, 0], master.log_text()
    data, c, _ = load_records(out / "master")
    st = json.loads((out / "master" / "stats.json").read_text())
    t_stop = min([e["t_ns"] for e in st["safety"]["events"] if e["kind"] == "shutdown"] or [np.inf])
    t = data[:, c["t_ns"]]
    after = (t > t_forged) & (t < t_stop)
    # the real peer's samples are still taken after the forged one (the defect: none for ~25 days,
    # the master safe on 98 % of the following steps); ~2000 in the 2 s on a quiet machine, a
    # loaded one loses some to zenoh's delivery gaps and the watchdog trips they cause (a busy
    # CI runner: 17 % of the steps safe; beside a second daemon pair: up to 84 %)
    assert after.sum() > 1000 and _fresh(data, c, after) >= 200
    assert np.mean(data[after, c["safe"]]) < 0.9
    assert np.nanmax(np.abs(data[after, c["f_mc_n[0]"]])) < 20.0  # 77 N x 0.5 + 77 N x 0.5 never arrived
    dropped = st["link"]["dropped_reasons"]
    assert dropped["seq_jump"] >= 1 and dropped["unknown_boot"] >= 1 and dropped["not_paired"] >= 1


def test_stray_tcp_connections_neither_displace_the_peer_nor_receive_samples(tmp_path):
    """Connect to the master's port every 2 ms for 2 s without sending a byte: no watchdog
    trip on either site, no reconnect, the strays are closed and counted, and an idle
    stray socket receives nothing."""
    import tomllib

    out, m_cfg, _, master, slave = _start(tmp_path)
    host, port = tomllib.loads(m_cfg.read_text())["link"]["listen"].rsplit(":", 1)
    held = socket.create_connection((host, int(port)))
    held.settimeout(0.5)
    try:
        t_end = time.monotonic() + 2.0
        made = 0
        while time.monotonic() < t_end:
            s = socket.create_connection((host, int(port)))
            s.close()
            made += 1
            time.sleep(0.002)
        try:
            got = held.recv(65536)
        except socket.timeout:
            got = b""
        time.sleep(0.5)
    finally:
        held.close()
        codes = stop_sites(master, slave)
    assert codes == [0, 0]
    assert got == b""  # nothing streamed to a socket that never identified itself
    stats = {role: json.loads((out / role / "stats.json").read_text()) for role in ("master", "slave")}
    stalls = sum(st["safety"]["loop_stalls"] for st in stats.values())
    for role, st in stats.items():
        # one connection from start to end: the peer was never displaced
        assert st["link"]["link_stats"]["connects"] == 1 and st["link"]["link_stats"]["reconnects"] == 0
        # (a loaded machine may stall a loop; only then may a watchdog trip)
        assert st["safety"]["watchdog_trips"] <= stalls, (role, st["safety"]["events"][:5])
    ls = json.loads((out / "master" / "stats.json").read_text())["link"]["link_stats"]
    # every stray is closed and counted (~1000 made on a quiet runner, 58 on a starved CI one)
    assert made >= 20 and ls["handshake_failed"] + ls["handshake_timeout"] + ls.get("handshake_refused", 0) \
        >= 0.9 * made, (made, ls)


def test_a_killed_site_leaves_an_auditable_record(tmp_path):
    """SIGKILL both sites mid run: the records up to about a second before the kill and a
    recent stats.json are on disk, and hapbridge audit runs on them."""
    out, _, _, master, slave = _start(tmp_path)
    try:
        time.sleep(3.0)
        t_kill = time.perf_counter_ns()
        for s in (master, slave):
            os.kill(s.proc.pid, signal.SIGKILL)
    finally:
        for s in (master, slave):
            s.wait(10)
    for role in ("master", "slave"):
        data, c, meta = load_records(out / role)
        assert (t_kill - data[-1, c["t_ns"]]) * 1e-9 < 1.0, role
        st = json.loads((out / role / "stats.json").read_text())  # complete JSON, refreshed during the run
        assert st["loop"]["steps"] > 1000
    result, _, _ = audit(out / "master", out / "slave")
    assert result["overlap_s"] > 1.5 and result["passive"]


def _stat(pid: int) -> list[str] | None:
    """Fields of /proc/<pid>/stat after the command name (state, ppid, ...); None once gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def _children(pid: int) -> list[int]:
    return [int(d.name) for d in Path("/proc").iterdir()
            if d.name.isdigit() and (st := _stat(int(d.name))) is not None and st[1] == str(pid)]


def _running(pid: int) -> bool:
    st = _stat(pid)
    return st is not None and st[0] not in ("Z", "X")


def test_a_killed_site_with_rerun_on_leaves_its_recording_to_its_rerun_process(tmp_path):
    """SIGKILL both sites mid run with rerun saving: each site's rerun process reads what it
    was sent to the end, finishes run.rrd and exits; the recording is readable."""
    rerun_chunk = pytest.importorskip("rerun.chunk")
    out, _, _, master, slave = _start(tmp_path, rerun="save")
    try:
        time.sleep(3.0)
        feeders = {s: _children(s.proc.pid) for s in (master, slave)}
        assert all(len(v) == 1 for v in feeders.values()), feeders
        for s in (master, slave):
            os.kill(s.proc.pid, signal.SIGKILL)
    finally:
        for s in (master, slave):
            s.wait(10)
    t_end = time.monotonic() + 30.0
    left = [p for v in feeders.values() for p in v]
    while left and time.monotonic() < t_end:
        left = [p for p in left if _running(p)]
        time.sleep(0.05)
    assert not left, f"rerun processes outlived their sites by 30 s: {left}"
    import warnings

    warnings.simplefilter("ignore")  # a streamed .rrd has no footer
    for role in ("master", "slave"):
        data, c, _ = load_records(out / role)
        rrd = rerun_chunk.RrdReader(str(out / role / "run.rrd"))
        rows = sum(ch.num_rows for ch in rrd.stream().to_chunks() if str(ch.entity_path) == f"/{role}/port0/pos_m")
        # readable after the kill and never ahead of the records; the chunks still queued for
        # the pipe (up to the backlog, 2000 rows behind in a loaded CI run) die with the site --
        # that the child keeps everything it received is exact in test_rerun_feeder.py
        assert 500 <= rows <= data.shape[0], (role, rows, data.shape[0])


def test_unwritable_output_is_refused_before_anything_starts(tmp_path):
    f = tmp_path / "a_file"
    f.write_text("x")
    m_cfg, _ = launch.site_configs(tmp_path / "cfg", link="tcp", rerun="save")
    for out in (f / "sub", Path("/proc/hapbridge-out")):
        p = subprocess.run([sys.executable, "-m", "hapbridge.cli", "run", "--config", str(m_cfg), "--out", str(out),
                            "--duration", "1"], capture_output=True, text=True, timeout=60)
        assert p.returncode == 2, p.stderr
        assert "Traceback" not in p.stderr and "--out" in p.stderr and "writable" in p.stderr


def test_a_refused_second_daemon_leaves_the_first_ones_recording_alone(tmp_path):
    out = tmp_path / "run"
    m_cfg, s_cfg = launch.site_configs(out, link="tcp", rerun="save", watchdog_ms=WATCHDOG_MS)
    master = launch.SiteProcess(m_cfg, out / "master", launch.control_socket_of(m_cfg))
    slave = launch.SiteProcess(s_cfg, out / "slave", launch.control_socket_of(s_cfg))
    try:
        assert launch.wait_connected([master, slave], 30.0)
        p = subprocess.run([sys.executable, "-m", "hapbridge.cli", "run", "--config", str(m_cfg), "--out",
                            str(out / "master"), "--duration", "1"], capture_output=True, text=True, timeout=60)
        assert p.returncode == 2 and "in use" in p.stderr and "Traceback" not in p.stderr
        time.sleep(1.0)
    finally:
        codes = stop_sites(master, slave)
    assert codes == [0, 0]
    import rerun.chunk

    chunks = rerun.chunk.RrdReader(str(out / "master" / "run.rrd")).stream().to_chunks()
    assert sum(ch.num_rows for ch in chunks if not ch.is_static) > 1000


STALLS_MS = (5, 20, 50, 90, 150, 400, 1000, 2000)


@pytest.mark.parametrize("link", ["tcp", "zenoh"])
def test_stall_sweep_never_steps_a_command_and_never_uses_a_stale_sample(tmp_path, link):
    """Freeze the slave, then the master, for 5 ms to 2 s each (SIGSTOP / SIGCONT) mid
    contact: on both sites no command moves by more than the slew limit in one period,
    and no step outside the safe state uses a sample older than the watchdog."""
    out, _, _, master, slave = _start(tmp_path, link=link)
    try:
        assert _wait_contact(master), master.log_text()
        for site in (slave, master):
            for ms in STALLS_MS:
                time.sleep(0.35)
                freeze(site, ms * 1e-3)
        time.sleep(0.5)
    finally:
        codes = stop_sites(master, slave)
    assert codes == [0, 0], master.log_text() + slave.log_text()
    for role in ("master", "slave"):
        data, c, _ = load_records(out / role)
        assert _command_steps(data, c) <= SLEW_N + 1e-9, role
        assert _stale_used(data, c) == 0, role
        st = json.loads((out / role / "stats.json").read_text())
        assert st["safety"]["loop_stalls"] >= 4, (role, st["safety"]["loop_stalls"])  # 20 ms and up are stalls
        assert np.isfinite(data[:, c["cmd_n[0]"]]).all()


def test_a_full_disk_stops_the_records_not_the_loop(tmp_path):
    """The master writes into a 256 KiB tmpfs (its own mount namespace): the records stop
    with an event when it fills up, the loop goes on (the slave keeps hearing it), and the
    run ends with exit status 6, a clear message, a complete stats.json and readable
    records up to the failure."""
    probe = subprocess.run(["unshare", "-m", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"no mount namespaces here: {probe.stderr.decode().strip()}")
    out = tmp_path / "run"
    m_cfg, s_cfg = launch.site_configs(out, link="tcp", rerun="save", watchdog_ms=WATCHDOG_MS)
    slave = launch.SiteProcess(s_cfg, out / "slave", launch.control_socket_of(s_cfg))
    saved = tmp_path / "saved"
    master = master_on_a_full_disk(m_cfg, tmp_path / "small", saved)
    slave.stop()
    assert slave.wait(20) == 0
    if master.returncode == 97:
        pytest.skip(f"cannot mount a tmpfs here: {master.stderr.strip()}")
    assert master.returncode == 6, master.stderr
    assert "recording stopped" in master.stderr and "Traceback" not in master.stderr
    assert "holds every step before that" in master.stderr
    # a complete stats.json (the one written before the disk filled): never a half-written one
    st = json.loads((saved / "master" / "stats.json").read_text())
    assert st["role"] == "master" and st["session"]
    data, c, _ = load_records(saved / "master")  # readable up to the failure
    assert data.shape[0] > 100
    sd, sc, _ = load_records(out / "slave")
    t = sd[:, sc["t_ns"]]
    fresh = sd[:, sc["fresh_samples"]] > 0
    # the master kept stepping and sending long after its disk was full
    assert (t[fresh].max() - data[-1, c["t_ns"]]) * 1e-9 > 2.0


def test_a_spoofed_liveliness_token_gets_no_samples(tmp_path):
    """zenoh without TLS: a rogue session declares the slave's liveliness token and listens
    on the master's key. The master's link says 'connected', but no peer said HELLO, so the
    master sends no sample and stays safe."""
    import tomllib

    import zenoh

    from hapbridge.bridge.net import protocol
    from hapbridge.bridge.net.links.zenoh_link import build_config, key_prefix

    out = tmp_path / "run"
    m_cfg, _ = launch.site_configs(out, link="zenoh", rerun="off", watchdog_ms=WATCHDOG_MS,
                                   overrides={"master": {"loop": {"wait_peer_s": 0.0}}})
    cfg = tomllib.loads(m_cfg.read_text())
    master = launch.SiteProcess(m_cfg, out / "master", launch.control_socket_of(m_cfg))
    got = []
    try:
        t_end = time.monotonic() + 20.0
        while master.status() is None and time.monotonic() < t_end:
            time.sleep(0.1)
        rogue = zenoh.open(build_config(mode="peer", listen=[], connect=cfg["link"]["listen"]))
        prefix = key_prefix("demo", cfg["session"])
        try:
            token = rogue.liveliness().declare_token(f"{prefix}/alive/slave")
            sub = rogue.declare_subscriber(f"{prefix}/m2s", lambda s: got.append(s.payload.to_bytes()))
            hello_sub = rogue.declare_subscriber(f"{prefix}/hello/*", lambda s: got.append(s.payload.to_bytes()))
            time.sleep(2.0)
            status = master.status()
            sub.undeclare()
            hello_sub.undeclare()
            token.undeclare()
        finally:
            rogue.close()
    finally:
        master.stop()
        code = master.wait(20)
    assert code == 0, master.log_text()
    assert status["connected"] and status["safe"]  # the token is seen, the peer is not trusted
    types = [protocol.decode(d).type for d in got]
    assert protocol.MsgType.SAMPLES not in types and protocol.MsgType.HELLO in types
    st = json.loads((out / "master" / "stats.json").read_text())
    assert st["loop"]["samples_held_back"] > 1000 and st["link"]["peer_boot"] is None


def test_sites_with_a_pre_shared_key_refuse_frames_without_it(tmp_path):
    """Both sites authenticate every frame with the key of psk_file; a rogue's frame
    without the tag is refused ('auth'), and the two sites run as usual."""
    import secrets
    import tomllib

    import zenoh

    from hapbridge.bridge.net.links.zenoh_link import build_config, key_prefix

    psk = tmp_path / "lab.psk"
    psk.write_text(secrets.token_hex(32) + "\n")
    out, m_cfg, _, master, slave = _start(tmp_path, link="zenoh",
                                          overrides={r: {"link": {"psk_file": str(psk)}} for r in ("master", "slave")})
    cfg = tomllib.loads(m_cfg.read_text())
    try:
        rogue = zenoh.open(build_config(mode="peer", listen=[], connect=cfg["link"]["listen"]))
        try:
            pub = rogue.declare_publisher(f"{key_prefix('demo', cfg['session'])}/s2m")
            time.sleep(0.5)
            t_rogue = time.perf_counter_ns()
            for k in range(5):
                pub.put(_forge(cfg["session"], 10 + k, 77.0))
            time.sleep(1.0)
        finally:
            rogue.close()
    finally:
        codes = stop_sites(master, slave)
    assert codes == [0, 0], master.log_text()
    st = json.loads((out / "master" / "stats.json").read_text())
    ss = json.loads((out / "slave" / "stats.json").read_text())
    assert st["link"]["rejected_reasons"].get("auth", 0) >= 5
    # the sites ran as usual: the tagged frames are taken both ways (~2000 each way in the 2 s,
    # > 600 on a loaded CI runner), after the rogue's frames as before them, and the rogue's
    # value never reaches the master's ports. Not the master's safe share: zenoh's delivery gaps
    # on a loaded runner trip the watchdog (75 % of the steps safe in one CI run, 6 trips) while
    # every rogue frame was refused
    data, c, _ = load_records(out / "master")
    t = data[:, c["t_ns"]]
    assert st["link"]["accepted"] > 300 and ss["link"]["accepted"] > 300
    assert _fresh(data, c, t > t_rogue) >= 200
    assert np.nanmax(np.abs(data[:, c["f_mc_n[0]"]])) < 20.0  # 77 N x 0.5 + 77 N x 0.5 never arrived
    a, _, _ = audit(out / "master", out / "slave")
    assert a["passive"]
