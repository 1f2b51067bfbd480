"""``hapbridge view OUT_DIR``: open a run's recordings in rerun, on any PC.

``OUT_DIR`` is what a command wrote: a demo's folder (its ``master/run.rrd`` and
``slave/run.rrd``, both sites in one viewer), one site's ``--out`` folder, a
``hapbridge sim`` folder, an ``.rrd`` file, or the URL of a live site's rerun server
(``[monitor] rerun = "serve"``: ``rerun+http://127.0.0.1:9876/proxy``).

Where the native viewer can draw (a display and a GPU render node) it opens there;
otherwise rerun's own web viewer serves the recordings (``rerun --serve-web``: the
page of ``rerun --web-viewer`` without rerun starting a browser of its own, which
on a PC without a display would be left running) **bound to loopback** (rerun binds
0.0.0.0 unless told ``--bind``): open the printed address here (the desktop's
browser is opened for you where there is a display), or from another PC through an SSH
tunnel of both ports (``ssh -L 9090:127.0.0.1:9090 -L 9876:127.0.0.1:9876 labpc``).
``--web`` / ``--native`` force either; ``--bind`` serves another address (with a
warning).

Why not always native: on a PC without a GPU the native viewer draws a black window
(Vulkan on llvmpipe) or refuses to start (GL: "Adapter does not support drawing to
texture format R32Float"); the web viewer renders there (checked with headless
Chromium on software WebGL).

Runs until the viewer is closed or Ctrl-C. Exit status 0; 2 for a folder without a
recording or an unusable port.

Example::

    hapbridge view out/demo
    hapbridge view out/case2 --web
    hapbridge view rerun+http://127.0.0.1:9876/proxy
"""

from __future__ import annotations

import argparse
import os
import shlex
import signal
import subprocess
import sys
import threading
from pathlib import Path
from urllib.parse import quote, urlparse

from hapbridge.errors import ConfigError

LOOPBACK = ("127.0.0.1", "localhost", "::1")
DEFAULT_GRPC_PORT = 9876
"""rerun's gRPC port: the web viewer's browser side fetches the recordings there."""
DEFAULT_WEB_PORT = 9090
"""rerun's web-viewer (HTTP) port."""
SOFTWARE_DRM_DRIVERS = ("vkms", "vgem", "simpledrm")
"""Kernel DRM drivers of render nodes that draw nothing in hardware."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("target", nargs="+", help="output folder(s) (demo, run or sim), .rrd file(s), or a rerun+http:// "
                                             "URL")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--web", action="store_true", help="rerun's web viewer (served on loopback) even where the "
                                                         "native viewer could draw")
    mode.add_argument("--native", action="store_true", help="the native viewer even without a display or GPU")
    p.add_argument("--bind", default="127.0.0.1", help="address the web viewer serves on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help=f"gRPC port (default {DEFAULT_GRPC_PORT}, or a free one)")
    p.add_argument("--web-port", type=int, default=None,
                   help=f"web viewer HTTP port (default {DEFAULT_WEB_PORT}, or a free one)")


def recordings(target: str | Path) -> list[Path]:
    """The ``.rrd`` files of ``target``: the file itself, ``target/run.rrd``, or the
    ``run.rrd`` of each sub-folder (a demo's ``master/`` and ``slave/``), master first.

    Raises
    ------
    ConfigError
        When there is none.
    """
    p = Path(target)
    if p.is_file() and p.suffix == ".rrd":
        return [p]
    if not p.exists():
        raise ConfigError("target", str(p), "does not exist (give the --out folder of run, demo or sim)")
    if not p.is_dir():
        raise ConfigError("target", str(p), "is neither a folder nor an .rrd file")
    if (p / "run.rrd").is_file():
        return [p / "run.rrd"]
    order = {"master": 0, "slave": 1}
    found = sorted((q for q in p.glob("*/run.rrd") if q.is_file()), key=lambda q: (order.get(q.parent.name, 2), q))
    if not found:
        raise ConfigError("target", str(p), "holds no run.rrd (was the run's [monitor] rerun = \"off\"?)")
    return found


def can_draw(environ=None, platform: str | None = None, dri: Path = Path("/dev/dri"),
             sys_drm: Path = Path("/sys/class/drm")) -> tuple[bool, str]:
    """Whether the native viewer can draw here, and why (said to the user).

    macOS and Windows: yes (Metal, DirectX). Linux: a display (``DISPLAY`` or
    ``WAYLAND_DISPLAY``) and a GPU render node (``/dev/dri/renderD*`` of a driver that
    renders, or an NVIDIA device) are needed; without them the native viewer gets a
    software adapter, which draws a black window or refuses.
    """
    environ = os.environ if environ is None else environ
    platform = sys.platform if platform is None else platform
    if platform == "darwin" or platform.startswith("win"):
        return True, "the native viewer draws with the system's GPU API"
    if not (environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY")):
        return False, "no display (DISPLAY and WAYLAND_DISPLAY unset)"
    nodes = sorted(dri.glob("renderD*")) if dri.is_dir() else []
    drivers = set()
    for node in nodes:
        try:
            drivers.add((sys_drm / node.name / "device" / "driver").resolve().name)
        except OSError:
            drivers.add("?")
    hardware = sorted(drivers - set(SOFTWARE_DRM_DRIVERS))
    if hardware or Path("/dev/nvidia0").exists():
        return True, f"a display and a GPU ({', '.join(hardware) or 'nvidia'})"
    return False, ("no GPU render node (/dev/dri/renderD*): the native viewer would get a software adapter (a black "
                   "window with Vulkan llvmpipe, refused with GL)")


def rerun_command() -> list[str]:
    """The rerun viewer binary pip's rerun-sdk installed (``rerun_cli``), or ``rerun`` on PATH."""
    try:
        import rerun_cli
    except ImportError:
        return ["rerun"]
    exe = Path(rerun_cli.__file__).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", "rerun_cli"]


def free_or_default(port: int | None, default: int, host: str) -> int:
    """``port`` when given (checked), else ``default`` when it is free on ``host``, else a free one."""
    import socket

    if port is not None:
        if not 1 <= port <= 65535:
            raise ConfigError("--port", port, "must be 1 .. 65535")
        return port
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, default))
            return default
        except OSError:
            s.bind((host, 0))
            return s.getsockname()[1]


