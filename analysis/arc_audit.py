"""The audit of a two-site ARC run (thesis chapter 7 across the bridge; ``hapbridge audit``).

The point of the scheme is that the operator feels the environment without the
link delay: the master predicts the force from the estimate the slave sends,
``f_hat = theta_e_hat^T phi_e(k_m x_m, k_m x_m_dot)`` (7.39). Neither site alone
can show it, so the audit puts both sites' records on the master clock -- the
slave's time ``t`` is ``t - offset`` with the estimated clock offset, exactly as
the TDPC audit does (:func:`hapbridge.analysis.audit.clock_offset`) -- and reports,
after the transient (the same definitions as the offline runner's summary,
:func:`hapbridge.offline.arc.summarize`):

``force_prediction_*``
    ``f_hat`` against ``F_e_ref = theta_e_true^T phi_e(k_m x_m, k_m x_m_dot)``, the
    force the master's *current* motion meets (from the master's own x_m, v_m and
    the slave's ``theta_e_true``): RMS and max of ``|f_hat - F_e_ref|``, and the
    lag of ``f_hat`` behind it (~0: no delay in the prediction).
``force_prediction_lead_ms``
    The lag of the slave's actual ``F_e`` behind ``f_hat`` on the common clock:
    the forward delay plus what H_r and the object's tracking add (~10 ms). Beside
    it the measured forward delay (the slave's ``delay_total_ms``), their
    difference, and :func:`~hapbridge.analysis.lags.lead_beyond_delay` with the
    slave's per-step age of the master position in use.
``received_force_lag_ms``
    The lag of the force the master received (``f_recv``, monitoring only) behind
    the slave's ``F_e``: one backward delay (the master's ``delay_total_ms``);
    ``raw_force_lag_ms`` is the offline runner's view of it, behind ``F_e_ref``
    (a round trip).
``theta_e_*``, ``theta_recv_*``
    The slave's estimate and the one the master received against the truth:
    per parameter, the final error and the RMS error after the transient.
``object_error_*``, ``master_error_*``
    ``|x_o - x_od|`` (slave) and ``|x_m - x_md|`` (master), RMS and max.
``sites``
    Per site: loop timing and safety from ``stats.json`` (absent keys: None),
    safe steps, remote-gain dips, non-finite values in the channel columns, the
    estimator's state bits seen (their number of steps, whole run and after the
    transient).

Lags are cross-correlations on a uniform grid (the master's period) over the
two sites' overlap, with the operator's periodic input (the master records'
``operator`` table) projected out (:mod:`hapbridge.analysis.lags`); a lag that
cannot be read is ``null`` with the reason in ``lag_notes``.

The transient: :data:`DEFAULT_TRANSIENT_S` = 10 s, the offline scenarios'
``run.transient_s``. The estimator needs it: in a 25 s two-process run at
500 ms each way (docs/arc_bridge.md) the errors of [B_e0, B_e1, K_e0, K_e1]
were [1.2, 0.36, 2.5, 1.2] at 2 s, [0.49, 0.017, 1.4, 0.029] at 5 s and
[0.20, 0.0057, 0.86, 0.012] at 10 s (the offline run's are the same within
its noise), so before 10 s the prediction error is still the estimator's.

Example::

    from hapbridge.analysis.arc_audit import audit_arc
    result = audit_arc("out/arc/master", "out/arc/slave", transient_s=10.0)
    result["force_prediction_lag_ms"], result["force_prediction_lead_ms"], result["forward_delay_ms"]["p50"]
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from hapbridge.analysis.audit import clock_offset, load_pair
from hapbridge.analysis.lags import lead_beyond_delay, measured_lag_ms, operator_frequencies, probe_band_hz
from hapbridge.bridge.runtime.arc import STATE_HOLDING, STATE_SPEED_LIMITED
from hapbridge.bridge.runtime.recorder import SITE_COLUMNS
from hapbridge.bridge.runtime.stats import percentiles
from hapbridge.control.arc.estimator import (
    STATE_FORGETTING_CAPPED,
    STATE_FROZEN,
    THETA_E_COLUMNS,
    THETA_E_NAMES,
    environment_force,
)
from hapbridge.errors import ConfigError
from hapbridge.validate import check_number

DEFAULT_TRANSIENT_S = 10.0
"""Seconds from the master's first step before errors and lags are read (see the module docstring)."""
DEFAULT_LAG_SEARCH_S = 2.5
"""Lags are searched within +- this (the offline scenarios' ``run.lag_search_s``): more than a round trip."""
STATE_BITS = {"estimator_frozen": STATE_FROZEN, "estimator_forgetting_capped": STATE_FORGETTING_CAPPED,
              "slave_holding": STATE_HOLDING, "slave_speed_limited": STATE_SPEED_LIMITED}
