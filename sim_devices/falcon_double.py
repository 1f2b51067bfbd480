"""A wire-level Novint Falcon double: the real driver's bytes go in, a device's bytes come out.

Three layers:

- :class:`FalconPlant` — physics. A point mass (the grip and arms reduced to
  the end-effector) in the delta workspace, in the kinematic frame of
  :mod:`hapbridge.drivers.falcon.kinematics`::

      m a = J^-T tau(cmd) + f_hand + f_limit - c v,     tau = -cmd / 10000

  (the motor torques map to a Cartesian force through the same model the
  driver inverts), integrated by semi-implicit Euler in sub-steps of
  ``substep_s``; ``f_hand`` is an optional spring-damper hand holding the grip
  near ``rest_position_m``; ``f_limit`` a stiff spring beyond
  ``workspace_radius_m`` that keeps the grip inside the reachable region.
  Encoder counts come from the inverse kinematics, plus an unknown offset per
  motor until homing is done.
- :class:`FalconWire` — the device's protocol behaviour, transport-agnostic:
  the boot loader (handshake 1 at 9600 baud with DTR high and RTS low,
  handshake 2 at the firmware baud with DTR low, chunk echo), then the
  16-byte packet protocol, replying to each valid command packet after
  ``latency_s``. Faults: failed first handshakes, echo mismatches, garbage
  bytes before replies, stall (stops replying), disconnect (front end).
- Front ends: :class:`PtyFalcon` serves a pty (the pyserial transport opens
  ``slave_path``; baud read back with TCGETS2; a pty carries no modem lines,
  so the DTR/RTS gates are off there), and :class:`FakeFtdiBackend`, a
  ``usb.backend.IBackend`` so pyusb's own ``find``/``ctrl_transfer``/
  ``read``/``write`` code paths run against the double (modem-line gates on,
  2 status bytes on every IN transfer, latency-timer behaviour).

Time is the host's monotonic clock: the plant advances by the real time
between packets (capped), as a device in the lab would.
"""

from __future__ import annotations

import array
import errno
import fcntl
import math
import os
import pty
import random
import select
import threading
import time
import tty

import numpy as np
import usb.backend
import usb.core

from ..drivers.falcon import kinematics as K
from ..drivers.falcon import protocol as P
from ..drivers.falcon.timing import set_thread_fifo, set_thread_timer_slack, wait_until_ns

REPLY_SPIN_S = 0.0002
"""The front ends sleep to this long before a reply is due, then poll the clock
(:func:`~hapbridge.drivers.falcon.timing.wait_until_ns`): ``time.sleep`` alone is ~0.1 ms late at
the median and ~0.2 ms at p99 on this machine kind, which would add to every emulated latency."""

# --- physics ---------------------------------------------------------------------------


