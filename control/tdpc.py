"""Switching time-domain passivity control (TDPC) for n masters x m slaves.

Implements ``docs/tdpc.md`` (thesis chapter 3, equations 3.19-3.44). Pure math: no I/O, no clocks; every stateful step takes ``dt``.

Conventions (docs/tdpc.md)
--------------------------
- Master i: ``m a = f_h - f_m``; the port returns the displayed force
  ``f_m = f_mc + f_pc`` (so the master's actuator command is ``-f_m``).
- Slave j: ``m a = f_s - f_e``; the port returns the slave-controller force
  ``f_s`` (actuator command ``+f_s``).
- Channel (3.30), (3.31)::

      v_sc[j] = sum_i alpha_v[j][i] * v_m[i](t - T_m,ji)     alpha_v: n_s x n_m
      f_mc[i] = sum_j alpha_f[i][j] * f_s[j](t - T_s,ij)     alpha_f: n_m x n_s

- Channel power (3.8), (3.26), positive when the channel absorbs::

      P* = sum_i v_m[i] f_m[i] - sum_j v_s[j] f_s[j],   v_s = v_sc - v_pc

Passivity observers, with ``eps >= |dT/dt|`` (eps = 0: constant delay,
3.19/3.20; eps > 0: 3.39/3.40)::

    P_obs,m = f_mc^2/b - (f_mc - b v_m)^2/(2b) - eps f_mc^2/(2b)
    P_obs,s = b v_sc^2 - (f_s + b v_sc)^2/(2b) - b eps v_sc^2/2

Switching passivity controllers, division-free (3.22, 3.23, 3.42, 3.43)::

    f_pc = b v_m      if P_obs,m < 0 else 0
    v_pc = f_s / b    if P_obs,s < 0 else 0

and when active the port identities (Theorem 1, 3.26-3.27) hold with the
applied force::

    P_obs,m + v_m f_pc = (f_mc + b v_m)^2/(2b) - eps f_mc^2/(2b)
    P_obs,s + v_pc f_s = (f_s - b v_sc)^2/(2b) - b eps v_sc^2/2

The slave-side algebraic loop (``f_s`` depends on ``v_pc = f_s/b`` through the
PD law on ``v_sc - v_pc``) is resolved exactly as docs/tdpc.md prescribes: the
tentative force ``f_tent`` (v_pc = 0) is observed; if the observer is negative
the applied force is ``f_s = f_tent / (1 + K_d/b)`` and ``v_pc = f_s/b``; the
reported ``p_obs`` is then re-evaluated with the applied ``f_s`` so the identity
above holds exactly. ``x_cmd`` integrates ``v_cmd = v_sc - v_pc``.

Baselines: ``mode="none"`` (observers computed, never acting, thesis case 0)
and ``mode="conventional"``, the division-based PCs (3.24), (3.25)
``f_pc = -P_obs,m / v_m``, ``v_pc = -P_obs,s / f_tent``, evaluated with IEEE
semantics (a zero divisor gives +-inf or nan, never an exception) so the
hazard is reported rather than hidden; the slave then applies the PD law to
``v_sc - v_pc`` (``f_s = f_tent - K_d v_pc``), so its port identity does not
hold in general.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from hapbridge.errors import ConfigError
from hapbridge.validate import check_number

MODES = ("none", "switching", "conventional")
"""Passivity-controller modes of a port."""

# The defaults of a port, stated once (a site config's [controller] and a scenario's read them here)
MODE = "switching"
"""The default mode: the division-free switching PCs."""
B_NS_PER_M = 2.5
"""The default port damping ``b`` (Ns/m): the slave controller's D gain, for impedance matching (table 3.1)."""
EPS = 1.0
"""The default delay-rate bound ``eps`` of the observers (3.39)/(3.40): a site holds a sample
until the next one is released, a delay growing at rate 1 meanwhile, which ``eps = 1`` covers."""
P_N_PER_M = 370.0
"""The default slave-controller P gain (N/m, table 3.1)."""
D_NS_PER_M = 2.5
"""The default slave-controller D gain (Ns/m, table 3.1)."""

WEIGHT_CONDITIONS = ("per-port", "aggregate")
"""Which weighting condition a channel's weights must meet: each port's own (the
sufficient one, the default) or the thesis' sum over the ports (3.36), accepted only
with a warning."""