"""The bits of the ``estimator_state`` column (the estimator's and the slave site's)."""
NAN_BY_DESIGN = frozenset(("internal_force_n",))
"""Channel columns that are NaN on purpose in most rows (recorded every few steps only)."""
SAFETY_COUNTS = ("watchdog_trips", "loop_stalls", "nonfinite_inputs", "device_faults", "remote_invalid",
                 "force_clamps", "force_slew_limited")
"""Counters of a site's ``stats.json`` ``safety`` block the audit copies."""


def _xy(stem: str, unit: str) -> tuple[str, str]:
    return f"{stem}0_{unit}", f"{stem}1_{unit}"


def audit_arc(master_dir: Path, slave_dir: Path, *, transient_s: float = DEFAULT_TRANSIENT_S,
              lag_search_s: float = DEFAULT_LAG_SEARCH_S) -> dict:
    """Audit an ARC run from its two site folders (see the module docstring).

    Parameters
    ----------
    master_dir, slave_dir : Path
        The ``--out`` folders of the two ``hapbridge run`` daemons.
    transient_s : float
        Errors and lags use what comes this long after the master's first step.
    lag_search_s : float
        Lags are searched within +- this.

    Returns
    -------
    dict
        The audit.json document.

    Raises
    ------
    ConfigError
        Folders that are not one ARC run's two sites, records without a column the audit
        needs, a bad ``transient_s`` or ``lag_search_s``.
    """
    m, s = load_pair(master_dir, slave_dir, channel="arc")
    return audit_arc_sites(m, s, transient_s=transient_s, lag_search_s=lag_search_s)


