"""Runner for ``kind = "arc"`` scenarios: adaptive robust control of one master and
N mobile-manipulator slaves with environment estimation (thesis chapter 7).

``hapbridge sim scenarios/ch7_smms.toml --out out/ch7`` builds

- the master site: the master device from the registry (``[master]``, the
  2-DOF ``master-arm`` double on a fake clock), the target impedance (7.40)
  and the master ARC law (7.42)-(7.46), the force predictor (7.39);
- the link: the master position forward and ``theta_e_hat`` (and, for
  monitoring, the measured ``F_e``) backward, each through its delay profile
  (``[delay.forward]``, ``[delay.backward]``, :mod:`hapbridge.bridge.delay`);
- the slave site: the constrained simulator of N table-6.1 robots holding one
  object against the environment (7.4), and :class:`~hapbridge.control.arc.team.SlaveTeamARC`;

runs them at ``run.dt_s`` and writes ``summary.json`` (the contract keys of
issue 9 and more), PNG figures mirroring figures 7.2-7.8 and ``run.rrd``
(a blueprint, the scalar series and the 3-D scene). ``--controller
force-feedback`` runs the baseline: the master's target is driven by the
delayed **measured** force instead of the predicted one; it is expected to go
unstable, and the run then stops cleanly and reports ``failed_at_s`` /
``failure``.

Example::

    hapbridge sim scenarios/ch7_smms.toml --out out/ch7 --duration 20
    hapbridge sim scenarios/ch7_smms.toml --out out/ch7_ff --controller force-feedback

Every key is validated (docs/arc.md, the shipped scenarios comment each);
unknown keys and wrong values are :class:`~hapbridge.errors.ConfigError`
(the CLI exits 2). Numbering: ports, robots and axes are numbered from 0 in
every output.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hapbridge.analysis.lags import lead_beyond_delay, measured_lag_ms, operator_frequencies
from hapbridge.bridge.delay import DelayProfile, profile_from_table
from hapbridge.control.arc.estimator import THETA_E_NAMES, environment_force, predict_force
from hapbridge.control.arc.master import MasterARC, TargetImpedance
from hapbridge.control.arc.settings import (
    make_master_law,
    make_target,
    make_team_laws,
    parse_bases,
    parse_estimator,
    parse_gains,
    parse_master,
    parse_slave,
    parse_target,
)
from hapbridge.control.graph import DelayedSignals
from hapbridge.drivers import registry
from hapbridge.errors import ConfigError, DeviceCommandError, DeviceError
from hapbridge.offline import MAX_STEPS
from hapbridge.offline.progress import Progress
from hapbridge.outputs import write_json
from hapbridge.sim_devices.mobile.team_setup import TeamSetup, build_team_sim, parse_team
from hapbridge.validate import Table, check_number, overridden_choice

MODES = ("arc", "force-feedback")
"""``arc``: parameter transmission and force prediction (chapter 7); ``force-feedback``:
the baseline with the delayed measured force fed to the master's target."""


# --- configuration -----------------------------------------------------------


@dataclass
class Bounds:
    """What ``bounded`` means; crossing one ends the run with a ``failure`` (all from the home / rest point)."""

    master_position_max_m: float = 0.05
    object_error_max_m: float = 0.3
    force_max_n: float = 2000.0
    grasp_drift_max_m: float = 0.005


@dataclass
class ArcScenario:
    """A validated chapter-7 scenario (SI units). ``controller`` holds the ``[controller]`` table's
    parameters in the names a site config's ``[controller]`` uses (issue 10)."""

    title: str
    mode: str
    duration_s: float
    dt_s: float
    record_hz: float
    rrd_hz: float
    transient_s: float
    pe_window_s: float
    lag_search_s: float
    substeps: int
    drift_beta: float
    bounds: Bounds
    delay_forward: DelayProfile
    delay_backward: DelayProfile
    k_m: float
    k_f: float
    target: dict
    master: dict
    estimator: dict
    slave: dict
    bases: dict
    master_device: dict
    team: TeamSetup
    """The robots, the object, the environment and the slaves' graph (as an ARC slave site's ``[plant]``)."""
    base_dir: Path | None = None


