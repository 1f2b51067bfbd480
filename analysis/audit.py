"""The passivity certificate of a distributed run (``hapbridge audit MASTER_DIR SLAVE_DIR``).

Each site saved its per-step records (``records.arrow``: local clock time, the
local channel power and its integral, per-port PO/PC state). Neither site alone
knows the channel energy; the audit aligns the two records on one clock with the
estimated clock offset and adds them (3.8), (3.26)::

    E(t) = integral_0^t [ sum_i v_m,i f_m,i ] dtau  (master site)
         + integral_0^t [ -sum_j v_s,j f_s,j ] dtau (slave site, v_s = v_sc - v_pc)

The channel was passive over the run iff ``E(t) >= 0`` throughout (3.4, 3.5).

Clock alignment: the master site's estimator gives ``theta_m`` = slave clock -
master clock, the slave's ``theta_s`` = master - slave; the audit uses
``(theta_m - theta_s) / 2`` when both exist (else the one that does) and maps a
slave time ``t`` to master time ``t - theta``. Each site's integral is piecewise
constant per step; between steps the other site's integral is linearly
interpolated, and it is 0 before that site's first step and held after its last.

Per port the audit also reports the measured contact force where a force
sensor was attached (``measured_force_max_abs_n`` over the valid samples,
``sensor_valid_steps``, ``sensor_missing_steps``); records written before those
columns existed (or ports without a sensor) give ``None`` / 0 there.

Records are read with :func:`hapbridge.analysis.records.load_records`: the
streamed ``records.arrow`` of today's daemon (readable after a crash), and the
``records.npz`` of earlier ones, including the first daemon's unit-less columns.

Writes ``audit.json`` (``channel_energy_min_j``, ``channel_energy_final_j``,
``ports``, ...) and ``audit_energy.npz`` (t_s, E_j) next to it.

Example::

    hapbridge audit out/demo/master out/demo/slave --out out/demo/audit.json
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hapbridge.analysis.records import load_records
from hapbridge.errors import ConfigError

ENERGY_TOL_J = 1e-9
"""Rounding tolerance on ``E(t) >= 0``."""

def load_site_records(folder: Path) -> dict:
    """A site's records (:func:`hapbridge.analysis.records.load_records`) and its ``stats.json``.

    Raises
    ------
    ConfigError
        When the folder does not hold a site run.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError("site folder", str(folder), "does not exist (give the --out folder of `hapbridge run`)")
    data, col, meta = load_records(folder)
    out = {"folder": folder, "data": data, "col": col, "columns": sorted(col, key=col.get), **meta}
    stats_path = folder / "stats.json"
    try:
        out["stats"] = json.loads(stats_path.read_text()) if stats_path.is_file() else {}
    except ValueError:
        out["stats"] = {}  # a stats.json cut short (an old daemon killed while writing it)
    return out


def _offset_estimate(site: dict) -> int | None:
    """The site's offset (remote - local, ns): median of its estimates over the run."""
    off = site["offset"]
    if off.shape[0]:
        return int(np.median(off[:, 1]))
    if site["offset_valid"]:
        return site["final_offset_ns"]
    return None


def audit(master_dir: Path, slave_dir: Path) -> tuple[dict, np.ndarray, np.ndarray]:
    """Compute the channel energy of a two-site run.

    Returns
    -------
    result : dict
        The audit.json document.
    t_s : ndarray, shape (k,)
        Common time axis (s since the master's first step, master clock).
    energy_j : ndarray, shape (k,)
        E(t) on it.
    """
    m, s = load_pair(master_dir, slave_dir, channel="tdpc")
    return audit_sites(m, s)


def load_pair(master_dir: Path, slave_dir: Path, *, channel: str | None = None) -> tuple[dict, dict]:
    """Both sites' records (:func:`load_site_records`), checked to be one run's two sites.

    Parameters
    ----------
    channel : {"tdpc", "arc"}, optional
        The channel kind the caller audits (meta ``channel_kind``; records older than the
        ARC channel are TDPC); None accepts either, as long as both sites agree.

    Raises
    ------
    ConfigError
        Swapped folders, two sessions, two channel kinds, another channel kind than
        ``channel``, or a site without a single step.
    """
    m = load_site_records(master_dir)
    s = load_site_records(slave_dir)
    if m["role"] != "master":
        raise ConfigError("MASTER_DIR", str(master_dir), f"holds a {m['role']} site's records, expected the master's")
    if s["role"] != "slave":
        raise ConfigError("SLAVE_DIR", str(slave_dir), f"holds a {s['role']} site's records, expected the slave's")
    km, ks = channel_kind(m), channel_kind(s)
    if km != ks:
        raise ConfigError("channel_kind", (km, ks), f"the master ran the {km} channel and the slave the {ks} "
                                                    "channel: these are not one run's two sites")
    if channel is not None and km != channel:
        raise ConfigError("channel_kind", km, f"these are {km} records; this audit is for the {channel} channel")
    if m["session"] != s["session"]:
        raise ConfigError("session", (m["session"], s["session"]), "the two records come from different sessions")
    if m["data"].shape[0] == 0 or s["data"].shape[0] == 0:
        raise ConfigError("records", (m["data"].shape[0], s["data"].shape[0]), "a site recorded no steps")
    return m, s


