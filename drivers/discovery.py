"""What is plugged in: the devices ``hapbridge devices scan`` finds, each with the
site-config snippet that uses it.

- Novint Falcons by USB id (0403:cb48) through pyusb, in the enumeration order
  the driver's ``usb_index`` counts; whether ``ftdi_sio`` holds one, whether
  permission is missing;
- serial ports (pyserial's port listing): a Falcon bound to ``ftdi_sio``, the
  force DAQ's boards (the ids of ``udev/99-hapbridge.rules``) and any other USB
  serial port; with ``probe`` each is opened and listened to for the DAQ's frames
  (channel count and rate from the frames themselves);
- CAN interfaces: python-can's config detection for the hardware interfaces,
  plus SocketCAN interfaces that exist but are down (``/sys/class/net``);
- OpenHaptics devices where ``libHD`` loads: the default device and any
  configuration names given, opened (configured, no force) and closed again.

Every snippet is written the way the lab configs use the device: a Falcon as
``device = {...}`` and a force sensor as ``force_sensor = {...}`` inside the
``[devices.options]`` of a ``sensorized`` slave (``configs/lab_slave.toml``), an
Omni as the ``type`` line and ``[devices.options]`` of a ``[[devices]]`` entry
(``configs/lab_master.toml``). Nothing here needs the
devices' vendor libraries beyond what the drivers themselves import, and a
missing piece (no libusb, no libHD) is a note, never an error.
"""

from __future__ import annotations

import errno
import logging
import os
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hapbridge.drivers.hints import UDEV_INSTALL, hint_for
from hapbridge.errors import DeviceError

FALCON_USB_ID = (0x0403, 0xCB48)
DAQ_BOARDS = {(0x16C0, 0x0483): "Teensy (PJRC USB serial)", (0x0483, 0x5740): "STM32 (ST virtual COM port)"}
"""USB ids of the DAQ boards the reference firmware runs on (as in the udev rules)."""
CAN_INTERFACES = ("socketcan", "pcan", "kvaser", "ixxat", "vector", "gs_usb")
"""python-can interfaces asked to detect hardware (the software buses, ``virtual`` and
``udp_multicast``, only when named)."""
ARPHRD_CAN = 280
FIRMWARE_PLACEHOLDER = "nvent_firmware.bin"


@dataclass(frozen=True)
class Found:
    """One device found.

    Attributes
    ----------
    kind : str
        What it is (``novint-falcon``, ``force DAQ``, ``serial port``, ``CAN``, ``phantom-omni``).
    where : str
        Where it is (USB bus and address, a device path, a CAN channel).
    detail : str
        What was learnt about it.
    options : dict
        The device's config table, ``type`` included (empty when it cannot be used).
    problem : str
        Why it cannot be used now, and what to do (empty when it can).
    """

    kind: str
    where: str
    detail: str
    options: dict[str, Any] = field(default_factory=dict)
    problem: str = ""

    @property
    def snippet(self) -> str:
        """The TOML to paste into a site config (see the module docstring)."""
        opts = self.options
        if not opts:
            return ""
        if opts["type"] == "novint-falcon":
            return f"device = {toml_inline(opts)}"
        if opts["type"].startswith("force-sensor-"):
            return f"force_sensor = {toml_inline(opts)}"
        rest = {k: v for k, v in opts.items() if k != "type"}
        return "\n".join([f"type = {_toml_value(opts['type'])}", "[devices.options]"] +
                         [f"{k} = {_toml_value(v)}" for k, v in rest.items()])


def toml_inline(options: dict[str, Any]) -> str:
    """``{ key = value, ... }`` for strings, numbers, booleans and lists of them."""
    return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in options.items()) + " }"


def _toml_value(v: Any) -> str:
    import tomli_w

    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return tomli_w.dumps({"v": v}).strip()[len("v = "):]


# --- Falcons on USB --------------------------------------------------------------------


def scan_falcons_usb(backend=None) -> tuple[list[Found], list[str]]:
    """Falcons by USB id through pyusb (``backend``: a pyusb back end; default libusb)."""
    try:
        import usb.core
        import usb.util
    except ImportError as exc:
        return [], [f"pyusb is not installed ({exc}): no USB scan for Falcons"]
    try:
        devs = list(usb.core.find(find_all=True, idVendor=FALCON_USB_ID[0], idProduct=FALCON_USB_ID[1],
                                  backend=backend))
    except usb.core.NoBackendError:
        return [], ["pyusb found no libusb back end: install libusb-1.0 (Debian: libusb-1.0-0) to scan for Falcons"]
    found = []
    for i, dev in enumerate(devs):
        where = f"USB bus {dev.bus} address {dev.address}"
        ports = ".".join(str(p) for p in (getattr(dev, "port_numbers", None) or ()))
        detail = f"Novint Falcon (FTDI {FALCON_USB_ID[0]:04x}:{FALCON_USB_ID[1]:04x}), usb_index {i}" + (
            f", port path {dev.bus}-{ports}" if ports else "")
        options = {"type": "novint-falcon", "usb_index": i, "firmware_file": FIRMWARE_PLACEHOLDER}
        problem = ""
        try:
            if dev.is_kernel_driver_active(0):
                problem = ("the kernel's ftdi_sio holds its interface: add detach_kernel_driver = true to the options, "
                           "or use its tty with transport = \"serial\"")
        except usb.core.USBError as exc:
            if getattr(exc, "errno", None) in (errno.EACCES, errno.EPERM):
                problem = "permission denied. " + UDEV_INSTALL
            else:
                problem = f"USB error ({exc})"
        except NotImplementedError:
            pass
        finally:
            usb.util.dispose_resources(dev)
        found.append(Found("novint-falcon", where, detail, options, problem))
    return found, []


