"""Runner for ``kind = "arc"`` scenarios: adaptive robust control of one master and
N mobile-manipulator slaves with environment estimation (thesis chapter 7).

``hapbridge sim scenarios/ch7_smms.toml --out out/ch7`` turns the scenario into
the two site configs a pair of daemons would run (:func:`site_configs`) and
steps those two sites -- the daemon's own :class:`~hapbridge.bridge.runtime.site.Site`
objects with their ARC halves (:mod:`hapbridge.bridge.runtime.arc`), safety
supervisors and receivers -- in lock-step on a fake clock
(:mod:`hapbridge.bridge.runtime.lockstep`):

- the master site: the master device from the registry (``[master]``, the
  2-DOF ``master-arm`` double), the target impedance (7.40), the master ARC
  law (7.42)-(7.46) and the force predictor (7.39);
- the link: the master position forward and ``theta_e_hat`` (and, for
  monitoring, the measured ``F_e``) backward, each released at the receiver
  one delay of its profile after it was sent (``[delay.forward]``,
  ``[delay.backward]``, :mod:`hapbridge.bridge.delay`);
- the slave site: the constrained simulator of N table-6.1 robots holding one
  object against the environment (7.4), and
  :class:`~hapbridge.control.arc.team.SlaveTeamARC`.

Nothing of the laws or of the step lives here; this module adds the scenario
format, the end conditions, the summary and the outputs, read from the two
sites' records: ``summary.json`` (the contract keys and more), PNG figures
mirroring figures 7.2-7.8, ``run.rrd`` (a blueprint, the scalar series and the
3-D scene) and the two site configs (``master.toml``, ``slave.toml``).
``--controller force-feedback`` runs the baseline: the master's target is
driven by the delayed **measured** force instead of the predicted one; it is
expected to go unstable, and the run then stops cleanly and reports
``failed_at_s`` / ``failure``.

What the sites do that a bare law would not (docs/arc_bridge.md): the
predicted force ramps in over ``safety.ramp_ms`` once the first estimate
arrives (before it the target moves on the operator's force alone), the
slave's reference input is held until the first master position arrives and
moves at most ``safety.max_reference_speed_m_s``, the target is re-based on
the master's state at start, and the master law holds its adaptation while
the device's force limit cuts its command.

Example::

    hapbridge sim scenarios/ch7_smms.toml --out out/ch7 --duration 20
    hapbridge sim scenarios/ch7_smms.toml --out out/ch7_ff --controller force-feedback

Every key is validated (docs/arc.md, the shipped scenarios comment each);
unknown keys and wrong values are :class:`~hapbridge.errors.ConfigError`
(the CLI exits 2). Numbering: ports, robots and axes are numbered from 0 in
every output.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hapbridge.analysis.lags import lead_beyond_delay, measured_lag_ms, operator_frequencies
from hapbridge.bridge.config import PlantConfig
from hapbridge.bridge.delay import DelayProfile, profile_from_table
from hapbridge.bridge.runtime.lockstep import Lockstep
from hapbridge.bridge.runtime.recorder import axes, robot_columns
from hapbridge.control.arc import settings
from hapbridge.control.arc.estimator import THETA_E_COLUMNS, THETA_E_NAMES
from hapbridge.control.arc.settings import (
    parse_bases,
    parse_estimator,
    parse_gains,
    parse_master,
    parse_slave,
    parse_target,
)
from hapbridge.drivers import registry
from hapbridge.errors import ConfigError
from hapbridge.offline import MAX_STEPS
from hapbridge.offline.progress import Progress
from hapbridge.offline.recording import write_site_configs
from hapbridge.outputs import write_json
from hapbridge.sim_devices.mobile.team_setup import TeamSetup, parse_team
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
    """A validated chapter-7 scenario (SI units): the ``[controller]`` tables read as a site
    config's ``[controller]`` reads them (the same names, :mod:`hapbridge.control.arc.settings`)."""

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
    raw: dict = field(default_factory=dict)
    """The scenario's ``[delay]``, ``[controller]`` and team tables as written (files made absolute):
    what :func:`site_configs` puts in the two site configs."""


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
    substeps = run.integer("substeps", PlantConfig.substeps, minimum=1, maximum=20)
    drift_beta = run.number("drift_beta", PlantConfig.drift_beta, nonneg=True, le=1.0)
    bt = run.table("bounds", required=False)
    bounds = Bounds(**{f.name: bt.number(f.name, f.default, positive=True) for f in dataclasses.fields(Bounds)})
    bt.reject_unknown()
    run.reject_unknown()

    dly = root.table("delay")
    forward = profile_from_table(dly.table("forward"), base_dir=base_dir)
    backward = profile_from_table(dly.table("backward"), base_dir=base_dir)
    dly.reject_unknown()
    raw = _resolved({k: data[k] for k in ("delay", "controller", *TEAM_TABLES) if k in data}, base_dir)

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
                     master_device={"type": dev_type, "options": _resolved(dev_opts, base_dir)}, team=team,
                     base_dir=base_dir, raw=raw)
    _check_master_device(sc)
    return sc


