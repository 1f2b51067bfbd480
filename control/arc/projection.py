"""Projection-type adaptation on a box, (7.29)-(7.32).

The estimates ``theta_hat`` must stay in the box
``Omega = {theta_min <= theta <= theta_max}`` (assumption 4, (7.29)). The law
is ``theta_hat_dot = P(Gamma tau)`` (7.30) with the projection (7.31)::

    P(g) = g                                          inside Omega, or when g points inwards
    P(g) = (I - Gamma n n^T / (n^T Gamma n)) g        on a face with outward normal n and n^T g > 0

Two forms are here:

- :func:`project_componentwise` -- "stop a component at its bound". It *is*
  (7.31) when ``Gamma`` is diagonal (``Gamma n`` is then parallel to ``n`` for
  a face normal), which is the case of the master and object laws
  (``Gamma_m``, ``Gamma_o``).
- :func:`project_gamma` -- (7.31) for a full ``Gamma`` (the RLS covariance of
  the environment estimator): the ``Gamma^{-1}``-metric projection of ``g``
  onto the cone of directions that do not leave the box. On one face it is
  exactly the printed formula; at an edge or corner (several faces, which the
  printed single-normal formula does not define) it is the solution of the
  small quadratic programme
  ``min (d - g)^T Gamma^{-1} (d - g)`` s.t. ``d_i <= 0`` on upper faces,
  ``d_i >= 0`` on lower faces, ``d_i = 0`` for a fixed parameter
  (``theta_min_i = theta_max_i``), found by an active-set iteration.

Both satisfy property 5, (7.32)::

    theta_tilde^T (Gamma^{-1} P(Gamma tau) - tau) <= 0   for every tau, theta in Omega,

which is what the Lyapunov proofs use; the component-wise stop with a full
``Gamma`` does not (``tests/control/test_arc_projection.py`` finds the
counter-examples). The discrete form (:func:`projected_step`) takes the Euler
step of the projected direction and clips to the box, so the box holds after
every step.

Pure math on Python floats (the vectors have 3-6 entries): no I/O, no clocks.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["project_componentwise", "project_gamma", "projected_step", "projected_step2", "clip_to_box"]


def project_componentwise(update: Sequence[float], theta: Sequence[float], lower: Sequence[float],
                          upper: Sequence[float]) -> list[float]:
    """(7.31) for a diagonal ``Gamma``: drop the components that would leave the box.

    Parameters
    ----------
    update : sequence of float, shape (p,)
        ``g = Gamma tau`` (parameter units per second).
    theta, lower, upper : sequence of float, shape (p,)
        Current estimate and the box (7.29).

    Returns
    -------
    list of float, shape (p,)
        ``g_i``, or 0 where ``theta_i`` is at its upper bound and ``g_i > 0`` or
        at its lower bound and ``g_i < 0``.
    """
    return [0.0 if (t >= hi and g > 0.0) or (t <= lo and g < 0.0) else float(g)
            for g, t, lo, hi in zip(update, theta, lower, upper)]


def _solve(a: list[list[float]], b: list[float]) -> list[float]:
    """Solve a small dense system by Gaussian elimination with partial pivoting."""
    n = len(b)
    m = [row[:] + [b[i]] for i, row in enumerate(a)]
    for c in range(n):
        piv = max(range(c, n), key=lambda r: abs(m[r][c]))
        if m[piv][c] == 0.0:
            raise ZeroDivisionError("singular covariance block in the projection")
        m[c], m[piv] = m[piv], m[c]
        inv = 1.0 / m[c][c]
        for r in range(c + 1, n):
            f = m[r][c] * inv
            if f != 0.0:
                row_r, row_c = m[r], m[c]
                for k in range(c, n + 1):
                    row_r[k] -= f * row_c[k]
    x = [0.0] * n
    for r in range(n - 1, -1, -1):
        s = m[r][n] - sum(m[r][k] * x[k] for k in range(r + 1, n))
        x[r] = s / m[r][r]
    return x


def project_gamma(gamma: Sequence[Sequence[float]], update: Sequence[float], theta: Sequence[float],
                  lower: Sequence[float], upper: Sequence[float], *, max_iter: int = 50) -> list[float]:
    """(7.31) with a full ``Gamma``: the ``Gamma^{-1}``-metric projection of ``g = Gamma tau``.

    With ``W`` the active faces, the result is ``d = g - Gamma[:, W] nu`` with
    ``Gamma[W, W] nu = g[W]`` (so ``d_W = 0``), multipliers ``nu_i >= 0`` on
    upper faces and ``nu_i <= 0`` on lower faces, and no inactive face
    violated. On a single face this is ``(I - Gamma n n^T / (n^T Gamma n)) g``.

    Parameters
    ----------
    gamma : (p, p) nested sequence or ndarray
        Symmetric positive definite gain / covariance.
    update : sequence of float, shape (p,)
        ``g = Gamma tau``.
    theta, lower, upper : sequence of float, shape (p,)
        ``lower_i == upper_i`` marks a fixed parameter (its rate is 0).
    max_iter : int
        Active-set iterations (a handful are ever needed for p <= 6).

    Returns
    -------
    list of float, shape (p,)
    """
    g = [float(x) for x in update]
    p = len(g)
    gm = gamma.tolist() if isinstance(gamma, np.ndarray) else [list(map(float, row)) for row in gamma]
    # a fixed parameter (lower == upper) is an equality constraint -- unless Gamma has no
    # entry for it at all (zero row: it is known, g_i = 0 and nothing couples to it)
    fixed = [lo >= hi and gm[i][i] != 0.0 for i, (lo, hi) in enumerate(zip(lower, upper))]
    known = [lo >= hi and not f for lo, hi, f in zip(lower, upper, fixed)]
    at_up = [(t >= hi) and not (f or z) for t, hi, f, z in zip(theta, upper, fixed, known)]
    at_lo = [(t <= lo) and not (f or z) for t, lo, f, z in zip(theta, lower, fixed, known)]
    if not any(fixed) and not any((u and x > 0.0) or (lo and x < 0.0) for u, lo, x in zip(at_up, at_lo, g)):
        return g                                      # interior, or pointing inwards: P(g) = g
    work = [i for i in range(p) if fixed[i] or (at_up[i] and g[i] > 0.0) or (at_lo[i] and g[i] < 0.0)]
    d = g
    for _ in range(max_iter):
        if work:
            nu = _solve([[gm[i][j] for j in work] for i in work], [g[i] for i in work])
            d = [g[r] - sum(gm[r][i] * n for i, n in zip(work, nu)) for r in range(p)]
            for i in work:
                d[i] = 0.0
            # a face whose multiplier has the wrong sign is not holding the estimate: release it
            wrong = [(-abs(n), i) for i, n in zip(work, nu)
                     if not fixed[i] and ((at_up[i] and n < 0.0) or (at_lo[i] and n > 0.0))]
            if wrong:
                work.remove(min(wrong)[1])
                continue
        else:
            d = list(g)
        scale = max(1.0, max(abs(x) for x in g))
        violated = [(-abs(d[i]), i) for i in range(p) if i not in work
                    and ((at_up[i] and d[i] > 1e-12 * scale) or (at_lo[i] and d[i] < -1e-12 * scale))]
        if not violated:
            return d
        work.append(min(violated)[1])
        work.sort()
    raise RuntimeError("projection active set did not settle")      # pragma: no cover (finite for SPD Gamma)


def clip_to_box(theta: Sequence[float], lower: Sequence[float], upper: Sequence[float]) -> list[float]:
    """``min(max(theta, lower), upper)`` per component."""
    return [hi if t > hi else lo if t < lo else float(t) for t, lo, hi in zip(theta, lower, upper)]


def projected_step(theta: Sequence[float], direction: Sequence[float], dt_s: float, lower: Sequence[float],
                   upper: Sequence[float]) -> list[float]:
    """Discrete form of (7.30): ``clip(theta + dt P(g))`` -- the box holds after every step.

    Parameters
    ----------
    theta : sequence of float, shape (p,)
    direction : sequence of float, shape (p,)
        The projected rate ``P(Gamma tau)`` (:func:`project_componentwise` or
        :func:`project_gamma`).
    dt_s : float
        Step (s).
    lower, upper : sequence of float, shape (p,)

    Returns
    -------
    list of float, shape (p,)
    """
    out = []
    for t, d, lo, hi in zip(theta, direction, lower, upper):
        x = t + dt_s * d
        if not math.isfinite(x):
            x = t                      # a non-finite rate never moves the estimate
        out.append(hi if x > hi else lo if x < lo else x)
    return out


def projected_step2(t0: float, t1: float, d0: float, d1: float, dt_s: float, lower: Sequence[float],
                    upper: Sequence[float]) -> tuple[float, float]:
    """:func:`projected_step` of two entries on floats (the
    same numbers without its loop and lists, for the 2 x 2 blocks of the 1 kHz path)."""
    x0, x1 = t0 + dt_s * d0, t1 + dt_s * d1
    if not math.isfinite(x0):
        x0 = t0                        # a non-finite rate never moves the estimate
    if not math.isfinite(x1):
        x1 = t1
    lo0, lo1 = lower
    hi0, hi1 = upper
    return (hi0 if x0 > hi0 else lo0 if x0 < lo0 else x0), (hi1 if x1 > hi1 else lo1 if x1 < lo1 else x1)
