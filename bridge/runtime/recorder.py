"""Per-step records of a site: the column names, and preallocated chunks moved
from the loop thread to the monitor thread.

The loop fills one reused row (a Python list) and packs it into the current
chunk (a preallocated byte buffer: one C call per row, no float objects kept);
a full chunk is queued for the monitor, which views it as an array, copies it
and returns it to the free pool. With no free chunk the loop drops rows
(counted in ``dropped_rows``) instead of allocating.

Column names carry their unit and never change unit with the site's role:
site columns (:data:`SITE_COLUMNS`) first, then the channel half's (per port
``name[i]``: the device columns, :data:`~hapbridge.bridge.runtime.device_io.DEVICE_COLUMNS`,
and the half's own, e.g. ``f_mc_n[0]`` on a master site, ``v_sc_m_s[0]`` on a
slave site). Ports are numbered from 0 everywhere.
"""

from __future__ import annotations

import struct
from collections import deque
from collections.abc import Sequence

import numpy as np

CHUNK_STEPS = 500
"""Steps per record chunk (0.5 s at 1 kHz)."""

SITE_COLUMNS = ("t_ns", "late_us", "step_dt_ms", "remote_gain", "fresh_samples", "delay_net_ms", "delay_emul_ms",
                "delay_total_ms", "remote_age_ms", "safe", "power_w", "energy_j", "delay_rate", "clock_offset_us",
                "clock_uncertainty_us")
"""Per step: local monotonic clock (ns), loop lateness (us), the time step the laws
integrated over (ms; bounded, see ``loop.max_step_periods``), the supervisor's remote
gain ``g`` (0..1), fresh samples released this step, delays of the newest released
sample (ms; NaN when none), the age of the remote sample in use (ms, emulated delay
excluded), safe state (0/1), local channel power (W) and its integral (J), the latest
measured ``|dT/dt|`` of the total delay (dimensionless; NaN before the first estimate),
the clock offset estimate (remote - local, us) and its uncertainty (NaN while none)."""


def port_column(name: str, i: int) -> str:
    """``name[i]``: the column of port ``i``."""
    return f"{name}[{i}]"


def axes(stem: str, unit: str) -> tuple[str, str]:
    """The two task-axis columns ``<stem>0_<unit>``, ``<stem>1_<unit>`` (the ARC channel's)."""
    return f"{stem}0_{unit}", f"{stem}1_{unit}"


def robot_columns(n: int) -> dict[str, list[str]]:
    """An ARC slave site's per-robot columns, robot-major: ``q`` (5 each), ``ee``, ``xpd``, ``fgrasp``."""
    return {"q": [f"q{i}_{c}" for i in range(n) for c in ("x_m", "y_m", "theta_rad", "q1_rad", "q2_rad")],
            "ee": [f"ee{i}_{c}_m" for i in range(n) for c in "xyz"],
            "xpd": [f"xpd{i}_{c}_m" for i in range(n) for c in "xy"],
            "fgrasp": [f"fgrasp{i}_{c}_n" for i in range(n) for c in "xyz"]}


class Recorder:
    """Preallocated record chunks moved between the loop and the monitor thread.

    Parameters
    ----------
    columns : sequence of str
    pool : int
        Chunks in the pool (the monitor may fall this far behind).
    chunk_steps : int
    """

    def __init__(self, columns: Sequence[str], pool: int = 16, chunk_steps: int = CHUNK_STEPS) -> None:
        self.columns = list(columns)
        self.chunk_steps = chunk_steps
        n = len(self.columns)
        self._row_bytes = 8 * n
        self._pack = struct.Struct(f"{n}d").pack_into
        self.free: deque = deque(bytearray(self._row_bytes * chunk_steps) for _ in range(pool))
        self.full: deque = deque()
        self.current: bytearray | None = self.free.popleft()
        self.row = 0
        self.dropped_rows = 0

    def write(self, values) -> None:
        """Append one row (a sequence of ``len(columns)`` floats)."""
        cur = self.current
        if cur is None:
            if self.free:
                cur = self.current = self.free.popleft()
                self.row = 0
            else:
                self.dropped_rows += 1
                return
        self._pack(cur, self.row * self._row_bytes, *values)
        self.row += 1
        if self.row == self.chunk_steps:
            self.full.append((cur, self.row))
            self.current = None
            self.row = 0

    def flush_partial(self) -> None:
        """Queue the partly filled chunk (after the loop has stopped)."""
        if self.current is not None and self.row:
            self.full.append((self.current, self.row))
            self.current = None
            self.row = 0

    def take(self) -> list[np.ndarray]:
        """Monitor side: copies of the filled chunks (rows x columns); the chunks go back to the pool."""
        out = []
        n = len(self.columns)
        while self.full:
            chunk, rows = self.full.popleft()
            out.append(np.frombuffer(chunk, dtype=np.float64, count=rows * n).reshape(rows, n).copy())
            self.free.append(chunk)
        return out
