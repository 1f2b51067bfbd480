"""Phantom Omni / Geomagic Touch behind :class:`~hapbridge.drivers.base.HapticDevice`.

The device is driven through OpenHaptics' HD API (:mod:`.libhd`): libHD runs
its own servo thread (1 kHz by default) and calls our asynchronous callback
once per tick. The callback only moves bytes between preallocated ctypes
buffers; :meth:`OmniDevice.read` and :meth:`OmniDevice.command_force` exchange
data with it through a lock the callback only *tries* (ros2_control's realtime
buffer: the servo thread never waits for us; when the lock is busy it keeps the
previous command and skips one publication)::

    servo thread (libHD)                       caller thread
    --------------------                       -------------
    hdBeginFrame
    hdGet* -> scratch (position mm, ...)
    try lock: stage -> cmd, scratch -> pub     lock: pub -> sample (read)
    hdSetDoublev(HD_CURRENT_FORCE, cmd)        lock: force -> stage (command_force)
    hdEndFrame; hdGetError -> fault latch

Units: libHD gives millimetres, mm/s, radians and newtons; positions and
velocities are converted to metres at this boundary (x 1e-3).

Allocation in the callback: ctypes itself allocates small Python objects on
every call from C (the ``void *`` argument, the returned HDErrorInfo, the
sequence counter as a Python int); we keep it to that. Everything else
(buffers, pointers, bound functions) is built once in :meth:`_open`, the frame
calls keep the GIL (``ctypes.PyDLL``) so a tick takes it once, and the servo
thread's Python thread state is kept between ticks instead of being created and
destroyed by ctypes on every call. The callback still needs the GIL each tick,
so a caller thread computing in Python delays ticks by up to the interpreter's
switch interval (5 ms by default); libHD counts them as missed, and so does the
stub (``bench/bench_omni.py`` measures both).

Faults: any error libHD reports in the callback latches a fault: from that
tick on the callback commands zero force, and every ``read()`` /
``command_force()`` raises the mapped error (:func:`.libhd.error_from_code`)
until the device is closed and reopened. A scheduler whose sequence counter
stops advancing for ``stall_timeout_s`` is a stall: the force command is
zeroed, force output disabled, and ``read()`` / ``command_force()`` raise
:class:`~hapbridge.errors.DeviceTimeoutError` until ticks resume; then
force output comes back on (when active) at zero force, and the caller's next
command sets it. (A loaded machine can starve the servo thread for tens of ms;
the daemon's supervisor decides when a device that recovered is trusted again.)

Several devices: libHD has one scheduler per process. Each device is
initialised, scheduled, unscheduled and disabled with it stopped (the vendor's
multi-device examples set everything up before ``hdStartScheduler``); it is
started again for the devices still open. Each callback makes its device
current before its frame, and HD_FORCE_OUTPUT is switched by the callback (on
the servo thread) at the caller's request, so nothing depends on whether
libHD's current device is per thread or per process.

Cleanup: ``hdStopScheduler``, ``hdUnschedule`` and ``hdDisableDevice`` run on
every exit path: ``close()`` (also after a failed ``open()``), context-manager
exit, the finaliser, interpreter exit (``atexit``) and SIGTERM (turned into
``SystemExit`` while a device is open, if no one else handles SIGTERM; SIGINT
already raises ``KeyboardInterrupt``).
"""

from __future__ import annotations

import atexit
import ctypes
import math
import os
import signal
import threading
import time
import weakref
from ctypes import Structure, c_double, c_int, c_long, c_uint64

import numpy as np

from hapbridge.drivers.base import DeviceSpec, DeviceState, HapticDevice, Sample, Status, monotonic_ns
from hapbridge.drivers.omni import libhd as hd
from hapbridge.errors import (
    ConfigError,
    DeviceBusyError,
    DeviceError,
    DeviceFaultError,
    DeviceNotFoundError,
    DeviceStateError,
    DeviceTimeoutError,
)
from hapbridge.validate import check_integer, check_number