# --- serial ports -----------------------------------------------------------------------


def by_id_links(dev_dir: Path = Path("/dev/serial/by-id")) -> dict[str, str]:
    """Real device path -> its stable ``/dev/serial/by-id/...`` name."""
    out = {}
    try:
        for link in sorted(dev_dir.iterdir()):
            out.setdefault(os.path.realpath(link), str(link))
    except OSError:
        pass
    return out


def probe_daq(path: str, seconds: float = 0.5) -> tuple[int, int, float | None] | None:
    """Listen on a serial port for the DAQ's frames: ``(n_channels, frames, rate_hz)``,
    None when none came (rate from the frames' own clock, None with fewer than two).

    Raises
    ------
    DeviceError
        The port cannot be opened (mapped like the driver's errors).
    """
    import serial

    from hapbridge.drivers.force_sensor import serial_protocol as sp
    from hapbridge.drivers.force_sensor.serial_daq import open_error

    try:
        port = serial.Serial(path, 115200, timeout=0.05, exclusive=True)
    except (serial.SerialException, OSError) as exc:
        raise open_error(path, exc) from exc
    buf = bytearray()
    try:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end and len(buf) < 1 << 20:
            buf += port.read(4096)
    finally:
        port.close()
    n = sp.find_channel_count(bytes(buf))
    if n is None:
        return None
    frames = sp.StreamDecoder(n).feed(bytes(buf))
    rate = None
    if len(frames) >= 2:
        span_us = sum((b.timestamp_us - a.timestamp_us) % (1 << 32) for a, b in zip(frames, frames[1:]))
        rate = (len(frames) - 1) / (span_us * 1e-6) if span_us else None
    return n, len(frames), rate


def scan_serial_ports(ports: Iterable | None = None, *, probe: bool = False, probe_s: float = 0.5,
                      by_id: dict[str, str] | None = None) -> list[Found]:
    """Serial ports by pyserial's listing (``ports``: its ``ListPortInfo`` objects; default all).

    Ports without a USB id (``/dev/ttyS*``) are left out unless probed.
    """
    if ports is None:
        from serial.tools import list_ports

        ports = list_ports.comports()
    by_id = by_id_links() if by_id is None else by_id
    found = []
    for p in ports:
        vid, pid = getattr(p, "vid", None), getattr(p, "pid", None)
        if vid is None and not probe:
            continue
        stable = by_id.get(os.path.realpath(p.device), p.device)
        ident = f"USB {vid:04x}:{pid:04x}" if vid is not None else "no USB id"
        desc = ", ".join(x for x in (getattr(p, "manufacturer", None), getattr(p, "product", None),
                                     getattr(p, "serial_number", None) and f"serial {p.serial_number}") if x)
        where = p.device + (f" ({stable})" if stable != p.device else "")
        if (vid, pid) == FALCON_USB_ID:
            found.append(Found("novint-falcon", where, f"Novint Falcon on ftdi_sio ({ident})",
                               {"type": "novint-falcon", "transport": "serial", "serial_port": stable,
                                "firmware_file": FIRMWARE_PLACEHOLDER}))
            continue
        board = DAQ_BOARDS.get((vid, pid))
        kind = "force DAQ" if board else "serial port"
        detail = f"{board or 'serial port'} ({ident}{', ' + desc if desc else ''})"
        options = {"type": "force-sensor-serial", "port": stable, "n_channels": 1,
                   "calibration_file": "calib/force.toml"}
        problem = ""
        if probe:
            try:
                heard = probe_daq(p.device, probe_s)
            except DeviceError as exc:
                heard, problem = None, f"{exc}" + (f" Hint: {hint_for(exc, 'force-sensor-serial')}"
                                                   if hint_for(exc, 'force-sensor-serial') else "")
            if heard is None and vid is None:
                continue  # a plain UART (/dev/ttyS*) with nothing on it, or none at all
            if heard is not None:
                n, frames, rate = heard
                kind = "force DAQ"
                detail += f"; streams DAQ frames: {n} channel(s), {frames} frames in {probe_s:g} s" + (
                    f", {rate:.0f} Hz by its clock" if rate else "")
                options["n_channels"] = n
            elif not problem:
                detail += "; no DAQ frames heard"
        found.append(Found(kind, where, detail, options, problem))
    return found


