"""The one device interface every device and double implements.

Lifecycle (ros2_control's habit)::

    CLOSED --open()--> CONFIGURED --activate()--> ACTIVE
    CLOSED <-close()-- CONFIGURED <-deactivate()-- ACTIVE

- ``CONFIGURED``: the device talks (``read()`` works) but forces are not applied;
  ``command_force()`` raises :class:`DeviceStateError`.
- ``ACTIVE``: forces are applied, clamped to the spec's limits.
- ``close()`` is idempotent, zeroes forces first when active, and is safe on a
  half-opened device; devices are context managers (``with dev: ...`` opens and
  closes; activation stays explicit).

Public methods enforce state, units and limits; a device implements only the
small private hooks ``_open``, ``_close``, ``_read``, ``_apply_force`` and,
optionally, ``_activate`` / ``_deactivate``.

Units are SI at this boundary: metres, metres per second, newtons, nanoseconds
of ``time.perf_counter_ns()`` (CLOCK_MONOTONIC) unless the device is driven by
an injected clock.

Sign convention: ``command_force(f)`` is the force the device's actuators
exert on its end-effector (and so on the hand or the environment touching it),
in the device frame.
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import numpy as np

from hapbridge.errors import ConfigError, DeviceCommandError, DeviceNonFiniteError, DeviceStateError
from hapbridge.validate import check_number, unknown_rule

Clock = Callable[[], int]
"""A function returning a monotonic time in integer nanoseconds."""


def monotonic_ns() -> int:
    """Return CLOCK_MONOTONIC in nanoseconds (shared by processes on one host)."""
    return time.perf_counter_ns()


class DeviceState(enum.Enum):
    CLOSED = "closed"
    CONFIGURED = "configured"
    ACTIVE = "active"


class Status(enum.IntFlag):
    """Status flags carried by every sample."""

    OK = 0
    NOT_HOMED = 0x01          # position not yet referenced (Falcon before homing)
    FORCE_CLAMPED = 0x02      # the last command was clamped to the spec
    STALE = 0x04              # no fresh data from the device since the last sample
    FAULT = 0x08              # the device or its library reports a fault
    SENSOR_MISSING = 0x10     # a force sensor is attached but gives no valid value
    SIMULATED = 0x20          # the sample comes from a double


@dataclass(frozen=True, slots=True)
class DeviceSpec:
    """What a device can do (at least as complete as CHAI3D's cHapticDeviceInfo).

    Attributes
    ----------
    model, manufacturer : str
    sensed_dof : int
        Translational DOF whose position is sensed (0 for a pure force sensor).
    actuated_dof : int
        Translational DOF that can be commanded a force (0 for sensors).
    max_force_n : float
        Largest force magnitude the device may be commanded (N).
    max_stiffness_n_per_m, max_damping_ns_per_m : float
        Largest stable virtual stiffness / damping (CHAI3D's figures).
    workspace_radius_m : float
    nominal_rate_hz : float
        Nominal update rate of the device.
    has_force_sensor : bool
        Samples carry a measured force.
    sensed_rotation_dof : int
        Rotational DOF sensed (gimbal angles), 0 if none.
    """

    model: str
    manufacturer: str
    sensed_dof: int
    actuated_dof: int
    max_force_n: float
    max_stiffness_n_per_m: float
    max_damping_ns_per_m: float
    workspace_radius_m: float
    nominal_rate_hz: float
    has_force_sensor: bool = False
    sensed_rotation_dof: int = 0

    def __post_init__(self) -> None:
        if not (0 <= self.actuated_dof <= 3 and 0 <= self.sensed_dof <= 3):
            raise ConfigError("spec.dof", (self.sensed_dof, self.actuated_dof), "DOF must be 0..3")
        for name in ("max_force_n", "max_stiffness_n_per_m", "max_damping_ns_per_m",
                     "workspace_radius_m", "nominal_rate_hz"):
            check_number(f"spec.{name}", getattr(self, name), nonneg=True)


@dataclass(slots=True)
class Sample:
    """One reading of a device.

    Attributes
    ----------
    timestamp_ns : int
        Monotonic time the reading was taken (ns).
    seq : int
        Sequence number, +1 per reading from the device.
    position_m : ndarray, shape (sensed_dof,)
    velocity_m_s : ndarray, shape (sensed_dof,)
    force_n : ndarray or None, shape (3,) or (sensed_dof,)
        Measured contact force where a force sensor is attached, else None.
    buttons : int
        Bit mask of pressed buttons.
    status : Status
    gimbal_rad : ndarray or None
        Gimbal angles where the device senses them.
    """

    timestamp_ns: int
    seq: int
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    force_n: np.ndarray | None = None
    buttons: int = 0
    status: Status = Status.OK
    gimbal_rad: np.ndarray | None = None

    def is_finite(self) -> bool:
        """True when every numeric field is finite."""
        if not (all_finite(self.position_m) and all_finite(self.velocity_m_s)):
            return False
        if self.force_n is not None and not all_finite(self.force_n):
            return False
        return self.gimbal_rad is None or all_finite(self.gimbal_rad)


def all_finite(a: np.ndarray) -> bool:
    """True when every entry of ``a`` is finite (small arrays checked as Python floats:
    ~0.3 us instead of ~1.5 us for ``np.isfinite(a).all()`` on the 1 kHz path)."""
    if a.size <= 16:
        return all(map(math.isfinite, a.tolist() if a.ndim == 1 else a.ravel().tolist()))
    return bool(np.isfinite(a).all())


class ForceResult(NamedTuple):
    """What ``command_force`` actually applied.

    Attributes
    ----------
    requested_n, applied_n : ndarray, shape (actuated_dof,)
    clamped : bool
        True when ``applied_n`` differs from ``requested_n``.
    """

    requested_n: np.ndarray
    applied_n: np.ndarray
    clamped: bool


def clamp_force(force_n: np.ndarray, max_force_n: float) -> tuple[np.ndarray, bool]:
    """Scale a force vector down to a magnitude limit, keeping its direction.

    Parameters
    ----------
    force_n : ndarray, shape (k,)
    max_force_n : float
        Limit on the Euclidean norm (N).

    Returns
    -------
    applied : ndarray, shape (k,)
    clamped : bool
    """
    norm = math.sqrt(sum(x * x for x in force_n.tolist()))
    if norm <= max_force_n:
        return force_n, False
    if max_force_n <= 0.0:
        return np.zeros_like(force_n), True
    return force_n * (max_force_n / norm), True


@dataclass
class _Counters:
    reads: int = 0
    commands: int = 0
    clamps: int = 0
    refused: int = 0


class HapticDevice:
    """Base class of every device and double (see the module docstring).

    Subclasses set :attr:`spec` (in ``__init__`` or as a class attribute) and
    implement the hooks. ``type_name`` is the registry name.
    """

    type_name: ClassVar[str] = ""
    spec: DeviceSpec

    def __init__(self) -> None:
        self._state = DeviceState.CLOSED
        self._last_force = None  # type: np.ndarray | None
        self.counters = _Counters()
        self._seq = 0

    # --- construction from a config table -----------------------------------

    @classmethod
    def from_config(cls, options: Mapping[str, Any], *, clock: Clock | None = None) -> "HapticDevice":
        """Build a device from its config table (unit-suffixed keys).

        The default passes the options as keyword arguments (and ``clock`` when
        the constructor takes one); an unknown key becomes a :class:`ConfigError`.
        """
        import inspect

        params = inspect.signature(cls.__init__).parameters
        kwargs = dict(options)
        for key in kwargs:
            if key not in params or key in ("self", "clock"):
                allowed = sorted(k for k in params if k not in ("self", "clock", "args", "kwargs"))
                raise ConfigError(f"device.{key}", kwargs[key], unknown_rule(
                    key, allowed, what=f"unknown option for {cls.type_name or cls.__name__}", listing="allowed"))
        if "clock" in params and clock is not None:
            kwargs["clock"] = clock
        try:
            return cls(**kwargs)
        except ConfigError:
            raise
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"device({cls.type_name or cls.__name__})", dict(options), str(exc)) from exc

    # --- lifecycle ------------------------------------------------------------

    @property
    def state(self) -> DeviceState:
        return self._state

    @property
    def is_active(self) -> bool:
        return self._state is DeviceState.ACTIVE

    def open(self) -> "HapticDevice":
        """Connect and configure; forces are not applied yet. Returns self."""
        if self._state is not DeviceState.CLOSED:
            raise DeviceStateError(f"open() needs a closed device; it is {self._state.value}")
        try:
            self._open()
        except BaseException:
            # A half-built device is cleaned up here so close() stays trivial.
            try:
                self._close()
            except Exception:
                pass
            raise
        self._state = DeviceState.CONFIGURED
        return self

    def activate(self) -> None:
        """Allow forces. The first command is whatever the caller sends next."""
        if self._state is not DeviceState.CONFIGURED:
            raise DeviceStateError(f"activate() needs a configured device; it is {self._state.value}")
        self._activate()
        self._state = DeviceState.ACTIVE

    def deactivate(self) -> None:
        """Zero the force and stop applying commands (idempotent when configured)."""
        if self._state is DeviceState.CONFIGURED:
            return
        if self._state is not DeviceState.ACTIVE:
            raise DeviceStateError(f"deactivate() needs an active device; it is {self._state.value}")
        try:
            self._apply_force(np.zeros(self.spec.actuated_dof))
        finally:
            # Even when the zero command could not be delivered (device gone),
            # nothing of ours is commanded any more.
            self._last_force = np.zeros(self.spec.actuated_dof)
            try:
                self._deactivate()
            finally:
                self._state = DeviceState.CONFIGURED

    def close(self) -> None:
        """Zero forces if active, then disconnect. Safe to call any number of times."""
        if self._state is DeviceState.CLOSED:
            return
        try:
            if self._state is DeviceState.ACTIVE:
                try:
                    self.deactivate()
                except Exception:
                    self._state = DeviceState.CONFIGURED
        finally:
            self._state = DeviceState.CLOSED
            self._close()

    def __enter__(self) -> "HapticDevice":
        if self._state is DeviceState.CLOSED:
            self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # last resort; never raise from a finaliser
        try:
            if getattr(self, "_state", DeviceState.CLOSED) is not DeviceState.CLOSED:
                self.close()
        except Exception:
            pass

    # --- I/O ------------------------------------------------------------------

    def read(self) -> Sample:
        """Return the newest sample. Works when configured or active.

        Raises
        ------
        DeviceStateError
            When the device is closed.
        DeviceNonFiniteError
            When the device returned non-finite values (never passed on).
        DeviceIOError
            When the device cannot be reached.
        """
        if self._state is DeviceState.CLOSED:
            raise DeviceStateError("read() on a closed device")
        sample = self._read()
        if not sample.is_finite():
            raise DeviceNonFiniteError(f"{self.type_name or type(self).__name__} returned a non-finite sample (seq {sample.seq})")
        self.counters.reads += 1
        return sample

    def command_force(self, force_n: Any) -> ForceResult:
        """Command the actuator force (N), clamped to ``spec.max_force_n``.

        Parameters
        ----------
        force_n : array_like, shape (actuated_dof,)

        Returns
        -------
        ForceResult
            What was requested and what was applied.

        Raises
        ------
        DeviceStateError
            When the device is not active (the command is not applied).
        DeviceCommandError
            When the force has the wrong shape or a non-finite entry.
        """
        if self._state is not DeviceState.ACTIVE:
            self.counters.refused += 1
            raise DeviceStateError(f"command_force() needs an active device; it is {self._state.value}")
        try:
            f = np.array(force_n, dtype=float)
        except (TypeError, ValueError):
            self.counters.refused += 1
            raise DeviceCommandError(f"force must be {self.spec.actuated_dof} numbers; got {force_n!r:.200}") from None
        if f.ndim != 1:
            f = f.reshape(-1)
        if f.shape != (self.spec.actuated_dof,):
            self.counters.refused += 1
            raise DeviceCommandError(f"force must have shape ({self.spec.actuated_dof},); got {f.shape}")
        values = f.tolist()
        if not all(map(math.isfinite, values)):
            self.counters.refused += 1
            raise DeviceCommandError(f"force must be finite; got {values}")
        limit = self.spec.max_force_n
        clamped = math.sqrt(sum(x * x for x in values)) > limit      # clamp_force's rule, on the floats
        applied = clamp_force(f, limit)[0] if clamped else f
        self._apply_force(applied)
        self._last_force = applied
        self.counters.commands += 1
        if clamped:
            self.counters.clamps += 1
        return ForceResult(requested_n=f, applied_n=applied, clamped=clamped)

    @property
    def last_force_n(self) -> np.ndarray:
        """The last force actually applied (zeros before any command)."""
        if self._last_force is None:
            return np.zeros(self.spec.actuated_dof)
        return self._last_force

    def calibrate(self) -> None:
        """Run the device's calibration or homing step, if it has one."""

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    # --- hooks ----------------------------------------------------------------

    def _open(self) -> None:
        raise NotImplementedError

    def _close(self) -> None:
        raise NotImplementedError

    def _read(self) -> Sample:
        raise NotImplementedError

    def _apply_force(self, force_n: np.ndarray) -> None:
        raise NotImplementedError

    def _activate(self) -> None:
        pass

    def _deactivate(self) -> None:
        pass


__all__ = [
    "Clock",
    "DeviceSpec",
    "DeviceState",
    "ForceResult",
    "HapticDevice",
    "all_finite",
    "Sample",
    "Status",
    "clamp_force",
    "monotonic_ns",
]
