"""Site configs: the shipped examples load; bad ones exit 2 naming key, value and rule."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import tomli_w

from hapbridge import cli
from hapbridge.bridge.config import load_site_config
from hapbridge.bridge.launch import CONFIG_DIR
from hapbridge.errors import ConfigError

from .runtime.harness import load_template


@pytest.mark.parametrize("name", ["sim_master", "sim_slave", "lab_master", "lab_slave"])
def test_shipped_configs_load(name):
    cfg = load_site_config(CONFIG_DIR / f"{name}.toml")
    assert cfg.role in name
    assert len(cfg.devices) == 2
    assert cfg.controller.alpha_v.shape == (2, 2)


def test_the_spin_window_follows_the_scheduler_unless_set(tmp_path):
    """Unset, the loop spins 50 us under SCHED_FIFO and 200 us under the normal scheduler
    (docs/realtime.md), at most half a period; a configured window is taken as it is."""
    from hapbridge.bridge.config import LoopConfig

    shipped = load_site_config(CONFIG_DIR / "sim_master.toml").loop
    assert shipped.spin_us is None
    assert (shipped.spin_ns(fifo=True), shipped.spin_ns(fifo=False)) == (50_000, 200_000)
    assert LoopConfig(rate_hz=20_000.0).spin_ns(fifo=False) == 25_000
    assert LoopConfig(spin_us=120.0).spin_ns(fifo=True) == LoopConfig(spin_us=120.0).spin_ns(fifo=False) == 120_000
    d = _mut("master", lambda d: d["loop"].update(spin_us=0.0))
    path = tmp_path / "m.toml"
    path.write_text(tomli_w.dumps(d))
    assert load_site_config(path).loop.spin_ns(fifo=True) == 0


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
    # on a master site both matrices fit its 2 devices (masters); they disagree on the slaves: both named
    ("master", _set(["controller", "alpha_f"], [[0.5, 0.5, 0.5], [0.5, 0.5, 0.5]]), "controller.alpha_f",
     "gives 3 slaves but alpha_v (2 x 2) gives 2"),
    # alpha_v of the wrong shape is named, with the shape it must have for the 2 devices listed (issue 21)
    ("master", _set(["controller", "alpha_v"], [[0.5, 0.5, 0.5], [0.5, 0.5, 0.5]]), "controller.alpha_v",
     "must be 2 rows (slaves) x 2 columns (masters), the transpose shape of alpha_f (2 x 2; this master site lists "
     "2 device(s), one per master port); it is 2 x 3"),
    ("slave", _set(["controller", "alpha_f"], [[0.5, 0.5, 0.5], [0.5, 0.5, 0.5]]), "controller.alpha_f",
     "must be 2 rows (masters) x 2 columns (slaves), the transpose shape of alpha_v (2 x 2; this slave site lists "
     "2 device(s), one per slave port); it is 2 x 3"),
    ("slave", _set(["controller", "alpha_v"], [[0.5, 0.5], [0.5]]), "controller.alpha_v",
     "must be a matrix of n_s rows (one per slave) x n_m columns (one per master)"),
    ("master", _set(["safety", "watchdog_msec"], 50.0), "safety.watchdog_msec",
     "unknown key; did you mean watchdog_ms? known keys here:"),
    ("master", _set(["devices", 0, "options", "mas_kg"], 1.0), "mas_kg", "did you mean mass_kg?"),
    ("master", _set(["devices", 0, "type"], "point-mas"), "point-mas", "did you mean point-mass?"),
    ("master", _set(["link", "listn"], "127.0.0.1:7000"), "link.listn", "did you mean listen?"),
    ("master", _set(["link", "kind"], "tpc"), "link.kind",
     "must be one of ['inproc', 'tcp', 'zenoh']; did you mean tcp?"),
    ("master", _set(["devices", 0, "name"], " "), "devices[0].name", "must not be empty"),
    ("master", _set(["safety", "watchdog_ms"], 1e308), "safety.watchdog_ms", "must be <= 60000.0"),
    # the thesis' 2 masters / 3 slaves example fails the per-port test (slaves 1 and 2: 1.02, 1.23)
    ("slave", lambda d: (d["controller"].update(alpha_f=[[0.3, 0.3, 0.4], [0.4, 0.5, 0.5]],
                                                  alpha_v=[[0.3, 0.3], [0.4, 0.4], [0.5, 0.5]]),
                         d["devices"].append(dict(d["devices"][1], name="slave-2", port=2))),
     "controller.alpha_f", "slave 1 gives 1.02, slave 2 gives 1.23"),
    # ... and is accepted, with a warning, when the config opts in to the thesis' condition
    ("slave", _set(["controller", "accept_aggregate"], True), "controller.accept_aggregate",
     'use controller.weights_condition = "aggregate"'),
    ("master", _set(["controller", "weights_condition"], "loose"), "controller.weights_condition", "must be one of"),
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
    # inputs that escaped the validators of the first daemon
    ("master", _set(["loop", "rate_hz"], 0.01), "loop.rate_hz", "100 .. 20000 Hz"),
    ("master", _set(["loop", "duration_s"], 1e300), "loop.duration_s", "30 days"),
    ("master", _set(["controller", "alpha_f"], [[0.5, -0.5], [0.5, 0.5]]), "controller.alpha_f", "must be >= 0"),
    ("master", _set(["out_dir"], 123), "out_dir", "must be a string"),
    ("master", _set(["loop", "stall_periods"], 1), "loop.stall_periods", ">= 2"),
    ("master", _set(["devices", 0, "max_force_step_n"], 0.0), "devices[0].max_force_step_n", "> 0"),
    ("master", _set(["link", "psk_file"], "/nonexistent/lab.psk"), "link.psk_file", "existing key file"),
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


def test_a_huge_unknown_key_gives_a_short_error_line(tmp_path, capsys):
    data = load_template("master")
    data["k" * 200_000] = 1  # within the size cap (validate.MAX_TOML_BYTES)
    path = tmp_path / "site.toml"
    path.write_text(tomli_w.dumps(data))
    code = cli.main(["run", "--config", str(path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and "unknown key" in err and len(err) < 2000 and "200000 characters" in err


def test_overrides_are_checked_too(tmp_path, capsys):
    path = tmp_path / "site.toml"
    path.write_text(tomli_w.dumps(load_template("master")))
    for dur in ("1e300", "nan", "-1"):
        assert cli.main(["run", "--config", str(path), "--out", str(tmp_path / "o"), "--duration", dur]) == 2
        err = capsys.readouterr().err
        assert "--duration" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()  # refused before anything was created


def test_flags_override_keys_the_file_also_sets(tmp_path):
    """``--control-socket`` and ``--out`` (the systemd unit passes both) override a config
    that sets ``control_socket`` and ``out_dir`` itself; the file's keys are still known."""
    data = load_template("master")
    data["control_socket"] = str(tmp_path / "file.sock")
    data["out_dir"] = str(tmp_path / "file-out")
    path = tmp_path / "site.toml"
    path.write_text(tomli_w.dumps(data))
    cfg = load_site_config(path, overrides={"control_socket": str(tmp_path / "flag.sock"),
                                            "out_dir": str(tmp_path / "flag-out")})
    assert cfg.control_socket == tmp_path / "flag.sock" and cfg.out_dir == tmp_path / "flag-out"
    assert load_site_config(path).control_socket == tmp_path / "file.sock"