def parse_scenario(data: dict, overrides: dict | None = None, *, base_dir: Path | None = None) -> ArcScenario:
    """Validate a ``kind = "arc"`` scenario; apply the CLI overrides (``duration_s``, ``controller``).

    Raises
    ------
    ConfigError
        Naming the dotted key, the value and the rule.
    """
    overrides = overrides or {}
    root = Table(data)
    root.string("kind", choices=["arc"])
    root.integer("version", minimum=1, maximum=1)
    title = root.string("title", "")

    run = root.table("run")
    duration = run.number("duration_s", positive=True)
    if overrides.get("duration_s") is not None:
        duration = check_number("--duration", overrides["duration_s"], positive=True)
    dt = run.number("dt_s", 1e-3, positive=True, le=0.005)
    if duration / dt > MAX_STEPS:
        raise ConfigError("run.duration_s", duration, f"gives {duration / dt:.3g} steps; the limit is {MAX_STEPS:g}")
    record_hz = run.number("record_hz", 100.0, positive=True)
    rrd_hz = run.number("rrd_hz", 25.0, positive=True)
    transient = run.number("transient_s", 10.0, nonneg=True)
    pe_window = run.number("pe_window_s", 2.0, positive=True)
    lag_search = run.number("lag_search_s", 2.5, positive=True)
    substeps = run.integer("substeps", 1, minimum=1, maximum=20)
    drift_beta = run.number("drift_beta", 0.3, nonneg=True, le=1.0)
    bt = run.table("bounds", required=False)
    bounds = Bounds(bt.number("master_position_max_m", 0.05, positive=True),
                    bt.number("object_error_max_m", 0.3, positive=True),
                    bt.number("force_max_n", 2000.0, positive=True),
                    bt.number("grasp_drift_max_m", 0.005, positive=True))
    bt.reject_unknown()
    run.reject_unknown()

    dly = root.table("delay")
    forward = profile_from_table(dly.table("forward"), base_dir=base_dir)
    backward = profile_from_table(dly.table("backward"), base_dir=base_dir)
    dly.reject_unknown()

    team = parse_team(root)

    dev = root.table("master")
    dev_type = dev.string("type", "master-arm")
    dev_opts = dev.raw("options", {})
    if not isinstance(dev_opts, dict):
        raise ConfigError("master.options", dev_opts, "must be a table")
    dev.reject_unknown()

    ct = root.table("controller")
    mode = overridden_choice(ct, "mode", "arc", MODES, overrides.get("controller"))
    k_m, k_f = parse_gains(ct)
    target = parse_target(ct)
    master = parse_master(ct)
    estimator = parse_estimator(ct)
    slave = parse_slave(ct, team.n_robots)
    bases = parse_bases(ct, team.n_robots)
    ct.reject_unknown()
    root.reject_unknown()

    sc = ArcScenario(title=title, mode=mode, duration_s=duration, dt_s=dt, record_hz=record_hz, rrd_hz=rrd_hz,
                     transient_s=transient, pe_window_s=pe_window, lag_search_s=lag_search, substeps=substeps,
                     drift_beta=drift_beta, bounds=bounds, delay_forward=forward, delay_backward=backward, k_m=k_m,
                     k_f=k_f, target=target, master=master, estimator=estimator, slave=slave, bases=bases,
                     master_device={"type": dev_type, "options": dev_opts}, team=team, base_dir=base_dir)
    return sc


# --- building the two sites ------------------------------------------------------


