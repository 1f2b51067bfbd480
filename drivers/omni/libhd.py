"""ctypes binding to the OpenHaptics HD API (``libHD.so``).

Types and constants are the vendor's (OpenHaptics ``hdDefines.h`` v3.00.66 and
``hdScheduler.h``, as collected in the project's device spec); every function
used has its ``argtypes`` and ``restype`` set, so a wrong argument is a Python
``ArgumentError``, never a corrupted call.

Errors: libHD does not return error codes; it pushes them on an error stack read
by ``hdGetError()``. :meth:`LibHD.check` drains that stack after a call and
raises the first error mapped into hapbridge's exception tree (see
:func:`error_from_code`), carrying the vendor code and ``hdGetErrorString`` text.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from ctypes import (
    CFUNCTYPE,
    POINTER,
    Structure,
    c_char_p,
    c_double,
    c_int,
    c_ubyte,
    c_uint,
    c_ulong,
    c_ushort,
    c_void_p,
)

from hapbridge.errors import (
    DeviceBusyError,
    DeviceDisconnectedError,
    DeviceError,
    DeviceFaultError,
    DeviceNotFoundError,
)

# --- types (hdDefines.h) ------------------------------------------------------

HHD = c_uint
HDenum = c_uint
HDerror = c_uint
HDboolean = c_ubyte
HDint = c_int
HDdouble = c_double
HDulong = c_ulong
HDushort = c_ushort
HDSchedulerHandle = c_ulong
HDCallbackCode = c_uint


class HDErrorInfo(Structure):
    """``HDErrorInfo`` as returned by value from ``hdGetError()``."""

    _fields_ = [("errorCode", HDerror), ("internalErrorCode", c_int), ("hHD", HHD)]


HDSchedulerCallback = CFUNCTYPE(HDCallbackCode, c_void_p)
"""``HDCallbackCode (*)(void *pUserData)``; keep a reference for its lifetime."""

# --- constants (hdDefines.h v3.00.66, hdScheduler.h) -----------------------------

HD_CALLBACK_DONE = 0
HD_CALLBACK_CONTINUE = 1
HD_DEFAULT_DEVICE = None
HD_INVALID_HANDLE = 0xFFFFFFFF
HD_DEFAULT_SCHEDULER_PRIORITY = 32767

HD_SUCCESS = 0x0000
HD_INVALID_ENUM = 0x0100
HD_INVALID_VALUE = 0x0101
HD_INVALID_OPERATION = 0x0102
HD_INVALID_INPUT_TYPE = 0x0103
HD_BAD_HANDLE = 0x0104
HD_WARM_MOTORS = 0x0200
HD_EXCEEDED_MAX_FORCE = 0x0201
HD_EXCEEDED_MAX_FORCE_IMPULSE = 0x0202
HD_EXCEEDED_MAX_VELOCITY = 0x0203
HD_FORCE_ERROR = 0x0204
HD_DEVICE_FAULT = 0x0300
HD_DEVICE_ALREADY_INITIATED = 0x0301
HD_COMM_ERROR = 0x0302
HD_COMM_CONFIG_ERROR = 0x0303
HD_TIMER_ERROR = 0x0304
HD_ILLEGAL_BEGIN = 0x0400
HD_ILLEGAL_END = 0x0401
HD_FRAME_ERROR = 0x0402
HD_INVALID_PRIORITY = 0x0500
HD_SCHEDULER_FULL = 0x0501
HD_INVALID_LICENSE = 0x0600

HD_CURRENT_BUTTONS = 0x2000
HD_CURRENT_SAFETY_SWITCH = 0x2001
HD_CURRENT_INKWELL_SWITCH = 0x2002
HD_CURRENT_ENCODER_VALUES = 0x2010
HD_CURRENT_POSITION = 0x2050
HD_CURRENT_VELOCITY = 0x2051
HD_CURRENT_TRANSFORM = 0x2052
HD_CURRENT_ANGULAR_VELOCITY = 0x2053
HD_CURRENT_JACOBIAN = 0x2054
HD_CURRENT_JOINT_ANGLES = 0x2100
HD_CURRENT_GIMBAL_ANGLES = 0x2150
HD_DEVICE_MODEL_TYPE = 0x2501
HD_DEVICE_SERIAL_NUMBER = 0x2504
HD_MAX_WORKSPACE_DIMENSIONS = 0x2550
HD_USABLE_WORKSPACE_DIMENSIONS = 0x2551
HD_INPUT_DOF = 0x2553
HD_OUTPUT_DOF = 0x2554
HD_UPDATE_RATE = 0x2600
HD_INSTANTANEOUS_UPDATE_RATE = 0x2601
HD_NOMINAL_MAX_STIFFNESS = 0x2602
HD_NOMINAL_MAX_FORCE = 0x2603
HD_NOMINAL_MAX_CONTINUOUS_FORCE = 0x2604
HD_MOTOR_TEMPERATURE = 0x2605
HD_NOMINAL_MAX_DAMPING = 0x2609
HD_CURRENT_FORCE = 0x2700
HD_FORCE_OUTPUT = 0x4000
HD_MAX_FORCE_CLAMPING = 0x4001
HD_FORCE_RAMPING = 0x4002
HD_SOFTWARE_FORCE_LIMIT = 0x4003

HD_CALIBRATION_OK = 0x5000
HD_CALIBRATION_NEEDS_UPDATE = 0x5001
HD_CALIBRATION_NEEDS_MANUAL_INPUT = 0x5002
HD_CALIBRATION_ENCODER_RESET = 1 << 0
HD_CALIBRATION_AUTO = 1 << 1
HD_CALIBRATION_INKWELL = 1 << 2

ERROR_NAMES: dict[int, str] = {
    value: name for name, value in list(globals().items())
    if name.startswith("HD_") and isinstance(value, int)
    and (0x0100 <= value < 0x0700 or value == HD_SUCCESS)
    and name not in ("HD_CALLBACK_DONE", "HD_CALLBACK_CONTINUE")
}
"""Vendor error code -> its ``HD_`` name."""

# --- errors mapped into hapbridge's tree -------------------------------------------


class HDCommError(DeviceDisconnectedError):
    """libHD lost the device (HD_COMM_ERROR, HD_COMM_CONFIG_ERROR).

    A :class:`~hapbridge.errors.DeviceDisconnectedError` that also
    carries the vendor's ``code`` and ``vendor_message`` like
    :class:`~hapbridge.errors.DeviceFaultError` does.
    """

    def __init__(self, message: str, code: int, vendor_message: str | None = None) -> None:
        self.code = code
        self.vendor_message = vendor_message
        super().__init__(f"{message} (vendor code 0x{code:04x}: {vendor_message})")


class HDBusyError(DeviceBusyError):
    """The device is already initialised (HD_DEVICE_ALREADY_INITIATED)."""

    def __init__(self, message: str, code: int, vendor_message: str | None = None) -> None:
        self.code = code
        self.vendor_message = vendor_message
        super().__init__(f"{message} (vendor code 0x{code:04x}: {vendor_message})")


_COMM_CODES = frozenset({HD_COMM_ERROR, HD_COMM_CONFIG_ERROR})


def error_from_code(code: int, vendor_message: str | None, what: str, internal: int = 0) -> DeviceError:
    """Map a libHD error code to an exception of hapbridge's tree.

    Parameters
    ----------
    code : int
        ``HDErrorInfo.errorCode``.
    vendor_message : str or None
        ``hdGetErrorString(code)``.
    what : str
        The call or situation, for the message (``"hdInitDevice"``).
    internal : int
        ``HDErrorInfo.internalErrorCode`` (device-generated), shown when non-zero.

    Returns
    -------
    DeviceError
        :class:`HDCommError` (a DeviceDisconnectedError) for communication
        errors, :class:`HDBusyError` for a device already in use, otherwise
        :class:`~hapbridge.errors.DeviceFaultError`; all carry ``code``
        and ``vendor_message``.
    """
    name = ERROR_NAMES.get(code, "unknown HD error")
    msg = f"{what} failed with {name}"
    if internal:
        msg += f" (internal code {internal})"
    if code in _COMM_CODES:
        return HDCommError(msg, code, vendor_message)
    if code == HD_DEVICE_ALREADY_INITIATED:
        return HDBusyError(msg + "; another program (or this one) already holds the device", code, vendor_message)
    return DeviceFaultError(msg, code=code, vendor_message=vendor_message)


# --- loading -------------------------------------------------------------------------

SEARCH_PATHS = ("/usr/lib/libHD.so", "/usr/lib64/libHD.so", "/usr/local/lib/libHD.so",
                "/usr/lib/x86_64-linux-gnu/libHD.so", "/opt/OpenHaptics/Developer/lib/libHD.so")

NOT_FOUND_HELP = (
    "OpenHaptics libHD.so was not found (searched {searched}). Install the Geomagic/3D Systems "
    "'Touch Device Driver' and 'OpenHaptics Developer Edition' packages for Linux (they install "
    "/usr/lib/libHD.so), or set library_path in the device table to where libHD.so is. "
    "See docs/omni.md."
)

# (name, restype, argtypes) of every call we make.
_SIGNATURES: tuple[tuple[str, object, list], ...] = (
    ("hdInitDevice", HHD, [c_char_p]),
    ("hdDisableDevice", None, [HHD]),
    ("hdMakeCurrentDevice", None, [HHD]),
    ("hdEnable", None, [HDenum]),
    ("hdDisable", None, [HDenum]),
    ("hdIsEnabled", HDboolean, [HDenum]),
    ("hdStartScheduler", None, []),
    ("hdStopScheduler", None, []),
    ("hdSetSchedulerRate", None, [HDulong]),
    ("hdScheduleAsynchronous", HDSchedulerHandle, [HDSchedulerCallback, c_void_p, HDushort]),
    ("hdScheduleSynchronous", None, [HDSchedulerCallback, c_void_p, HDushort]),
    ("hdUnschedule", None, [HDSchedulerHandle]),
    ("hdBeginFrame", None, [HHD]),
    ("hdEndFrame", None, [HHD]),
    ("hdGetDoublev", None, [HDenum, POINTER(HDdouble)]),
    ("hdGetIntegerv", None, [HDenum, POINTER(HDint)]),
    ("hdGetBooleanv", None, [HDenum, POINTER(HDboolean)]),
    ("hdGetString", c_char_p, [HDenum]),
    ("hdSetDoublev", None, [HDenum, POINTER(HDdouble)]),
    ("hdGetError", HDErrorInfo, []),
    ("hdGetErrorString", c_char_p, [HDerror]),
    ("hdCheckCalibration", HDenum, []),
    ("hdUpdateCalibration", None, [HDenum]),
)


_SERVO_CALLS = frozenset({"hdBeginFrame", "hdEndFrame", "hdGetDoublev", "hdGetIntegerv", "hdGetBooleanv",
                          "hdSetDoublev", "hdGetError", "hdMakeCurrentDevice", "hdEnable", "hdDisable"})


def find_library(library_path: str | os.PathLike | None = None) -> str:
    """Return the path of libHD to load.

    Parameters
    ----------
    library_path : path, optional
        An explicit library (the device option ``library_path``); it must exist.

    Raises
    ------
    DeviceNotFoundError
        With install instructions when no library is found.
    """
    if library_path is not None:
        path = os.fspath(library_path)
        if not os.path.isfile(path):
            raise DeviceNotFoundError(NOT_FOUND_HELP.format(searched=repr(path)))
        return path
    found = ctypes.util.find_library("HD")
    if found:
        return found
    for path in SEARCH_PATHS:
        if os.path.isfile(path):
            return path
    raise DeviceNotFoundError(NOT_FOUND_HELP.format(searched=", ".join(("ldconfig -p (libHD)",) + SEARCH_PATHS)))


class LibHD:
    """A loaded libHD with typed functions and error checking.

    Parameters
    ----------
    library_path : path, optional
        See :func:`find_library`.

    Attributes
    ----------
    path : str
    lib : ctypes.CDLL
        The library; its functions have argtypes/restype set. ``CDLL`` releases
        the GIL around every call, so a call that waits for the servo thread
        (``hdUnschedule``, ``hdStopScheduler``) cannot deadlock with a Python
        callback waiting for the GIL.
    servo_lib : ctypes.PyDLL
        The frame calls (``hdMakeCurrentDevice``, ``hdEnable`` / ``hdDisable``,
        ``hdBeginFrame``, ``hdGet*v``, ``hdSetDoublev``, ``hdEndFrame``,
        ``hdGetError``) as functions that keep the GIL, for use
        inside the servo callback only: they just copy device state, and
        releasing and re-taking the GIL around each would cost up to one
        interpreter switch interval (5 ms) each while another thread runs
        Python. Never call a function that can block from ``servo_lib``.
    """

    def __init__(self, library_path: str | os.PathLike | None = None) -> None:
        self.path = find_library(library_path)
        try:
            self.lib = ctypes.CDLL(self.path)
        except OSError as exc:
            raise DeviceNotFoundError(f"{self.path} could not be loaded: {exc}. "
                                      + NOT_FOUND_HELP.format(searched=repr(self.path))) from exc
        missing = []
        for name, restype, argtypes in _SIGNATURES:
            try:
                fn = getattr(self.lib, name)
            except AttributeError:
                missing.append(name)
                continue
            fn.restype = restype
            fn.argtypes = argtypes
        if missing:
            raise DeviceNotFoundError(f"{self.path} is not a usable libHD: it lacks {', '.join(missing)}")
        # The same library again, as functions that keep the GIL (ctypes.PyDLL):
        # for the servo callback only, see servo_lib.
        self.servo_lib = ctypes.PyDLL(self.path)
        for name, restype, argtypes in _SIGNATURES:
            if name in _SERVO_CALLS:
                fn = getattr(self.servo_lib, name)
                fn.restype = restype
                fn.argtypes = argtypes

    def __getattr__(self, name: str):
        # Typed vendor functions: lib.hdInitDevice(...) is also self.hdInitDevice(...).
        if name.startswith("hd"):
            return getattr(self.lib, name)
        raise AttributeError(name)

    def error_string(self, code: int) -> str:
        """``hdGetErrorString(code)`` as text."""
        raw = self.lib.hdGetErrorString(code)
        return raw.decode("utf-8", "replace") if raw else ""

    def pop_errors(self) -> list[HDErrorInfo]:
        """Drain this thread's libHD error stack (oldest first, at most 64)."""
        errors = []
        for _ in range(64):
            info = self.lib.hdGetError()
            if info.errorCode == HD_SUCCESS:
                break
            errors.append(info)
        return errors

    def check(self, what: str) -> None:
        """Raise the first pending libHD error (mapped), after draining the rest.

        Raises
        ------
        DeviceError
            See :func:`error_from_code`.
        """
        errors = self.pop_errors()
        if errors:
            first = errors[0]
            raise error_from_code(first.errorCode, self.error_string(first.errorCode), what,
                                  first.internalErrorCode)

    def get_string(self, pname: int, what: str) -> str:
        """``hdGetString(pname)`` as text, checked."""
        raw = self.lib.hdGetString(pname)
        self.check(what)
        return raw.decode("utf-8", "replace") if raw else ""

    def get_double(self, pname: int, what: str) -> float:
        """One value of ``hdGetDoublev(pname)``, checked."""
        buf = (HDdouble * 16)()
        self.lib.hdGetDoublev(pname, buf)
        self.check(what)
        return float(buf[0])

    def get_int(self, pname: int, what: str) -> int:
        """One value of ``hdGetIntegerv(pname)``, checked."""
        buf = (HDint * 16)()
        self.lib.hdGetIntegerv(pname, buf)
        self.check(what)
        return int(buf[0])


__all__ = [name for name in dir() if name.startswith(("HD", "hd"))] + [
    "ERROR_NAMES", "HDBusyError", "HDCommError", "LibHD", "error_from_code", "find_library",
]
