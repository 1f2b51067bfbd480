"""Every wrong config is refused the same way (issue 22): exit status 2, one line, no
traceback, nothing created in ``--out``.

The shipped site configs (``configs/*.toml``) and scenarios (``scenarios/*.toml``) are
mutated every wrong way: a value of the wrong type, NaN and +-inf, a negative number
where the rule wants none, a huge one, an empty string or list, a table replaced by a
number, a required table removed, an unknown key in every table, and files that are
not TOML at all (empty, binary, a folder, a symlink loop, /dev/zero, a FIFO). Each goes
through the parse path its command takes before it would create anything -- ``hapbridge
run``'s :func:`hapbridge.cli.run.load_checked` (the file, every key, the start-up
checks, the devices, link and site built and dropped) and ``hapbridge sim``'s
:func:`hapbridge.offline.run_file`, which refuses a scenario before its runner
simulates -- never a running daemon. A few go through the real command line at the end.

Not every mutation is wrong for every key; the exceptions are listed (:data:`SIGNED`,
:data:`MAY_BE_EMPTY`, :data:`PORT_KEYS`) with the reason. A huge finite value is wrong
only where a key has a bound: for those the property is "no traceback" (refused in one
line, or accepted), checked on the site configs (a scenario accepted would be simulated).
Scenarios get no negative or huge numbers: their physics is signed and unbounded by design.
"""

from __future__ import annotations

import copy
import math
import os
import random
import subprocess
import sys
import threading
import tomllib
from pathlib import Path

import pytest
import tomli_w

from hapbridge.cli.run import load_checked
from hapbridge.errors import HapbridgeError
from hapbridge.offline import run_file

ROOT = Path(__file__).resolve().parents[1]
SITES = [p for p in sorted((ROOT / "configs").glob("*.toml")) if p.name != "lab_slave.toml"]
"""``lab_slave.toml`` is left out: as shipped it is refused anyway (the lab's Falcon firmware
and calibration files are placeholders), so a mutation of it proves nothing."""
SCENARIOS = sorted((ROOT / "scenarios").glob("*.toml"))

SIGNED = ("position", "amplitude", "omega", "phase", "offset", "squeeze_force_n", "initial", "home_q", "z_m",
          "theta", "sign")
"""Keys (by a part of their name) where a negative number is a legitimate value: positions,
offsets, amplitudes, phases, angular rates, signs, the initial estimates."""
MAY_BE_EMPTY = ("title", "device_name", "listen", "connect", "terms")
"""An empty title; an empty Omni ``device_name`` (the default device); an empty zenoh
``listen`` / ``connect`` list (this site only connects, or only listens); a sines delay
with no ``terms`` (its constant offset alone)."""
PORT_KEYS = ("listen", "connect")
"""A bare number is a TCP port (``listen = 7450``)."""
REQUIRED = {"site": ("version", "role", "session", "controller", "link"),
            "tdpc": ("version", "run", "controller", "delay", "masters", "slaves"),
            "mobile": ("kind", "chapter", "run", "model", "robots", "object", "trajectory", "formation"),
            "arc": ("version", "kind", "run", "delay", "controller", "master", "robots", "object", "environment",
                    "graph")}
"""Top-level keys each kind of file cannot do without (the others have defaults)."""
PER_CASE = 6
"""Leaves tried per (file, mutation): a seeded sample, so the whole matrix stays a few seconds."""


def _leaves(d, path=()):
    """(path, value) of every value that is not a table (arrays of tables are walked)."""
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(d, list) and d and all(isinstance(x, dict) for x in d):
        for i, v in enumerate(d):
            yield from _leaves(v, (*path, i))
    else:
        yield path, d


def _tables(d, path=()):
    if isinstance(d, dict):
        yield path, d
        for k, v in d.items():
            yield from _tables(v, (*path, k))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            if isinstance(v, dict):
                yield from _tables(v, (*path, i))


def _named(path, names) -> bool:
    return any(n in str(p) for p in path for n in names)


