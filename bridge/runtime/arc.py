"""A site's half of the ARC channel (thesis chapter 7, docs/arc_bridge.md).

Master site (:class:`ArcMasterHalf`), one device on two named axes, each period::

    F_env   = g * theta_e_hat^T phi_e(k_m x_md, k_m x_md_dot)       predictor (7.39) on the target
    x_md    <- target impedance (7.40) driven by F_h and F_env
    u_mc    = master ARC (7.42)-(7.46) tracking x_md                -> the device's two axes
    send x_m

with ``theta_e_hat`` the newest estimate received and ``g`` the safety
supervisor's remote gain: a stale estimate (no fresh frame for
``safety.watchdog_ms``) ramps the predicted force out over ``safety.ramp_ms``
and back in on recovery; the received ``F_e`` is recorded, never used (except
by the force-feedback baseline, ``[controller] mode = "force-feedback"``, whose
target is driven by ``g`` times the received ``F_e`` instead: the scheme the
thesis argues against). The recorded ``f_hat`` is the prediction at the
master's own motion, ``theta_e_hat^T phi_e(k_m x_m, k_m x_m_dot)`` (what the
audit compares with ``F_e_ref``). The law needs the operator's force ``F_h``:
a sample without a valid force is a device fault (the command ramps out,
nothing is sent).

The target is re-based on the master's measured state (``x_md = x_m``,
``x_md_dot = x_m_dot``, :meth:`ArcMasterHalf.restart`) whenever the law could
not follow the device: at start, after a device fault, and after a step later
than ``loop.max_step_periods`` (a stalled or starved process). The master
moved on its own meanwhile; tracking the stale target would make the high-gain
law (7.44) push the hand back to where it was, up to the force limit. And
while the device cannot apply the law's command (it was cut by the force or
the slew limit), ``theta_m_hat`` is held: the tracking error then measures the
saturation, and adapting on it winds the estimate up to its bounds (a
deviation from (7.44), docs/arc_bridge.md).

Slave site (:class:`ArcSlaveHalf`), the mobile-team plant::

    x_in    = reference input: the received x_m, frozen while it is stale     (see below)
    tau     = H_r, object ARC, distribution, null-space bases, estimator      (SlaveTeamARC)
    send    theta_e_hat, its state bits, F_e and x_o (monitoring)

A stale master position freezes the object reference: while the remote gain
``g`` is below 1 the input is ``x_hold + g (x_recv - x_hold)``, ``x_hold`` the
last position received while ``g`` was 1, so the team holds the object where
it was commanded (the laws keep running: the object is held, never dropped)
and the new position blends in with the ramp on recovery; the input moves at
most ``safety.max_reference_speed_m_s / k_m`` per second, so the object
reference never jumps. A plant that fails (non-finite state, a failed
simulation step) ramps its torques out and sends nothing.

Both halves name their record columns (:attr:`ArcMasterHalf.columns`,
:attr:`ArcSlaveHalf.columns`); what the monitor shows of them is
:mod:`~hapbridge.bridge.runtime.rerun_layout`'s business.
"""

from __future__ import annotations

import math

import numpy as np

from hapbridge.bridge.config import ArcControllerConfig, SafetyConfig
from hapbridge.bridge.net import protocol
from hapbridge.bridge.runtime.device_io import FSENS_VALID, DeviceIO, device_ports
from hapbridge.bridge.runtime.plant import MobileTeamPlant
from hapbridge.bridge.runtime.recorder import axes, robot_columns
from hapbridge.bridge.runtime.safety import SafetySupervisor
from hapbridge.control.arc import settings
from hapbridge.control.arc.estimator import THETA_E_COLUMNS, predict_force
from hapbridge.errors import ConfigError, DeviceError, DeviceNonFiniteError

NAN = math.nan
STATE_HOLDING = 4
"""Slave state bit (beside the estimator's): the object reference is frozen (the master position is stale)."""
STATE_SPEED_LIMITED = 8
"""Slave state bit: the reference input moved at its speed limit this period."""

