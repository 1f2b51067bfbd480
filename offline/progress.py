"""A one-line progress indicator for long offline runs (silent when stderr is not a terminal)."""

from __future__ import annotations

import sys
import time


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
