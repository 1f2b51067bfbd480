"""The exit-code table of docs/lab.md: the documented table is the code's, and each
status comes out of a real run that meets its cause: 2 a bad config, 3 a device that
cannot open, 4 a link that cannot open, 5 a control loop that crashed mid-run or a
safety rule that stopped it, 1 a demo whose audit says not passive, and a demo site's
own status passed on. (6, outputs that cannot be written, is
tests/bridge/runtime/test_faults.py::test_a_full_disk_stops_the_records_not_the_loop.)"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from pathlib import Path

import pytest
import tomli_w

from hapbridge import cli, errors
from hapbridge.bridge.config import parse_site_config
from hapbridge.bridge.launch import CONFIG_DIR
from hapbridge.bridge.runtime.daemon import Daemon
from hapbridge.cli import demo

ROOT = Path(__file__).resolve().parents[1]
FAULTY = ROOT / "tests" / "bridge" / "runtime" / "faulty_daemon.py"


def _documented() -> dict[int, str]:
    text = (ROOT / "docs" / "lab.md").read_text()
    section = text.split("## Exit codes", 1)[1].split("\n## ", 1)[0]
    rows = re.findall(r"^\| (\d+) \| ([^|]+) \|", section, flags=re.M)
    return {int(code): meaning.strip() for code, meaning in rows}


def test_the_documented_table_is_the_codes_table():
    table = _documented()
    assert set(table) == {0, 1, 2, 3, 4, 5, 6, 130}
    assert errors.RESULT_FAILED == 1
    for cls, code in ((errors.ConfigError, 2), (errors.UnknownDeviceTypeError, 2), (errors.MissingExtraError, 2),
                      (errors.DeviceError, 3), (errors.DeviceNotFoundError, 3), (errors.LinkError, 4),
                      (errors.SafetyError, 5), (errors.OutputError, 6)):
        assert cls.exit_code == code, cls
    assert "passive" in table[1] and "config" in table[2] and "device" in table[3].lower()
    assert "link" in table[4].lower() and "safety" in table[5] and "written" in table[6]


def test_a_demo_site_s_own_status_is_passed_on():
    assert errors.SiteExitError("x", 3).exit_code == 3
    assert errors.SiteExitError("x", 6).exit_code == 6
    assert errors.SiteExitError("killed", -9).exit_code == 5  # a signal: runtime
    assert errors.SiteExitError("odd", 1).exit_code == 5


def _site(tmp_path: Path, role: str = "master", **edits) -> Path:
    with (CONFIG_DIR / f"sim_{role}.toml").open("rb") as fh:
        d = tomllib.load(fh)
    d["link"] = {"kind": "inproc", "name": f"exit-{os.getpid()}-{tmp_path.name}"}
    d["loop"].update(wait_peer_s=0.0, priority=0)
    d["monitor"] = {"rerun": "off"}
    d["control_socket"] = f"{tempfile.mkdtemp(prefix='hbx')}/c.sock"
    for k, v in edits.items():
        d[k] = v
    p = tmp_path / f"{role}.toml"
    p.write_text(tomli_w.dumps(d))
    return p


def _run(tmp_path, path, *extra) -> int:
    return cli.main(["run", "--config", str(path), "--out", str(tmp_path / "out"), "--duration", "0.5", *extra])


def test_2_for_a_bad_config(tmp_path, capsys):
    assert _run(tmp_path, _site(tmp_path, session=-1)) == 2
    assert "session" in capsys.readouterr().err


def test_3_for_a_device_that_cannot_open(tmp_path, capsys):
    p = _site(tmp_path)
    d = tomllib.loads(p.read_text())
    for dev in d["devices"]:
        dev["type"] = "phantom-omni"
        dev["options"] = {"library_path": str(tmp_path / "libHD.so")}
    p.write_text(tomli_w.dumps(d))
    assert _run(tmp_path, p) == 3
    assert "libHD.so" in capsys.readouterr().err


def test_4_for_a_link_that_cannot_open(tmp_path, capsys):
    from hapbridge.bridge.launch import free_port

    p = _site(tmp_path, "slave", link={"kind": "zenoh", "mode": "client",
                                       "connect": [f"tcp/127.0.0.1:{free_port()}"]})
    assert _run(tmp_path, p) == 4
    assert "zenoh link (client" in capsys.readouterr().err


@pytest.mark.slow
def test_5_for_a_control_loop_that_crashed_mid_run(tmp_path):
    p = _site(tmp_path)
    flag = tmp_path / "crash-now"
    proc = subprocess.Popen([sys.executable, str(FAULTY), "run", "--config", str(p), "--out", str(tmp_path / "out"),
                             "--duration", "20"], env={**os.environ, "HB_FAULT_FLAG": str(flag), "HB_FAULT": "crash"},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t_end = time.monotonic() + 30
    while not (tmp_path / "out" / "stats.json").exists() and time.monotonic() < t_end:
        time.sleep(0.05)
    time.sleep(0.3)  # a few hundred steps
    flag.touch()
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 5, err
    assert "the control loop stopped on RuntimeError: injected driver bug" in err
    assert (tmp_path / "out" / "stats.json").is_file() and (tmp_path / "out" / "records.arrow").is_file()


def test_5_for_a_safety_rule_that_stopped_the_run(tmp_path):
    """The rule's trigger is set directly (a measured |dT/dt| above eps with on_delay_rate =
    "refuse" is tested at the site level); what is tested here is the daemon's answer."""
    cfg = parse_site_config(tomllib.loads(_site(tmp_path).read_text()), source=tmp_path / "x.toml",
                            overrides={"out_dir": str(tmp_path / "out"), "duration_s": 20.0})
    daemon = Daemon(cfg)

    def refuse_once_running():
        t_end = time.monotonic() + 20
        while (daemon.site is None or daemon.site.steps < 100) and time.monotonic() < t_end:
            time.sleep(0.01)
        daemon.site.sup.stop_reason = "delay rate above eps (on_delay_rate = refuse)"

    th = threading.Thread(target=refuse_once_running, daemon=True)
    th.start()
    with pytest.raises(errors.SafetyError) as info:
        daemon.execute(quiet=True)
    assert info.value.exit_code == 5 and "safety rule stopped the run" in str(info.value)
    assert daemon.stop_reason.startswith("delay rate above eps")


def test_the_demo_exits_1_when_the_audit_says_not_passive(monkeypatch, tmp_path):
    for passive, code in ((True, 0), (False, 1)):
        monkeypatch.setattr(demo, "main", lambda *a, _p=passive, **k: {"audit": {"passive": _p}, "stats": {}})
        assert cli.main(["demo", "--out", str(tmp_path)]) == code


@pytest.mark.slow
def test_the_demo_exits_with_the_status_of_a_site_whose_device_cannot_open(tmp_path, capsys):
    bad = {"devices": [{"name": f"slave-{i}", "type": "phantom-omni", "port": i, "axis": 0,
                        "options": {"library_path": str(tmp_path / "libHD.so")}} for i in range(2)]}
    with pytest.raises(errors.SiteExitError) as info:
        demo.main(tmp_path / "demo", duration_s=1.0, link="tcp", rerun="off", quiet=True, overrides={"slave": bad})
    assert info.value.exit_code == 3 and "libHD.so" in str(info.value)
