"""Invalid mobile scenarios: ``hapbridge sim`` exits 2 with one line naming the key and the rule."""

import copy
from pathlib import Path

import pytest
import tomli_w

from hapbridge.cli import main
from hapbridge.validate import load_toml

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"


def broken(tmp_path, base, edit):
    data = copy.deepcopy(load_toml(SCENARIOS / base))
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


CASES = [
    ("ch6_scenario1.toml", set_in(["run", "duration"], 3.0), "run.duration", "unknown key"),
    ("ch6_scenario1.toml", set_in(["controller", "gain"], 3.0), "controller.gain", "unknown key"),
    ("ch6_scenario1.toml", lambda d: d["robots"][1].__setitem__("q0", [0.0, 0.0, 0.0, 0.0]),
     "robots[1].q0", "list of 5"),
    ("ch6_scenario1.toml", set_in(["graph", "laplacian"], [[1.0, -1.0, 0.0], [-1.0, 1.0, 0.0], [0.0, -1.0, 1.0]]),
     "graph.laplacian", "strongly connected"),
    ("ch6_scenario1.toml", set_in(["graph", "laplacian"], [[1.0, -1.0], [-1.0, 1.0]]),
     "graph.laplacian", "3 rows x 3 columns"),
    ("ch6_scenario1.toml", set_in(["formation", "ee_offsets_m"], [[0.0, 0.0, 0.0]] * 3),
     "formation.ee_offsets_m", "singular"),
    ("ch6_scenario1.toml", set_in(["formation", "platform_offsets_m"], [[0.0, 0.0]] * 2),
     "formation.platform_offsets_m", "3 rows x 2 columns"),
    ("ch6_scenario1.toml", set_in(["controller", "mode"], "backstepping"), "controller.mode", "must be one of"),
    ("ch6_scenario1.toml", set_in(["run", "controller"], "cooperative"), "run.controller", "use controller.mode"),
    ("ch6_scenario1.toml", lambda d: d.__setitem__("cooperative", {"k": 1.0}), "cooperative", "[controller] table"),
    ("ch6_scenario1.toml", set_in(["graph", "delay_s"], -1.0), "graph.delay_s", ">= 0"),
    ("ch6_scenario1.toml", set_in(["graph", "delay_s"], [[0.0, 0.5], [0.5, 0.0]]), "graph.delay_s", "3 rows x 3"),
    ("ch6_scenario1.toml", set_in(["object", "mass_kg"], 0.0), "object.mass_kg", "> 0"),
    ("ch6_scenario1.toml", set_in(["model", "link2_length_m"], -1.5), "model.link2_length_m", "> 0"),
    ("ch5_two_robots.toml", lambda d: d.__setitem__("graph", {"delay_s": 0.0}), "graph", "chapter-6 table"),
    ("ch5_two_robots.toml", lambda d: d["robots"].append({"q0": [0.0] * 5}), "robots", "two robots"),
    ("ch5_two_robots.toml", set_in(["controller", "k1"], "80"), "controller.k1", "finite number"),
    ("ch5_two_robots.toml", set_in(["controller", "heading_gain_per_s"], -1.0),
     "controller.heading_gain_per_s", ">= 0"),
]


@pytest.mark.parametrize("base, edit, key, rule", CASES, ids=[c[2] + ":" + c[3] for c in CASES])
def test_invalid_scenario_exits_2_with_one_line(tmp_path, capsys, base, edit, key, rule):
    p = broken(tmp_path, base, edit)
    code = main(["sim", str(p), "--out", str(tmp_path / "out"), "--no-figures", "--no-rrd"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert "\n" not in err and "Traceback" not in err
    assert key in err and rule in err, err
    assert not (tmp_path / "out" / "summary.json").exists()


def test_cli_controller_override_is_checked(tmp_path, capsys):
    code = main(["sim", str(SCENARIOS / "ch5_two_robots.toml"), "--out", str(tmp_path), "--controller", "tdpc"])
    assert code == 2
    assert "--controller" in capsys.readouterr().err


def test_cli_runs_a_short_mobile_scenario(tmp_path, capsys):
    code = main(["sim", str(SCENARIOS / "ch6_scenario2.toml"), "--out", str(tmp_path), "--duration", "0.3",
                 "--controller", "cooperative-consensus", "--no-figures", "--no-rrd"])
    assert code == 0
    assert (tmp_path / "summary.json").exists()
    out = capsys.readouterr().out
    assert out.startswith("verdict: PASS: bounded") and f"wrote {tmp_path}: summary.json" in out, out
