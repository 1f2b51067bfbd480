"""A site's half of the ARC channel (thesis chapter 7, docs/arc_bridge.md).

Master site (:class:`ArcMasterHalf`), one device on two named axes, each period::

    F_env   = g * theta_e_hat^T phi_e(k_m x_md, k_m x_md_dot)       predictor (7.39) on the target
    x_md    <- target impedance (7.40) driven by F_h and F_env
    u_mc    = master ARC (7.42)-(7.46) tracking x_md                -> the device's two axes
    send x_m

with ``theta_e_hat`` the newest estimate received and ``g`` the safety
supervisor's remote gain: a stale estimate (no fresh frame for
``safety.watchdog_ms``) ramps the predicted force out over ``safety.ramp_ms``
and back in on recovery; the received ``F_e`` is recorded, never used. The
recorded ``f_hat`` is the prediction at the master's own motion,
``theta_e_hat^T phi_e(k_m x_m, k_m x_m_dot)`` (what the audit compares with
``F_e_ref``). The law needs the operator's force ``F_h``: a sample without a
valid force is a device fault (the command ramps out, nothing is sent).

The target is re-based on the master's measured state (``x_md = x_m``,
``x_md_dot = x_m_dot``) whenever the law could not follow the device: at
start, after a device fault, and after a step later than
``loop.max_step_periods`` (a stalled or starved process). The master moved on
its own meanwhile; tracking the stale target would make the high-gain law
(7.44) push the hand back to where it was, up to the force limit. And while
the device cannot apply the law's command (it was cut by the force or the
slew limit), ``theta_m_hat`` is held: the tracking error then measures the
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

Monitoring: each half's ``rerun_layout()`` maps its record columns to
``/<role>/<group>/<column>`` and ships a blueprint; the slave's also draws the
team's 3-D scene (:class:`TeamScene`, :mod:`~hapbridge.sim_devices.mobile.scene`)
from the record rows on the monitor thread. What each view shows:
docs/arc_bridge.md, "Monitoring".
"""

from __future__ import annotations

import math

import numpy as np

from hapbridge.bridge.config import ArcControllerConfig, SafetyConfig
from hapbridge.bridge.net import protocol
from hapbridge.bridge.runtime.device_io import FSENS_VALID, DeviceIO
from hapbridge.bridge.runtime.plant import MobileTeamPlant
from hapbridge.bridge.runtime.rerun_layout import (
    Constant,
    RerunLayout,
    Series,
    site_series,
    site_views,
    two_site_blueprint,
)
from hapbridge.bridge.runtime.safety import SafetySupervisor
from hapbridge.control.arc import settings
from hapbridge.control.arc.estimator import THETA_E_NAMES, predict_force
from hapbridge.errors import ConfigError, DeviceError, DeviceNonFiniteError
from hapbridge.sim_devices.mobile import scene

NAN = math.nan
THETA_COLUMNS = ("theta_B_e1_ns_per_m", "theta_B_e2_ns_per_m", "theta_K_e1_n_per_m", "theta_K_e2_n_per_m",
                 "theta_C_e1_n", "theta_C_e2_n")
"""Record columns of ``theta_e_hat``, in :data:`~hapbridge.control.arc.estimator.THETA_E_NAMES` order."""
STATE_HOLDING = 4
"""Slave state bit (beside the estimator's): the object reference is frozen (the master position is stale)."""
STATE_SPEED_LIMITED = 8
"""Slave state bit: the reference input moved at its speed limit this period."""
N_SLAVE_VALUES = len(protocol.ARC_SLAVE_VALUES)
assert len(THETA_E_NAMES) == 6


def _axes(stem: str, unit: str) -> tuple[str, str]:
    return f"{stem}0_{unit}", f"{stem}1_{unit}"


def _robot_columns(n: int) -> dict[str, list[str]]:
    """The slave's per-robot record columns, robot-major: ``q`` (5 each), ``ee``, ``xpd``, ``fgrasp``."""
    return {"q": [f"q{i}_{c}" for i in range(n) for c in ("x_m", "y_m", "theta_rad", "q1_rad", "q2_rad")],
            "ee": [f"ee{i}_{c}_m" for i in range(n) for c in "xyz"],
            "xpd": [f"xpd{i}_{c}_m" for i in range(n) for c in "xy"],
            "fgrasp": [f"fgrasp{i}_{c}_n" for i in range(n) for c in "xyz"]}


