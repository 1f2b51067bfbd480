"""One local device on its channel port: what a site reads from it and writes to it.

A :class:`DeviceIO` reads the device's sample and keeps the channel-axis
position and velocity (sign applied; an ARC master has two channel axes,
``cfg.axes``, kept in :attr:`DeviceIO.x` / :attr:`DeviceIO.v` / :attr:`DeviceIO.f`), the measured contact force where a
sensor is attached, and whether the reading may be used; it writes the
channel-axis command, holding the device's other axes with a local
spring-damper at their first reading, scaled by the port's fault ramp and
clamped to ``min(config limit, device spec)``. No device is special-cased by
name: everything comes from its spec and its config entry.

The slew limit is the last line of defence on every actuator: whatever
computed it, the command vector never changes by more than
``max_force_step_n`` from one period to the next (counted and recorded when it
cuts), so no software path -- a stall, a bad sample, a bug -- can step a device
in a person's hand.

Faults are classified by exception type (:mod:`hapbridge.errors`):
:class:`~hapbridge.errors.DeviceNonFiniteError` counts as a non-finite input,
every other :class:`~hapbridge.errors.DeviceError` as a device fault; a
reading beyond ``max_position_m`` / ``max_velocity_m_s`` is out of range. A
faulted port's command ramps from its last good command to zero and the bad
reading is never used.

Measured contact force: where a device's samples carry ``force_n`` (a force
sensor attached: type ``sensorized``, or a double with ``force_sensor =
true``), its channel-axis component (sign applied) is kept with a validity
flag (:data:`FSENS_VALID`); it is monitoring only, never fed to the channel. A
sample flagged :attr:`~hapbridge.drivers.base.Status.SENSOR_MISSING` (or with
no or a non-finite force although the device has a sensor) is *missing*
(:data:`FSENS_MISSING`, value 0.0 that must not be read as a force), counted
by the supervisor and logged as an event when it starts, never a zero force.
"""

from __future__ import annotations

import math

from hapbridge.bridge.config import DEFAULT_FORCE_STEP_FRACTION, DeviceConfig
from hapbridge.bridge.runtime.safety import SafetySupervisor, limit_for
from hapbridge.drivers.base import HapticDevice, Status
from hapbridge.errors import DeviceError, DeviceNonFiniteError, HapbridgeError

FSENS_VALID = 1.0
FSENS_NONE = 0.0
FSENS_MISSING = -1.0
"""Values of the ``fsens`` record column: a valid reading, no sensor, sensor attached but missing."""

DEVICE_COLUMNS = ("pos_m", "vel_m_s", "cmd_n", "dev_gain", "slew_limited", "fmeas_n", "fsens")
"""A port's device columns (:meth:`DeviceIO.record`): channel-axis position (m) and velocity
(m/s), actuator command on the channel axis after gains, clamp and slew limit (N), the
port's fault-ramp gain (0..1), whether the slew limit cut this step's command (0/1),
measured contact force (N, 0.0 unless ``fsens`` is 1) and the force-sensor flag (1 valid,
0 none, -1 missing)."""

_SENSOR_MISSING = int(Status.SENSOR_MISSING)
_N_COLUMNS = len(DEVICE_COLUMNS)
NAN = math.nan


def device_ports(cfg, devices, sup: SafetySupervisor) -> list[DeviceIO]:
    """One :class:`DeviceIO` per device of site config ``cfg``, in port order, with its safety limits."""
    s = cfg.safety
    return [DeviceIO(i, d, dev, sup, max_position_m=s.max_position_m, max_velocity_m_s=s.max_velocity_m_s)
            for i, (d, dev) in enumerate(zip(cfg.devices, devices))]


