"""What to do about a device error: the hints ``hapbridge devices`` and ``hapbridge check``
print for the usual lab causes, and the project's one udev rules file.

The permission hint names the rules file and how to install it; it never
quotes rules of its own, so it cannot disagree with the file
(``udev/99-hapbridge.rules``, shipped in the package and printed by
``hapbridge devices udev-rules``).
"""

from __future__ import annotations

import os
from importlib import resources

from hapbridge import errors

UDEV_RULES_FILE = "99-hapbridge.rules"
UDEV_INSTALL = (f"Install hapbridge's udev rules: `hapbridge devices udev-rules | sudo tee "
                f"/etc/udev/rules.d/{UDEV_RULES_FILE}`, then `sudo udevadm control --reload-rules && sudo udevadm "
                "trigger`; join the groups (`sudo usermod -aG plugdev,dialout $USER`), log in again and re-plug the "
                "device.")


def udev_rules() -> str:
    """The text of the shipped udev rules file."""
    return (resources.files("hapbridge") / "udev" / UDEV_RULES_FILE).read_text(encoding="utf-8")


HINTS: list[tuple[type[BaseException], str]] = [
    (errors.DevicePermissionError, "the OS refused access. " + UDEV_INSTALL),
    (errors.DeviceBusyError,
     "another driver or process holds the device: `fuser -v PORT` or `lsof PORT` names it "
     f"(ModemManager probes new /dev/ttyACM* ports: {UDEV_RULES_FILE} keeps it away from the DAQ)."),
    (errors.DeviceNotFoundError,
     "the device, port or library is not there: check the cable, the power and the name you gave."),
    (errors.DeviceTimeoutError,
     "the device did not answer in time: is it powered, on the right port, streaming, and does "
     "n_channels / can_ids match its firmware?"),
    (errors.DeviceDisconnectedError, "the device went away while in use: check the cable, the hub and the power."),
    (errors.ProtocolError, "the bytes do not follow the protocol: wrong device on that port, or wrong firmware?"),
    (errors.UnknownDeviceTypeError, "`hapbridge devices list` shows the known types and whether they load."),
]

# Extra words for one device family, after the hint of the error class.
TYPE_HINTS: dict[tuple[type[BaseException], str], str] = {
    (errors.DeviceBusyError, "novint-falcon"):
        "For the Falcon the kernel's ftdi_sio driver may hold the USB interface: unbind it or `sudo rmmod ftdi_sio`.",
    (errors.DeviceNotFoundError, "novint-falcon"):
        "The Falcon is USB 0403:cb48 (`lsusb -d 0403:cb48`); pyusb needs libusb-1.0 installed.",
    (errors.DeviceNotFoundError, "phantom-omni"):
        "The Phantom Omni / Touch needs OpenHaptics: its installer puts libHD.so in /usr/lib (or /usr/lib64, "
        "/opt/OpenHaptics/Developer/<version>/lib); point the device's library_path option at it.",
    (errors.DeviceNotFoundError, "force-sensor-serial"):
        "List the ports with `ls /dev/ttyACM* /dev/ttyUSB*` (or `python -m serial.tools.list_ports`).",
    (errors.DeviceNotFoundError, "force-sensor-can"):
        "`ip link show` lists SocketCAN interfaces (bring one up with `sudo ip link set can0 up type can "
        "bitrate 1000000`); slcan/pcan need their adapter and python-can extra installed.",
    (errors.DeviceBusyError, "force-sensor-can"): "Another program may own the CAN adapter.",
}


def hint_for(exc: BaseException, type_name: str | None = None) -> str | None:
    """The hint for an error of :mod:`hapbridge.errors` (and a device type), or None."""
    for cls, text in HINTS:
        if isinstance(exc, cls):
            extra = TYPE_HINTS.get((cls, type_name or ""))
            return f"{text} {extra}" if extra else text
    return None


def holders(path: str) -> list[str]:
    """Processes with ``path`` open, as ``"pid 123 (name)"`` (Linux ``/proc``; those we may inspect)."""
    try:
        target = os.path.realpath(path)
    except (OSError, TypeError):
        return []
    found = []
    for pid in os.listdir("/proc") if os.path.isdir("/proc") else []:
        if not pid.isdigit():
            continue
        fd_dir = f"/proc/{pid}/fd"
        try:
            fds = os.listdir(fd_dir)
        except OSError:
            continue
        for fd in fds:
            try:
                if os.readlink(f"{fd_dir}/{fd}") == target:
                    with open(f"/proc/{pid}/comm") as fh:
                        found.append(f"pid {pid} ({fh.read().strip()})")
                    break
            except OSError:
                continue
    return found
