"""Operator and environment models for the point-mass doubles (tables 3.1, 3.3).

An *external force model* gives the force it exerts on the device's
end-effector along one axis, ``axis_force(t_s, axis, x_m, v_m) -> float`` for
that axis' position and velocity (the models here act on each axis on its own;
the point-mass double integrates with it in plain floats, ten sub-steps a
millisecond), the same for every axis as ``force(t_s, x_m, v_m) -> ndarray``,
plus ``contact_force(t_s, x_m, v_m)`` for what a load cell between them would
read.

- Operators: a spring-damper hand pulling the device toward a reference
  ``x_h(t)`` (ramp, sine, step or a CSV trace).
- Environments: free space, or a wall ``f_e = K_w (x - x_w) + B_w v`` while
  ``x > x_w`` along one axis (3.29, 3.44), never pulling (clamped at zero).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from hapbridge.errors import ConfigError
from hapbridge.validate import Table, check_number, unknown_rule


class ForceModel(Protocol):
    def axis_force(self, t_s: float, axis: int, x_m: float, v_m: float) -> float: ...

    def force(self, t_s: float, x_m: np.ndarray, v_m: np.ndarray) -> np.ndarray: ...

    def contact_force(self, t_s: float, x_m: np.ndarray, v_m: np.ndarray) -> np.ndarray: ...


def _per_axis(model, t_s: float, x_m: np.ndarray, v_m: np.ndarray) -> np.ndarray:
    """``model.axis_force`` on every axis, as an array."""
    return np.array([model.axis_force(t_s, i, float(x), float(v)) for i, (x, v) in enumerate(zip(x_m, v_m))])


# --- references ----------------------------------------------------------------


@dataclass(frozen=True)
class Ramp:
    """``x_h(t) = slope * t``."""

    slope_m_per_s: float

    def __call__(self, t_s: float) -> float:
        return self.slope_m_per_s * t_s


@dataclass(frozen=True)
class Sine:
    """``x_h(t) = amplitude * sin(omega t)``."""

    amplitude_m: float
    omega_rad_per_s: float

    def __call__(self, t_s: float) -> float:
        return self.amplitude_m * math.sin(self.omega_rad_per_s * t_s)


@dataclass(frozen=True)
class Step:
    """``x_h(t) = value`` for ``t >= at_s`` else 0."""

    value_m: float
    at_s: float = 0.0

    def __call__(self, t_s: float) -> float:
        return self.value_m if t_s >= self.at_s else 0.0


class Trace:
    """A reference read from a CSV file of ``t_s,x_m`` rows, linearly interpolated
    and held constant outside its time range."""

    def __init__(self, file: str | Path) -> None:
        rows = _csv_rows(file, "reference.file")
        try:
            data = np.array([[float(r[0]), float(r[1])] for r in rows])
        except (ValueError, IndexError):
            raise ConfigError("reference.file", str(file), "must hold two numeric columns t_s,x_m") from None
        if len(data) < 2 or not np.all(np.diff(data[:, 0]) > 0) or not np.isfinite(data).all():
            raise ConfigError("reference.file", str(file), "needs >= 2 finite rows with increasing t_s")
        self.t = data[:, 0]
        self.x = data[:, 1]

    def __call__(self, t_s: float) -> float:
        return float(np.interp(t_s, self.t, self.x))


def _csv_rows(file: str | Path, key: str) -> list[list[str]]:
    """The rows of a CSV file without ``#`` comments, blank lines and a non-numeric header row."""
    try:
        with Path(file).open() as fh:
            rows = [r for r in csv.reader(fh) if r and not r[0].lstrip().startswith("#")]
    except OSError as exc:
        raise ConfigError(key, str(file), f"cannot be read ({exc.strerror})") from None
    return rows[1:] if rows and not _is_number(rows[0][0]) else rows


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def make_reference(cfg: Mapping[str, Any], *, base_dir: Path | None = None, key: str = "reference"):
    """Build a reference from its table: ``{kind = "sine", amplitude_m, omega_rad_per_s}``,
    ``ramp (slope_m_per_s)``, ``step (value_m, at_s)`` or ``trace (file)``."""
    kinds = {"ramp": Ramp, "sine": Sine, "step": Step, "trace": Trace}
    if not isinstance(cfg, Mapping) or "kind" not in cfg:
        raise ConfigError(key, cfg, f"must be a table with kind one of {sorted(kinds)}")
    kind = cfg["kind"]
    if not isinstance(kind, str) or kind not in kinds:
        raise ConfigError(f"{key}.kind", kind, f"must be one of {sorted(kinds)}")
    args = {k: v for k, v in cfg.items() if k != "kind"}
    if kind == "trace" and "file" in args and base_dir is not None:
        args["file"] = str((base_dir / args["file"]).resolve()) if not Path(args["file"]).is_absolute() else args["file"]
    try:
        ref = kinds[kind](**args)
    except TypeError as exc:
        raise ConfigError(key, dict(cfg), f"wrong fields for kind {kind!r}: {exc}") from None
    for k, v in args.items():
        if k != "file":
            check_number(f"{key}.{k}", v)
    return ref