def audit_arc_sites(m: dict, s: dict, *, transient_s: float = DEFAULT_TRANSIENT_S,
                    lag_search_s: float = DEFAULT_LAG_SEARCH_S) -> dict:
    """:func:`audit_arc` of two loaded sites (:func:`hapbridge.analysis.audit.load_pair`)."""
    transient_s = check_number("--transient-s", transient_s, nonneg=True)
    lag_search_s = check_number("--lag-search-s", lag_search_s, positive=True)
    theta_true = _meta(s, "theta_e_true")
    k_m = float(_meta(m, "k_m"))
    dt = float(m["dt_s"])
    clock = clock_offset(m, s)
    tm = m["data"][:, m["col"]["t_ns"]]
    t0 = tm[0]
    tm = (tm - t0) * 1e-9                                                 # s on the master clock
    ts = (s["data"][:, s["col"]["t_ns"]] - clock["offset_ns"] - t0) * 1e-9   # the slave's, mapped onto it
    after_m, after_s = tm >= transient_s, ts >= transient_s

    # --- the master alone: the prediction against the force its motion meets -------------
    x_m, v_m = _cols(m, _xy("x_m", "m")), _cols(m, _xy("v_m", "m_s"))
    f_hat, f_recv = _cols(m, _xy("f_hat", "n")), _cols(m, _xy("f_recv", "n"))
    f_ref = np.column_stack(environment_force(theta_true, (k_m * x_m[:, 0], k_m * x_m[:, 1]),
                                              (k_m * v_m[:, 0], k_m * v_m[:, 1])))
    pred_err = _norm(f_hat - f_ref)[after_m]

    # --- both sites on one uniform grid of the master clock -------------------------------
    start, end = max(tm[0], ts[0]), min(tm[-1], ts[-1])
    grid = start + np.arange(max(0, int(math.floor((end - start) / dt)) + 1)) * dt if end > start else np.zeros(0)
    after = grid >= transient_s
    f_e = _cols(s, _xy("f_e", "n"))
    on = {"f_ref": _resample(grid, tm, f_ref), "f_hat": _resample(grid, tm, f_hat),
          "f_recv": _resample(grid, tm, f_recv), "f_e": _resample(grid, ts, f_e)}
    # the age of the master position the slave used at each step (the forward delay it saw)
    age_s = (_cols(s, ("remote_age_ms",))[:, 0] + _held(_cols(s, ("delay_emul_ms",))[:, 0])) * 1e-3
    t_f = _resample(grid, ts, age_s[:, None])[:, 0]

    operator = m.get("operator")
    periodic = operator_frequencies(operator)
    band = probe_band_hz(operator)
    notes = {}

    def lag_ms(name: str, x: str, y: str, band_hz=None) -> float | None:
        xa, ya = on[x][after], on[y][after]
        if not (np.isfinite(xa).all() and np.isfinite(ya).all()):
            notes[name] = f"not measured: non-finite {x if not np.isfinite(xa).all() else y} after the transient"
            return None
        lag, note = measured_lag_ms(xa, ya, dt, lag_search_s, periodic, band_hz=band_hz, after="the transient")
        if note is not None:
            notes[name] = note
        return lag

    fwd = _delays(s, after_s)
    bwd = _delays(m, after_m)
    lead = lag_ms("force_prediction_lead_ms", "f_hat", "f_e", band)
    recv = lag_ms("received_force_lag_ms", "f_e", "f_recv")
    ok = after & np.isfinite(t_f) & np.isfinite(on["f_e"]).all(axis=1)
    beyond = lead_beyond_delay(on["f_hat"], on["f_e"], grid, np.nan_to_num(t_f), ok, dt)

    theta_s, theta_r = _cols(s, THETA_E_COLUMNS), _cols(m, THETA_E_COLUMNS)
    obj_err = _norm(_cols(s, _xy("x_o", "m")) - _cols(s, _xy("x_od", "m")))[after_s]
    master_err = _norm(x_m - _cols(m, _xy("x_md", "m")))[after_m]
    result = {
        "channel": "arc",
        "session": m["session"],
        "transient_s": transient_s,
        "lag_search_s": lag_search_s,
        "clock_offset_us": clock["offset_ns"] * 1e-3,
        "clock_offset_source": clock["source"],
        "clock_offset_master_estimate_us": _us(clock["master_estimate_ns"]),
        "clock_offset_slave_estimate_us": _us(clock["slave_estimate_ns"]),
        "overlap_s": float(max(0.0, end - start)),
        "analysed_s": float(after.sum() * dt),
        "master_steps": int(tm.size), "slave_steps": int(ts.size),
        "k_m": k_m,
        "operator_omega_rad_per_s": periodic,
        "lag_band_hz": None if band is None else list(band),
        "theta_e_names": list(THETA_E_NAMES),
        "theta_e_true": list(theta_true),
        "force_prediction_rms_n": _rms(pred_err),
        "force_prediction_max_n": _max(pred_err),
        "force_prediction_lag_ms": lag_ms("force_prediction_lag_ms", "f_ref", "f_hat"),
        "force_prediction_lead_ms": lead,
        "forward_delay_ms": fwd,
        "force_prediction_lead_minus_forward_delay_ms": _minus(lead, fwd["p50"]),
        **beyond,
        "received_force_lag_ms": recv,
        "backward_delay_ms": bwd,
        "received_force_lag_minus_backward_delay_ms": _minus(recv, bwd["p50"]),
        "raw_force_lag_ms": lag_ms("raw_force_lag_ms", "f_ref", "f_recv", band),
        **_parameters("theta_e", theta_s, after_s, theta_true),
        **_parameters("theta_recv", theta_r, after_m, theta_true),
        "object_error_rms_m": _rms(obj_err), "object_error_max_m": _max(obj_err),
        "master_error_rms_m": _rms(master_err), "master_error_max_m": _max(master_err),
        "sites": {"master": _site(m, after_m), "slave": _site(s, after_s)},
        "lag_notes": notes,
    }
    if not after.any():
        notes["transient"] = (f"no sample of both sites after the transient ({transient_s:g} s): the sites overlap "
                              f"from {start:.1f} s to {end:.1f} s of the master's clock")
    if operator is None:
        notes["operator"] = ("the master's records name no operator table: no periodic input was projected out "
                             "before the lags were read")
    return result


# --- reading columns ------------------------------------------------------------------


def _meta(site: dict, key: str):
    if key not in site:
        raise ConfigError("records", str(site["folder"]), f"has no {key!r} in its metadata (records of an ARC "
                                                          f"{site['role']} site written by an older daemon?)")
    return site[key]


