"""The three shipped scenarios reproduce the thesis' qualitative results (shortened runs).

Chapter 5 (figures 5.2-5.5): end-effectors converge from 1.4 m of initial error,
the object is carried along its path, base velocities follow after the
transient. Chapter 6 (figures 6.5-6.14): bounded end-effector and platform
errors, sliding vectors small after the first seconds, formation kept, object
delivered -- with T_d = 0.5 s and 1 s.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from hapbridge.offline import mobile as sim_mobile
from hapbridge.validate import load_toml

pytestmark = pytest.mark.slow  # end-to-end runs of several seconds each

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"


def run(name, duration_s, tmp_path, **kw):
    data = load_toml(SCENARIOS / name)
    overrides = {"duration_s": duration_s, "figures": kw.get("figures", False), "rrd": kw.get("rrd", False)}
    return sim_mobile.run_scenario(data, source=name, out_dir=tmp_path, overrides=overrides)


def common_physics_checks(s):
    assert s["nonfinite_values"] == 0 and s["stopped_early"] is None
    assert s["constraint_violation_max"] < 1e-4      # the grasp holds (m)
    assert s["nonholonomic_violation_max"] < 1e-6    # no sideways slip (m/s)


def test_ch5_backstepping_converges_and_carries_the_object(tmp_path):
    s = run("ch5_two_robots.toml", 11.0, tmp_path, figures=True, rrd=True)
    common_physics_checks(s)
    # from 1.41 m of initial error to millimetres (figure 5.2)
    assert max(s["ee_error_final_m"]) < 0.01
    assert max(s["ee_error_rms_m"]) < 0.01
    assert s["object_error_final_m"] < 0.01
    assert s["object_travel_m"] > 1.5                   # the object was delivered along its path
    assert s["platform_formation_error_final_m"] < 0.05  # the two bases keep their relative placement
    # adaptive estimates bounded (they start at x0.5 and x1.6 of the truth)
    assert all(np.isfinite(s["parameter_norm_max"])) and max(s["parameter_norm_max"]) < 200
    # the two robots start from different wrong models, so they squeeze the object a bit, boundedly
    assert 0 < s["internal_force_rms_n"] < 100
    # figure 5.3: with the heading task (heading_gain_per_s = 2) both base velocity components
    # follow x_d_dot = 0.1 + 0.05 sin t, y_d_dot = 0.1 + 0.05 cos t after the transient: the norm of
    # the error is ~0.6 mm/s RMS over 10-11 s (the printed law keeps ~0.04 m/s, next test)
    assert max(s["base_velocity_error_rms_mps"]) < 0.005
    written = json.loads((tmp_path / "summary.json").read_text())
    assert written["ee_error_final_m"] == s["ee_error_final_m"]
    for f in ("fig5_2_ee_positions_errors.png", "fig5_3_base_velocities.png",
              "fig5_4_joints_object_internal_force.png", "fig5_5_velocities.png", "run.rrd"):
        assert (tmp_path / f).stat().st_size > 1000, f


def test_ch5_printed_kinematic_stage_leaves_the_base_x_velocity_error(tmp_path):
    # heading_gain_per_s = 0 is exactly (5.23)/(5.25). Its minimum-norm solution has omega =
    # theta_1_dot (test_laws), so the base heading is never turned to the direction of travel:
    # the end-effectors still converge, but x_dot keeps an error of the size of the 0.05 m/s
    # wave (measured: 0.039 m/s RMS over 10-11 s, 0.049 over 10-40 s).
    data = load_toml(SCENARIOS / "ch5_two_robots.toml")
    data["controller"]["heading_gain_per_s"] = 0.0
    sc = sim_mobile.parse_scenario(data, {"duration_s": 11.0})
    res = sim_mobile.simulate(sc, progress=False)
    s = sim_mobile.summarize(sc, res)
    common_physics_checks(s)
    assert max(s["ee_error_rms_m"]) < 0.01
    r = res.rec
    th = r["q"][:, :, 2]
    v_base = r["eta"][:, :, 0:1] * np.stack((np.cos(th), np.sin(th)), axis=2)   # (K, N, 2)
    err = v_base - r["base_vel_d"][:, None, :]
    after = r["t"] >= sc.transient_s
    rms = np.sqrt(np.mean(np.square(err[after]), axis=0))                        # (N, 2)
    assert np.all(rms[:, 0] > 0.02), rms
    # the heading stays locked to the arm: theta_b - theta_1 keeps its initial value (0)
    assert np.max(np.abs(th - r["q"][:, :, 3])) < 0.05
    # ... while the direction of travel swings by ~0.7 rad
    th_d = np.arctan2(r["base_vel_d"][:, 1], r["base_vel_d"][:, 0])
    assert np.ptp(th_d) > 0.5


def test_ch6_cooperative_control_with_half_and_one_second_delays(tmp_path):
    results = {}
    for name, delay in (("ch6_scenario1.toml", 0.5), ("ch6_scenario2.toml", 1.0)):
        out = tmp_path / name
        s = run(name, 7.0, out, figures=(delay == 0.5))
        results[delay] = s
        common_physics_checks(s)
        assert s["graph_delay_s"] == delay
        # initial errors 0.28 m; after the transient the end-effectors are within centimetres
        assert max(s["ee_error_final_m"]) < 0.03
        assert max(s["ee_error_max_after_transient_m"]) < 0.05
        # sliding vectors small after the first 5 s (figure 6.7: below 0.02; we allow 0.05)
        assert max(s["sliding_vector_max"]) < 0.05
        # platforms controlled only in the null space: bounded, not zero (figure 6.6)
        assert max(s["platform_error_max_m"]) < 0.6
        assert s["object_error_final_m"] < 0.03
        assert s["object_travel_m"] > 0.8
        assert s["internal_force_rms_n"] < 60
        assert all(np.isfinite(s["parameter_norm_max"])) and max(s["parameter_norm_max"]) < 200
    for f in ("fig6_5_ee_errors_torques.png", "fig6_6_platform_sliding.png", "fig6_7_sliding_object.png",
              "fig6_8_formation_4s.png"):
        assert (tmp_path / "ch6_scenario1.toml" / f).stat().st_size > 1000, f
    # the longer delay slows the synchronised transient (section 6.4.2: errors slightly larger)
    assert max(results[1.0]["ee_error_at_snapshots_m"]["4"]) > 1.3 * max(results[0.5]["ee_error_at_snapshots_m"]["4"])


def test_ch6_with_crippled_gains_fails_the_bounds(tmp_path):
    """The scenario checks can fail: with the position gain k_a and the
    sliding-vector gain K crippled the end-effectors do not reach the formation."""
    data = load_toml(SCENARIOS / "ch6_scenario1.toml")
    data["controller"]["k_a"] = 0.05
    data["controller"]["k"] = 2.0
    s = sim_mobile.run_scenario(data, out_dir=tmp_path, overrides={"duration_s": 4.0, "figures": False, "rrd": False})
    assert max(s["ee_error_final_m"]) > 0.05
