"""Load-cell calibration: counts -> newtons, axis mapping, digital low-pass.

Per channel ``c`` (one strain-gauge bridge, e.g. a FUTEK LLB-130)::

    f_c = sign_c * scale_c * (counts_c - offset_c)                      (N)

with the scale either from the calibration sheet::

    scale = capacity_n / (rated_output_mv_per_v * 1e-3 * excitation_v * gain * adc_counts_per_v)

(N per count: the bridge gives ``rated_output * excitation`` volts at
capacity; the amplifier multiplies by ``gain``; the ADC gives
``adc_counts_per_v`` counts per volt at its input), or from a two-point
calibration with known loads, and the offset from a tare (mean counts at
rest). An optional first-order low-pass with cutoff ``f_c`` runs on each
channel force, discretised exactly for a step held over ``dt``::

    y_k = y_{k-1} + alpha (x_k - y_{k-1}),   alpha = 1 - exp(-2 pi f_c dt)

so its step response at the samples is ``1 - exp(-2 pi f_c t_k)``, the
continuous one (``alpha`` is :func:`hapbridge.control.filters.low_pass_coefficient`
at ``w_c = 2 pi f_c``). (The thesis filters in analogue before its Q8 card, section
3.3.2; this is the digital stand-in.) Channel forces land on Cartesian axes
(``axis``), giving ``force_n`` of shape (3,): ``force_n = A f`` with
``A[axis_c, c] = 1``.

Every value is unit-suffixed in the TOML file::

    version = 1
    cutoff_hz = 200.0            # 0 = no digital low-pass
    [[channels]]
    axis = "z"                   # "x", "y" or "z"
    sign = 1                     # 1 or -1: pressing gives a positive force
    offset_counts = 1234.5       # tare
    scale_n_per_count = 1.6e-6   # or a [channels.sheet] table:
    # sheet = { capacity_n = 44.48, rated_output_mv_per_v = 1.0, excitation_v = 5.0,
    #           gain = 128.0, adc_counts_per_v = 1677721.6 }
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from hapbridge.control.filters import low_pass_coefficient
from hapbridge.errors import ConfigError
from hapbridge.validate import Table, check_number, load_toml

FORMAT_VERSION = 1
AXES = ("x", "y", "z")
SHEET_KEYS = ("capacity_n", "rated_output_mv_per_v", "excitation_v", "gain", "adc_counts_per_v")


def sheet_scale_n_per_count(capacity_n: float, rated_output_mv_per_v: float, excitation_v: float,
                            gain: float, adc_counts_per_v: float, *, key: str = "sheet") -> float:
    """Scale (N/count) from the load cell's calibration sheet and the DAQ chain.

    Parameters
    ----------
    capacity_n : float
        Rated capacity (N).
    rated_output_mv_per_v : float
        Bridge output at capacity per volt of excitation (mV/V).
    excitation_v : float
        Bridge excitation (V).
    gain : float
        Amplifier (or ADC PGA) gain, dimensionless.
    adc_counts_per_v : float
        ADC counts per volt at its input (e.g. 2**23 / 2.5 for a bipolar
        24-bit converter with a 2.5 V full scale).

    Returns
    -------
    float
        ``capacity_n / (rated_output_mv_per_v * 1e-3 * excitation_v * gain * adc_counts_per_v)``.
    """
    vals = {}
    for name, v in zip(SHEET_KEYS, (capacity_n, rated_output_mv_per_v, excitation_v, gain, adc_counts_per_v)):
        vals[name] = check_number(f"{key}.{name}", v, positive=True)
    counts_at_capacity = (vals["rated_output_mv_per_v"] * 1e-3 * vals["excitation_v"] * vals["gain"]
                          * vals["adc_counts_per_v"])
    return vals["capacity_n"] / counts_at_capacity


def tare_offsets(counts: np.ndarray) -> np.ndarray:
    """Offsets (counts) as the mean of samples taken at rest.

    Parameters
    ----------
    counts : ndarray, shape (n_samples, n_channels)

    Returns
    -------
    ndarray, shape (n_channels,)
    """
    c = np.asarray(counts, dtype=float)
    if c.ndim != 2 or c.shape[0] < 1:
        raise ConfigError("tare.samples", c.shape, "needs an array of shape (n_samples >= 1, n_channels)")
    return c.mean(axis=0)


def two_point(counts_1: float, force_1_n: float, counts_2: float, force_2_n: float) -> tuple[float, float, int]:
    """Offset, scale and sign of the line through two known loads.

    ``f = sign * scale * (counts - offset)`` passes through ``(counts_1, force_1_n)``
    and ``(counts_2, force_2_n)``.

    Returns
    -------
    offset_counts : float
    scale_n_per_count : float
        > 0.
    sign : int
        +1 when counts grow with force, else -1.

    Raises
    ------
    ConfigError
        When the loads or the counts are equal (no line through them).
    """
    for k, v in (("counts_1", counts_1), ("force_1_n", force_1_n), ("counts_2", counts_2), ("force_2_n", force_2_n)):
        check_number(f"two_point.{k}", v)
    if force_1_n == force_2_n:
        raise ConfigError("two_point.force_2_n", force_2_n, "must differ from force_1_n")
    if counts_1 == counts_2:
        raise ConfigError("two_point.counts_2", counts_2,
                          "equals counts_1: the two loads gave the same reading (sensor not loaded or saturated?)")
    slope = (force_2_n - force_1_n) / (counts_2 - counts_1)
    offset = counts_1 - force_1_n / slope
    return float(offset), float(abs(slope)), 1 if slope > 0 else -1


@dataclass(frozen=True, slots=True)
class ChannelCalibration:
    """Calibration of one channel.

    Attributes
    ----------
    axis : int
        0, 1, 2 for x, y, z of the sensor frame.
    sign : int
        +1 or -1.
    offset_counts : float
    scale_n_per_count : float
        > 0.
    source : str
        How the scale was found: "given", "sheet" or "two-point".
    """

    axis: int = 2
    sign: int = 1
    offset_counts: float = 0.0
    scale_n_per_count: float = 1.0
    source: str = "given"


@dataclass(frozen=True)
class Calibration:
    """Calibration of a DAQ's channels (see the module docstring).

    Attributes
    ----------
    channels : tuple of ChannelCalibration
    cutoff_hz : float
        Digital low-pass cutoff; 0 disables it.
    """

    channels: tuple[ChannelCalibration, ...]
    cutoff_hz: float = 0.0
    _a: np.ndarray = field(init=False, repr=False, compare=False)
    _gain: np.ndarray = field(init=False, repr=False, compare=False)
    _offset: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.channels:
            raise ConfigError("calibration.channels", [], "needs at least one channel")
        check_number("calibration.cutoff_hz", self.cutoff_hz, nonneg=True)
        n = len(self.channels)
        a = np.zeros((3, n))
        for c, ch in enumerate(self.channels):
            a[ch.axis, c] = 1.0
        object.__setattr__(self, "_a", a)
        object.__setattr__(self, "_gain", np.array([ch.sign * ch.scale_n_per_count for ch in self.channels]))
        object.__setattr__(self, "_offset", np.array([ch.offset_counts for ch in self.channels]))

    @property
    def n_channels(self) -> int:
        return len(self.channels)

    @property
    def axis_matrix(self) -> np.ndarray:
        """``A``, shape (3, n_channels): ``force_n = A @ channel_forces``."""
        return self._a.copy()

    def channel_forces(self, counts: np.ndarray) -> np.ndarray:
        """``sign * scale * (counts - offset)`` per channel, shape (n_channels,) -> (n_channels,) N."""
        return self._gain * (np.asarray(counts, dtype=float) - self._offset)

    def channel_force(self, channel: int, counts: float) -> float:
        """``sign * scale * (counts - offset)`` of one channel (N)."""
        return float(self._gain[channel] * (counts - self._offset[channel]))

    def force_n(self, channel_forces_n: np.ndarray) -> np.ndarray:
        """Cartesian force, shape (3,), from channel forces, shape (n_channels,)."""
        return self._a @ channel_forces_n

    def counts_for(self, channel_forces_n: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`channel_forces` (what a double puts on the wire), shape (n_channels,)."""
        return self._offset + np.asarray(channel_forces_n, dtype=float) / self._gain

    def with_offsets(self, offsets_counts: Sequence[float]) -> "Calibration":
        """A copy with new tare offsets (one per channel)."""
        offs = list(offsets_counts)
        if len(offs) != self.n_channels:
            raise ConfigError("calibration.offset_counts", offs, f"needs {self.n_channels} values")
        return replace(self, channels=tuple(replace(ch, offset_counts=float(o)) for ch, o in zip(self.channels, offs)))

    def with_channel(self, index: int, **changes: Any) -> "Calibration":
        chans = list(self.channels)
        chans[index] = replace(chans[index], **changes)
        return replace(self, channels=tuple(chans))

    # --- TOML -------------------------------------------------------------------

    @classmethod
    def from_table(cls, table: Mapping[str, Any], *, key: str = "calibration") -> "Calibration":
        """Build from a config table (strict: unknown keys are refused by name)."""
        t = Table(table, key)
        t.reject_unknown({"version", "cutoff_hz", "channels"})
        version = t.raw("version", FORMAT_VERSION)
        if version != FORMAT_VERSION:
            raise ConfigError(t.key("version"), version, f"this hapbridge reads calibration version {FORMAT_VERSION}")
        cutoff = t.number("cutoff_hz", 0.0, nonneg=True)           # 0 = no digital low-pass
        chans = t.raw("channels", None)
        if not isinstance(chans, list) or not chans:
            raise ConfigError(t.key("channels"), chans, "must be a non-empty array of tables ([[channels]])")
        return cls(tuple(_channel_from_table(c, f"{key}.channels[{i}]") for i, c in enumerate(chans)), cutoff)

    def to_table(self) -> dict[str, Any]:
        """The TOML table (``version``, ``cutoff_hz``, ``channels``)."""
        return {
            "version": FORMAT_VERSION,
            "cutoff_hz": float(self.cutoff_hz),
            "channels": [
                {"axis": AXES[ch.axis], "sign": int(ch.sign), "offset_counts": float(ch.offset_counts),
                 "scale_n_per_count": float(ch.scale_n_per_count), "source": ch.source}
                for ch in self.channels
            ],
        }


