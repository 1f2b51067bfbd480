"""The one exception tree of hapbridge.

Every class also inherits the builtin it refines (python-can's habit:
``CanTimeoutError(CanError, TimeoutError)``), so callers may catch either the
project's class or the builtin. Messages name the field, the value and the rule.
"""

from __future__ import annotations


RESULT_FAILED = 1
"""Exit status of a command that finished but whose result failed the check it makes:
``hapbridge demo`` or ``hapbridge audit --strict`` when the audit says the run was not
passive, ``hapbridge sim`` when non-finite values were recorded."""


class HapbridgeError(Exception):
    """Root of every error raised on purpose by hapbridge.

    ``exit_code`` is the command line's exit status for it (the table is in
    ``docs/lab.md``): 2 usage or configuration, 3 device, 4 link, 5 runtime
    (a safety rule or the loop stopped the run), 6 the run's outputs could not
    be written.
    """

    exit_code = 2


class ConfigError(HapbridgeError, ValueError):
    """A configuration or scenario value breaks a rule.

    Parameters
    ----------
    key : str
        Dotted path of the offending key, e.g. ``"channel.alpha_f"``.
    value : object
        The value found.
    rule : str
        The rule it breaks, in words.
    """

    def __init__(self, key: str, value: object, rule: str) -> None:
        self.key = key
        self.value = value
        self.rule = rule
        super().__init__(f"{shorten(str(key), 120)} = {shorten(repr(value), 300)}: {rule}")


def shorten(text: str, limit: int) -> str:
    """``text`` cut to ``limit`` characters (saying how long it was), so a huge value in a
    file never becomes a huge error line."""
    if len(text) <= limit:
        return text
    return f"{text[:limit]}... ({len(text)} characters)"


# --- devices -----------------------------------------------------------------


class DeviceError(HapbridgeError):
    """Anything that goes wrong with a device."""

    exit_code = 3


class UnknownDeviceTypeError(DeviceError, LookupError):
    """The registry has no device type by that name (a configuration mistake: exit 2)."""

    exit_code = 2


class DeviceStateError(DeviceError, RuntimeError):
    """A call made in the wrong lifecycle state (e.g. a force while not active)."""


class DeviceCommandError(DeviceError, ValueError):
    """A command that cannot be applied at all (non-finite, wrong shape)."""


class DeviceDataError(DeviceError, ValueError):
    """A reading from the device that is non-finite, out of range or stale."""


class DeviceNonFiniteError(DeviceDataError):
    """A reading with NaN or inf in it (never passed on to a controller)."""


class DeviceSaturatedError(DeviceDataError):
    """A sensor reading at the end of its range (overload): the true value is unknown."""


class DeviceFaultError(DeviceError, RuntimeError):
    """The device or its vendor library reported a fault.

    Parameters
    ----------
    message : str
        What happened.
    code : int, optional
        The vendor's error code, when there is one.
    vendor_message : str, optional
        The vendor's text for that code.
    """

    def __init__(self, message: str, code: int | None = None, vendor_message: str | None = None) -> None:
        self.code = code
        self.vendor_message = vendor_message
        detail = ""
        if code is not None:
            detail = f" (vendor code 0x{code:04x}"
            detail += f": {vendor_message})" if vendor_message else ")"
        super().__init__(message + detail)


class DeviceIOError(DeviceError, OSError):
    """Bytes could not be moved to or from the device."""


class DeviceNotFoundError(DeviceIOError, FileNotFoundError):
    """The device, port or library is not there."""


class DevicePermissionError(DeviceIOError, PermissionError):
    """The operating system refused access (udev rule missing, group)."""


class DeviceBusyError(DeviceIOError, BlockingIOError):
    """Another driver or process holds the device."""


class DeviceDisconnectedError(DeviceIOError, ConnectionError):
    """The device went away while in use (unplugged, port closed, bus gone)."""


class DeviceTimeoutError(DeviceIOError, TimeoutError):
    """The device did not answer in time."""


class ProtocolError(DeviceError, ValueError):
    """Bytes from a device do not follow its protocol (framing, checksum)."""


# --- links and the bridge ----------------------------------------------------


class LinkError(HapbridgeError, ConnectionError):
    """The network link between sites failed."""

    exit_code = 4


class FrameError(HapbridgeError, ValueError):
    """A wire frame was rejected by the decoder.

    Parameters
    ----------
    reason : str
        A short, stable reason key used in counters (``"crc"``, ``"version"``...).
    detail : str
        Human-readable detail.
    """

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


class SafetyError(HapbridgeError, RuntimeError):
    """A safety rule refused to go on (e.g. delay rate above the configured bound), or
    the control loop stopped on an error (forces zeroed, records saved)."""

    exit_code = 5


class OutputError(HapbridgeError, OSError):
    """A run's outputs (records, stats) could not be written (disk full, folder gone)."""

    exit_code = 6


class SiteExitError(HapbridgeError, RuntimeError):
    """A site daemon another command started (the demo's) ended with an error; the
    command exits with that site's status (a site killed by a signal: 5, runtime).

    Parameters
    ----------
    message : str
    site_exit_code : int
        The site process' exit status (negative: killed by that signal).
    """

    def __init__(self, message: str, site_exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = site_exit_code if 2 <= site_exit_code <= 6 else SafetyError.exit_code


class MissingExtraError(HapbridgeError, ImportError):
    """A command needs an optional part of hapbridge that is not installed (exit 2).

    Parameters
    ----------
    what : str
        What needs it (``"the chapter-5/6 mobile scenarios"``).
    extra : str
        The extra that installs it (``"mobile"``).
    module : str
        The module that is missing.
    """

    def __init__(self, what: str, extra: str, module: str) -> None:
        self.extra = extra
        self.module = module
        super().__init__(f"{what} need {module}, which is not installed: install hapbridge's [{extra}] extra "
                         f"(in a checkout: .venv/bin/pip install -c requirements.lock -e '.[{extra}]'; "
                         "`make venv` installs everything)")