def _cols(site: dict, names) -> np.ndarray:
    """Columns ``names`` of a site's records, shape (K, len(names))."""
    col = site["col"]
    missing = [n for n in names if n not in col]
    if missing:
        raise ConfigError("records", str(site["folder"]), f"has no column {missing[0]!r} (an ARC {site['role']} "
                                                          "site's records have it)")
    return site["data"][:, [col[n] for n in names]]


def _resample(grid: np.ndarray, t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``y`` (K, m) at times ``t`` linearly interpolated at ``grid``, from its finite rows (NaN where none)."""
    out = np.full((grid.size, y.shape[1]), math.nan)
    for a in range(y.shape[1]):
        ok = np.isfinite(y[:, a])
        if ok.sum() >= 2:
            out[:, a] = np.interp(grid, t[ok], y[ok, a])
    return out


def _held(x: np.ndarray) -> np.ndarray:
    """``x`` with every NaN replaced by the last finite value before it (NaN before the first)."""
    idx = np.where(np.isfinite(x), np.arange(x.size), -1)
    idx = np.maximum.accumulate(idx)
    return np.where(idx >= 0, x[np.clip(idx, 0, None)], math.nan)


# --- statistics ---------------------------------------------------------------------------


def _norm(d: np.ndarray) -> np.ndarray:
    return np.linalg.norm(d, axis=1)


def _rms(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else None


def _max(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(x.max()) if x.size else None


def _minus(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else a - b


def _us(ns: float | None) -> float | None:
    return None if ns is None else ns * 1e-3


def _delays(site: dict, after: np.ndarray) -> dict:
    """The delays (ms) of the samples a site received after the transient: total
    (network + emulated + the wait for the loop step) p50, p99, max; network p50, emulated p50."""
    total, net, emul = _cols(site, ("delay_total_ms", "delay_net_ms", "delay_emul_ms"))[after].T
    out = percentiles(total)
    out["network_p50"] = percentiles(net, qs=(50,))["p50"]
    out["emulated_p50"] = percentiles(emul, qs=(50,))["p50"]
    out["samples"] = int(np.isfinite(total).sum())
    return out


def _parameters(prefix: str, theta: np.ndarray, after: np.ndarray, truth) -> dict:
    """Final value and error and the RMS error after the transient, per parameter."""
    err = theta - np.asarray(truth, dtype=float)
    fin = np.isfinite(theta).all(axis=1)
    last = theta[fin][-1].tolist() if fin.any() else None
    sel = err[after & fin]
    return {f"{prefix}_final": last,
            f"{prefix}_error_final": None if last is None else np.abs(err[fin][-1]).tolist(),
            f"{prefix}_error_rms": np.sqrt(np.mean(sel * sel, axis=0)).tolist() if sel.shape[0] else None}


def _site(site: dict, after: np.ndarray) -> dict:
    """Loop timing, safety, remote-gain dips, non-finite values and state bits of one site."""
    stats = site["stats"]
    loop, safety = stats.get("loop") or {}, stats.get("safety") or {}
    events: dict[str, int] = {}
    stop_ns = math.inf   # the deliberate stop's ramp-out is no dip
    for e in safety.get("events") or []:
        events[e.get("kind", "?")] = events.get(e.get("kind", "?"), 0) + 1
        if e.get("kind") == "shutdown" and isinstance(e.get("t_ns"), (int, float)):
            stop_ns = min(stop_ns, e["t_ns"])
    channel = [c for c in site["columns"] if c not in SITE_COLUMNS and c not in NAN_BY_DESIGN]
    values = _cols(site, channel)
    bad = ~np.isfinite(values)
    state = _cols(site, ("estimator_state",))[:, 0]
    return {
        "steps": int(site["data"].shape[0]),
        "loop": {"steps": loop.get("steps"), "overruns": loop.get("overruns"),
                 "period_error_us": loop.get("period_error_us"), "dt_bounded_steps": loop.get("dt_bounded_steps")},
        "safety": {**{k: safety.get(k) for k in SAFETY_COUNTS}, "events": events,
                   "safe_steps": int((_cols(site, ("safe",))[:, 0] == 1.0).sum())},
        "remote_gain": _gain_dips(_cols(site, ("remote_gain",))[site["data"][:, site["col"]["t_ns"]] < stop_ns, 0]),
        "nonfinite_steps": int(bad.any(axis=1).sum()),
        "nonfinite_columns": [c for c, b in zip(channel, bad.any(axis=0)) if b],
        "state_bits_steps": _bits(state),
        "state_bits_steps_after_transient": _bits(state[after]),
        "stats_recorded": bool(stats),
    }


def _gain_dips(g: np.ndarray) -> dict:
    """Dips of the remote gain below 1 after it first reached 1 (the channel connected), before the stop."""
    up = np.flatnonzero(g >= 1.0)
    if not up.size:
        return {"connected_step": None, "dips": 0, "steps_below_1": 0, "min_after_connected": None}
    g = g[up[0]:]
    below = g < 1.0
    return {"connected_step": int(up[0]), "dips": int(np.count_nonzero(below[1:] & ~below[:-1])),
            "steps_below_1": int(below.sum()), "min_after_connected": float(np.nanmin(g))}


def _bits(state: np.ndarray) -> dict:
    s = np.nan_to_num(state).astype(np.int64)
    return {name: int(np.count_nonzero(s & bit)) for name, bit in STATE_BITS.items()}


# --- the human summary -----------------------------------------------------------------------


def summary_lines(result: dict) -> list[str]:
    """A few lines of an :func:`audit_arc` result for a terminal (``hapbridge audit``, ``hapbridge demo``)."""
    r = result
    fwd, bwd = r["forward_delay_ms"], r["backward_delay_ms"]
    names = r["theta_e_names"][:4]
    lines = [
        f"force prediction at the master: {_ms(r['force_prediction_lag_ms'])} behind F_e_ref (the force its own "
        f"motion meets), error RMS {_g(r['force_prediction_rms_n'])} N, max {_g(r['force_prediction_max_n'])} N "
        f"(after {r['transient_s']:g} s, {r['analysed_s']:.1f} s analysed)",
        f"lead over the slave's force: {_ms(r['force_prediction_lead_ms'])}; measured forward delay p50/p99 "
        f"{_ms(fwd['p50'])}/{_ms(fwd['p99'])} (lead - delay {_ms(r['force_prediction_lead_minus_forward_delay_ms'])}; "
        f"F_e(t) fits f_hat(t - T_f(t) - {_ms(r['force_prediction_lead_beyond_delay_ms'])}) to "
        f"{_g(r['slave_force_vs_delayed_prediction_rms_n'])} N RMS)",
        f"received force: {_ms(r['received_force_lag_ms'])} behind the slave's force; measured backward delay p50/p99 "
        f"{_ms(bwd['p50'])}/{_ms(bwd['p99'])}; behind F_e_ref {_ms(r['raw_force_lag_ms'])}",
        "theta_e error, slave final / RMS: " + _params(names, r["theta_e_error_final"], r["theta_e_error_rms"])
        + "; as received: " + _params(names, r["theta_recv_error_final"], r["theta_recv_error_rms"]),
        f"tracking RMS (max): object |x_o - x_od| {_mm(r['object_error_rms_m'])} ({_mm(r['object_error_max_m'])}), "
        f"master |x_m - x_md| {_mm(r['master_error_rms_m'])} ({_mm(r['master_error_max_m'])}); clock offset "
        f"{r['clock_offset_us']:.1f} us from {r['clock_offset_source']}",
    ]
    for role in ("master", "slave"):
        s = r["sites"][role]
        lp, sf, g = s["loop"], s["safety"], s["remote_gain"]
        pe = lp.get("period_error_us") or {}
        lines.append(f"{role:6s}: {s['steps']} steps, period error p50/p99/max {_g(pe.get('p50'))}/{_g(pe.get('p99'))}/"
                     f"{_g(pe.get('max'))} us, overruns {lp.get('overruns')}; watchdog trips {sf['watchdog_trips']}, "
                     f"loop stalls {sf['loop_stalls']}, remote-gain dips {g['dips']}, non-finite steps "
                     f"{s['nonfinite_steps']}")
    lines += [f"{name}: {note}" for name, note in r["lag_notes"].items()]
    return lines


def _g(x) -> str:
    return "n/a" if x is None else f"{x:.3g}"


def _ms(x) -> str:
    return "n/a" if x is None else f"{x:.1f} ms" if abs(x) >= 10 else f"{x:.3g} ms"


def _mm(x) -> str:
    return "n/a" if x is None else f"{1e3 * x:.3g} mm"


def _params(names, final, rms) -> str:
    if final is None:
        return "n/a"
    rms = rms if rms is not None else [None] * len(names)
    return ", ".join(f"{n} {_g(f)} / {_g(q)}" for n, f, q in zip(names, final, rms))
