"""Byte transports to the Falcon's FTDI chip: USB through pyusb, or a tty through pyserial.

Both implement :class:`~hapbridge.drivers.falcon.protocol.Transport`.

- :class:`UsbTransport` talks to the chip directly, sending the FTDI vendor
  requests itself the way libnifalcon's libusb back end does (VID 0x0403,
  PID 0xCB48, bulk OUT 0x02 / IN 0x81, 2 modem-status bytes stripped from
  every IN transfer). This is the path known to work; it needs the udev rule
  and no kernel driver bound to the interface.
- :class:`SerialTransport` uses a tty made by the kernel's ``ftdi_sio``
  (after ``echo 0403 cb48 > /sys/bus/usb-serial/drivers/ftdi_sio/new_id``):
  custom baud through pyserial (termios2 on Linux), DTR/RTS through
  TIOCMBIS/TIOCMBIC, latency through sysfs. Not verified on a real Falcon
  (see docs/falcon.md); a pty has no modem lines, which this transport
  tolerates and records in ``modem_lines_supported``.
"""

from __future__ import annotations

import errno
import math
import os
import select
import time
from pathlib import Path

from hapbridge.drivers.falcon import protocol as P
from hapbridge.drivers.hints import UDEV_INSTALL
from hapbridge.errors import (
    DeviceBusyError,
    DeviceDisconnectedError,
    DeviceIOError,
    DeviceNotFoundError,
    DevicePermissionError,
)

UDEV_HINT = UDEV_INSTALL


def _kernel_driver_name(dev, interface: int) -> str:
    """Name of the kernel driver bound to ``interface`` (from sysfs), or a best guess."""
    try:
        ports = ".".join(str(p) for p in (dev.port_numbers or ()))
        link = Path(f"/sys/bus/usb/devices/{dev.bus}-{ports}:1.{interface}/driver")
        if link.exists():
            return os.path.basename(os.readlink(link))
    except Exception:
        pass
    return "ftdi_sio (most likely)"


