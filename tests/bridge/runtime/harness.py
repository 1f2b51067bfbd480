"""Two sites stepped in lock-step on one fake clock, joined by a simulated wire.

The wire moves every frame a site puts in its outbox to the other site's
``on_frame`` after a fixed network delay, optionally dropping, duplicating or
swapping frames with a seeded generator (so tests can compare counters with
what was injected). No threads, no sockets: the loop logic is tested exactly.

Also the two daemon-process procedures the fault tests share with
``bench/bench_faults.py``: a master writing onto a full disk, and how long a
daemon takes to honour SIGTERM.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import threading
import time
import tomllib
from collections import deque
from pathlib import Path

from hapbridge.bridge.config import make_delay_profile, parse_site_config
from hapbridge.bridge.launch import CONFIG_DIR
from hapbridge.bridge.net.links import inproc
from hapbridge.bridge.runtime import lockstep
from hapbridge.bridge.runtime.sender import Outbox
from hapbridge.bridge.runtime.site import Site
from hapbridge.drivers import registry
from hapbridge.sim_devices.clock import FakeClock


def load_template(role: str, channel: str = "tdpc") -> dict:
    """A shipped site config: ``configs/sim_<role>.toml`` (TDPC) or ``configs/arc_<role>.toml``."""
    with (CONFIG_DIR / f"{'sim' if channel == 'tdpc' else 'arc'}_{role}.toml").open("rb") as fh:
        return tomllib.load(fh)


def make_site(data: dict, clock: FakeClock, *, devices=None, clock_sync=None) -> Site:
    cfg = parse_site_config(data, source=Path("test.toml"), overrides={"out_dir": "/tmp/hb-test-unused"})
    if devices is None:
        devices = [registry.create(d.type, d.options, clock=clock) for d in cfg.devices]
    for dev in devices:
        dev.open()
        dev.activate()
    profile = make_delay_profile(cfg.delay, key="delay") if cfg.delay else None
    return Site(cfg, devices, Outbox(), delay_profile=profile, clock_sync=clock_sync, clock=clock)


def reincarnate(site: Site, boot: int) -> None:
    """What a restart changes in a site's identity: a new boot everywhere it is named (its
    frames, its receiver's pairing) and its sequence from 0."""
    site.boot = site._samples.boot = site.receiver.boot = boot
    site.seq_out = 0


class Wire(lockstep.Wire):
    """One direction of :class:`~hapbridge.bridge.runtime.lockstep.Wire` that may also drop,
    duplicate or swap sample frames (a seeded generator, faults on samples only, so the
    counters are exact) or be cut."""

    def __init__(self, src: Site, dst: Site, clock: FakeClock, delay_ns: int = 200_000, *, loss=0.0,
                 duplicate=0.0, reorder=0.0, seed=1) -> None:
        super().__init__(src, dst, clock, delay_ns)
        self.rng = random.Random(seed)
        self.loss, self.duplicate, self.reorder = loss, duplicate, reorder
        self.held = None
        self.cut = False
        self.injected = {"lost": 0, "duplicated": 0, "reordered": 0, "samples_sent": 0}

    def transmit(self, at_ns: int, data: bytes) -> None:
        if self.cut:
            return
        if data[3] != 3:  # not MsgType.SAMPLES: faults only on samples, so the counters are exact
            self.in_flight.append((at_ns, data))
            return
        self.injected["samples_sent"] += 1
        if self.rng.random() < self.loss:
            self.injected["lost"] += 1
            return
        group = [data]
        if self.rng.random() < self.duplicate:
            self.injected["duplicated"] += 1
            group.append(data)
        if self.held is None and self.rng.random() < self.reorder:
            self.held = group
            return
        for d in group:
            self.in_flight.append((at_ns, d))
        if self.held is not None:
            self.injected["reordered"] += 1
            for d in self.held:
                self.in_flight.append((at_ns, d))
            self.held = None