def channel_kind(site: dict) -> str:
    """The channel a site ran (``tdpc`` for records written before the ARC channel existed)."""
    return str(site.get("channel_kind", "tdpc"))


def clock_offset(m: dict, s: dict) -> dict:
    """The slave clock's offset from the master clock (ns), from both sites' estimates.

    Returns
    -------
    dict
        ``offset_ns`` (slave - master: a slave time ``t`` is ``t - offset_ns`` on the
        master clock), ``source``, and each site's own estimate (None where absent):
        ``master_estimate_ns`` (slave - master), ``slave_estimate_ns`` (master - slave).
    """
    th_m = _offset_estimate(m)  # slave - master
    th_s = _offset_estimate(s)  # master - slave
    if th_m is not None and th_s is not None:
        theta, source = 0.5 * (th_m - th_s), "both sites"
    elif th_m is not None:
        theta, source = float(th_m), "master site"
    elif th_s is not None:
        theta, source = float(-th_s), "slave site"
    else:
        theta, source = 0.0, "none (assumed 0: no clock estimate in either record)"
    return {"offset_ns": theta, "source": source, "master_estimate_ns": th_m, "slave_estimate_ns": th_s}


def audit_sites(m: dict, s: dict) -> tuple[dict, np.ndarray, np.ndarray]:
    """:func:`audit` of two loaded TDPC sites (:func:`load_pair`)."""
    clock = clock_offset(m, s)
    theta, source = clock["offset_ns"], clock["source"]
    th_m, th_s = clock["master_estimate_ns"], clock["slave_estimate_ns"]

    tm = m["data"][:, m["col"]["t_ns"]]
    ts = s["data"][:, s["col"]["t_ns"]] - theta
    em = m["data"][:, m["col"]["energy_j"]]
    es = s["data"][:, s["col"]["energy_j"]]
    t_all = np.union1d(tm, ts)
    # each site's integral: a step function of its own steps (value after the step)
    em_all = _hold(t_all, tm, em)
    es_all = _hold(t_all, ts, es)
    energy = em_all + es_all
    t0 = tm[0]
    overlap = max(0.0, (min(tm[-1], ts[-1]) - max(tm[0], ts[0])) * 1e-9)
    i_min = int(np.argmin(energy))
    ports = []
    for site in (m, s):
        for i in range(site["n_ports"]):
            ports.append(_port_stats(site, i))
    e_min = float(energy[i_min])
    result = {
        "channel_energy_min_j": e_min,
        "channel_energy_min_t_s": float((t_all[i_min] - t0) * 1e-9),
        "channel_energy_final_j": float(energy[-1]),
        "passive": bool(e_min >= -ENERGY_TOL_J),
        "tolerance_j": ENERGY_TOL_J,
        "master_energy_final_j": float(em[-1]),
        "slave_energy_final_j": float(es[-1]),
        "clock_offset_us": theta * 1e-3,
        "clock_offset_source": source,
        "clock_offset_master_estimate_us": None if th_m is None else th_m * 1e-3,
        "clock_offset_slave_estimate_us": None if th_s is None else th_s * 1e-3,
        "overlap_s": overlap,
        "master_steps": int(tm.size), "slave_steps": int(ts.size),
        "session": m["session"],
        "ports": ports,
    }
    return result, (t_all - t0) * 1e-9, energy


def _hold(t: np.ndarray, t_site: np.ndarray, e_site: np.ndarray) -> np.ndarray:
    """Zero-order hold of a site's integral at times ``t``: 0 before its first step."""
    idx = np.searchsorted(t_site, t, side="right") - 1
    out = np.where(idx >= 0, e_site[np.clip(idx, 0, None)], 0.0)
    return out


def _port_stats(site: dict, i: int) -> dict:
    d, c = site["data"], site["col"]
    active = d[:, c[f"pc_active[{i}]"]]
    pobs = d[:, c[f"pobs_w[{i}]"]]
    cmd = d[:, c[f"cmd_n[{i}]"]]
    fin = np.isfinite(pobs)
    # measured contact force: only in records with the fsens/fmeas columns, only where valid
    kf, kv = c.get(f"fmeas_n[{i}]"), c.get(f"fsens[{i}]")
    if kf is not None and kv is not None:
        valid = d[:, kv] == 1.0
        n_valid, n_missing = int(valid.sum()), int((d[:, kv] == -1.0).sum())
        fmax = float(np.abs(d[valid, kf]).max()) if n_valid else None
        has_cols = True
    else:
        n_valid = n_missing = 0
        fmax = None
        has_cols = False
    return {
        "site": site["role"], "port": i,
        "pc_active_fraction": float(np.nanmean(active)) if active.size else None,
        "dissipated_j": float(d[-1, c[f"diss_j[{i}]"]]),
        "po_min_w": float(pobs[fin].min()) if fin.any() else None,
        "po_negative_fraction": float((pobs[fin] < 0).mean()) if fin.any() else None,
        "max_abs_command_n": float(np.nanmax(np.abs(cmd))) if cmd.size else None,
        "measured_force_recorded": has_cols,
        "measured_force_max_abs_n": fmax,
        "sensor_valid_steps": n_valid,
        "sensor_missing_steps": n_missing,
    }


