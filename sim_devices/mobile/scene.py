"""The 3-D rerun scene of a simulated team: bases, arms, the held object, grasp and environment forces.

One drawing for the offline chapter-7 recording (:func:`hapbridge.offline.arc_outputs.save_rrd`)
and the ARC slave site's live monitor (:mod:`hapbridge.bridge.runtime.arc`), both
off any control loop. Below ``root`` (``world`` offline, ``/slave/world`` live)::

    bases               boxes at the platforms, yawed with theta_b, labelled "robot i"
    arms                per robot: base top -> shoulder (at link 1's length) -> end effector
    object              the closed polygon through the grasps (the end effectors)
    object/centre       the object's position (simulator truth)
    grasp_forces        the force each end effector exerts on the object, 0.01 m per N
    environment_force   -F_e at the object centre on the two task axes, 0.02 m per N
    desired_object_path the object reference over a whole run (offline only: it needs the run)

What never changes (box sizes, colours, labels, radii) is logged once, static
(:func:`log_static`); the frames go in batches, one ``send_columns`` per entity
(:func:`send_frames`). A frame whose values for an entity are not all finite is
left out for that entity: a gap, never a drawing at zero.
"""

from __future__ import annotations

import numpy as np

COLORS = [(230, 80, 60), (60, 160, 230), (90, 200, 90), (200, 160, 40), (160, 90, 200)]
"""Robot ``i`` is drawn in ``COLORS[i % 5]``."""
BASE_HALF_SIZES_M = (0.4, 0.3, 0.15)
BASE_TOP_M = 0.3
GRASP_FORCE_M_PER_N = 0.01
ENVIRONMENT_FORCE_M_PER_N = 0.02


def _quat_z(yaw: np.ndarray) -> np.ndarray:
    h = 0.5 * np.asarray(yaw)
    return np.stack((np.zeros_like(h), np.zeros_like(h), np.sin(h), np.cos(h)), axis=-1)


def log_static(rec, root: str, n_robots: int) -> None:
    """The parts of the scene that never change (log once, before or after the frames)."""
    import rerun as rr

    n = n_robots
    colors = [COLORS[i % len(COLORS)] for i in range(n)]
    rec.log(f"{root}/bases", rr.Boxes3D.from_fields(half_sizes=[BASE_HALF_SIZES_M] * n, colors=colors,
                                                     labels=[f"robot {i}" for i in range(n)]), static=True)
    rec.log(f"{root}/arms", rr.LineStrips3D.from_fields(radii=[0.03], colors=colors), static=True)
    rec.log(f"{root}/object", rr.LineStrips3D.from_fields(radii=[0.04], colors=[(240, 200, 40)]), static=True)
    rec.log(f"{root}/object/centre", rr.Points3D.from_fields(radii=[0.06]), static=True)
    rec.log(f"{root}/environment_force", rr.Arrows3D.from_fields(colors=[(200, 0, 0)]), static=True)


def log_desired_path(rec, root: str, points_m: np.ndarray) -> None:
    """The object reference of a whole run, (K, 3) world points, as one static line."""
    import rerun as rr

    rec.log(f"{root}/desired_object_path", rr.LineStrips3D([points_m], colors=[(150, 150, 150)]), static=True)


