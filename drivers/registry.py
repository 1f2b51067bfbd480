"""Devices found by name in one table, extensible by the entry-point group
``hapbridge.devices`` (python-can's ``can.interface`` habit).

A site config names a device type (``type = "novint-falcon"``); nothing in the
loop special-cases a device by name. Modules are imported only when their type
is asked for, so a missing optional vendor library breaks only that type.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from importlib.metadata import entry_points
from typing import Any

from hapbridge.drivers.base import Clock, HapticDevice
from hapbridge.errors import ConfigError, UnknownDeviceTypeError
from hapbridge.extras import EXTRAS
from hapbridge.validate import nearest

ENTRY_POINT_GROUP = "hapbridge.devices"

BUILTIN_DEVICES: dict[str, str] = {
    # doubles
    "point-mass": "hapbridge.sim_devices.point_mass:PointMassDevice",
    "master-arm": "hapbridge.sim_devices.master_arm:MasterArmDevice",   # 2-DOF planar arm of thesis 7.3
    # real drivers
    "novint-falcon": "hapbridge.drivers.falcon.device:FalconDevice",
    "phantom-omni": "hapbridge.drivers.omni.device:OmniDevice",
    "force-sensor-serial": "hapbridge.drivers.force_sensor.serial_daq:SerialForceSensor",
    "force-sensor-can": "hapbridge.drivers.force_sensor.can_daq:CanForceSensor",
    "sensorized": "hapbridge.drivers.force_sensor.attach:SensorizedDevice",
}


def available() -> dict[str, str]:
    """Return every known device type name -> ``module:Class`` target."""
    table = dict(BUILTIN_DEVICES)
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        table.setdefault(ep.name, ep.value)
    return table


def device_class(type_name: str) -> type[HapticDevice]:
    """Import and return the class registered under ``type_name``.

    Raises
    ------
    UnknownDeviceTypeError
        When no type has that name, or its module cannot be imported.
    """
    table = available()
    try:
        target = table[type_name]
    except KeyError:
        near = nearest(type_name, table)
        raise UnknownDeviceTypeError(
            f"unknown device type {type_name!r}{f'; did you mean {near}?' if near else ''}; known types: "
            f"{', '.join(sorted(table))}"
        ) from None
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
        cls = getattr(module, attr)
    except (ImportError, AttributeError) as exc:
        missing = getattr(exc, "name", None)
        extra = next((e for e, mods in EXTRAS.items() if missing in mods), None)
        hint = f" (install the [{extra}] extra: pip install 'hapbridge[{extra}]')" if extra else ""
        raise UnknownDeviceTypeError(f"device type {type_name!r} ({target}) cannot be loaded: {exc}{hint}") from exc
    if not (isinstance(cls, type) and issubclass(cls, HapticDevice)):
        raise UnknownDeviceTypeError(f"{target} is not a HapticDevice")
    return cls


def create(type_name: str, options: Mapping[str, Any] | None = None, *, clock: Clock | None = None) -> HapticDevice:
    """Build a device of a registered type from its config table (not opened)."""
    if not isinstance(type_name, str):
        raise ConfigError("device.type", type_name, "must be a device type name")
    cls = device_class(type_name)
    return cls.from_config(dict(options or {}), clock=clock)
