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


MAX_TOML_BYTES = 256 * 1024
"""The largest TOML file read (bytes). The largest shipped config or scenario is under
9 kB, so 256 KiB is about 30 times any real one, while tomllib parses the worst case
in well under a second on the 2-core dev machine (about 1.3 us per byte) and memory
stays bounded: a stream such as ``/dev/zero`` or a runaway generator is refused, never
read to its end."""
PIPE_TIMEOUT_S = 5.0
"""How long a pipe (``--config <(generate)``, a FIFO) may take to deliver the whole file."""


def read_bounded(path: str | Path, *, key: str = "file", limit: int = MAX_TOML_BYTES,
                 timeout_s: float = PIPE_TIMEOUT_S) -> bytes:
    """The bytes of a regular file or a pipe, at most ``limit`` of them.

    Anything else (a folder, a character or block device such as ``/dev/zero``, a
    socket) is refused before a byte is read; a file or a stream longer than
    ``limit`` is refused after ``limit + 1`` bytes; a pipe that has not delivered
    its whole content within ``timeout_s`` (no writer, a writer that hangs) is
    refused too. Every refusal is a :class:`ConfigError` naming ``key`` and the
    path, in one line.
    """
    import os
    import select
    import stat
    import time

    p = Path(path)
    try:
        # O_NONBLOCK: opening a FIFO nobody writes to returns at once instead of blocking
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOCTTY", 0))
    except FileNotFoundError:
        raise ConfigError(key, str(p), "does not exist") from None
    except OSError as exc:
        raise ConfigError(key, str(p), f"cannot be read ({exc.strerror})") from None
    try:
        mode = os.fstat(fd).st_mode
        if stat.S_ISDIR(mode):
            raise ConfigError(key, str(p), "is a folder; give the TOML file")
        if not (stat.S_ISREG(mode) or stat.S_ISFIFO(mode)):
            kind = ("a character device" if stat.S_ISCHR(mode) else "a block device" if stat.S_ISBLK(mode)
                    else "a socket" if stat.S_ISSOCK(mode) else "not a regular file")
            raise ConfigError(key, str(p), f"is {kind}, not a file; give a regular file or a pipe")
        too_big = f"is longer than {limit} bytes ({limit // 1024} KiB, validate.MAX_TOML_BYTES); a config is a " \
                  "short hand-written file"
        if stat.S_ISREG(mode):
            data = os.read(fd, limit + 1)  # one read: a regular file returns what it has
            while len(data) <= limit:
                more = os.read(fd, limit + 1 - len(data))
                if not more:
                    break
                data += more
            if len(data) > limit:
                raise ConfigError(key, str(p), too_big)
            return data
        chunks, n = [], 0
        deadline = time.monotonic() + timeout_s
        poller = select.poll()
        poller.register(fd, select.POLLIN | select.POLLHUP)
        while True:
            left_ms = (deadline - time.monotonic()) * 1e3
            if left_ms <= 0 or not poller.poll(left_ms):
                got = f"{n} bytes" if n else "nothing"
                raise ConfigError(key, str(p), f"is a pipe that gave {got} and did not end within {timeout_s:g} s "
                                               "(validate.PIPE_TIMEOUT_S); nothing writes to it?")
            try:
                chunk = os.read(fd, min(65536, limit + 1 - n))
            except BlockingIOError:
                continue
            if not chunk:
                break
            chunks.append(chunk)
            n += len(chunk)
            if n > limit:
                raise ConfigError(key, str(p), too_big)
        return b"".join(chunks)
    except OSError as exc:
        raise ConfigError(key, str(p), f"cannot be read ({exc.strerror})") from None
    finally:
        os.close(fd)


