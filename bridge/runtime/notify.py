"""systemd's service notifications for a site daemon run as a ``Type=notify`` service.

The protocol (``sd_notify(3)``): every message is one datagram of
newline-separated ``KEY=VALUE`` lines sent to the ``AF_UNIX`` socket named by
the ``NOTIFY_SOCKET`` environment variable (a leading ``@`` means Linux's
abstract namespace). systemd sets it, and ``WATCHDOG_USEC`` (and
``WATCHDOG_PID``) when the unit has ``WatchdogSec=``. What a site sends:

- ``READY=1`` (with a ``STATUS=``) once its devices are open and configured, its
  control socket listens and its link is open -- before the wait for the peer,
  so ``systemctl start`` returns while the site waits in the safe state;
- ``WATCHDOG=1`` from a thread of its own, only while the control loop steps on
  time: at least :data:`MIN_RATE_FRACTION` of the configured rate over each
  check. A hung loop (a driver call that never returns, a deadlock) stops the
  pets and systemd kills and restarts the service after ``WatchdogSec``.
  Between ``READY=1`` and the loop's start (the peer wait, at most
  ``loop.wait_peer_s``) it pets for that long and :data:`STARTUP_MARGIN_S` more;
- ``STATUS=`` once a second: the peer connected or not, the safe state, the
  late-step rate (steps that began more than one period late) over the last
  :data:`STATUS_WINDOW_S`, the step count (``systemctl status`` shows it);
- ``STOPPING=1`` when the daemon starts its shutdown.

Why a few lines of our own and not a library: sending is one ``sendto`` on a
datagram socket; the bindings on PyPI either compile against libsystemd
(``systemd-python``, ``cysystemd``: a C toolchain and the libsystemd headers on
every lab PC for that one call) or are unmaintained (``sdnotify``, last
released 2017); and what the daemon needs beyond sending -- a watchdog that
pets only while the loop makes progress -- no library provides.

Without ``NOTIFY_SOCKET`` (a run started by hand) every method does nothing.
A failed send is counted (``send_errors``), never raised: notifications must
not stop a run.

Example::

    notifier = Notifier.from_environ()
    notifier.ready(daemon)      # READY=1, then the watchdog thread
    ...
    notifier.stopping()         # STOPPING=1, the thread ends
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections import deque
from collections.abc import Mapping

MIN_RATE_FRACTION = 0.5
"""The loop is "on time" over a check when it made at least this fraction of the steps its
rate asks for (an overrunning loop skips deadlines, so it makes fewer steps)."""
STARTUP_MARGIN_S = 5.0
"""Pets continue this long beyond ``loop.wait_peer_s`` after READY=1 while the loop has not started."""
STATUS_EVERY_S = 1.0
STATUS_WINDOW_S = 10.0
"""The late-step rate in ``STATUS=`` is over this many seconds."""


def notify_address(value: str) -> str | bytes | None:
    """The socket address of a ``NOTIFY_SOCKET`` value (``@name`` -> abstract ``\\0name``), None when unusable."""
    if not value:
        return None
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    if value.startswith("/"):
        return value
    return None  # systemd also allows vsock:...; a site daemon never runs in a VM guest's service manager


def loop_on_time(steps_before: int, steps_now: int, elapsed_s: float, rate_hz: float) -> bool:
    """True when ``steps_now - steps_before`` over ``elapsed_s`` is at least
    :data:`MIN_RATE_FRACTION` of ``rate_hz`` (and at least one step was made)."""
    made = steps_now - steps_before
    return made >= 1 and made >= MIN_RATE_FRACTION * rate_hz * elapsed_s


class Notifier:
    """Send sd_notify messages and run the watchdog thread (see the module docstring).

    Parameters
    ----------
    address : str or bytes or None
        The socket address (:func:`notify_address`); None disables everything.
    watchdog_s : float or None
        ``WatchdogSec`` (from ``WATCHDOG_USEC``); None: no watchdog, STATUS lines only.
    clock : callable
        Monotonic seconds.

    Attributes
    ----------
    sent : list of str
        Every message sent (for diagnostics; bounded).
    send_errors : int
    """

    def __init__(self, address: str | bytes | None, watchdog_s: float | None = None, *,
                 clock=time.monotonic) -> None:
        self.address = address
        self.watchdog_s = watchdog_s
        self.clock = clock
        self.sent: deque[str] = deque(maxlen=1000)
        self.send_errors = 0
        self.pets = 0
        self._sock: socket.socket | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    @classmethod
    def from_environ(cls, environ: Mapping[str, str] | None = None, *, clock=time.monotonic) -> Notifier:
        """A notifier from ``NOTIFY_SOCKET`` / ``WATCHDOG_USEC`` / ``WATCHDOG_PID`` (as ``sd_watchdog_enabled``:
        a ``WATCHDOG_PID`` naming another process means the watchdog is not ours)."""
        env = os.environ if environ is None else environ
        address = notify_address(env.get("NOTIFY_SOCKET", ""))
        watchdog_s = None
        try:
            usec = int(env.get("WATCHDOG_USEC", "0"))
            pid = int(env.get("WATCHDOG_PID", "0") or 0)
        except ValueError:
            usec, pid = 0, 0
        if usec > 0 and pid in (0, os.getpid()):
            watchdog_s = usec * 1e-6
        return cls(address, watchdog_s, clock=clock)

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def send(self, *lines: str) -> bool:
        """Send one message of ``KEY=VALUE`` lines; False when it could not be sent (counted)."""
        if self.address is None:
            return False
        text = "\n".join(lines)
        with self._lock:
            try:
                if self._sock is None:
                    self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.sendto(text.encode("utf-8", "replace"), self.address)
            except OSError:
                self.send_errors += 1
                return False
        self.sent.append(text)
        return True

    # --- lifecycle points the daemon calls -----------------------------------------------

    def ready(self, daemon) -> None:
        """``READY=1`` with a first status; then the watchdog / status thread on ``daemon``.

        ``daemon`` is read, never changed: ``cfg.role``, ``cfg.loop`` (rate, peer wait),
        ``loop`` (the :class:`~hapbridge.bridge.runtime.rt_loop.RtLoop` once it exists:
        ``steps``, ``overruns``) and ``status()`` (``connected``, ``safe``).
        """
        if self.address is None:
            return
        self.send("READY=1", f"STATUS={daemon.cfg.role}: devices open; waiting for the peer (safe state)")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, args=(daemon,), name="hapbridge-notify", daemon=True)
        self._thread.start()

    def stopping(self, why: str = "") -> None:
        """``STOPPING=1`` (once), the end of the watchdog thread, the socket closed."""
        if self.address is None or self._stop.is_set():
            return
        self._stop.set()
        self.send("STOPPING=1", f"STATUS=stopping{': ' + why if why else ''}")
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(2.0)
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None

    # --- the thread ------------------------------------------------------------------------

    def _run(self, daemon) -> None:
        cfg = daemon.cfg
        rate_hz = cfg.loop.rate_hz
        check_s = self.watchdog_s / 4 if self.watchdog_s else STATUS_EVERY_S
        startup_until = self.clock() + cfg.loop.wait_peer_s + STARTUP_MARGIN_S
        history: deque[tuple[float, int, int]] = deque()  # (t, steps, overruns) for the late-step rate
        last = None  # (t, steps) at the previous check
        next_status = self.clock() + STATUS_EVERY_S
        while not self._stop.wait(check_s):
            now = self.clock()
            loop = daemon.loop
            if loop is None:
                healthy = now <= startup_until
            else:
                steps = loop.steps
                healthy = last is not None and loop_on_time(last[1], steps, now - last[0], rate_hz)
                last = (now, steps)
                history.append((now, steps, loop.overruns))
                while history and history[0][0] < now - STATUS_WINDOW_S:
                    history.popleft()
            if healthy and self.watchdog_s:
                if self.send("WATCHDOG=1"):
                    self.pets += 1
            if now >= next_status:
                next_status = now + STATUS_EVERY_S
                self.send(f"STATUS={self._status_text(daemon, history, healthy)}")

    @staticmethod
    def _status_text(daemon, history, healthy: bool) -> str:
        role = daemon.cfg.role
        if daemon.loop is None:
            return f"{role}: devices open; waiting for the peer (safe state)"
        try:
            st = daemon.status()
        except Exception:  # noqa: BLE001 - a status must never stop the watchdog
            st = {}
        peer = "peer connected" if st.get("connected") else "no peer"
        state = "SAFE STATE" if st.get("safe", True) else "teleoperating"
        late = "late steps n/a"
        if len(history) >= 2:
            (t0, s0, o0), (t1, s1, o1) = history[0], history[-1]
            if s1 > s0:
                late = f"late steps {100.0 * (o1 - o0) / (s1 - s0):.2f} % over {t1 - t0:.0f} s"
        stuck = "" if healthy else "; LOOP NOT STEPPING ON TIME"
        return f"{role}: {peer}, {state}, {late}, {st.get('steps', 0)} steps{stuck}"


__all__ = ["MIN_RATE_FRACTION", "Notifier", "loop_on_time", "notify_address"]
