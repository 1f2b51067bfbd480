"""Logging: terminal and journald formats, zenoh's Rust log routed into it, and
``daemon.log`` in a hand-started run's output folder (never written twice when the
demo already sends the daemon's output there)."""

from __future__ import annotations

import io
import logging
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import tomli_w

from hapbridge import cli, logs
from hapbridge.bridge.launch import CONFIG_DIR

TERMINAL_LINE = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d{3} (DEBUG|INFO|WARNING|ERROR) [\w.]+: ")


@pytest.fixture(autouse=True)
def _restore_logging():
    yield
    logs.configure("INFO")


def test_a_terminal_line_has_a_timestamp_level_and_module():
    buf = io.StringIO()
    logs.configure("INFO", stream=buf)
    logging.getLogger("hapbridge.bridge.runtime.daemon").warning("no peer after %g s", 10)
    logging.getLogger("hapbridge.bridge.runtime.daemon").debug("not shown at INFO")
    (line,) = buf.getvalue().splitlines()
    assert TERMINAL_LINE.match(line), line
    assert line.endswith("WARNING bridge.runtime.daemon: no peer after 10 s")


def test_under_journald_a_line_has_the_syslog_priority_and_no_timestamp(tmp_path, monkeypatch):
    with (tmp_path / "journal-stream").open("w+") as stream:
        st = os.fstat(stream.fileno())
        monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")
        assert logs.under_journald(stream)
        logs.configure("INFO", stream=stream)
        logging.getLogger("hapbridge.drivers.falcon.device").warning("firmware check failed, retrying")
        logging.getLogger("zenoh").info("zenoh::net::runtime: Using ZID: 1234")
        logs.report_error("hapbridge run: error: devices[0] ...", stream=stream)
        stream.seek(0)
        lines = stream.read().splitlines()
    assert lines == ["<4>drivers.falcon.device: firmware check failed, retrying",
                     "<6>zenoh: zenoh::net::runtime: Using ZID: 1234",
                     "<3>hapbridge run: error: devices[0] ..."]


def test_journal_stream_of_another_file_is_not_journald(tmp_path, monkeypatch):
    other = os.stat(tmp_path)
    monkeypatch.setenv("JOURNAL_STREAM", f"{other.st_dev}:{other.st_ino}")
    with (tmp_path / "f").open("w") as stream:
        assert not logs.under_journald(stream)


def test_the_log_file_is_skipped_when_the_output_already_goes_there(tmp_path):
    path = tmp_path / "daemon.log"
    with path.open("w") as redirected:
        assert logs.same_file(redirected, path)
        assert logs.log_to_file(path, stream=redirected) is False
    other = io.StringIO()
    logs.configure("INFO", stream=other)
    assert logs.log_to_file(path, stream=other) is True
    logging.getLogger("hapbridge.x").info("into the file")
    logs.report_error("hapbridge x: error: the closing line")
    logs.close_files()
    lines = path.read_text().splitlines()
    assert len(lines) == 2 and all(TERMINAL_LINE.match(x) for x in lines), lines
    assert lines[1].endswith("ERROR cli: hapbridge x: error: the closing line")


def _site(tmp_path: Path, **devices_options) -> Path:
    import tomllib

    with (CONFIG_DIR / "sim_master.toml").open("rb") as fh:
        d = tomllib.load(fh)
    d["link"] = {"kind": "inproc", "name": f"logs-{os.getpid()}-{tmp_path.name}"}
    d["loop"].update(wait_peer_s=0.05, priority=0)
    d["monitor"] = {"rerun": "off", "record": False}
    d["control_socket"] = str(Path(os.environ.get("TMPDIR", "/tmp")) / f"hbl-{os.getpid()}-{tmp_path.name[-8:]}.sock")
    for dev in d["devices"]:
        dev.update(devices_options)
    p = tmp_path / "site.toml"
    p.write_text(tomli_w.dumps(d))
    return p