def _mutants(value, path, *, scenario: bool) -> dict[str, object]:
    """The wrong values for one leaf, by mutation name (those that are wrong for its key)."""
    out: dict[str, object] = {}
    if isinstance(value, bool):
        out.update(type="yes", int=1)
    elif isinstance(value, (int, float)):
        out.update(type="text", nan=math.nan, inf=math.inf, ninf=-math.inf, list=[value])
        if not scenario and not _named(path, SIGNED):
            out["negative"] = -abs(value) - 1.0
        if not scenario:
            out["huge"] = 1e308
    elif isinstance(value, str):
        if not _named(path, PORT_KEYS):
            out["type"] = 3
        if not _named(path, MAY_BE_EMPTY):
            out["empty"] = ""
        out["list"] = [value]
    elif isinstance(value, list):
        out["type"] = "text"
        if not _named(path, MAY_BE_EMPTY):
            out["empty"] = []
        flat = value and not isinstance(value[0], (list, dict, str))
        out["nan"] = [math.nan] * len(value) if flat else [[math.nan]]
    return out


def _set(d, path, value):
    node = d
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value


def _kind(src: Path, data: dict) -> str:
    return "site" if src.parent.name == "configs" else data.get("kind", "tdpc")


def _cases():
    """(file, mutation name, [(label, mutated document)]) for the parametrised test: each
    mutation's candidates listed as edits first, a seeded sample of them applied."""
    out = []
    for src in [*SITES, *SCENARIOS]:
        base = tomllib.loads(src.read_text())
        kind = _kind(src, base)
        edits: dict[str, list] = {}  # mutation -> [(label, edit(document))]
        for path, value in _leaves(base):
            for name, new in _mutants(value, path, scenario=kind != "site").items():
                edits.setdefault(name, []).append((".".join(map(str, path)),
                                                   lambda d, p=path, v=new: _set(d, p, v)))
        for path, _ in _tables(base):
            label = ".".join(map(str, path)) or "<root>"
            if path:
                edits.setdefault("table-as-number", []).append((label, lambda d, p=path: _set(d, p, 3)))
            edits.setdefault("unknown-key", []).append((label, lambda d, p=path: _set(d, (*p, "bogus_key"), 1)))
        for key in REQUIRED[kind]:
            if key in base:
                edits.setdefault("missing", []).append((key, lambda d, k=key: d.pop(k)))
        rng = random.Random(src.name)
        for name, items in sorted(edits.items()):
            chosen = items if len(items) <= PER_CASE else rng.sample(items, PER_CASE)
            sample = []
            for label, edit in chosen:
                d = copy.deepcopy(base)
                edit(d)
                sample.append((label, d))
            out.append(pytest.param(src, name, sample, id=f"{src.stem}-{name}"))
    return out


def _refuse(src: Path, path: Path, out: Path) -> HapbridgeError | None:
    """The parse path of the file's command; the error it refused with, or None if accepted."""
    try:
        if src.parent.name == "configs":
            load_checked(path, {"out_dir": str(out), "control_socket": str(out.parent / "c.sock")})
        else:
            run_file(path, out, {"figures": False, "rrd": False})
    except HapbridgeError as exc:
        return exc
    return None


def _assert_refused_in_one_line(exc: HapbridgeError | None, label: str, out: Path, *, may_accept: bool = False):
    if exc is None:
        assert may_accept, f"{label}: accepted"
    else:
        text = str(exc)
        assert exc.exit_code == 2, f"{label}: exit {exc.exit_code}: {text}"
        assert "\n" not in text and 0 < len(text) < 2000, f"{label}: {text!r}"
    assert not out.exists(), f"{label}: {sorted(p.name for p in out.rglob('*'))} created in --out"


@pytest.fixture(scope="module")
def valid_bases(tmp_path_factory):
    """Checks, once per file, that the shipped file itself passes where its mutants are
    written (so a refusal below is the mutation's, not the file's)."""
    checked: set[Path] = set()

    def check(src: Path) -> None:
        if src not in checked and src.parent.name == "configs":  # a valid scenario would be simulated
            d = tmp_path_factory.mktemp("base")
            (d / src.name).write_text(src.read_text())
            assert _refuse(src, d / src.name, d / "out") is None, src
            checked.add(src)
    return check


@pytest.mark.parametrize("src,name,sample", _cases())
def test_a_mutated_shipped_file_is_refused_in_one_line_and_creates_nothing(tmp_path, valid_bases, src, name,
                                                                          sample):
    valid_bases(src)
    path = tmp_path / src.name
    for label, data in sample:
        path.write_text(tomli_w.dumps(data))
        out = tmp_path / "out"
        exc = _refuse(src, path, out)  # any other exception than HapbridgeError fails the test: a traceback
        _assert_refused_in_one_line(exc, f"{src.name} {label} ({name})", out, may_accept=name == "huge")