class LinkWire(lockstep.Wire):
    """One direction through a real in-process link (:mod:`hapbridge.bridge.net.links.inproc`:
    the bytes copied into the other end's bounded queue and delivered on that end's own thread,
    as a daemon's link delivers them). Each period waits (on a condition, no sleep) until the
    frames it sent have been delivered; they reach the receiver ``delay_ns`` after they were sent,
    on the fake clock."""

    def __init__(self, src: Site, dst: Site, clock: FakeClock, delay_ns: int, tx, rx) -> None:
        super().__init__(src, dst, clock, delay_ns)
        self.tx = tx
        self.cv = threading.Condition()
        self.sent = self.delivered = 0
        self._at = 0
        rx.set_handler(self._on_bytes)

    def _on_bytes(self, data: bytes, recv_ns: int) -> None:      # the link's thread
        with self.cv:
            self.in_flight.append((self._at, data))
            self.delivered += 1
            self.cv.notify_all()

    def transmit(self, at_ns: int, data: bytes) -> None:
        self._at = at_ns
        if not self.tx.send(data):
            raise AssertionError("the in-process link dropped a frame")
        self.sent += 1

    def enqueue(self) -> None:
        super().enqueue()
        with self.cv:
            if not self.cv.wait_for(lambda: self.delivered == self.sent, timeout=30.0):
                raise AssertionError(f"the in-process link delivered {self.delivered} of {self.sent} frames")


class Pair:
    """A master site and a slave site on one fake clock
    (:class:`~hapbridge.bridge.runtime.lockstep.Lockstep`; unless ``prime``, the HELLOs are not
    exchanged before the first step, as two daemons that start together).

    Every step takes the sites' record chunks into :attr:`rows` (see :meth:`records`),
    unless ``take_records`` is false: then they wait in the recorders for a monitor. With
    ``link = True`` the frames go through a real in-process link (:class:`LinkWire`; no faults);
    :meth:`close` closes it.
    """

    def __init__(self, master_data: dict, slave_data: dict, *, net_delay_ns: int = 200_000, wire_kw=None,
                 master_devices=None, slave_devices=None, clock: FakeClock | None = None,
                 take_records: bool = True, prime: bool = False, link: bool = False) -> None:
        self.clock = clock if clock is not None else FakeClock(1_000_000_000)
        self.master = make_site(master_data, self.clock, devices=master_devices)
        self.slave = make_site(slave_data, self.clock, devices=slave_devices)
        kw = wire_kw or {}
        self.links = ()
        if link:
            a, b = self.links = inproc.pair()
            a.open()
            b.open()
            self.m2s = LinkWire(self.master, self.slave, self.clock, net_delay_ns, a, b)
            self.s2m = LinkWire(self.slave, self.master, self.clock, net_delay_ns, b, a)
        else:
            self.m2s = Wire(self.master, self.slave, self.clock, net_delay_ns, **kw.get("m2s", {}))
            self.s2m = Wire(self.slave, self.master, self.clock, net_delay_ns, **kw.get("s2m", {}))
        self.lockstep = lockstep.Lockstep(self.master, self.slave, self.clock, m2s=self.m2s, s2m=self.s2m,
                                          prime=prime)
        self.period_ns = self.master.period_ns
        self.rows = {"master": [], "slave": []}
        self.take_records = take_records

    @property
    def k(self) -> int:
        return self.lockstep.k

    def close(self) -> None:
        """Close the in-process link (when there is one) and join its threads."""
        for end in self.links:
            end.close()

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.lockstep.step()
            if self.take_records:
                for role, site in (("master", self.master), ("slave", self.slave)):
                    self.rows[role].extend(site.recorder.take())

    def records(self, role: str):
        import numpy as np

        site = self.master if role == "master" else self.slave
        site.recorder.flush_partial()
        chunks = self.rows[role] + site.recorder.take()
        self.rows[role] = chunks
        data = np.concatenate(chunks) if chunks else np.zeros((0, len(site.columns)))
        return data, {c: i for i, c in enumerate(site.columns)}


