"""``hapbridge view``: which recordings a folder holds, whether the native viewer can draw
here, and the web viewer serving both sites' recordings on loopback, read back over its
gRPC port with rerun's own client (no browser)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from hapbridge import cli
from hapbridge.cli import view
from hapbridge.errors import ConfigError
from tests.conftest import free_port
from tests.rrd_contents import entity_paths


def _recording(path: Path, site: str, n: int = 200) -> set[str]:
    """A small .rrd of one site's scalars, as a site writes them; returns its entities."""
    import rerun as rr

    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("hapbridge", recording_id="view-test")
    rec.set_sinks(rr.FileSink(str(path)))
    t = np.arange(n) * 1e-3
    for name in ("pos_m", "cmd_n"):
        rec.send_columns(f"/{site}/port0/{name}", indexes=[rr.TimeColumn("t", duration=t)],
                         columns=rr.Scalars.columns(scalars=np.sin(t)))
    rec.flush()
    rec.disconnect()
    return {f"/{site}/port0/pos_m", f"/{site}/port0/cmd_n"}


def test_a_folder_names_its_recordings_master_first(tmp_path):
    demo = tmp_path / "demo"
    _recording(demo / "slave" / "run.rrd", "slave")
    _recording(demo / "master" / "run.rrd", "master")
    assert view.recordings(demo) == [demo / "master" / "run.rrd", demo / "slave" / "run.rrd"]
    assert view.recordings(demo / "slave") == [demo / "slave" / "run.rrd"]
    assert view.recordings(demo / "slave" / "run.rrd") == [demo / "slave" / "run.rrd"]
    (tmp_path / "empty").mkdir()
    for target, rule in ((tmp_path / "empty", "holds no run.rrd"), (tmp_path / "nope", "does not exist")):
        with pytest.raises(ConfigError, match=rule):
            view.recordings(target)