# --- operator --------------------------------------------------------------------


class SpringDamperOperator:
    """A hand modelled as a spring-damper pulling the device toward ``x_h(t)``
    along ``axis`` (table 3.1: 75 N/m, 50 Ns/m):

        f_h = K_h (x_h(t) - x) - B_h v

    Parameters
    ----------
    stiffness_n_per_m, damping_ns_per_m : float
    reference : callable
        ``x_h(t_s)`` in metres.
    axis : int
        Axis the reference moves along; the hand holds the other axes at 0.
    """

    def __init__(self, stiffness_n_per_m: float, damping_ns_per_m: float, reference, axis: int = 0) -> None:
        check_number("operator.stiffness_n_per_m", stiffness_n_per_m, nonneg=True)
        check_number("operator.damping_ns_per_m", damping_ns_per_m, nonneg=True)
        self.k = float(stiffness_n_per_m)
        self.b = float(damping_ns_per_m)
        self.reference = reference
        self.axis = axis

    def axis_force(self, t_s: float, axis: int, x_m: float, v_m: float) -> float:
        xh = self.reference(t_s) if axis == self.axis else 0.0
        return self.k * (xh - x_m) - self.b * v_m

    def force(self, t_s: float, x_m: np.ndarray, v_m: np.ndarray) -> np.ndarray:
        return _per_axis(self, t_s, x_m, v_m)

    contact_force = force


# --- environments ---------------------------------------------------------------


class FreeSpace:
    """No environment force."""

    def axis_force(self, t_s: float, axis: int, x_m: float, v_m: float) -> float:
        return 0.0

    def force(self, t_s: float, x_m: np.ndarray, v_m: np.ndarray) -> np.ndarray:
        return np.zeros_like(x_m)

    contact_force = force