def _channel_from_table(table: Any, key: str) -> ChannelCalibration:
    t = Table(table, key)
    t.reject_unknown({"axis", "sign", "offset_counts", "scale_n_per_count", "sheet", "source"})
    axis = t.raw("axis", "z")
    if isinstance(axis, str) and axis in AXES:
        axis_i = AXES.index(axis)
    elif isinstance(axis, int) and not isinstance(axis, bool) and 0 <= axis <= 2:
        axis_i = axis
    else:
        raise ConfigError(t.key("axis"), axis, "must be 'x', 'y' or 'z' (or 0, 1, 2)")
    sign = t.raw("sign", 1)
    if sign not in (1, -1) or isinstance(sign, bool):
        raise ConfigError(t.key("sign"), sign, "must be 1 or -1")
    offset = t.number("offset_counts", 0.0)
    if t.has("scale_n_per_count") and t.has("sheet"):
        raise ConfigError(t.key("sheet"), t.data["sheet"], "give scale_n_per_count or a sheet, not both")
    if t.has("sheet"):
        sheet = t.table("sheet")
        sheet.reject_unknown(SHEET_KEYS)
        scale = sheet_scale_n_per_count(*(sheet.raw(k, required=True) for k in SHEET_KEYS), key=sheet.path)
        source = "sheet"
    elif t.has("scale_n_per_count"):
        scale = t.number("scale_n_per_count", positive=True)
        source = t.string("source", "given")
    else:
        raise ConfigError(t.key("scale_n_per_count"), None, "is required (or a sheet table)")
    return ChannelCalibration(axis_i, int(sign), offset, scale, source)


