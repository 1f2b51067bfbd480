"""A device with a force sensor bolted on (registry type ``sensorized``).

The Novint Falcon has no force sensor; the thesis mounts a FUTEK LLB-130 on
each slave (section 3.3.2). :class:`SensorizedDevice` wraps the device and the
sensor into one :class:`~hapbridge.drivers.base.HapticDevice` whose samples
carry the measured contact force:

- its spec is the device's with ``has_force_sensor = True``;
- its lifecycle drives both: ``open`` opens the sensor, then the device (and
  closes the sensor again if the device fails); ``activate`` / ``deactivate``
  go to the device; ``close`` closes both, device first;
- ``force_n`` has shape (sensed_dof,): sensor axes ``force_axes`` (default
  the first ``sensed_dof`` of x, y, z) in the device frame;
- a sensor fault never becomes a zero force: with ``on_sensor_fault = "flag"``
  (the default) the sample has ``force_n = None`` and
  :attr:`Status.SENSOR_MISSING`, and the error is kept in
  :attr:`SensorizedDevice.last_sensor_error`; with ``"raise"`` the sensor's
  error propagates from ``read()``. Device errors always propagate.

Site config::

    [[devices]]
    name = "falcon-0"
    type = "sensorized"
    port = 0
    axis = 0
    [devices.options]
    on_sensor_fault = "flag"
    device = { type = "novint-falcon", firmware_file = "nvent_firmware.bin" }
    force_sensor = { type = "force-sensor-serial", port = "/dev/ttyACM0", calibration_file = "llb130.toml" }
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from hapbridge.drivers.base import Clock, HapticDevice, Sample, Status
from hapbridge.errors import ConfigError, DeviceError
from hapbridge.validate import unknown_rule

FAULT_POLICIES = ("flag", "raise")


class SensorizedDevice(HapticDevice):
    """A device whose samples carry a separate sensor's force (see the module doc).

    Parameters
    ----------
    device : HapticDevice
        The haptic device (closed).
    sensor : HapticDevice
        A force sensor (closed), ``spec.has_force_sensor`` true; its samples'
        ``force_n`` has shape (3,).
    on_sensor_fault : {"flag", "raise"}
    force_axes : sequence of int, optional
        Sensor axis for each of the device's sensed axes.
    """

    type_name = "sensorized"

    def __init__(self, device: HapticDevice, sensor: HapticDevice, on_sensor_fault: str = "flag",
                 force_axes: Sequence[int] | None = None) -> None:
        super().__init__()
        if not isinstance(device, HapticDevice):
            raise ConfigError("device.device", device, "must be a HapticDevice")
        if not (isinstance(sensor, HapticDevice) and sensor.spec.has_force_sensor):
            raise ConfigError("device.force_sensor", sensor, "must be a device with has_force_sensor = True")
        if on_sensor_fault not in FAULT_POLICIES:
            raise ConfigError("device.on_sensor_fault", on_sensor_fault, f"must be one of {list(FAULT_POLICIES)}")
        dof = device.spec.sensed_dof
        axes = list(range(dof)) if force_axes is None else list(force_axes)
        if len(axes) != dof or any(isinstance(a, bool) or not isinstance(a, int) or not 0 <= a <= 2 for a in axes):
            raise ConfigError("device.force_axes", force_axes, f"must list {dof} sensor axes, each 0, 1 or 2")
        self.device = device
        self.sensor = sensor
        self.on_sensor_fault = on_sensor_fault
        self._axes = np.array(axes, dtype=int)
        self.spec = dataclasses.replace(device.spec, has_force_sensor=True)
        self.sensor_faults = 0
        self.last_sensor_error: DeviceError | None = None

    @classmethod
    def from_config(cls, options: Mapping[str, Any], *, clock: Clock | None = None, **_: Any) -> "SensorizedDevice":
        """Build from ``{device = {type, ...}, force_sensor = {type, ...}, on_sensor_fault, force_axes}``
        through the registry; the clock goes to the device (the sensor streams in real time)."""
        from hapbridge.drivers import registry

        opts = dict(options)
        allowed = {"device", "force_sensor", "on_sensor_fault", "force_axes"}
        for k in opts:
            if k not in allowed:
                raise ConfigError(f"device.{k}", opts[k], unknown_rule(k, allowed, what="unknown option for sensorized",
                                                                        listing="allowed"))
        parts = {}
        for name in ("device", "force_sensor"):
            table = opts.get(name)
            if not isinstance(table, Mapping) or "type" not in table:
                raise ConfigError(f"device.{name}", table, "must be a table with a 'type' key")
            sub = dict(table)
            type_name = sub.pop("type")
            if type_name == cls.type_name:
                raise ConfigError(f"device.{name}.type", type_name, "a sensorized device cannot wrap another")
            parts[name] = registry.create(type_name, sub, clock=clock if name == "device" else None)
        return cls(parts["device"], parts["force_sensor"], on_sensor_fault=opts.get("on_sensor_fault", "flag"),
                   force_axes=opts.get("force_axes"))

    # --- hooks ------------------------------------------------------------------

    def _open(self) -> None:
        self.sensor.open()
        self.device.open()

    def _close(self) -> None:
        try:
            self.device.close()
        finally:
            self.sensor.close()

    def _activate(self) -> None:
        self.device.activate()

    def _deactivate(self) -> None:
        self.device.deactivate()

    def _apply_force(self, force_n: np.ndarray) -> None:
        if self.device.is_active:
            self.device.command_force(force_n)

    def _read(self) -> Sample:
        s = self.device.read()
        try:
            fs = self.sensor.read()
        except DeviceError as exc:
            self.sensor_faults += 1
            self.last_sensor_error = exc
            if self.on_sensor_fault == "raise":
                raise
            return dataclasses.replace(s, force_n=None, status=s.status | Status.SENSOR_MISSING)
        force = np.asarray(fs.force_n, dtype=float)[self._axes]
        return dataclasses.replace(s, force_n=force)

    def calibrate(self) -> None:
        """The device's calibration (homing); tare the sensor with :meth:`tare_sensor`."""
        self.device.calibrate()

    def tare_sensor(self, n_samples: int = 200) -> None:
        """Tare the sensor (device at rest, nothing touching it)."""
        tare = getattr(self.sensor, "tare", None)
        if tare is None:
            self.sensor.calibrate()
        else:
            tare(n_samples)


__all__ = ["FAULT_POLICIES", "SensorizedDevice"]