class FalconPlant:
    """End-effector physics of the double (module docstring).

    Parameters
    ----------
    mass_kg : float
        Effective moving mass at the grip.
    friction_ns_per_m : float
    hand_stiffness_n_per_m, hand_damping_ns_per_m : float
        The simulated hand holding the grip (0 for a released grip).
    rest_position_m : array_like, shape (3,)
        Device-frame point the hand holds (device frame = kinematic - origin).
    workspace_radius_m : float
        Radius about ``rest_position_m`` beyond which the limit spring acts.
    limit_stiffness_n_per_m : float
    substep_s : float
    encoder_offset_counts : array_like of int, shape (3,)
        Offset reported until the device is homed.
    """

    MAX_STEP_S = 0.02
    MAX_MOTOR_FORCE_N = 30.0

    def __init__(self, mass_kg: float = 0.06, friction_ns_per_m: float = 1.0, hand_stiffness_n_per_m: float = 200.0,
                 hand_damping_ns_per_m: float = 2.0, rest_position_m=(0.0, 0.0, -0.025), workspace_radius_m: float = 0.04,
                 limit_stiffness_n_per_m: float = 5000.0, substep_s: float = 1e-4, encoder_offset_counts=(1500, -900, 700)) -> None:
        self.mass_kg = float(mass_kg)
        self.friction = float(friction_ns_per_m)
        self.k_hand = float(hand_stiffness_n_per_m)
        self.b_hand = float(hand_damping_ns_per_m)
        self.rest_k = np.asarray(rest_position_m, dtype=float) + K.WORKSPACE_ORIGIN_M
        self.radius = float(workspace_radius_m)
        self.k_limit = float(limit_stiffness_n_per_m)
        self.h = float(substep_s)
        self.offset = np.asarray(encoder_offset_counts, dtype=np.int64)
        self.p = self.rest_k.copy()
        self.v = np.zeros(3)
        self.commands = np.zeros(3, dtype=np.int64)
        self.external_force_n = np.zeros(3)
        self.homed = False
        self.skipped_steps = 0
        self.end_stops = 0

    def motor_force_n(self, p: np.ndarray) -> np.ndarray:
        """Cartesian force of the motors at ``p`` (kinematic frame): ``F = J^-T tau`` (N, shape (3,)).

        Raises :class:`~hapbridge.drivers.falcon.kinematics.KinematicsError`
        out of reach or at an exact singularity.
        """
        return K.torque_to_force(p, K.motor_commands_to_torque(self.commands))

    def advance(self, dt_s: float) -> None:
        """Integrate ``dt_s`` of time with the current motor commands held.

        The motor force is evaluated once at the start of the interval (the
        motor currents are held between packets, and J changes little in a
        period); the hand, limit and friction forces every sub-step. Plain
        floats, not numpy: on 3-vectors numpy's per-call overhead made one
        1 ms step ~3x slower, and the double shares the interpreter (and the
        GIL) with the driver under test.
        """
        if dt_s <= 0.0:
            return
        if dt_s > self.MAX_STEP_S:
            self.skipped_steps += 1
            dt_s = self.MAX_STEP_S
        n = max(1, int(math.ceil(dt_s / self.h)))
        h = dt_s / n
        px, py, pz = (float(c) for c in self.p)
        vx, vy, vz = (float(c) for c in self.v)
        try:
            fmx, fmy, fmz = (float(f) for f in self.motor_force_n(self.p))
        except K.KinematicsError:
            fmx = fmy = fmz = 0.0
        # near a singular pose J^-T amplifies torque without bound; the real
        # motors saturate, so the Cartesian motor force is capped
        fm = math.sqrt(fmx * fmx + fmy * fmy + fmz * fmz)
        if not math.isfinite(fm):
            fmx = fmy = fmz = 0.0
        elif fm > self.MAX_MOTOR_FORCE_N:
            scale = self.MAX_MOTOR_FORCE_N / fm
            fmx, fmy, fmz = fmx * scale, fmy * scale, fmz * scale
        ext = self.external_force_n
        fmx, fmy, fmz = fmx + float(ext[0]), fmy + float(ext[1]), fmz + float(ext[2])
        c = self.friction + self.b_hand
        k, k_lim, r = self.k_hand, self.k_limit, self.radius
        rx, ry, rz = (float(v) for v in self.rest_k)
        hm = h / self.mass_kg
        for _ in range(n):
            dx, dy, dz = px - rx, py - ry, pz - rz
            fx = fmx - k * dx - c * vx
            fy = fmy - k * dy - c * vy
            fz = fmz - k * dz - c * vz
            dist = math.sqrt(dx * dx + dy * dy + dz * dz)
            if dist > r:
                s = k_lim * (dist - r) / dist
                fx, fy, fz = fx - s * dx, fy - s * dy, fz - s * dz
            vx, vy, vz = vx + hm * fx, vy + hm * fy, vz + hm * fz
            px, py, pz = px + h * vx, py + h * vy, pz + h * vz
        p_new = np.array([px, py, pz])
        try:
            K.inverse_kinematics(p_new)
        except K.KinematicsError:
            # the mechanism's end stop: the grip cannot leave the reachable set
            self.end_stops += 1
            self.v = np.zeros(3)
            return
        self.p = p_new
        self.v = np.array([vx, vy, vz])

    @property
    def position_m(self) -> np.ndarray:
        """Device-frame position (m, shape (3,))."""
        return self.p - K.WORKSPACE_ORIGIN_M

    def encoder_counts(self) -> tuple[int, int, int]:
        counts = K.angles_to_encoders(K.inverse_kinematics(self.p))
        if not self.homed:
            counts = counts + self.offset
        c = np.clip(counts, -32768, 32767)
        return int(c[0]), int(c[1]), int(c[2])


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
        set_thread_timer_slack(1)
        if self.realtime_priority > 0:
            self.scheduler = set_thread_fifo(self.realtime_priority)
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


