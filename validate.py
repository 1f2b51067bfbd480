"""Strict reading of TOML files and the typed look-ups every config reader uses.

One module for every layer (drivers, simulated devices, models, control,
bridge, offline runners): a :class:`Table` remembers its dotted path and which
keys were read, so unknown keys are refused by name; the ``check_*`` functions
validate one value given as a Python argument (a constructor's keyword, a
dataclass field). Every check names the key, the value and the rule
(:class:`~hapbridge.errors.ConfigError`; the CLI turns it into exit status 2).
"""

from __future__ import annotations

import math
import numbers
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hapbridge.errors import ConfigError


def load_toml(path: str | Path, *, key: str = "file") -> dict[str, Any]:
    """Read a TOML file; a missing file or a syntax error is a :class:`ConfigError`
    naming ``key`` (e.g. ``"calibration_file"``) and the path."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(key, str(p), "does not exist") from None
    except OSError as exc:
        raise ConfigError(key, str(p), f"cannot be read ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(key, str(p), f"is not valid TOML ({exc})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(key, str(p), f"is not UTF-8 text (byte {exc.start}: {exc.reason}); TOML files are "
                                          "UTF-8") from None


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
        return check_integer(self.key(name), self.raw(name, default), minimum=minimum, maximum=maximum)

    def string(self, name: str, default: Any = ..., *, choices: Sequence[str] | None = None) -> str:
        v = self.raw(name, default)
        if not isinstance(v, str):
            raise ConfigError(self.key(name), v, "must be a string")
        if choices is not None and v not in choices:
            raise ConfigError(self.key(name), v, f"must be one of {list(choices)}")
        return v

    def boolean(self, name: str, default: Any = ...) -> bool:
        return check_boolean(self.key(name), self.raw(name, default))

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

    def refuse_old(self, name: str, use: str) -> None:
        """Refuse an old spelling of a key (or table) by name, saying what replaced it."""
        if name in self.data:
            self.used.add(name)
            raise ConfigError(self.key(name), self.data[name], f"is no longer read; use {use}")

    def reject_unknown(self, known: Iterable[str] | None = None) -> None:
        """Refuse the first key that was not read, or, with ``known``, that is
        not one of ``known`` (to refuse a misspelt key before reading any value)."""
        known = self.used if known is None else set(known)
        unknown = sorted(set(self.data) - known)
        if unknown:
            k = unknown[0]
            raise ConfigError(self.key(k), self.data[k], f"unknown key; known keys here: {sorted(known)}")


def overridden_choice(t: Table, name: str, default: str, choices: Sequence[str], override: str | None,
                      flag: str = "--controller") -> str:
    """``t.string(name, default, choices)``, replaced by a command-line ``override`` (checked, named ``flag``)."""
    value = t.string(name, default, choices=list(choices))
    if override is None:
        return value
    if override not in choices:
        raise ConfigError(flag, override, f"must be one of {list(choices)}")
    return override


def _is_number(v: Any) -> bool:
    """A real number that is not a bool (Python or numpy scalar)."""
    return isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))


def check_number(key: str, v: Any, *, positive: bool = False, nonneg: bool = False,
                 lt: float | None = None, le: float | None = None) -> float:
    """Return ``v`` as a float after checking it is a finite number within bounds."""
    if not _is_number(v) or not math.isfinite(v):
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


def check_integer(key: str, v: Any, *, minimum: int | None = None, maximum: int | None = None) -> int:
    """Return ``v`` as an int after checking it is an integer (not a bool) within bounds."""
    if not isinstance(v, numbers.Integral) or isinstance(v, (bool, np.bool_)):
        raise ConfigError(key, v, "must be an integer")
    if minimum is not None and v < minimum:
        raise ConfigError(key, v, f"must be >= {minimum}")
    if maximum is not None and v > maximum:
        raise ConfigError(key, v, f"must be <= {maximum}")
    return int(v)


def check_boolean(key: str, v: Any) -> bool:
    """Return ``v`` after checking it is ``True`` or ``False``."""
    if not isinstance(v, bool):
        raise ConfigError(key, v, "must be true or false")
    return v


def check_array(key: str, v: Any, shape: tuple[int, ...], *, positive: bool = False, nonneg: bool = False) -> np.ndarray:
    """Return ``v`` as a new float array of ``shape`` after checking every entry is
    a finite number (and > 0 or >= 0 when asked).

    The rule names the shape: ``"must be 3 finite numbers"``, ``"must be 2 x 3
    finite numbers >= 0"``. A numpy value is shown as a list in the message.
    """
    bound = " > 0" if positive else " >= 0" if nonneg else ""
    count = " x ".join(str(n) for n in shape)
    rule = f"must be {count} finite number{'' if count == '1' else 's'}{bound}"
    shown = v.tolist() if isinstance(v, np.ndarray) else v
    try:
        a = np.array(v, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(key, shown, rule) from None
    if a.shape != tuple(shape) or not np.isfinite(a).all() or (positive and not (a > 0).all()) \
            or (nonneg and not (a >= 0).all()):
        raise ConfigError(key, shown, rule)
    return a