@pytest.mark.parametrize("command", ["run", "sim"])
def test_a_config_that_is_not_utf8_text_exits_2(tmp_path, capsys, command):
    path = tmp_path / "latin1.toml"
    path.write_bytes('title = "Großmutter \xe9"\n'.encode("latin-1"))
    args = ["run", "--config", str(path)] if command == "run" else ["sim", str(path), "--out", str(tmp_path / "o")]
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert "not UTF-8" in err and len(err.strip().splitlines()) == 1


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
    assert "records.arrow" in capsys.readouterr().err


# short output/socket paths (pytest's tmp paths under xdist exceed the unix socket limit); nothing is written
_SHORT = {"out_dir": "/tmp/hb-cfgtest-unused", "control_socket": "/tmp/hb-cfgtest-unused.sock"}


def test_relative_device_option_paths_resolve_against_the_config_folder(tmp_path, monkeypatch):
    d = load_template("master")
    d["devices"][0]["options"].update(
        calibration_file="calib/a.toml", library_path="lib/libHD.so", firmware_file="/abs/fw.bin",
        port_name="not/a/path", count_file=3,
        nested={"deeper": [{"file": "traces/x.csv"}], "home_path": "~/h"},
    )
    d["devices"][0]["options"]["operator"] = {"kind": "spring", "reference": {"kind": "trace", "file": "op.csv"}}
    cfg_dir = tmp_path / "site"
    cfg_dir.mkdir()
    (cfg_dir / "m.toml").write_text(tomli_w.dumps(d))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # the working directory must not matter
    o = load_site_config(Path("../site/m.toml"), overrides=_SHORT).devices[0].options
    base = cfg_dir.resolve()
    assert o["calibration_file"] == str(base / "calib/a.toml")
    assert o["library_path"] == str(base / "lib/libHD.so")
    assert o["firmware_file"] == "/abs/fw.bin"  # absolute: kept
    assert o["port_name"] == "not/a/path"  # not a path key: untouched
    assert o["count_file"] == 3  # not a string: left for the device to refuse
    assert o["nested"]["deeper"][0]["file"] == str(base / "traces/x.csv")
    assert o["nested"]["home_path"] == str(Path("~/h").expanduser())
    assert o["operator"]["reference"]["file"] == str(base / "op.csv")
    assert o["mass_kg"] == d["devices"][0]["options"]["mass_kg"]