class DeviceIO:
    """Read and write one device on channel port ``index`` (see the module docstring).

    Parameters
    ----------
    index : int
        The port.
    cfg : DeviceConfig
    dev : HapticDevice
        Built (opened and activated by the daemon before the loop starts).
    sup : SafetySupervisor
    max_position_m, max_velocity_m_s : float
        Readings beyond these are out of range.

    Attributes (after :meth:`read`)
    -------------------------------
    ok : bool
        The reading may be used this period.
    x_m, v_m_s : float
        Channel-axis position and velocity (sign applied; NaN when unread).
    fmeas_n, fsens : float
        Measured contact force on the channel axis and its flag.
    applied_n : float
        After :meth:`write`: the channel-axis force actually applied (sign applied).
    """

    def __init__(self, index: int, cfg: DeviceConfig, dev: HapticDevice, sup: SafetySupervisor, *,
                 max_position_m: float, max_velocity_m_s: float) -> None:
        spec = dev.spec
        for a in cfg.axes:
            if spec.actuated_dof <= a or spec.sensed_dof <= a:
                raise HapbridgeError(f"devices[{index}] ({cfg.name}, type {cfg.type}): axis {a} is not both sensed "
                                     f"and actuated (sensed_dof {spec.sensed_dof}, actuated_dof {spec.actuated_dof})")
        self.index = index
        self.dev = dev
        self.sup = sup
        self.axis = cfg.axis
        self.sign = cfg.sign
        self.axes = tuple(cfg.axes)
        self.signs = tuple(cfg.signs)
        self.x = [NAN] * len(self.axes)
        self.v = [NAN] * len(self.axes)
        self.f = [0.0] * len(self.axes)
        self.limit_n = limit_for(cfg.max_force_n, spec.max_force_n)
        self.max_step_n = (cfg.max_force_step_n if cfg.max_force_step_n is not None
                           else DEFAULT_FORCE_STEP_FRACTION * self.limit_n)
        self.slew_limited = 0.0
        self.clamped = False
        """The last command was cut by the force limit (before the slew limit)."""
        self.k_hold = cfg.hold_stiffness_n_per_m
        self.b_hold = cfg.hold_damping_ns_per_m
        self.max_x = max_position_m
        self.max_v = max_velocity_m_s
        self.has_sensor = bool(spec.has_force_sensor)
        self.dof = spec.actuated_dof
        self.hold_x: list[float] | None = None
        self.started = False
        self.ok = False
        self.x_m = self.v_m_s = NAN
        self.fmeas_n, self.fsens = 0.0, FSENS_NONE
        self.pos: list[float] = []
        self.vel: list[float] = []
        self.last_cmd = [0.0] * self.dof
        self.u = [0.0] * self.dof
        self.cmd: list[float] = self.last_cmd
        self.dev_gain = 1.0
        self.applied_n = 0.0
        self.applied = [0.0] * len(self.axes)

    # --- phase 1: read --------------------------------------------------------------

    def read(self, now_ns: int) -> bool:
        """Read the device; returns True when the port (re)starts this period and its
        controller must be re-based on the reading (first reading, end of a fault)."""
        sup, i = self.sup, self.index
        self.x_m = self.v_m_s = NAN
        self.ok = False
        self.fmeas_n, self.fsens = 0.0, FSENS_NONE
        try:
            smp = self.dev.read()
            pos = smp.position_m.tolist()
            vel = smp.velocity_m_s.tolist()
            x = self.sign * pos[self.axis]
            v = self.sign * vel[self.axis]
            self.x_m, self.v_m_s = x, v
            self.pos, self.vel = pos, vel
            if self.has_sensor:
                self._measured_force(smp, now_ns)
            ok = abs(x) <= self.max_x and abs(v) <= self.max_v
            if len(self.axes) > 1:
                xs, vs = self.x, self.v
                for k, (a, sg) in enumerate(zip(self.axes, self.signs)):
                    xs[k], vs[k] = sg * pos[a], sg * vel[a]
                    ok = ok and abs(xs[k]) <= self.max_x and abs(vs[k]) <= self.max_v
            else:
                self.x[0], self.v[0] = x, v
            if ok:
                self.ok = True
            else:
                bad = [(a, p_, w) for a, p_, w in zip(self.axes, self.x, self.v) if not (abs(p_) <= self.max_x
                                                                                       and abs(w) <= self.max_v)]
                a, x, v = bad[0] if bad else (self.axis, x, v)
                sup.device_bad(i, now_ns, f"reading out of range (axis {a}: x = {x:.4g} m, v = {v:.4g} m/s)",
                               nonfinite=not (math.isfinite(x) and math.isfinite(v)))
        except DeviceError as exc:
            sup.device_bad(i, now_ns, f"{type(exc).__name__}: {exc}", nonfinite=isinstance(exc, DeviceNonFiniteError))
        restart = False
        if self.ok:
            restart = sup.device_good(i, now_ns)
            if not self.started:
                self.started = True
                self.hold_x = list(self.pos)
                restart = True
        self.dev_gain = sup.device_gain(i, now_ns)
        return restart

    @property
    def usable(self) -> bool:
        """The reading is good and the port is not faulted: its law may run."""
        return self.ok and not self.sup.faulted[self.index]

    def _measured_force(self, smp, now_ns: int) -> None:
        f = smp.force_n
        axis = self.axis
        # constant reasons: nothing is formatted on the loop thread
        if int(smp.status) & _SENSOR_MISSING:
            detail = "sample flagged SENSOR_MISSING"
        elif f is None:
            detail = "no force in the sample"
        elif axis >= f.shape[0]:
            detail = "the force has no component on the channel axis"
        elif max(self.axes) >= f.shape[0]:
            detail = "the force has no component on a channel axis"
        else:
            fa = float(f[axis])
            fs = self.f
            good = math.isfinite(fa)
            for k, (a, sg) in enumerate(zip(self.axes, self.signs)):
                fs[k] = sg * float(f[a])
                good = good and math.isfinite(fs[k])
            if good:
                self.sup.sensor_ok(self.index)
                self.fmeas_n, self.fsens = self.sign * fa, FSENS_VALID
                return
            detail = "non-finite force reading"
        self.sup.sensor_missing_sample(self.index, now_ns, detail)
        self.fmeas_n, self.fsens = 0.0, FSENS_MISSING

    # --- phase 2 (the command of this period) --------------------------------------------

    def set_command(self, u_axis_n: float) -> None:
        """The channel-axis command of a usable port; the other axes are held."""
        u = self.u
        axis, hx, pos, vel = self.axis, self.hold_x, self.pos, self.vel
        kh, bh = self.k_hold, self.b_hold
        for a in range(self.dof):
            u[a] = self.sign * u_axis_n if a == axis else kh * (hx[a] - pos[a]) - bh * vel[a]
        self._limit_and_slew(u)

    def _limit_and_slew(self, u: list) -> None:
        """Scale ``u`` by the port's ramp gain, clamp its norm to the limit, slew-limit it."""
        g = self.dev_gain
        if g < 1.0:
            for a in range(self.dof):
                u[a] *= g
        norm = math.sqrt(sum(x * x for x in u)) if self.dof > 1 else abs(u[0])
        lim = self.limit_n
        self.clamped = norm > lim
        if norm > lim:
            self.sup.force_clamps += 1
            s = lim / norm if lim > 0.0 else 0.0
            for a in range(self.dof):
                u[a] *= s
        self.cmd = self._slew(u)

    def set_command_axes(self, u_axes_n) -> None:
        """The command on every channel axis (:attr:`axes`, signs applied) of a usable
        device; its other axes are held. Limits, ramp and slew as :meth:`set_command`."""
        u = self.u
        hx, pos, vel = self.hold_x, self.pos, self.vel
        kh, bh = self.k_hold, self.b_hold
        for a in range(self.dof):
            u[a] = kh * (hx[a] - pos[a]) - bh * vel[a]
        for a, sg, ua in zip(self.axes, self.signs, u_axes_n):
            u[a] = sg * ua
        self._limit_and_slew(u)

    def set_faulted(self) -> None:
        """A faulted port: ramp the last good command toward zero."""
        g = self.dev_gain
        self.cmd = self._slew([c * g for c in self.last_cmd])

    def _slew(self, u: list) -> list:
        """``u`` moved at most ``max_step_n`` away from the last applied command."""
        last = self.last_cmd
        d2 = 0.0
        for a in range(self.dof):
            d = u[a] - last[a]
            d2 += d * d
        lim = self.max_step_n
        if d2 <= lim * lim:
            self.slew_limited = 0.0
            return u
        self.slew_limited = 1.0
        self.sup.force_slew_limited += 1
        k = lim / math.sqrt(d2)
        return [last[a] + (u[a] - last[a]) * k for a in range(self.dof)]

    # --- phase 3: write ---------------------------------------------------------------

    def write(self, now_ns: int) -> None:
        """Command this period's force (when the device is active)."""
        dev = self.dev
        try:
            if dev.is_active:
                res = dev.command_force(self.cmd)
                if res.clamped:
                    self.sup.force_clamps += 1
                applied = res.applied_n.tolist()
                self.last_cmd = applied
                self.applied_n = applied[self.axis] * self.sign
                if len(self.axes) == 1:
                    self.applied = [self.applied_n]
                else:
                    self.applied = [applied[a] * sg for a, sg in zip(self.axes, self.signs)]
                return
        except DeviceError as exc:
            self.sup.device_bad(self.index, now_ns, f"command failed: {type(exc).__name__}: {exc}", nonfinite=False)
        self.applied_n = 0.0
        self.applied = [0.0] * len(self.axes)

    def record(self, row: list, k: int) -> None:
        """This period's :data:`DEVICE_COLUMNS` into ``row`` from index ``k`` on."""
        row[k:k + _N_COLUMNS] = (self.x_m, self.v_m_s, self.applied_n, self.dev_gain, self.slew_limited, self.fmeas_n,
                                 self.fsens)

    def zero(self) -> None:
        """Command zero force if active (e-stop, shutdown); never raises."""
        try:
            if self.dev.is_active:
                self.dev.command_force([0.0] * self.dof)
        except DeviceError:
            pass
