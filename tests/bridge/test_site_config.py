"""Site configs: the shipped examples load; bad ones exit 2 naming key, value and rule."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import tomli_w

from hapbridge.bridge import cli
from hapbridge.bridge.config import load_site_config
from hapbridge.bridge.demo import CONFIG_DIR

from .harness import load_template


@pytest.mark.parametrize("name", ["sim_master", "sim_slave", "lab_master", "lab_slave"])
def test_shipped_configs_load(name):
    cfg = load_site_config(CONFIG_DIR / f"{name}.toml")
    assert cfg.role in name
    assert len(cfg.devices) == 2
    assert cfg.controller.alpha_v.shape == (2, 2)


def _mut(role, fn):
    d = copy.deepcopy(load_template(role))
    fn(d)
    return d


def _set(path, value):
    def f(d):
        node = d
        *head, last = path
        for k in head:
            node = node[k]
        node[last] = value
    return f


BAD = [
    ("master", _set(["version"], 2), "version", "must be 1"),
    ("master", _set(["role"], "boss"), "role", "must be one of"),
    ("master", _set(["loop", "rate_hz"], -5.0), "loop.rate_hz", "must be > 0"),
    ("master", _set(["loop", "spin_us"], 1500.0), "loop.spin_us", "shorter than one period"),
    ("master", _set(["loop", "bogus"], 1), "loop.bogus", "unknown key"),
    ("master", _set(["controller", "mode"], "magic"), "controller.mode", "must be one of"),
    ("master", _set(["controller", "eps"], 2.5), "controller.eps", "must be < 2"),
    ("master", _set(["controller", "alpha_f"], [[0.5, 0.5, 0.5], [0.5, 0.5, 0.5]]), "controller.alpha_f", "rows x"),
    # the thesis' 2 masters / 3 slaves example fails the per-port test (slaves 2 and 3: 1.02, 1.23)
    ("slave", lambda d: (d["controller"].update(alpha_f=[[0.3, 0.3, 0.4], [0.4, 0.5, 0.5]],
                                                  alpha_v=[[0.5, 0.5], [0.5, 0.5], [0.5, 0.5]]),
                         d["devices"].append(dict(d["devices"][1], name="slave-2", port=2))),
     "alpha_f", "per-port passivity condition"),
    ("master", lambda d: d["devices"].pop(), "devices", "needs 2 devices"),
    ("master", _set(["devices", 1, "port"], 0), "devices.port", "each once"),
    ("master", _set(["devices", 0, "axis"], 5), "devices[0].axis", "must be <= 2"),
    ("master", _set(["devices", 0, "type"], "no-such-device"), "no-such-device", "unknown device type"),
    ("master", _set(["devices", 0, "options", "mass_kg"], -1.0), "mass_kg", "> 0"),
    ("master", _set(["delay"], {"forward": {"kind": "constant", "value_s": 0.1}}), "delay.forward", "other site"),
    ("slave", _set(["delay"], {"forward": {"kind": "constant", "value_s": -0.1}}), "value_s", ">= 0"),
    ("slave", _set(["delay"], {"forward": {"kind": "warp"}}), "kind", "must be one of"),
    ("master", _set(["safety", "watchdog_ms"], 0.0), "safety.watchdog_ms", "must be > 0"),
    # an emulated profile faster than eps, with on_delay_rate = "refuse"
    ("slave", lambda d: (d["controller"].update(eps=0.2), d["safety"].update(on_delay_rate="refuse"),
                         d.update(delay={"forward": {"kind": "sines", "offset_s": 0.1, "terms": [[0.05, 10.0]]}})),
     "controller.eps", "exceeds controller.eps"),
    ("master", _set(["safety", "on_delay_rate"], "ignore"), "safety.on_delay_rate", "must be one of"),
    ("master", _set(["monitor", "rerun"], "tv"), "monitor.rerun", "must be one of"),
    ("master", _set(["link", "kind"], "pigeon"), "link.kind", "must be one of"),
    ("master", _set(["link"], "tcp"), "link", "must be a table"),
]


@pytest.mark.parametrize("role,mutate,key,rule", BAD, ids=[b[2] + ":" + b[3][:12] for b in BAD])
def test_bad_site_config_exits_2_naming_key_and_rule(tmp_path, capsys, role, mutate, key, rule):
    path = tmp_path / "site.toml"
    path.write_text(tomli_w.dumps(_mut(role, mutate)))
    code = cli.main(["run", "--config", str(path), "--out", str(tmp_path / "out"), "--duration", "0.2"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "error:" in err and key in err and rule in err, err
    assert "Traceback" not in err


def test_missing_and_malformed_files_exit_2(tmp_path, capsys):
    assert cli.main(["run", "--config", str(tmp_path / "nope.toml")]) == 2
    assert "does not exist" in capsys.readouterr().err
    p = tmp_path / "broken.toml"
    p.write_text("version = = 1\n")
    assert cli.main(["run", "--config", str(p)]) == 2
    assert "not valid TOML" in capsys.readouterr().err


def test_stop_without_a_daemon_exits_2(tmp_path, capsys):
    assert cli.main(["stop", "--socket", str(tmp_path / "none.sock")]) == 2
    assert "no daemon control socket" in capsys.readouterr().err


def test_audit_of_a_folder_without_records_exits_2(tmp_path, capsys):
    (tmp_path / "m").mkdir()
    (tmp_path / "s").mkdir()
    assert cli.main(["audit", str(tmp_path / "m"), str(tmp_path / "s")]) == 2
    assert "records.npz" in capsys.readouterr().err
