"""Section 7.3's behaviour on ``scenarios/ch7_smms.toml``, shortened to 8 s (metrics after 4 s):
undelayed force prediction, the lead over the slave's force, the baseline's round trip and failure,
parameter convergence, bounded signals -- and the outputs a run writes."""

from pathlib import Path

import numpy as np
import pytest

from hapbridge.offline import arc as arc_runner
from hapbridge.validate import load_toml

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"
DELAY_S = 0.5
pytestmark = pytest.mark.slow


def short(name="ch7_smms.toml", duration=8.0, mode=None, transient=4.0):
    data = load_toml(SCENARIOS / name)
    data["run"]["transient_s"] = transient
    data["run"]["lag_search_s"] = 1.2
    sc = arc_runner.parse_scenario(data, {"duration_s": duration, "controller": mode})
    res = arc_runner.simulate(sc, progress=False)
    return sc, res, arc_runner.summarize(sc, res)


@pytest.fixture(scope="module")
def arc():
    return short()


@pytest.fixture(scope="module")
def baseline():
    return short(duration=4.0, mode="force-feedback")


def test_prediction_matches_the_force_of_the_operators_motion_without_the_link_delay(arc):
    _, _, s = arc
    assert s["failure"] is None and s["bounded"] and s["nonfinite_steps"] == 0
    assert abs(s["force_prediction_lag_ms"]) < 20.0               # far below the 500 ms link delay
    assert s["force_prediction_rms_n"] < 0.3                      # F_e up to ~5 N (axis 0) and ~15 N (axis 1)


def test_prediction_leads_the_slaves_actual_force_by_about_the_delay(arc):
    _, _, s = arc
    assert s["force_prediction_lead_ms"] == pytest.approx(1e3 * DELAY_S, abs=30.0)
    assert 0.0 <= s["force_prediction_lead_beyond_delay_ms"] <= 20.0   # H_r (2 tau_r = 10 ms) and tracking
    # delayed force feedback would show the operator the force a round trip late
    assert s["raw_force_lag_ms"] == pytest.approx(2e3 * DELAY_S, abs=40.0)


def test_estimates_end_near_the_truth_within_the_stated_tolerance(arc):
    """After 8 s (docs/arc.md: 30 s reach B_e within 0.1 %, K_e0 within 1 %, K_e1 within 0.03 %; axes from 0)."""
    _, _, s = arc
    err = dict(zip(s["theta_e_names"], s["theta_e_error_final"]))
    assert err["B_e0"] < 1.0 and err["B_e1"] < 0.1 and err["K_e0"] < 3.0 and err["K_e1"] < 0.1
    assert err["C_e0"] == err["C_e1"] == 0.0                       # known (box [0, 0])
    assert s["theta_e_within_bounds"]
    assert s["pe_min_eig"] > 1e-5                                   # the excitation is persistent (7.38)


def test_everything_is_bounded_and_tracked(arc):
    sc, res, s = arc
    assert s["master_error_rms_m"] < 1e-4
    assert s["object_error_rms_m"] < 2e-3
    assert s["grasp_drift_max_m"] < 1e-5
    assert max(s["platform_error_rms_m"]) < 0.1
    assert s["estimator_covariance_max_eig"] <= sc.estimator["covariance_bound"] * (1 + 1e-12)
    r = res.rec
    assert np.abs(r["x_m"]).max() < sc.bounds.master_position_max_m
    assert all(np.isfinite(v).all() for v in r.values())


def test_force_feedback_baseline_fails_and_says_when_and_why(baseline):
    sc, res, s = baseline
    assert s["controller"] == "force-feedback"
    # the first measured force arrives a round trip (1 s) late; the loop then throws the target out
    assert 2 * DELAY_S < s["failed_at_s"] < 3.0
    assert "run.bounds.master_position_max_m" in s["failure"] and f"t = {s['failed_at_s']:.3f} s" in s["failure"]
    assert s["bounded"] is False and s["nonfinite_steps"] == 0
    assert s["duration_s"] == pytest.approx(s["failed_at_s"], abs=sc.dt_s)
    assert all(np.isfinite(v).all() for v in res.rec.values())
    assert s["force_prediction_lag_ms"] is None and "not measured" in s["lag_notes"]["force_prediction_lag_ms"]


def test_printed_target_impedance_fails_within_a_second():
    data = load_toml(SCENARIOS / "ch7_smms.toml")
    data["controller"]["target"] = {"literal": True}
    sc = arc_runner.parse_scenario(data, {"duration_s": 2.0})
    s = arc_runner.summarize(sc, arc_runner.simulate(sc, progress=False))
    assert s["failed_at_s"] is not None and s["failed_at_s"] < 1.0
    assert "x_md" in s["failure"]


def test_a_run_writes_the_figures_and_a_recording_with_blueprint_and_scene(tmp_path):
    data = load_toml(SCENARIOS / "ch7_smms.toml")
    s = arc_runner.run_scenario(data, source=SCENARIOS / "ch7_smms.toml", out_dir=tmp_path, overrides={"duration_s": 0.6})
    for name in ("fig7_2_human_input.png", "fig7_3_master_trajectories.png", "fig7_4_force_prediction.png",
                 "fig7_5_parameter_estimates.png", "fig7_6_object_forces.png", "fig7_7_object_trajectory.png",
                 "fig7_8_platform_errors.png", "run.rrd"):
        assert (tmp_path / name).stat().st_size > 1000, name
    assert (tmp_path / "summary.json").exists() and s["files"][-1] == "run.rrd"
    # the two site configs the run stepped, readable as a daemon reads them
    from hapbridge.bridge.config import load_site_config

    cfgs = {r: load_site_config(tmp_path / f"{r}.toml") for r in ("master", "slave")}
    assert cfgs["master"].channel == cfgs["slave"].channel == "arc" and cfgs["slave"].plant.team.n_robots == 3
    rrd = (tmp_path / "run.rrd").read_bytes()
    # the blueprint's view names and the entity paths (rerun stores these strings literally)
    for text in (b"slaves and object", b"human input F_h (N)", b"/world/bases", b"force/axis0/F_e_hat",
                 b"slaves/robot0/platform_error", b"estimate/0_B_e0/hat"):
        assert text in rrd, text
    assert b"robot3" not in rrd and b"axis2" not in rrd                  # numbered from 0