# --- formulas ------------------------------------------------------------------


def master_observer(v_m: float, f_mc: float, b: float, eps: float = 0.0) -> float:
    """Master passivity observer (3.19), or (3.39) when ``eps > 0``.

    Parameters
    ----------
    v_m : float
        Master velocity (m/s).
    f_mc : float
        Force command received from the channel (N).
    b : float
        Port damping (Ns/m), > 0.
    eps : float
        Bound on the delay rate ``|dT/dt|`` (dimensionless), 0 <= eps < 2.

    Returns
    -------
    float
        ``f_mc^2/b - (f_mc - b v_m)^2/(2b) - eps f_mc^2/(2b)`` (W).
    """
    d = f_mc - b * v_m
    return (f_mc * f_mc * (2.0 - eps) - d * d) / (2.0 * b)


def slave_observer(v_sc: float, f_s: float, b: float, eps: float = 0.0) -> float:
    """Slave passivity observer (3.20), or (3.40) when ``eps > 0``.

    Parameters
    ----------
    v_sc : float
        Velocity command received from the channel (m/s).
    f_s : float
        Slave-controller force (N).
    b : float
        Port damping (Ns/m), > 0.
    eps : float
        Bound on the delay rate, 0 <= eps < 2.

    Returns
    -------
    float
        ``b v_sc^2 - (f_s + b v_sc)^2/(2b) - b eps v_sc^2/2`` (W).
    """
    s = f_s + b * v_sc
    return 0.5 * b * v_sc * v_sc * (2.0 - eps) - s * s / (2.0 * b)


def ieee_div(num: float, den: float) -> float:
    """``num / den`` with IEEE-754 semantics: ``x/0`` is ``+-inf``, ``0/0`` is nan.

    Used only by the conventional (division-based) baseline so that its
    zero-division hazard shows up as a non-finite value instead of an exception.
    """
    if den != 0.0:
        return num / den
    if num == 0.0 or math.isnan(num):
        return math.nan
    return math.copysign(math.inf, num) * math.copysign(1.0, den)


def weighted_sum(alpha_row: Sequence[float], values: Sequence[float]) -> float:
    """One row of the weighted channel (3.30) or (3.31): ``sum_k alpha_row[k] values[k]``.

    Parameters
    ----------
    alpha_row : sequence of float, shape (n,)
    values : sequence of float, shape (n,)

    Returns
    -------
    float
    """
    if len(alpha_row) != len(values):
        raise ValueError(f"weighted_sum: {len(alpha_row)} weights for {len(values)} values")
    s = 0.0
    for a, x in zip(alpha_row, values):
        s += a * x
    return s


def check_eps(key: str, eps: float) -> float:
    """The observers' delay-rate bound: a number in ``[0, 2)`` (with ``eps >= 2`` both observers
    are negative for any nonzero signal and the PCs never switch off, docs/tdpc.md section 2).

    Raises
    ------
    ConfigError
        Naming ``key``, the value and the rule.
    """
    eps = check_number(key, eps, nonneg=True)
    if not eps < 2.0:
        raise ConfigError(key, eps, "must be < 2: with eps >= 2 both observers are negative "
                          "for any nonzero signal and the passivity controllers never switch off (docs/tdpc.md)")
    return eps


def _check_port_params(b: float, eps: float, mode: str, where: str) -> tuple[float, float]:
    b = check_number(f"{where}.b_ns_per_m", b, positive=True)
    eps = check_eps(f"{where}.eps", eps)
    if mode not in MODES:
        raise ConfigError(f"{where}.mode", mode, f"must be one of {list(MODES)}")
    return b, eps


# --- ports ---------------------------------------------------------------------