MM_TO_M = 1e-3
"""libHD reports millimetres; one metre is 1000 mm (not 100: a known bug elsewhere)."""


# CHAI3D's figures (src/devices/CPhantomDevices.cpp): max force N, stiffness N/m,
# damping Ns/m, workspace radius m.
MODEL_LIMITS: dict[str, tuple[float, float, float, float]] = {
    "omni": (3.3, 700.0, 5.0, 0.10),
    "touch": (3.3, 400.0, 4.0, 0.075),
}


def limits_for_model(model: str) -> tuple[str, tuple[float, float, float, float]]:
    """Pick the spec limits from the HD_DEVICE_MODEL_TYPE string.

    Returns
    -------
    family : str
        ``"omni"``, ``"touch"``, or ``"unknown"`` (then the smaller Touch figures
        are used, the conservative choice).
    limits : tuple
        (max_force_n, max_stiffness_n_per_m, max_damping_ns_per_m, workspace_radius_m)
    """
    m = model.lower()
    if "omni" in m:
        return "omni", MODEL_LIMITS["omni"]
    if "touch" in m:
        return "touch", MODEL_LIMITS["touch"]
    return "unknown", MODEL_LIMITS["touch"]


class _Timespec(Structure):
    _fields_ = [("tv_sec", c_long), ("tv_nsec", c_long)]


class _State(Structure):
    """One servo tick's reading, in libHD's units."""

    _fields_ = [
        ("seq", c_uint64),
        ("stamp", _Timespec),
        ("position_mm", c_double * 3),
        ("velocity_mm_s", c_double * 3),
        ("gimbal_rad", c_double * 3),
        ("buttons", c_int),
    ]


_CLOCK_MONOTONIC = 1  # Linux; time.perf_counter_ns() reads the same clock

# C helpers that keep the GIL while they run (a few hundred ns): releasing it
# would let another Python thread take it for up to a switch interval.
_clock_gettime = ctypes.PyDLL(None).clock_gettime
_clock_gettime.argtypes = [c_int, ctypes.c_void_p]
_clock_gettime.restype = c_int
_memmove = ctypes.PYFUNCTYPE(ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t)(ctypes._memmove_addr)
_gil_ensure = ctypes.pythonapi.PyGILState_Ensure
_gil_ensure.restype = c_int
_gil_ensure.argtypes = []
_gil_release = ctypes.pythonapi.PyGILState_Release
_gil_release.restype = None
_gil_release.argtypes = [c_int]

# --- exit paths: close whatever is still open --------------------------------

_OPEN: "weakref.WeakSet[OmniDevice]" = weakref.WeakSet()
_exit_hooks = {"atexit": False, "sigterm_previous": None, "sigterm_installed": False}

# libHD has one scheduler per process, shared by every device. Devices are
# initialised, scheduled, unscheduled and disabled with it stopped (as the
# vendor's multi-device examples do), then it is started again for the others.
_SCHED_LOCK = threading.RLock()
_SCHED = {"running": False}


def _pause_scheduler(lib: hd.LibHD) -> None:
    """Stop the shared scheduler; callbacks first drop their pinned thread states."""
    if not _SCHED["running"]:
        return
    pins = [d._tstate_pin for d in list(_OPEN) if d._tstate_pin[0] == 1]
    for pin in pins:
        pin[0] = 2
    deadline = time.monotonic() + 0.1
    while any(pin[0] == 2 for pin in pins) and time.monotonic() < deadline:
        time.sleep(0.001)
    # A stalled scheduler never answers: that thread state then stays allocated
    # (a few hundred bytes) until the interpreter exits.
    lib.hdStopScheduler()
    _SCHED["running"] = False


