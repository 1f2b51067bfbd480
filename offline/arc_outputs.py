"""Figures (mirroring thesis figures 7.2-7.8) and the rerun recording of a chapter-7 run.

Written after the run from :class:`~hapbridge.offline.arc.RunResult` (nothing here is in the
loop). Numbering: axes, robots and parameters from 0 in every label and entity path.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hapbridge.control.arc.estimator import THETA_E_NAMES
from hapbridge.offline.recording import open_rrd, send_series
from hapbridge.sim_devices.mobile import scene

AXIS = ("axis 0 (x)", "axis 1 (z)")


def _axis_names(sc) -> tuple[str, str]:
    return tuple(f"axis {i} ({a})" for i, a in enumerate(sc.team.task_axes))


def figures(sc, res, out_dir: Path) -> list[str]:
    """Write the PNG figures; returns their file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names: list[str] = []
    fail = res.failed_at_s

    def mark(a):
        if fail is not None:
            a.axvline(fail, color="r", lw=0.8, ls=":")

    def save(fig, name):
        fig.tight_layout()
        fig.savefig(out_dir / name, dpi=90)
        plt.close(fig)
        names.append(name)

    for draw in (_fig_master, _fig_estimates, _fig_slaves, _fig_adaptation):
        draw(plt, sc, res, mark, save)
    return names


def _fig_master(plt, sc, res, mark, save) -> None:
    """Figures 7.2-7.4: the human input, the master's trajectories, the force and its prediction."""
    r = res.rec
    t = r["t"]
    ax_names = _axis_names(sc)
    tag = f" ({sc.mode}, T = {np.mean(r['delay_f']):.2f} s)" if t.size else ""
    # 7.2 the human input
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.2))
    for i in range(2):
        ax[i].plot(t, r["f_h"][:, i])
        ax[i].set_title(f"F_h {ax_names[i]} (N)")
        ax[i].set_xlabel("t (s)")
        mark(ax[i])
    fig.suptitle("human input" + tag)
    save(fig, "fig7_2_human_input.png")
    # 7.3 master desired / actual / error
    fig, ax = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
    for i in range(2):
        ax[0, i].plot(t, 1e3 * r["x_md"][:, i], label="x_md (7.40)")
        ax[0, i].plot(t, 1e3 * r["x_m"][:, i], "--", label="x_m")
        ax[0, i].set_title(f"master {ax_names[i]} (mm from home)")
        ax[0, i].legend(fontsize=7)
        ax[1, i].plot(t, 1e6 * (r["x_m"][:, i] - r["x_md"][:, i]))
        ax[1, i].set_title(f"master error x_m - x_md {ax_names[i]} (um)")
        ax[1, i].set_xlabel("t (s)")
        for a in ax[:, i]:
            mark(a)
    fig.suptitle("master trajectories" + tag)
    save(fig, "fig7_3_master_trajectories.png")
    # 7.4 F_e and its prediction
    fig, ax = plt.subplots(2, 2, figsize=(11, 6))
    zoom = t >= max(t[-1] - 4.0, 0.0) if t.size else t.astype(bool)
    shown = "F_e_hat (7.39)" if sc.mode == "arc" else "F_e(t - T_b) fed back"
    for i in range(2):
        for row, sel in enumerate((slice(None), zoom)):
            a = ax[row, i]
            a.plot(t[sel], r["f_e"][sel, i], label="F_e at the slave")
            a.plot(t[sel], r["f_hat"][sel, i], "--", label=shown + " at the master")
            a.plot(t[sel], r["f_ref"][sel, i], ":", label="F_e_ref of the master's motion")
            a.set_title(f"environment force {ax_names[i]} (N)" + (", last 4 s" if row else ""))
            a.set_xlabel("t (s)")
            mark(a)
        ax[0, i].legend(fontsize=7)
    fig.suptitle("contact force and its prediction" + tag)
    save(fig, "fig7_4_force_prediction.png")


