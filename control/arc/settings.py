"""The chapter-7 controller tables, read once for scenario files and site configs.

One vocabulary: a ``kind = "arc"`` scenario's ``[controller]`` and a site
config's ``[controller]`` with ``mode = "arc"`` use the same keys, read by the
functions here::

    [controller]            k_m, k_f (and mode)
    [controller.target]     the target impedance (7.40)          -- master site
    [controller.master]     the master law (7.42)-(7.46)         -- master site
    [controller.estimator]  the environment estimator (7.33)-(7.37) -- slave site
    [controller.slave]      H_r and the object law (7.51)-(7.55), the distribution (7.60) -- slave site
    [controller.bases]      the null-space platform control      -- slave site

Each ``parse_*`` returns a plain dict of validated numbers (the defaults are
the shipped chapter-7 values, docs/arc.md); each ``make_*`` builds the law
from it. A wrong value is a :class:`~hapbridge.errors.ConfigError` naming the
dotted key.

The master law has two models (``[controller.master] model``):

- ``"planar-arm"`` (default): the 2-link arm of section 7.3 with known
  geometry, ``theta_m = [m1, m2, I1, I2]`` (:class:`~.master.MasterARC`);
- ``"cartesian"``: a mass and a constant force per axis,
  ``theta_m = [m_1, m_2, g_1, g_2]``, for a device whose dynamics are not
  modelled -- a Phantom Omni or a Falcon on two of its axes
  (:class:`~.master.CartesianMasterARC`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from hapbridge.control.arc.estimator import EnvironmentEstimator
from hapbridge.control.arc.master import CartesianMasterARC, MasterARC, PlanarArm, TargetImpedance
from hapbridge.control.arc.slave import ACCELERATION_FEEDFORWARD, ObjectARC, ObjectReference
from hapbridge.control.arc.team import HoldGains, SlaveTeamARC
from hapbridge.errors import ConfigError
from hapbridge.validate import Table

__all__ = ["LITERAL_TARGET", "MASTER_MODELS", "MASTER_TABLES", "SLAVE_TABLES", "make_estimator", "make_master_law",
           "make_target", "make_team_laws", "parse_bases", "parse_estimator", "parse_gains", "parse_master",
           "parse_slave", "parse_target"]

LITERAL_TARGET = {"mass_kg": [2.0, 2.0], "damping_ns_per_m": [0.0, 0.0], "gravity_n": [0.0, 2.0 * 9.8]}
"""Section 7.3's printed target impedance: M_d = diag(2, 2), C_d = 0, G_d = [0, 2 * 9.8]."""
MASTER_MODELS = ("planar-arm", "cartesian")
MASTER_TABLES = ("target", "master")
"""``[controller]`` subtables the master site reads."""
SLAVE_TABLES = ("estimator", "slave", "bases")
"""``[controller]`` subtables the slave site reads."""
_PLANAR_ONLY = ("link_lengths_m", "link_coms_m", "gravity_mps2", "home_q_rad", "inertia_initial_kgm2",
                "inertia_min_kgm2", "inertia_max_kgm2")
_CARTESIAN_ONLY = ("gravity_initial_n", "gravity_min_n", "gravity_max_n")


def _choice(t: Table, name: str, default: str, choices) -> str:
    return t.string(name, default, choices=list(choices))


def parse_gains(ct: Table) -> tuple[float, float]:
    """``k_m`` (position scale master -> object) and ``k_f`` (force scale object -> master)."""
    return ct.number("k_m", 10.0, positive=True), ct.number("k_f", 0.1, nonneg=True)