def build_master_site(sc: ArcScenario, clock) -> tuple[Any, TargetImpedance, MasterARC]:
    """The master device (from the registry, on ``clock``), the target (7.40) and the master law (7.44)."""
    opts = dict(sc.master_device["options"])
    op = opts.get("operator")
    if isinstance(op, dict) and isinstance(op.get("file"), str) and sc.base_dir is not None \
            and not Path(op["file"]).is_absolute():
        opts["operator"] = {**op, "file": str(sc.base_dir / op["file"])}   # relative to the scenario's folder
    try:
        dev = registry.create(sc.master_device["type"], opts, clock=clock)
    except ConfigError as exc:
        raise ConfigError(exc.key.replace("device", "master.options", 1), exc.value, exc.rule) from None
    if dev.spec.actuated_dof < 2 or dev.spec.sensed_dof < 2 or not dev.spec.has_force_sensor:
        raise ConfigError("master.type", sc.master_device["type"],
                          "the ARC master needs 2 sensed and actuated axes and a measured operator force")
    return dev, make_target(sc.target, sc.k_f), make_master_law(sc.master)


def build_slave_site(sc: ArcScenario):
    """The simulated robots + object + environment, and the slave laws."""
    sim, environment = build_team_sim(sc.team, dt_s=sc.dt_s, substeps=sc.substeps, drift_beta=sc.drift_beta)
    team = make_team_laws(estimator=sc.estimator, slave=sc.slave, bases=sc.bases, k_m=sc.k_m, team=sc.team, dt_s=sc.dt_s)
    return sim, environment, team


# --- the run -----------------------------------------------------------------------

FAST_COLUMNS = ("f_hat_0", "f_hat_1", "f_ref_0", "f_ref_1", "f_e_0", "f_e_1", "f_recv_0", "f_recv_1",
                "phi_v0", "phi_x0", "phi_v1", "phi_x1")
"""Signals kept at every step (for lags and the PE check): predicted force at the master
(N), ``F_e_ref`` of the operator's current motion, the slave's actual ``F_e``, the
measured force as the master would receive it, and the filtered regressor's free entries."""
PHASES = ("master", "kinematics", "estimator", "slave_arc_distribution", "bases", "physics")


@dataclass
class Recording:
    """Decimated series (K samples) of a run."""

    t: list = field(default_factory=list)
    f_h: list = field(default_factory=list)          # (K, 2) operator force, N
    x_m: list = field(default_factory=list)          # (K, 2) master position from home, m
    x_md: list = field(default_factory=list)         # (K, 2) target (7.40)
    u_m: list = field(default_factory=list)          # (K, 2) master actuator force
    f_hat: list = field(default_factory=list)        # (K, 2) force the operator is shown (prediction or delayed F_e)
    f_e: list = field(default_factory=list)          # (K, 2) slave's actual F_e
    f_ref: list = field(default_factory=list)        # (K, 2) F_e_ref
    theta_e: list = field(default_factory=list)      # (K, 6)
    theta_m: list = field(default_factory=list)      # (K, 4)
    theta_o: list = field(default_factory=list)      # (K, 4)
    gamma_max: list = field(default_factory=list)    # (K,) lambda_max(Gamma_e)
    x_o: list = field(default_factory=list)          # (K, 2) object, task axes from rest
    x_od: list = field(default_factory=list)         # (K, 2)
    pose: list = field(default_factory=list)         # (K, 4) object pose (simulator truth)
    q: list = field(default_factory=list)            # (K, N, 5)
    ee: list = field(default_factory=list)           # (K, N, 3)
    xp_d: list = field(default_factory=list)         # (K, N, 2)
    grasp_force: list = field(default_factory=list)  # (K, N, 3) end-effector -> object (measured in the simulator)
    internal: list = field(default_factory=list)     # (K, 3N)
    delay_f: list = field(default_factory=list)      # (K,) forward delay now, s
    delay_b: list = field(default_factory=list)      # (K,)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v, dtype=float) for k, v in self.__dict__.items()}


