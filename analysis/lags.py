"""Lags between force signals of a chapter-7 run (offline summaries and the two-site audit).

The section-7.3 operator input is periodic (2 s): a cross-correlation of two
signals driven by it peaks at every multiple of the period, so a lag is read
only from what is left after the periodic input is projected out (the part an
aperiodic probe drives), and only when enough of the signal is left and the
correlation is high enough (docs/arc.md).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["LAG_MIN_APERIODIC_SHARE", "LAG_MIN_CORRELATION", "aperiodic_share", "cross_correlation_lag_s",
           "lead_beyond_delay", "remove_periodic"]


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


def cross_correlation_lag_s(x: np.ndarray, y: np.ndarray, dt_s: float, max_lag_s: float,
                            periodic_rad_per_s=()) -> tuple[float, float]:
    """Lag of ``y`` behind ``x`` at the peak of their cross-correlation (s; > 0: ``y`` later).

    A periodic input correlates equally at every multiple of its period (the
    section-7.3 input has period 2 s: a lag of 2 s reads as 0). So the known
    periodic components (``periodic_rad_per_s`` and their harmonics) are
    first projected out of both signals (:func:`remove_periodic`), and the lag
    is the one of what remains, the part the aperiodic probe drives. The
    correlation is summed over the columns, each lag normalised by its overlap
    (unbiased) and by the signals' powers (1 = identical shapes); the peak
    within ``+- max_lag_s`` (at most a third of the record) is refined by a
    parabola through its neighbours.

    Returns
    -------
    lag_s : float
        ``nan`` when nothing aperiodic is left to correlate.
    peak : float
        The normalised correlation at the peak.
    """
    x = remove_periodic(x, dt_s, periodic_rad_per_s)
    y = remove_periodic(y, dt_s, periodic_rad_per_s)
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
