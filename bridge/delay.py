"""Emulated delay profiles T(t), shared by the scenario runners and the daemon.

Delay-profile schema (one TOML table, ``[delay.forward]`` or ``[delay.backward]``)::

    kind = "constant"                      # T(t) = value_s
    value_s = 0.5

    kind = "sines"                         # T(t) = offset_s + sum_k a_k sin(omega_k t)
    offset_s = 0.15
    terms = [[0.02, 8.0], [0.06, 7.0]]     # [amplitude_s, omega_rad_per_s]

    kind = "trace"                         # T(t) read from a CSV file of t_s,delay_s rows,
    file = "delay.csv"                     # linearly interpolated, held outside its range

A profile is callable, ``profile(t_s) -> delay_s``, vectorised by
:meth:`DelayProfile.values`, and knows a bound on its rate
(:meth:`DelayProfile.max_rate`, the ``eps`` of thesis (3.39)/(3.40) must be
at least this) and its minimum. A delay below zero anywhere is rejected with a
:class:`~hapbridge.errors.ConfigError`.

The profile is applied at a receiver (:mod:`hapbridge.bridge.runtime.receiver`): a sample
received at ``t`` is released to the channel at ``t + T(t)``. The scenario runners use the
same receivers (:mod:`hapbridge.bridge.runtime.lockstep`).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hapbridge.errors import ConfigError
from hapbridge.validate import Table, check_number

KINDS = ("constant", "sines", "trace")


class DelayProfile:
    """Base of the delay profiles: ``T(t)`` in seconds, ``T >= 0`` everywhere."""

    kind = ""

    def __call__(self, t_s: float) -> float:
        raise NotImplementedError

    def values(self, t_s: np.ndarray) -> np.ndarray:
        """``T(t)`` for an array of times (s), shape preserved."""
        return np.array([self(float(t)) for t in np.asarray(t_s, dtype=float).ravel()]).reshape(np.shape(t_s))

    def max_rate(self) -> float:
        """An upper bound on ``|dT/dt|`` over all t (dimensionless)."""
        raise NotImplementedError

    def min_delay_s(self) -> float:
        """A lower bound on ``T(t)`` over all t (s); >= 0 for a valid profile."""
        raise NotImplementedError

    def describe(self) -> dict[str, Any]:
        """The profile as a plain dict (for summaries)."""
        raise NotImplementedError


class ConstantDelay(DelayProfile):
    """``T(t) = value_s``."""

    kind = "constant"

    def __init__(self, value_s: float, *, key: str = "delay") -> None:
        self.value_s = check_number(f"{key}.value_s", value_s, nonneg=True)

    def __call__(self, t_s: float) -> float:
        return self.value_s

    def values(self, t_s: np.ndarray) -> np.ndarray:
        return np.full(np.shape(t_s), self.value_s)

    def max_rate(self) -> float:
        return 0.0

    def min_delay_s(self) -> float:
        return self.value_s

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "value_s": self.value_s}


class SinesDelay(DelayProfile):
    """``T(t) = offset_s + sum_k amplitude_k sin(omega_k t)`` (thesis, table 3.3).

    Rate bound ``sum_k |amplitude_k omega_k|``; minimum bound
    ``offset_s - sum_k |amplitude_k|``, which must be >= 0 (a conservative
    test: the profile is refused when it *could* go negative; the thesis'
    ``T_m`` meets it with equality, so rounding below zero is clipped to 0).
    """

    kind = "sines"

    def __init__(self, offset_s: float, terms: Sequence[Sequence[float]], *, key: str = "delay") -> None:
        self.offset_s = check_number(f"{key}.offset_s", offset_s)
        if not isinstance(terms, (list, tuple)) or any(not isinstance(t, (list, tuple)) or len(t) != 2 for t in terms):
            raise ConfigError(f"{key}.terms", terms, "must be a list of [amplitude_s, omega_rad_per_s] pairs")
        self.terms = [(check_number(f"{key}.terms", a), check_number(f"{key}.terms", w)) for a, w in terms]
        self._a = np.array([a for a, _ in self.terms], dtype=float)
        self._w = np.array([w for _, w in self.terms], dtype=float)
        if self.min_delay_s() < -1e-12:
            raise ConfigError(f"{key}.offset_s", offset_s,
                              f"offset_s - sum|amplitude_s| = {self.min_delay_s():.6g} s: the delay could become < 0")

    def __call__(self, t_s: float) -> float:
        T = self.offset_s
        for a, w in self.terms:
            T += a * math.sin(w * t_s)
        return T if T > 0.0 else 0.0

    def values(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=float)
        return np.maximum(self.offset_s + (self._a * np.sin(np.multiply.outer(t, self._w))).sum(axis=-1), 0.0)

    def rate(self, t_s: np.ndarray) -> np.ndarray:
        """``dT/dt`` (dimensionless)."""
        t = np.asarray(t_s, dtype=float)
        return (self._a * self._w * np.cos(np.multiply.outer(t, self._w))).sum(axis=-1)

    def max_rate(self) -> float:
        return float(np.abs(self._a * self._w).sum())

    def min_delay_s(self) -> float:
        m = self.offset_s - float(np.abs(self._a).sum())
        return 0.0 if -1e-12 < m < 0.0 else m

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "offset_s": self.offset_s, "terms": [list(t) for t in self.terms]}


class TraceDelay(DelayProfile):
    """``T(t)`` from samples ``(t_s, delay_s)``, linearly interpolated, held outside."""

    kind = "trace"

    def __init__(self, t_s: Sequence[float], delay_s: Sequence[float], *, key: str = "delay", file: str = "") -> None:
        t = np.asarray(t_s, dtype=float)
        d = np.asarray(delay_s, dtype=float)
        where = f"{key}.file" if file else key
        what = file or "trace"
        if t.ndim != 1 or t.shape != d.shape or t.size < 2:
            raise ConfigError(where, what, "needs >= 2 rows of t_s,delay_s")
        if not (np.isfinite(t).all() and np.isfinite(d).all()):
            raise ConfigError(where, what, "must hold finite numbers only")
        if not np.all(np.diff(t) > 0):
            raise ConfigError(where, what, "t_s must be strictly increasing")
        if d.min() < 0:
            i = int(np.argmin(d))
            raise ConfigError(where, what, f"delay_s must be >= 0 everywhere; row {i + 1} has {d[i]:.6g} s")
        self.t, self.d, self.file = t, d, file

    @classmethod
    def from_csv(cls, file: str | Path, *, key: str = "delay") -> "TraceDelay":
        """Read ``t_s,delay_s`` rows (an optional header row and ``#`` comments are skipped)."""
        path = Path(file)
        try:
            with path.open() as fh:
                rows = [r for r in csv.reader(fh) if r and not r[0].lstrip().startswith("#")]
        except OSError as exc:
            raise ConfigError(f"{key}.file", str(file), f"cannot be read ({exc.strerror})") from None
        try:
            if rows:
                try:
                    float(rows[0][0])
                except ValueError:
                    rows = rows[1:]
            data = [(float(r[0]), float(r[1])) for r in rows]
        except (ValueError, IndexError):
            raise ConfigError(f"{key}.file", str(file), "must hold two numeric columns t_s,delay_s") from None
        if not data:
            raise ConfigError(f"{key}.file", str(file), "holds no rows")
        t, d = zip(*data)
        return cls(t, d, key=key, file=str(file))

    def __call__(self, t_s: float) -> float:
        return float(np.interp(t_s, self.t, self.d))

    def values(self, t_s: np.ndarray) -> np.ndarray:
        return np.interp(np.asarray(t_s, dtype=float), self.t, self.d)

    def max_rate(self) -> float:
        return float(np.abs(np.diff(self.d) / np.diff(self.t)).max())

    def min_delay_s(self) -> float:
        return float(self.d.min())

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "file": self.file, "rows": int(self.t.size)}


def profile_from_table(table: Table, *, base_dir: Path | None = None) -> DelayProfile:
    """Build a profile from its (strict) table; unknown keys are refused.

    Parameters
    ----------
    table : Table
        E.g. ``root.table("channel").table("delay").table("forward")``.
    base_dir : Path, optional
        Folder a relative trace ``file`` is resolved against (the scenario's).
    """
    kind = table.string("kind", choices=KINDS)
    key = table.path or "delay"
    if kind == "constant":
        prof: DelayProfile = ConstantDelay(table.number("value_s", nonneg=True), key=key)
    elif kind == "sines":
        prof = SinesDelay(table.number("offset_s", nonneg=True), table.raw("terms", required=True), key=key)
    else:
        file = table.string("file")
        path = Path(file)
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        prof = TraceDelay.from_csv(path, key=key)
    table.reject_unknown()
    return prof


def make_profile(cfg: Mapping[str, Any], *, key: str = "delay", base_dir: Path | None = None) -> DelayProfile:
    """:func:`profile_from_table` on a plain mapping."""
    return profile_from_table(Table(cfg, key), base_dir=base_dir)