class UsbTransport:
    """FTDI over pyusb.

    Parameters
    ----------
    index : int
        Which Falcon when several are plugged in (enumeration order).
    backend : usb.backend.IBackend, optional
        pyusb back end (default libusb1); tests pass the double's fake back end.
    detach_kernel_driver : bool
        Detach a kernel driver (``ftdi_sio``) holding interface 0 instead of
        refusing with :class:`DeviceBusyError`.
    io_timeout_ms : int
        Timeout of control and bulk OUT transfers.
    """

    def __init__(self, index: int = 0, backend=None, detach_kernel_driver: bool = False, io_timeout_ms: int = 1000) -> None:
        import usb.core
        import usb.util

        self._usb = usb
        self._timeout_ms = int(io_timeout_ms)
        self._rx = bytearray()
        self._dev = None
        try:
            devs = list(usb.core.find(find_all=True, idVendor=P.FTDI_VID, idProduct=P.FALCON_PID, backend=backend))
        except usb.core.NoBackendError as exc:
            raise DeviceNotFoundError(f"no libusb back end for pyusb ({exc}); install libusb-1.0") from None
        if len(devs) <= index:
            raise DeviceNotFoundError(
                f"no Novint Falcon (USB {P.FTDI_VID:04x}:{P.FALCON_PID:04x}) number {index} found "
                f"({len(devs)} present); check the cable, try a port without a hub, and `lsusb`")
        dev = devs[index]
        try:
            if dev.is_kernel_driver_active(0):
                if not detach_kernel_driver:
                    raise DeviceBusyError(
                        f"the kernel driver {_kernel_driver_name(dev, 0)} holds the Falcon's interface 0; "
                        "unbind it (echo the interface id to /sys/bus/usb/drivers/ftdi_sio/unbind), "
                        "use transport = \"serial\" with its tty, or set detach_kernel_driver = true")
                dev.detach_kernel_driver(0)
            usb.util.claim_interface(dev, 0)
        except usb.core.USBError as exc:
            raise self._translate(exc, "claiming interface 0") from None
        except NotImplementedError:
            usb.util.claim_interface(dev, 0)
        self._dev = dev

    def _translate(self, exc, what: str) -> DeviceIOError:
        code = getattr(exc, "errno", None)
        if code in (errno.EACCES, errno.EPERM):
            return DevicePermissionError(f"permission denied {what} on the Falcon. {UDEV_HINT}")
        if code == errno.EBUSY:
            return DeviceBusyError(f"the Falcon is busy while {what}: another process or the kernel driver "
                                   "ftdi_sio holds it (close other Falcon programs, or unbind ftdi_sio)")
        if code in (errno.ENODEV, errno.ENOENT, errno.EIO, errno.EPIPE, errno.ESHUTDOWN, errno.EPROTO):
            return DeviceDisconnectedError(f"the Falcon went away while {what} ({exc})")
        return DeviceIOError(f"USB error while {what}: {exc}")

    def _ctrl(self, request: int, value: int, what: str) -> None:
        if self._dev is None:
            raise DeviceDisconnectedError("USB transport is closed")
        try:
            self._dev.ctrl_transfer(P.FTDI_REQTYPE_OUT, request, value, 0, None, self._timeout_ms)
        except self._usb.core.USBError as exc:
            raise self._translate(exc, what) from None

    def write(self, data: bytes) -> None:
        if self._dev is None:
            raise DeviceDisconnectedError("USB transport is closed")
        try:
            n = self._dev.write(P.EP_OUT, data, self._timeout_ms)
        except self._usb.core.USBTimeoutError:
            raise DeviceDisconnectedError("the Falcon stopped accepting data (bulk OUT timed out)") from None
        except self._usb.core.USBError as exc:
            raise self._translate(exc, "writing") from None
        if n != len(data):
            raise DeviceIOError(f"short USB write: {n} of {len(data)} bytes")

    def read(self, size: int, timeout_s: float) -> bytes:
        if self._dev is None:
            raise DeviceDisconnectedError("USB transport is closed")
        deadline = time.monotonic() + timeout_s
        # return as soon as any payload is there (the FTDI sends status-only
        # transfers every latency period while it has nothing)
        while not self._rx:
            left_s = deadline - time.monotonic()
            if left_s <= 0:
                break
            try:
                chunk = self._dev.read(P.EP_IN, 64, max(1, math.ceil(left_s * 1000)))
            except self._usb.core.USBTimeoutError:
                break
            except self._usb.core.USBError as exc:
                raise self._translate(exc, "reading") from None
            # every FTDI IN transfer starts with 2 modem-status bytes
            self._rx += bytes(chunk[P.FTDI_STATUS_BYTES:])
        out = bytes(self._rx[:size])
        del self._rx[:size]
        return out

    def set_baud_divisor(self, divisor: int) -> None:
        P.ftdi_divisor_to_baud(divisor)  # validates
        self._ctrl(P.SIO_SET_BAUD_RATE, divisor, "setting the baud rate")

    def set_dtr(self, high: bool) -> None:
        self._ctrl(P.SIO_MODEM_CTRL, P.SIO_DTR_HIGH if high else P.SIO_DTR_LOW, "setting DTR")

    def set_rts(self, high: bool) -> None:
        self._ctrl(P.SIO_MODEM_CTRL, P.SIO_RTS_HIGH if high else P.SIO_RTS_LOW, "setting RTS")

    def set_line_8n1_no_flow(self) -> None:
        self._ctrl(P.SIO_SET_DATA, P.SIO_DATA_8N1, "setting 8N1")
        self._ctrl(P.SIO_SET_FLOW_CTRL, 0, "disabling flow control")

    def purge(self) -> None:
        self._ctrl(P.SIO_RESET, P.SIO_RESET_PURGE_RX, "purging RX")
        self._ctrl(P.SIO_RESET, P.SIO_RESET_PURGE_TX, "purging TX")
        self._rx.clear()

    def set_latency_ms(self, ms: int) -> None:
        self._ctrl(P.SIO_SET_LATENCY_TIMER, int(ms), "setting the latency timer")

    def close(self) -> None:
        dev, self._dev = self._dev, None
        if dev is None:
            return
        try:
            self._usb.util.release_interface(dev, 0)
        except Exception:
            pass
        try:
            self._usb.util.dispose_resources(dev)
        except Exception:
            pass


