"""Every command that runs something ends with its verdict, the files it wrote and the
command that opens the recording (issue 21), end to end: ``sim``, ``run``, ``audit``,
``demo``."""

from __future__ import annotations

import os
import tempfile
import tomllib
from pathlib import Path

import pytest
import tomli_w

from hapbridge import cli
from hapbridge.bridge.launch import CONFIG_DIR

ROOT = Path(__file__).resolve().parents[2]


def _tail(out: str, n: int = 3) -> list[str]:
    return out.strip().splitlines()[-n:]


def test_sim_ends_with_the_verdict_the_figures_by_name_and_the_view_command(tmp_path, capsys):
    """Table 3.2 case 1: passive, and its masters end at 0.965 m, 96 % of a site's 1 m limit."""
    out = tmp_path / "case1"
    assert cli.main(["sim", str(ROOT / "scenarios" / "table3_2_case1.toml"), "--out", str(out)]) == 0
    verdict, wrote, opens = _tail(capsys.readouterr().out)
    assert verdict.startswith("verdict: PASS: passive (E(t) min 0 J >= -1e-09 J); bounded"), verdict
    assert "master 0 ends at 0.965 m, 96 % of the 1 m position limit" in verdict
    assert wrote == f"wrote {out}: summary.json, master.toml, slave.toml, positions.png, forces.png, observers.png, " \
                    "contact.png, energy.png, run.rrd"
    assert opens == f"open the recording: hapbridge view {out}"


def test_run_of_one_site_says_it_had_no_peer_plainly(tmp_path, capsys):
    """No peer: the summary says so instead of "total delay p50 n/a ms", and the verdict
    names it as the warning to read."""
    with (CONFIG_DIR / "sim_master.toml").open("rb") as fh:
        d = tomllib.load(fh)
    d["link"] = {"kind": "inproc", "name": f"closing-{os.getpid()}"}
    d["loop"].update(wait_peer_s=0.0, priority=0)
    d["monitor"] = {"rerun": "save"}
    d["control_socket"] = f"{tempfile.mkdtemp(prefix='hbc')}/c.sock"
    cfg = tmp_path / "m.toml"
    cfg.write_text(tomli_w.dumps(d))
    out = tmp_path / "out"
    assert cli.main(["run", "--config", str(cfg), "--out", str(out), "--duration", "0.5"]) == 0
    summary, verdict, wrote, opens = _tail(capsys.readouterr().out, 4)
    assert "n/a" not in summary and "no remote sample received (no delay to measure)" in summary, summary
    assert verdict.startswith("verdict: PASS: stopped cleanly (stop: duration), forces ramped out"), verdict
    assert "master received no sample from its peer: it ran in the safe state all along (no peer)" in verdict
    assert wrote == f"wrote {out}: stats.json, records.arrow, run.rrd, daemon.log, timing.npz"
    assert opens == f"open the recording: hapbridge view {out}"


@pytest.mark.slow
def test_the_demo_ends_with_its_verdict_and_both_sites_in_one_view_command(tmp_path, capsys):
    out = tmp_path / "demo"
    assert cli.main(["demo", "--out", str(out), "--duration", "2", "--link", "tcp"]) == 0
    printed = capsys.readouterr().out
    verdict, wrote, opens = _tail(printed)
    assert "n/a" not in printed, printed
    assert verdict.startswith("verdict: PASS: passive (E(t) min ") and "devices within their limits" in verdict
    assert wrote.startswith(f"wrote {out}: master.toml, slave.toml, audit.json, audit_energy.npz; master/: "
                            "stats.json, records.arrow, run.rrd, daemon.log")
    assert opens == f"open the recording: hapbridge view {out}"