# --- CAN ------------------------------------------------------------------------------------


def scan_can(interfaces: Sequence[str] = CAN_INTERFACES, *, sys_class_net: Path = Path("/sys/class/net")
             ) -> list[Found]:
    """CAN channels python-can detects for ``interfaces``, and SocketCAN interfaces that are down."""
    found = []
    seen = set()
    try:
        import can
    except ImportError:
        return [Found("CAN", "-", "python-can is not installed: no CAN scan")]
    quiet = logging.getLogger("can")
    level = quiet.level
    quiet.setLevel(logging.CRITICAL)  # vendor back ends that are absent say so at WARNING
    try:
        configs = can.detect_available_configs(interfaces=list(interfaces))
    finally:
        quiet.setLevel(level)
    for c in configs:
        key = (c.get("interface"), str(c.get("channel")))
        if key in seen:
            continue
        seen.add(key)
        found.append(Found("CAN", f"{key[0]} {key[1]}", "python-can detects it", _can_options(key[0], key[1])))
    if "socketcan" in interfaces:
        try:
            names = sorted(os.listdir(sys_class_net))
        except OSError:
            names = []
        for name in names:
            try:
                if int((sys_class_net / name / "type").read_text().strip()) != ARPHRD_CAN:
                    continue
                state = (sys_class_net / name / "operstate").read_text().strip()
            except (OSError, ValueError):
                continue
            if ("socketcan", name) in seen:
                continue
            found.append(Found("CAN", f"socketcan {name}", f"SocketCAN interface, {state}",
                               _can_options("socketcan", name),
                               f"it is {state}: `sudo ip link set {name} up type can bitrate 1000000` (your "
                               "amplifier's bit rate)"))
    return found


def _can_options(interface: str, channel: str) -> dict[str, Any]:
    return {"type": "force-sensor-can", "interface": interface, "channel": channel, "can_ids": [0x100],
            "calibration_file": "calib/force.toml"}


# --- OpenHaptics ----------------------------------------------------------------------------


def scan_openhaptics(library_path: str | None = None, names: Sequence[str | None] = (None,)
                     ) -> tuple[list[Found], list[str]]:
    """Open each OpenHaptics configuration name (None: ``HD_DEFAULT_DEVICE``) through the
    Omni driver where libHD loads, report its model, serial number and servo rate."""
    from hapbridge.drivers import registry
    from hapbridge.drivers.omni import libhd
    from hapbridge.errors import DeviceNotFoundError

    try:
        path = libhd.find_library(library_path)
    except DeviceNotFoundError:
        return [], ["libHD not found (OpenHaptics not installed, or pass --libhd PATH): no Phantom Omni / Touch scan"]
    found = []
    for name in names:
        options: dict[str, Any] = {"type": "phantom-omni"}
        if library_path is not None:
            options["library_path"] = str(library_path)
        if name is not None:
            options["device_name"] = name
        label = f"{path}: " + (repr(name) if name is not None else "the default device")
        try:
            dev = registry.create("phantom-omni", {k: v for k, v in options.items() if k != "type"})
            with dev:
                s = dev.spec
                detail = (f"{s.model}" + (f", serial {dev.serial_number}" if dev.serial_number else "") +
                          f", servo {s.nominal_rate_hz:.0f} Hz, max force {s.max_force_n:.2f} N")
            found.append(Found("phantom-omni", label, detail, options))
        except DeviceError as exc:
            hint = hint_for(exc, "phantom-omni")
            found.append(Found("phantom-omni", label, "could not be opened", options,
                               f"{exc}" + (f" Hint: {hint}" if hint else "")))
    return found, []


# --- all of it ------------------------------------------------------------------------------


def scan(*, usb_backend=None, ports: Iterable | None = None, probe: bool = False, probe_s: float = 0.5,
         can_interfaces: Sequence[str] = CAN_INTERFACES, libhd_path: str | None = None,
         omni_names: Sequence[str | None] = (None,), by_id: dict[str, str] | None = None
         ) -> tuple[list[Found], list[str]]:
    """Every scan above; returns what was found and notes on what could not be looked at."""
    found, notes = scan_falcons_usb(usb_backend)
    found += scan_serial_ports(ports, probe=probe, probe_s=probe_s, by_id=by_id)
    found += scan_can(can_interfaces)
    omni, more = scan_openhaptics(libhd_path, omni_names)
    return found + omni, notes + more


__all__ = ["CAN_INTERFACES", "DAQ_BOARDS", "FALCON_USB_ID", "Found", "probe_daq", "scan", "scan_can",
           "scan_falcons_usb", "scan_openhaptics", "scan_serial_ports", "toml_inline"]
