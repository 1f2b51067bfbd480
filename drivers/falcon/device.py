"""The Novint Falcon behind the one device interface (registry name ``"novint-falcon"``).

Lifecycle (see :mod:`hapbridge.drivers.base`):

- ``open()``: open the transport (USB through pyusb, or a ``ftdi_sio`` tty
  through pyserial); switch to the runtime line settings and probe for valid
  packets; when none come back, load the firmware file the user points at
  (:func:`~hapbridge.drivers.falcon.protocol.load_firmware`) and probe again;
  start the I/O thread; then, with ``home_on_open``, run the homing procedure.
- I/O thread (the keep-alive): at absolute deadlines ``t0 + k / rate_hz`` it
  writes one command packet, waits for its reply (exactly one packet in
  flight; a lost reply is resent; missed deadlines are skipped, never burst),
  decodes and validates it, runs the kinematics and stores the result in
  locked, preallocated state. It keeps cycling in every open state, because
  the Falcon drops the connection when the host stops. ``read()`` and
  ``command_force()`` only exchange data with it under a lock and never wait
  for I/O.
- Homing (``calibrate()``): homing mode on, LED red; the user pulls the grip
  fully out and pushes it in; when all three status bits are set the LED turns
  green. Samples carry ``Status.NOT_HOMED`` until then and, with
  ``require_homing``, ``activate()`` refuses (forces computed from unreferenced
  encoders would point the wrong way).
- Disconnect (tty gone, USB error, or no reply for ``disconnect_timeout_s``):
  the thread stops, the force is zero, and every later ``read()`` /
  ``command_force()`` raises :class:`DeviceDisconnectedError`.

Velocity is estimated from the timestamped positions: the finite difference
``(p_k - p_{k-1}) / (t_k - t_{k-1})`` through a first-order low-pass,
``v_k = v_{k-1} + alpha (dp/dt - v_{k-1})``, ``alpha = 1 - exp(-2 pi f_c dt)``
(:func:`hapbridge.control.filters.low_pass_coefficient`, exact for the step
``dt`` measured between the two packets), with cutoff ``velocity_cutoff_hz``
(default 50 Hz: encoder quantisation of ~0.036 deg per count makes raw
differences noisy at 1 kHz).

Force: ``command_force(f)`` stores ``f`` (device frame, N); each cycle the
I/O thread turns it into motor commands at the newest position
(``tau = J^T f``, scaled together above 30, ``-10000 tau``, clamped to
``motor_command_limit``), so the force stays right as the grip moves.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from hapbridge.control.filters import low_pass_coefficient
from hapbridge.drivers.base import DeviceSpec, HapticDevice, Sample, Status
from hapbridge.drivers.falcon import kinematics as K
from hapbridge.drivers.falcon import protocol as P
from hapbridge.errors import (
    ConfigError,
    DeviceDisconnectedError,
    DeviceError,
    DeviceFaultError,
    DeviceIOError,
    DeviceStateError,
    DeviceTimeoutError,
    ProtocolError,
)
from hapbridge.realtime import request_fifo, set_timer_slack, wait_until_ns
from hapbridge.validate import check_boolean, check_integer, check_number

FALCON_SPEC = DeviceSpec(
    model="Novint Falcon", manufacturer="Novint Technologies", sensed_dof=3, actuated_dof=3,
    max_force_n=8.0, max_stiffness_n_per_m=3000.0, max_damping_ns_per_m=20.0, workspace_radius_m=0.04,
    nominal_rate_hz=1000.0,
)
"""CHAI3D's figures for the Falcon (cHapticDeviceInfo)."""

PACING_SPIN_S = 0.0001
"""Default polling window before each packet deadline (s); see :func:`hapbridge.realtime.wait_until_ns`
and docs/realtime.md."""