def test_operator_trace_next_to_the_config_is_found_from_another_directory(tmp_path, monkeypatch, capsys):
    """End to end through the device: a relative trace file of a point-mass operator."""
    from hapbridge.drivers import registry

    d = load_template("master")
    (tmp_path / "traces").mkdir()
    (tmp_path / "traces" / "hand.csv").write_text("t_s,x_m\n0.0,0.0\n1.0,0.01\n")
    d["devices"][0]["options"]["operator"] = {"stiffness_n_per_m": 100.0, "damping_ns_per_m": 1.0,
                                              "reference": {"kind": "trace", "file": "traces/hand.csv"}}
    (tmp_path / "m.toml").write_text(tomli_w.dumps(d))
    monkeypatch.chdir(tmp_path / "traces")  # a relative "traces/hand.csv" would not exist from here
    cfg = load_site_config(tmp_path / "m.toml", overrides=_SHORT)
    dev = cfg.devices[0]
    registry.create(dev.type, dev.options)  # raises ConfigError if the file is not found
    # the control: the same options unresolved, from this working directory, do not find it
    with pytest.raises(ConfigError, match="reference.file.*cannot be read"):
        registry.create(dev.type, d["devices"][0]["options"])


def test_lab_master_loads_and_opening_an_omni_without_openhaptics_names_libhd():
    """Built from the shipped config; opening (where libHD is needed) fails with a clear error.
    (Through ``hapbridge run`` the same error comes after loop.wait_peer_s, as devices open then.)"""
    from hapbridge.drivers import registry
    from hapbridge.errors import HapbridgeError

    cfg = load_site_config(CONFIG_DIR / "lab_master.toml")
    dev = registry.create(cfg.devices[0].type, cfg.devices[0].options)
    try:
        with pytest.raises(HapbridgeError, match="libHD.so.*library_path"):
            dev.open()
    finally:
        dev.close()


