"""Fixtures for the link tests: free loopback ports, polling waits, TLS material."""

from __future__ import annotations

import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest

WAIT_S = 15.0  # generous: these waits end as soon as the condition holds; CI may be loaded


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def free_port():
    """A function returning a currently free TCP port on 127.0.0.1."""
    return _free_port


def _wait_until(pred, timeout_s: float = WAIT_S, step_s: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return bool(pred())


@pytest.fixture
def wait_until():
    """``wait_until(pred, timeout_s=15) -> bool``: poll until pred() is true."""
    return _wait_until


class Collector:
    """A link handler that records (data, recv_ns) pairs thread-safely (list.append is atomic)."""

    def __init__(self) -> None:
        self.items: list[tuple[bytes, int]] = []

    def __call__(self, data: bytes, recv_ns: int) -> None:
        self.items.append((data, recv_ns))

    @property
    def data(self) -> list[bytes]:
        return [d for d, _ in self.items]


@pytest.fixture
def collector():
    return Collector


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


@pytest.fixture(scope="session")
def tls_certs(tmp_path_factory):
    """A CA, two certificates it signs (master, slave; SAN IP:127.0.0.1) and a rogue
    self-signed certificate, generated with openssl. Returns a dict name -> path."""
    if shutil.which("openssl") is None:
        pytest.fail("openssl is required for the TLS tests")
    d = tmp_path_factory.mktemp("tls")
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _openssl("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
             "-subj", "/CN=hapbridge test CA", cwd=d)
    ext = ("subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n"
           "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n")
    for name in ("master", "slave"):
        _openssl("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}", cwd=d)
        (d / f"{name}.ext").write_text(ext)
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
                 "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext", cwd=d)
    _openssl("req", "-x509", *ec, "-keyout", "rogue.key", "-out", "rogue.pem", "-days", "2",
             "-subj", "/CN=rogue", "-addext", "subjectAltName=IP:127.0.0.1", cwd=d)
    return {p.stem + p.suffix.replace(".", "_"): str(p) for p in d.iterdir()}


def _deliver_all(link, frames: dict, received, *, pace_s: float = 0.001, rounds: int = 10,
                 round_wait_s: float = 3.0) -> list:
    """Send ``frames`` (key -> bytes) paced like a 1 kHz loop and re-send the ones
    that did not arrive: zenoh's congestion control DROP may shed frames when a
    loaded CI machine stalls its I/O thread, which is the behaviour we want in
    the loop, not a failure. ``received()`` returns the keys seen so far.
    Returns the keys still missing after ``rounds`` (empty on success)."""
    missing = list(frames)
    for _ in range(rounds):
        for key in missing:
            link.send(frames[key])
            time.sleep(pace_s)
        _wait_until(lambda: set(missing) <= set(received()), round_wait_s)
        seen = set(received())
        missing = [k for k in missing if k not in seen]
        if not missing:
            break
    return missing


@pytest.fixture
def deliver_all():
    return _deliver_all