def _not_toml(tmp_path: Path) -> dict[str, Path]:
    """Files that are not a TOML config at all."""
    empty = tmp_path / "empty.toml"
    empty.write_bytes(b"")
    binary = tmp_path / "binary.toml"
    binary.write_bytes(bytes(range(256)) * 64)
    folder = tmp_path / "folder.toml"
    folder.mkdir()
    (tmp_path / "loop_a.toml").symlink_to(tmp_path / "loop_b.toml")
    (tmp_path / "loop_b.toml").symlink_to(tmp_path / "loop_a.toml")
    return {"empty": empty, "binary": binary, "folder": folder, "symlink loop": tmp_path / "loop_a.toml",
            "/dev/zero": Path("/dev/zero"), "missing": tmp_path / "missing.toml"}


def _fifo(tmp_path: Path, data: bytes) -> Path:
    fifo = tmp_path / "config.fifo"
    os.mkfifo(fifo)

    def feed():
        try:
            with open(fifo, "wb") as fh:
                fh.write(data)
        except OSError:
            pass

    threading.Thread(target=feed, daemon=True).start()
    return fifo


@pytest.mark.parametrize("command", ["site", "scenario"])
def test_a_file_that_is_not_toml_is_refused_in_one_line(tmp_path, command):
    src = SITES[0] if command == "site" else SCENARIOS[0]
    for label, path in {**_not_toml(tmp_path), "fifo": _fifo(tmp_path, b"\x00\xff garbage")}.items():
        out = tmp_path / "out"
        _assert_refused_in_one_line(_refuse(src, path, out), f"{command} {label}", out)


# --- a few through the real command line ----------------------------------------------------------


def _cli(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    """``hapbridge ARGS`` as a user runs it; at most 2 GB of memory (reading /dev/zero to its end
    would otherwise take the machine's)."""
    import resource

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30))

    return subprocess.run([sys.executable, "-m", "hapbridge.cli", *args], capture_output=True, text=True,
                          timeout=timeout_s, preexec_fn=limit, stdin=subprocess.DEVNULL)


def _one_line_exit_2(r: subprocess.CompletedProcess, *needles: str) -> str:
    err = r.stderr.strip()
    assert r.returncode == 2, (r.returncode, err)
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in err, err
    return err


def test_run_with_dev_zero_as_config_returns_at_once_with_one_line(tmp_path):
    """``hapbridge run --config /dev/zero`` read the whole stream (never returned)."""
    r = _cli("run", "--config", "/dev/zero", "--out", str(tmp_path / "out"))
    _one_line_exit_2(r, "/dev/zero", "is a character device, not a file")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("table,edit,needle", [
    ("link", {"bogus": 1}, "link.bogus"),
    ("devices", {"options": {"mas_kg": 1.0}}, "did you mean mass_kg?"),
])
def test_a_bad_link_or_device_table_leaves_nothing_in_out(tmp_path, table, edit, needle):
    """The error was found after daemon.log had been created in --out (11 of 72 mutated configs)."""
    d = tomllib.loads((ROOT / "configs" / "sim_master.toml").read_text())
    if table == "link":
        d["link"].update(edit)
    else:
        d["devices"][0]["options"].update(edit["options"])
    cfg = tmp_path / "site.toml"
    cfg.write_text(tomli_w.dumps(d))
    r = _cli("run", "--config", str(cfg), "--out", str(tmp_path / "out"))
    _one_line_exit_2(r, needle)
    assert not (tmp_path / "out").exists(), sorted(p.name for p in (tmp_path / "out").rglob("*"))


def test_check_and_sim_refuse_a_folder_a_fifo_and_a_typo_in_one_line(tmp_path):
    _one_line_exit_2(_cli("check", "--config", str(tmp_path)), "is a folder")
    fifo = _fifo(tmp_path, b"version = 1\nkind = 'tdpc'\n[run]\nduraton_s = 1.0\n")
    _one_line_exit_2(_cli("sim", str(fifo), "--out", str(tmp_path / "out")), "run.duraton_s")
    assert not (tmp_path / "out").exists()
    d = tomllib.loads((ROOT / "configs" / "sim_slave.toml").read_text())
    d["safety"]["watchdog_msec"] = 50.0
    cfg = tmp_path / "typo.toml"
    cfg.write_text(tomli_w.dumps(d))
    _one_line_exit_2(_cli("check", "--config", str(cfg), "--out", str(tmp_path / "out")),
                     "safety.watchdog_msec = 50.0: unknown key; did you mean watchdog_ms?")
    assert not (tmp_path / "out").exists()  # nothing made by check either