def viewer_args(sources: list[str], *, web: bool, bind: str = "127.0.0.1", port: int = DEFAULT_GRPC_PORT,
                web_port: int = DEFAULT_WEB_PORT) -> list[str]:
    """The rerun command line: the native viewer on ``sources``, or the web viewer serving
    them on ``bind`` (its gRPC server on ``port``, the page on ``web_port``)."""
    if not web:
        return [*rerun_command(), *sources]
    return [*rerun_command(), "--serve-web", "--bind", bind, "--port", str(port), "--web-viewer-port", str(web_port),
            *sources]


def web_address(bind: str, port: int, web_port: int, url: str | None = None) -> str:
    """The page to open: the web viewer, pointed at its own gRPC server or at ``url``."""
    host = "127.0.0.1" if bind in ("0.0.0.0", "::") else bind
    host = f"[{host}]" if ":" in host else host
    target = url or f"rerun+http://{host}:{port}/proxy"
    return f"http://{host}:{web_port}/?url={quote(target, safe='')}"


def command(*targets: str | Path) -> str:
    """The exact command that opens ``targets``: ``hapbridge view OUT_DIR``, spelled as this
    program was started (``.venv/bin/hapbridge`` stays that)."""
    typed = sys.argv[0] if sys.argv else ""
    prog = typed if Path(typed).name == "hapbridge" and os.sep in typed else "hapbridge"
    return " ".join([shlex.quote(prog), "view", *(shlex.quote(str(t)) for t in targets)])


SITE_FILES = ("stats.json", "records.arrow", "run.rrd", "daemon.log", "timing.npz")
"""What a site's run leaves in its folder, in a reader's order."""