# --- the two sites the runner steps ------------------------------------------------

NO_LIMIT = 1e12
"""The runner's device, position, velocity and remote limits (N, N per period, m, m/s): the
thesis' simulation has none, so none acts (the master device keeps its own force limit,
``[master.options] max_force_n``, as the double does). The rest of ``[safety]`` (watchdog,
ramps, recovery, the reference speed limit) is the site config's default, as a daemon runs it."""
TEAM_TABLES = ("model", "robots", "object", "environment", "graph")
"""The scenario's tables of the simulated team: the slave site's ``[plant]`` holds them."""


def _resolved(table, base_dir: Path | None):
    """A copy of a table whose ``file`` entries (at any depth) are absolute paths."""
    if isinstance(table, list):
        return [_resolved(v, base_dir) for v in table]
    if not isinstance(table, dict):
        return table
    out = {}
    for k, v in table.items():
        if k == "file" and isinstance(v, str) and base_dir is not None and not Path(v).is_absolute():
            v = str((base_dir / v).resolve())
        out[k] = _resolved(v, base_dir)
    return out


def _check_master_device(sc: ArcScenario) -> None:
    """The master device builds from ``[master]`` (its option errors name ``master.options``) and
    has what the ARC master needs."""
    try:
        dev = registry.create(sc.master_device["type"], sc.master_device["options"])
    except ConfigError as exc:
        raise ConfigError(exc.key.replace("device", "master.options", 1), exc.value, exc.rule) from None
    if dev.spec.actuated_dof < 2 or dev.spec.sensed_dof < 2 or not dev.spec.has_force_sensor:
        raise ConfigError("master.type", sc.master_device["type"],
                          "the ARC master needs 2 sensed and actuated axes and a measured operator force")


