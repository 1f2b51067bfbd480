"""Site daemons as OS processes on one host: the demo's two site configs, a
process per site with its log, and the wait until both are connected and
stepping. Used by ``hapbridge demo`` (:mod:`hapbridge.cli.demo`), the
end-to-end tests and the loop benchmark.

Example::

    m_cfg, s_cfg = site_configs(out, link="tcp", delay_ms=20)
    master = SiteProcess(m_cfg, out / "master", control_socket_of(m_cfg))
    slave = SiteProcess(s_cfg, out / "slave", control_socket_of(s_cfg))
    wait_connected([master, slave], 30.0)
"""

from __future__ import annotations

import json
import os
import random
import socket
import subprocess
import sys
import tempfile
import time
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import tomli_w

from hapbridge.bridge.net.links import DEFAULT_LINK
from hapbridge.bridge.runtime.control_socket import request
from hapbridge.errors import ConfigError, HapbridgeError

CONFIG_DIR = resources.files("hapbridge") / "configs"
"""The bundled site configs, read through :mod:`importlib.resources` (a folder on disk for
an ordinary or editable install; use ``.open()`` / ``.read_text()``, which work for any)."""
LINKS = ("zenoh", "tcp")
"""The links the demo can use; the first is :data:`~hapbridge.bridge.net.links.DEFAULT_LINK`."""
CHANNELS = {"tdpc": "sim", "arc": "arc"}
"""Channel kind -> the prefix of its shipped site configs in ``configs/``."""


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def site_configs(out: Path, *, link: str = DEFAULT_LINK, delay_ms: float = 0.0, port: int | None = None,
                 session: int | None = None, master_host: str = "127.0.0.1", rerun: str = "save",
                 watchdog_ms: float = 100.0, faults: dict | None = None, socket_dir: Path | None = None,
                 overrides: dict | None = None, channel: str = "tdpc") -> tuple[Path, Path]:
    """Write the demo's two site configs into ``out`` and return their paths.

    Parameters
    ----------
    out : Path
    link : {"zenoh", "tcp"}
    channel : {"tdpc", "arc"}
        From ``configs/sim_<role>.toml`` (TDPC on point-mass doubles) or
        ``configs/arc_<role>.toml`` (chapter 7: the master-arm double and the
        simulated mobile team).
    delay_ms : float
        Constant emulated delay added in each direction (ms).
    port : int, optional
        The master's listening port (default: a free one).
    session : int, optional
    master_host : str
        The address the master listens on and the slave connects to.
    rerun : str
        ``[monitor] rerun`` of both sites.
    watchdog_ms : float
    faults : dict, optional
        ``[link.faults]`` of the slave site's link (injected on what it sends
        and receives, see :mod:`hapbridge.bridge.net.links.faults`).
    socket_dir : Path, optional
        Where the control sockets go (short paths; default ``out``).
    overrides : dict, optional
        ``{"master": {...}, "slave": {...}}`` top-level tables merged into each config.
    """
    if link not in LINKS:
        raise ConfigError("--link", link, f"must be one of {list(LINKS)}")
    if channel not in CHANNELS:
        raise ConfigError("--channel", channel, f"must be one of {list(CHANNELS)}")
    if not (delay_ms >= 0 and delay_ms < 5000):
        raise ConfigError("--delay-ms", delay_ms, "must be >= 0 and < 5000")
    out.mkdir(parents=True, exist_ok=True)
    port = port or free_port(master_host)
    session = session if session is not None else random.randrange(1, 2**31)
    if socket_dir is None:  # unix socket paths must stay short (< 100 characters)
        socket_dir = out if len(str(out)) < 80 else Path(tempfile.mkdtemp(prefix="hb-"))
    paths = []
    for role in ("master", "slave"):
        with (CONFIG_DIR / f"{CHANNELS[channel]}_{role}.toml").open("rb") as fh:
            cfg: dict[str, Any] = tomllib.load(fh)
        cfg["session"] = session
        if link == "tcp":
            cfg["link"] = ({"kind": "tcp", "listen": f"{master_host}:{port}"} if role == "master"
                           else {"kind": "tcp", "connect": f"{master_host}:{port}"})
        else:
            ep = [f"tcp/{master_host}:{port}"]
            cfg["link"] = {"kind": "zenoh", "mode": "peer", "namespace": "demo", "lease_ms": 500,
                           **({"listen": ep} if role == "master" else {"connect": ep})}
        if faults and role == "slave":
            cfg["link"]["faults"] = dict(faults)
        direction = "backward" if role == "master" else "forward"
        cfg["delay"] = {direction: {"kind": "constant", "value_s": delay_ms * 1e-3}}
        cfg.setdefault("safety", {})["watchdog_ms"] = float(watchdog_ms)
        cfg.setdefault("monitor", {})["rerun"] = rerun
        cfg["out_dir"] = str(out / role)
        cfg["control_socket"] = str(socket_dir / f"{role}.sock")
        for k, v in ((overrides or {}).get(role) or {}).items():
            if isinstance(v, dict) and isinstance(cfg.get(k), dict):
                cfg[k] = {**cfg[k], **v}
            else:
                cfg[k] = v
        p = out / f"{role}.toml"
        p.write_text(f"# generated by hapbridge demo ({channel}, {link}, emulated delay {delay_ms} ms each way)\n"
                     + tomli_w.dumps(cfg))
        paths.append(p)
    return paths[0], paths[1]


def control_socket_of(config: Path) -> Path:
    """The control socket named in a generated site config."""
    with Path(config).open("rb") as fh:
        return Path(tomllib.load(fh)["control_socket"])


class SiteProcess:
    """One site daemon in its own OS process."""

    def __init__(self, config: Path, out: Path, socket_path: Path, *, extra_args: list[str] | None = None,
                 env: dict | None = None, prefix: list[str] | None = None) -> None:
        self.config = config
        self.out = out
        self.socket_path = socket_path
        out.mkdir(parents=True, exist_ok=True)
        self.log_path = out / "daemon.log"
        self.log = self.log_path.open("w")
        cmd = (prefix or []) + [sys.executable, "-m", "hapbridge.cli", "run", "--config", str(config),
                                "--out", str(out)] + (extra_args or [])
        self.proc = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     env={**os.environ, **(env or {})})

    def status(self) -> dict | None:
        try:
            return json.loads(request(self.socket_path, "status", timeout_s=1.0))
        except (HapbridgeError, ValueError):
            return None

    def stop(self) -> bool:
        """Ask the daemon to stop; True when it acknowledged."""
        try:
            return request(self.socket_path, "stop", timeout_s=2.0) == "ok"
        except HapbridgeError:
            return False

    def wait(self, timeout_s: float) -> int:
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.terminate()
            try:
                return self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                return self.proc.wait()
        finally:
            self.log.close()

    def log_text(self) -> str:
        try:
            return self.log_path.read_text()
        except OSError:
            return ""


def wait_connected(sites: list[SiteProcess], timeout_s: float) -> bool:
    """Wait until every site answers on its control socket, has a peer and runs steps."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if any(s.proc.poll() is not None for s in sites):
            return False
        st = [s.status() for s in sites]
        if all(x is not None and x.get("connected") and not x.get("safe") for x in st):
            return True
        time.sleep(0.1)
    return False