def closing_lines(out: Path, names: list[str], sites: tuple[str, ...] = (), view: tuple[Path, ...] = ()) -> list[str]:
    """The end of a run's output: the files written, by name (``names`` in ``out``, and
    each site folder's), then the exact command that opens the recording (``view``:
    default ``out``) or that there is none."""
    out = Path(out)
    parts = [", ".join(n for n in names if (out / n).exists())]
    for site in sites:
        present = [n for n in SITE_FILES if (out / site / n).is_file()]
        parts.append(f"{site}/: " + ", ".join(present))
    lines = [f"wrote {out}: " + "; ".join(p for p in parts if p)]
    targets = view or (out,)
    try:
        for t in targets:
            recordings(t)
        lines.append(f"open the recording: {command(*targets)}")
    except ConfigError:
        lines.append("no rerun recording was written ([monitor] rerun = \"off\", --rerun off or --no-rrd)")
    return lines


def open_browser(page: str) -> bool:
    """Open ``page`` in the desktop's browser where there is a desktop (``xdg-open`` on a
    display; the system's on macOS and Windows), never a console browser in this terminal;
    False when there is none (the address is printed either way)."""
    import shutil

    if sys.platform == "darwin" or sys.platform.startswith("win"):
        import webbrowser

        return webbrowser.open(page)
    opener = shutil.which("xdg-open")
    if opener is None or not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return False
    subprocess.Popen([opener, page], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                     start_new_session=True)
    return True


def main(targets: list[str], *, web: bool | None = None, bind: str = "127.0.0.1", port: int | None = None,
         web_port: int | None = None, say=print) -> int:
    """Open ``targets`` (see the module docstring); ``web``: True / False forces the viewer,
    None decides by :func:`can_draw`. Returns when the viewer ends."""
    urls = [t for t in targets if t.startswith(("rerun://", "rerun+http://", "rerun+https://"))]
    live = urls[0] if urls else None
    if live is not None and len(targets) > 1:
        raise ConfigError("target", targets, "a live site's URL is viewed alone")
    sources = [live] if live else [str(p) for t in targets for p in recordings(t)]
    if web is None:
        drawable, why = can_draw()
        web = not drawable
        reason = f"{why}: " if not drawable else ""
    else:
        reason = "--web: " if web else "--native: "
    what = f"the live site at {live}" if live else " and ".join(sources)
    if not web:
        say(f"view: {reason}opening {what} in rerun's native viewer")
        cmd = viewer_args(sources, web=False)
    else:
        port = free_or_default(port, DEFAULT_GRPC_PORT, bind)
        web_port = free_or_default(web_port, DEFAULT_WEB_PORT, bind)
        cmd = viewer_args(sources, web=True, bind=bind, port=port, web_port=web_port)
        page = web_address(bind, port, web_port, url=live)
        say(f"view: {reason}serving {what} in rerun's web viewer: open {page}")
        data_port = urlparse(live).port if live else port
        if bind not in LOOPBACK:
            say(f"view: warning: bound to {bind}: anyone who reaches this PC on ports {web_port} and {data_port} sees "
                "the recording")
        else:
            say(f"view: from another PC: ssh -L {web_port}:127.0.0.1:{web_port} -L {data_port}:127.0.0.1:{data_port} "
                "THIS_PC, then open the same address there; Ctrl-C stops")
    try:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL)
        if web:
            open_browser(page)
    except OSError as exc:
        raise ConfigError("rerun", cmd[0], f"the rerun viewer cannot be started ({exc.strerror}); pip's rerun-sdk "
                                          "installs it") from None
    previous = None
    if threading.current_thread() is threading.main_thread():  # SIGTERM (systemd, a test) ends the viewer too
        previous = signal.signal(signal.SIGTERM, lambda *_: proc.terminate())
    try:
        code = proc.wait()
    except KeyboardInterrupt:
        code = _end(proc)
    finally:
        if proc.poll() is None:
            code = _end(proc)
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return 0 if code in (0, -signal.SIGINT, -signal.SIGTERM, -signal.SIGKILL, 130) else code


def _end(proc: subprocess.Popen, grace_s: float = 5.0) -> int:
    """Terminate the viewer, then kill it if it has not ended after ``grace_s``."""
    proc.terminate()
    try:
        return proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def run(args: argparse.Namespace) -> int:
    web = True if args.web else False if args.native else None
    return main(args.target, web=web, bind=args.bind, port=args.port, web_port=args.web_port)