def site_configs(sc: ArcScenario, *, session: int = 3007) -> tuple[dict, dict]:
    """The two site configs (TOML tables, ``version = 1``) of a chapter-7 scenario: the master
    site on the scenario's ``[master]`` device (axes 0 and 1) with ``[controller.target]`` and
    ``[controller.master]``, the slave site on the scenario's team (``[plant]``) with the
    estimator, object and base laws; the scenario's ``[delay.forward]`` at the slave and
    ``[delay.backward]`` at the master, no limits (:data:`NO_LIMIT`), rerun off, and a TCP link on
    127.0.0.1:7460 (what two daemons would use; the runner joins them in-process).

    Returns
    -------
    master, slave : dict
        Valid input of :func:`~hapbridge.bridge.config.parse_site_config`.
    """
    raw = sc.raw
    ctrl = raw["controller"]
    common = {k: ctrl[k] for k in ("k_m", "k_f") if k in ctrl}
    safety = {"max_velocity_m_s": NO_LIMIT, "max_position_m": NO_LIMIT, "max_remote_abs": NO_LIMIT}
    loop = {"rate_hz": 1.0 / sc.dt_s, "priority": 0}
    device = {"name": "master", "type": sc.master_device["type"], "axes": [0, 1], "signs": [1.0, 1.0],
              "max_force_n": NO_LIMIT, "max_force_step_n": NO_LIMIT, "options": sc.master_device["options"]}
    master = {"version": 1, "role": "master", "session": session, "loop": loop,
              "controller": {"mode": sc.mode, **common, **{t: ctrl[t] for t in settings.MASTER_TABLES if t in ctrl}},
              "devices": [device], "link": {"kind": "tcp", "listen": "127.0.0.1:7460"},
              "delay": {"backward": raw["delay"]["backward"]}, "safety": dict(safety), "monitor": {"rerun": "off"}}
    plant = {"kind": "mobile-team", "substeps": sc.substeps, "drift_beta": sc.drift_beta,
             **{t: raw[t] for t in TEAM_TABLES if t in raw}}
    slave = {"version": 1, "role": "slave", "session": session, "loop": loop,
             "controller": {"mode": sc.mode, **({"k_m": ctrl["k_m"]} if "k_m" in ctrl else {}),
                            **{t: ctrl[t] for t in settings.SLAVE_TABLES if t in ctrl}},
             "plant": plant, "link": {"kind": "tcp", "connect": "127.0.0.1:7460"},
             "delay": {"forward": raw["delay"]["forward"]}, "safety": dict(safety), "monitor": {"rerun": "off"}}
    return master, slave


# --- the run -----------------------------------------------------------------------

FAST_COLUMNS = ("f_hat_0", "f_hat_1", "f_ref_0", "f_ref_1", "f_e_0", "f_e_1", "f_recv_0", "f_recv_1",
                "phi_v0", "phi_x0", "phi_v1", "phi_x1")
"""Signals kept at every step (for lags and the PE check): the force shown at the master (the
prediction, or the received force in the baseline, N), ``F_e_ref`` of the operator's current
motion, the slave's actual ``F_e``, the measured force as the master received it, and the
estimator's filtered regressor's free entries."""
REC_MASTER = {"f_h": axes("f_h", "n"), "x_m": axes("x_m", "m"), "x_md": axes("x_md", "m"), "u_m": axes("u_m", "n"),
              "theta_m": ("theta_m0", "theta_m1", "theta_m2", "theta_m3")}
REC_SLAVE = {"f_e": axes("f_e", "n"), "theta_e": THETA_E_COLUMNS, "theta_o": ("theta_o0", "theta_o1", "theta_o2",
             "theta_o3"), "gamma_max": ("gamma_max",), "x_o": axes("x_o", "m"), "x_od": axes("x_od", "m"),
             "pose": ("obj_x_m", "obj_y_m", "obj_z_m", "obj_psi_rad")}
"""Decimated series -> the site's record columns."""


@dataclass
class RunResult:
    rec: dict
    """Decimated series (``run.record_hz``; K samples): ``t``, ``f_h``, ``x_m``, ``x_md``, ``u_m``,
    ``f_hat``, ``f_e``, ``f_ref``, ``theta_e``, ``theta_m``, ``theta_o``, ``gamma_max``, ``x_o``,
    ``x_od``, ``pose``, ``q`` (K, N, 5), ``ee``, ``xp_d``, ``grasp_force``, ``delay_f``, ``delay_b``."""
    fast: np.ndarray               # (steps, len(FAST_COLUMNS))
    internal_t: np.ndarray
    """Times (s) of the internal-force samples (the slave site records it every 10th step)."""
    internal_n: np.ndarray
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


