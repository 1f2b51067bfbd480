"""Environment model, its on-line estimator and the master's force predictor (7.4), (7.33)-(7.39).

Environment (7.4), per task axis ``a`` (two axes)::

    F_e,a = B_e,a x_o,a_dot + K_e,a x_o,a + C_e,a = theta_e,a^T phi_e,a,   phi_e,a = [x_o,a_dot, x_o,a, 1]

with the parameter vector ordered dampings, stiffnesses, offsets,
``theta_e = [B_e0, B_e1, K_e0, K_e1, C_e0, C_e1]`` (:data:`THETA_E_NAMES`; axes numbered
from 0, the thesis' ``[B_e1, B_e2, K_e1, K_e2, C_e1, C_e2]``, docs/arc.md).

Estimator (:class:`EnvironmentEstimator`): both sides filtered by
``H_f = 1 / (gamma_f s + 1)^2`` (7.33), prediction error
``eps = phi_f^T theta_hat - F_f`` (7.34), normalised least squares with
forgetting ``alpha``, covariance bound ``zeta_M`` and the projection (7.35)-(7.37)::

    Gamma_dot     = alpha Gamma - Gamma phi phi^T Gamma / (1 + nu phi^T Gamma phi)     (7.36)
    theta_hat_dot = P(-Gamma phi eps / (1 + nu phi^T Gamma phi))                      (7.35), (7.37) sign-corrected

The two axes share nothing (the regressor of axis 1 has zeros in the entries of
axis 2), so a block-diagonal ``Gamma_e(0)`` stays block diagonal and the 6-
parameter estimator is exactly two independent 3-parameter ones; the code
runs them as such, with the scalar normalisation of (7.37) per axis.

What differs from the printed equations, each selectable for comparison
(docs/arc.md has the numbers):

- ``sign = "corrected"`` (default) moves ``theta_hat`` *against* the error;
  ``"printed"`` is (7.37) as printed, ``+Gamma phi eps / (...)``, which
  diverges (tested).
- ``covariance_rule = "corrected"`` (default) stops only the forgetting term
  at the bound (``lambda_max(Gamma) <= zeta_M`` always holds, and the data
  term keeps shrinking ``Gamma`` in excited directions); ``"printed"`` is
  (7.36) as printed: once ``lambda_max`` exceeds ``zeta_M`` the whole
  ``Gamma_dot`` is 0 for good (the lock-up).
- ``projection = "gamma"`` (default) is the ``Gamma``-weighted projection
  (7.31) (:func:`~hapbridge.control.arc.projection.project_gamma`);
  ``"componentwise"`` stops components at their bounds, which breaks (7.32)
  for the full RLS covariance.

Discretisation (step ``dt``): the data term by its exact information-form
update ``Gamma^{-1} += (dt / rho) phi phi^T`` (Sherman-Morrison:
``Gamma -= w w^T dt / (rho + dt p)``, ``w = Gamma phi``, ``p = phi^T w``), which
keeps ``Gamma`` positive definite for any ``dt``; the forgetting by the factor
``exp(alpha dt)``; the estimate by :func:`~hapbridge.control.arc.projection.projected_step`.

Pure math on Python floats: no I/O, no clocks.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from hapbridge.control.arc.projection import project_componentwise, project_gamma, projected_step, projected_step2
from hapbridge.control.filters import CriticalLowPass2
from hapbridge.errors import ConfigError

__all__ = ["THETA_E_NAMES", "THETA_E_COLUMNS", "THETA_E_UNITS", "STATE_FROZEN", "STATE_FORGETTING_CAPPED", "environment_force", "predict_force", "lambda_max_sym", "EnvironmentEstimator"]

THETA_E_NAMES = ("B_e0", "B_e1", "K_e0", "K_e1", "C_e0", "C_e1")
"""Order of ``theta_e``: dampings (N s/m), stiffnesses (N/m), offsets (N), each on task axis 0
then 1 (numbered from 0 like every axis of the package; the thesis' ``B_e1, B_e2, ...``, docs/arc.md)."""
THETA_E_UNITS = ("ns_per_m", "ns_per_m", "n_per_m", "n_per_m", "n", "n")
THETA_E_COLUMNS = tuple(f"theta_{n}_{u}" for n, u in zip(THETA_E_NAMES, THETA_E_UNITS))
"""``theta_e`` with its units: the record columns and the sample values of the ARC channel."""
N_AXES = 2
SIGNS = ("corrected", "printed")
COVARIANCE_RULES = ("corrected", "printed")
PROJECTIONS = ("gamma", "componentwise")
STATE_FROZEN = 1
"""Bit of :attr:`EnvironmentEstimator.state`: the last update left ``Gamma_e`` frozen (the printed rule's lock-up)."""
STATE_FORGETTING_CAPPED = 2
"""Bit of :attr:`EnvironmentEstimator.state`: the last update stopped the forgetting at the covariance bound."""


def environment_force(theta_e: Sequence[float], x_m: Sequence[float], xdot_mps: Sequence[float]) -> list[float]:
    """``F_e = B_e x_dot + K_e x + C_e`` per axis, (7.4).

    Parameters
    ----------
    theta_e : sequence of float, shape (6,)
        ``[B_e0, B_e1, K_e0, K_e1, C_e0, C_e1]`` (N s/m, N/m, N).
    x_m, xdot_mps : sequence of float, shape (2,)
        Object position (m, from the environment's rest point) and velocity (m/s).

    Returns
    -------
    list of float, shape (2,)
        Force of the environment on its two axes (N); the object feels ``-F_e`` (7.3).
    """
    b1, b2, k1, k2, c1, c2 = theta_e
    return [b1 * xdot_mps[0] + k1 * x_m[0] + c1, b2 * xdot_mps[1] + k2 * x_m[1] + c2]


def predict_force(theta_e_hat: Sequence[float], x_master_m: Sequence[float], xdot_master_mps: Sequence[float],
                  k_m: float) -> list[float]:
    """The master's force predictor (7.39), ``F_e_hat = theta_e_hat(t - T)^T phi_e(k_m Phi_o(x_m), k_m L x_m_dot)``.

    ``Phi_o`` is the identity between the master's task axes and the
    object's (section 7.3's 2-D task space), so ``L = I`` (docs/arc.md).

    Parameters
    ----------
    theta_e_hat : sequence of float, shape (6,)
        The newest estimate received from the slave site (sent ``T`` earlier).
    x_master_m, xdot_master_mps : sequence of float, shape (2,)
        Master position (from its home) and velocity.
    k_m : float
        Position scale master -> object.

    Returns
    -------
    list of float, shape (2,)
        Predicted environment force (N) for the object motion the master commands.
    """
    return environment_force(theta_e_hat, (k_m * x_master_m[0], k_m * x_master_m[1]),
                             (k_m * xdot_master_mps[0], k_m * xdot_master_mps[1]))


def lambda_max_sym(g: Sequence[Sequence[float]]) -> float:
    """Largest eigenvalue of a symmetric matrix of size 1, 2 or 3 (closed forms; trigonometric for 3)."""
    n = len(g)
    if n == 1:
        return g[0][0]
    if n == 2:
        a, b, c = g[0][0], g[0][1], g[1][1]
        return 0.5 * (a + c) + math.sqrt(0.25 * (a - c) * (a - c) + b * b)
    a, b, c = g[0][0], g[1][1], g[2][2]
    d, e, f = g[0][1], g[0][2], g[1][2]
    p1 = d * d + e * e + f * f
    if p1 == 0.0:
        return max(a, b, c)
    q = (a + b + c) / 3.0
    aq, bq, cq = a - q, b - q, c - q
    p = math.sqrt((aq * aq + bq * bq + cq * cq + 2.0 * p1) / 6.0)
    r = (aq * (bq * cq - f * f) - d * (d * cq - f * e) + e * (d * f - bq * e)) / (2.0 * p * p * p)
    r = 1.0 if r > 1.0 else -1.0 if r < -1.0 else r
    return q + 2.0 * p * math.cos(math.acos(r) / 3.0)


class EnvironmentEstimator:
    """Filtered least squares with forgetting, covariance bound and projection (7.33)-(7.37).

    Parameters
    ----------
    theta0 : sequence of float, shape (6,)
        Initial estimate ``[B_e0, B_e1, K_e0, K_e1, C_e0, C_e1]``.
    lower, upper : sequence of float, shape (6,)
        Box (7.29); ``lower_i == upper_i`` fixes a parameter (the ``C_e`` of
        section 7.3).
    covariance0 : float
        ``Gamma_e(0)`` on the estimated parameters: ``covariance0 I`` (not
        given by the thesis; docs/arc.md).
    covariance0_fixed : float
        ``Gamma_e(0)`` on the fixed ones (``lower == upper``, the ``C_e`` of
        section 7.3). 0 (default) makes them known: their constant regressor
        column drops out of ``Gamma phi`` and of the normalisation
        ``1 + nu phi^T Gamma phi``, and each axis is a 2 x 2 block. A value > 0
        (e.g. ``covariance0``: the literal ``Gamma_e(0) = c I`` on all six)
        keeps them in 3 x 3 blocks held by an equality in the projection; in
        section 7.3 both give estimates within 0.008 of each other
        (docs/arc.md); the 3 x 3 form costs more per step.
    forgetting_per_s : float
        ``alpha`` (1/s), >= 0.
    covariance_bound : float
        ``zeta_M``, > 0.
    normalisation : float
        ``nu`` >= 0.
    filter_time_constant_s : float
        ``gamma_f`` of ``H_f`` (s).
    dt_s : float
        Update period (s).
    sign, covariance_rule, projection : str
        See the module notes (``"corrected"``, ``"corrected"``, ``"gamma"`` by default).

    Attributes
    ----------
    theta : list of float, shape (6,)
        Current estimate.
    regressor_f : list of list of float, shape (2, 3)
        The last filtered regressor ``phi_ef`` of each axis (for the PE check (7.38)).
    prediction_error_n : list of float, shape (2,)
        The last ``eps`` of each axis (N).
    forgetting_capped_steps : int
        Steps at which the bound stopped (part of) the forgetting of at least
        one axis (``"corrected"`` rule).
    frozen_steps : int
        Steps with ``Gamma_dot = 0`` under the printed rule (lock-up).
    state : int
        Of the last update: :data:`STATE_FROZEN` | :data:`STATE_FORGETTING_CAPPED` bits.
    """

    def __init__(self, theta0: Sequence[float], lower: Sequence[float], upper: Sequence[float], *,
                 covariance0: float, covariance0_fixed: float = 0.0, forgetting_per_s: float, covariance_bound: float, normalisation: float,
                 filter_time_constant_s: float, dt_s: float, sign: str = "corrected",
                 covariance_rule: str = "corrected", projection: str = "gamma") -> None:
        for key, v in (("theta_initial", theta0), ("theta_min", lower), ("theta_max", upper)):
            if len(v) != 3 * N_AXES or not all(math.isfinite(float(x)) for x in v):
                raise ConfigError(key, list(v), "must be 6 finite numbers [B_e0, B_e1, K_e0, K_e1, C_e0, C_e1]")
        for i, (lo, hi, t) in enumerate(zip(lower, upper, theta0)):
            if lo > hi:
                raise ConfigError("theta_min", list(lower), f"entry {i} ({THETA_E_NAMES[i]}) exceeds theta_max")
            if not lo <= t <= hi:
                raise ConfigError("theta_initial", list(theta0),
                                  f"entry {i} ({THETA_E_NAMES[i]}) = {t} is outside [{lo}, {hi}]")
        checks = (("covariance_initial", covariance0, True), ("covariance_bound", covariance_bound, True),
                  ("covariance_initial_fixed", covariance0_fixed, False),
                  ("forgetting_per_s", forgetting_per_s, False), ("normalisation", normalisation, False))
        for key, v, strict in checks:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 or (strict and v == 0):
                raise ConfigError(key, v, "must be a finite number " + ("> 0" if strict else ">= 0"))
        for key, v, allowed in (("sign", sign, SIGNS), ("covariance_rule", covariance_rule, COVARIANCE_RULES),
                                ("projection", projection, PROJECTIONS)):
            if v not in allowed:
                raise ConfigError(key, v, f"must be one of {list(allowed)}")
        self.theta = [float(x) for x in theta0]
        self.lower = [float(x) for x in lower]
        self.upper = [float(x) for x in upper]
        self.alpha = float(forgetting_per_s)
        self.zeta = float(covariance_bound)
        self.nu = float(normalisation)
        self.dt_s = float(dt_s)
        self.sign = -1.0 if sign == "corrected" else 1.0
        self.printed_rule = covariance_rule == "printed"
        self.gamma_projection = projection == "gamma"
        self.forget = math.exp(self.alpha * self.dt_s)
        # per axis: the entries (B, K, C) of theta, split into the estimated ones (a block of
        # Gamma_e) and the known ones (fixed by their box with no initial covariance)
        fixed_c = float(covariance0_fixed)
        self._blocks = []
        for a in range(N_AXES):
            ix = (a, N_AXES + a, 2 * N_AXES + a)
            est = [k for k, i in enumerate(ix) if self.lower[i] < self.upper[i] or fixed_c > 0.0]
            known = [k for k in range(3) if k not in est]
            self._blocks.append((ix, est, known, [self.lower[ix[k]] for k in est], [self.upper[ix[k]] for k in est],
                                 any(self.lower[ix[k]] >= self.upper[ix[k]] for k in est)))
        self.gamma = [[[(float(covariance0) if self.lower[ix[r]] < self.upper[ix[r]] else fixed_c) if r == c else 0.0
                        for c in est] for r in est] for ix, est, *_ in self._blocks]
        self.filter = CriticalLowPass2(filter_time_constant_s, dt_s, 4 * N_AXES)
        self._fast = True            # unrolled 2 x 2 blocks (tests compare them with the generic path)
        self.regressor_f = [[0.0, 0.0, 0.0] for _ in range(N_AXES)]
        self.prediction_error_n = [0.0] * N_AXES
        self.forgetting_capped_steps = 0
        self.frozen_steps = 0
        self.state = 0

    def covariance_max_eig(self) -> float:
        """``lambda_max(Gamma_e)`` over both blocks."""
        if self._fast and len(self.gamma) == 2 and len(self.gamma[0]) == len(self.gamma[1]) == 2:
            (a0, b0), (_, c0) = self.gamma[0]         # lambda_max_sym of the two 2 x 2 blocks, inlined
            (a1, b1), (_, c1) = self.gamma[1]
            return max(0.5 * (a0 + c0) + math.sqrt(0.25 * (a0 - c0) * (a0 - c0) + b0 * b0),
                       0.5 * (a1 + c1) + math.sqrt(0.25 * (a1 - c1) * (a1 - c1) + b1 * b1))
        return max((lambda_max_sym(g) for g in self.gamma if g), default=0.0)

    def update(self, x_m: Sequence[float], xdot_mps: Sequence[float], force_n: Sequence[float]) -> list[float]:
        """One period: filter the new sample, update ``theta_hat`` and ``Gamma_e``.

        Parameters
        ----------
        x_m, xdot_mps : sequence of float, shape (2,)
            Object position (from the environment's rest point) and velocity.
        force_n : sequence of float, shape (2,)
            Measured environment force ``F_e`` (assumption 5), N.

        Returns
        -------
        list of float, shape (6,)
            The new estimate (also :attr:`theta`).
        """
        u = []
        for a in range(N_AXES):
            u += (xdot_mps[a], x_m[a], 1.0, force_n[a])
        yf, _, _ = self.filter.step(u)
        dt, nu, sign = self.dt_s, self.nu, self.sign
        frozen = self.printed_rule and self.covariance_max_eig() > self.zeta
        if frozen:
            self.frozen_steps += 1
        theta = self.theta
        capped = False
        for a, (ix, est, known, lo, hi, equality) in enumerate(self._blocks):
            phi3 = yf[4 * a:4 * a + 3]
            y = yf[4 * a + 3]
            self.regressor_f[a] = phi3
            eps = phi3[0] * theta[ix[0]] + phi3[1] * theta[ix[1]] + phi3[2] * theta[ix[2]] - y   # (7.34)
            self.prediction_error_n[a] = eps
            if not est:
                continue
            g = self.gamma[a]
            if self._fast and est == [0, 1]:                    # the 2 x 2 block of section 7.3, unrolled
                p0, p1 = phi3[0], phi3[1]
                (g00, g01), (_, g11) = g
                w = [g00 * p0 + g01 * p1, g01 * p0 + g11 * p1]
                p = p0 * w[0] + p1 * w[1]
            else:
                phi = [phi3[k] for k in est]
                w = [sum(gr * v for gr, v in zip(row, phi)) for row in g]                   # Gamma phi
                p = sum(x * v for x, v in zip(phi, w))
            rho = 1.0 + nu * p
            c = sign * eps / rho
            rate = [c * x for x in w]                                                       # Gamma gamma_e (7.35), (7.37)
            if self._fast and est == [0, 1] and not equality:
                # the 2 x 2 block again: the same projection, and projected_step of two entries written out
                t0, t1 = theta[ix[0]], theta[ix[1]]
                if t0 >= hi[0] or t0 <= lo[0] or t1 >= hi[1] or t1 <= lo[1]:               # on a face: (7.31)
                    rate = (project_gamma(g, rate, [t0, t1], lo, hi) if self.gamma_projection
                            else project_componentwise(rate, [t0, t1], lo, hi))
                theta[ix[0]], theta[ix[1]] = projected_step2(t0, t1, rate[0], rate[1], dt, lo, hi)
            else:
                th = [theta[ix[k]] for k in est]
                if equality or any(t >= h or t <= l for t, l, h in zip(th, lo, hi)):      # on a face: (7.31)
                    rate = (project_gamma(g, rate, th, lo, hi) if self.gamma_projection
                            else project_componentwise(rate, th, lo, hi))
                for k, v in zip(est, projected_step(th, rate, dt, lo, hi)):
                    theta[ix[k]] = v
            if frozen:
                continue
            kk = dt / (rho + dt * p)                                                        # data term of (7.36)
            if self._fast and est == [0, 1]:
                w0, w1 = w
                n00, n01, n11 = g00 - kk * w0 * w0, g01 - kk * w0 * w1, g11 - kk * w1 * w1
                f = self.forget
                if not self.printed_rule:
                    lam = 0.5 * (n00 + n11) + math.sqrt(0.25 * (n00 - n11) * (n00 - n11) + n01 * n01)
                    if f * lam > self.zeta:                                                 # stop the forgetting at the bound
                        f = max(1.0, self.zeta / lam)
                        capped = True
                self.gamma[a] = [[f * n00, f * n01], [f * n01, f * n11]]
                continue
            gn = [[gr - kk * wr * ws for gr, ws in zip(row, w)] for row, wr in zip(g, w)]
            f = self.forget
            if not self.printed_rule:
                lam = lambda_max_sym(gn)
                if f * lam > self.zeta:                                                     # stop the forgetting at the bound
                    f = max(1.0, self.zeta / lam)
                    capped = True
            self.gamma[a] = [[f * x for x in row] for row in gn]
        self.forgetting_capped_steps += capped
        self.state = (STATE_FROZEN if frozen else 0) | (STATE_FORGETTING_CAPPED if capped else 0)
        return theta