class MasterPort:
    """Master-side observer and passivity controller of one master.

    Parameters
    ----------
    b_ns_per_m : float
        Damping ``b`` of this port (Ns/m).
    eps : float
        Delay-rate bound of (3.39); 0 for constant delay (default :data:`EPS`).
    mode : {"none", "switching", "conventional"}

    Attributes (after :meth:`step`)
    -------------------------------
    f_mc, f_pc, f_m : float
        Received force command, PC force, displayed force (N).
    p_obs : float
        Observer value with the received ``f_mc`` (W).
    active : bool
        The PC acted this step.
    dissipated_j : float
        Cumulative energy removed by the PC, ``sum v_m f_pc dt`` (J).
    """

    __slots__ = ("b", "eps", "mode", "_c", "_inv2b", "_switching", "_conventional", "f_mc", "f_pc", "f_m", "v_m",
                 "p_obs", "active", "dissipated_j")

    def __init__(self, b_ns_per_m: float = B_NS_PER_M, eps: float = EPS, mode: str = MODE) -> None:
        self.b, self.eps = _check_port_params(b_ns_per_m, eps, mode, "master")
        self.mode = mode
        self._c = 2.0 - self.eps
        self._inv2b = 0.5 / self.b
        self._switching = mode == "switching"
        self._conventional = mode == "conventional"
        self.dissipated_j = 0.0
        self.reset()

    def reset(self) -> None:
        """Zero the outputs (the cumulative ``dissipated_j`` is kept, as in :meth:`SlavePort.reset`)."""
        self.f_mc = self.f_pc = self.f_m = self.v_m = self.p_obs = 0.0
        self.active = False

    def step(self, v_m: float, f_mc: float, dt: float) -> float:
        """One control step: observe, switch, return the displayed force.

        Parameters
        ----------
        v_m : float
            Master velocity now (m/s).
        f_mc : float
            Force command received now, ``sum_j alpha_f[i][j] f_s,j(t - T)`` (N).
        dt : float
            Control period (s).

        Returns
        -------
        float
            ``f_m = f_mc + f_pc`` (N), the force the master displays against
            the hand (actuator command ``-f_m``).
        """
        b = self.b
        d = f_mc - b * v_m
        p = (f_mc * f_mc * self._c - d * d) * self._inv2b
        f_pc = 0.0
        active = False
        if p < 0.0:
            if self._switching:
                f_pc = b * v_m
                active = True
            elif self._conventional:
                f_pc = ieee_div(-p, v_m)
                active = True
        f_m = f_mc + f_pc
        self.v_m, self.f_mc, self.f_pc, self.f_m, self.p_obs, self.active = v_m, f_mc, f_pc, f_m, p, active
        self.dissipated_j += v_m * f_pc * dt
        return f_m