def test_a_run_by_hand_writes_daemon_log_in_its_output_folder(tmp_path, capsys):
    out = tmp_path / "out"
    assert cli.main(["run", "--config", str(_site(tmp_path)), "--out", str(out), "--duration", "0.3",
                     "--quiet"]) == 0
    err = capsys.readouterr().err
    text = (out / "daemon.log").read_text()
    assert "no peer after 0.05 s" in err
    assert text.count("no peer after 0.05 s") == 1 and TERMINAL_LINE.match(text.splitlines()[0]), text


def test_a_run_that_fails_on_its_devices_logs_the_error_into_daemon_log(tmp_path, capsys):
    site = _site(tmp_path, type="sensorized", options={
        "device": {"type": "point-mass"},
        "force_sensor": {"type": "force-sensor-serial", "port": "/dev/hapbridge-none", "raw_counts": True}})
    out = tmp_path / "out"
    assert cli.main(["run", "--config", str(site), "--out", str(out), "--duration", "0.3"]) == 3
    assert "/dev/hapbridge-none" in capsys.readouterr().err
    last = (out / "daemon.log").read_text().splitlines()[-1]
    assert "ERROR cli: hapbridge run: error:" in last and "/dev/hapbridge-none" in last


def test_a_refused_run_creates_no_log(tmp_path):
    out = tmp_path / "out"
    (tmp_path / "blocker").write_text("")
    assert cli.main(["run", "--config", str(_site(tmp_path)), "--out", str(tmp_path / "blocker" / "out")]) == 2
    assert not out.exists()


def test_the_demo_redirect_is_not_written_twice(tmp_path):
    """``hapbridge demo`` (launch.SiteProcess) sends a site's stdout and stderr into
    OUT/daemon.log; the daemon must not open the same file again."""
    out = tmp_path / "out"
    out.mkdir()
    log = out / "daemon.log"
    with log.open("w") as fh:
        rc = subprocess.call([sys.executable, "-m", "hapbridge.cli", "run", "--config", str(_site(tmp_path)),
                              "--out", str(out), "--duration", "0.3"], stdout=fh, stderr=subprocess.STDOUT)
    text = log.read_text()
    assert rc == 0, text
    # the log line once (the closing verdict may quote it; that is no second log line)
    assert sum("WARNING" in line and "no peer after 0.05 s" in line for line in text.splitlines()) == 1, text
    assert "hapbridge run (master):" in text  # the summary on stdout lands there too


def test_zenoh_log_lines_reach_the_logging_handlers_and_stdout_keeps_working(tmp_path):
    script = textwrap.dedent("""
        import time, zenoh
        from hapbridge import logs
        logs.configure("INFO")
        assert logs.route_zenoh("info")
        c = zenoh.Config()
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
        s = zenoh.open(c)
        s.close()
        time.sleep(0.3)   # the forwarding thread reads the pipe
        print("summary on stdout")
        """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "summary on stdout"
    zenoh_lines = [x for x in r.stderr.splitlines() if " zenoh: " in x]
    assert zenoh_lines, r.stderr
    assert all(TERMINAL_LINE.match(x) for x in zenoh_lines), zenoh_lines
    assert any(re.search(r" INFO zenoh: zenoh::[\w:]+: ", x) for x in zenoh_lines), zenoh_lines
    assert "\x1b[" not in r.stderr  # zenoh's colours are stripped


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_a_log_file_on_a_full_disk_stops_with_one_line_and_no_traceback(capsys):
    buf = io.StringIO()
    logs.configure("INFO", stream=buf)
    assert logs.log_to_file(Path("/dev/full"), stream=buf)  # every write: ENOSPC
    for k in range(3):
        logging.getLogger("hapbridge.bridge.runtime.monitor").error("recording stopped %d", k)
    logs.report_error("hapbridge run: error: outputs ...")
    logs.close_files()
    err = capsys.readouterr().err
    assert "Traceback" not in err and "Logging error" not in err
    assert err.count("/dev/full stopped") == 1, err
    assert buf.getvalue().count("recording stopped") == 3  # the terminal still gets every line
