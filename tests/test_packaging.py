"""Dependencies and packaging: requirements.lock satisfies every range of pyproject.toml
and is what this environment was installed from; one version number; the bundled
files read through importlib.resources; the extras a command needs are named when
they are missing (before the work starts), and a site needs neither of them."""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
import tomllib
from importlib import metadata, resources
from pathlib import Path

import pytest
from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

import hapbridge
from hapbridge import cli
from hapbridge.bridge.launch import CONFIG_DIR

ROOT = Path(__file__).resolve().parents[1]


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _lock(name: str = "requirements.lock") -> dict[str, tuple[str, str]]:
    """name -> (pinned version, marker text) of a lock file."""
    out = {}
    for line in (ROOT / name).read_text().splitlines():
        m = re.match(r"^([A-Za-z0-9_.\-]+)==([^\s;\\]+)\s*(?:;\s*([^\\]+?))?\s*\\?$", line)
        if m:
            out[canonicalize_name(m.group(1))] = (m.group(2), (m.group(3) or "").strip())
    return out


def _requirements() -> list[Requirement]:
    project = _pyproject()["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    for extra in project["optional-dependencies"].values():
        reqs += [Requirement(r) for r in extra if not r.startswith("hapbridge[")]
    return reqs


def test_the_lock_satisfies_every_range_of_pyproject():
    lock = _lock()
    assert lock, "requirements.lock has no pins"
    for req in _requirements():
        if req.marker is not None and not req.marker.evaluate():
            continue
        name = canonicalize_name(req.name)
        assert name in lock, f"{req} is not in requirements.lock: run `make lock`"
        assert req.specifier.contains(lock[name][0], prereleases=True), \
            f"requirements.lock pins {name}=={lock[name][0]}, outside {req}: run `make lock`"


def test_this_environment_was_installed_from_the_lock():
    env = default_environment()
    wrong = []
    for name, (version, marker) in _lock().items():
        if marker:
            from packaging.markers import Marker

            if not Marker(marker).evaluate(env):
                continue
        try:
            have = metadata.version(name)
        except metadata.PackageNotFoundError:
            wrong.append(f"{name} missing (lock: {version})")
            continue
        if have != version:
            wrong.append(f"{name} {have} (lock: {version})")
    assert not wrong, "the venv differs from requirements.lock (rebuild it: rm -r .venv && make venv): " + \
        ", ".join(wrong)


def test_the_lock_covers_the_build_tools_and_records_its_command():
    lock = _lock()
    for tool in ("pip", "setuptools", "wheel"):
        assert tool in lock
    make = (ROOT / "Makefile").read_text().replace("\\\n", " ")
    lines = re.search(r"^lock:\n((?:\t.*\n)+)", make, re.M).group(1).splitlines()
    targets = [" ".join(t.replace("$(UV)", "uv").replace("$(SITE_LOCK)", "requirements-site.lock")
                        .replace("$(LOCK)", "requirements.lock").split()) for t in lines]
    for lock, target in zip(("requirements.lock", "requirements-site.lock"), targets, strict=True):
        recorded = re.search(r"^#\s+(uv pip compile .*)$", (ROOT / lock).read_text(), re.M).group(1)
        assert target == recorded, lock  # `make lock` is the command each lock says made it


def test_the_site_lock_is_the_full_lock_s_versions_without_the_extras():
    full, site = _lock(), _lock("requirements-site.lock")
    assert {name: full[name] for name in site} == site  # the same versions as CI's
    core = {canonicalize_name(Requirement(r).name) for r in _pyproject()["project"]["dependencies"]}
    assert core <= set(site)
    for heavy in ("pin", "matplotlib", "pytest", "eigenpy", "hypothesis"):
        assert heavy not in site


def test_one_version_number():
    project = _pyproject()
    assert "version" not in project["project"] and "version" in project["project"]["dynamic"]
    assert project["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "hapbridge.__version__"}
    assert metadata.version("hapbridge") == hapbridge.__version__


def test_version_flag(capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["--version"])
    assert info.value.code == 0 and capsys.readouterr().out.strip() == f"hapbridge {hapbridge.__version__}"


def test_the_bundled_files_are_package_resources():
    root = resources.files("hapbridge")
    for name in ("sim_master.toml", "sim_slave.toml", "lab_master.toml", "lab_slave.toml"):
        assert (root / "configs" / name).is_file()
    assert (root / "scenarios" / "table3_4_case2.toml").is_file()
    assert (root / "udev" / "99-hapbridge.rules").is_file()
    assert (root / "systemd" / "hapbridge@.service").is_file()
    data = _pyproject()["tool"]["setuptools"]["package-data"]["hapbridge"]
    assert {"configs/*.toml", "scenarios/*.toml", "udev/*.rules", "systemd/*.service"} <= set(data)


def test_a_bundled_scenario_runs_by_name(tmp_path, capsys):
    assert cli.main(["sim", "table3_2_case1", "--out", str(tmp_path), "--duration", "0.2", "--no-figures",
                     "--no-rrd"]) == 0
    assert (tmp_path / "summary.json").is_file()


def test_a_missing_extra_is_named_before_the_work_starts(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "pinocchio", None)  # import pinocchio -> ImportError
    assert cli.main(["sim", "ch5_two_robots", "--out", str(tmp_path / "m"), "--no-figures", "--no-rrd"]) == 2
    err = capsys.readouterr().err
    assert "[mobile] extra" in err and "pinocchio" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert cli.main(["sim", "ch7_smms", "--out", str(tmp_path / "a"), "--no-figures", "--no-rrd"]) == 2
    assert "[mobile] extra" in capsys.readouterr().err
    # an ARC slave site (its simulated team) and the master-arm double name the extra too
    assert cli.main(["run", "--config", str(CONFIG_DIR / "arc_slave.toml"), "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err
    assert "[mobile] extra" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    from hapbridge.drivers import registry
    from hapbridge.errors import UnknownDeviceTypeError

    monkeypatch.delitem(sys.modules, "hapbridge.sim_devices.master_arm", raising=False)  # loaded by another test
    with pytest.raises(UnknownDeviceTypeError, match=r"\[mobile\] extra"):
        registry.create("master-arm", {})
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    assert cli.main(["sim", "table3_2_case1", "--out", str(tmp_path / "f"), "--duration", "0.2", "--no-rrd"]) == 2
    err = capsys.readouterr().err
    assert "[figures] extra" in err and "--no-figures" in err
    assert not (tmp_path / "f" / "summary.json").exists()  # nothing simulated first


def test_a_site_and_the_site_commands_need_neither_pinocchio_nor_matplotlib(tmp_path):
    """In a fresh interpreter where both cannot be imported: every command's module
    loads, and a site config loads."""
    script = textwrap.dedent("""
        import sys
        for m in ("pinocchio", "eigenpy", "matplotlib"):
            sys.modules[m] = None
        from hapbridge import cli
        import importlib
        for name, (module, _) in cli.COMMANDS.items():
            importlib.import_module(module)
        from hapbridge.bridge.runtime import daemon, monitor
        from hapbridge.bridge.config import load_site_config
        from hapbridge.bridge.launch import CONFIG_DIR
        with (CONFIG_DIR / "sim_master.toml").open("rb") as fh:
            pass
        load_site_config(str(CONFIG_DIR / "sim_master.toml"))
        bad = [m for m in ("pinocchio", "matplotlib", "eigenpy") if sys.modules.get(m) is not None]
        print("ok" if not bad else bad)
        """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stdout + r.stderr