class SlavePort:
    """Slave-side PD controller, observer and passivity controller of one slave.

    The SC is ``f_s = K_d (v_cmd - v_s) + K_p (x_cmd - x_s)`` with
    ``v_cmd = v_sc - v_pc`` and ``x_cmd`` its integral. See the module
    docstring for the exact algebraic-loop resolution.

    Parameters
    ----------
    b_ns_per_m : float
        Damping ``b`` of this port (Ns/m).
    eps : float
        Delay-rate bound of (3.40); 0 for constant delay (default :data:`EPS`).
    mode : {"none", "switching", "conventional"}
    p_n_per_m, d_ns_per_m : float
        PD gains K_p (N/m) and K_d (Ns/m) (table 3.1: 370, 2.5).
    x_cmd_m : float
        Initial commanded position (m).

    Attributes (after :meth:`step`)
    -------------------------------
    v_sc, v_pc, v_cmd : float
        Received velocity command, PC velocity, commanded velocity (m/s).
    x_cmd : float
        Commanded position after the step (m).
    f_tent, f_s : float
        Tentative (v_pc = 0) and applied SC force (N).
    p_obs : float
        Observer value with the applied ``f_s`` (W).
    active : bool
    dissipated_j : float
        Cumulative ``sum v_pc f_s dt`` (J).
    """

    __slots__ = ("b", "eps", "mode", "kp", "kd", "gain", "_c", "_inv2b", "_switching", "_conventional", "v_sc", "v_pc",
                 "v_cmd", "x_cmd", "f_tent", "f_s", "p_obs", "active", "dissipated_j")

    def __init__(self, b_ns_per_m: float = B_NS_PER_M, eps: float = EPS, mode: str = MODE,
                 p_n_per_m: float = P_N_PER_M, d_ns_per_m: float = D_NS_PER_M, x_cmd_m: float = 0.0) -> None:
        self.b, self.eps = _check_port_params(b_ns_per_m, eps, mode, "slave")
        self.mode = mode
        self.kp = check_number("slave.controller.p_n_per_m", p_n_per_m, nonneg=True)
        self.kd = check_number("slave.controller.d_ns_per_m", d_ns_per_m, nonneg=True)
        self.gain = 1.0 / (1.0 + self.kd / self.b)
        self._c = 2.0 - self.eps
        self._inv2b = 0.5 / self.b
        self._switching = mode == "switching"
        self._conventional = mode == "conventional"
        self.dissipated_j = 0.0
        self.reset(x_cmd_m)

    def reset(self, x_s: float = 0.0) -> None:
        """Re-base the commanded position on ``x_s`` (m) and zero the outputs
        (the cumulative ``dissipated_j`` is kept)."""
        self.x_cmd = float(x_s)
        self.v_sc = self.v_pc = self.v_cmd = self.f_tent = self.f_s = self.p_obs = 0.0
        self.active = False

    def step(self, v_sc: float, x_s: float, v_s: float, dt: float) -> float:
        """One control step of SC + PO + PC.

        Parameters
        ----------
        v_sc : float
            Velocity command received now, ``sum_i alpha_v[j][i] v_m,i(t - T)`` (m/s).
        x_s, v_s : float
            Slave position (m) and velocity (m/s) now.
        dt : float
            Control period (s).

        Returns
        -------
        float
            The applied SC force ``f_s`` (N), actuator command ``+f_s``.
        """
        b = self.b
        inv2b = self._inv2b
        f_tent = self.kd * (v_sc - v_s) + self.kp * (self.x_cmd - x_s)
        s = f_tent + b * v_sc
        k = 0.5 * b * v_sc * v_sc * self._c
        p = k - s * s * inv2b
        f_s = f_tent
        v_pc = 0.0
        active = False
        if p < 0.0:
            if self._switching:
                f_s = f_tent * self.gain
                v_pc = f_s / b
                s = f_s + b * v_sc
                p = k - s * s * inv2b
                active = True
            elif self._conventional:
                v_pc = ieee_div(-p, f_tent)
                f_s = f_tent - self.kd * v_pc
                active = True
        v_cmd = v_sc - v_pc
        self.v_sc, self.v_pc, self.v_cmd, self.f_tent, self.f_s, self.p_obs, self.active = (
            v_sc, v_pc, v_cmd, f_tent, f_s, p, active)
        self.x_cmd += v_cmd * dt
        self.dissipated_j += v_pc * f_s * dt
        return f_s


# --- weighting check -----------------------------------------------------------


@dataclass(frozen=True)
class WeightCheck:
    """Outcome of :func:`check_weights`.

    Attributes
    ----------
    per_port_ok : bool
        Every port meets its own condition (docs/tdpc.md, (3.12) as an inequality).
    aggregate_ok : bool
        The thesis' summed condition (3.36) holds (weaker, not sufficient).
    per_port_values : dict
        ``{"masters": [...], "slaves": [...]}``; each must be <= 1.
    aggregate_values : dict
        ``{"masters": (lhs, rhs), "slaves": (lhs, rhs)}`` of (3.36), lhs <= rhs.
    violations : list of (str, float)
        Ports failing the per-port test, numbered from 0, e.g. ``("slave 1", 1.02)``.
    message : str
    """

    per_port_ok: bool
    aggregate_ok: bool
    per_port_values: dict
    aggregate_values: dict
    violations: list = field(default_factory=list)
    message: str = ""
    alpha_v: tuple = ()
    alpha_f: tuple = ()

    def enforce(self, condition: str = "per-port", *, key: str = "controller") -> str | None:
        """Refuse or accept the weights under a condition.

        Parameters
        ----------
        condition : {"per-port", "aggregate"}
            ``"per-port"`` (default) refuses any per-port violation;
            ``"aggregate"`` accepts weights meeting the thesis' (3.36) and
            returns a warning when they fail the per-port test.
        key : str
            The table holding the weights, named in errors (``controller``).

        Returns
        -------
        str or None
            A warning to show, or None.

        Raises
        ------
        ConfigError
            Naming ``<key>.alpha_f`` (a slave fails) or ``<key>.alpha_v``
            (a master fails), the matrix and the ports with their values.
        """
        if condition not in WEIGHT_CONDITIONS:
            raise ConfigError(f"{key}.weights_condition", condition, f"must be one of {list(WEIGHT_CONDITIONS)}")
        if self.per_port_ok:
            return None
        port, _ = self.violations[0]
        name, value = (("alpha_f", self.alpha_f) if port.startswith("slave") else ("alpha_v", self.alpha_v))
        if condition == "per-port":
            hint = (f' (set {key}.weights_condition = "aggregate" to accept the thesis condition (3.36) '
                    "with a warning)") if self.aggregate_ok else ""
            raise ConfigError(f"{key}.{name}", [list(r) for r in value], self.message + hint)
        if not self.aggregate_ok:
            raise ConfigError(f"{key}.{name}", [list(r) for r in value], self.message)
        return self.message + "; running anyway (weights_condition = \"aggregate\")"