class SerialTransport:
    """A Falcon tty (``ftdi_sio``) through pyserial.

    Parameters
    ----------
    port : str
        Device path, e.g. ``/dev/ttyUSB0``.
    """

    def __init__(self, port: str) -> None:
        import serial

        self._serial_mod = serial
        self.port_path = str(port)
        self.modem_lines_supported = True
        self.latency_supported = True
        try:
            self._port = serial.Serial(self.port_path, baudrate=9600, bytesize=8, parity="N", stopbits=1,
                                       timeout=0, write_timeout=1.0, xonxoff=False, rtscts=False, dsrdtr=False)
        except serial.SerialException as exc:
            code = getattr(exc, "errno", None)
            if code in (errno.EACCES, errno.EPERM):
                raise DevicePermissionError(f"permission denied opening {self.port_path} (the rules give the "
                                            "Falcon's tty to plugdev). " + UDEV_HINT) from None
            if code == errno.ENOENT:
                raise DeviceNotFoundError(f"{self.port_path} does not exist: is the Falcon bound to ftdi_sio "
                                          "(echo 0403 cb48 > /sys/bus/usb-serial/drivers/ftdi_sio/new_id)?") from None
            if code == errno.EBUSY:
                raise DeviceBusyError(f"{self.port_path} is busy: another process has it open") from None
            raise DeviceIOError(f"cannot open {self.port_path}: {exc}") from None
        self._fd = self._port.fileno()

    def _fail(self, exc, what: str):
        raise DeviceDisconnectedError(f"{self.port_path}: the Falcon went away while {what} ({exc})") from None

    def write(self, data: bytes) -> None:
        try:
            n = os.write(self._fd, data)
        except OSError as exc:
            self._fail(exc, "writing")
        if n != len(data):
            raise DeviceIOError(f"{self.port_path}: short write {n} of {len(data)} bytes")

    def read(self, size: int, timeout_s: float) -> bytes:
        try:
            ready, _, _ = select.select([self._fd], [], [], max(0.0, timeout_s))
        except (OSError, ValueError) as exc:
            self._fail(exc, "waiting for data")
        if not ready:
            return b""
        try:
            data = os.read(self._fd, size)
        except OSError as exc:
            self._fail(exc, "reading")
        if not data:  # readable but empty: the other end is gone
            raise DeviceDisconnectedError(f"{self.port_path}: end of file (device gone)")
        return data

    def set_baud_divisor(self, divisor: int) -> None:
        baud = int(round(P.ftdi_divisor_to_baud(divisor)))
        try:
            self._port.baudrate = baud
        except (self._serial_mod.SerialException, OSError, ValueError) as exc:
            raise DeviceIOError(f"{self.port_path}: cannot set {baud} baud: {exc}") from None

    def _modem(self, attr: str, high: bool) -> None:
        try:
            setattr(self._port, attr, bool(high))
        except (self._serial_mod.SerialException, OSError) as exc:
            code = getattr(exc, "errno", None)
            if code in (errno.ENOTTY, errno.EINVAL):
                # a pty (or an adapter without modem lines): nothing to drive
                self.modem_lines_supported = False
                return
            self._fail(exc, f"setting {attr.upper()}")

    def set_dtr(self, high: bool) -> None:
        self._modem("dtr", high)

    def set_rts(self, high: bool) -> None:
        self._modem("rts", high)

    def set_line_8n1_no_flow(self) -> None:
        pass  # configured at open and kept by pyserial

    def purge(self) -> None:
        try:
            self._port.reset_input_buffer()
            self._port.reset_output_buffer()
        except (self._serial_mod.SerialException, OSError, ValueError) as exc:
            self._fail(exc, "purging")

    def set_latency_ms(self, ms: int) -> None:
        name = os.path.basename(os.path.realpath(self.port_path))
        path = Path(f"/sys/bus/usb-serial/devices/{name}/latency_timer")
        try:
            path.write_text(f"{int(ms)}\n")
        except OSError:
            self.latency_supported = False  # a pty, or no permission: keep the driver's default

    def close(self) -> None:
        port, self._port = getattr(self, "_port", None), None
        if port is not None:
            try:
                port.close()
            except Exception:
                pass
