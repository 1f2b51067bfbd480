"""The Falcon double behind pyusb: a fake FTDI back end, so pyusb's own code paths run against it."""

from __future__ import annotations

import array
import errno
import threading
import time

import usb.backend
import usb.core

from hapbridge.drivers.falcon import protocol as P
from hapbridge.realtime import wait_until_ns
from hapbridge.sim_devices.falcon.wire import REPLY_SPIN_S, FalconWire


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