SLAVE_VALUES = protocol.ARC_SLAVE_VALUES
"""What the slave site sends, in order (the master reads it by these names)."""
_THETA = slice(SLAVE_VALUES.index(THETA_E_COLUMNS[0]), SLAVE_VALUES.index(THETA_E_COLUMNS[-1]) + 1)
_STATE = SLAVE_VALUES.index("estimator_state")
_F_E = slice(SLAVE_VALUES.index("f_e0_n"), SLAVE_VALUES.index("f_e1_n") + 1)
_X_O = slice(SLAVE_VALUES.index("x_o0_m"), SLAVE_VALUES.index("x_o1_m") + 1)


class ArcMasterHalf:
    """The ARC master site (see the module docstring).

    Parameters
    ----------
    ctrl : ArcControllerConfig
    io : DeviceIO
        The master device on its two channel axes (``cfg.axes``); it must have a force sensor.
    sup : SafetySupervisor
    device_type : str
        For messages.
    max_step_ns : int
        A step later than this re-bases the target.
    """

    role = "master"
    n_ports = 1
    n_remote = len(SLAVE_VALUES)
    session_ports = (1, 1)
    sample_values = (len(protocol.ARC_MASTER_VALUES), len(SLAVE_VALUES))
    columns = (*axes("x_m", "m"), *axes("v_m", "m_s"), *axes("f_h", "n"), *axes("x_md", "m"),
               *axes("v_md", "m_s"), *axes("u_m", "n"), *axes("cmd", "n"), *axes("f_env", "n"),
               *axes("f_hat", "n"), *axes("f_recv", "n"), *axes("x_o_recv", "m"), *THETA_E_COLUMNS,
               "estimator_state", "theta_m0", "theta_m1", "theta_m2", "theta_m3", "robust_gain_ns_per_m",
               *axes("s_m", "m_s"), "dev_gain", "slew_limited", "fsens")
    """Record columns: master position (from its start / home) and velocity, operator force,
    target (7.40), law output and applied command, the force driving the target (after the
    remote gain), the prediction at the master's motion, the received slave force and object
    position (monitoring), the received theta_e_hat and its state bits, the master model's
    estimate, the robust gain, s_m, the fault-ramp gain, slew flag, sensor flag."""

    @classmethod
    def build(cls, cfg, devices, sup) -> ArcMasterHalf:
        """The half of site config ``cfg`` on its one device."""
        io = device_ports(cfg, devices, sup)
        return cls(cfg.controller, io[0], sup, device_type=cfg.devices[0].type,
                   max_step_ns=cfg.loop.max_step_periods * cfg.loop.period_ns)

    def __init__(self, ctrl: ArcControllerConfig, io: DeviceIO, sup: SafetySupervisor, *, device_type: str,
                 max_step_ns: int) -> None:
        if not io.has_sensor:
            raise ConfigError("devices[0].type", device_type, "the ARC master law needs the operator's force F_h "
                              "(7.40): use a device with a force sensor (the master-arm double, or type = "
                              '"sensorized" around an Omni or a Falcon with a load cell)')
        if len(io.axes) != 2:
            raise ConfigError("devices[0].axes", list(io.axes), "the ARC master needs two axes")
        self.device = io
        self.io = (io,)
        self.sup = sup
        self.k_m = ctrl.k_m
        self.parameter = ctrl.k_m
        self.measured = ctrl.mode == "force-feedback"
        self.target = settings.make_target(ctrl.target, ctrl.k_f)
        self.law = settings.make_master_law(ctrl.master)
        self.from_start = ctrl.master["model"] == "cartesian"
        self.x0 = [0.0, 0.0]
        self.started = False
        self.sent = [0.0, 0.0]
        self.send_ok = False
        self.power_w = NAN
        self.u = [0.0, 0.0]
        self.x_md = self.v_md = [0.0, 0.0]
        self.f_env = [0.0, 0.0]
        self.f_hat = [0.0, 0.0]
        self.x = self.v = [NAN, NAN]
        self.remote = [0.0] * self.n_remote
        self.max_step_ns = int(max_step_ns)
        self.prev_ns: int | None = None
        self.rebased = 0
        """Times the target was re-based on the master's state (start, recovery, late steps)."""
        self.meta = {"master_model": ctrl.master["model"], "k_m": ctrl.k_m, "k_f": ctrl.k_f, "mode": ctrl.mode,
                     "axes": list(io.axes), "signs": list(io.signs),
                     "operator": getattr(io.dev, "operator_table", None)}

    def read(self, now_ns: int) -> None:
        io = self.device
        restart = io.read(now_ns)
        late = self.prev_ns is not None and now_ns - self.prev_ns > self.max_step_ns
        self.prev_ns = now_ns
        if io.ok and io.fsens != FSENS_VALID:
            self.sup.device_bad(0, now_ns, "no valid operator force F_h in the sample (the ARC master law needs it)",
                                nonfinite=False)
        if not io.ok:
            self.x = self.v = [NAN, NAN]
            return
        if not self.started:
            self.started = True
            if self.from_start:
                self.x0 = list(io.x)
        x0 = self.x0
        self.x = [io.x[0] - x0[0], io.x[1] - x0[1]]
        self.v = io.v
        if restart or late:
            self.restart(0, now_ns)

    def restart(self, port: int, now_ns: int) -> None:
        """The target starts from the master's state: the law never sees a jump."""
        self.target.x = list(self.x)
        self.target.v = list(self.v)
        self.rebased += 1

    def hold(self, port: int, now_ns: int) -> None:
        """The master's reading may not be used: its command ramps out, nothing is sent."""
        self.device.set_faulted()
        self.send_ok = False

    def compute(self, now_ns: int, remote, g: float, dt_s: float) -> None:
        io = self.device
        self.remote = remote
        if not io.usable:
            self.hold(0, now_ns)
            return
        theta = remote[_THETA]
        x, v, f_h = self.x, self.v, io.f
        tgt, k_m = self.target, self.k_m
        fe = remote[_F_E] if self.measured else predict_force(theta, tgt.x, tgt.v, k_m)   # (7.39) on the target
        self.f_env = fe = [g * fe[0], g * fe[1]]
        self.x_md, self.v_md, a_md = tgt.step(f_h, fe, dt_s)              # (7.40)
        held = io.clamped or io.slew_limited > 0.0        # the device did not apply the last command
        self.u = u = self.law.step(x, v, f_h, self.x_md, self.v_md, a_md, dt_s, adapt=not held)   # (7.42)-(7.46)
        self.f_hat = predict_force(theta, x, v, k_m)
        if not (math.isfinite(u[0]) and math.isfinite(u[1])):
            self.sup.law_bad(0, now_ns, "the master law gave a non-finite force")
            self.hold(0, now_ns)
            return
        io.set_command_axes(u)
        self.sent = [x[0], x[1]]
        self.send_ok = True

    def write(self, now_ns: int) -> None:
        self.device.write(now_ns)

    def record(self, row: list, k: int) -> None:
        io, law, remote = self.device, self.law, self.remote
        th = law.theta
        row[k:k + len(self.columns)] = (
            *self.x, *self.v, *io.f, *self.x_md, *self.v_md, *self.u, *io.applied, *self.f_env, *self.f_hat,
            *remote[_F_E], *remote[_X_O], *remote[_THETA], remote[_STATE], th[0], th[1], th[2], th[3],
            law.robust_gain, *law.s, io.dev_gain, io.slew_limited, io.fsens)

    def zero(self) -> None:
        self.device.zero()