def parse_target(ct: Table) -> dict:
    """``[controller.target]``: ``mass_kg``, ``damping_ns_per_m``, ``gravity_n`` (2 each) or ``literal = true``."""
    tt = ct.table("target", required=False)
    literal = tt.boolean("literal", False)
    if literal:
        for k in ("damping_ns_per_m", "gravity_n", "mass_kg"):
            if tt.has(k):
                raise ConfigError(tt.key(k), tt.raw(k), "cannot be combined with literal = true (the printed values)")
        tt.reject_unknown()
        return {"literal": True, **LITERAL_TARGET}
    out = {"literal": False, "mass_kg": tt.vector("mass_kg", 2, [2.0, 2.0], positive=True),
           "damping_ns_per_m": tt.vector("damping_ns_per_m", 2, [10.0, 50.0]),
           "gravity_n": tt.vector("gravity_n", 2, [0.0, 0.0])}
    tt.reject_unknown()
    return out


def _box(t: Table, stem: str, unit: str, initial, lo, hi) -> tuple[list, list, list]:
    """``<stem>_initial_<unit>``, ``<stem>_min_<unit>``, ``<stem>_max_<unit>`` (2 numbers each), checked."""
    i = t.vector(f"{stem}_initial_{unit}", 2, initial)
    a = t.vector(f"{stem}_min_{unit}", 2, lo)
    b = t.vector(f"{stem}_max_{unit}", 2, hi)
    for k in range(2):
        if a[k] > b[k]:
            raise ConfigError(t.key(f"{stem}_min_{unit}"), a, f"entry {k} exceeds {stem}_max_{unit} = {b}")
        if not a[k] <= i[k] <= b[k]:
            raise ConfigError(t.key(f"{stem}_initial_{unit}"), i, f"entry {k} is outside [{a[k]}, {b[k]}]")
    return i, a, b


def parse_master(ct: Table) -> dict:
    """``[controller.master]``: the master law's model, box, gains and robust term."""
    mt = ct.table("master", required=False)
    model = _choice(mt, "model", "planar-arm", MASTER_MODELS)
    wrong = _CARTESIAN_ONLY if model == "planar-arm" else _PLANAR_ONLY
    for k in wrong:
        if mt.has(k):
            raise ConfigError(mt.key(k), mt.raw(k), f'is not a key of model = "{model}" '
                              f'({"the Cartesian mass-and-force model" if model == "cartesian" else "the planar arm"})')
    m_i, m_lo, m_hi = _box(mt, "mass", "kg", [0.5, 0.5], [0.1, 0.1], [5.0, 5.0])
    out = {"model": model}
    if model == "planar-arm":
        i_i, i_lo, i_hi = _box(mt, "inertia", "kgm2", [0.1, 0.1], [0.01, 0.01], [1.0, 1.0])
        out.update({
            "link_lengths_m": mt.vector("link_lengths_m", 2, [0.1, 0.1], positive=True),
            "link_coms_m": mt.vector("link_coms_m", 2, [0.05, 0.05], nonneg=True),
            "gravity_mps2": mt.number("gravity_mps2", 9.8, nonneg=True),
            "home_q_rad": mt.vector("home_q_rad", 2, [0.0, math.pi / 2]),
        })
    else:
        i_i, i_lo, i_hi = _box(mt, "gravity", "n", [0.0, 0.0], [-20.0, -20.0], [20.0, 20.0])
    out.update({
        "k_m1_per_s": mt.vector("k_m1_per_s", 2, [150.0, 150.0], positive=True),
        "k_p_ns_per_m": mt.vector("k_p_ns_per_m", 2, [75.0, 37.5], positive=True),
        "adaptation_gain": mt.vector("adaptation_gain", 4, [2.0, 2.0, 4.0, 4.0], nonneg=True),
        "theta_initial": [*m_i, *i_i], "theta_min": [*m_lo, *i_lo], "theta_max": [*m_hi, *i_hi],
        "robust_sigma_w": mt.number("robust_sigma_w", 20.0, positive=True),
        "robust_gain_max_ns_per_m": mt.number("robust_gain_max_ns_per_m", 100.0, nonneg=True),
        "sign": _choice(mt, "sign", "corrected", ("corrected", "printed")),
    })
    mt.reject_unknown()
    return out