def _fig_estimates(plt, sc, res, mark, save) -> None:
    """Figure 7.5: the environment estimates against the truth and the projection's box."""
    r = res.rec
    t = r["t"]
    tag = f" ({sc.mode}, T = {np.mean(r['delay_f']):.2f} s)" if t.size else ""
    # 7.5 estimates
    fig, ax = plt.subplots(3, 2, figsize=(10, 7), sharex=True)
    true = sc.team.theta_e_true()
    lo, hi = sc.estimator["theta_min"], sc.estimator["theta_max"]
    for k, name in enumerate(THETA_E_NAMES):
        a = ax[k // 2, k % 2]
        a.plot(t, r["theta_e"][:, k], label="estimate")
        a.axhline(true[k], color="k", ls="--", lw=0.8, label="true")
        a.axhline(lo[k], color="0.6", lw=0.6)
        a.axhline(hi[k], color="0.6", lw=0.6)
        a.set_title(f"theta_e[{k}] = {name}")
        mark(a)
    ax[0, 0].legend(fontsize=7)
    for a in ax[-1]:
        a.set_xlabel("t (s)")
    fig.suptitle("environment estimates (grey: the box of the projection)" + tag)
    save(fig, "fig7_5_parameter_estimates.png")


def _fig_slaves(plt, sc, res, mark, save) -> None:
    """Figures 7.6-7.8: the forces on the object, the object's trajectory, the platforms' errors."""
    r = res.rec
    t = r["t"]
    n = sc.team.n_robots
    ax_names = _axis_names(sc)
    # 7.6 forces on the object per end-effector
    fig, ax = plt.subplots(n + 1, 1, figsize=(9, 2.2 * (n + 1)), sharex=True)
    for i in range(n):
        for c, lbl in enumerate("xyz"):
            ax[i].plot(t, r["grasp_force"][:, i, c], label=f"f_{lbl}")
        ax[i].set_title(f"robot {i}: force of its end-effector on the object (N)")
        ax[i].legend(fontsize=7, ncol=3)
        mark(ax[i])
    ax[n].plot(res.internal_t, res.internal_n)
    ax[n].set_title("internal force in the object |(I - G+ G) h| (N, measured in the simulator)")
    ax[n].set_xlabel("t (s)")
    mark(ax[n])
    save(fig, "fig7_6_object_forces.png")
    # 7.7 object desired / actual / error
    fig, ax = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
    for i in range(2):
        ax[0, i].plot(t, 1e3 * r["x_od"][:, i], label="x_od = H_r[k_m x_m(t - T)]")
        ax[0, i].plot(t, 1e3 * r["x_o"][:, i], "--", label="x_o")
        ax[0, i].set_title(f"object {ax_names[i]} (mm from rest)")
        ax[0, i].legend(fontsize=7)
        ax[1, i].plot(t, 1e3 * (r["x_o"][:, i] - r["x_od"][:, i]))
        ax[1, i].set_title(f"object error {ax_names[i]} (mm)")
        ax[1, i].set_xlabel("t (s)")
        for a in ax[:, i]:
            mark(a)
    save(fig, "fig7_7_object_trajectory.png")
    # 7.8 platform errors
    fig, ax = plt.subplots(n, 1, figsize=(9, 2.2 * n), sharex=True)
    for i in range(n):
        for c, lbl in enumerate("xy"):
            ax[i].plot(t, r["q"][:, i, c] - r["xp_d"][:, i, c], label=f"e_{lbl}")
        ax[i].set_title(f"robot {i}: platform position error (m)")
        ax[i].legend(fontsize=7)
        mark(ax[i])
    ax[-1].set_xlabel("t (s)")
    save(fig, "fig7_8_platform_errors.png")


def _fig_adaptation(plt, sc, res, mark, save) -> None:
    """The other adaptive laws (master, object) and the estimator's covariance."""
    r = res.rec
    t = r["t"]
    # the other adaptive laws and the covariance
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.4))
    for k, lbl in enumerate(("m1", "m2", "I1", "I2")):
        ax[0].plot(t, r["theta_m"][:, k], label=lbl)
    ax[0].set_title("master theta_m_hat (kg, kg m^2)")
    ax[0].legend(fontsize=7)
    for k, lbl in enumerate(("m_S0", "m_S1", "g_S0", "g_S1")):
        ax[1].plot(t, r["theta_o"][:, k], label=lbl)
    ax[1].set_title("object theta_o_hat (kg, N)")
    ax[1].legend(fontsize=7)
    ax[2].semilogy(t, r["gamma_max"])
    ax[2].axhline(sc.estimator["covariance_bound"], color="r", ls="--", lw=0.8, label="zeta_M")
    ax[2].set_title("lambda_max(Gamma_e)")
    ax[2].legend(fontsize=7)
    for a in ax:
        a.set_xlabel("t (s)")
        mark(a)
    save(fig, "adaptation.png")