def _series(role: str, group: str, columns, **kw) -> list[Series]:
    """``/<role>/<group>/<column>`` for every column."""
    return [Series(f"/{role}/{group}/{c}", c, **kw) for c in columns]


def _view(role: str, group: str, columns, name: str):
    """A time-series view of some of a group's series."""
    import rerun.blueprint as rrb

    return rrb.TimeSeriesView(origin=f"/{role}/{group}", contents=[f"/{role}/{group}/{c}" for c in columns], name=name)


def _per_axis(role: str, group: str, stems, name: str):
    """Axis 0 and axis 1 side by side: the ``<stem><axis>_<unit>`` columns of ``stems`` ((stem, unit) pairs)."""
    import rerun.blueprint as rrb

    return rrb.Horizontal(*(_view(role, group, [_axes(s, u)[a] for s, u in stems], f"{name}, axis {a}")
                            for a in (0, 1)))


def _theta_views(role: str, what: str, truth: bool) -> list:
    """theta_e_hat in three views (dampings, stiffnesses, offsets), with the truth lines where known."""
    names = ("dampings B_e (N s/m)", "stiffnesses K_e (N/m)", "offsets C_e (N)")
    return [_view(role, "theta_e", [*cols, *((f"true/{c}" for c in cols) if truth else ())], f"{what} {name}")
            for name, cols in zip(names, (THETA_COLUMNS[0:2], THETA_COLUMNS[2:4], THETA_COLUMNS[4:6]))]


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
    """

    role = "master"
    n_ports = 1
    n_remote = N_SLAVE_VALUES
    columns = (*_axes("x_m", "m"), *_axes("v_m", "m_s"), *_axes("f_h", "n"), *_axes("x_md", "m"),
               *_axes("v_md", "m_s"), *_axes("u_m", "n"), *_axes("cmd", "n"), *_axes("f_env", "n"),
               *_axes("f_hat", "n"), *_axes("f_recv", "n"), *_axes("x_o_recv", "m"), *THETA_COLUMNS,
               "estimator_state", "theta_m0", "theta_m1", "theta_m2", "theta_m3", "robust_gain_ns_per_m",
               *_axes("s_m", "m_s"), "dev_gain", "slew_limited", "fsens")
    """Record columns: master position (from its start / home) and velocity, operator force,
    target (7.40), law output and applied command, the predicted force driving the target
    (after the remote gain), the prediction at the master's motion, the received slave force
    and object position (monitoring), the received theta_e_hat and its state bits, the
    master model's estimate, the robust gain, s_m, the fault-ramp gain, slew flag, sensor flag."""

    def __init__(self, ctrl: ArcControllerConfig, io: DeviceIO, sup: SafetySupervisor, *, device_type: str,
                 max_step_ns: int) -> None:
        if not io.has_sensor:
            raise ConfigError("devices[0].type", device_type, "the ARC master law needs the operator's force F_h "
                              "(7.40): use a device with a force sensor (the master-arm double, or type = "
                              '"sensorized" around an Omni or a Falcon with a load cell)')
        if len(io.axes) != 2:
            raise ConfigError("devices[0].axes", list(io.axes), "the ARC master needs two axes")
        self.io = io
        self.sup = sup
        self.k_m = ctrl.k_m
        self.parameter = ctrl.k_m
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
        self.max_step_ns = int(max_step_ns)
        self.prev_ns: int | None = None
        self.rebased = 0
        """Times the target was re-based on the master's state (start, recovery, late steps)."""
        self.meta = {"master_model": ctrl.master["model"], "k_m": ctrl.k_m, "k_f": ctrl.k_f,
                     "axes": list(io.axes), "signs": list(io.signs),
                     "operator": getattr(io.dev, "operator_table", None)}

    # --- the channel-half interface -------------------------------------------------

    def read(self, now_ns: int) -> None:
        io = self.io
        restart = io.read(now_ns)
        late = self.prev_ns is not None and now_ns - self.prev_ns > self.max_step_ns
        self.prev_ns = now_ns
        if io.ok and io.fsens != FSENS_VALID:
            self.sup.device_bad(0, now_ns, "no valid operator force F_h in the sample (the ARC master law needs it)",
                                nonfinite=False)
        if io.ok:
            if not self.started:
                self.started = True
                if self.from_start:
                    self.x0 = list(io.x)
            x0 = self.x0
            self.x = [io.x[0] - x0[0], io.x[1] - x0[1]]
            self.v = io.v
            if restart or late:
                # the target starts from the master's state: the law never sees a jump
                self.target.x = list(self.x)
                self.target.v = list(self.v)
                self.rebased += 1
        else:
            self.x = self.v = [NAN, NAN]

    def compute(self, remote: list, g: float, dt_s: float) -> None:
        io = self.io
        if not io.usable:
            io.set_faulted()
            self.send_ok = False
            return
        theta = remote[0:6]
        x, v, f_h = self.x, self.v, io.f
        tgt, k_m = self.target, self.k_m
        fe = predict_force(theta, tgt.x, tgt.v, k_m)                     # (7.39) on the target state
        self.f_env = fe = [g * fe[0], g * fe[1]]
        self.x_md, self.v_md, a_md = tgt.step(f_h, fe, dt_s)              # (7.40)
        held = io.clamped or io.slew_limited > 0.0        # the device did not apply the last command
        self.u = u = self.law.step(x, v, f_h, self.x_md, self.v_md, a_md, dt_s, adapt=not held)   # (7.42)-(7.46)
        self.f_hat = predict_force(theta, x, v, k_m)
        if not (math.isfinite(u[0]) and math.isfinite(u[1])):
            self.sup.device_bad(0, 0, "the master law gave a non-finite force", nonfinite=True)
            io.set_faulted()
            self.send_ok = False
            return
        io.set_command_axes(u)
        self.sent = [x[0], x[1]]
        self.send_ok = True

    def write(self, now_ns: int) -> None:
        self.io.write(now_ns)

    def record(self, row: list, k: int, remote: list) -> None:
        io, law = self.io, self.law
        th = law.theta
        row[k:k + len(self.columns)] = (
            *self.x, *self.v, *io.f, *self.x_md, *self.v_md, *self.u, *io.applied, *self.f_env, *self.f_hat,
            remote[7], remote[8], remote[9], remote[10], *remote[0:6], remote[6], th[0], th[1], th[2], th[3],
            law.robust_gain, *law.s, io.dev_gain, io.slew_limited, io.fsens)

    def zero(self) -> None:
        self.io.zero()

    def rerun_layout(self) -> RerunLayout:
        """``/master/<group>/<record column>`` (docs/arc_bridge.md "Monitoring"): position (x_md, x_m),
        operator (F_h, where the sensor flag is valid), force (F_e_hat at x_m, F_env driving the
        target, the received F_e), command (u_m, applied), theta_e (received, and the state bits),
        model (theta_m_hat), law (robust gain, s_m), remote (received x_o); the received values
        only once a remote sample exists (before it they are the zeros they start from)."""
        r = "master"
        series, constants = site_series(r, channel_energy=False)   # ARC has no channel power
        rx = {"with_finite": "remote_age_ms"}
        series += _series(r, "position", (*_axes("x_md", "m"), *_axes("x_m", "m")))
        series += _series(r, "operator", _axes("f_h", "n"), valid=("fsens", FSENS_VALID))
        series += _series(r, "force", (*_axes("f_hat", "n"), *_axes("f_env", "n")))
        series += _series(r, "force", _axes("f_recv", "n"), **rx)
        series += _series(r, "command", (*_axes("u_m", "n"), *_axes("cmd", "n")))
        series += _series(r, "theta_e", (*THETA_COLUMNS, "estimator_state"), **rx)
        series += _series(r, "model", ("theta_m0", "theta_m1", "theta_m2", "theta_m3"))
        series += _series(r, "law", ("robust_gain_ns_per_m", *_axes("s_m", "m_s")))
        series += _series(r, "remote", _axes("x_o_recv", "m"), **rx)
        series += _series(r, "safety", ("dev_gain", "slew_limited", "fsens"))
        return RerunLayout(r, series, constants, blueprint=self.rerun_blueprint)

    def rerun_blueprint(self):
        """One tab per site: this master's (:func:`arc_master_tab`) and the slave site's."""
        return two_site_blueprint({"master": arc_master_tab(), "slave": arc_slave_tab()})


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
        self.state = STATE_HOLDING
        self.ok = False
        self.gain = 1.0
        self.started = False
        self.sent = [0.0] * N_SLAVE_VALUES
        self.send_ok = False
        self.power_w = NAN
        self.reading = None
        self.tau = np.zeros((n, 4))
        self.tau_max = 0.0
        self.columns = (
            *_axes("x_recv", "m"), *_axes("x_in", "m"), *_axes("x_od", "m"), *_axes("v_od", "m_s"),
            *_axes("x_o", "m"), *_axes("v_o", "m_s"), *_axes("f_e", "n"), *THETA_COLUMNS, "estimator_state",
            "gamma_max", *_axes("u_s", "n"), "theta_o0", "theta_o1", "theta_o2", "theta_o3",
            "obj_x_m", "obj_y_m", "obj_z_m", "obj_psi_rad", "plant_gain", "tau_max_nm", "internal_force_n",
            "grasp_drift_m", "plant_time_s", *(c for cols in _robot_columns(n).values() for c in cols))
        """Record columns: received master position, the reference input after the hold and
        speed limit, H_r's reference, the object on the task axes (from rest), the measured
        F_e, theta_e_hat and the state bits, lambda_max(Gamma_e), the object law, its
        estimate, the object pose (truth), the plant's fault-ramp gain, the largest torque,
        the internal force, the grasp drift, the simulated time; per robot q, the end
        effector, the platform reference and the grasp force (truth)."""
        self.meta = {**plant.meta(), "k_m": ctrl.k_m}
        self.covariance_bound = ctrl.estimator["covariance_bound"]

    def read(self, now_ns: int) -> None:
        sup = self.sup
        self.ok = False
        try:
            self.reading = self.plant.read()
            self.ok = True
        except DeviceError as exc:
            sup.device_bad(0, now_ns, f"{type(exc).__name__}: {exc}", nonfinite=isinstance(exc, DeviceNonFiniteError))
        if self.ok:
            sup.device_good(0, now_ns)
        self.gain = sup.device_gain(0, now_ns)

    def compute(self, remote: list, g: float, dt_s: float) -> None:
        sup = self.sup
        if not (self.ok and not sup.faulted[0]):
            self.plant.command(self.tau * self.gain)          # ramp the last good torques out
            self.send_ok = False
            return
        # the reference input: frozen while the master position is stale, blended back with the ramp
        xr = remote
        xh = self.x_hold
        if g >= 1.0:
            xh[0], xh[1] = xr[0], xr[1]
            t0, t1 = xr[0], xr[1]
        else:
            t0, t1 = xh[0] + g * (xr[0] - xh[0]), xh[1] + g * (xr[1] - xh[1])
        xi = self.x_in
        lim = self.max_step_m_per_s * dt_s
        d0, d1 = t0 - xi[0], t1 - xi[1]
        dn = math.sqrt(d0 * d0 + d1 * d1)
        limited = dn > lim
        if limited:
            d0, d1 = d0 * lim / dn, d1 * lim / dn
        xi[0] += d0
        xi[1] += d1
        rd = self.reading
        laws = self.laws
        tau = laws.step(rd.q, rd.eta, rd.f_e_n, xi)
        if not math.isfinite(float(np.add.reduce(tau, axis=None))):
            sup.device_bad(0, 0, "the slave laws gave a non-finite torque", nonfinite=True)
            self.plant.command(self.tau * self.gain)
            self.send_ok = False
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

    def record(self, row: list, k: int, remote: list) -> None:
        laws, rd, truth = self.laws, self.reading, self.plant.truth
        f_e = rd.f_e_n if rd is not None else (NAN, NAN)
        th_o = laws.object_arc.theta
        tau = self.tau
        vals = [remote[0], remote[1], *self.x_in, *laws.x_od, *laws.xdot_od, *laws.x_o, *laws.xdot_o, *f_e,
                *laws.theta_e, float(self.state), laws.estimator.covariance_max_eig(), *laws.u_s,
                th_o[0], th_o[1], th_o[2], th_o[3], *truth.object_pose.tolist(), self.gain,
                max(map(abs, tau.ravel().tolist())), self._internal(truth), truth.grasp_drift_max_m,
                self.plant.plant_time_s]
        vals += truth.q.ravel().tolist()
        vals += truth.ee_pos_m.ravel().tolist()
        vals += laws.xp_d.ravel().tolist()
        vals += truth.grasp_force_n.ravel().tolist()
        row[k:k + len(vals)] = vals

    INTERNAL_EVERY = 10
    """The internal force (a least-squares split of the grasp forces, ~25 us, ~100 us in the loop)
    is recorded every this many steps (NaN in between): it is monitoring, and the loop has no time
    for it each period."""

    def _internal(self, truth) -> float:
        self._k_internal = k = (self._k_internal + 1) % self.INTERNAL_EVERY
        return float(np.linalg.norm(truth.internal_force_n)) if k == 0 else NAN

    _k_internal = 4
    """Half a cycle out of phase with the slave laws' inertia estimate (every
    ``m_hat_period_s`` = 10 steps from the first), so the two never load one step:
    the first internal force is recorded at the sixth step."""

    def zero(self) -> None:
        self.plant.command(np.zeros_like(self.tau))

    def rerun_layout(self) -> RerunLayout:
        """``/slave/<group>/<record column>`` (docs/arc_bridge.md "Monitoring"): force (F_e measured),
        theta_e (the estimate; ``theta_e/true/*`` the simulated truth), object (x_o, x_od, and
        ``k_m_x_in*`` / ``k_m_x_recv*``: the reference input and the received position times k_m,
        in object units), estimator (state bits, lambda_max(Gamma_e), ``zeta_M``), law (u_s,
        theta_o_hat, largest torque), grasp (internal force, drift), safety (plant gain); the
        3-D scene below ``/slave/world`` at 25 frames per second."""
        r = "slave"
        series, constants = site_series(r, channel_energy=False)   # ARC has no channel power
        series += _series(r, "force", _axes("f_e", "n"))
        series += _series(r, "theta_e", THETA_COLUMNS)
        constants += [Constant(f"/{r}/theta_e/true/{c}", v) for c, v in zip(THETA_COLUMNS, self.meta["theta_e_true"])]
        series += _series(r, "object", (*_axes("x_o", "m"), *_axes("x_od", "m")))
        series += [Series(f"/{r}/object/k_m_{c}", c, scale=self.k_m) for c in _axes("x_in", "m")]
        series += [Series(f"/{r}/object/k_m_{c}", c, scale=self.k_m, with_finite="remote_age_ms")
                   for c in _axes("x_recv", "m")]
        series += _series(r, "estimator", ("estimator_state", "gamma_max"))
        constants.append(Constant(f"/{r}/estimator/zeta_M", self.covariance_bound))
        series += _series(r, "law", (*_axes("u_s", "n"), "theta_o0", "theta_o1", "theta_o2", "theta_o3", "tau_max_nm"))
        series += _series(r, "grasp", ("internal_force_n", "grasp_drift_m"))
        series += _series(r, "safety", ("plant_gain",))
        return RerunLayout(r, series, constants, blueprint=self.rerun_blueprint,
                           scene=TeamScene(self.n, self.meta["task_axes"], self.meta["link1_length_m"]))

    def rerun_blueprint(self):
        """One tab per site: the master site's (:func:`arc_master_tab`) and this slave's."""
        return two_site_blueprint({"master": arc_master_tab(), "slave": arc_slave_tab()})


