"""The local control socket of a running daemon, and ``hapbridge stop``.

Each daemon listens on a unix stream socket (``control_socket`` in its config,
default ``OUT_DIR/control.sock``; permissions 0600). One line per request:

- ``stop`` -> e-stop: zero forces, close devices, flush records and stats, exit 0;
  answers ``ok``;
- ``status`` -> one JSON line (role, the peer sentence, paired, steps, safe, watchdog
  trips, session, boots, refusals: :meth:`hapbridge.bridge.runtime.daemon.Daemon.status`).

Example::

    hapbridge stop --socket out/demo/master/control.sock
    hapbridge stop --config configs/lab_master.toml
"""

from __future__ import annotations

import json
import os
import socket
import threading
from collections.abc import Callable
from pathlib import Path

from hapbridge.errors import HapbridgeError


class ControlServer(threading.Thread):
    """Serve the control socket on a thread.

    Parameters
    ----------
    path : Path
    on_stop : callable
        ``on_stop(reason)``, called on a ``stop`` request.
    status : callable
        Returns a JSON-able dict for ``status``.
    """

    def __init__(self, path: Path, on_stop: Callable[[str], None], status: Callable[[], dict]) -> None:
        super().__init__(name="hapbridge-control", daemon=True)
        self.path = Path(path)
        self.on_stop = on_stop
        self.status = status
        self._closing = threading.Event()
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        if self.path.exists() or self.path.is_symlink():
            if answers(self.path):
                self.sock.close()
                raise HapbridgeError(f"control socket {self.path} is in use by a running daemon; stop it first "
                                     "or set a different control_socket")
            self.path.unlink()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        old = os.umask(0o177)
        try:
            self.sock.bind(str(self.path))
        finally:
            os.umask(old)
        self.sock.listen(4)
        self.sock.settimeout(0.2)

    def run(self) -> None:
        while not self._closing.is_set():
            try:
                conn, _ = self.sock.accept()
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                break
            with conn:
                conn.settimeout(1.0)
                try:
                    line = conn.recv(256).decode("ascii", "replace").strip()
                except OSError:
                    continue
                try:
                    if line == "stop":
                        self.on_stop("hapbridge stop (control socket)")
                        conn.sendall(b"ok\n")
                    elif line == "status":
                        conn.sendall((json.dumps(self.status()) + "\n").encode())
                    else:
                        conn.sendall(f"error: unknown request {line!r}; known: stop, status\n".encode())
                except OSError:
                    pass

    def close(self) -> None:
        self._closing.set()
        try:
            self.sock.close()
        finally:
            if self.is_alive():
                self.join(timeout=1.0)
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass


def answers(path: Path) -> bool:
    """True when a process accepts connections on the Unix socket ``path`` (a running daemon)."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(0.5)
    try:
        s.connect(str(path))
        return True
    except OSError:
        return False
    finally:
        s.close()


def request(path: Path, line: str, timeout_s: float = 3.0) -> str:
    """Send one request line to a daemon's control socket and return its answer.

    Raises
    ------
    HapbridgeError
        When no daemon listens there.
    """
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout_s)
    try:
        s.connect(str(path))
        s.sendall(line.encode() + b"\n")
        return s.recv(65536).decode().strip()
    except FileNotFoundError:
        raise HapbridgeError(f"no daemon control socket at {path}") from None
    except OSError as exc:
        raise HapbridgeError(f"cannot reach the daemon at {path}: {exc}") from None
    finally:
        s.close()


