"""The Falcon's behaviour on the wire, independent of the transport: the boot loader,
the 16-byte packet protocol and its faults (see the package docstring)."""

from __future__ import annotations

import random
import threading
import time

import numpy as np

from hapbridge.drivers.falcon import protocol as P
from hapbridge.sim_devices.falcon.plant import FalconPlant

REPLY_SPIN_S = 0.0002
"""The front ends sleep to this long before a reply is due, then poll the clock
(:func:`~hapbridge.realtime.wait_until_ns`): ``time.sleep`` alone is ~0.1 ms late at
the median and ~0.2 ms at p99 on this machine kind, which would add to every emulated latency."""



# --- protocol behaviour ----------------------------------------------------------------------


def _near(baud: float, divisor: int) -> bool:
    return baud > 0 and abs(baud / P.ftdi_divisor_to_baud(divisor) - 1.0) < 0.03


class FalconWire:
    """The Falcon's behaviour on the wire, independent of the transport.

    The front end calls :meth:`on_bytes` with what the host wrote, and
    :meth:`set_baud` / :meth:`set_modem` / :meth:`purge` for line changes;
    replies are returned as ``(delay_s, bytes)`` pairs for the front end to
    deliver.

    Parameters
    ----------
    firmware_size : int
        Bytes the boot loader expects (the host's image must be this long).
    firmware_loaded : bool
        Start with the firmware already running (a device not power-cycled).
    modem_lines_observable : bool
        Gate the handshakes on DTR/RTS (USB); a pty cannot carry them.
    latency_s : float
        Delay from a command packet to its reply (s). The front ends count it
        from the moment they notice the packet, so the physics step runs
        inside it, and wait for it precisely (:data:`REPLY_SPIN_S`).
    fail_handshakes : int
        The first N handshake-1 attempts get no answer (flaky first load).
    echo_mismatches : int
        The first N firmware chunks echo one byte wrong.
    homing_duration_s : float
        Time in homing mode the simulated user takes to pull the grip out and
        push it in; the three status bits come on one by one over it.
        ``None`` means no user: the device never homes.
    plant : FalconPlant, optional
    seed : int
    """

    def __init__(self, firmware_size: int = P.FIRMWARE_SIZE, firmware_loaded: bool = False,
                 modem_lines_observable: bool = True, latency_s: float = 0.0005, fail_handshakes: int = 0,
                 echo_mismatches: int = 0, homing_duration_s: float | None = 0.05, plant: FalconPlant | None = None,
                 seed: int = 0) -> None:
        self.firmware_size = int(firmware_size)
        self.modem_lines_observable = modem_lines_observable
        self.latency_s = float(latency_s)
        self.fail_handshakes = int(fail_handshakes)
        self.echo_mismatches = int(echo_mismatches)
        self.homing_duration_s = homing_duration_s
        self.plant = plant or FalconPlant()
        self.rng = random.Random(seed)
        self.lock = threading.RLock()
        self.baud = 9600.0
        self.dtr = False
        self.rts = False
        self._dtr_rose = False
        self.mode = "running" if firmware_loaded else "boot"
        self.firmware_received = bytearray()
        self.firmware_loads = 0
        self.handshake1_seen = 0
        self.assembler = P.PacketAssembler(decode=P.decode_command)
        self.buttons = 0
        self.leds = 0
        self.homing_mode = False
        self._homing_time_s = 0.0
        self.homing_status = 0
        self.stalled = False
        self.garbage_next = 0
        self.packets_in = 0
        self.packets_out = 0
        self._t_last = None

    # --- line state -------------------------------------------------------------------

    def set_baud(self, baud: float) -> None:
        with self.lock:
            self.baud = float(baud)

    def set_modem(self, dtr: bool | None = None, rts: bool | None = None) -> None:
        with self.lock:
            if dtr is not None:
                if dtr and not self.dtr:
                    self._dtr_rose = True
                self.dtr = bool(dtr)
            if rts is not None:
                self.rts = bool(rts)

    def purge(self) -> None:
        with self.lock:
            self.assembler.clear()

    # --- faults --------------------------------------------------------------------------

    def stall(self, on: bool = True) -> None:
        """Stop (or resume) replying, as a hung device does."""
        with self.lock:
            self.stalled = on

    def inject_garbage(self, n: int) -> None:
        """Put ``n`` random junk bytes in front of the next reply."""
        with self.lock:
            self.garbage_next += int(n)

    def power_cycle(self) -> None:
        """Back to the boot loader, firmware gone, homing lost."""
        with self.lock:
            self.mode = "boot"
            self.plant.homed = False
            self.homing_status = 0
            self.firmware_received.clear()

    # --- bytes in ----------------------------------------------------------------------

    def on_bytes(self, data: bytes) -> list[tuple[float, bytes]]:
        """Feed what the host wrote; return the replies as ``(delay_s, bytes)``."""
        with self.lock:
            if self.mode == "running":
                return self._running(data)
            return self._boot(data)

    def _boot(self, data: bytes) -> list[tuple[float, bytes]]:
        out: list[tuple[float, bytes]] = []
        # a host restarting the load (9600 baud again) resets the boot loader
        if self.mode in ("loading", "handshake2") and _near(self.baud, P.BAUD_DIVISOR_9600):
            self.mode = "boot"
        if self.mode == "loading":
            if not _near(self.baud, P.BAUD_DIVISOR_FIRMWARE):
                return out  # wrong baud: the bytes are noise to the device
            echo = bytearray(data)
            if self.echo_mismatches > 0:
                self.echo_mismatches -= 1
                echo[self.rng.randrange(len(echo))] ^= 0x5A
                self.mode = "boot"  # the loader gives up on a bad transfer
            else:
                self.firmware_received += data
                if len(self.firmware_received) >= self.firmware_size:
                    self.mode = "loaded"
            out.append((0.0, bytes(echo)))
            return out
        if data == P.HANDSHAKE1_SEND and self.mode in ("boot", "handshake2"):
            self.handshake1_seen += 1
            lines_ok = (not self.modem_lines_observable) or (self.dtr and not self.rts and self._dtr_rose)
            if not (_near(self.baud, P.BAUD_DIVISOR_9600) and lines_ok):
                return out
            if self.fail_handshakes > 0:
                self.fail_handshakes -= 1
                return out
            self.mode = "handshake2"
            out.append((0.0, P.HANDSHAKE1_REPLY))
            return out
        if data == P.HANDSHAKE2_SEND and self.mode == "handshake2":
            lines_ok = (not self.modem_lines_observable) or not self.dtr
            if _near(self.baud, P.BAUD_DIVISOR_FIRMWARE) and lines_ok:
                self.mode = "loading"
                self.firmware_received.clear()
                out.append((0.0, P.HANDSHAKE2_REPLY))
        return out

    def baud_changed(self) -> None:
        """Called by front ends after a baud change: a loaded image starts at the normal rate."""
        with self.lock:
            if self.mode == "loaded" and _near(self.baud, P.BAUD_DIVISOR_NORMAL):
                self.mode = "running"
                self.firmware_loads += 1
                self._t_last = None

    def _running(self, data: bytes) -> list[tuple[float, bytes]]:
        out: list[tuple[float, bytes]] = []
        if not _near(self.baud, P.BAUD_DIVISOR_NORMAL):
            return out
        for pkt in self.assembler.feed(data):
            self.packets_in += 1
            reply = self._step(pkt)
            if self.stalled:
                continue
            if self.garbage_next:
                junk = bytes(self.rng.randrange(256) for _ in range(self.garbage_next))
                self.garbage_next = 0
                reply = junk + reply
            self.packets_out += 1
            out.append((self.latency_s, reply))
        return out

    def _step(self, pkt: P.HostPacket) -> bytes:
        now = time.monotonic()
        dt = 0.0 if self._t_last is None else now - self._t_last
        self._t_last = now
        plant = self.plant
        plant.advance(dt)
        plant.commands = np.asarray(pkt.commands, dtype=np.int64)
        self.leds = pkt.leds
        self.homing_mode = pkt.homing
        if pkt.homing and not plant.homed and self.homing_duration_s is not None:
            self._homing_time_s += dt
            frac = self._homing_time_s / max(self.homing_duration_s, 1e-9)
            self.homing_status = (0, 1, 3, 7)[min(3, int(frac * 3.0 + 1e-9))] if frac < 1.0 else 7
            if self.homing_status == P.HOMED_ALL:
                plant.homed = True
        elif plant.homed:
            self.homing_status = P.HOMED_ALL
        return P.encode_status(plant.encoder_counts(), self.buttons & 0xF, self.homing_status)