def arc_master_tab():
    """The master site's tab: motion and forces, what the slave site sent, the site's views
    (the same on both sites: the slave does not know the master's model)."""
    import rerun.blueprint as rrb

    r = "master"
    model = "planar arm m1, m2 (kg), I1, I2 (kg m^2) / cartesian m1, m2 (kg), g1, g2 (N)"
    motion = rrb.Vertical(
        _per_axis(r, "position", (("x_md", "m"), ("x_m", "m")), "target x_md (7.40) vs master x_m (m)"),
        _per_axis(r, "force", (("f_hat", "n"), ("f_env", "n"), ("f_recv", "n")),
                  "F_e_hat at x_m, F_env driving the target vs received F_e (N)"),
        _view(r, "operator", _axes("f_h", "n"), "operator force F_h (N)"),
        _view(r, "command", (*_axes("u_m", "n"), *_axes("cmd", "n")), "master law u_m and applied command (N)"))
    remote = rrb.Vertical(
        *_theta_views(r, "received theta_e_hat:", truth=False),
        _view(r, "theta_e", ("estimator_state",), "received estimator state bits"),
        _view(r, "model", ("theta_m0", "theta_m1", "theta_m2", "theta_m3"), f"master model theta_m_hat: {model}"),
        rrb.Tabs(_view(r, "law", ("robust_gain_ns_per_m",), "robust gain (N s/m)"),
                 _view(r, "law", _axes("s_m", "m_s"), "master law s_m (m/s)")),
        _view(r, "remote", _axes("x_o_recv", "m"), "received object position x_o (m)"))
    return rrb.Horizontal(motion, remote, rrb.Vertical(*site_views(r, channel_energy=False)),
                          column_shares=[3, 2, 2], name="master site")