class Bus:
    """Several sites of one session on one fake clock, on a shared medium as zenoh is: a
    master's samples reach every slave site, a slave's every master site, and HELLO and BYE
    every other site, ``delay_ns`` later. Each site says HELLO every ``hello_ms`` (the monitor
    thread's period in a daemon); ``mute`` a site (it sends nothing: frozen or gone) with
    :attr:`muted`, ``add`` one at any time (a twin started while the pair runs).
    """

    def __init__(self, clock: FakeClock | None = None, *, delay_ns: int = 200_000, hello_ms: int = 1000) -> None:
        self.clock = clock if clock is not None else FakeClock(1_000_000_000)
        self.delay_ns = delay_ns
        self.hello_ns = hello_ms * 1_000_000
        self.sites: dict[str, Site] = {}
        self.muted: set[str] = set()
        self.in_flight: deque = deque()
        self.rows: dict[str, list] = {}
        self._next_hello: dict[str, int] = {}

    def add(self, name: str, data: dict, **kw) -> Site:
        data = {**data, "link": {"kind": "zenoh"}}  # what the bus stands for (a site judges peers by it)
        site = make_site(data, self.clock, **kw)
        self.sites[name] = site
        self.rows[name] = []
        site.hello(self.clock())
        self._next_hello[name] = self.clock() + self.hello_ns
        return site

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            now = self.clock()
            while self.in_flight and self.in_flight[0][0] <= now:
                t, dst, data = self.in_flight.popleft()
                if dst in self.sites:
                    self.sites[dst].receiver.on_frame(data, t)
            for name, site in self.sites.items():
                if now >= self._next_hello[name]:
                    site.hello(now)
                    self._next_hello[name] = now + self.hello_ns
                site.step(now, 0)
            for name, site in self.sites.items():
                q = site.outbox.q
                while q:
                    item = q.popleft()
                    data = item() if callable(item) else item
                    if name in self.muted:
                        continue
                    announce = data[3] in (1, 2)  # HELLO, BYE
                    for dst, other in self.sites.items():
                        if dst != name and (announce or other.role != site.role):
                            self.in_flight.append((now + self.delay_ns, dst, data))
                self.rows[name].extend(site.recorder.take())
            self.clock.advance_ns(site.period_ns)

    def records(self, name: str):
        import numpy as np

        site = self.sites[name]
        site.recorder.flush_partial()
        self.rows[name] += site.recorder.take()
        data = np.concatenate(self.rows[name]) if self.rows[name] else np.zeros((0, len(site.columns)))
        return data, {c: i for i, c in enumerate(site.columns)}


def delayed_pair(channel: str = "tdpc", delay_s: float = 0.02, **kw) -> Pair:
    """The shipped site configs of ``channel`` as a :class:`Pair` on the fake clock, with a constant
    emulated delay of ``delay_s`` each way on top of the 1 ms network."""
    m, s = load_template("master", channel), load_template("slave", channel)
    m["delay"] = {"backward": {"kind": "constant", "value_s": delay_s}}
    s["delay"] = {"forward": {"kind": "constant", "value_s": delay_s}}
    return Pair(m, s, net_delay_ns=1_000_000, **kw)


def save_site_records(site: Site, rows, folder: Path, offset_ns: int | None = None) -> Path:
    """Write a fake-clock site's records as the daemon does (records.arrow), optionally
    with a constant clock-offset estimate in every row (remote - local, ns)."""
    import numpy as np

    from hapbridge.bridge.runtime.record_file import RecordWriter

    folder.mkdir(parents=True, exist_ok=True)
    rows = np.array(rows, dtype=float)
    col = {c: i for i, c in enumerate(site.columns)}
    if offset_ns is not None:
        rows[:, col["clock_offset_us"]] = offset_ns * 1e-3
        rows[:, col["clock_uncertainty_us"]] = 1.0
    w = RecordWriter(folder / "records.arrow", site.columns, site.meta())
    for k in range(0, rows.shape[0], 500):
        w.write(rows[k:k + 500])
    w.close()
    return folder