# --- fake pyusb back end ------------------------------------------------------------------------


class _Desc:
    def __init__(self, **kw) -> None:
        self.__dict__.update(kw)


class FakeFtdiBackend(usb.backend.IBackend):
    """A ``usb.backend.IBackend`` presenting one Falcon (FTDI FT232, 0403:cb48).

    Pass it as ``backend=`` to ``usb.core.find`` (the USB transport's
    ``backend`` option). Vendor requests drive the :class:`FalconWire` line
    state; bulk OUT 0x02 feeds it; bulk IN 0x81 returns the 2 FTDI modem-status
    bytes followed by up to 62 payload bytes, waiting up to the latency timer
    for data as the chip does.

    Parameters
    ----------
    wire : FalconWire, optional
    kernel_driver_active : bool
        Pretend ``ftdi_sio`` holds interface 0.
    permission_denied : bool
        ``open_device`` fails with EACCES (no udev rule).
    spin_s : float
        Polling window before a reply's release time (:data:`REPLY_SPIN_S`).
    """

    STATUS = bytes([0x31, 0x60])

    def __init__(self, wire: FalconWire | None = None, kernel_driver_active: bool = False,
                 permission_denied: bool = False, spin_s: float = REPLY_SPIN_S, **wire_options) -> None:
        self.wire = wire or FalconWire(**wire_options)
        self.spin_ns = int(round(spin_s * 1e9))
        self.kernel_driver_active = kernel_driver_active
        self.permission_denied = permission_denied
        self.connected = True
        self._rx = bytearray()  # device -> host, payload only
        self._pending: list[tuple[int, bytes]] = []  # (release time, perf_counter ns; bytes)
        self._cv = threading.Condition()
        self.latency_ms = 16
        self.ctrl_log: list[tuple[int, int, int]] = []
        self.claimed = False
        self.dev_token = object()
        self.writes_while_reply_pending = 0

    # --- faults ---------------------------------------------------------------------------

    def disconnect(self) -> None:
        """Unplug: every later transfer fails with ENODEV."""
        with self._cv:
            self.connected = False
            self._cv.notify_all()

    def _usb_error(self, code: int, text: str):
        return usb.core.USBError(text, error_code=None, errno=code)

    def _check(self) -> None:
        if not self.connected:
            raise self._usb_error(errno.ENODEV, "No such device (it may have been disconnected)")

    # --- enumeration and descriptors -----------------------------------------------------

    def enumerate_devices(self):
        if self.connected:
            yield self.dev_token

    def get_device_descriptor(self, dev):
        return _Desc(bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0, bDeviceSubClass=0,
                     bDeviceProtocol=0, bMaxPacketSize0=8, idVendor=P.FTDI_VID, idProduct=P.FALCON_PID,
                     bcdDevice=0x0600, iManufacturer=1, iProduct=2, iSerialNumber=3, bNumConfigurations=1,
                     address=7, bus=1, port_number=2, port_numbers=(2,), speed=2)

    def get_configuration_descriptor(self, dev, config):
        return _Desc(bLength=9, bDescriptorType=2, wTotalLength=32, bNumInterfaces=1, bConfigurationValue=1,
                     iConfiguration=0, bmAttributes=0x80, bMaxPower=50, extra_descriptors=b"")

    def get_interface_descriptor(self, dev, intf, alt, config):
        return _Desc(bLength=9, bDescriptorType=4, bInterfaceNumber=0, bAlternateSetting=0, bNumEndpoints=2,
                     bInterfaceClass=0xFF, bInterfaceSubClass=0xFF, bInterfaceProtocol=0xFF, iInterface=2,
                     extra_descriptors=b"")

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        address = (P.EP_IN, P.EP_OUT)[ep]
        return _Desc(bLength=7, bDescriptorType=5, bEndpointAddress=address, bmAttributes=0x02, wMaxPacketSize=64,
                     bInterval=0, bRefresh=0, bSynchAddress=0, extra_descriptors=b"")

    def open_device(self, dev):
        self._check()
        if self.permission_denied:
            raise self._usb_error(errno.EACCES, "Access denied (insufficient permissions)")
        return dev

    def close_device(self, dev_handle):
        pass

    def set_configuration(self, dev_handle, config_value):
        self._check()

    def get_configuration(self, dev_handle):
        self._check()
        return 1

    def claim_interface(self, dev_handle, intf):
        self._check()
        if self.kernel_driver_active:
            raise self._usb_error(errno.EBUSY, "Resource busy")
        self.claimed = True

    def release_interface(self, dev_handle, intf):
        self.claimed = False

    def is_kernel_driver_active(self, dev_handle, intf):
        self._check()
        return self.kernel_driver_active

    def detach_kernel_driver(self, dev_handle, intf):
        self.kernel_driver_active = False

    def attach_kernel_driver(self, dev_handle, intf):
        self.kernel_driver_active = True

    def clear_halt(self, dev_handle, ep):
        self._check()

    def reset_device(self, dev_handle):
        self._check()

    # --- transfers ------------------------------------------------------------------------------

    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        self._check()
        self.ctrl_log.append((bRequest, wValue, wIndex))
        if bmRequestType != P.FTDI_REQTYPE_OUT:
            raise self._usb_error(errno.EPIPE, "Pipe error (unsupported request)")
        w = self.wire
        if bRequest == P.SIO_RESET:
            if wValue == P.SIO_RESET_PURGE_RX:
                with self._cv:
                    self._rx.clear()
                    self._pending.clear()
            w.purge()
        elif bRequest == P.SIO_MODEM_CTRL:
            mask, level = wValue >> 8, wValue & 0xFF
            w.set_modem(dtr=bool(level & 1) if mask & 1 else None, rts=bool(level & 2) if mask & 2 else None)
        elif bRequest == P.SIO_SET_BAUD_RATE:
            w.set_baud(P.ftdi_divisor_to_baud(wValue))
            w.baud_changed()
        elif bRequest == P.SIO_SET_LATENCY_TIMER:
            if not 1 <= wValue <= 255:
                raise self._usb_error(errno.EPIPE, "Pipe error (latency out of range)")
            self.latency_ms = wValue
        elif bRequest in (P.SIO_SET_DATA, P.SIO_SET_FLOW_CTRL):
            pass
        else:
            raise self._usb_error(errno.EPIPE, f"Pipe error (request {bRequest})")
        return 0

    def bulk_write(self, dev_handle, ep, intf, data, timeout):
        self._check()
        if ep != P.EP_OUT:
            raise self._usb_error(errno.EPIPE, "Pipe error (wrong endpoint)")
        payload = bytes(data)
        if self.wire.mode == "running":
            with self._cv:
                if self._pending or self._rx:
                    # the host wrote again before collecting the last reply
                    self.writes_while_reply_pending += 1
        t_rx_ns = time.perf_counter_ns()  # the latency counts from here, physics included
        replies = self.wire.on_bytes(payload)
        with self._cv:
            for delay_s, reply in replies:
                self._pending.append((t_rx_ns + int(delay_s * 1e9), reply))
            self._cv.notify_all()
        return len(payload)

    def bulk_read(self, dev_handle, ep, intf, buff, timeout):
        if ep != P.EP_IN:
            raise self._usb_error(errno.EPIPE, "Pipe error (wrong endpoint)")
        room = len(buff) - len(self.STATUS)
        clock = time.perf_counter_ns
        start = clock()
        # the chip answers when it has data, else after its latency timer, with status bytes only
        wait_ns = int(min(self.latency_ms, timeout) * 1_000_000)
        end = start + wait_ns
        while True:
            with self._cv:
                self._check()
                now = clock()
                while self._pending and self._pending[0][0] <= now:
                    self._rx += self._pending.pop(0)[1]
                if self._rx or now >= end:
                    payload = bytes(self._rx[:room])
                    del self._rx[:room]
                    break
                target = min(self._pending[0][0], end) if self._pending else end
                if target - now > self.spin_ns:
                    # a write or a disconnect wakes this early
                    self._cv.wait((target - now - self.spin_ns) * 1e-9)
                    continue
            wait_until_ns(target, self.spin_ns, clock)  # the last stretch outside the lock, precisely
        if not payload and timeout <= min(self.latency_ms, timeout) and clock() - start >= timeout * 1_000_000:
            raise usb.core.USBTimeoutError("Operation timed out", error_code=None, errno=errno.ETIMEDOUT)
        frame = self.STATUS + payload
        buff[:len(frame)] = array.array("B", frame)
        return len(frame)


__all__ = ["FakeFtdiBackend", "FalconPlant", "FalconWire", "PtyFalcon"]