class Wall:
    """A unilateral wall at ``position_m`` along ``axis`` (3.29):

        f_e = max(0, K_w (x - x_w) + B_w v)   while x > x_w, else 0

    ``force`` returns the force on the device (``-f_e`` along the axis);
    ``contact_force`` returns ``f_e`` (what a load cell reads, >= 0 pressing).
    """

    PRESETS: dict[str, dict[str, float]] = {
        # the thesis' simulated wall (tables 3.1, 3.3)
        "thesis-wall": {"stiffness_n_per_m": 30000.0, "damping_ns_per_m": 0.0},
        # The thesis' experiments (section 3.3.2) give no stiffness for the foam
        # or the aluminium plate; these are our choices, relative to the slave's
        # P gain of 370 N/m: foam is softer than the controller and lossy...
        "foam": {"stiffness_n_per_m": 300.0, "damping_ns_per_m": 5.0},
        # ...and the plate ~50x stiffer than it, with little loss.
        "aluminium-plate": {"stiffness_n_per_m": 20000.0, "damping_ns_per_m": 1.0},
    }

    def __init__(self, position_m: float, stiffness_n_per_m: float, damping_ns_per_m: float = 0.0, axis: int = 0) -> None:
        check_number("environment.position_m", position_m)
        check_number("environment.stiffness_n_per_m", stiffness_n_per_m, nonneg=True)
        check_number("environment.damping_ns_per_m", damping_ns_per_m, nonneg=True)
        self.x_w = float(position_m)
        self.k = float(stiffness_n_per_m)
        self.b = float(damping_ns_per_m)
        self.axis = axis

    def normal_force(self, x: float, v: float) -> float:
        """``f_e`` along the axis for scalar position and velocity (N, >= 0)."""
        pen = x - self.x_w
        if pen <= 0.0:
            return 0.0
        f = self.k * pen + self.b * v
        return f if f > 0.0 else 0.0

    def contact_force(self, t_s: float, x_m: np.ndarray, v_m: np.ndarray) -> np.ndarray:
        f = np.zeros_like(x_m)
        f[self.axis] = self.normal_force(float(x_m[self.axis]), float(v_m[self.axis]))
        return f

    def axis_force(self, t_s: float, axis: int, x_m: float, v_m: float) -> float:
        return -self.normal_force(x_m, v_m) if axis == self.axis else 0.0

    def force(self, t_s: float, x_m: np.ndarray, v_m: np.ndarray) -> np.ndarray:
        return -self.contact_force(t_s, x_m, v_m)


def make_environment(cfg: Mapping[str, Any] | None, *, key: str = "environment"):
    """Build an environment from ``{kind = "free"}`` or
    ``{kind = "wall", position_m, stiffness_n_per_m, damping_ns_per_m, preset}``."""
    if cfg is None:
        return FreeSpace()
    if not isinstance(cfg, Mapping):
        raise ConfigError(key, cfg, "must be a table: {kind = \"free\"} or {kind = \"wall\", position_m, ...}")
    kind = cfg.get("kind", "free")
    if kind == "free":
        Table(cfg, key).reject_unknown({"kind"})
        return FreeSpace()
    if kind != "wall":
        raise ConfigError(f"{key}.kind", kind, "must be 'free' or 'wall'")
    args = {k: v for k, v in cfg.items() if k not in ("kind", "preset")}
    if "preset" in cfg:
        preset = cfg["preset"]
        if not isinstance(preset, str) or preset not in Wall.PRESETS:
            raise ConfigError(f"{key}.preset", preset, f"must be one of {sorted(Wall.PRESETS)}")
        args = {**Wall.PRESETS[preset], **args}
    Table(args, key).reject_unknown({"position_m", "stiffness_n_per_m", "damping_ns_per_m", "axis", "preset"})
    if "position_m" not in args or "stiffness_n_per_m" not in args:
        raise ConfigError(key, dict(cfg), "a wall needs position_m and stiffness_n_per_m (or a preset)")
    return Wall(**args)


def make_operator(cfg: Mapping[str, Any], *, base_dir: Path | None = None, key: str = "operator") -> SpringDamperOperator:
    """Build a spring-damper operator from ``{stiffness_n_per_m, damping_ns_per_m, reference}``."""
    t = Table(cfg, key)
    t.reject_unknown({"stiffness_n_per_m", "damping_ns_per_m", "reference", "axis"})
    k, b = t.raw("stiffness_n_per_m", required=True), t.raw("damping_ns_per_m", required=True)
    ref = make_reference(t.raw("reference", required=True), base_dir=base_dir, key=f"{key}.reference")
    return SpringDamperOperator(k, b, ref, t.raw("axis", 0))


# --- operator as a force signal (chapter 7) ----------------------------------------


