"""Wire-level doubles of the force-sensor DAQs, so the real drivers run against them.

- :class:`PtyDaqDouble`: the microcontroller ADC of :mod:`...drivers.force_sensor.serial_protocol`
  on a pseudo-terminal (``pty.openpty()``, raw mode): a thread writes frames at
  ``rate_hz`` to the master side; the driver opens :attr:`PtyDaqDouble.port`.
- :class:`CanAmplifierDouble`: CAN strain-gauge amplifiers of
  :mod:`...drivers.force_sensor.can_protocol` on any python-can bus (``virtual``
  in one process, ``udp_multicast`` across processes).

Both produce a simulated load-cell signal, per channel ``c`` and frame ``k`` at
device time ``t_k = k / rate_hz``::

    counts_c = round(offset_c + f_c(t_k) / (sign_c * scale_c) + noise_counts * N(0, 1))

(the inverse of the driver's calibration; noise from a seeded generator),
clipped to the 24-bit ADC range with the saturation bit set when clipped.

Faults, as in the lab: :meth:`freeze` (firmware stops streaming, port stays
open), :meth:`repeat` (firmware keeps resending the same frame),
:meth:`unplug` (USB gone: the pty closes), :meth:`inject_garbage`,
:meth:`corrupt_next` (bad CRC), :meth:`saturate` (overload). NaN cannot
appear on the wire (integer counts), saturated counts can.

Run standalone for manual tests of the CLI::

    python -m hapbridge.sim_devices.daq serial --force-n 2.5
    hapbridge devices probe force-sensor-serial --option port=/dev/pts/7 --option raw_counts=true
"""

from hapbridge.sim_devices.daq.can_double import CanAmplifierDouble
from hapbridge.sim_devices.daq.serial_double import PtyDaqDouble
from hapbridge.sim_devices.daq.signal import ADC_MAX, ADC_MIN, ForceProfile, LoadCellSignal, example_calibration

__all__ = ["ADC_MAX", "ADC_MIN", "CanAmplifierDouble", "ForceProfile", "LoadCellSignal", "PtyDaqDouble",
           "example_calibration"]