def load_calibration(path: str | Path) -> Calibration:
    """Read a calibration TOML file (missing file or bad TOML -> ConfigError)."""
    return Calibration.from_table(load_toml(path, key="calibration_file"), key=str(Path(path)))


def save_calibration(cal: Calibration, path: str | Path, *, comment: str = "") -> None:
    """Write a calibration TOML file (readable by :func:`load_calibration`)."""
    import tomli_w

    text = tomli_w.dumps(cal.to_table())
    header = "# hapbridge force-sensor calibration (docs/force_daq.md)\n"
    if comment:
        header += "".join(f"# {line}\n" for line in comment.splitlines())
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(header + text)


class ChannelLowPass:
    """First-order low-pass on each channel (exact step discretisation, see module doc).

    Parameters
    ----------
    cutoff_hz : float
        0 disables the filter.
    n_channels : int
    """

    def __init__(self, cutoff_hz: float, n_channels: int) -> None:
        self.cutoff_hz = float(cutoff_hz)
        self._cutoff_rad_per_s = 2.0 * math.pi * self.cutoff_hz
        self.y = np.zeros(n_channels)
        self._primed = np.zeros(n_channels, dtype=bool)

    def reset(self) -> None:
        self.y[:] = 0.0
        self._primed[:] = False

    def step(self, channel: int, x: float, dt_s: float) -> float:
        """Filter one new value of one channel held over ``dt_s``; the first value primes the state."""
        if not self._primed[channel] or self.cutoff_hz <= 0.0:
            self.y[channel] = x
            self._primed[channel] = True
        else:
            self.y[channel] += low_pass_coefficient(self._cutoff_rad_per_s, dt_s) * (x - self.y[channel])
        return float(self.y[channel])


def default_calibration(n_channels: int) -> Calibration:
    """Raw counts as newtons (scale 1, no offset), channels on x, y, z in turn.

    Only for probing and for tare/two-point runs that will write a real file.
    """
    return Calibration(tuple(ChannelCalibration(axis=c % 3, source="given") for c in range(n_channels)))


__all__ = [
    "AXES",
    "Calibration",
    "ChannelCalibration",
    "ChannelLowPass",
    "FORMAT_VERSION",
    "SHEET_KEYS",
    "default_calibration",
    "load_calibration",
    "save_calibration",
    "sheet_scale_n_per_count",
    "tare_offsets",
    "two_point",
]
