"""The Falcon double on a pty: the pyserial transport of the real driver opens its slave end."""

from __future__ import annotations

import array
import fcntl
import os
import pty
import select
import threading
import time
import tty

from hapbridge.realtime import request_fifo, set_timer_slack, wait_until_ns
from hapbridge.sim_devices.falcon.wire import REPLY_SPIN_S, FalconWire

# --- pty front end ---------------------------------------------------------------------------

_TCGETS2 = 0x802C542A  # Linux termios2: c_ispeed/c_ospeed hold the actual baud


def _pty_baud(fd: int) -> float:
    buf = array.array("I", [0] * 11)
    try:
        fcntl.ioctl(fd, _TCGETS2, buf)
        return float(buf[10])  # c_ospeed
    except OSError:
        return 0.0


class PtyFalcon:
    """Serve a :class:`FalconWire` on a pty; the driver opens :attr:`slave_path`.

    ``disconnect()`` closes the master (the host then sees EIO), like pulling
    the cable out of a USB-serial adapter.

    Parameters
    ----------
    wire : FalconWire, optional
        Default: a new one from ``wire_options``, without modem-line gates.
    spin_s : float
        Polling window before a reply is due (:data:`REPLY_SPIN_S`). Each reply
        leaves ``latency_s`` after the serving thread noticed the packet; the
        physics step runs inside that time.
    realtime_priority : int
        SCHED_FIFO priority for the serving thread (0: normal scheduler). A
        real Falcon is not slowed by the host's CPU load at all; a FIFO thread
        comes closer to that. What was granted is in :attr:`scheduler`.
    """

    def __init__(self, wire: FalconWire | None = None, spin_s: float = REPLY_SPIN_S, realtime_priority: int = 0,
                 **wire_options) -> None:
        if wire is None:
            wire_options.setdefault("modem_lines_observable", False)
            wire = FalconWire(**wire_options)
        self.wire = wire
        self.spin_ns = int(round(spin_s * 1e9))
        self.realtime_priority = int(realtime_priority)
        self.scheduler = "normal"
        self._master, slave = pty.openpty()
        tty.setraw(self._master)
        tty.setraw(slave)
        self.slave_path = os.ttyname(slave)
        self._slave = slave  # kept open so the pty stays alive between host opens
        self._stop = threading.Event()
        self._closed = False
        self.error: Exception | None = None
        self._thread = threading.Thread(target=self._serve, name="falcon-pty-double", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        set_timer_slack(1)
        if self.realtime_priority > 0:
            self.scheduler = str(request_fifo(self.realtime_priority))
        last_baud = -1.0
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._master], [], [], 0.02)
            except (OSError, ValueError):
                return
            t_rx_ns = time.perf_counter_ns()  # the latency counts from here, physics included
            baud = _pty_baud(self._master)
            if baud != last_baud:
                last_baud = baud
                self.wire.set_baud(baud)
                self.wire.baud_changed()
            if not ready:
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError:
                return
            if not data:
                continue
            try:
                replies = self.wire.on_bytes(data)
            except Exception as exc:  # a bug in the double: keep it for the test to see
                self.error = exc
                return
            for delay_s, reply in replies:
                if delay_s > 0:
                    wait_until_ns(t_rx_ns + int(delay_s * 1e9), self.spin_ns)
                try:
                    os.write(self._master, reply)
                except OSError:
                    return

    def disconnect(self) -> None:
        """Close the master side: every later host read/write fails."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._thread.join(timeout=1.0)
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    close = disconnect