def parse_estimator(ct: Table) -> dict:
    """``[controller.estimator]``: the environment estimator's box, covariance and filter."""
    et = ct.table("estimator", required=False)
    b = _box(et, "damping", "ns_per_m", [80.0, 0.0], [0.0, -40.0], [100.0, 100.0])
    k = _box(et, "stiffness", "n_per_m", [80.0, 3.0], [0.0, 0.0], [80.0, 80.0])
    c = _box(et, "offset", "n", [0.0, 0.0], [0.0, 0.0], [0.0, 0.0])
    out = {
        "filter_time_constant_s": et.number("filter_time_constant_s", 0.005, positive=True),
        "forgetting_per_s": et.number("forgetting_per_s", 0.02, nonneg=True, le=1000.0),  # exp(alpha dt) stays finite
        "covariance_bound": et.number("covariance_bound", 5000.0, positive=True),
        "normalisation": et.number("normalisation", 0.1, nonneg=True),
        "covariance_initial": et.number("covariance_initial", 5000.0, positive=True),
        "covariance_initial_fixed": et.number("covariance_initial_fixed", 0.0, nonneg=True),
        "theta_initial": [*b[0], *k[0], *c[0]], "theta_min": [*b[1], *k[1], *c[1]],
        "theta_max": [*b[2], *k[2], *c[2]],
        "sign": _choice(et, "sign", "corrected", ("corrected", "printed")),
        "covariance_rule": _choice(et, "covariance_rule", "corrected", ("corrected", "printed")),
        "projection": _choice(et, "projection", "gamma", ("gamma", "componentwise")),
    }
    et.reject_unknown()
    return out


def parse_slave(ct: Table, n: int) -> dict:
    """``[controller.slave]``: ``H_r``, the object law, the hold of the other coordinates, the distribution."""
    st = ct.table("slave", required=False)
    m_i, m_lo, m_hi = _box(st, "mass", "kg", [5.0, 5.0], [1.0, 1.0], [100.0, 100.0])
    g_i, g_lo, g_hi = _box(st, "gravity", "n", [0.0, 49.0], [-50.0, 0.0], [50.0, 300.0])
    out = {
        "filter_time_constant_s": st.number("filter_time_constant_s", 0.005, positive=True),
        "acceleration_feedforward": _choice(st, "acceleration_feedforward", "step-mean", ACCELERATION_FEEDFORWARD),
        "k_s1_per_s": st.vector("k_s1_per_s", 2, [50.0, 150.0], positive=True),
        "k_d_ns_per_m": st.vector("k_d_ns_per_m", 2, [250.0, 375.0], positive=True),
        "adaptation_gain": st.vector("adaptation_gain", 4, [20.0, 20.0, 200.0, 200.0], nonneg=True),
        "theta_initial": [*m_i, *g_i], "theta_min": [*m_lo, *g_lo], "theta_max": [*m_hi, *g_hi],
        "robust_sigma_w": st.number("robust_sigma_w", 100.0, positive=True),
        "robust_gain_max_ns_per_m": st.number("robust_gain_max_ns_per_m", 250.0, nonneg=True),
        "hold": HoldGains(st.number("hold_stiffness_n_per_m", 2000.0, nonneg=True),
                          st.number("hold_damping_ns_per_m", 400.0, nonneg=True),
                          st.number("hold_yaw_stiffness_nm_per_rad", 400.0, nonneg=True),
                          st.number("hold_yaw_damping_nms_per_rad", 80.0, nonneg=True)),
        "distribution_weights": st.vector("distribution_weights", n, [1.0] * n, positive=True),
        "squeeze_force_n": st.number("squeeze_force_n", 0.0),
    }
    st.reject_unknown()
    return out


def parse_bases(ct: Table, n: int) -> dict:
    """``[controller.bases]``: the platforms' null-space control and their delayed consensus."""
    bt = ct.table("bases", required=False)
    out = {
        "k_pv_per_s": bt.number("k_pv_per_s", 10.0, nonneg=True),
        "k_bp_per_s": bt.number("k_bp_per_s", 14.0, nonneg=True),
        "consensus_gain": bt.number("consensus_gain", 1.0, nonneg=True),
        "inertia_estimate_scale": bt.vector("inertia_estimate_scale", n, [1.0] * n, positive=True),
        "m_hat_period_s": bt.number("m_hat_period_s", 0.01, positive=True, le=60.0),
    }
    bt.reject_unknown()
    return out