def arc_slave_tab():
    """The slave site's tab: the 3-D scene and F_e, the object and the estimator, the laws, the site's views."""
    import rerun.blueprint as rrb

    r = "slave"
    world = rrb.Vertical(rrb.Spatial3DView(origin=f"/{r}/world", name="team, object, grasp and environment forces"),
                         _view(r, "force", _axes("f_e", "n"), "F_e measured (N)"), row_shares=[3, 1])
    estimates = rrb.Vertical(
        _per_axis(r, "object", (("x_o", "m"), ("x_od", "m"), ("k_m_x_in", "m"), ("k_m_x_recv", "m")),
                  "object x_o, x_od = H_r[k_m x_in], k_m x_in, k_m x_recv (m)"),
        *_theta_views(r, "theta_e_hat vs truth:", truth=True),
        _view(r, "estimator", ("estimator_state",),
              "state bits: 1 Gamma_e frozen, 2 forgetting capped, 4 reference held, 8 speed limited"),
        _view(r, "estimator", ("gamma_max", "zeta_M"), "lambda_max(Gamma_e) and its bound zeta_M"))
    laws = rrb.Vertical(
        _view(r, "law", _axes("u_s", "n"), "object law u_s (N)"),
        _view(r, "law", ("tau_max_nm",), "largest |tau| (N m)"),
        rrb.Tabs(_view(r, "law", ("theta_o0", "theta_o1", "theta_o2", "theta_o3"),
                       "object theta_o_hat: m_S0, m_S1 (kg), g_S0, g_S1 (N)"),
                 _view(r, "grasp", ("internal_force_n",), "internal force (N, every 10th step)"),
                 _view(r, "grasp", ("grasp_drift_m",), "grasp drift (m)")),
        *site_views(r, channel_energy=False))
    return rrb.Horizontal(world, estimates, laws, column_shares=[3, 3, 2], name="slave site")