class ArcSlaveHalf:
    """The ARC slave site on the mobile-team plant (see the module docstring).

    Parameters
    ----------
    ctrl : ArcControllerConfig
    plant : MobileTeamPlant
    sup : SafetySupervisor
    safety : SafetyConfig
    dt_s : float
    """

    role = "slave"
    n_ports = 1
    n_remote = len(protocol.ARC_MASTER_VALUES)
    io = ()
    session_ports = (1, 1)
    sample_values = (len(protocol.ARC_MASTER_VALUES), len(SLAVE_VALUES))
    INTERNAL_EVERY = 10
    """The internal force (a least-squares split of the grasp forces, ~25 us, ~100 us in the loop)
    is recorded every this many steps (NaN in between): it is monitoring, and the loop has no time
    for it each period."""

    @classmethod
    def build(cls, cfg, devices, sup) -> ArcSlaveHalf:
        """The half of site config ``cfg`` on the simulated team of its ``[plant]``."""
        p = cfg.plant
        plant = MobileTeamPlant(p.team, dt_s=cfg.loop.dt_s, substeps=p.substeps, drift_beta=p.drift_beta)
        return cls(cfg.controller, plant, sup, cfg.safety, cfg.loop.dt_s)

    def __init__(self, ctrl: ArcControllerConfig, plant: MobileTeamPlant, sup: SafetySupervisor,
                 safety: SafetyConfig, dt_s: float) -> None:
        self.plant = plant
        self.sup = sup
        self.k_m = ctrl.k_m
        self.parameter = ctrl.k_m
        self.laws = settings.make_team_laws(estimator=ctrl.estimator, slave=ctrl.slave, bases=ctrl.bases,
                                            k_m=ctrl.k_m, team=plant.team, dt_s=dt_s)
        self.max_step_m_per_s = safety.max_reference_speed_m_s / ctrl.k_m     # in master units
        self.n = n = plant.team.n_robots
        self.x_hold = [0.0, 0.0]
        self.x_in = [0.0, 0.0]
        self.remote = [0.0] * self.n_remote
        self.state = STATE_HOLDING
        self.ok = False
        self.gain = 1.0
        self.sent = [0.0] * len(SLAVE_VALUES)
        self.send_ok = False
        self.power_w = NAN
        self.reading = None
        self.tau = np.zeros((n, 4))
        self._k_internal = 4
        """Half a cycle out of phase with the slave laws' inertia estimate (every
        ``m_hat_period_s`` = 10 steps from the first), so the two never load one step:
        the first internal force is recorded at the sixth step."""
        self.columns = (
            *axes("x_recv", "m"), *axes("x_in", "m"), *axes("x_od", "m"), *axes("v_od", "m_s"),
            *axes("x_o", "m"), *axes("v_o", "m_s"), *axes("f_e", "n"), *THETA_E_COLUMNS, "estimator_state",
            "gamma_max", *axes("u_s", "n"), "theta_o0", "theta_o1", "theta_o2", "theta_o3",
            "obj_x_m", "obj_y_m", "obj_z_m", "obj_psi_rad", "plant_gain", "tau_max_nm", "f_cmd_max_n",
            "internal_force_n", "grasp_drift_m", "plant_time_s", "phi_v0_m_s", "phi_x0_m", "phi_v1_m_s", "phi_x1_m",
            *(c for cols in robot_columns(n).values() for c in cols))
        """Record columns: received master position, the reference input after the hold and
        speed limit, H_r's reference, the object on the task axes (from rest), the measured
        F_e, theta_e_hat and the state bits, lambda_max(Gamma_e), the object law, its
        estimate, the object pose (truth), the plant's fault-ramp gain, the largest torque,
        the largest commanded force (the object wrench u_S and every end-effector force),
        the internal force, the grasp drift, the simulated time, the estimator's filtered
        regressor (x_o_dot_f, x_o_f per axis: its excitation, (7.38)); per robot q, the end
        effector, the platform reference and the grasp force (truth)."""
        self.meta = {**plant.meta(), "k_m": ctrl.k_m, "covariance_bound": ctrl.estimator["covariance_bound"]}

    def read(self, now_ns: int) -> None:
        sup = self.sup
        self.ok = False
        try:
            self.reading = self.plant.read()
            self.ok = True
        except DeviceError as exc:
            sup.device_bad(0, now_ns, f"{type(exc).__name__}: {exc}", nonfinite=isinstance(exc, DeviceNonFiniteError))
        if self.ok and sup.device_good(0, now_ns):
            self.restart(0, now_ns)
        self.gain = sup.device_gain(0, now_ns)

    def restart(self, port: int, now_ns: int) -> None:
        """The plant recovered: the laws go on from their state (the object was held by the
        torques ramping out, the reference input from where it was)."""

    def hold(self, port: int, now_ns: int) -> None:
        """The plant's reading may not be used: the last good torques ramp out, nothing is sent."""
        self.plant.command(self.tau * self.gain)
        self.send_ok = False

    def _reference_input(self, remote, g: float, dt_s: float) -> bool:
        """Advance :attr:`x_in` toward the received position (frozen while it is stale, at
        most the speed limit); returns whether the limit cut it."""
        xh = self.x_hold
        if g >= 1.0:
            xh[0], xh[1] = remote[0], remote[1]
            t0, t1 = remote[0], remote[1]
        else:
            t0, t1 = xh[0] + g * (remote[0] - xh[0]), xh[1] + g * (remote[1] - xh[1])
        xi = self.x_in
        lim = self.max_step_m_per_s * dt_s
        d0, d1 = t0 - xi[0], t1 - xi[1]
        dn = math.sqrt(d0 * d0 + d1 * d1)
        limited = dn > lim
        if limited:
            d0, d1 = d0 * lim / dn, d1 * lim / dn
        xi[0] += d0
        xi[1] += d1
        return limited

    def compute(self, now_ns: int, remote, g: float, dt_s: float) -> None:
        self.remote = remote
        if not (self.ok and not self.sup.faulted[0]):
            self.hold(0, now_ns)
            return
        limited = self._reference_input(remote, g, dt_s)
        rd = self.reading
        laws = self.laws
        tau = laws.step(rd.q, rd.eta, rd.f_e_n, self.x_in)
        if not math.isfinite(float(np.add.reduce(tau, axis=None))):
            self.sup.law_bad(0, now_ns, "the slave laws gave a non-finite torque")
            self.hold(0, now_ns)
            return
        self.tau = tau
        self.plant.command(tau)
        self.state = (laws.estimator.state | (STATE_HOLDING if g < 1.0 else 0)
                      | (STATE_SPEED_LIMITED if limited else 0))
        th = laws.theta_e
        fe, xo = rd.f_e_n, laws.x_o
        self.sent = [th[0], th[1], th[2], th[3], th[4], th[5], float(self.state), fe[0], fe[1], xo[0], xo[1]]
        self.send_ok = True

    def write(self, now_ns: int) -> None:
        try:
            self.plant.advance()
        except DeviceError as exc:
            self.sup.device_bad(0, now_ns, str(exc), nonfinite=False)

    def record(self, row: list, k: int) -> None:
        laws, rd, truth, remote = self.laws, self.reading, self.plant.truth, self.remote
        f_e = rd.f_e_n if rd is not None else (NAN, NAN)
        th_o = laws.object_arc.theta
        w = laws.wrench
        f_cmd = max(abs(w[0]), abs(w[1]), abs(w[2]), abs(w[3]), *map(abs, laws.ee_forces.ravel().tolist()))
        (pv0, px0, _), (pv1, px1, _) = laws.estimator.regressor_f
        vals = [remote[0], remote[1], *self.x_in, *laws.x_od, *laws.xdot_od, *laws.x_o, *laws.xdot_o, *f_e,
                *laws.theta_e, float(self.state), laws.estimator.covariance_max_eig(), *laws.u_s,
                th_o[0], th_o[1], th_o[2], th_o[3], *truth.object_pose.tolist(), self.gain,
                max(map(abs, self.tau.ravel().tolist())), f_cmd, self._internal(truth), truth.grasp_drift_max_m,
                self.plant.plant_time_s, pv0, px0, pv1, px1]
        vals += truth.q.ravel().tolist()
        vals += truth.ee_pos_m.ravel().tolist()
        vals += laws.xp_d.ravel().tolist()
        vals += truth.grasp_force_n.ravel().tolist()
        row[k:k + len(vals)] = vals

    def _internal(self, truth) -> float:
        self._k_internal = k = (self._k_internal + 1) % self.INTERNAL_EVERY
        return float(np.linalg.norm(truth.internal_force_n)) if k == 0 else NAN

    def zero(self) -> None:
        self.plant.command(np.zeros_like(self.tau))
