"""The chapter-6 runner's inlined desired grasp forces are (6.49) then (6.51).

``offline/mobile.py`` folds ``h^d = G^+ h_o^d`` (6.51) with ``h_o^d = M_o X_o_dd^d
+ C_o`` (6.49) into one constant matrix for speed, so
:func:`~hapbridge.control.cooperative.object_desired_wrench` and
:func:`~hapbridge.control.cooperative.load_distribution` are not on its path.
These tests run the runner for a few periods, catch the ``h_d`` it hands the
controller, and compare it with the two functions on the same inputs, so the
inlined copy cannot drift from them silently. The desired object yaw is 0 in
the runner, so its yaw acceleration (the fourth entry of ``X_o_dd^d``) is 0 here
too; with it, ``G^+`` splits the object's force equally over the grasps for any
centred grasp, and a wrong mass, gravity, acceleration, centring or row order
changes ``h^d``.
"""

import math
from pathlib import Path

import numpy as np
import pytest

from hapbridge.control.cooperative import (
    CooperativeTeam,
    grasp_matrix,
    load_distribution,
    object_desired_wrench,
)
from hapbridge.offline import mobile as sim_mobile
from hapbridge.validate import load_toml

SCENARIO = Path(__file__).resolve().parents[2] / "scenarios" / "ch6_scenario1.toml"
STEPS = 20
THESIS_TRAJECTORY = sim_mobile.thesis_trajectory


def excited_trajectory(t, start_m, z_m):
    """The thesis path with extra accelerations on x, y and z, so every column of
    ``G^+`` and the mass enter ``h^d`` (the path's own z acceleration is 0 and its
    y acceleration ~0 at the start)."""
    pos, vel, acc = THESIS_TRAJECTORY(t, start_m, z_m)
    extra = np.array([0.7 * math.sin(40.0 * t + 0.3), -0.5 * math.cos(30.0 * t), 0.4 * math.sin(25.0 * t + 1.0)])
    return pos, vel, acc + extra


class SpyTeam(CooperativeTeam):
    """The runner's team, recording the ``h_d`` of every call."""

    calls: list = []

    def sliding(self, **kw):
        SpyTeam.calls.append(("sliding", np.array(kw["h_d"], dtype=float)))
        return super().sliding(**kw)

    def torque(self, **kw):
        SpyTeam.calls.append(("torque", np.array(kw["h_d"], dtype=float)))
        return super().torque(**kw)


@pytest.mark.parametrize("ee_offsets_m", [
    None,                                                       # the shipped equilateral grasp (centred)
    # not centred on the origin (and with z offsets): the grasp points are the
    # offsets minus their centroid, and this case shows whether the runner takes them so
    [[0.35, 0.45, 0.05], [-0.6, 0.1, -0.02], [0.2, -0.55, 0.0]],
])
def test_runner_desired_grasp_forces_equal_load_distribution_of_object_desired_wrench(monkeypatch, ee_offsets_m):
    data = load_toml(SCENARIO)
    if ee_offsets_m is not None:
        data["formation"]["ee_offsets_m"] = ee_offsets_m
    sc = sim_mobile.parse_scenario(data, {"duration_s": STEPS * data["run"].get("dt_s", 1e-3)})
    monkeypatch.setattr(sim_mobile, "CooperativeTeam", SpyTeam)
    monkeypatch.setattr(sim_mobile, "thesis_trajectory", excited_trajectory)
    monkeypatch.setattr(SpyTeam, "calls", [])
    res = sim_mobile.simulate(sc, progress=False)
    assert res.stopped_early is None and res.steps == STEPS

    calls = SpyTeam.calls
    assert [name for name, _ in calls] == ["sliding", "torque"] * STEPS
    n = sc.n_robots
    grasp_pts = sc.ee_offsets_m - sc.ee_offsets_m.mean(axis=0)   # sigma_i about the object centre
    g = grasp_matrix(grasp_pts)                                  # the desired yaw is 0
    for k in range(STEPS):
        _, _, acc = excited_trajectory(k * sc.dt_s, sc.traj_start_m, sc.traj_z_m)
        h_o_d = object_desired_wrench(sc.object_mass_kg, sc.object_inertia_kgm2, [*acc, 0.0],
                                      sc.params.gravity_mps2)
        expected = load_distribution(g, h_o_d).reshape(n, 3)
        for name, h_d in calls[2 * k:2 * k + 2]:
            assert h_d.shape == (n, 3)
            np.testing.assert_allclose(h_d, expected, rtol=1e-12, atol=1e-9, err_msg=f"{name}, step {k}")
        # the distribution carries the object: G h^d = h_o^d (no internal force is asked)
        np.testing.assert_allclose(g @ expected.ravel(), h_o_d, atol=1e-9)