class TeamScene:
    """The slave site's 3-D scene from its record rows (:mod:`~hapbridge.sim_devices.mobile.scene`),
    below ``/slave/world``, at most :attr:`hz` frames per second; drawn by the monitor thread."""

    hz = 25.0
    root = "/slave/world"

    def __init__(self, n_robots: int, task_axes, link1_length_m: float) -> None:
        self.n = n_robots
        self.task_axes = tuple(task_axes)
        self.link1_length_m = float(link1_length_m)
        self._robot = _robot_columns(n_robots)

    def log_static(self, rec) -> None:
        scene.log_static(rec, self.root, self.n)

    def send(self, rec, t_s: np.ndarray, rows: np.ndarray, col: dict[str, int], *, step=None, wall_ns=None) -> None:
        k, n, rc = rows.shape[0], self.n, self._robot

        def take(names, shape):
            return rows[:, [col[c] for c in names]].reshape(shape)

        scene.send_frames(rec, self.root, t_s, q=take(rc["q"], (k, n, 5)), ee_m=take(rc["ee"], (k, n, 3)),
                          object_pose=take(("obj_x_m", "obj_y_m", "obj_z_m", "obj_psi_rad"), (k, 4)),
                          grasp_force_n=take(rc["fgrasp"], (k, n, 3)), f_e_n=take(_axes("f_e", "n"), (k, 2)),
                          task_axes=self.task_axes, link1_length_m=self.link1_length_m, step=step, wall_ns=wall_ns)
