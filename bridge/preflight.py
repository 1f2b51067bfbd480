"""Checks a site makes before it creates any file or opens any device.

Each check raises :class:`~hapbridge.errors.ConfigError` naming the key, the
value and what to do, so a daemon that cannot run says so at once (exit 2)
and leaves nothing behind -- in particular not a truncated recording of
another daemon that is already running with the same folder.

- :func:`check_out_dir`: the output folder is (or can be made) a writable
  folder: the deepest existing ancestor is a folder where a file can be
  created (tried with a temporary file that is removed again).
- :func:`check_control_socket`: no running daemon answers on the control socket.
- :func:`check_listen_ports`: the TCP ports this site listens on are free.
- :func:`check_site`: all three, in that order (what ``hapbridge run`` and the
  daemon call first).
- :func:`check_buildable`: every device, the link and the site built (never opened)
  and dropped, so ``hapbridge run`` refuses a bad device option or ``[link]`` key
  before it creates ``daemon.log``.

``hapbridge check`` (:func:`run_checks`) reports instead of raising, one
:class:`Finding` per check: the three above; the link (it can be built, its
peer answers); every device built, the site built on them, opened
(configured, never active) and read for a second at the loop's rate (measured
rate, position and force ranges, faults); SCHED_FIFO and memory locking tried
as the daemon asks for them; the clock source. :func:`exit_code` is what
``hapbridge run`` would exit with.
"""

from __future__ import annotations

import os
import socket
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hapbridge.bridge.runtime.control_socket import answers
from hapbridge.errors import ConfigError


def check_out_dir(path: Path, key: str = "out_dir") -> None:
    """Refuse an output folder that is not, and cannot become, a writable folder."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(key, str(path), "is not a folder (a file of that name exists); give a writable folder")
    ancestor = path
    while not ancestor.exists():
        if ancestor.parent == ancestor:
            break
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise ConfigError(key, str(path), f"cannot be created: {ancestor} is not a folder; give a writable folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".hapbridge-write-test-", dir=ancestor)
    except OSError as exc:
        raise ConfigError(key, str(path), f"is not writable ({exc.strerror} in {ancestor}); give a writable "
                                          "folder") from None
    os.close(fd)
    os.unlink(probe)


def check_control_socket(path: Path) -> None:
    """Refuse a control socket a running daemon answers on."""
    path = Path(path)
    if (path.exists() or path.is_symlink()) and answers(path):
        raise ConfigError("control_socket", str(path), "is in use by a running daemon; stop it first "
                                                       "(hapbridge stop --socket ...) or give another control_socket")


def listen_addresses(link: Mapping[str, Any], role: str) -> list[tuple[str, int]]:
    """The (host, port) TCP addresses a site's link listens on."""
    from hapbridge.bridge.net.links.tcp import DEFAULT_HOST, DEFAULT_PORT, parse_address

    kind = link.get("kind")
    out = []
    if kind == "tcp":
        listen = link.get("listen")
        if listen is None and link.get("connect") is None and role == "master":
            listen = f"{DEFAULT_HOST}:{DEFAULT_PORT}"
        if listen is not None:
            out.append(parse_address("link.listen", listen))
    elif kind == "zenoh":
        from hapbridge.bridge.net.links.zenoh_link import DEFAULT_PEER_ENDPOINT

        endpoints = link.get("listen")
        if endpoints is None and not link.get("connect") and link.get("mode", "peer") == "peer" and role == "master":
            endpoints = [DEFAULT_PEER_ENDPOINT]
        for ep in [endpoints] if isinstance(endpoints, str) else (endpoints or []):
            if not isinstance(ep, str):
                raise ConfigError("link.listen", endpoints, "must be a zenoh endpoint or a list of them "
                                                            "(\"tcp/HOST:PORT\")")
            proto, _, addr = ep.partition("/")
            if proto in ("tcp", "tls") and ":" in addr:
                out.append(parse_address("link.listen", addr.split("#")[0]))
    return out


