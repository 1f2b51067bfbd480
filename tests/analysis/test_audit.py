"""The distributed passivity audit: both sites' records aligned on one clock and added."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hapbridge.analysis.audit import audit

from ..bridge.runtime.harness import delayed_pair, save_old_npz_records, save_site_records

MS = 1_000_000


def _run_pair(steps=1500):
    p = delayed_pair()
    p.step(steps)
    return p


def _save(site, rows, folder: Path, offset_ns=None):
    save_site_records(site, rows, folder, offset_ns)


def test_audit_adds_both_sites_local_energies(tmp_path):
    p = _run_pair()
    dm, cm = p.records("master")
    ds, cs = p.records("slave")
    _save(p.master, dm, tmp_path / "m")
    _save(p.slave, ds, tmp_path / "s")
    res, t_s, e = audit(tmp_path / "m", tmp_path / "s")
    direct = dm[:, cm["energy_j"]] + ds[:, cs["energy_j"]]  # same fake clock, same steps
    assert res["channel_energy_final_j"] == pytest.approx(direct[-1], rel=1e-12)
    assert res["channel_energy_min_j"] == pytest.approx(direct.min(), abs=1e-15)
    assert res["passive"] and res["clock_offset_source"].startswith("none")
    assert len(res["ports"]) == 4 and all(0 <= q["pc_active_fraction"] <= 1 for q in res["ports"])


def test_audit_uses_the_clock_offset_to_align_the_slave(tmp_path):
    """Shift the slave's clock by 5 s and tell the audit through the offset estimates."""
    p = _run_pair()
    dm, _ = p.records("master")
    ds, cs = p.records("slave")
    ds = ds.copy()
    ds[:, cs["t_ns"]] += 5e9
    _save(p.master, dm, tmp_path / "m", offset_ns=5_000_000_000)   # slave - master
    _save(p.slave, ds, tmp_path / "s", offset_ns=-5_000_000_000)   # master - slave
    res, _, _ = audit(tmp_path / "m", tmp_path / "s")
    assert res["clock_offset_us"] == pytest.approx(5e6)
    assert res["overlap_s"] == pytest.approx(1.499, abs=0.002)
    # without the offset the two records would not overlap at all
    _save(p.master, dm, tmp_path / "m2")
    _save(p.slave, ds, tmp_path / "s2")
    assert audit(tmp_path / "m2", tmp_path / "s2")[0]["overlap_s"] == 0.0


def test_audit_refuses_swapped_folders(tmp_path):
    from hapbridge.errors import ConfigError

    p = _run_pair(steps=200)
    _save(p.master, p.records("master")[0], tmp_path / "m")
    _save(p.slave, p.records("slave")[0], tmp_path / "s")
    with pytest.raises(ConfigError, match="expected the master"):
        audit(tmp_path / "s", tmp_path / "m")


@pytest.mark.parametrize("records_format", [1, 2])
def test_audit_reads_the_records_npz_of_earlier_daemons(tmp_path, records_format):
    """Records of the earlier daemons (records.npz; format 1: columns x0, in0, pc0, port0, g,
    fresh) give the same certificate as today's records.arrow."""
    p = _run_pair(steps=800)
    for role, site in (("master", p.master), ("slave", p.slave)):
        rows = p.records(role)[0]
        _save(site, rows, tmp_path / role)
        save_old_npz_records(site, rows, tmp_path / f"old_{role}", records_format=records_format)
    new, _, e_new = audit(tmp_path / "master", tmp_path / "slave")
    old, _, e_old = audit(tmp_path / "old_master", tmp_path / "old_slave")
    np.testing.assert_array_equal(e_old, e_new)
    assert old["ports"] == new["ports"] and old["channel_energy_min_j"] == new["channel_energy_min_j"]
    if records_format == 1:
        z = np.load(tmp_path / "old_master" / "records.npz")
        assert "in0" in [str(c) for c in z["columns"]] and "records_format" not in z.files


def test_audit_says_clearly_when_records_are_of_a_newer_format(tmp_path):
    from hapbridge.errors import ConfigError

    p = _run_pair(steps=200)
    for role, site in (("master", p.master), ("slave", p.slave)):
        _save(site, p.records(role)[0], tmp_path / role)
    (tmp_path / "slave" / "records.arrow").unlink()
    save_old_npz_records(p.slave, p.records("slave")[0], tmp_path / "slave", records_format=2)
    z = np.load(tmp_path / "slave" / "records.npz")
    arrays = {k: z[k] for k in z.files}
    arrays["records_format"] = np.array(99)
    np.savez_compressed(tmp_path / "slave" / "records.npz", **arrays)
    with pytest.raises(ConfigError, match="records_format 99"):
        audit(tmp_path / "master", tmp_path / "slave")