def save_old_npz_records(site: Site, rows, folder: Path, *, records_format: int) -> Path:
    """Write records as the earlier daemons did (records.npz, format 1 or 2), to test
    that the audit still reads them."""
    import numpy as np

    from hapbridge.analysis.records import FORMAT1_COLUMNS

    folder.mkdir(parents=True, exist_ok=True)
    cols = list(site.columns)
    keep = [k for k, c in enumerate(cols) if c not in ("step_dt_ms", "remote_age_ms", "clock_offset_us",
                                                       "clock_uncertainty_us") and not c.startswith("slew_limited")]
    cols = [cols[k] for k in keep]
    if records_format == 1:
        back_site = {v: k for k, v in FORMAT1_COLUMNS["site"].items()}
        back_port = {v: k for k, v in FORMAT1_COLUMNS[site.role].items()}
        old = []
        for c in cols:
            if "[" in c:
                name, i = c[:-1].split("[")
                c = f"{back_port.get(name, name)}{i}"
            old.append(back_site.get(c, c))
        cols = old
    arrays = dict(data=np.asarray(rows)[:, keep], columns=np.array(cols), offset=np.zeros((0, 3), dtype=np.int64),
                  role=np.array(site.role), dt_s=np.array(site.dt_s), n_ports=np.array(site.n),
                  session=np.array(site.session), t0_ns=np.array(site.t0_ns or 0, dtype=np.int64),
                  final_offset_ns=np.array(0, dtype=np.int64), offset_valid=np.array(False))
    if records_format == 2:
        arrays["records_format"] = np.array(2)
    np.savez_compressed(folder / "records.npz", **arrays)
    return folder


def master_on_a_full_disk(m_cfg: Path, small: Path, saved: Path, *, size: str = "256k", duration_s: float = 6.0,
                          timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    """``hapbridge run --config m_cfg`` with ``--out`` on a tmpfs of ``size`` mounted at
    ``small`` in its own mount namespace (``unshare -m``: root); what it left is copied to
    ``saved/master`` (the tmpfs goes with the namespace). Exit 97: the tmpfs could not be
    mounted."""
    small.mkdir(parents=True, exist_ok=True)
    saved.mkdir(parents=True, exist_ok=True)
    script = (f"mount -t tmpfs -o size={size} tmpfs {small} || exit 97; "
              f"{sys.executable} -m hapbridge.cli run --config {m_cfg} --out {small}/master --duration {duration_s:g}; "
              f"rc=$?; cp -r {small}/master {saved}/ ; exit $rc")
    return subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, text=True, timeout=timeout_s)


def seconds_to_honour_sigterm(cfg: Path, out: Path, *, start_timeout_s: float = 30.0,
                              exit_timeout_s: float = 10.0) -> tuple[int | None, float | None, str]:
    """Start ``hapbridge run --config cfg --out out --quiet``, send SIGTERM 0.5 s after its
    first stats.json, and return (exit code, seconds from the signal to the exit, stderr);
    (None, None, stderr) when it did not exit within ``exit_timeout_s`` (then it is killed)."""
    p = subprocess.Popen([sys.executable, "-m", "hapbridge.cli", "run", "--config", str(cfg), "--out", str(out),
                          "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t_end = time.monotonic() + start_timeout_s
        while not (out / "stats.json").exists() and time.monotonic() < t_end and p.poll() is None:
            time.sleep(0.05)
        time.sleep(0.5)
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        code = p.wait(exit_timeout_s)
        return code, time.monotonic() - t0, p.stderr.read()
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()
        return None, None, p.stderr.read()


def freeze(site, seconds: float) -> None:
    """SIGSTOP a site daemon (a :class:`~hapbridge.bridge.launch.SiteProcess`) for ``seconds``, then SIGCONT."""
    os.kill(site.proc.pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        os.kill(site.proc.pid, signal.SIGCONT)


def stop_sites(*sites) -> list[int]:
    """Continue (a test may have frozen them) and stop every site still running; their exit codes."""
    for s in sites:
        if s.proc.poll() is None:
            os.kill(s.proc.pid, signal.SIGCONT)
            s.stop()
    return [s.wait(20) for s in sites]