def check_listen_ports(link: Mapping[str, Any], role: str) -> None:
    """Refuse a link whose listening TCP port is taken (another daemon, another program)."""
    for host, port in listen_addresses(link, role):
        if port == 0:
            continue
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        s = socket.socket(family, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            raise ConfigError("link.listen", f"{host}:{port}", f"cannot be bound ({exc.strerror}): another daemon "
                                                              "or program holds the port; stop it or choose "
                                                              "another port") from None
        finally:
            s.close()


def check_site(cfg) -> None:
    """The start-up checks of a :class:`~hapbridge.bridge.config.SiteConfig`: output
    folder, control socket, listening ports (each raises :class:`ConfigError`)."""
    check_out_dir(cfg.out_dir, cfg.out_dir_key)
    check_control_socket(cfg.control_socket)
    check_listen_ports(cfg.link, cfg.role)


def check_buildable(cfg) -> None:
    """Build every device, the link and the site of ``cfg`` as the daemon will, open
    nothing (no device talked to, no socket, no file) and drop them again.

    The values a :class:`~hapbridge.bridge.config.SiteConfig` carries through unread
    (each device's ``options``, the ``[link]`` table) are checked by the objects they
    build; this raises every :class:`ConfigError` the daemon's build would, before
    ``hapbridge run`` creates its first file (``daemon.log``).
    """
    from hapbridge.bridge.net.links import make_link, psk_of
    from hapbridge.bridge.runtime.sender import Outbox
    from hapbridge.bridge.runtime.site import Site
    from hapbridge.drivers import registry

    devices = []
    try:
        for i, d in enumerate(cfg.devices):
            try:
                devices.append(registry.create(d.type, d.options))
            except ConfigError as exc:
                raise ConfigError(f"devices[{i}].options ({d.name})", exc.value, f"{exc.key}: {exc.rule}") from None
        make_link({"session_id": cfg.session, **cfg.link}, role=cfg.role)
        Site(cfg, devices, Outbox(), key=psk_of(cfg.link))
    finally:
        for dev in devices:
            dev.close()


# --- hapbridge check: everything a site needs, reported rather than raised ---------------

OK, WARN, FAIL = "ok", "warn", "FAIL"
GOOD_CLOCKSOURCES = ("tsc", "kvm-clock", "arch_sys_counter", "hyperv_clocksource_tsc_page")
"""Clock sources whose reads cost tens of nanoseconds (the loop polls the clock while it spins)."""
CLOCKSOURCE = Path("/sys/devices/system/clocksource/clocksource0")


@dataclass(frozen=True)
class Finding:
    """One result of :func:`run_checks`.

    Attributes
    ----------
    level : {"ok", "warn", "FAIL"}
        ``FAIL``: the site would not run; ``warn``: it would run, worse than it could.
    what : str
        What was checked (``out_dir``, ``devices[0] falcon-0 (sensorized)``, ``realtime``...).
    detail : str
    fix : str
        How to fix it (warnings and failures).
    exit_code : int
        For a failure: the exit status ``hapbridge run`` would end with
        (:mod:`hapbridge.errors`); 0 otherwise.
    """

    level: str
    what: str
    detail: str
    fix: str = ""
    exit_code: int = 0


def _fail(what: str, exc: BaseException, fix: str = "") -> Finding:
    return Finding(FAIL, what, str(exc), fix, getattr(exc, "exit_code", 5))


def site_findings(cfg) -> list[Finding]:
    """:func:`check_out_dir`, :func:`check_control_socket`, :func:`check_listen_ports` as findings."""
    out = []
    for what, check, ok in (
            ("out_dir", lambda: check_out_dir(cfg.out_dir, cfg.out_dir_key), f"{cfg.out_dir} is writable"),
            ("control socket", lambda: check_control_socket(cfg.control_socket), f"{cfg.control_socket} is free"),
            ("link.listen", lambda: check_listen_ports(cfg.link, cfg.role),
             ", ".join(f"{h}:{p}" for h, p in listen_addresses(cfg.link, cfg.role)) + " free to listen"
             if listen_addresses(cfg.link, cfg.role) else "this site does not listen")):
        try:
            check()
            out.append(Finding(OK, what, ok))
        except ConfigError as exc:
            out.append(_fail(what, exc))
    return out


def _peer_endpoints(link) -> tuple[list[tuple[str, int]], bool]:
    """The TCP (host, port) a built link connects to, and whether failing to reach them
    stops the site (a zenoh client fails at once; a peer or the TCP link retries)."""
    link = getattr(link, "inner", link)  # a FaultyLink wraps the real one
    addr = getattr(link, "connect_addr", None)
    if addr is not None:
        return [tuple(addr)], False
    out = []
    for ep in getattr(link, "connect", None) or []:
        proto, _, rest = ep.partition("/")
        if proto in ("tcp", "tls") and ":" in rest:
            host, _, port = rest.split("#")[0].rpartition(":")
            out.append((host.strip("[]"), int(port)))
    return out, getattr(link, "mode", "peer") == "client"


DOCUMENTATION_NETS = ("192.0.2.0/24", "198.51.100.0/24", "203.0.113.0/24", "2001:db8::/32")
"""Address blocks reserved for examples (RFC 5737, RFC 3849): placeholders, never a peer."""


def is_documentation_address(host: str) -> bool:
    """True for an address in :data:`DOCUMENTATION_NETS` (names are not resolved)."""
    import ipaddress

    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        return False
    return any(addr in ipaddress.ip_network(n) for n in DOCUMENTATION_NETS)


def link_findings(cfg, *, timeout_s: float = 1.0) -> list[Finding]:
    """The link can be built from ``[link]``, and every peer it connects to answers a TCP connect."""
    from hapbridge.bridge.net.links import make_link

    try:
        link = make_link({"session_id": cfg.session, **cfg.link}, role=cfg.role)
    except ConfigError as exc:
        return [_fail("link", exc)]
    kind = cfg.link.get("kind")
    endpoints, required = _peer_endpoints(link)
    if not endpoints:
        return [Finding(OK, "link", f"{kind}: waits for the peer to connect")]
    out = []
    for host, port in endpoints:
        what = f"link peer {host}:{port}"
        if is_documentation_address(host):
            out.append(Finding(FAIL, what, "a documentation address (the lab configs' placeholder): the site would "
                               "never reach its peer", "set the peer PC's address in [link] connect", 2))
            continue
        try:
            with socket.create_connection((host, port), timeout=timeout_s):
                pass
            out.append(Finding(OK, what, f"{kind}: answers a TCP connect"))
        except OSError as exc:
            why = exc.strerror or type(exc).__name__
            if required:
                out.append(Finding(FAIL, what, f"{kind} client: unreachable ({why}); the site would stop at once",
                                   "start the zenoh router there (`hapbridge router --listen ...`), or fix the "
                                   "address / the firewall", 4))
            else:
                out.append(Finding(WARN, what, f"{kind}: unreachable now ({why}); the site would wait for it in the "
                                   "safe state", "start the other site, or fix the address / the firewall "
                                   f"(`nc -vz {host} {port}` from here)"))
    return out


def _axes(lo, hi, unit: str) -> str:
    return " ".join(f"{'xyz'[k] if len(lo) <= 3 else k} [{lo[k]:+.4g}, {hi[k]:+.4g}]" for k in range(len(lo))) + f" {unit}"


def device_findings(cfg, *, seconds: float = 1.0, clock=time.perf_counter_ns) -> list[Finding]:
    """Build every device, build the site on them (the checks the daemon makes), open them
    (configured: no force), read them at the loop's rate for ``seconds``, close them."""
    from hapbridge.bridge.runtime.sender import Outbox
    from hapbridge.bridge.runtime.site import Site
    from hapbridge.drivers import registry
    from hapbridge.drivers.hints import hint_for
    from hapbridge.errors import DeviceError, HapbridgeError
    from hapbridge.realtime import wait_until_ns

    labels = [f"devices[{i}] {d.name} ({d.type})" for i, d in enumerate(cfg.devices)]
    devices, out = [], []
    try:
        for i, d in enumerate(cfg.devices):
            try:
                devices.append(registry.create(d.type, d.options))
            except HapbridgeError as exc:
                return out + [_fail(labels[i], exc, hint_for(exc, d.type) or "")]
        try:
            site = Site(cfg, devices, Outbox())
        except HapbridgeError as exc:
            return out + [_fail("devices", exc)]
        if site.plant is not None:
            out.append(plant_finding(cfg, site, seconds=seconds, clock=clock))
        opened = []
        for i, (d, dev) in enumerate(zip(cfg.devices, devices)):
            try:
                dev.open()
                opened.append(i)
            except DeviceError as exc:
                out.append(_fail(labels[i], exc, hint_for(exc, d.type) or ""))
        if not opened:
            return out
        stats = {i: _Reads() for i in opened}
        period = cfg.loop.period_ns
        t0 = deadline = clock()
        end = t0 + int(seconds * 1e9)
        while deadline < end:
            for i in opened:
                stats[i].read(devices[i], clock())
            deadline += period
            wait_until_ns(deadline, cfg.loop.spin_ns(fifo=False), clock)  # this thread: the normal scheduler
        elapsed_s = (clock() - t0) * 1e-9
        for i in opened:
            out.append(stats[i].finding(labels[i], devices[i], cfg.safety, elapsed_s, cfg.loop.rate_hz))
        return out
    finally:
        for dev in devices:
            try:
                dev.close()
            except Exception:  # noqa: BLE001 - closing a half-built device must not hide the finding
                pass


def plant_finding(cfg, site, *, seconds: float, clock=time.perf_counter_ns) -> Finding:
    """Step the slave site on its simulated plant (no peer yet: the reference is held) for
    ``seconds`` of steps and compare the step's cost with the loop period: a PC too slow for
    the team at 1 kHz is told before the run, not by its late steps."""
    import numpy as np

    period = cfg.loop.period_ns
    n = max(50, int(seconds * cfg.loop.rate_hz))
    cost = np.empty(n)
    t = clock()
    for k in range(n):
        t0 = clock()
        site.step(t, 0)
        cost[k] = clock() - t0
        t += period
    p50, p99 = (float(np.percentile(cost, q)) * 1e-3 for q in (50, 99))
    what = f"plant {site.plant.kind} ({site.plant.team.n_robots} robots)"
    detail = (f"{n} site steps on the simulated team: p50 {p50:.0f} us, p99 {p99:.0f} us of the "
              f"{period * 1e-3:.0f} us period")
    if p99 * 1e3 < 0.8 * period:
        return Finding(OK, what, detail)
    return Finding(WARN, what, detail + " (steps that long make the loop late)",
                   "a faster PC, fewer robots or a lower loop.rate_hz; rerun = \"off\" leaves the loop more of the CPU")


class _Reads:
    """What one device gave over the sampling second."""

    def __init__(self) -> None:
        self.samples = 0
        self.new = 0
        self.errors: dict[str, int] = {}
        self.first_error = ""
        self.last_seq = None
        self.status = 0
        self.flagged = {}
        self.pos_lo = self.pos_hi = self.vel_max = self.f_lo = self.f_hi = None
        self.disconnected = False

    def read(self, dev, now_ns: int) -> None:
        from hapbridge.errors import DeviceDisconnectedError, DeviceError

        if self.disconnected:
            return
        try:
            s = dev.read()
        except DeviceError as exc:
            name = type(exc).__name__
            self.errors[name] = self.errors.get(name, 0) + 1
            self.first_error = self.first_error or str(exc)
            self.disconnected = isinstance(exc, DeviceDisconnectedError)
            return
        self.samples += 1
        if s.seq != self.last_seq:
            self.new += 1
            self.last_seq = s.seq
        self.status |= int(s.status)
        for flag in ("FAULT", "SENSOR_MISSING", "NOT_HOMED"):  # STALE: a read between two samples (the rate says it)
            if s.status & getattr(type(s.status), flag):
                self.flagged[flag] = self.flagged.get(flag, 0) + 1
        p = [float(x) for x in s.position_m]
        v = max((abs(float(x)) for x in s.velocity_m_s), default=0.0)
        self.pos_lo = p if self.pos_lo is None else [min(a, b) for a, b in zip(self.pos_lo, p)]
        self.pos_hi = p if self.pos_hi is None else [max(a, b) for a, b in zip(self.pos_hi, p)]
        self.vel_max = v if self.vel_max is None else max(self.vel_max, v)
        if s.force_n is not None:
            f = [float(x) for x in s.force_n]
            self.f_lo = f if self.f_lo is None else [min(a, b) for a, b in zip(self.f_lo, f)]
            self.f_hi = f if self.f_hi is None else [max(a, b) for a, b in zip(self.f_hi, f)]

    def finding(self, label: str, dev, safety, elapsed_s: float, loop_rate_hz: float) -> Finding:
        spec = dev.spec
        rate = self.new / elapsed_s if elapsed_s > 0 else 0.0
        parts = [f"{spec.model}: {self.new} new samples in {elapsed_s:.2f} s = {rate:.0f} Hz "
                 f"(nominal {spec.nominal_rate_hz:.0f} Hz)"]
        if self.pos_lo is not None and self.pos_lo:
            parts.append("position " + _axes(self.pos_lo, self.pos_hi, "m"))
        if self.f_lo is not None:
            parts.append("force " + _axes(self.f_lo, self.f_hi, "N"))
        detail = "; ".join(parts)
        if self.disconnected or not self.samples:
            return Finding(FAIL, label, f"opened, then no reading: {self.first_error or 'no sample'}",
                           "check the cable, the power and the port; `hapbridge devices probe` shows more", 3)
        problems, fixes = [], []
        if self.errors:
            problems.append(f"{sum(self.errors.values())} reads failed ({', '.join(self.errors)}: {self.first_error})")
        if self.new <= 1:
            problems.append("the readings never changed (a stalled device?)")
        elif rate < 0.5 * min(spec.nominal_rate_hz, loop_rate_hz):
            problems.append(f"fewer than half the {min(spec.nominal_rate_hz, loop_rate_hz):.0f} samples per second "
                            "it should give")
        for flag, n in self.flagged.items():
            problems.append(f"{n} samples flagged {flag}")
            if flag == "NOT_HOMED":
                fixes.append("home it (`hapbridge devices home falcon ...`)")
            elif flag == "SENSOR_MISSING":
                fixes.append("check the force sensor's cable, port and calibration file")
        if self.pos_lo is not None and max(max(map(abs, self.pos_lo)), max(map(abs, self.pos_hi))) > \
                safety.max_position_m:
            problems.append(f"a position beyond safety.max_position_m = {safety.max_position_m:g} m: the port would "
                            "start faulted")
            fixes.append("move the device to its workspace centre, or check its homing / units")
        if self.vel_max is not None and self.vel_max > safety.max_velocity_m_s:
            problems.append(f"a velocity beyond safety.max_velocity_m_s = {safety.max_velocity_m_s:g} m/s")
        if problems:
            return Finding(WARN, label, detail + "; " + "; ".join(problems), "; ".join(fixes))
        return Finding(OK, label, detail)


def realtime_findings(cfg) -> list[Finding]:
    """SCHED_FIFO at ``loop.priority``, memory locking, the CPU of ``loop.cpu`` -- each tried
    the way the daemon asks for it, and undone."""
    import threading

    from hapbridge.realtime import lock_memory, memlock_limit, request_fifo

    out = []
    prio = cfg.loop.priority
    if prio > 0:
        result = []
        t = threading.Thread(target=lambda: result.append(request_fifo(prio)))  # dies with its scheduling class
        t.start()
        t.join()
        r = result[0]
        out.append(Finding(OK if r.ok else WARN, "realtime", r.detail if r.ok else
                           f"{r.detail.split(';')[0]}: the loop would run on the normal scheduler, with more late steps",
                           "" if r.ok else "run it as the service (LimitRTPRIO=90), or give the user an rtprio limit "
                           f"(`@hapbridge - rtprio {prio}` in /etc/security/limits.d/hapbridge.conf, log in again)"))
        m = lock_memory(unlock=True)
        limit = memlock_limit()
        out.append(Finding(OK if m.ok else WARN, "memlock",
                           m.detail + f" (RLIMIT_MEMLOCK {'unlimited' if limit is None else f'{limit // 1024} KiB'})",
                           "" if m.ok else "run it as the service (LimitMEMLOCK=infinity), or a memlock line in "
                           "/etc/security/limits.d/hapbridge.conf"))
    else:
        out.append(Finding(OK, "realtime", "loop.priority = 0: the normal scheduler is asked for (no SCHED_FIFO, "
                           "memory not locked)"))
    if cfg.loop.cpu >= 0:
        allowed = os.sched_getaffinity(0)
        if cfg.loop.cpu in allowed:
            out.append(Finding(OK, "loop.cpu", f"CPU {cfg.loop.cpu} is available"))
        else:
            out.append(Finding(WARN, "loop.cpu", f"CPU {cfg.loop.cpu} is not among this process' CPUs "
                               f"{sorted(allowed)}: the loop would not be pinned",
                               "set loop.cpu to one of them, or -1"))
    return out


def clock_findings(clocksource_dir: Path = CLOCKSOURCE, clock=time.perf_counter_ns) -> list[Finding]:
    """The kernel's clock source and what one read of the loop's clock costs."""
    n = 20000
    t0 = clock()
    for _ in range(n):
        clock()
    cost_ns = (clock() - t0) / n
    try:
        current = (clocksource_dir / "current_clocksource").read_text().strip()
        available = (clocksource_dir / "available_clocksource").read_text().split()
    except OSError:
        current, available = "unknown", []
    detail = f"clock source {current}; a read of the loop's clock costs {cost_ns:.0f} ns"
    if current in GOOD_CLOCKSOURCES and cost_ns < 1000:
        return [Finding(OK, "clock", detail)]
    better = [c for c in available if c in GOOD_CLOCKSOURCES]
    fix = (f"switch to {better[0]}: `echo {better[0]} | sudo tee {clocksource_dir}/current_clocksource` (a kernel "
           "that marked the TSC unstable at boot says so in `dmesg`)" if better
           else "this machine has no fast clock source: expect more late steps")
    return [Finding(WARN, "clock", detail + " (slow reads make the deadline wait less precise)", fix)]


def run_checks(cfg, *, seconds: float = 1.0, peer_timeout_s: float = 1.0) -> list[Finding]:
    """Everything ``hapbridge check`` reports, in the order a daemon meets it."""
    out = site_findings(cfg)
    for w in _weights_warnings(cfg):
        out.append(Finding(WARN, "controller", w))
    out += link_findings(cfg, timeout_s=peer_timeout_s)
    out += device_findings(cfg, seconds=seconds)
    out += realtime_findings(cfg)
    out += clock_findings()
    return out


def _weights_warnings(cfg) -> list[str]:
    from hapbridge.bridge.config import check_controller_weights

    return check_controller_weights(cfg.controller, cfg.role) if cfg.channel == "tdpc" else []


def exit_code(findings) -> int:
    """The exit status ``hapbridge run`` would end with: that of the first failure, in the
    order the daemon meets them (configuration, devices, link), else 0."""
    order = {2: 0, 3: 1, 4: 2}
    fails = [f.exit_code for f in findings if f.level == FAIL]
    return min(fails, key=lambda c: order.get(c, 3)) if fails else 0
