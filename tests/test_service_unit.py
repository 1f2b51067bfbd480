"""The systemd unit template, up to what can be run without systemd as PID 1:
``systemd-analyze verify`` (where installed), and its ExecStart line run as systemd
would run it (specifiers and ``$$`` expanded, Environment= set, the runtime and
state directories made, NOTIFY_SOCKET and WATCHDOG_USEC given): the main process
itself sends READY=1 (NotifyAccess=main: checked by the sender's credentials), the
control socket is in the runtime directory, the run folder is named by the start
time, and SIGTERM ends it with STOPPING=1 and exit 0."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import tomllib
from importlib import resources
from pathlib import Path

import pytest
import tomli_w

from hapbridge.bridge.launch import CONFIG_DIR
from hapbridge.bridge.runtime.control_socket import request

UNIT = resources.files("hapbridge") / "systemd" / "hapbridge@.service"


def _unit() -> dict[str, list[str]]:
    """``{key: [values]}`` of every section (systemd allows a key more than once)."""
    out: dict[str, list[str]] = {}
    for raw in UNIT.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";", "[")):
            continue
        key, _, value = line.partition("=")
        out.setdefault(key.strip(), []).append(value.strip())
    return out


def test_the_unit_declares_notify_watchdog_limits_and_the_device_groups():
    u = _unit()
    assert u["Type"] == ["notify"] and u["NotifyAccess"] == ["main"]
    assert u["WatchdogSec"] == ["2s"] and u["Restart"] == ["on-failure"]
    assert u["LimitRTPRIO"] == ["90"] and u["LimitMEMLOCK"] == ["infinity"]
    assert set(u["SupplementaryGroups"][0].split()) == {"plugdev", "dialout"}  # as udev/99-hapbridge.rules
    assert u["RestartPreventExitStatus"] == ["2 6"]  # configuration and outputs: a restart cannot help
    assert "PrivateDevices" not in u and "DevicePolicy" not in u


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify_finds_nothing(tmp_path):
    inst = tmp_path / "hapbridge@master.service"
    inst.write_text(UNIT.read_text())
    r = subprocess.run(["systemd-analyze", "verify", str(inst)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stderr.strip() == "" and r.stdout.strip() == "", r.stderr + r.stdout


def _expand(value: str, instance: str, runtime: Path, state: Path) -> str:
    """The specifiers this unit uses, as systemd expands them for a system service."""
    table = {"i": instance, "t": str(runtime), "S": str(state), "%": "%"}
    return re.sub(r"%(.)", lambda m: table[m.group(1)], value).replace("$$", "$")


@pytest.mark.slow
def test_the_execstart_line_runs_the_daemon_as_systemd_would(tmp_path):
    root = Path(tempfile.mkdtemp(prefix="hbu"))  # unix socket paths must stay short
    runtime, state, etc = root / "run", root / "state", root / "etc"
    for d in (runtime / "hapbridge" / "master", state / "hapbridge" / "master", etc):
        d.mkdir(parents=True)
    with (CONFIG_DIR / "sim_master.toml").open("rb") as fh:
        cfg = tomllib.load(fh)
    cfg["link"] = {"kind": "inproc", "name": f"unit-{os.getpid()}"}
    cfg["loop"].update(wait_peer_s=0.0)
    cfg["monitor"] = {"rerun": "off"}
    (etc / "master.toml").write_text(tomli_w.dumps(cfg))

    u = _unit()
    exec_start = _expand(u["ExecStart"][0], "master", runtime, state)
    hapbridge = str(Path(sys.executable).with_name("hapbridge"))
    exec_start = exec_start.replace("/opt/hapbridge/.venv/bin/hapbridge", hapbridge).replace("/etc/hapbridge/",
                                                                                             f"{etc}/")
    argv = shlex.split(exec_start)
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
    for assignment in shlex.split(_expand(u["Environment"][0], "master", runtime, state)):
        k, _, v = assignment.partition("=")
        env[k] = v
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(root / "notify"))
    notify.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
    notify.settimeout(0.2)
    env.update(NOTIFY_SOCKET=str(root / "notify"), WATCHDOG_USEC=str(2_000_000))
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=state / "hapbridge" / "master")
    got: list[tuple[int, str]] = []

    def receive(until: str, timeout_s: float) -> None:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end and not any(until in m for _, m in got):
            try:
                data, anc, _, _ = notify.recvmsg(4096, socket.CMSG_SPACE(struct.calcsize("3i")))
            except (TimeoutError, socket.timeout):
                continue
            pid = next((struct.unpack("3i", d)[0] for lvl, typ, d in anc
                        if lvl == socket.SOL_SOCKET and typ == socket.SCM_CREDENTIALS), None)
            got.append((pid, data.decode()))

    try:
        receive("READY=1", 60.0)
        assert any("READY=1" in m for _, m in got), (got, proc.poll())
        assert {pid for pid, _ in got} == {proc.pid}  # sh exec'd the daemon: the main process notifies
        sock = runtime / "hapbridge" / "master" / "control.sock"
        assert sock.is_socket()
        assert '"role": "master"' in request(sock, "status")
        receive("WATCHDOG=1", 5.0)
        assert any(m == "WATCHDOG=1" for _, m in got), got
        proc.send_signal(signal.SIGTERM)
        receive("STOPPING=1", 20.0)
        output = proc.communicate(timeout=30)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        notify.close()
    assert proc.returncode == 0, output
    assert any(m.startswith("STOPPING=1") for _, m in got)
    (run_dir,) = (state / "hapbridge" / "master").iterdir()
    assert re.fullmatch(r"\d{8}-\d{6}", run_dir.name) and (run_dir / "stats.json").is_file()
    assert not sock.exists()
    shutil.rmtree(root, ignore_errors=True)