class FalconDevice(HapticDevice):
    """Novint Falcon (3-DOF delta, 3 buttons+ grip) over USB or a serial tty.

    Parameters
    ----------
    transport : {"usb", "serial"}
        ``"usb"``: pyusb, the FTDI requests sent by us (the proven path).
        ``"serial"``: a ``ftdi_sio`` tty opened with pyserial.
    serial_port : str, optional
        The tty path; required with ``transport = "serial"``.
    firmware_file : str, optional
        Path to Novint's ``nvent_firmware.bin`` (never shipped with hapbridge).
        Needed only when the Falcon was power-cycled since the last load.
    skip_firmware : bool
        Never load firmware; fail if the device does not already answer.
    home_on_open : bool
        Run the homing procedure at the end of ``open()``.
    homing_timeout_s : float
        How long the user has to pull the grip out and push it in.
    require_homing : bool
        ``activate()`` refuses before homing.
    usb_index : int
        Which Falcon when several are plugged in.
    detach_kernel_driver : bool
        Detach ``ftdi_sio`` from the interface instead of refusing.
    rate_hz : float
        I/O cycle rate (the Falcon runs at 1 kHz).
    reply_timeout_s : float
        Wait for one reply before resending.
    pacing_spin_s : float
        The I/O thread sleeps to this long before each packet's deadline, then
        polls the clock (releasing the GIL between polls); 0 sleeps the whole
        way. Must be below one period.
    realtime_priority : int
        SCHED_FIFO priority (1..99) for the I/O thread; 0 (default) leaves the
        scheduler alone. Refusal (no permission) is not an error: the reason
        is in :attr:`io_thread_scheduler`.
    disconnect_timeout_s : float
        No valid reply for this long -> :class:`DeviceDisconnectedError`.
    velocity_cutoff_hz : float
        Cutoff of the velocity low-pass (module docstring).
    motor_command_limit : int
        Cap on the wire command (libnifalcon documents 4096; at most 32767).
    firmware_attempts : int
        Whole firmware-load attempts.
    probe_cycles : int
        Packets tried when checking whether firmware runs.
    max_force_n : float
        Force clamp (at most CHAI3D's 8 N).
    usb_backend : object, optional
        pyusb back end (tests pass the double's fake back end).
    """

    type_name = "novint-falcon"

    def __init__(
        self,
        transport: str = "usb",
        serial_port: str | None = None,
        firmware_file: str | None = None,
        skip_firmware: bool = False,
        home_on_open: bool = True,
        homing_timeout_s: float = 30.0,
        require_homing: bool = True,
        usb_index: int = 0,
        detach_kernel_driver: bool = False,
        rate_hz: float = 1000.0,
        reply_timeout_s: float = 0.02,
        pacing_spin_s: float = PACING_SPIN_S,
        realtime_priority: int = 0,
        disconnect_timeout_s: float = 0.1,
        velocity_cutoff_hz: float = 50.0,
        motor_command_limit: int = K.MOTOR_COMMAND_LIMIT,
        firmware_attempts: int = 5,
        probe_cycles: int = 20,
        max_force_n: float = FALCON_SPEC.max_force_n,
        usb_backend: Any = None,
    ) -> None:
        super().__init__()
        if transport not in ("usb", "serial"):
            raise ConfigError("device.transport", transport, 'must be "usb" or "serial"')
        if transport == "serial" and not (isinstance(serial_port, str) and serial_port):
            raise ConfigError("device.serial_port", serial_port, 'is required (a tty path) with transport = "serial"')
        given = locals()
        for key in ("skip_firmware", "home_on_open", "require_homing", "detach_kernel_driver"):
            check_boolean(f"device.{key}", given[key])
        for key in ("homing_timeout_s", "rate_hz", "reply_timeout_s", "disconnect_timeout_s", "velocity_cutoff_hz",
                    "max_force_n"):
            check_number(f"device.{key}", given[key], positive=True)
        for key in ("firmware_attempts", "probe_cycles"):
            check_integer(f"device.{key}", given[key], minimum=1)
        check_integer("device.usb_index", usb_index, minimum=0)
        check_number("device.pacing_spin_s", pacing_spin_s, nonneg=True)
        check_integer("device.realtime_priority", realtime_priority, minimum=0, maximum=99)   # 0: normal scheduler
        if pacing_spin_s * rate_hz >= 1.0:
            raise ConfigError("device.pacing_spin_s", pacing_spin_s, f"must be below one period (1/rate_hz = {1.0 / rate_hz} s)")
        check_integer("device.motor_command_limit", motor_command_limit, minimum=1, maximum=K.INT16_MAX)
        if max_force_n > FALCON_SPEC.max_force_n:
            raise ConfigError("device.max_force_n", max_force_n, f"must be <= {FALCON_SPEC.max_force_n} N (CHAI3D's Falcon limit)")
        if usb_backend is not None and not hasattr(usb_backend, "enumerate_devices"):
            raise ConfigError("device.usb_backend", usb_backend, "must be a pyusb back end (usb.backend.IBackend) or absent")
        if disconnect_timeout_s < reply_timeout_s:
            raise ConfigError("device.disconnect_timeout_s", disconnect_timeout_s, "must be >= reply_timeout_s")
        self._firmware: bytes | None = None
        if firmware_file is not None:
            path = Path(str(firmware_file)).expanduser()
            try:
                self._firmware = path.read_bytes()
            except OSError as exc:
                raise ConfigError("device.firmware_file", str(firmware_file),
                                  f"cannot be read ({exc.strerror}); point it at your copy of nvent_firmware.bin") from None
            if not self._firmware:
                raise ConfigError("device.firmware_file", str(firmware_file), "is empty")
        self.spec = dataclasses.replace(FALCON_SPEC, max_force_n=float(max_force_n))
        self.transport_kind = transport
        self.serial_port = serial_port
        self.skip_firmware = skip_firmware
        self.home_on_open = home_on_open
        self.homing_timeout_s = float(homing_timeout_s)
        self.require_homing = require_homing
        self.usb_index = usb_index
        self.detach_kernel_driver = detach_kernel_driver
        self.period_s = 1.0 / float(rate_hz)
        self.reply_timeout_s = float(reply_timeout_s)
        self.pacing_spin_s = float(pacing_spin_s)
        self.realtime_priority = realtime_priority
        self.io_thread_scheduler = "normal"
        """What the I/O thread got: ``"normal"``, ``"SCHED_FIFO priority N"`` or why not."""
        self.disconnect_timeout_s = float(disconnect_timeout_s)
        self.velocity_cutoff_hz = float(velocity_cutoff_hz)
        self.motor_command_limit = motor_command_limit
        self.firmware_attempts = firmware_attempts
        self.probe_cycles = probe_cycles
        self._usb_backend = usb_backend
        self._transport = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.firmware_report: P.FirmwareLoadReport | None = None
        self._reset_shared()

    # --- state shared with the I/O thread (guarded by _lock) ---------------------------

    def _reset_shared(self) -> None:
        self._force_n = np.zeros(3)
        self._homing_request = False
        self._p_dev = np.zeros(3)
        self._v_dev = np.zeros(3)
        self._p_kin = K.FK_START_M.copy()
        self._pos_valid = False
        self._t_ns = 0
        self._buttons = 0
        self._homing_status = 0
        self._packets = 0
        self._packets_at_last_read = -1
        self._fk_failed = False
        self._io_error: DeviceIOError | None = None
        self._commands = np.zeros(3, dtype=np.int64)
        self.stats = {"cycles": 0, "resends": 0, "overruns": 0, "skipped_deadlines": 0, "fk_failures": 0,
                      "force_clamps": 0, "malformed": 0, "garbage_bytes": 0}

    @property
    def homed(self) -> bool:
        with self._lock:
            return self._homing_status == P.HOMED_ALL

    @property
    def leds(self) -> int:
        """LED bits sent now: red until homed, green after."""
        with self._lock:
            return P.LED_GREEN if self._homing_status == P.HOMED_ALL else P.LED_RED

    @property
    def motor_commands(self) -> np.ndarray:
        """The wire commands of the last cycle (copy, shape (3,))."""
        with self._lock:
            return self._commands.copy()

    # --- transport ------------------------------------------------------------------------

    def _make_transport(self):
        from hapbridge.drivers.falcon import transport as T

        if self.transport_kind == "usb":
            return T.UsbTransport(index=self.usb_index, backend=self._usb_backend,
                                  detach_kernel_driver=self.detach_kernel_driver)
        return T.SerialTransport(self.serial_port)

    def _probe(self, transport) -> bool:
        """Step 6: does the firmware answer with valid packets?"""
        assembler = P.PacketAssembler()
        for _ in range(self.probe_cycles):
            transport.write(P.encode_command((0, 0, 0), P.LED_RED))
            deadline = time.monotonic() + 2.0 * self.reply_timeout_s
            while time.monotonic() < deadline:
                if assembler.feed(transport.read(64, deadline - time.monotonic())):
                    return True
        return False

    # --- hooks ------------------------------------------------------------------------------

    def _open(self) -> None:
        self._reset_shared()
        self.firmware_report = None
        self._stop.clear()
        self._transport = t = self._make_transport()
        P.enter_normal_mode(t)
        running = self._probe(t)
        if not running:
            if self.skip_firmware:
                raise DeviceFaultError("the Falcon sends no valid packets and skip_firmware is set: the firmware is "
                                       "not loaded (power-cycled?); set firmware_file and skip_firmware = false")
            if self._firmware is None:
                raise ConfigError("device.firmware_file", None, "is required: the Falcon has no firmware loaded "
                                  "(it needs one after every power-up); point it at nvent_firmware.bin")
            try:
                self.firmware_report = P.load_firmware(t, self._firmware, attempts=self.firmware_attempts)
            except (ProtocolError, DeviceTimeoutError) as exc:
                raise type(exc)(f"firmware load failed after {self.firmware_attempts} attempts: {exc} "
                                "(the first load after power-up is often flaky: re-plug and retry; avoid hubs)") from exc
            if not self._probe(t):
                raise DeviceFaultError("firmware was sent but the Falcon returns no valid packets")
        self._thread = threading.Thread(target=self._io_loop, name="falcon-io", daemon=True)
        self._thread.start()
        if self.home_on_open:
            self._home()

    def _close(self) -> None:
        with self._lock:
            self._force_n = np.zeros(3)
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=1.0)
        t, self._transport = self._transport, None
        if t is not None:
            try:
                if self._io_error is None:
                    # leave the motors off and the LEDs dark
                    t.write(P.encode_command((0, 0, 0), 0))
            except DeviceError:
                pass
            t.close()

    def _activate(self) -> None:
        self._check_io()
        if self.require_homing and not self.homed:
            raise DeviceStateError("the Falcon is not homed: run calibrate() (pull the grip fully out, push it in)")
        with self._lock:
            self._force_n = np.zeros(3)

    def _deactivate(self) -> None:
        with self._lock:
            self._force_n = np.zeros(3)

    def _check_io(self) -> None:
        err = self._io_error
        if err is not None:
            raise type(err)(str(err))

    def _read(self) -> Sample:
        self._check_io()
        with self._lock:
            status = Status.OK
            if self._homing_status != P.HOMED_ALL:
                status |= Status.NOT_HOMED
            if self._packets == self._packets_at_last_read:
                status |= Status.STALE
            if self._fk_failed or not self._pos_valid:
                status |= Status.FAULT
            self._packets_at_last_read = self._packets
            sample = Sample(timestamp_ns=self._t_ns, seq=self._next_seq(), position_m=self._p_dev.copy(),
                            velocity_m_s=self._v_dev.copy(), buttons=self._buttons, status=status)
        return sample

    def _apply_force(self, force_n: np.ndarray) -> None:
        with self._lock:
            self._force_n = np.array(force_n, dtype=float)
        self._check_io()

    def calibrate(self) -> None:
        """Run the homing procedure: LED red, homing mode, wait for the user (pull out, push in), LED green.

        Raises
        ------
        DeviceStateError
            When the device is not configured (open it; deactivate it first).
        DeviceTimeoutError
            When homing did not finish within ``homing_timeout_s``.
        """
        if self.state.value != "configured":
            raise DeviceStateError(f"calibrate() needs a configured device; it is {self.state.value}")
        self._home()

    def _home(self) -> None:
        with self._lock:
            self._homing_request = True
        deadline = time.monotonic() + self.homing_timeout_s
        try:
            while not self.homed:
                self._check_io()
                if time.monotonic() > deadline:
                    raise DeviceTimeoutError(
                        f"Falcon homing not completed in {self.homing_timeout_s} s (status bits "
                        f"{self._homing_status:03b}): pull the grip fully out, then push it all the way in; "
                        "the LED turns from red to green when homed")
                time.sleep(0.002)
        finally:
            with self._lock:
                self._homing_request = False

    # --- the I/O thread -------------------------------------------------------------------------

    def _io_loop(self) -> None:
        """The keep-alive cycle: one packet per absolute deadline, exactly one in flight.

        Cycle ``k`` writes at ``t0 + k * period`` (never "now + period", so
        wake-up lateness does not accumulate into a lower rate). A cycle that
        ends less than one period late starts the next one at once (catch-up);
        one that ends more than a period late is an overrun and the missed
        deadlines are skipped, never sent in a burst (the same rule as
        :mod:`hapbridge.bridge.runtime.rt_loop`). The waits release the GIL: the
        reply wait blocks in ``select``/the USB read, the pacing wait sleeps
        with 1 ns timer slack and polls the last ``pacing_spin_s`` with
        ``time.sleep(0)`` (:func:`hapbridge.realtime.wait_until_ns`, docs/realtime.md).
        """
        set_timer_slack(1)
        if self.realtime_priority > 0:
            self.io_thread_scheduler = str(request_fifo(self.realtime_priority))
        t = self._transport
        assembler = P.PacketAssembler()
        period_ns = int(round(self.period_s * 1e9))
        spin_ns = int(round(self.pacing_spin_s * 1e9))
        reply_timeout_ns = int(round(self.reply_timeout_s * 1e9))
        clock = time.perf_counter_ns
        deadline_ns = clock()
        last_good = time.monotonic()
        limit = self.motor_command_limit
        cutoff = self.velocity_cutoff_hz
        stats = self.stats
        while not self._stop.is_set():
            with self._lock:
                force = self._force_n
                homing = self._homing_request
                homed = self._homing_status == P.HOMED_ALL
                p_kin = self._p_kin
                pos_ok = self._pos_valid and not self._fk_failed
            commands = (0, 0, 0)
            if homed and pos_ok and force.any():
                try:
                    mc = K.force_to_motor_commands(p_kin, force, limit=limit)
                    commands = (int(mc.commands[0]), int(mc.commands[1]), int(mc.commands[2]))
                    if mc.clamped:
                        stats["force_clamps"] += 1
                except (K.KinematicsError, ValueError):
                    commands = (0, 0, 0)
            leds = P.LED_GREEN if homed else P.LED_RED
            try:
                t.write(P.encode_command(commands, leds, homing))
                reply = None
                reply_deadline_ns = clock() + reply_timeout_ns
                while reply is None:
                    left_ns = reply_deadline_ns - clock()
                    if left_ns <= 0:
                        break
                    pkts = assembler.feed(t.read(64, left_ns * 1e-9))
                    if pkts:
                        reply = pkts[-1]
            except DeviceIOError as exc:
                self._fail(exc)
                return
            t_reply_ns = clock()
            stats["cycles"] += 1
            stats["malformed"] = assembler.malformed
            stats["garbage_bytes"] = assembler.garbage_bytes
            if reply is None:
                stats["resends"] += 1
                assembler.clear()
                if time.monotonic() - last_good > self.disconnect_timeout_s:
                    self._fail(DeviceDisconnectedError(
                        f"the Falcon sent no valid packet for {self.disconnect_timeout_s} s (stalled or unplugged)"))
                    return
            else:
                last_good = time.monotonic()
                self._update(reply, t_reply_ns, np.array(commands, dtype=np.int64), cutoff)
            deadline_ns += period_ns
            late_ns = clock() - deadline_ns
            if late_ns > period_ns:
                # more than a whole period behind: skip the missed deadlines
                missed = late_ns // period_ns
                stats["overruns"] += 1
                stats["skipped_deadlines"] += int(missed)
                deadline_ns += missed * period_ns
            if late_ns < 0:
                wait_until_ns(deadline_ns, spin_ns, clock)

    def _update(self, pkt: P.DevicePacket, t_ns: int, commands: np.ndarray, cutoff_hz: float) -> None:
        theta = K.encoders_to_angles(pkt.encoders)
        rereferenced = (pkt.homing_status == P.HOMED_ALL) != (self._homing_status == P.HOMED_ALL)
        if rereferenced:
            # homing moves the encoder reference: no finite difference across it
            with self._lock:
                self._pos_valid = False
                self._v_dev = np.zeros(3)
        fk = K.forward_kinematics(theta, self._p_kin if self._pos_valid else None)
        with self._lock:
            self._packets += 1
            self._buttons = pkt.buttons
            self._homing_status = pkt.homing_status
            self._commands = commands
            if not fk.converged:
                self._fk_failed = True
                self.stats["fk_failures"] += 1
                self._t_ns = t_ns
                return
            p_dev = fk.position_m - K.WORKSPACE_ORIGIN_M
            if self._pos_valid and not self._fk_failed:
                dt = (t_ns - self._t_ns) * 1e-9
                if dt > 0:
                    v_raw = (p_dev - self._p_dev) / dt
                    a = low_pass_coefficient(2.0 * math.pi * cutoff_hz, dt)
                    self._v_dev = self._v_dev + a * (v_raw - self._v_dev)
            self._fk_failed = False
            self._pos_valid = True
            self._p_kin = fk.position_m
            self._p_dev = p_dev
            self._t_ns = t_ns

    def _fail(self, exc: DeviceIOError) -> None:
        if not isinstance(exc, DeviceDisconnectedError):
            exc = DeviceDisconnectedError(f"the Falcon connection failed: {exc}")
        with self._lock:
            self._force_n = np.zeros(3)
            self._io_error = exc


__all__ = ["FALCON_SPEC", "FalconDevice"]