def test_lab_slave_stops_at_the_firmware_file_resolved_next_to_the_config(tmp_path, capsys):
    code = cli.main(["run", "--config", str(CONFIG_DIR / "lab_slave.toml"), "--out", str(tmp_path / "out"),
                     "--duration", "0.1"])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err, err
    # the firmware file, resolved next to the config (not in the working directory)
    assert str((CONFIG_DIR / "nvent_firmware.bin").resolve()) in err and "firmware_file" in err, err


def test_lab_slave_names_the_missing_calibration_file_next_to_the_config(tmp_path, capsys):
    """With the firmware in place, the next missing file is the first sensor's calibration."""
    import shutil

    shutil.copy(CONFIG_DIR / "lab_slave.toml", tmp_path / "lab_slave.toml")
    (tmp_path / "nvent_firmware.bin").write_bytes(bytes(range(256)) * 4)  # a stand-in image: only its presence matters here
    cfg = load_site_config(tmp_path / "lab_slave.toml")
    for dev in cfg.devices:
        assert dev.options["force_sensor"]["calibration_file"].startswith(str(tmp_path.resolve() / "calib"))
    code = cli.main(["run", "--config", str(tmp_path / "lab_slave.toml"), "--out", str(tmp_path / "out"),
                     "--duration", "0.1"])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err, err
    assert "calibration_file" in err and str(tmp_path.resolve() / "calib" / "slave1_force.toml") in err, err
    assert "does not exist" in err, err


def test_link_tls_files_resolve_against_the_config_folder(tmp_path, monkeypatch):
    d = load_template("master")
    d["link"] = {"kind": "zenoh", "tls": {"root_ca": "pki/ca.pem", "cert": "/etc/abs.pem", "key": "pki/k.pem"}}
    (tmp_path / "m.toml").write_text(tomli_w.dumps(d))
    monkeypatch.chdir("/")
    tls = load_site_config(tmp_path / "m.toml", overrides=_SHORT).link["tls"]
    assert tls == {"root_ca": str(tmp_path.resolve() / "pki/ca.pem"), "cert": "/etc/abs.pem",
                   "key": str(tmp_path.resolve() / "pki/k.pem")}


def test_link_kind_defaults_to_zenoh(tmp_path):
    d = copy.deepcopy(load_template("master"))
    d["link"] = {"mode": "peer", "listen": ["tcp/127.0.0.1:7999"]}
    p = tmp_path / "m.toml"
    p.write_text(tomli_w.dumps(d))
    assert load_site_config(p).link["kind"] == "zenoh"
    d["link"] = "zenoh"
    p.write_text(tomli_w.dumps(d))
    with pytest.raises(ConfigError, match="link"):
        load_site_config(p)


def test_the_example_in_the_config_docstring_loads():
    """The example a reader copies from hapbridge.bridge.config must be a valid config."""
    import textwrap
    import tomllib

    from hapbridge.bridge import config

    doc = config.__doc__
    start = doc.index("Example (master site)::") + len("Example (master site)::")
    lines = []
    for line in doc[start:].splitlines()[1:]:
        if line and not line.startswith("    "):
            break
        lines.append(line)
    cfg = config.parse_site_config(tomllib.loads(textwrap.dedent("\n".join(lines))), source=Path("example.toml"))
    assert cfg.role == "master" and cfg.n_local == 1 and cfg.link["kind"] == "tcp"
    assert cfg.delay == {"kind": "constant", "value_s": 0.05}


def test_thesis_weights_are_accepted_with_a_warning_when_the_config_opts_in():
    from hapbridge.bridge.config import check_controller_weights, parse_site_config

    data = load_template("slave")
    data["controller"].update(alpha_f=[[0.3, 0.3, 0.4], [0.4, 0.5, 0.5]], alpha_v=[[0.3, 0.3], [0.4, 0.4], [0.5, 0.5]],
                              weights_condition="aggregate")
    data["devices"].append(dict(data["devices"][1], name="slave-2", port=2))
    cfg = parse_site_config(data, source=Path("x.toml"))
    (warning,) = check_controller_weights(cfg.controller, "slave")
    assert "slave 1 gives 1.02" in warning and "running anyway" in warning