class ForceSignalOperator:
    """The operator as a force on the end-effector that does not depend on the
    device's motion: section 7.3's simulated human input
    ``F_h = [0.5 sin(pi t), sin(pi t)]`` N, plus an optional aperiodic **probe**.

    Per axis ``a``::

        F_h,a(t) = A_a sin(w_a t + phi_a) + sum_k (P / K) sin(2 pi f_ak t + psi_ak)

    The probe (``P = probe_amplitude_n``, ``K = probe_components``) has
    frequencies drawn once in ``[probe_min_hz, probe_max_hz]`` (one per
    sub-band, random offset) and random phases from ``probe_seed``: no common
    period, so a cross-correlation of signals driven by it has one peak (the
    thesis' input alone has period 2 s, and lags that are multiples of 1 s are
    ambiguous with it; docs/arc.md).

    Parameters
    ----------
    amplitude_n, omega_rad_per_s : sequence of float, shape (dof,)
    phase_rad : sequence of float, shape (dof,), optional
    probe_amplitude_n : float
        Peak bound of the probe per axis (N), >= 0.
    probe_min_hz, probe_max_hz : float
    probe_components : int
    probe_seed : int
    """

    def __init__(self, amplitude_n, omega_rad_per_s, phase_rad=None, *, probe_amplitude_n: float = 0.0,
                 probe_min_hz: float = 0.1, probe_max_hz: float = 1.5, probe_components: int = 8,
                 probe_seed: int = 0) -> None:
        dof = len(amplitude_n)
        phase_rad = [0.0] * dof if phase_rad is None else phase_rad
        for key, v in (("amplitude_n", amplitude_n), ("omega_rad_per_s", omega_rad_per_s), ("phase_rad", phase_rad)):
            if len(v) != dof or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                                        for x in v):
                raise ConfigError(f"operator.{key}", list(v), f"must be {dof} finite numbers (one per axis)")
        for key, v in (("probe_amplitude_n", probe_amplitude_n), ("probe_min_hz", probe_min_hz),
                       ("probe_max_hz", probe_max_hz)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ConfigError(f"operator.{key}", v, "must be a finite number >= 0")
        if not probe_max_hz > probe_min_hz:
            raise ConfigError("operator.probe_max_hz", probe_max_hz, f"must be > probe_min_hz = {probe_min_hz}")
        if isinstance(probe_components, bool) or not isinstance(probe_components, int) or probe_components < 1:
            raise ConfigError("operator.probe_components", probe_components, "must be an integer >= 1")
        if isinstance(probe_seed, bool) or not isinstance(probe_seed, int) or probe_seed < 0:
            raise ConfigError("operator.probe_seed", probe_seed, "must be an integer >= 0")
        self.dof = dof
        self.sines = [(float(a), float(w), float(p)) for a, w, p in zip(amplitude_n, omega_rad_per_s, phase_rad)]
        rng = np.random.default_rng(probe_seed)
        k = probe_components
        self.probe = []
        for _ in range(dof):
            f = probe_min_hz + (probe_max_hz - probe_min_hz) * (np.arange(k) + rng.random(k)) / k
            self.probe.append([(probe_amplitude_n / k, 2.0 * math.pi * fk, 2.0 * math.pi * rng.random())
                               for fk in f.tolist()] if probe_amplitude_n > 0 else [])

    def value(self, t_s: float) -> list[float]:
        """``F_h(t)`` (dof floats, N)."""
        sin = math.sin
        out = []
        for (a, w, p), probe in zip(self.sines, self.probe):
            f = a * sin(w * t_s + p)
            for b, wk, pk in probe:
                f += b * sin(wk * t_s + pk)
            out.append(f)
        return out

    def force(self, t_s: float, x_m: np.ndarray, v_m: np.ndarray) -> np.ndarray:
        return np.array(self.value(t_s))

    contact_force = force


class ForceTraceOperator:
    """The operator force read from a CSV file of ``t_s, f_1_n, ..., f_dof_n`` rows,
    linearly interpolated and held outside its time range."""

    def __init__(self, file: str | Path, dof: int) -> None:
        rows = _csv_rows(file, "operator.file")
        try:
            data = np.array([[float(x) for x in r[:dof + 1]] for r in rows])
        except (ValueError, IndexError):
            raise ConfigError("operator.file", str(file), f"must hold {dof + 1} numeric columns t_s, f_n ...") from None
        if data.ndim != 2 or data.shape[0] < 2 or data.shape[1] != dof + 1 or not np.all(np.diff(data[:, 0]) > 0) \
                or not np.isfinite(data).all():
            raise ConfigError("operator.file", str(file), f"needs >= 2 finite rows of {dof + 1} columns, t_s increasing")
        self.dof = dof
        self.t = data[:, 0]
        self.f = [data[:, 1 + a] for a in range(dof)]

    def value(self, t_s: float) -> list[float]:
        return [float(np.interp(t_s, self.t, f)) for f in self.f]

    def force(self, t_s: float, x_m: np.ndarray, v_m: np.ndarray) -> np.ndarray:
        return np.array(self.value(t_s))

    contact_force = force


class NoOperator:
    """Nobody holds the device (``F_h = 0``)."""

    def __init__(self, dof: int) -> None:
        self.dof = dof

    def value(self, t_s: float) -> list[float]:
        return [0.0] * self.dof

    def force(self, t_s: float, x_m: np.ndarray, v_m: np.ndarray) -> np.ndarray:
        return np.zeros(self.dof)

    contact_force = force


def make_force_operator(cfg: Mapping[str, Any] | None, dof: int, *, base_dir: Path | None = None,
                        key: str = "operator"):
    """Build a force-signal operator: ``{kind = "sines", amplitude_n, omega_rad_per_s, phase_rad, probe_*}``,
    ``{kind = "trace", file}`` or ``{kind = "none"}`` (also for ``None``)."""
    if cfg is None:
        return NoOperator(dof)
    if not isinstance(cfg, Mapping):
        raise ConfigError(key, cfg, "must be a table with kind one of ['none', 'sines', 'trace']")
    kind = cfg.get("kind", "sines")
    args = {k: v for k, v in cfg.items() if k != "kind"}
    if kind == "none":
        if args:
            k = sorted(args)[0]
            raise ConfigError(f"{key}.{k}", args[k], "unknown key for kind 'none'")
        return NoOperator(dof)
    if kind == "trace":
        if set(args) != {"file"}:
            extra = sorted(set(args) - {"file"})
            raise ConfigError(f"{key}.{extra[0]}" if extra else f"{key}.file", args.get(extra[0]) if extra else None,
                              "kind 'trace' takes exactly one key, file")
        f = Path(args["file"])
        if not f.is_absolute() and base_dir is not None:
            f = base_dir / f
        return ForceTraceOperator(f, dof)
    if kind != "sines":
        raise ConfigError(f"{key}.kind", kind, "must be one of ['none', 'sines', 'trace']")
    allowed = {"amplitude_n", "omega_rad_per_s", "phase_rad", "probe_amplitude_n", "probe_min_hz", "probe_max_hz",
               "probe_components", "probe_seed"}
    for k in args:
        if k not in allowed:
            raise ConfigError(f"{key}.{k}", args[k], unknown_rule(k, allowed, what="unknown key for kind 'sines'",
                                                                  listing="allowed"))
    for k in ("amplitude_n", "omega_rad_per_s"):
        if k not in args:
            raise ConfigError(f"{key}.{k}", None, "is required")
        if not isinstance(args[k], (list, tuple)) or len(args[k]) != dof:
            raise ConfigError(f"{key}.{k}", args[k], f"must be a list of {dof} numbers (one per axis)")
    try:
        op = ForceSignalOperator(**args)
    except ConfigError as exc:
        raise ConfigError(exc.key.replace("operator", key, 1), exc.value, exc.rule) from None
    return op