class _Watch:
    """The run's end conditions, checked after every step from the two sites' last record rows
    and their supervisors: a fault of either site (a device or the plant failed, a law gave a
    non-finite output), a non-finite state, a bound of ``run.bounds`` crossed."""

    def __init__(self, sc: ArcScenario, pair: Lockstep) -> None:
        self.sc, self.pair = sc, pair
        cm = {c: i for i, c in enumerate(pair.master.columns)}
        cs = {c: i for i, c in enumerate(pair.slave.columns)}
        self.km = [cm[c] for c in (*axes("x_m", "m"), *axes("x_md", "m"))]
        self.ks = [cs[c] for c in (*axes("x_o", "m"), *axes("x_od", "m"), "f_cmd_max_n", "grasp_drift_m")]
        self.failure: str | None = None
        self.failed_at_s: float | None = None

    def __call__(self, k: int) -> bool:
        pair, b, t = self.pair, self.sc.bounds, k * self.sc.dt_s
        for site in (pair.master, pair.slave):
            if site.sup.device_faults:
                kind, detail = next((kd, d) for _, kd, d in site.sup.events
                                    if kd in ("device_fault", "nonfinite_input", "nonfinite_command"))
                self.failure, self.failed_at_s = f"{site.role} site {kind}: {detail} at t = {t:.3f} s", t
                return True
        xm0, xm1, xd0, xd1 = (pair.master.row[i] for i in self.km)
        xo0, xo1, xod0, xod1, force, drift = (pair.slave.row[i] for i in self.ks)
        e_o = math.hypot(xo0 - xod0, xo1 - xod1)
        if not all(map(math.isfinite, (xm0, xm1, xd0, xd1, e_o, force, drift))):
            failure = "non-finite state"
        else:
            failure = _bound_failure(b, (xm0, xm1), (xd0, xd1), e_o, force, drift)
        if failure is None:
            return False
        self.failure, self.failed_at_s = f"{failure} at t = {t + self.sc.dt_s:.3f} s", round(t + self.sc.dt_s, 9)
        return True


def simulate(sc: ArcScenario, *, progress: bool = True) -> RunResult:
    """Run the scenario's two sites (:func:`site_configs`) in lock-step on one virtual clock
    (:class:`~hapbridge.bridge.runtime.lockstep.Lockstep`: the daemon's sites and halves,
    :mod:`hapbridge.bridge.runtime.arc`) and read the results from their records. The first
    failure (a fault of either site, a non-finite state, a bound of ``run.bounds``) ends the run
    cleanly, after the step that showed it."""
    steps = max(1, int(round(sc.duration_s / sc.dt_s)))
    pair = Lockstep.from_configs(*site_configs(sc))
    watch = _Watch(sc, pair)
    bar = Progress(f"arc {sc.mode}", steps) if progress else None
    try:
        run = pair.run(steps, stop=watch, progress=None if bar is None else bar.update)
    finally:
        for dev in pair.master.devices:
            dev.close()
    if bar is not None:
        bar.update(steps)
        bar.close()
    return _result(sc, pair, run, watch)


