"""Force sensing: FUTEK LLB-130 load cells read through a DAQ.

- :mod:`.serial_protocol` / :mod:`.can_protocol`: the wire formats, pure.
- :mod:`.calibration`: counts -> newtons, tare, two-point, low-pass, TOML files.
- :mod:`.serial_daq` / :mod:`.can_daq`: the devices (reader thread + latest slot).
- :mod:`.attach`: :class:`SensorizedDevice`, a device whose samples carry the
  force a sensor measured.
"""
