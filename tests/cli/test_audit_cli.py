"""``hapbridge audit``: the channel decides the audit; bad input gets one line and exit 2, never a traceback."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hapbridge import cli

from ..bridge.runtime.harness import Pair, load_template, save_site_records

ARC_STEPS = 1500


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A short ARC run and a short TDPC run of the fake-clock harness, saved as the daemons do."""
    root = tmp_path_factory.mktemp("runs")
    for channel, steps in (("arc", ARC_STEPS), ("tdpc", 300)):
        p = Pair(load_template("master", channel), load_template("slave", channel))
        p.step(steps)
        for role, site in (("master", p.master), ("slave", p.slave)):
            save_site_records(site, p.records(role)[0], root / channel / role)
    return root


def _copy(src: Path, dst: Path) -> Path:
    dst.mkdir(parents=True)
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    return dst


def _audit(capsys, *args) -> tuple[int, str, str]:
    rc = cli.main(["audit", *map(str, args)])
    out, err = capsys.readouterr()
    return rc, out, err


def _one_line_error(rc: int, err: str, *words: str) -> None:
    assert rc == 2, err
    assert err.count("\n") == 1 and err.startswith("hapbridge audit: error: ") and "Traceback" not in err, err
    for w in words:
        assert w in err, err


def test_an_arc_run_gets_the_arc_audit(runs, tmp_path, capsys):
    rc, out, err = _audit(capsys, runs / "arc" / "master", runs / "arc" / "slave", "--out", tmp_path / "a.json")
    assert rc == 0, err
    doc = json.loads((tmp_path / "a.json").read_text())
    assert doc["channel"] == "arc" and doc["master_steps"] == ARC_STEPS
    assert "force prediction at the master" in out and "lead over the slave's force" in out
    # 1.5 s is all transient: the lags say why they are missing, the file is still valid JSON
    assert doc["force_prediction_lead_ms"] is None and "transient" in doc["lag_notes"]
    rc, out, err = _audit(capsys, runs / "arc" / "master", runs / "arc" / "slave", "--out", tmp_path / "b.json",
                          "--transient-s", "0.5")
    assert rc == 0 and json.loads((tmp_path / "b.json").read_text())["transient_s"] == 0.5


def test_a_tdpc_run_still_gets_the_passivity_certificate(runs, tmp_path, capsys):
    rc, out, err = _audit(capsys, runs / "tdpc" / "master", runs / "tdpc" / "slave", "--out", tmp_path / "t.json")
    assert rc == 0, err
    assert "channel energy" in out and "ports" in json.loads((tmp_path / "t.json").read_text())
    assert (tmp_path / "audit_energy.npz").is_file()
    rc, _, err = _audit(capsys, runs / "tdpc" / "master", runs / "tdpc" / "slave", "--transient-s", "3")
    _one_line_error(rc, err, "--transient-s", "ARC runs only")


def test_a_tdpc_master_with_an_arc_slave_is_refused(runs, capsys):
    rc, _, err = _audit(capsys, runs / "tdpc" / "master", runs / "arc" / "slave")
    _one_line_error(rc, err, "the master ran the tdpc channel and the slave the arc channel")


def test_missing_or_empty_folders_and_unreadable_records_are_one_line(runs, tmp_path, capsys):
    rc, _, err = _audit(capsys, tmp_path / "nowhere", runs / "arc" / "slave")
    _one_line_error(rc, err, "nowhere", "does not exist")
    (tmp_path / "empty").mkdir()
    rc, _, err = _audit(capsys, runs / "arc" / "master", tmp_path / "empty")
    _one_line_error(rc, err, "must contain records.arrow")
    bad = _copy(runs / "arc" / "slave", tmp_path / "bad")
    (bad / "records.arrow").write_bytes(b"not arrow at all")
    rc, _, err = _audit(capsys, runs / "arc" / "master", bad)
    _one_line_error(rc, err, "not a readable Arrow IPC stream")


def test_records_cut_short_by_a_kill_are_audited_as_far_as_they_go(runs, tmp_path, capsys):
    """kill -9 leaves the streamed records.arrow with a half-written last chunk and no stats.json
    (or one cut short): the whole chunks before it are audited; a file with no whole chunk left
    is a one-line error."""
    cut = _copy(runs / "arc" / "slave", tmp_path / "cut")
    data = (cut / "records.arrow").read_bytes()
    (cut / "records.arrow").write_bytes(data[:len(data) // 2])
    (cut / "stats.json").write_text('{"role": "slave", "loop": {"ste')
    rc, out, err = _audit(capsys, runs / "arc" / "master", cut, "--out", tmp_path / "cut.json")
    assert rc == 0, err
    doc = json.loads((tmp_path / "cut.json").read_text())
    assert 0 < doc["slave_steps"] < ARC_STEPS and doc["master_steps"] == ARC_STEPS
    assert doc["sites"]["slave"]["stats_recorded"] is False
    schema_end = 8 + int.from_bytes(data[4:8], "little")      # continuation marker, length, schema message
    (cut / "records.arrow").write_bytes(data[:schema_end + 100])   # the schema and a bit of the first chunk
    rc, _, err = _audit(capsys, runs / "arc" / "master", cut)
    _one_line_error(rc, err, "a site recorded no steps")


def test_an_unwritable_audit_json_is_an_output_error(runs, tmp_path, capsys):
    (tmp_path / "file").write_text("a file, not a folder")
    rc, _, err = _audit(capsys, runs / "arc" / "master", runs / "arc" / "slave", "--out", tmp_path / "file" / "a.json")
    assert rc == 6 and err.count("\n") == 1 and "cannot write" in err, err


def test_the_audit_ends_with_its_verdict_and_what_it_wrote(runs, tmp_path, capsys):
    rc, out, err = _audit(capsys, runs / "tdpc" / "master", runs / "tdpc" / "slave", "--out", tmp_path / "t.json")
    verdict, wrote, opens = out.strip().splitlines()[-3:]
    assert rc == 0 and verdict.startswith("verdict: PASS: passive (E(t) min "), out
    assert wrote == f"wrote {tmp_path}: t.json, audit_energy.npz"
    assert opens.startswith("no rerun recording was written")  # the harness saves no run.rrd
    rc, out, _ = _audit(capsys, runs / "arc" / "master", runs / "arc" / "slave", "--out", tmp_path / "a.json",
                        "--strict")
    verdict = out.strip().splitlines()[-3]
    assert rc == 0 and verdict.startswith("verdict: PASS: bounded (no non-finite value in either site's records)")
    assert "the prediction lag could not be judged: " in verdict  # 1.5 s of a 10 s transient: said, not hidden
