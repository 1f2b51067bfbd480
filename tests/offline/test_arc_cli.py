"""Invalid chapter-7 scenarios: ``hapbridge sim`` exits 2 with one line naming the key, the value and the rule."""

import copy
import json
from pathlib import Path

import pytest
import tomli_w

from hapbridge.cli import main
from hapbridge.validate import load_toml

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"
BASE = "ch7_smms.toml"


def broken(tmp_path, edit):
    data = copy.deepcopy(load_toml(SCENARIOS / BASE))
    edit(data)
    p = tmp_path / "bad.toml"
    p.write_bytes(tomli_w.dumps(data).encode())
    return p


def set_in(path, value):
    def edit(d):
        *head, last = path
        for k in head:
            d = d[k]
        d[last] = value
    return edit


def drop(path):
    def edit(d):
        *head, last = path
        for k in head:
            d = d[k]
        del d[last]
    return edit


CASES = [
    (set_in(["controller", "mode"], "tdpc-switching"), "controller.mode", "'tdpc-switching'", "must be one of"),
    (set_in(["run", "duration"], 3.0), "run.duration", "3.0", "unknown key"),
    (lambda d: d.__setitem__("format", 1), "format", "1", "unknown key"),
    (drop(["version"]), "version", "None", "is required"),
    (set_in(["run", "dt_s"], 0.01), "run.dt_s", "0.01", "<= 0.005"),
    (set_in(["delay", "forward", "kind"], "banana"), "delay.forward.kind", "'banana'", "must be one of"),
    (set_in(["delay", "backward", "value_s"], -0.5), "delay.backward.value_s", "-0.5", ">= 0"),
    (set_in(["controller", "estimator", "damping_initial_ns_per_m"], [120.0, 0.0]),
     "controller.estimator.damping_initial_ns_per_m", "[120.0, 0.0]", "outside [0.0, 100.0]"),
    (set_in(["controller", "estimator", "sign"], "minus"), "controller.estimator.sign", "'minus'", "must be one of"),
    (set_in(["controller", "target", "literal"], True), "controller.target.damping_ns_per_m", "[10.0, 50.0]",
     "cannot be combined with literal = true"),
    (set_in(["controller", "master", "k_p_ns_per_m"], [75.0]), "controller.master.k_p_ns_per_m", "[75.0]",
     "list of 2 numbers"),
    (set_in(["controller", "slave", "distribution_weights"], [1.0, 1.0]), "controller.slave.distribution_weights",
     "[1.0, 1.0]", "list of 3 numbers"),
    (set_in(["controller", "bases", "k_pv_per_s"], "ten"), "controller.bases.k_pv_per_s", "'ten'", "finite number"),
    (set_in(["object", "task_axes"], ["x", "y"]), "object.task_axes", "['x', 'y']", 'including "z"'),
    (lambda d: d["robots"][1].__setitem__("q0", [0.0, 0.0, 0.0, 0.0]), "robots[1].q0", "[0.0, 0.0, 0.0, 0.0]",
     "list of 5"),
    (lambda d: d["robots"][2].__setitem__("q0", [-0.9, -1.7, 1.047198, 0.0, -0.339837]), "robots[2].q0",
     "[-0.9, -1.7", "within 1 mm"),
    (set_in(["environment", "damping_ns_per_m"], [50.0]), "environment.damping_ns_per_m", "[50.0]", "list of 2"),
    (set_in(["graph", "laplacian"], [[1.0, -1.0, 0.0], [-1.0, 1.0, 0.0], [0.0, -1.0, 1.0]]), "graph.laplacian",
     "[[1.0, -1.0, 0.0]", "strongly connected"),
    (set_in(["master", "options", "operator", "kind"], "wave"), "master.options.operator.kind", "'wave'",
     "must be one of"),
    (set_in(["master", "options", "link_masses_kg"], [1.0, 0.0]), "master.options.link_masses_kg", "[1.0, 0.0]",
     "both entries must be > 0"),
    (set_in(["master"], {"type": "point-mass"}), "master.type", "'point-mass'", "2 sensed and actuated axes"),
    (set_in(["master"], {"type": "force-sensor-serial"}), "master.options(force-sensor-serial)", "{}",
     "missing 1 required positional argument: 'port'"),
]


@pytest.mark.parametrize("edit, key, value, rule", CASES, ids=[c[1] + ":" + c[3] for c in CASES])
def test_invalid_scenario_exits_2_with_one_line(tmp_path, capsys, edit, key, value, rule):
    p = broken(tmp_path, edit)
    code = main(["sim", str(p), "--out", str(tmp_path / "out"), "--no-figures", "--no-rrd"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert "\n" not in err and "Traceback" not in err
    assert f"{key} = {value}" in err and rule in err, err
    assert not (tmp_path / "out" / "summary.json").exists()


def test_controller_flag_takes_the_mode_names(tmp_path, capsys):
    code = main(["sim", str(SCENARIOS / BASE), "--out", str(tmp_path), "--controller", "tdpc-switching"])
    assert code == 2
    err = capsys.readouterr().err
    assert "--controller = 'tdpc-switching'" in err and "['arc', 'force-feedback']" in err


def test_cli_runs_a_short_arc_scenario_with_every_contract_key(tmp_path, capsys):
    code = main(["sim", str(SCENARIOS / "ch7_smms_varying_delay.toml"), "--out", str(tmp_path), "--duration", "0.3",
                 "--no-figures", "--no-rrd"])
    assert code == 0
    out = capsys.readouterr().out
    assert out.startswith("verdict: PASS: bounded") and f"wrote {tmp_path}: summary.json" in out, out
    s = json.loads((tmp_path / "summary.json").read_text())
    for key in ("controller", "duration_s", "delay_s", "theta_e_true", "theta_e_final", "theta_e_error_final",
                "theta_e_within_bounds", "force_prediction_rms_n", "force_prediction_lag_ms",
                "force_prediction_lead_ms", "raw_force_lag_ms", "master_error_rms_m", "object_error_rms_m",
                "internal_force_rms_n", "platform_error_rms_m", "pe_min_eig", "bounded", "nonfinite_steps",
                "grasp_drift_max_m", "wall_time_s", "realtime_factor", "failed_at_s", "failure"):
        assert key in s, key
    assert s["controller"] == "arc" and s["failure"] is None and s["bounded"] is True
    assert s["duration_s"] == pytest.approx(0.3)
    assert s["lag_notes"]["force_prediction_lag_ms"].startswith("not measured")   # too short, and it says so


def test_operator_trace_file_is_read_relative_to_the_scenario(tmp_path, capsys):
    (tmp_path / "push.csv").write_text("t_s,f_0_n,f_1_n\n0.0,0.0,0.0\n1.0,0.5,1.0\n")
    p = broken(tmp_path, set_in(["master", "options", "operator"], {"kind": "trace", "file": "push.csv"}))
    code = main(["sim", str(p), "--out", str(tmp_path / "out"), "--duration", "0.2", "--no-figures", "--no-rrd"])
    assert code == 0, capsys.readouterr().err
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["failure"] is None