@dataclass
class RunResult:
    rec: dict
    fast: np.ndarray               # (steps, len(FAST_COLUMNS))
    steps: int
    wall_s: float
    cost_ns: dict
    failed_at_s: float | None
    failure: str | None
    nonfinite_steps: int
    theta_e_within_bounds: bool
    grasp_drift_max_m: float
    master_capped_steps: int
    slave_capped_steps: int
    estimator_capped_steps: int
    estimator_frozen_steps: int
    gamma_max_eig: float
    theta_e_final: list
    theta_m_final: list
    theta_o_final: list
    yaw_error_max_rad: float
    master_stop_hits: int


def _finite(values) -> bool:
    return all(math.isfinite(v) for v in values)


def _bound_failure(b: Bounds, x_m, x_md, object_error_m: float, force_n: float, drift_m: float) -> str | None:
    """The first bound of ``run.bounds`` the step crosses, in words (None: within bounds)."""
    xm, xd = max(abs(x_m[0]), abs(x_m[1])), max(abs(x_md[0]), abs(x_md[1]))
    if xm > b.master_position_max_m:
        return f"master left its workspace bound: |x_m| = {xm:.4g} m > run.bounds.master_position_max_m = " \
               f"{b.master_position_max_m} m"
    if xd > b.master_position_max_m:
        return f"master target left its workspace bound: |x_md| = {xd:.4g} m > run.bounds.master_position_max_m = " \
               f"{b.master_position_max_m} m"
    if object_error_m > b.object_error_max_m:
        return f"object error {object_error_m:.4g} m > run.bounds.object_error_max_m = {b.object_error_max_m} m"
    if force_n > b.force_max_n:
        return f"slave force {force_n:.4g} N > run.bounds.force_max_n = {b.force_max_n} N"
    if drift_m > b.grasp_drift_max_m:
        return f"grasp drift {drift_m:.4g} m > run.bounds.grasp_drift_max_m = {b.grasp_drift_max_m} m"
    return None