def load_toml(path: str | Path, *, key: str = "file") -> dict[str, Any]:
    """Read a TOML file (:func:`read_bounded`: a regular file or a pipe, at most
    :data:`MAX_TOML_BYTES`); a missing or unreadable file, a device, a folder or a
    syntax error is a :class:`ConfigError` naming ``key`` (e.g. ``"calibration_file"``)
    and the path, in one line."""
    p = Path(path)
    raw = read_bounded(p, key=key)
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ConfigError(key, str(p), f"is not UTF-8 text (byte {exc.start}: {exc.reason}); TOML files are "
                                          "UTF-8") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(key, str(p), f"is not valid TOML ({exc})") from None
    except RecursionError:
        raise ConfigError(key, str(p), "is not valid TOML for this reader: arrays or tables nested too deep") from None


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

    def _misspelt(self, name: str) -> str:
        """``"; run.duraton_s is not a key here: is it a misspelling?"``: a key of this table near the
        missing ``name``, or nothing."""
        near = nearest(name, [k for k in self.data if k not in self.used and isinstance(k, str)])
        return f"; {self.key(near)} is not a key here: is it a misspelling?" if near else ""

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = ..., *, required: bool = False) -> Any:
        self.used.add(name)
        if name in self.data:
            return self.data[name]
        if required or default is ...:
            raise ConfigError(self.key(name), None, "is required" + self._misspelt(name))
        return default

    def table(self, name: str, *, required: bool = True) -> "Table":
        self.used.add(name)
        if name not in self.data:
            if required:
                raise ConfigError(self.key(name), None, "is required (a table)" + self._misspelt(name))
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
            near = nearest(v, choices)
            raise ConfigError(self.key(name), v, f"must be one of {list(choices)}"
                              + (f"; did you mean {near}?" if near else ""))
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
        given = matrix_shape(v)
        shape_rule = (f"must be {rows} rows x {cols} columns" + (f" ({what})" if what else "")
                      + (f"; it is {given[0]} x {given[1]}" if given else "; it is not a list of equal rows"))
        if given != (rows, cols):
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
            raise ConfigError(self.key(k), self.data[k], unknown_rule(k, known))


def nearest(name: Any, known: Iterable[str]) -> str | None:
    """The known name closest to ``name``, or None: a case slip, one slip of a key
    (a letter missed, added, changed or two swapped: ``tpc`` -> ``tcp``), else the best
    :func:`difflib.get_close_matches` above 0.7 (``watchdog_msec`` -> ``watchdog_ms``)."""
    import difflib

    if not isinstance(name, str) or len(name) > 200:  # no key is that long: nothing is near
        return None
    known = sorted(k for k in known if isinstance(k, str))
    lowered = {k.lower(): k for k in known}
    if name.lower() in lowered:
        return lowered[name.lower()]
    one_slip = [k for k in known if len(name) >= 3 and _one_slip(name, k)]
    if len(one_slip) == 1:
        return one_slip[0]
    close = difflib.get_close_matches(name, known, n=1, cutoff=0.7)
    return close[0] if close else None


def _one_slip(a: str, b: str) -> bool:
    """``a`` and ``b`` differ by one insertion, deletion, substitution or swap of neighbours."""
    if a == b or abs(len(a) - len(b)) > 1:
        return False
    if len(a) == len(b):
        diff = [i for i, (x, y) in enumerate(zip(a, b)) if x != y]
        return len(diff) == 1 or (len(diff) == 2 and diff[1] == diff[0] + 1 and a[diff[0]] == b[diff[1]]
                                  and a[diff[1]] == b[diff[0]])
    short, long_ = (a, b) if len(a) < len(b) else (b, a)
    i = next((k for k, (x, y) in enumerate(zip(short, long_)) if x != y), len(short))
    return short[i:] == long_[i + 1:]


def unknown_rule(name: Any, known: Iterable[str], *, what: str = "unknown key",
                 listing: str = "known keys here") -> str:
    """The rule of a refused name: ``unknown key; did you mean watchdog_ms? known keys
    here: [...]`` (the suggestion only when one is near)."""
    known = sorted(k for k in known if isinstance(k, str))
    near = nearest(name, known)
    hint = f"; did you mean {near}?" if near is not None else ""
    return f"{what}{hint} {listing}: {known}" if hint else f"{what}; {listing}: {known}"


def overridden_choice(t: Table, name: str, default: str, choices: Sequence[str], override: str | None,
                      flag: str = "--controller") -> str:
    """``t.string(name, default, choices)``, replaced by a command-line ``override`` (checked, named ``flag``)."""
    value = t.string(name, default, choices=list(choices))
    if override is None:
        return value
    if override not in choices:
        raise ConfigError(flag, override, f"must be one of {list(choices)}")
    return override


def matrix_shape(v: Any) -> tuple[int, int] | None:
    """``(rows, columns)`` of a non-empty list of equally long, non-empty lists; None otherwise."""
    if not isinstance(v, (list, tuple)) or not v or not all(isinstance(r, (list, tuple)) for r in v):
        return None
    cols = {len(r) for r in v}
    if len(cols) != 1 or 0 in cols:
        return None
    return len(v), cols.pop()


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
