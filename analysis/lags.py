"""Lags between force signals of a chapter-7 run (offline summaries and the two-site audit).

The section-7.3 operator input is periodic (2 s): a cross-correlation of two
signals driven by it peaks at every multiple of the period, so a lag is read
only from what is left after the periodic input is projected out (the part an
aperiodic probe drives), and only when enough of the signal is left and the
correlation is high enough (docs/arc.md). Across a real link the slave's
force also carries the jitter of the received master position (broadband,
above the probe's band); the two-site audit therefore correlates only the
probe's band (``band_hz``, docs/arc_bridge.md).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

__all__ = ["LAG_MIN_APERIODIC_SHARE", "LAG_MIN_CORRELATION", "aperiodic_share", "band_limit", "cross_correlation_lag_s",
           "lead_beyond_delay", "measured_lag_ms", "operator_frequencies", "probe_band_hz", "remove_periodic"]


def remove_periodic(x: np.ndarray, dt_s: float, omegas_rad_per_s, harmonics: int = 5) -> np.ndarray:
    """``x`` (K, m) minus its least-squares fit by ``sin``/``cos`` at every ``k w`` (``k = 1..harmonics``)."""
    x = np.asarray(x, dtype=float)
    t = np.arange(x.shape[0]) * dt_s
    w = sorted({round(k * float(o), 12) for o in omegas_rad_per_s if o > 0 for k in range(1, harmonics + 1)})
    if not w:
        return x - x.mean(axis=0)
    basis = np.column_stack([np.ones_like(t)] + [f(v * t) for v in w for f in (np.sin, np.cos)])
    coef, *_ = np.linalg.lstsq(basis, x, rcond=None)
    return x - basis @ coef


def band_limit(x: np.ndarray, dt_s: float, band_hz: tuple[float, float]) -> np.ndarray:
    """``x`` (K, m) with every frequency outside ``band_hz = (lo, hi)`` removed: zero phase
    (it delays nothing), on the record zero-padded to twice its length (no wrap-around)."""
    x = np.asarray(x, dtype=float)
    size = 2 * x.shape[0]
    spec = np.fft.rfft(x, size, axis=0)
    f = np.fft.rfftfreq(size, dt_s)
    spec[(f < band_hz[0]) | (f > band_hz[1])] = 0.0
    return np.fft.irfft(spec, size, axis=0)[:x.shape[0]]


def cross_correlation_lag_s(x: np.ndarray, y: np.ndarray, dt_s: float, max_lag_s: float,
                            periodic_rad_per_s=(), band_hz: tuple[float, float] | None = None) -> tuple[float, float]:
    """Lag of ``y`` behind ``x`` at the peak of their cross-correlation (s; > 0: ``y`` later).

    A periodic input correlates equally at every multiple of its period (the
    section-7.3 input has period 2 s: a lag of 2 s reads as 0). So the known
    periodic components (``periodic_rad_per_s`` and their harmonics) are
    first projected out of both signals (:func:`remove_periodic`), and the lag
    is the one of what remains, the part the aperiodic probe drives. The
    correlation is summed over the columns, each lag normalised by its overlap
    (unbiased) and by the signals' powers (1 = identical shapes); the peak
    within ``+- max_lag_s`` (at most a third of the record) is refined by a
    parabola through its neighbours. With ``band_hz`` only that band of what
    remains is correlated (:func:`band_limit`, the same on both signals).

    Returns
    -------
    lag_s : float
        ``nan`` when nothing aperiodic is left to correlate.
    peak : float
        The normalised correlation at the peak.
    """
    x = remove_periodic(x, dt_s, periodic_rad_per_s)
    y = remove_periodic(y, dt_s, periodic_rad_per_s)
    if band_hz is not None:
        x, y = band_limit(x, dt_s, band_hz), band_limit(y, dt_s, band_hz)
    n = x.shape[0]
    m = int(min(round(max_lag_s / dt_s), n // 3))
    power = math.sqrt(float((x * x).sum()) * float((y * y).sum())) / max(n, 1)
    if m < 1 or not power > 1e-18:
        return math.nan, math.nan
    size = 1 << int(np.ceil(np.log2(2 * n)))
    cc = np.zeros(2 * m + 1)
    for c in range(x.shape[1]):
        full = np.fft.irfft(np.conj(np.fft.rfft(x[:, c], size)) * np.fft.rfft(y[:, c], size), size)
        cc += np.concatenate((full[-m:], full[:m + 1]))            # lags -m .. m: sum_t x(t) y(t + lag)
    cc /= (n - np.abs(np.arange(-m, m + 1))) * power
    i = int(np.argmax(cc))
    frac = 0.0
    if 0 < i < 2 * m:
        a, b, c = cc[i - 1], cc[i], cc[i + 1]
        den = a - 2 * b + c
        frac = 0.5 * (a - c) / den if den != 0 else 0.0
    return (i - m + frac) * dt_s, float(cc[i])


LAG_MIN_CORRELATION = 0.7
"""A cross-correlation lag is reported only when the normalised correlation at its peak reaches this."""
LAG_MIN_APERIODIC_SHARE = 1e-3
"""... and when at least this share of each signal's power is left after the periodic input is projected
out (the shipped 0.2 N probe leaves ~4e-3; the thesis' input alone leaves 6e-7 to 1.3e-4: docs/arc.md)."""


def aperiodic_share(x: np.ndarray, dt_s: float, omegas_rad_per_s) -> float:
    """The share of the (de-meaned) power of ``x`` left after :func:`remove_periodic`."""
    x = np.asarray(x, dtype=float)
    total = float(np.sum((x - x.mean(axis=0)) ** 2))
    if total == 0.0:
        return 0.0
    r = remove_periodic(x, dt_s, omegas_rad_per_s)
    return float(np.sum(r * r)) / total


def measured_lag_ms(x: np.ndarray, y: np.ndarray, dt_s: float, max_lag_s: float, periodic_rad_per_s=(), *,
                    band_hz: tuple[float, float] | None = None,
                    after: str = "the transient") -> tuple[float | None, str | None]:
    """The lag of ``y`` behind ``x`` (ms, :func:`cross_correlation_lag_s`), or ``None`` and why not.

    A lag is read only when there are more than ``2 max_lag_s`` of samples, at least
    :data:`LAG_MIN_APERIODIC_SHARE` of each signal's power is left after the periodic
    input is projected out, and the normalised correlation peaks at
    :data:`LAG_MIN_CORRELATION` or more.

    Parameters
    ----------
    x, y : ndarray, shape (K, m)
        On one uniform time grid of step ``dt_s``.
    band_hz : (float, float), optional
        Correlate only this band (:func:`cross_correlation_lag_s`).
    after : str
        What the samples come after, for the reason (e.g. ``"run.transient_s"``).

    Returns
    -------
    lag_ms : float or None
    note : str or None
        The reason when ``lag_ms`` is None.
    """
    if not x.shape[0] > int(2 * max_lag_s / dt_s) + 10:
        return None, f"not measured: fewer than {2 * max_lag_s:g} s of samples after {after}"
    share = min(aperiodic_share(x, dt_s, periodic_rad_per_s), aperiodic_share(y, dt_s, periodic_rad_per_s))
    if not share >= LAG_MIN_APERIODIC_SHARE:
        return None, (f"not measured: only {share:.1e} of the signal power is not the periodic input "
                      f"(< {LAG_MIN_APERIODIC_SHARE:g}); a lag that is a multiple of the input's period cannot "
                      "be told from another -- add a probe to the operator")
    lag, peak = cross_correlation_lag_s(x, y, dt_s, max_lag_s, periodic_rad_per_s, band_hz)
    if not (math.isfinite(lag) and peak >= LAG_MIN_CORRELATION):
        return None, (f"not a single lag: the correlation peaks at {1e3 * lag:.1f} ms with only {peak:.2f} "
                      f"(< {LAG_MIN_CORRELATION}); e.g. a time-varying delay warps one signal against the other")
    return 1e3 * lag, None


def operator_frequencies(operator: Mapping | None) -> list[float]:
    """The angular frequencies (rad/s) of an operator table's periodic input: ``omega_rad_per_s``
    of a ``kind = "sines"`` operator (sim_devices.models.make_force_operator), none for others."""
    if not isinstance(operator, Mapping) or operator.get("kind", "sines") != "sines":
        return []
    return [float(w) for w in operator.get("omega_rad_per_s", [])]


def probe_band_hz(operator: Mapping | None) -> tuple[float, float] | None:
    """``(probe_min_hz, probe_max_hz)`` of a ``sines`` operator table with a probe (the
    defaults of :class:`~hapbridge.sim_devices.models.ForceSignalOperator`), else None."""
    if not operator_frequencies(operator) or not float(operator.get("probe_amplitude_n", 0.0)) > 0:
        return None
    return float(operator.get("probe_min_hz", 0.1)), float(operator.get("probe_max_hz", 1.5))


def lead_beyond_delay(f_hat: np.ndarray, f_e: np.ndarray, t: np.ndarray, t_f: np.ndarray, after: np.ndarray,
                       dt: float, max_s: float = 0.1) -> dict:
    """How far the prediction leads the slave's force *beyond* the forward delay, for any delay profile.

    The slave's ``F_e(t)`` is the environment's answer to the master position
    sent at ``t - T_f(t)``; with the estimate converged it equals the
    prediction made then, ``F_e_hat(t - T_f(t) - delta)``, where ``delta`` is
    what ``H_r`` and the object's tracking add. ``delta`` is the offset in
    ``[0, max_s]`` that minimises the RMS of the difference (no cross-correlation:
    this holds for a time-varying ``T_f`` too).
    """
    if after.sum() < 10:
        return {"force_prediction_lead_beyond_delay_ms": None, "slave_force_vs_delayed_prediction_rms_n": None}
    best = (math.inf, 0.0)
    te = t[after]
    for delta in np.arange(0.0, max_s + dt / 2, dt):
        ts = te - t_f[after] - delta
        pred = np.column_stack([np.interp(ts, t, f_hat[:, a]) for a in range(2)])
        err = float(np.sqrt(np.mean(np.sum((f_e[after] - pred) ** 2, axis=1))))
        best = min(best, (err, float(delta)))
    return {"force_prediction_lead_beyond_delay_ms": 1e3 * best[1], "slave_force_vs_delayed_prediction_rms_n": best[0]}
