"""systemd notifications: the protocol over a real AF_UNIX datagram socket standing in
for systemd's NOTIFY_SOCKET, the watchdog's rule (pets only while the loop steps on
time), and real daemon processes: READY / STATUS / WATCHDOG / STOPPING in order, and
no pets once the loop hangs."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
import tomli_w

from hapbridge.bridge.runtime import notify
from hapbridge.bridge.runtime.notify import Notifier, loop_on_time, notify_address

from .harness import load_template

HERE = Path(__file__).resolve().parent


class FakeSystemd:
    """A bound AF_UNIX datagram socket collecting (monotonic time, message) as systemd would."""

    def __init__(self, abstract: bool = False) -> None:
        self.dir = tempfile.mkdtemp(prefix="hbn")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        if abstract:
            name = f"hapbridge-test-{os.getpid()}-{id(self)}"
            self.sock.bind(b"\0" + name.encode())
            self.env_value = "@" + name
        else:
            path = os.path.join(self.dir, "notify")
            self.sock.bind(path)
            self.env_value = path
        self.sock.settimeout(0.1)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._recv, daemon=True)
        self._thread.start()

    def _recv(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                return
            self.messages.append((time.monotonic(), data.decode()))

    def lines(self, key: str) -> list[tuple[float, str]]:
        """(time, value) of every ``key=value`` line received."""
        out = []
        for t, msg in list(self.messages):
            for line in msg.split("\n"):
                k, _, v = line.partition("=")
                if k == key:
                    out.append((t, v))
        return out

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.sock.close()


@pytest.fixture
def systemd():
    fake = FakeSystemd()
    yield fake
    fake.close()


def test_notify_socket_values():
    assert notify_address("/run/systemd/notify") == "/run/systemd/notify"
    assert notify_address("@abstract/name") == b"\0abstract/name"
    assert notify_address("") is None
    assert notify_address("vsock:2:1234") is None


def test_the_watchdog_is_ours_only_when_watchdog_pid_is_unset_or_ours():
    base = {"NOTIFY_SOCKET": "/run/x", "WATCHDOG_USEC": "2000000"}
    assert Notifier.from_environ(base).watchdog_s == pytest.approx(2.0)
    assert Notifier.from_environ({**base, "WATCHDOG_PID": str(os.getpid())}).watchdog_s == pytest.approx(2.0)
    assert Notifier.from_environ({**base, "WATCHDOG_PID": str(os.getpid() + 1)}).watchdog_s is None
    assert Notifier.from_environ({**base, "WATCHDOG_USEC": "junk"}).watchdog_s is None
    off = Notifier.from_environ({})
    assert not off.enabled and off.send("READY=1") is False


def test_on_time_means_half_the_rate_or_more():
    assert loop_on_time(0, 500, 1.0, 1000.0)
    assert not loop_on_time(0, 499, 1.0, 1000.0)
    assert not loop_on_time(10, 10, 0.0, 1000.0)  # no step at all is never on time
    assert loop_on_time(0, 50, 0.1, 1000.0)


@pytest.mark.parametrize("abstract", [False, True])
def test_messages_reach_the_socket(abstract):
    fake = FakeSystemd(abstract=abstract)
    try:
        n = Notifier(notify_address(fake.env_value))
        assert n.send("STATUS=hello", "X=1")
        time.sleep(0.3)
        assert fake.messages and fake.messages[0][1] == "STATUS=hello\nX=1"
    finally:
        fake.close()


def test_a_send_to_a_missing_socket_is_counted_not_raised(tmp_path):
    n = Notifier(str(tmp_path / "nobody"))
    assert n.send("READY=1") is False
    assert n.send_errors == 1


def _fake_daemon(rate_hz=1000.0, wait_peer_s=0.0):
    loop = SimpleNamespace(steps=0, overruns=0)
    state = {"connected": True, "safe": False, "steps": 0}
    cfg = SimpleNamespace(role="master", loop=SimpleNamespace(rate_hz=rate_hz, wait_peer_s=wait_peer_s))
    return SimpleNamespace(cfg=cfg, loop=None, status=lambda: dict(state, steps=loop.steps)), loop


def test_pets_only_while_the_loop_advances(systemd):
    daemon, loop = _fake_daemon()
    n = Notifier(notify_address(systemd.env_value), watchdog_s=0.2)  # a check every 50 ms
    stepping = threading.Event()
    stepping.set()
    done = threading.Event()

    def fake_loop():  # 1000 steps/s while `stepping` is set, 2 % of them overruns
        while not done.is_set():
            if stepping.is_set():
                loop.steps += 10
                loop.overruns += (loop.steps % 500 == 0)
            time.sleep(0.01)

    daemon.loop = loop
    th = threading.Thread(target=fake_loop, daemon=True)
    th.start()
    try:
        n.ready(daemon)
        time.sleep(1.2)
        pets_running = n.pets
        stepping.clear()  # the loop hangs
        time.sleep(0.15)  # the check in flight may still see the last steps
        pets_at_hang = n.pets
        time.sleep(1.0)
        pets_hung = n.pets - pets_at_hang
        n.stopping("test")
    finally:
        done.set()
        th.join(1.0)
    time.sleep(0.2)
    assert pets_running >= 10, pets_running  # ~20 checks in 1.2 s; the first has no reference
    assert pets_hung == 0
    statuses = [v for _, v in systemd.lines("STATUS")]
    assert statuses[0].startswith("master: devices open")
    assert any("peer connected, teleoperating, late steps" in s for s in statuses), statuses
    assert any("LOOP NOT STEPPING ON TIME" in s for s in statuses), statuses
    assert systemd.lines("STOPPING") and systemd.lines("STOPPING")[0][1] == "1"


def test_before_the_loop_starts_pets_last_for_the_peer_wait_only(systemd, monkeypatch):
    monkeypatch.setattr(notify, "STARTUP_MARGIN_S", 0.0)
    daemon, _ = _fake_daemon(wait_peer_s=0.4)
    n = Notifier(notify_address(systemd.env_value), watchdog_s=0.2)
    n.ready(daemon)
    time.sleep(1.0)  # the loop never starts (a hung link.open, say)
    n.stopping()
    pets = [t for t, _ in systemd.lines("WATCHDOG")]
    ready_t = systemd.lines("READY")[0][0]
    assert 4 <= len(pets) <= 9, pets  # checks every 50 ms for 0.4 s
    assert max(pets) - ready_t < 0.55


# --- real daemon processes ------------------------------------------------------------


def _single_site_config(tmp: Path, sock_dir: str) -> Path:
    d = load_template("master")
    d["link"] = {"kind": "inproc", "name": f"notify-{os.getpid()}"}
    d["loop"].update(wait_peer_s=0.0, duration_s=30.0)  # a backstop only
    d["monitor"] = {"rerun": "off"}
    d["control_socket"] = f"{sock_dir}/c.sock"
    p = tmp / "master.toml"
    p.write_text(tomli_w.dumps(d))
    return p


def _env(fake: FakeSystemd, watchdog_usec: int, **extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
    return {**env, "NOTIFY_SOCKET": fake.env_value, "WATCHDOG_USEC": str(watchdog_usec), **extra}


@pytest.mark.slow
def test_a_daemon_pair_sends_ready_status_watchdog_and_stopping(two_sites, systemd):
    two_sites.write(two_sites.held_master("{ kind = \"sine\", amplitude_m = 0.02, omega_rad_per_s = 2.0 }"),
                    """
                    [[devices]]
                    name = "slave"
                    type = "point-mass"
                    port = 0
                    [devices.options]
                    mass_kg = 0.5
                    """)
    two_sites.start(3.0, env={"master": _env(systemd, 1_000_000), "slave": None})
    errs = two_sites.finish()
    time.sleep(0.2)
    ready, stopping = systemd.lines("READY"), systemd.lines("STOPPING")
    pets = systemd.lines("WATCHDOG")
    statuses = [v for _, v in systemd.lines("STATUS")]
    assert len(ready) == 1 and len(stopping) == 1, systemd.messages
    assert ready[0][0] < pets[0][0] and pets[-1][0] <= stopping[0][0]
    # a check every 0.25 s for ~3 s of loop: on a loaded machine some find the loop slow (4 of
    # ~12 seen on a busy 2-core runner); a hung loop gets none (the next test)
    assert len(pets) >= 3, (len(pets), errs["master"])
    assert any(s.startswith("master: peer connected, teleoperating, late steps") for s in statuses), statuses
    assert statuses[-1].startswith("stopping: duration")


@pytest.mark.slow
def test_a_hung_loop_stops_the_pets_while_the_process_lives(tmp_path, systemd):
    sock_dir = tempfile.mkdtemp(prefix="hbh")
    cfg = _single_site_config(tmp_path, sock_dir)
    flag = tmp_path / "hang-now"
    proc = subprocess.Popen([sys.executable, str(HERE / "faulty_daemon.py"), "run", "--config", str(cfg),
                             "--out", str(tmp_path / "out")],
                            env=_env(systemd, 800_000, HB_FAULT_FLAG=str(flag), HB_FAULT="hang"),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        t_end = time.monotonic() + 20.0
        while len(systemd.lines("WATCHDOG")) < 5 and time.monotonic() < t_end and proc.poll() is None:
            time.sleep(0.05)
        assert len(systemd.lines("WATCHDOG")) >= 5, (systemd.messages, proc.poll())
        flag.touch()
        t_hang = time.monotonic()
        time.sleep(2.0)
        assert proc.poll() is None  # alive: its other threads go on (the status line says so)
        late_pets = [t for t, _ in systemd.lines("WATCHDOG") if t > t_hang + 0.5]
        assert late_pets == [], late_pets  # one check (0.2 s) may still count the last steps
        assert any("LOOP NOT STEPPING ON TIME" in v for _, v in systemd.lines("STATUS"))
    finally:
        proc.kill()
        proc.communicate(timeout=10)