# --- builders ---------------------------------------------------------------------


def make_target(target: dict, k_f: float, x0_m: Sequence[float] = (0.0, 0.0)) -> TargetImpedance:
    """The target impedance (7.40) of a :func:`parse_target` dict."""
    return TargetImpedance(target["mass_kg"], target["damping_ns_per_m"], target["gravity_n"], k_f, x0_m)


def make_master_law(m: dict) -> MasterARC:
    """The master law of a :func:`parse_master` dict (its ``model`` picks the class)."""
    if m["model"] == "cartesian":
        return CartesianMasterARC(m["theta_initial"], m["theta_min"], m["theta_max"], m["adaptation_gain"],
                                  m["k_m1_per_s"], m["k_p_ns_per_m"], m["robust_sigma_w"],
                                  m["robust_gain_max_ns_per_m"], m["sign"])
    arm = PlanarArm(m["link_lengths_m"][0], m["link_lengths_m"][1], m["link_coms_m"][0], m["link_coms_m"][1],
                    m["gravity_mps2"])
    return MasterARC(arm, m["home_q_rad"], m["theta_initial"], m["theta_min"], m["theta_max"], m["adaptation_gain"],
                     m["k_m1_per_s"], m["k_p_ns_per_m"], m["robust_sigma_w"], m["robust_gain_max_ns_per_m"], m["sign"])


def make_estimator(e: dict, dt_s: float) -> EnvironmentEstimator:
    """The environment estimator of a :func:`parse_estimator` dict."""
    return EnvironmentEstimator(e["theta_initial"], e["theta_min"], e["theta_max"],
                                covariance0=e["covariance_initial"], covariance0_fixed=e["covariance_initial_fixed"],
                                forgetting_per_s=e["forgetting_per_s"], covariance_bound=e["covariance_bound"],
                                normalisation=e["normalisation"], filter_time_constant_s=e["filter_time_constant_s"],
                                dt_s=dt_s, sign=e["sign"], covariance_rule=e["covariance_rule"],
                                projection=e["projection"])


def make_team_laws(*, estimator: dict, slave: dict, bases: dict, k_m: float, team, dt_s: float) -> SlaveTeamARC:
    """The slave-site laws for a team.

    Parameters
    ----------
    estimator, slave, bases : dict
        From :func:`parse_estimator`, :func:`parse_slave`, :func:`parse_bases`.
    k_m : float
    team : object
        The team's design data: ``params``, ``q0`` (N, 5), ``grasp_points_m``,
        ``object_pose0``, ``task_axes``, ``graph``
        (:class:`~hapbridge.sim_devices.mobile.team_setup.TeamSetup`).
    dt_s : float
    """
    s, b = slave, bases
    return SlaveTeamARC(
        params=team.params, m_hat_params=[team.params.with_inertia_scale(x) for x in b["inertia_estimate_scale"]],
        grasp_points_m=team.grasp_points_m, rest_pose=team.object_pose0, task_axes=team.task_axes,
        platform_home_m=team.q0[:, 0:2],
        reference=ObjectReference(s["filter_time_constant_s"], dt_s, k_m, s["acceleration_feedforward"]),
        estimator=make_estimator(estimator, dt_s),
        object_arc=ObjectARC(s["k_s1_per_s"], s["k_d_ns_per_m"], s["theta_initial"], s["theta_min"], s["theta_max"],
                             s["adaptation_gain"], s["robust_sigma_w"], s["robust_gain_max_ns_per_m"]),
        hold=s["hold"], distribution_weights=s["distribution_weights"], squeeze_n=s["squeeze_force_n"],
        graph=team.graph, k_pv_per_s=b["k_pv_per_s"], k_bp_per_s=b["k_bp_per_s"],
        consensus_gain=b["consensus_gain"], dt_s=dt_s, m_hat_period_s=b["m_hat_period_s"])