def blueprint(n_robots: int):
    """The layout of run.rrd: the 3-D scene beside the chapter-7 time series."""
    import rerun.blueprint as rrb

    series = rrb.Vertical(
        rrb.TimeSeriesView(origin="/master/force", name="human input F_h (N)"),
        rrb.TimeSeriesView(origin="/master/position", name="master x_md, x_m (m)"),
        rrb.TimeSeriesView(origin="/force", name="F_e at the slave, F_e_hat at the master, F_e_ref (N)"),
        rrb.TimeSeriesView(origin="/estimate", name="theta_e_hat vs true"),
        rrb.TimeSeriesView(origin="/object", name="object x_od, x_o, error (m)"),
        rrb.TimeSeriesView(origin="/slaves", name="platform errors (m), end-effector forces (N)"),
    )
    return rrb.Blueprint(rrb.Horizontal(rrb.Spatial3DView(origin="/world", name="slaves and object"), series,
                                        column_shares=[2, 3]), collapse_panels=True)


def save_rrd(sc, res, path: Path) -> None:
    """Scalars, the blueprint and the decimated 3-D scene (:mod:`~hapbridge.sim_devices.mobile.scene`), batched with ``send_columns``."""

    r = res.rec
    t = r["t"]
    n = sc.team.n_robots
    rec = open_rrd(path, "hapbridge-arc-ch7", blueprint(n))
    series = {}
    for i in range(2):
        series[f"master/force/F_h/axis{i}"] = r["f_h"][:, i]
        series[f"master/position/x_md/axis{i}"] = r["x_md"][:, i]
        series[f"master/position/x_m/axis{i}"] = r["x_m"][:, i]
        series[f"force/axis{i}/F_e"] = r["f_e"][:, i]
        series[f"force/axis{i}/F_e_hat"] = r["f_hat"][:, i]
        series[f"force/axis{i}/F_e_ref"] = r["f_ref"][:, i]
        series[f"object/axis{i}/x_od"] = r["x_od"][:, i]
        series[f"object/axis{i}/x_o"] = r["x_o"][:, i]
        series[f"object/axis{i}/error"] = r["x_o"][:, i] - r["x_od"][:, i]
    true = sc.team.theta_e_true()
    for k, name in enumerate(THETA_E_NAMES):
        series[f"estimate/{k}_{name}/hat"] = r["theta_e"][:, k]
        series[f"estimate/{k}_{name}/true"] = np.full(t.size, true[k])
    for i in range(n):
        series[f"slaves/robot{i}/platform_error"] = np.linalg.norm(r["q"][:, i, 0:2] - r["xp_d"][:, i], axis=1)
        for c, lbl in enumerate("xyz"):
            series[f"slaves/robot{i}/ee_force/{lbl}"] = r["grasp_force"][:, i, c]
    send_series(rec, t, series)
    send_series(rec, res.internal_t, {"slaves/internal_force": res.internal_n})
    # the 3-D scene (shared with the ARC slave site's live monitor), decimated to rrd_hz
    every = max(1, int(round((1.0 / sc.rrd_hz) / (t[1] - t[0])))) if t.size > 1 else 1
    a0, a1 = ("xyz".index(a) for a in sc.team.task_axes)
    desired = np.tile(sc.team.object_pose0[:3], (t.size, 1))
    desired[:, a0] += r["x_od"][:, 0]
    desired[:, a1] += r["x_od"][:, 1]
    scene.log_desired_path(rec, "world", desired)
    scene.log_static(rec, "world", n)
    k = slice(0, t.size, every)
    scene.send_frames(rec, "world", t[k], q=r["q"][k], ee_m=r["ee"][k], object_pose=r["pose"][k],
                      grasp_force_n=r["grasp_force"][k], f_e_n=r["f_e"][k], task_axes=sc.team.task_axes,
                      link1_length_m=sc.team.params.link1_length_m, step=np.arange(t.size)[k])
    rec.flush()
    rec.disconnect()