def simulate(sc: ArcScenario, *, progress: bool = True) -> RunResult:
    """Run the two sites in lock step on one virtual clock.

    Each period ``t_k``: the master site reads its device, takes the newest
    ``theta_e_hat`` (ARC) or measured force (baseline) that has arrived,
    steps the target (7.40) and the master law (7.44), commands the device and
    sends ``x_m``; the slave site takes the newest ``x_m(t - T_f)``, steps its
    laws on its sensors and the simulator, and sends ``theta_e_hat`` and
    ``F_e`` back. The first failure (a bound of ``run.bounds``, a non-finite
    value, a refused command) ends the run cleanly.
    """
    from hapbridge.sim_devices.clock import FakeClock

    dt = sc.dt_s
    steps = max(1, int(round(sc.duration_s / dt)))
    clock = FakeClock()
    dev, target, master = build_master_site(sc, clock)
    sim, environment, team = build_slave_site(sc)
    theta_true = sc.team.theta_e_true()
    k_m = sc.k_m
    arc_mode = sc.mode == "arc"
    grid = np.arange(steps + 1) * dt
    t_f_all = sc.delay_forward.values(grid).tolist()
    t_b_all = sc.delay_backward.values(grid).tolist()
    x_bus = DelayedSignals(1, 2, dt, max(t_f_all) + dt)
    back_bus = DelayedSignals(1, 8, dt, max(t_b_all) + dt)         # theta_e_hat (6) and F_e (2)
    lo_e, hi_e = sc.estimator["theta_min"], sc.estimator["theta_max"]
    b = sc.bounds
    rec_every = max(1, int(round(1.0 / (sc.record_hz * dt))))
    rec = Recording()
    fast: list[tuple] = []
    cost = dict.fromkeys(PHASES, 0)
    failed_at = failure = None
    nonfinite = 0
    within = True
    drift_max = 0.0
    yaw_max = 0.0
    yaw0 = float(sc.team.object_pose0[3])
    ns = time.perf_counter_ns
    bar = Progress(f"arc {sc.mode}", steps) if progress else None
    dev.open()
    dev.activate()
    back_bus.push([[*team.theta_e, 0.0, 0.0]])
    out = sim.output()
    k = 0
    wall0 = time.perf_counter()
    try:
        for k in range(steps):
            t = k * dt
            c0 = ns()
            # --- master site ------------------------------------------------------------
            sample = dev.read()
            x_m = sample.position_m.tolist()
            v_m = sample.velocity_m_s.tolist()
            f_h = sample.force_n.tolist()
            recv = back_bus.read(0, max(t_b_all[k] - dt, 0.0)).tolist()     # newest that has arrived by t
            theta_recv, f_recv = recv[:6], recv[6:]
            if arc_mode:
                env_target = predict_force(theta_recv, target.x, target.v, k_m)      # (7.40) with (7.39)
            else:
                env_target = f_recv                                                   # delayed measured force
            x_md, v_md, a_md = target.step(f_h, env_target, dt)
            u = master.step(x_m, v_m, f_h, x_md, v_md, a_md, dt)
            shown = predict_force(theta_recv, x_m, v_m, k_m) if arc_mode else f_recv
            if not (math.isfinite(u[0]) and math.isfinite(u[1])):
                nonfinite += 1
                failure, failed_at = f"master law gave a non-finite force at t = {t:.3f} s", t
                break
            dev.command_force(u)
            x_bus.push([x_m])
            c1 = ns()
            # --- slave site ---------------------------------------------------------------
            x_recv = x_bus.read(0, t_f_all[k]).tolist()
            f_e = environment.contact_force(out.object_pose, out.object_twist)   # contact force sensor (assumption 5)
            team.sense(out.q, out.eta)
            c2 = ns()
            theta_e = team.estimate(f_e)
            c3 = ns()
            team.object_wrench(x_recv, f_e)
            c4 = ns()
            team.bases()
            tau = team.torques()
            c5 = ns()
            if not math.isfinite(float(np.add.reduce(tau, axis=None))):
                nonfinite += 1
                failure, failed_at = f"slave laws gave a non-finite torque at t = {t:.3f} s", t
                break
            out = sim.step(tau)
            c6 = ns()
            back_bus.push([[*theta_e, *f_e]])
            clock.advance(dt)
            cost["master"] += c1 - c0
            cost["kinematics"] += c2 - c1
            cost["estimator"] += c3 - c2
            cost["slave_arc_distribution"] += c4 - c3
            cost["bases"] += c5 - c4
            cost["physics"] += c6 - c5
            # --- checks and records ---------------------------------------------------------
            if within:
                for lo, v, hi in zip(lo_e, theta_e, hi_e):
                    if not lo <= v <= hi:
                        within = False
            f_ref = environment_force(theta_true, (k_m * x_m[0], k_m * x_m[1]), (k_m * v_m[0], k_m * v_m[1]))
            (pv0, px0, _), (pv1, px1, _) = team.estimator.regressor_f
            fast.append((*shown, *f_ref, *f_e, *f_recv, pv0, px0, pv1, px1))
            drift = out.grasp_drift_max_m
            drift_max = drift if drift > drift_max else drift_max
            yaw = abs(out.object_pose[3] - yaw0)
            yaw_max = yaw if yaw > yaw_max else yaw_max
            xo, xod, w = team.x_o, team.x_od, team.wrench
            e_o = math.hypot(xo[0] - xod[0], xo[1] - xod[1])
            worst_f = max(abs(w[0]), abs(w[1]), abs(w[2]), abs(w[3]))
            record = k % rec_every == 0
            if record:
                worst_f = max(worst_f, float(np.abs(team.ee_forces).max()))
            if not (math.isfinite(e_o) and math.isfinite(worst_f) and math.isfinite(drift)):
                nonfinite += 1
                failure = "non-finite state"
            elif (abs(x_m[0]) > b.master_position_max_m or abs(x_m[1]) > b.master_position_max_m
                  or abs(x_md[0]) > b.master_position_max_m or abs(x_md[1]) > b.master_position_max_m
                  or e_o > b.object_error_max_m or worst_f > b.force_max_n or drift > b.grasp_drift_max_m):
                failure = _bound_failure(b, x_m, x_md, e_o, worst_f, drift)
            if failure is not None:
                failure = f"{failure} at t = {t + dt:.3f} s"
                failed_at = t + dt
            if record or failure is not None:
                rec.t.append(t)
                rec.f_h.append(f_h)
                rec.x_m.append(x_m)
                rec.x_md.append(x_md)
                rec.u_m.append(u)
                rec.f_hat.append(shown)
                rec.f_e.append(f_e)
                rec.f_ref.append(f_ref)
                rec.theta_e.append(list(theta_e))
                rec.theta_m.append(master.theta)
                rec.theta_o.append(team.object_arc.theta)
                rec.gamma_max.append(team.estimator.covariance_max_eig())
                rec.x_o.append(xo)
                rec.x_od.append(xod)
                rec.pose.append(out.object_pose.tolist())
                rec.q.append(out.q.tolist())
                rec.ee.append(out.ee_pos_m.tolist())
                rec.xp_d.append(team.xp_d.tolist())
                rec.grasp_force.append(out.grasp_force_n.tolist())
                rec.internal.append(out.internal_force_n.tolist())
                rec.delay_f.append(t_f_all[k])
                rec.delay_b.append(t_b_all[k])
            if failure is not None:
                break
            if bar is not None:
                bar.update(k + 1)
    except (DeviceError, DeviceCommandError, np.linalg.LinAlgError, ValueError, ZeroDivisionError) as exc:
        failure, failed_at = f"{type(exc).__name__} at t = {k * dt:.3f} s: {exc}", k * dt
        nonfinite += int(isinstance(exc, (np.linalg.LinAlgError, ZeroDivisionError)))
    finally:
        dev.close()
    wall = time.perf_counter() - wall0
    if bar is not None:
        bar.close()
    done = k + 1 if failure is None or failed_at > k * dt else k     # steps whose results exist
    return RunResult(
        rec=rec.arrays(), fast=np.array(fast, dtype=float).reshape(-1, len(FAST_COLUMNS))[:max(done, 0)], steps=done, wall_s=wall, cost_ns=cost,
        failed_at_s=None if failed_at is None else round(failed_at, 9), failure=failure, nonfinite_steps=nonfinite,
        theta_e_within_bounds=within, grasp_drift_max_m=drift_max, master_capped_steps=master.capped_steps,
        slave_capped_steps=team.object_arc.capped_steps,
        estimator_capped_steps=team.estimator.forgetting_capped_steps,
        estimator_frozen_steps=team.estimator.frozen_steps, gamma_max_eig=team.estimator.covariance_max_eig(),
        theta_e_final=list(team.theta_e), theta_m_final=list(master.theta), theta_o_final=list(team.object_arc.theta),
        yaw_error_max_rad=yaw_max, master_stop_hits=getattr(dev, "stop_hits", 0))