def _result(sc: ArcScenario, pair: Lockstep, run: dict, watch: _Watch) -> RunResult:
    """The run's results from the two sites' records and their laws' counters."""
    dm = np.concatenate(run["master"])
    ds = np.concatenate(run["slave"])
    cm = {c: i for i, c in enumerate(pair.master.columns)}
    cs = {c: i for i, c in enumerate(pair.slave.columns)}
    mh, sh = pair.master.half, pair.slave.half
    laws, n, dt = sh.laws, sc.team.n_robots, sc.dt_s

    def m(*names):
        return dm[:, [cm[c] for c in names]]

    def s(*names):
        return ds[:, [cs[c] for c in names]]

    x_m, v_m = m(*axes("x_m", "m")), m(*axes("v_m", "m_s"))
    theta_true = np.asarray(sc.team.theta_e_true())
    f_ref = theta_true[0:2] * sc.k_m * v_m + theta_true[2:4] * sc.k_m * x_m + theta_true[4:6]   # (7.4) at k_m x_m
    shown = m(*axes("f_recv" if sc.mode == "force-feedback" else "f_hat", "n"))
    fast = np.column_stack((shown, f_ref, s(*axes("f_e", "n")), m(*axes("f_recv", "n")),
                            s("phi_v0_m_s", "phi_x0_m", "phi_v1_m_s", "phi_x1_m")))
    steps = run["steps"]
    every = max(1, int(round(1.0 / (sc.record_hz * dt))))
    keep = np.arange(0, steps, every)
    if watch.failure is not None and keep[-1] != steps - 1:
        keep = np.append(keep, steps - 1)
    t = keep * dt
    rc = robot_columns(n)
    rec = {"t": t, "f_hat": shown[keep], "f_ref": f_ref[keep], "delay_f": sc.delay_forward.values(t),
           "delay_b": sc.delay_backward.values(t),
           "q": s(*rc["q"])[keep].reshape(-1, n, 5), "ee": s(*rc["ee"])[keep].reshape(-1, n, 3),
           "xp_d": s(*rc["xpd"])[keep].reshape(-1, n, 2), "grasp_force": s(*rc["fgrasp"])[keep].reshape(-1, n, 3)}
    rec.update({k: m(*cols)[keep] for k, cols in REC_MASTER.items()})
    rec.update({k: s(*cols)[keep] for k, cols in REC_SLAVE.items()})
    rec["gamma_max"] = rec["gamma_max"][:, 0]
    internal = ds[:, cs["internal_force_n"]]
    has = np.flatnonzero(np.isfinite(internal))
    lo_e, hi_e = np.asarray(sc.estimator["theta_min"]), np.asarray(sc.estimator["theta_max"])
    th = s(*THETA_E_COLUMNS)
    yaw0 = float(sc.team.object_pose0[3])
    sim_ns = sum(getattr(sh.plant.sim, "timing_ns", {}).values())
    return RunResult(
        rec=rec, fast=fast, internal_t=has * dt, internal_n=internal[has], steps=steps, wall_s=run["wall_time_s"],
        cost_ns={"master_site": pair.site_ns[0], "slave_site": pair.site_ns[1], "physics": sim_ns},
        failed_at_s=watch.failed_at_s, failure=watch.failure,
        nonfinite_steps=sum(x.sup.nonfinite_commands + x.sup.nonfinite_inputs for x in (pair.master, pair.slave)),
        theta_e_within_bounds=bool(((th >= lo_e) & (th <= hi_e)).all()),
        grasp_drift_max_m=float(np.max(ds[:, cs["grasp_drift_m"]], initial=0.0)),
        master_capped_steps=mh.law.capped_steps, slave_capped_steps=laws.object_arc.capped_steps,
        estimator_capped_steps=laws.estimator.forgetting_capped_steps, estimator_frozen_steps=laws.estimator.frozen_steps,
        gamma_max_eig=laws.estimator.covariance_max_eig(), theta_e_final=list(laws.theta_e),
        theta_m_final=list(mh.law.theta), theta_o_final=list(laws.object_arc.theta),
        yaw_error_max_rad=float(np.max(np.abs(ds[:, cs["obj_psi_rad"]] - yaw0), initial=0.0)),
        master_stop_hits=getattr(pair.master.devices[0], "stop_hits", 0))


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
    """The summary. Errors, lags and the PE check use the samples after ``run.transient_s``;
    they are ``null`` when the run ended before."""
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
    internal = res.internal_n[res.internal_t >= sc.transient_s]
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
        "internal_force_rms_n": _rms(internal) if after.any() else None,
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
    summary["files"] = write_site_configs(out_dir, site_configs(sc), sc.title) + files
    write_json(out_dir / "summary.json", summary)
    return summary