def send_frames(rec, root: str, t_s: np.ndarray, *, q: np.ndarray, ee_m: np.ndarray, object_pose: np.ndarray,
                grasp_force_n: np.ndarray, f_e_n: np.ndarray, task_axes, link1_length_m: float,
                step: np.ndarray | None = None, wall_ns: np.ndarray | None = None) -> None:
    """K frames of the scene on the ``t`` timeline (and ``step`` / ``time`` where given, as the
    series beside it), one ``send_columns`` per entity.

    Parameters
    ----------
    rec : rerun.RecordingStream
    root : str
    t_s : ndarray, shape (K,)
    q : ndarray, shape (K, N, 5)
        ``[x, y, theta_b, theta_1, theta_2]`` per robot.
    ee_m : ndarray, shape (K, N, 3)
        End effectors (the grasps), world frame.
    object_pose : ndarray, shape (K, 4)
        ``[x, y, z, psi]``.
    grasp_force_n : ndarray, shape (K, N, 3)
        Force of each end effector on the object.
    f_e_n : ndarray, shape (K, 2)
        The environment force on the task axes.
    task_axes : sequence of two of "x", "y", "z"
    link1_length_m : float
        Height of the shoulder drawn above each base.
    step : ndarray of int, shape (K,), optional
        Each frame's record row (the ``step`` timeline).
    wall_ns : ndarray of int, shape (K,), optional
        Each frame's wall-clock time (the ``time`` timeline).
    """
    import rerun as rr

    t_s = np.asarray(t_s, dtype=float)
    k, n = q.shape[0], q.shape[1]

    def finite(*arrays):
        ok = np.ones(k, dtype=bool)
        for a in arrays:
            ok &= np.isfinite(a.reshape(k, -1)).all(axis=1)
        return ok

    def send(entity, ok, per_frame, columns):
        indexes = [rr.TimeColumn("t", duration=t_s[ok])]
        if step is not None:
            indexes.append(rr.TimeColumn("step", sequence=np.asarray(step, dtype=np.int64)[ok]))
        if wall_ns is not None:
            wall = np.asarray(wall_ns, dtype=np.int64)[ok].astype("datetime64[ns]")
            indexes.append(rr.TimeColumn("time", timestamp=wall))
        rec.send_columns(f"{root}/{entity}", indexes=indexes, columns=columns.partition([per_frame] * int(ok.sum())))

    ok = finite(q)
    if ok.any():
        qk = q[ok]
        centers = np.concatenate((qk[:, :, 0:2], np.full(qk.shape[:2] + (1,), BASE_HALF_SIZES_M[2])), axis=2)
        send("bases", ok, n, rr.Boxes3D.columns(centers=centers.reshape(-1, 3),
                                                quaternions=_quat_z(qk[:, :, 2]).reshape(-1, 4)))
    ok = finite(q, ee_m)
    if ok.any():
        xy, z = q[ok][:, :, 0:2], np.ones(q[ok].shape[:2] + (1,))
        strips = np.stack((np.concatenate((xy, BASE_TOP_M * z), axis=2),
                           np.concatenate((xy, link1_length_m * z), axis=2), ee_m[ok]), axis=2)   # (K', N, 3, 3)
        send("arms", ok, n, rr.LineStrips3D.columns(strips=strips.reshape(-1, 3, 3)))
    ok = finite(ee_m)
    if ok.any():
        loops = np.concatenate((ee_m[ok], ee_m[ok][:, :1]), axis=1)          # (K', N + 1, 3)
        send("object", ok, 1, rr.LineStrips3D.columns(strips=loops))
    ok = finite(object_pose)
    if ok.any():
        send("object/centre", ok, 1, rr.Points3D.columns(positions=object_pose[ok, 0:3]))
    ok = finite(ee_m, grasp_force_n)
    if ok.any():
        send("grasp_forces", ok, n, rr.Arrows3D.columns(
            origins=ee_m[ok].reshape(-1, 3), vectors=(GRASP_FORCE_M_PER_N * grasp_force_n[ok]).reshape(-1, 3)))
    ok = finite(object_pose, f_e_n)
    if ok.any():
        a0, a1 = ("xyz".index(a) for a in task_axes)
        fe = np.zeros((int(ok.sum()), 3))
        fe[:, a0], fe[:, a1] = -f_e_n[ok, 0], -f_e_n[ok, 1]
        send("environment_force", ok, 1, rr.Arrows3D.columns(origins=object_pose[ok, 0:3],
                                                             vectors=ENVIRONMENT_FORCE_M_PER_N * fe))