def test_view_of_a_folder_without_a_recording_exits_2_in_one_line(tmp_path, capsys):
    assert cli.main(["view", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "holds no run.rrd" in err and "Traceback" not in err


def _drm(tmp_path: Path, driver: str) -> tuple[Path, Path]:
    """A fake /dev/dri with one render node and its /sys/class/drm driver link."""
    dri, sysfs = tmp_path / "dri", tmp_path / "sys"
    dri.mkdir(parents=True)
    (dri / "renderD128").touch()
    (sysfs / "drivers" / driver).mkdir(parents=True)
    (sysfs / "renderD128" / "device").mkdir(parents=True)
    (sysfs / "renderD128" / "device" / "driver").symlink_to(sysfs / "drivers" / driver)
    return dri, sysfs


def test_the_native_viewer_is_chosen_only_with_a_display_and_a_gpu(tmp_path):
    gpu_dri, gpu_sys = _drm(tmp_path / "gpu", "i915")
    soft_dri, soft_sys = _drm(tmp_path / "soft", "vkms")
    none = tmp_path / "no-dri"
    ok, why = view.can_draw({}, "linux", gpu_dri, gpu_sys)
    assert not ok and "no display" in why
    ok, why = view.can_draw({"DISPLAY": ":0"}, "linux", none, none)
    assert not ok and "no GPU render node" in why and "black window" in why
    ok, why = view.can_draw({"WAYLAND_DISPLAY": "wayland-0"}, "linux", soft_dri, soft_sys)
    assert not ok  # a render node of a virtual driver draws nothing in hardware
    ok, why = view.can_draw({"DISPLAY": ":0"}, "linux", gpu_dri, gpu_sys)
    assert ok and "i915" in why
    assert view.can_draw({}, "darwin")[0]


def test_the_web_viewer_binds_loopback_unless_told_and_the_page_points_at_its_server():
    args = view.viewer_args(["a.rrd", "b.rrd"], web=True, port=9001, web_port=9002)
    assert args[args.index("--bind") + 1] == "127.0.0.1" and "--serve-web" in args
    assert "--web-viewer" not in args  # rerun would start a browser of its own, left running without a display
    assert args[-2:] == ["a.rrd", "b.rrd"]
    assert view.web_address("127.0.0.1", 9001, 9002) == \
        "http://127.0.0.1:9002/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9001%2Fproxy"
    assert "--bind" not in view.viewer_args(["a.rrd"], web=False)


def test_the_closing_lines_name_the_files_and_the_command(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "argv", [".venv/bin/hapbridge", "demo"])
    _recording(tmp_path / "master" / "run.rrd", "master")
    (tmp_path / "audit.json").write_text("{}")
    (tmp_path / "master" / "stats.json").write_text("{}")
    wrote, opens = view.closing_lines(tmp_path, ["audit.json", "missing.npz"], sites=("master",))
    assert wrote == f"wrote {tmp_path}: audit.json; master/: stats.json, run.rrd"
    assert opens == f"open the recording: .venv/bin/hapbridge view {tmp_path}"
    (tmp_path / "master" / "run.rrd").unlink()
    assert "no rerun recording" in view.closing_lines(tmp_path, [])[-1]


def _listening_on(port: int) -> list[str]:
    """The local addresses listening on TCP ``port`` (from /proc/net/tcp{,6})."""
    found = []
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.rsplit(":", 1)
            if state == "0A" and int(p, 16) == port:
                found.append(addr)
    return found


def _session(sid: int) -> list[str]:
    """The live (not zombie) processes of session ``sid``, from /proc: ``pid command``."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        name, rest = text[text.index("(") + 1:text.rindex(")")], text[text.rindex(")") + 2:].split()
        if int(rest[3]) == sid and rest[0] != "Z":  # fields after the name: state, ppid, pgrp, session
            out.append(f"{stat.parent.name} {name}")
    return out


def _grpc_client(copy: Path, port: int, env: dict) -> subprocess.Popen:
    """rerun's own client, connected to the gRPC server on ``port``, saving what it receives in ``copy``."""
    return subprocess.Popen([*view.rerun_command(), "--save", str(copy), "--bind", "127.0.0.1", "--port",
                             str(free_port()), f"rerun+http://127.0.0.1:{port}/proxy"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=env, stdin=subprocess.DEVNULL)


def _holds(copy: Path, entities: set[str]):
    """A predicate: ``copy`` holds every one of ``entities`` (a half-written message: not yet)."""
    def check() -> bool:
        try:
            return copy.is_file() and entities <= entity_paths(copy)
        except Exception:  # noqa: BLE001 - a message half written: read it again
            return False
    return check


def _stop(*procs, timeout_s: float = 30.0) -> None:
    for p in procs:
        if p is not None and p.poll() is None:
            p.terminate()
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def _wait(predicate, timeout_s: float, what: str, procs=()):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if predicate():
            return
        for p in procs:
            assert p.poll() is None, f"{what}: {p.args[:3]} exited with {p.returncode}"
        time.sleep(0.1)
    raise AssertionError(f"{what}: not within {timeout_s} s")


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="reads the listening sockets from /proc (Linux)")
def test_view_serves_both_sites_on_loopback_and_a_grpc_client_reads_them_back(tmp_path):
    """``hapbridge view DIR --web``: rerun's web viewer serves the demo's two recordings;
    its gRPC port (and page) listen on 127.0.0.1 only, and rerun's own client, connected
    over gRPC, receives every entity of both sites."""
    demo = tmp_path / "demo"
    expected = _recording(demo / "master" / "run.rrd", "master") | _recording(demo / "slave" / "run.rrd", "slave")
    grpc, web = free_port(), free_port()
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    server = subprocess.Popen([sys.executable, "-m", "hapbridge.cli", "view", str(demo), "--port", str(grpc),
                               "--web-port", str(web)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              env=env, stdin=subprocess.DEVNULL, start_new_session=True)
    client = None
    copy = tmp_path / "copy.rrd"
    try:
        _wait(lambda: _listening_on(grpc) and _listening_on(web), 60, "the viewer's ports", [server])
        # loopback only: 127.0.0.1 is 0100007F in /proc/net/tcp
        assert set(_listening_on(grpc)) == {"0100007F"} and set(_listening_on(web)) == {"0100007F"}
        page = urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10).read().decode()
        assert "<html" in page.lower() and "rerun" in page.lower()
        client = _grpc_client(copy, grpc, env)
        _wait(_holds(copy, expected), 60, "both sites' entities over gRPC", [server, client])
    finally:
        _stop(client, server)  # the view command ends its rerun child on SIGTERM
        left = _session(server.pid)  # what is left of the session this test started
        if left:
            os.killpg(server.pid, 9)
    assert not left, f"the rerun viewer outlived `hapbridge view`: {left}"
    said = server.stdout.read()
    assert "no display" in said and f"http://127.0.0.1:{web}/?url=" in said, said


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="reads the listening sockets from /proc (Linux)")
def test_a_live_site_serves_its_recording_on_loopback_and_says_how_to_open_it(tmp_path):
    """``[monitor] rerun = "serve"``: the running site's gRPC server listens on 127.0.0.1 only
    (rerun's own default is 0.0.0.0), its log names the view command, and rerun's client
    reads the site's entities from it while it runs."""
    import tempfile
    import tomllib

    import tomli_w

    from hapbridge.bridge.launch import CONFIG_DIR

    port = free_port()
    with (CONFIG_DIR / "sim_master.toml").open("rb") as fh:
        d = tomllib.load(fh)
    d["link"] = {"kind": "inproc", "name": f"live-{os.getpid()}"}
    d["loop"].update(wait_peer_s=0.0, priority=0)
    d["monitor"] = {"rerun": "serve", "port": port}
    d["control_socket"] = f"{tempfile.mkdtemp(prefix='hbv')}/c.sock"
    cfg = tmp_path / "m.toml"
    cfg.write_text(tomli_w.dumps(d))
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    site = subprocess.Popen([sys.executable, "-m", "hapbridge.cli", "run", "--config", str(cfg), "--out",
                             str(tmp_path / "out"), "--duration", "60"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env, stdin=subprocess.DEVNULL)
    copy = tmp_path / "live.rrd"
    client = None
    try:
        _wait(lambda: _listening_on(port), 60, "the site's rerun server", [site])
        assert set(_listening_on(port)) == {"0100007F"}
        client = _grpc_client(copy, port, env)
        _wait(_holds(copy, {"/master/port0/pos_m", "/master/channel/energy_local_j"}), 60,
              "the live site's entities over gRPC", [site, client])
    finally:
        _stop(client, site)
    log = site.stdout.read()
    assert f"rerun server on rerun+http://127.0.0.1:{port}/proxy (loopback only); open it: hapbridge view " \
           f"rerun+http://127.0.0.1:{port}/proxy" in log, log


def test_the_browser_is_the_desktop_s_and_only_where_there_is_a_display(tmp_path, monkeypatch):
    """No display: nothing is started (rerun's own --web-viewer would leave a browser running
    there). A display: ``xdg-open PAGE``, detached."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    opened = tmp_path / "opened"
    (bin_dir / "xdg-open").write_text(f"#!/bin/sh\necho \"$1\" > {opened}\n")
    (bin_dir / "xdg-open").chmod(0o755)
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert view.open_browser("http://127.0.0.1:9090/") is False and not opened.exists()
    monkeypatch.setenv("DISPLAY", ":0")
    assert view.open_browser("http://127.0.0.1:9090/?url=x") is True
    _wait(opened.exists, 20, "xdg-open")
    _wait(lambda: opened.read_text().strip() == "http://127.0.0.1:9090/?url=x", 20, "the page handed to xdg-open")