def _resume_scheduler(lib: hd.LibHD) -> None:
    """Start the shared scheduler again if any device still has a callback on it."""
    scheduled = [d for d in list(_OPEN) if d._sched_handle]
    if not scheduled or _SCHED["running"]:
        return
    for d in scheduled:
        d._tstate_pin[0] = 0  # a new servo thread: pin again on its first tick
    lib.hdStartScheduler()
    _SCHED["running"] = True
    lib.check("hdStartScheduler")


def _close_all() -> None:
    for dev in list(_OPEN):
        try:
            dev.close()
        except Exception:
            pass


def _on_sigterm(signum, frame):  # runs in the main thread, between bytecodes
    raise SystemExit(128 + signum)


def _register_exit_hooks() -> None:
    if not _exit_hooks["atexit"]:
        atexit.register(_close_all)
        _exit_hooks["atexit"] = True
    if (not _exit_hooks["sigterm_installed"] and threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL):
        _exit_hooks["sigterm_previous"] = signal.signal(signal.SIGTERM, _on_sigterm)
        _exit_hooks["sigterm_installed"] = True


def _release_exit_hooks() -> None:
    if (not _OPEN and _exit_hooks["sigterm_installed"]
            and threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGTERM) is _on_sigterm):
        signal.signal(signal.SIGTERM, _exit_hooks["sigterm_previous"] or signal.SIG_DFL)
        _exit_hooks["sigterm_installed"] = False