# --- summary -------------------------------------------------------------------------


def _rms(x: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else None


def _pe_min_eig(phi: np.ndarray, dt_s: float, window_s: float) -> float | None:
    """Smallest eigenvalue over sliding windows of ``(1/T_w) int phi_f phi_f^T`` (7.38), per axis block
    of the estimated (free) parameters ``[x_dot_f, x_f]`` (units m^2/s^2 and m^2 mixed)."""
    w = int(round(window_s / dt_s))
    if phi.shape[0] < w or w < 2:
        return None
    worst = math.inf
    for a in range(2):
        v, x = phi[:, 2 * a], phi[:, 2 * a + 1]
        prods = np.column_stack((v * v, v * x, x * x))
        cs = np.vstack((np.zeros(3), np.cumsum(prods, axis=0)))
        stride = max(1, w // 10)
        sums = (cs[w::stride] - cs[:-w:stride]) / w                    # window means
        p, r, s = sums[:, 0], sums[:, 1], sums[:, 2]
        lam = 0.5 * (p + s) - np.sqrt(0.25 * (p - s) ** 2 + r * r)     # smaller eigenvalue of [[p, r], [r, s]]
        worst = min(worst, float(lam.min()))
    return worst


def summarize(sc: ArcScenario, res: RunResult) -> dict:
    """The summary keys of issue 9 (and more). Errors, lags and the PE check use the
    samples after ``run.transient_s``; they are ``null`` when the run ended before."""
    r = res.rec
    t = r["t"]
    dt = sc.dt_s
    fast = res.fast
    n = sc.team.n_robots
    t_fast = np.arange(fast.shape[0]) * dt
    after_f = t_fast >= sc.transient_s
    after = t >= sc.transient_s if t.size else np.zeros(0, dtype=bool)
    theta_true = sc.team.theta_e_true()
    f_hat, f_ref, f_e, f_recv = fast[:, 0:2], fast[:, 2:4], fast[:, 4:6], fast[:, 6:8]

    periodic = _operator_frequencies(sc)
    notes = {}

    def lag_ms(name, x, y):
        lag, note = measured_lag_ms(x[after_f], y[after_f], dt, sc.lag_search_s, periodic, after="run.transient_s")
        if note is not None:
            notes[name] = note
        return lag

    pred_err = np.linalg.norm(f_hat[after_f] - f_ref[after_f], axis=1)
    master_err = np.linalg.norm(r["x_m"] - r["x_md"], axis=1) if t.size else np.zeros(0)
    obj_err = np.linalg.norm(r["x_o"] - r["x_od"], axis=1) if t.size else np.zeros(0)
    internal = np.linalg.norm(r["internal"], axis=1) if t.size else np.zeros(0)
    plat_err = np.linalg.norm(r["q"][:, :, 0:2] - r["xp_d"], axis=2) if t.size else np.zeros((0, n))
    tf = sc.delay_forward.values(t_fast) if t_fast.size else np.zeros(0)
    tb = sc.delay_backward.values(t_fast) if t_fast.size else np.zeros(0)
    series = [r[k] for k in ("x_m", "x_md", "u_m", "f_hat", "f_e", "theta_e", "theta_m", "theta_o", "x_o", "q",
                             "grasp_force")]
    finite = all(bool(np.isfinite(s).all()) for s in series) and bool(np.isfinite(fast).all())
    sim_time = res.steps * dt
    steps = max(res.steps, 1)
    theta_final = res.theta_e_final
    summary = {
        "scenario": sc.title,
        "controller": sc.mode,
        "duration_s": round(sim_time, 9),
        "dt_s": dt,
        "n_robots": n,
        "delay_s": float(np.mean(tf)) if tf.size else None,
        "delay_backward_s": float(np.mean(tb)) if tb.size else None,
        "delay_profile": {"forward": sc.delay_forward.describe(), "backward": sc.delay_backward.describe()},
        "graph_delay_s": sc.team.graph.max_delay_s(),
        "failed_at_s": res.failed_at_s,
        "failure": res.failure,
        "theta_e_names": list(THETA_E_NAMES),
        "theta_e_true": theta_true,
        "theta_e_initial": sc.estimator["theta_initial"],
        "theta_e_final": theta_final,
        "theta_e_error_final": [abs(a - b) for a, b in zip(theta_final, theta_true)],
        "theta_e_within_bounds": res.theta_e_within_bounds,
        "force_prediction_rms_n": _rms(pred_err),
        "force_prediction_lag_ms": lag_ms("force_prediction_lag_ms", f_ref, f_hat),
        "force_prediction_lead_ms": lag_ms("force_prediction_lead_ms", f_hat, f_e),
        "raw_force_lag_ms": lag_ms("raw_force_lag_ms", f_ref, f_recv),
        **lead_beyond_delay(f_hat, f_e, t_fast, tf, after_f, dt),
        "master_error_rms_m": _rms(master_err[after]) if after.any() else None,
        "object_error_rms_m": _rms(obj_err[after]) if after.any() else None,
        "internal_force_rms_n": _rms(internal[after]) if after.any() else None,
        "platform_error_rms_m": [_rms(plat_err[after, i]) for i in range(n)] if after.any() else None,
        "platform_error_max_m": plat_err.max(axis=0).tolist() if t.size else None,
        "pe_min_eig": _pe_min_eig(fast[after_f, 8:12], dt, sc.pe_window_s),
        "bounded": res.failure is None and finite,
        "nonfinite_steps": res.nonfinite_steps,
        "grasp_drift_max_m": res.grasp_drift_max_m,
        "object_yaw_error_max_rad": res.yaw_error_max_rad,
        "theta_m_true": list(_master_truth(sc)),
        "theta_m_final": res.theta_m_final,
        "theta_o_final": res.theta_o_final,
        "estimator_covariance_max_eig": res.gamma_max_eig,
        "estimator_forgetting_capped_steps": res.estimator_capped_steps,
        "estimator_frozen_steps": res.estimator_frozen_steps,
        "master_robust_capped_steps": res.master_capped_steps,
        "slave_robust_capped_steps": res.slave_capped_steps,
        "master_end_stop_steps": res.master_stop_hits,
        "object_error_max_m": float(obj_err[after].max()) if after.any() else None,
        "master_error_max_m": float(master_err[after].max()) if after.any() else None,
        "wall_time_s": res.wall_s,
        "realtime_factor": sim_time / res.wall_s if res.wall_s > 0 else None,
        "cost_per_step_us": {f"{k}_us": v / 1e3 / steps for k, v in res.cost_ns.items()},
        "lag_notes": notes,
        "metrics_after_s": sc.transient_s,
        "bounds": sc.bounds.__dict__,
    }
    return summary


def _operator_frequencies(sc: ArcScenario) -> list[float]:
    """The angular frequencies (rad/s) of the master operator's periodic input (a ``sines`` operator,
    the default being section 7.3's), projected out before lags are read."""
    op = sc.master_device["options"].get("operator")
    return [math.pi] if op is None else operator_frequencies(op)


def _master_truth(sc: ArcScenario) -> tuple[float, ...]:
    """``theta_m = [m1, m2, I1, I2]`` of the simulated master arm (its options or their defaults)."""
    o = sc.master_device["options"]
    m = o.get("link_masses_kg", (1.0, 1.0))
    i = o.get("link_inertias_kgm2", (0.2, 0.2))
    return (float(m[0]), float(m[1]), float(i[0]), float(i[1]))


def run_scenario(data: dict, *, source=None, out_dir, overrides=None) -> dict:
    """Validate, simulate, summarise and write the outputs of one chapter-7 scenario.

    Parameters
    ----------
    data : dict
        The parsed TOML.
    source : path, optional
        Where it came from (recorded in the summary; trace files are relative to it).
    out_dir : path
        Output folder (created).
    overrides : dict
        ``duration_s``, ``controller`` (a mode name), ``figures`` (bool), ``rrd`` (bool).

    Returns
    -------
    dict
        The summary (also written to ``out_dir/summary.json``).
    """
    from hapbridge.offline import arc_outputs

    overrides = overrides or {}
    base_dir = Path(source).resolve().parent if source is not None else None
    sc = parse_scenario(data, overrides, base_dir=base_dir)
    build_master_site(sc, None)[0].close()  # the master device's options checked before anything is created
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    res = simulate(sc, progress=True)
    summary = summarize(sc, res)
    summary["source"] = str(source) if source is not None else None
    files = []
    if overrides.get("figures", True) and res.rec["t"].size > 1:
        files += arc_outputs.figures(sc, res, out_dir)
    if overrides.get("rrd", True) and res.rec["t"].size > 1:
        arc_outputs.save_rrd(sc, res, out_dir / "run.rrd")
        files.append("run.rrd")
    summary["files"] = files
    write_json(out_dir / "summary.json", summary)
    return summary
