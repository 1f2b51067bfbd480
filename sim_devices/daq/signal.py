"""The simulated load-cell signal of the DAQ doubles: forces to ADC counts, the inverse of the driver calibration."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from hapbridge.drivers.force_sensor import serial_protocol
from hapbridge.drivers.force_sensor.calibration import Calibration, ChannelCalibration

ForceProfile = Callable[[float], Sequence[float]]
"""Channel forces (N), shape (n_channels,), as a function of device time (s)."""

ADC_MAX = serial_protocol.COUNTS_24BIT_MAX
ADC_MIN = serial_protocol.COUNTS_24BIT_MIN


def example_calibration(n_channels: int = 1, offset_counts: float = 12000.0) -> Calibration:
    """The double's default calibration: an LLB-130-like chain with example values.

    10 lb (44.48 N) capacity, 1 mV/V, 5 V excitation, gain 128, a bipolar 24-bit
    ADC with 2.5 V full scale (2**23 / 2.5 counts/V). These are *examples*, not
    the lab's sheet (which is unconfirmed): scale ~ 2.07e-5 N/count.
    """
    from hapbridge.drivers.force_sensor.calibration import sheet_scale_n_per_count

    scale = sheet_scale_n_per_count(44.48, 1.0, 5.0, 128.0, 2 ** 23 / 2.5)
    return Calibration(tuple(ChannelCalibration(axis=c % 3, sign=1, offset_counts=offset_counts + 500.0 * c,
                                                scale_n_per_count=scale, source="sheet")
                             for c in range(n_channels)))


class LoadCellSignal:
    """Counts a DAQ would read for a given force profile.

    Parameters
    ----------
    calibration : Calibration
        The chain's true calibration (the double inverts it).
    force_n : callable or float or sequence
        Channel forces (N) as a function of time, or constant.
    noise_counts : float
        Standard deviation of the Gaussian noise (counts).
    seed : int
    """

    def __init__(self, calibration: Calibration, force_n: ForceProfile | float | Sequence[float] = 0.0,
                 noise_counts: float = 0.0, seed: int = 0) -> None:
        self.calibration = calibration
        self.n_channels = calibration.n_channels
        self.noise_counts = float(noise_counts)
        self.rng = np.random.default_rng(seed)
        self.set_force(force_n)
        self.saturated = False

    def set_force(self, force_n: ForceProfile | float | Sequence[float]) -> None:
        """Change the force profile (callable of time, or a constant)."""
        if callable(force_n):
            self._profile = force_n
        else:
            const = np.broadcast_to(np.asarray(force_n, dtype=float), (self.n_channels,)).copy()
            self._profile = lambda t, c=const: c

    def counts(self, t_s: float) -> tuple[list[int], bool]:
        """Counts per channel at device time ``t_s`` and whether any saturated."""
        f = np.asarray(self._profile(t_s), dtype=float).reshape(self.n_channels)
        c = self.calibration.counts_for(f)
        if self.noise_counts > 0:
            c = c + self.noise_counts * self.rng.standard_normal(self.n_channels)
        if self.saturated:
            c = np.full(self.n_channels, float(ADC_MAX))
        c = np.rint(np.nan_to_num(c, nan=0.0, posinf=ADC_MAX, neginf=ADC_MIN))
        clipped = bool(((c >= ADC_MAX) | (c <= ADC_MIN)).any())
        c = np.clip(c, ADC_MIN, ADC_MAX)
        return [int(x) for x in c], clipped
