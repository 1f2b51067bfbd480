"""Reading a site's per-step records, whatever wrote them.

- ``records.arrow``: an Arrow IPC stream the daemon writes chunk by chunk
  during the run (what a crash leaves behind is readable up to the last whole
  chunk); the run's metadata is in the schema's metadata.
- ``records.npz``: the earlier daemons' single file, written at exit: format 2
  (today's column names) or format 1 (the unit-less ``x0``, ``in0``, ``pc0``
  ... of the first daemon), whose columns are renamed by the role of the site
  that wrote them (:data:`FORMAT1_COLUMNS`).

:func:`load_records` returns ``(data, columns, meta)``: an array of rows x
columns, a ``{name: index}`` map and a dict with ``role``, ``dt_s``,
``n_ports``, ``session``, ``t0_ns``, ``offset`` (rows of t_ns, offset_ns,
uncertainty_ns), ``final_offset_ns``, ``offset_valid``, ``records_format``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hapbridge.errors import ConfigError

READABLE_FORMATS = (1, 2, 3)
"""1 and 2: ``records.npz``; 3: ``records.arrow``."""

_FORMAT1_COMMON = {"x": "pos_m", "v": "vel_m_s", "cmd": "cmd_n", "pobs": "pobs_w", "active": "pc_active",
                   "diss": "diss_j", "dgain": "dev_gain", "fmeas": "fmeas_n", "fsens": "fsens"}
FORMAT1_COLUMNS = {
    "site": {"g": "remote_gain", "fresh": "fresh_samples"},
    "master": {**_FORMAT1_COMMON, "in": "f_mc_n", "pc": "f_pc_n", "out": "v_sent_m_s", "port": "f_m_n"},
    "slave": {**_FORMAT1_COMMON, "in": "v_sc_m_s", "pc": "v_pc_m_s", "out": "f_sent_n", "port": "f_s_n"},
}
"""Records format 1 -> today's names: site columns, and per port ``<old><i>`` -> ``<new>[<i>]`` by role."""


def _format1_name(name: str, role: str) -> str:
    if name in FORMAT1_COLUMNS["site"]:
        return FORMAT1_COLUMNS["site"][name]
    stem = name.rstrip("0123456789")
    index = name[len(stem):]
    new = FORMAT1_COLUMNS.get(role, {}).get(stem)
    return f"{new}[{index}]" if new is not None and index else name


def load_records(folder: str | Path) -> tuple[np.ndarray, dict[str, int], dict]:
    """Read the records of a site's output folder (see the module docstring).

    Raises
    ------
    ConfigError
        When the folder holds no readable site records (naming the file and why).
    """
    folder = Path(folder)
    arrow, npz = folder / "records.arrow", folder / "records.npz"
    if arrow.is_file():
        return _load_arrow(arrow)
    if npz.is_file():
        return _load_npz(npz)
    raise ConfigError("site folder", str(folder), "must contain records.arrow (or records.npz) from `hapbridge run` "
                                                 "(monitor.record = true)")


def _load_npz(path: Path) -> tuple[np.ndarray, dict[str, int], dict]:
    try:
        z = np.load(path, allow_pickle=False)
        data = z["data"]
        cols = [str(c) for c in z["columns"]]
        role = str(z["role"])
        fmt = int(z["records_format"]) if "records_format" in z.files else 1
        if fmt not in (1, 2):
            raise ConfigError("records", str(path), f"has records_format {fmt}; this build reads formats "
                                                    f"{list(READABLE_FORMATS)}")
        if fmt == 1:
            cols = [_format1_name(c, role) for c in cols]
        meta = {"role": role, "records_format": fmt, "dt_s": float(z["dt_s"]), "n_ports": int(z["n_ports"]),
                "session": int(z["session"]), "t0_ns": int(z["t0_ns"]), "offset": z["offset"],
                "final_offset_ns": int(z["final_offset_ns"]), "offset_valid": bool(z["offset_valid"])}
    except (KeyError, ValueError, OSError) as exc:
        raise ConfigError("records", str(path), f"is not a hapbridge site record ({exc})") from None
    return data, {c: k for k, c in enumerate(cols)}, meta


def _load_arrow(path: Path) -> tuple[np.ndarray, dict[str, int], dict]:
    import pyarrow as pa

    batches = []
    try:
        with pa.OSFile(str(path), "rb") as f:
            reader = pa.ipc.open_stream(f)
            schema = reader.schema
            while True:
                try:
                    batches.append(reader.read_next_batch())
                except StopIteration:
                    break
                except (pa.ArrowInvalid, OSError):
                    break  # a batch cut short by a crash: everything before it is kept
    except (pa.ArrowInvalid, OSError) as exc:
        raise ConfigError("records", str(path), f"is not a readable Arrow IPC stream ({exc})") from None
    raw = {k.decode(): v.decode() for k, v in (schema.metadata or {}).items()}
    try:
        meta = json.loads(raw["hapbridge"])
    except (KeyError, ValueError):
        raise ConfigError("records", str(path), "has no hapbridge metadata in its schema") from None
    fmt = int(meta.get("records_format", 0))
    if fmt not in READABLE_FORMATS:
        raise ConfigError("records", str(path), f"has records_format {fmt}; this build reads formats "
                                                f"{list(READABLE_FORMATS)}")
    cols = schema.names
    if batches:
        data = np.column_stack([np.concatenate([b.column(i).to_numpy() for b in batches]) for i in range(len(cols))])
    else:
        data = np.zeros((0, len(cols)))
    meta["offset"] = off = _offset_history(data, {c: k for k, c in enumerate(cols)})
    meta["offset_valid"] = bool(off.shape[0])
    meta["t0_ns"] = int(data[0, cols.index("t_ns")]) if data.shape[0] else 0
    meta["final_offset_ns"] = int(off[-1, 1]) if off.shape[0] else 0
    return data, {c: k for k, c in enumerate(cols)}, meta


def _offset_history(data: np.ndarray, col: dict[str, int]) -> np.ndarray:
    """Rows (t_ns, offset_ns, uncertainty_ns) from the per-step clock columns, where valid."""
    if "clock_offset_us" not in col or data.shape[0] == 0:
        return np.zeros((0, 3), dtype=np.int64)
    off = data[:, col["clock_offset_us"]]
    ok = np.isfinite(off)
    unc = data[:, col["clock_uncertainty_us"]] if "clock_uncertainty_us" in col else np.zeros_like(off)
    return np.column_stack([data[ok, col["t_ns"]], off[ok] * 1e3, np.nan_to_num(unc[ok]) * 1e3]).astype(np.int64)