class OmniDevice(HapticDevice):
    """Phantom Omni or Geomagic Touch through OpenHaptics libHD.

    Parameters
    ----------
    library_path : str, optional
        libHD to load; default: the system's ``libHD.so`` (see
        :func:`.libhd.find_library`). Point it at the compiled stub
        (:mod:`hapbridge.sim_devices.omni_stub`) to run without hardware.
    device_name : str, optional
        OpenHaptics configuration name (``PHANToMConfiguration`` /
        ``Touch_Setup``); default ``HD_DEFAULT_DEVICE``.
    scheduler_rate_hz : int, optional
        Servo rate asked of libHD (``hdSetSchedulerRate``); default: libHD's own
        (read back from HD_UPDATE_RATE either way).
    max_force_n : float, optional
        A lower force limit than the device's (N); the applied limit is
        ``min(model table, HD_NOMINAL_MAX_FORCE, max_force_n)``.
    stall_timeout_s : float
        A servo sequence counter that does not advance for this long is a
        stalled scheduler (``DeviceTimeoutError``).
    start_timeout_s : float
        How long ``open()`` waits for the first servo tick.
    scheduler_priority : int
        Priority of our callback (0..65535).
    calibration_style : str
        ``"inkwell"``, ``"auto"`` or ``"encoder-reset"``, used by :meth:`calibrate`.
    """

    type_name = "phantom-omni"

    _CALIBRATION_STYLES = {"inkwell": hd.HD_CALIBRATION_INKWELL, "auto": hd.HD_CALIBRATION_AUTO,
                           "encoder-reset": hd.HD_CALIBRATION_ENCODER_RESET}

    def __init__(
        self,
        library_path: str | None = None,
        device_name: str | None = None,
        scheduler_rate_hz: int | None = None,
        max_force_n: float | None = None,
        stall_timeout_s: float = 0.05,
        start_timeout_s: float = 2.0,
        scheduler_priority: int = hd.HD_DEFAULT_SCHEDULER_PRIORITY,
        calibration_style: str = "inkwell",
    ) -> None:
        super().__init__()
        if library_path is not None and not isinstance(library_path, (str, os.PathLike)):
            raise ConfigError("device.library_path", library_path, "must be a path to libHD.so")
        if device_name is not None and not isinstance(device_name, str):
            raise ConfigError("device.device_name", device_name, "must be a string (an OpenHaptics configuration name)")
        if scheduler_rate_hz is not None:
            check_integer("device.scheduler_rate_hz", scheduler_rate_hz, minimum=100, maximum=2000)
        if max_force_n is not None:
            check_number("device.max_force_n", max_force_n, positive=True)
        check_number("device.stall_timeout_s", stall_timeout_s, positive=True)
        check_number("device.start_timeout_s", start_timeout_s, positive=True)
        check_integer("device.scheduler_priority", scheduler_priority, minimum=0, maximum=0xFFFF)
        if calibration_style not in self._CALIBRATION_STYLES:
            raise ConfigError("device.calibration_style", calibration_style, f"must be one of {sorted(self._CALIBRATION_STYLES)}")
        self.library_path = None if library_path is None else os.fspath(library_path)
        self.device_name = device_name
        self.scheduler_rate_hz = scheduler_rate_hz
        self.max_force_option_n = None if max_force_n is None else float(max_force_n)
        self.stall_timeout_s = float(stall_timeout_s)
        self.start_timeout_s = float(start_timeout_s)
        self.scheduler_priority = scheduler_priority
        self.calibration_style = calibration_style
        limit_n, k, b, r = MODEL_LIMITS["touch"]
        if self.max_force_option_n is not None:
            limit_n = min(limit_n, self.max_force_option_n)
        # Until open() reads the model, the conservative (Touch) figures apply.
        self.spec = DeviceSpec(
            model="Phantom Omni / Geomagic Touch (not opened)", manufacturer="SensAble / 3D Systems",
            sensed_dof=3, actuated_dof=3, max_force_n=limit_n, max_stiffness_n_per_m=k,
            max_damping_ns_per_m=b, workspace_radius_m=r, nominal_rate_hz=1000.0, sensed_rotation_dof=3,
        )
        self.model = ""
        self.model_family = ""
        self.serial_number = ""
        self.nominal_max_force_n = math.nan
        self.close_errors: list[str] = []
        self._hd: hd.LibHD | None = None
        self._reset_handles()

    def _reset_handles(self) -> None:
        self._hhd = hd.HD_INVALID_HANDLE
        self._sched_handle = 0
        self._force_output = (c_int * 2)()  # [wanted, applied by the callback] HD_FORCE_OUTPUT
        self._callback = None
        self._lock = threading.Lock()
        self._scratch = _State()
        self._pub = _State()
        self._local = _State()
        self._stage = (c_double * 3)()
        self._cmd = (c_double * 3)()
        self._zero = (c_double * 3)()
        self._fault = (c_int * 2)()  # [errorCode, internalErrorCode] latched by the callback
        self._tstate_pin = [0, 0]  # [0 none / 1 kept / 2 release asked / 3 released, PyGILState_STATE]
        self._a_local, self._a_pub = ctypes.addressof(self._local), ctypes.addressof(self._pub)
        self._size_state = ctypes.sizeof(_State)
        base = {"buffer": self._local, "dtype": np.float64, "shape": (3,)}
        self._local_pos_mm = np.ndarray(offset=_State.position_mm.offset, **base)
        self._local_vel_mm_s = np.ndarray(offset=_State.velocity_mm_s.offset, **base)
        self._local_gimbal = np.ndarray(offset=_State.gimbal_rad.offset, **base)
        self._callback_exc: BaseException | None = None
        self._stalled = False
        self._last_dev_seq = 0
        self._last_change_ns = 0
        self._device_limit_n = math.inf

    # --- lifecycle hooks -------------------------------------------------------

    def _open(self) -> None:
        self._reset_handles()
        self.close_errors = []
        with _SCHED_LOCK:
            others = [d for d in _OPEN if d is not self and d._hd is not None]
            lib = hd.LibHD(self.library_path)
            if others and os.path.realpath(others[0]._hd.path) != os.path.realpath(lib.path):
                raise DeviceBusyError(f"another OmniDevice in this process uses {others[0]._hd.path}; "
                                      f"all devices of one process share one libHD (not {lib.path})")
            self._hd = lib
            _OPEN.add(self)
            _register_exit_hooks()
            _pause_scheduler(lib)
            self._open_device(lib)
            _resume_scheduler(lib)
        self._wait_first_tick()

    def _open_device(self, lib: hd.LibHD) -> None:
        """Initialise the device and schedule its callback (scheduler stopped)."""
        name = None if self.device_name is None else self.device_name.encode()
        hhd = lib.hdInitDevice(name)
        if hhd == hd.HD_INVALID_HANDLE:
            lib.check(f"hdInitDevice({self.device_name or 'HD_DEFAULT_DEVICE'})")
            raise DeviceNotFoundError("hdInitDevice returned HD_INVALID_HANDLE without an error")
        self._hhd = hhd
        lib.check("hdInitDevice")
        lib.hdMakeCurrentDevice(hhd)
        lib.check("hdMakeCurrentDevice")
        self.model = lib.get_string(hd.HD_DEVICE_MODEL_TYPE, "hdGetString(HD_DEVICE_MODEL_TYPE)")
        try:  # informative only; not every model or driver version reports it
            self.serial_number = lib.get_string(hd.HD_DEVICE_SERIAL_NUMBER, "hdGetString(HD_DEVICE_SERIAL_NUMBER)")
        except DeviceFaultError:
            self.serial_number = ""
        self.nominal_max_force_n = lib.get_double(hd.HD_NOMINAL_MAX_FORCE, "hdGetDoublev(HD_NOMINAL_MAX_FORCE)")
        if not (math.isfinite(self.nominal_max_force_n) and self.nominal_max_force_n > 0):
            raise DeviceFaultError(f"HD_NOMINAL_MAX_FORCE is {self.nominal_max_force_n!r} N; refusing to command forces")
        if self.scheduler_rate_hz is not None:
            lib.hdSetSchedulerRate(self.scheduler_rate_hz)
            lib.check(f"hdSetSchedulerRate({self.scheduler_rate_hz})")
        rate_hz = lib.get_int(hd.HD_UPDATE_RATE, "hdGetIntegerv(HD_UPDATE_RATE)")
        # No force until activate(): libHD enables force output at hdInitDevice.
        lib.hdDisable(hd.HD_FORCE_OUTPUT)
        lib.check("hdDisable(HD_FORCE_OUTPUT)")

        family, (table_n, k, b, r) = limits_for_model(self.model)
        limit_n = min(table_n, self.nominal_max_force_n)
        if self.max_force_option_n is not None:
            limit_n = min(limit_n, self.max_force_option_n)
        self._device_limit_n = self.nominal_max_force_n
        self.spec = DeviceSpec(
            model=self.model or "unknown", manufacturer="SensAble / 3D Systems", sensed_dof=3, actuated_dof=3,
            max_force_n=limit_n, max_stiffness_n_per_m=k, max_damping_ns_per_m=b, workspace_radius_m=r,
            nominal_rate_hz=float(rate_hz if rate_hz > 0 else 1000), sensed_rotation_dof=3,
        )
        self.model_family = family

        self._callback = hd.HDSchedulerCallback(self._make_servo_callback())
        handle = lib.hdScheduleAsynchronous(self._callback, None, self.scheduler_priority)
        lib.check("hdScheduleAsynchronous")
        self._sched_handle = handle

    def _wait_first_tick(self) -> None:
        deadline = time.monotonic() + self.start_timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                seq = self._pub.seq
            if self._fault[0]:
                raise self._fault_error()
            if seq > 0:
                self._last_dev_seq = seq
                self._last_change_ns = monotonic_ns()
                return
            time.sleep(0.001)
        raise DeviceTimeoutError(f"libHD's servo scheduler did not call back within {self.start_timeout_s} s of hdStartScheduler")

    def _activate(self) -> None:
        self._check_faults()
        with self._lock:
            _memmove(ctypes.addressof(self._stage), ctypes.addressof(self._zero), ctypes.sizeof(self._stage))
        if not self._request_force_output(True):
            self._check_faults()
            raise DeviceTimeoutError("the Omni servo callback did not enable force output within 0.5 s")

    def _deactivate(self) -> None:
        if self._hd is None or self._hhd == hd.HD_INVALID_HANDLE:
            return
        if not self._request_force_output(False, timeout_s=0.2):
            self._disable_force_output_now()

    def _request_force_output(self, on: bool, timeout_s: float = 0.5) -> bool:
        """Ask the servo callback to enable / disable HD_FORCE_OUTPUT for this
        device (on the servo thread, where this device is current); wait for it."""
        out = self._force_output
        out[0] = int(on)
        deadline = time.monotonic() + timeout_s
        while out[1] != out[0]:
            if time.monotonic() > deadline or self._fault[0]:
                return False
            time.sleep(0.0005)
        return True

    def _disable_force_output_now(self) -> None:
        """Disable force output from this thread (the servo callback is not running)."""
        lib = self._hd
        self._force_output[0] = 0
        if lib is None or self._hhd == hd.HD_INVALID_HANDLE:
            return
        with _SCHED_LOCK:
            lib.hdMakeCurrentDevice(self._hhd)
            lib.hdDisable(hd.HD_FORCE_OUTPUT)
            lib.pop_errors()  # a device already gone cannot take forces anyway
        self._force_output[1] = 0

    def _close(self) -> None:
        lib = self._hd
        if lib is None:
            return
        with self._lock:
            _memmove(ctypes.addressof(self._stage), ctypes.addressof(self._zero), ctypes.sizeof(self._stage))
        with _SCHED_LOCK:
            try:
                _pause_scheduler(lib)
            finally:
                try:
                    if self._sched_handle:
                        lib.hdUnschedule(self._sched_handle)
                        self._sched_handle = 0
                finally:
                    try:
                        if self._hhd != hd.HD_INVALID_HANDLE:
                            lib.hdDisableDevice(self._hhd)
                            self._hhd = hd.HD_INVALID_HANDLE
                    finally:
                        # Errors here cannot be acted on (the device is being let go); keep them.
                        self.close_errors = [f"{hd.ERROR_NAMES.get(e.errorCode, hex(e.errorCode))}: "
                                             f"{lib.error_string(e.errorCode)}" for e in lib.pop_errors()]
                        self._callback = None  # safe now: the scheduler no longer holds it
                        _OPEN.discard(self)
                        try:
                            _resume_scheduler(lib)  # for the other devices
                        except DeviceError as exc:
                            self.close_errors.append(f"restarting the scheduler for the other devices: {exc}")
                        _release_exit_hooks()

    # --- the servo callback (runs on libHD's thread) -------------------------

    def _make_servo_callback(self):
        """Build the per-tick callback from prebound locals (see the module docstring).

        Two costs of a Python callback on a foreign thread are avoided here:

        - every ``CDLL`` call releases and re-takes the GIL; inside the callback
          we call :attr:`.libhd.LibHD.servo_lib` (and a GIL-holding memmove and
          clock_gettime) instead, so one tick takes the GIL once;
        - ctypes creates and destroys a Python thread state for every call from
          a thread Python does not know; the first tick takes one extra
          ``PyGILState_Ensure`` to keep its thread state alive (released again
          by the last tick before the scheduler stops, see ``_pause_scheduler``).
        """
        lib = self._hd.servo_lib
        make_current, enable, disable = lib.hdMakeCurrentDevice, lib.hdEnable, lib.hdDisable
        begin, end = lib.hdBeginFrame, lib.hdEndFrame
        get_d, get_i, set_d, get_error = lib.hdGetDoublev, lib.hdGetIntegerv, lib.hdSetDoublev, lib.hdGetError
        memmove, clock_gettime = _memmove, _clock_gettime
        gil_ensure, gil_release = _gil_ensure, _gil_release
        hhd = self._hhd
        scratch, lock = self._scratch, self._lock
        try_lock, unlock = lock.acquire, lock.release
        cmd, fault, pin, output = self._cmd, self._fault, self._tstate_pin, self._force_output
        size_state, size_force = ctypes.sizeof(_State), ctypes.sizeof(cmd)
        a_scratch, a_pub = ctypes.addressof(scratch), ctypes.addressof(self._pub)
        a_stage, a_cmd, a_zero = ctypes.addressof(self._stage), ctypes.addressof(cmd), ctypes.addressof(self._zero)
        stamp_p = ctypes.c_void_p(a_scratch + _State.stamp.offset)
        pos = (c_double * 3).from_buffer(scratch, _State.position_mm.offset)
        vel = (c_double * 3).from_buffer(scratch, _State.velocity_mm_s.offset)
        gim = (c_double * 3).from_buffer(scratch, _State.gimbal_rad.offset)
        btn = (c_int * 1).from_buffer(scratch, _State.buttons.offset)
        POS, VEL, GIM, BTN, FORCE = (hd.HD_CURRENT_POSITION, hd.HD_CURRENT_VELOCITY, hd.HD_CURRENT_GIMBAL_ANGLES,
                                     hd.HD_CURRENT_BUTTONS, hd.HD_CURRENT_FORCE)
        CONTINUE, FORCE_OUTPUT = hd.HD_CALLBACK_CONTINUE, hd.HD_FORCE_OUTPUT
        device = weakref.ref(self)

        def servo_tick(_user_data):
            begun = False
            try:
                if pin[0] != 1:
                    if pin[0] == 0:
                        pin[1] = gil_ensure()
                        pin[0] = 1
                    elif pin[0] == 2:
                        gil_release(pin[1])
                        pin[0] = 3
                make_current(hhd)
                if output[0] != output[1]:  # enable / disable requested by the caller thread
                    if output[0]:
                        enable(FORCE_OUTPUT)
                    else:
                        disable(FORCE_OUTPUT)
                    output[1] = output[0]
                begin(hhd)
                begun = True
                clock_gettime(_CLOCK_MONOTONIC, stamp_p)
                get_d(POS, pos)
                get_d(VEL, vel)
                get_d(GIM, gim)
                get_i(BTN, btn)
                if fault[0]:
                    memmove(a_cmd, a_zero, size_force)
                elif try_lock(False):
                    memmove(a_cmd, a_stage, size_force)
                    scratch.seq += 1
                    memmove(a_pub, a_scratch, size_state)
                    unlock()
                set_d(FORCE, cmd)
                begun = False
                end(hhd)
                info = get_error()
                if info.errorCode:
                    # Latch the first error, command zero from now on, drain the stack.
                    if not fault[0]:
                        fault[1] = info.internalErrorCode
                        fault[0] = info.errorCode
                    memmove(a_cmd, a_zero, size_force)
                    for _ in range(32):
                        if not get_error().errorCode:
                            break
            except BaseException as exc:  # never let an exception unschedule us silently
                memmove(a_cmd, a_zero, size_force)
                if begun:  # close the frame with zero force, or libHD's frame state is left open
                    try:
                        set_d(FORCE, cmd)
                        end(hhd)
                    except BaseException:
                        pass
                dev = device()
                if dev is not None and dev._callback_exc is None:
                    dev._callback_exc = exc
                fault[0] = fault[0] or -1
            return CONTINUE

        return servo_tick

    # --- faults ------------------------------------------------------------------

    def _fault_error(self):
        code, internal = int(self._fault[0]), int(self._fault[1])
        if code == -1:
            return DeviceFaultError(f"the Omni servo callback raised {self._callback_exc!r}; forces zeroed")
        code &= 0xFFFFFFFF
        return hd.error_from_code(code, self._hd.error_string(code), "the Omni servo loop (hdEndFrame)", internal)

    def _check_faults(self, *, stall: bool = True) -> None:
        if self._fault[0]:
            self._force_output[0] = 0  # the callback (still ticking) turns it off
            raise self._fault_error()
        if stall and self._stalled:
            raise self._stall_error()

    def _stall_error(self) -> DeviceTimeoutError:
        return DeviceTimeoutError(f"libHD's servo scheduler stalled (no tick for > {self.stall_timeout_s} s); "
                                  "force output disabled until it ticks again")

    def _enter_stall(self) -> None:
        self._stalled = True
        with self._lock:
            _memmove(ctypes.addressof(self._stage), ctypes.addressof(self._zero), ctypes.sizeof(self._stage))
        self._disable_force_output_now()

    def _leave_stall(self) -> None:
        # Ticks again: forces resume from zero (the stage was zeroed); the
        # caller's next command_force() sets them.
        self._stalled = False
        if self.is_active:
            self._force_output[0] = 1  # the callback turns it back on next tick

    # --- I/O hooks ----------------------------------------------------------------

    def _read(self) -> Sample:
        self._check_faults(stall=False)
        local = self._local
        with self._lock:
            _memmove(self._a_local, self._a_pub, self._size_state)
        now_ns = monotonic_ns()
        status = Status.OK
        if local.seq != self._last_dev_seq:
            self._last_dev_seq = local.seq
            self._last_change_ns = now_ns
            if self._stalled:
                self._leave_stall()
        else:
            if self._stalled or now_ns - self._last_change_ns > self.stall_timeout_s * 1e9:
                if not self._stalled:
                    self._enter_stall()
                raise self._stall_error()
            status |= Status.STALE
        return Sample(
            timestamp_ns=local.stamp.tv_sec * 1_000_000_000 + local.stamp.tv_nsec,
            seq=self._next_seq(),
            position_m=self._local_pos_mm * MM_TO_M,
            velocity_m_s=self._local_vel_mm_s * MM_TO_M,
            buttons=int(local.buttons),
            status=status,
            gimbal_rad=self._local_gimbal.copy(),
        )

    def _apply_force(self, force_n: np.ndarray) -> None:
        self._check_faults()
        f = [float(force_n[0]), float(force_n[1]), float(force_n[2])]
        norm = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
        if norm > self._device_limit_n:  # guard the last ulp: libHD faults above its nominal max
            s = self._device_limit_n / norm * (1.0 - 1e-12)
            f = [x * s for x in f]
        with self._lock:
            self._stage[0], self._stage[1], self._stage[2] = f

    # --- extras --------------------------------------------------------------------

    @property
    def device_sequence(self) -> int:
        """The servo tick counter of the last published reading."""
        with self._lock:
            return int(self._pub.seq)

    def calibrate(self) -> None:
        """Update the encoder calibration if libHD says it is needed.

        Raises
        ------
        DeviceStateError
            When the device needs manual input (put the stylus in the inkwell,
            or move it through the workspace) before it can calibrate.
        """
        if self.state is DeviceState.CLOSED or self._hd is None:
            raise DeviceStateError("calibrate() needs an open device")
        lib = self._hd
        with _SCHED_LOCK:
            lib.hdMakeCurrentDevice(self._hhd)
            lib.check("hdMakeCurrentDevice")
            status = lib.hdCheckCalibration()
            lib.check("hdCheckCalibration")
            if status == hd.HD_CALIBRATION_NEEDS_UPDATE:
                lib.hdUpdateCalibration(self._CALIBRATION_STYLES[self.calibration_style])
                lib.check(f"hdUpdateCalibration({self.calibration_style})")
                status = lib.hdCheckCalibration()
                lib.check("hdCheckCalibration")
        if status == hd.HD_CALIBRATION_NEEDS_MANUAL_INPUT:
            raise DeviceStateError("the Omni needs manual calibration input: put the stylus in its inkwell "
                                   "(Omni) or move it through the workspace (Touch), then call calibrate() again")
        if status != hd.HD_CALIBRATION_OK:
            raise DeviceFaultError(f"hdCheckCalibration returned 0x{status:04x} after hdUpdateCalibration")


__all__ = ["MM_TO_M", "MODEL_LIMITS", "OmniDevice", "limits_for_model"]