def check_weights(alpha_v, alpha_f, b_masters, b_slaves, *, tol: float = 1e-9) -> WeightCheck:
    """Check the channel weights against the per-port and the aggregate conditions.

    Per port (docs/tdpc.md; Cauchy-Schwarz in (3.10)-(3.14), (3.34)-(3.35))::

        slave j:   n_s * sum_i alpha_f[i][j]^2 * b_j / b_i <= 1
        master i:  n_m * sum_j alpha_v[j][i]^2 * b_i / b_j <= 1

    Aggregate, thesis (3.36) (the per-port conditions summed with the weights
    1/(2 b_j) and b_i/2)::

        sum_j (1/b_j) * value_j <= sum_j 1/b_j,   sum_i b_i * value_i <= sum_i b_i

    Parameters
    ----------
    alpha_v : array_like, shape (n_s, n_m)
    alpha_f : array_like, shape (n_m, n_s)
    b_masters : array_like, shape (n_m,)
        Damping of each master port (Ns/m).
    b_slaves : array_like, shape (n_s,)
    tol : float
        Floating-point tolerance on the inequalities.

    Returns
    -------
    WeightCheck
    """
    av = np.asarray(alpha_v, dtype=float)
    af = np.asarray(alpha_f, dtype=float)
    bm = np.asarray(b_masters, dtype=float).reshape(-1)
    bs = np.asarray(b_slaves, dtype=float).reshape(-1)
    n_m, n_s = bm.size, bs.size
    if av.shape != (n_s, n_m):
        raise ConfigError("channel.alpha_v", av.tolist(), f"must be {n_s} rows (slaves) x {n_m} columns (masters)")
    if af.shape != (n_m, n_s):
        raise ConfigError("channel.alpha_f", af.tolist(), f"must be {n_m} rows (masters) x {n_s} columns (slaves)")
    # slave j: n_s * sum_i af[i, j]^2 * bs[j] / bm[i]
    val_s = n_s * ((af ** 2) / bm[:, None]).sum(axis=0) * bs
    # master i: n_m * sum_j av[j, i]^2 * bm[i] / bs[j]
    val_m = n_m * ((av ** 2) / bs[:, None]).sum(axis=0) * bm
    violations = [(f"master {i}", float(v)) for i, v in enumerate(val_m) if v > 1.0 + tol]
    violations += [(f"slave {j}", float(v)) for j, v in enumerate(val_s) if v > 1.0 + tol]
    agg_s = (float((val_s / bs).sum()), float((1.0 / bs).sum()))
    agg_m = (float((val_m * bm).sum()), float(bm.sum()))
    aggregate_ok = agg_s[0] <= agg_s[1] * (1.0 + tol) and agg_m[0] <= agg_m[1] * (1.0 + tol)
    per_port_ok = not violations
    if per_port_ok:
        msg = "weights meet the per-port passivity condition"
    else:
        msg = ("weights fail the per-port passivity condition (must be <= 1): "
               + ", ".join(f"{name} gives {v:.4g}" for name, v in violations)
               + ("; they meet only the thesis' aggregate condition (3.36), which is not sufficient"
                  if aggregate_ok else "; they fail the aggregate condition (3.36) too"))
    return WeightCheck(
        per_port_ok=per_port_ok, aggregate_ok=aggregate_ok,
        per_port_values={"masters": [float(v) for v in val_m], "slaves": [float(v) for v in val_s]},
        aggregate_values={"masters": agg_m, "slaves": agg_s},
        violations=violations, message=msg,
        alpha_v=tuple(tuple(float(x) for x in r) for r in av), alpha_f=tuple(tuple(float(x) for x in r) for r in af),
    )
