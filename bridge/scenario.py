"""What every scenario runner shares: strict TOML reading, typed look-ups that
name the key and the rule, progress on a terminal, summaries, and batched rerun
recordings.

A scenario file's top-level ``kind`` picks its runner (see
:data:`hapbridge.bridge.sim_cmd.RUNNERS`); the runner validates every key it
knows and rejects the rest with :meth:`Table.reject_unknown`.
"""

from __future__ import annotations

import json
import math
import sys
import time
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..drivers.errors import ConfigError


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; a missing file or a syntax error is a :class:`ConfigError`."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError("file", str(p), "does not exist") from None
    except OSError as exc:
        raise ConfigError("file", str(p), f"cannot be read ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("file", str(p), f"is not valid TOML ({exc})") from None


class Table:
    """A view of one TOML table that remembers its dotted path and which keys
    were read, so unknown keys can be refused by name.

    Example
    -------
    >>> t = Table({"mass_kg": 0.1}, "masters")
    >>> t.number("mass_kg", positive=True)
    0.1
    >>> t.reject_unknown()
    """

    def __init__(self, data: Mapping[str, Any], path: str = "") -> None:
        if not isinstance(data, Mapping):
            raise ConfigError(path or "<root>", data, "must be a table")
        self.data = data
        self.path = path
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = ..., *, required: bool = False) -> Any:
        self.used.add(name)
        if name in self.data:
            return self.data[name]
        if required or default is ...:
            raise ConfigError(self.key(name), None, "is required")
        return default

    def table(self, name: str, *, required: bool = True) -> "Table":
        self.used.add(name)
        if name not in self.data:
            if required:
                raise ConfigError(self.key(name), None, "is required (a table)")
            return Table({}, self.key(name))
        return Table(self.data[name], self.key(name))

    def number(self, name: str, default: Any = ..., *, positive: bool = False, nonneg: bool = False,
               lt: float | None = None, le: float | None = None) -> float:
        v = self.raw(name, default)
        return check_number(self.key(name), v, positive=positive, nonneg=nonneg, lt=lt, le=le)

    def integer(self, name: str, default: Any = ..., *, minimum: int | None = None, maximum: int | None = None) -> int:
        v = self.raw(name, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(self.key(name), v, "must be an integer")
        if minimum is not None and v < minimum:
            raise ConfigError(self.key(name), v, f"must be >= {minimum}")
        if maximum is not None and v > maximum:
            raise ConfigError(self.key(name), v, f"must be <= {maximum}")
        return v

    def string(self, name: str, default: Any = ..., *, choices: Sequence[str] | None = None) -> str:
        v = self.raw(name, default)
        if not isinstance(v, str):
            raise ConfigError(self.key(name), v, "must be a string")
        if choices is not None and v not in choices:
            raise ConfigError(self.key(name), v, f"must be one of {list(choices)}")
        return v

    def boolean(self, name: str, default: Any = ...) -> bool:
        v = self.raw(name, default)
        if not isinstance(v, bool):
            raise ConfigError(self.key(name), v, "must be true or false")
        return v

    def per_item(self, name: str, count: int, default: Any = ..., *, positive: bool = False, nonneg: bool = False) -> list[float]:
        """A scalar (same for every item) or a list of ``count`` numbers."""
        v = self.raw(name, default)
        items = list(v) if isinstance(v, (list, tuple)) else [v] * count
        if len(items) != count:
            raise ConfigError(self.key(name), v, f"must be a number or a list of {count} numbers")
        return [check_number(self.key(name), x, positive=positive, nonneg=nonneg) for x in items]

    def vector(self, name: str, n: int, default: Any = ..., *, positive: bool = False, nonneg: bool = False) -> list[float]:
        """A list of exactly ``n`` finite numbers (each checked like :meth:`number`)."""
        v = self.raw(name, default)
        if not isinstance(v, (list, tuple)) or len(v) != n:
            raise ConfigError(self.key(name), v, f"must be a list of {n} numbers")
        return [check_number(self.key(name), x, positive=positive, nonneg=nonneg) for x in v]

    def matrix(self, name: str, rows: int, cols: int, default: Any = ..., *, what: str = "") -> np.ndarray:
        """A list of ``rows`` lists of ``cols`` finite numbers."""
        v = self.raw(name, default)
        shape_rule = f"must be {rows} rows x {cols} columns" + (f" ({what})" if what else "")
        if not isinstance(v, (list, tuple)) or len(v) != rows or any(
            not isinstance(r, (list, tuple)) or len(r) != cols for r in v
        ):
            raise ConfigError(self.key(name), v, shape_rule)
        for r in v:
            for x in r:
                check_number(self.key(name), x)
        return np.array(v, dtype=float)

    def reject_unknown(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            k = unknown[0]
            raise ConfigError(self.key(k), self.data[k], f"unknown key; known keys here: {sorted(self.used)}")


def overridden_choice(t: Table, name: str, default: str, choices: Sequence[str], override: str | None,
                      flag: str = "--controller") -> str:
    """``t.string(name, default, choices)``, replaced by a command-line ``override`` (checked, named ``flag``)."""
    value = t.string(name, default, choices=list(choices))
    if override is None:
        return value
    if override not in choices:
        raise ConfigError(flag, override, f"must be one of {list(choices)}")
    return override


def check_number(key: str, v: Any, *, positive: bool = False, nonneg: bool = False,
                 lt: float | None = None, le: float | None = None) -> float:
    """Return ``v`` as a float after checking it is a finite number within bounds."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(key, v, "must be a finite number")
    if positive and not v > 0:
        raise ConfigError(key, v, "must be > 0")
    if nonneg and not v >= 0:
        raise ConfigError(key, v, "must be >= 0")
    if lt is not None and not v < lt:
        raise ConfigError(key, v, f"must be < {lt}")
    if le is not None and not v <= le:
        raise ConfigError(key, v, f"must be <= {le}")
    return float(v)


class Progress:
    """A one-line progress indicator on a terminal; silent when stderr is not a TTY."""

    def __init__(self, label: str, total: int, *, stream=None, every_s: float = 0.25) -> None:
        self.label = label
        self.total = max(1, total)
        self.stream = stream or sys.stderr
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every_s = every_s
        self._last = 0.0
        self._t0 = time.perf_counter()

    def update(self, done: int) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last < self.every_s and done < self.total:
            return
        self._last = now
        frac = done / self.total
        eta = (now - self._t0) * (1 - frac) / frac if frac > 0 else float("nan")
        self.stream.write(f"\r{self.label}: {100 * frac:5.1f}%  eta {eta:5.1f}s ")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def write_json(path: Path, data: Mapping[str, Any]) -> None:
    """Write JSON with non-finite floats as ``null`` (never invalid JSON)."""

    def clean(o):
        if isinstance(o, float):
            return o if math.isfinite(o) else None
        if isinstance(o, np.floating):
            return clean(float(o))
        if isinstance(o, np.integer):
            return int(o)
        if isinstance(o, np.ndarray):
            return [clean(x) for x in o.tolist()]
        if isinstance(o, Mapping):
            return {str(k): clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(x) for x in o]
        return o

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(clean(data), indent=2) + "\n")


def save_rrd_series(path: Path, app_id: str, t_s: np.ndarray, series: Mapping[str, np.ndarray],
                    *, events: Sequence[tuple[float, str, str]] = ()) -> None:
    """Write scalar time series to a rerun recording in batches (``send_columns``).

    Parameters
    ----------
    path : Path
        Output ``.rrd`` file.
    app_id : str
    t_s : ndarray, shape (n,)
        Time stamps (s) on the ``t`` timeline.
    series : mapping entity path -> ndarray, shape (n,)
        Non-finite samples are dropped from the recording (and should be
        counted in the summary by the caller).
    events : sequence of (t_s, entity_path, text)
        Text log entries (e.g. safety events).
    """
    import rerun as rr

    rec = rr.RecordingStream(app_id)
    rec.save(str(path))
    send_scalar_series(rec, t_s, series)
    for t, entity, text in events:
        rec.set_time("t", duration=float(t))
        rec.log(entity, rr.TextLog(text))
    rec.flush()
    rec.disconnect()


def send_scalar_series(rec, t_s: np.ndarray, series: Mapping[str, np.ndarray]) -> None:
    """Send scalar time series to an open rerun recording in batches (``send_columns``) on the
    ``t`` timeline; non-finite samples are dropped (callers count them in their summaries)."""
    import rerun as rr

    t_s = np.asarray(t_s, dtype=float)
    for entity, values in series.items():
        values = np.asarray(values, dtype=float)
        ok = np.isfinite(values)
        if ok.any():
            rec.send_columns(entity, indexes=[rr.TimeColumn("t", duration=t_s[ok])],
                             columns=rr.Scalars.columns(scalars=values[ok]))
