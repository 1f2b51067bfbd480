"""The ARC audit on records of the fake-clock harness, where every delay is known exactly.

One run of the shipped ARC site configs (500 ms emulated each way, 0.2 ms of
wire, the 1 ms loop: every sample the slave uses is 501 ms old, and so is every
one the master uses) is shared by the module; each test writes the records
as the daemons do, changed where it says so, and audits them.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hapbridge.analysis.arc_audit import audit_arc
from hapbridge.analysis.audit import audit
from hapbridge.control.arc.estimator import THETA_E_COLUMNS as THETA_COLUMNS
from hapbridge.control.arc.estimator import environment_force
from hapbridge.errors import ConfigError

from ..bridge.runtime.harness import Pair, load_template, save_site_records

STEPS = 8000
"""8 s: the lags need more than 2 lag windows after the transient."""
TRANSIENT_S = 4.0
LAG_S = 1.2
"""Lag windows of +-1.2 s still hold the round trip (1.002 s); the daemon's audit uses 10 s and 2.5 s."""
DELAY_MS = 501.0
"""500 ms emulated + 0.2 ms of wire, released at the next 1 ms step."""
OFFSET_NS = 50_000_000


@pytest.fixture(scope="module")
def run():
    p = Pair(load_template("master", "arc"), load_template("slave", "arc"))
    p.step(STEPS)
    return p, p.records("master")[0], p.records("slave")[0]


def _save(run, folder: Path, *, master_rows=None, slave_rows=None, offsets=(None, None)) -> tuple[Path, Path]:
    p, dm, ds = run
    save_site_records(p.master, dm if master_rows is None else master_rows, folder / "master", offsets[0])
    save_site_records(p.slave, ds if slave_rows is None else slave_rows, folder / "slave", offsets[1])
    return folder / "master", folder / "slave"


def _audit(folders, **kw) -> dict:
    return audit_arc(*folders, **{"transient_s": TRANSIENT_S, "lag_search_s": LAG_S, **kw})


@pytest.fixture(scope="module")
def result(run, tmp_path_factory):
    return _audit(_save(run, tmp_path_factory.mktemp("arc")))


def test_the_delays_the_sites_measured_are_the_harness_delays(result):
    for key in ("forward_delay_ms", "backward_delay_ms"):
        d = result[key]
        assert d["p50"] == pytest.approx(DELAY_MS, abs=1e-6) and d["max"] == pytest.approx(DELAY_MS, abs=1e-6)
        assert d["emulated_p50"] == pytest.approx(500.0) and d["network_p50"] == pytest.approx(0.2)
        assert d["samples"] == STEPS - 1000 * TRANSIENT_S
    assert result["clock_offset_source"].startswith("none") and result["clock_offset_us"] == 0.0


def test_prediction_is_undelayed_and_leads_the_slave_force_by_the_forward_delay(result):
    """On one clock: f_hat has no lag behind F_e_ref; the slave's F_e comes one forward delay
    (501 ms) plus what H_r and the object add later (offline: 10 ms); the received force is F_e
    one backward delay late, to the millisecond (it is F_e, sent and held exactly 501 ms)."""
    r = result
    assert r["lag_notes"] == {}
    assert abs(r["force_prediction_lag_ms"]) < 1.0
    assert r["force_prediction_rms_n"] < 0.1 and r["force_prediction_max_n"] < 0.3
    assert 0.0 < r["force_prediction_lead_minus_forward_delay_ms"] < 35.0, r["force_prediction_lead_ms"]
    assert 5.0 <= r["force_prediction_lead_beyond_delay_ms"] <= 20.0
    assert r["slave_force_vs_delayed_prediction_rms_n"] < 1.0
    assert abs(r["received_force_lag_minus_backward_delay_ms"]) < 3.0
    assert 2 * DELAY_MS - 5.0 < r["raw_force_lag_ms"] < 2 * DELAY_MS + 35.0
    assert r["operator_omega_rad_per_s"] == [math.pi, math.pi] and r["lag_band_hz"] == [0.1, 1.5]


def test_a_wrong_clock_offset_moves_the_lead_and_the_received_lag_by_its_error(run, result, tmp_path):
    """Both sites 'estimate' the slave clock 50 ms ahead: the audit maps the slave's F_e 50 ms
    earlier, so the lead shrinks by 50 ms, the received force seems 50 ms later, and F_e no
    longer fits the prediction sent one measured delay before (the best offset hits 0)."""
    wrong = _audit(_save(run, tmp_path, offsets=(OFFSET_NS, -OFFSET_NS)))
    assert wrong["clock_offset_us"] == pytest.approx(OFFSET_NS * 1e-3) and wrong["clock_offset_source"] == "both sites"
    assert wrong["force_prediction_lead_ms"] - result["force_prediction_lead_ms"] == pytest.approx(-50.0, abs=3.0)
    assert wrong["received_force_lag_ms"] - result["received_force_lag_ms"] == pytest.approx(50.0, abs=3.0)
    # the master's own signals: only the common window moved (by 50 ms at its end)
    assert wrong["force_prediction_lag_ms"] == pytest.approx(result["force_prediction_lag_ms"], abs=0.1)
    assert wrong["force_prediction_lead_beyond_delay_ms"] == 0.0
    assert wrong["slave_force_vs_delayed_prediction_rms_n"] > 3 * result["slave_force_vs_delayed_prediction_rms_n"]


def test_a_shifted_slave_clock_with_its_offset_gives_the_same_audit(run, result, tmp_path):
    p, dm, ds = run
    ds = ds.copy()
    ds[:, p.slave.columns.index("t_ns")] += 5e9
    shifted = _audit(_save(run, tmp_path, slave_rows=ds, offsets=(5_000_000_000, -5_000_000_000)))
    for key in ("force_prediction_lead_ms", "received_force_lag_ms", "force_prediction_lead_beyond_delay_ms",
                "object_error_rms_m", "theta_e_error_rms"):
        assert shifted[key] == pytest.approx(result[key], rel=1e-6, abs=1e-9), key


def test_errors_are_the_records_own(run, result):
    """Parameter, prediction and tracking errors computed here from the rows directly."""
    p, dm, ds = run
    cm = {c: i for i, c in enumerate(p.master.columns)}
    cs = {c: i for i, c in enumerate(p.slave.columns)}
    truth = np.array(p.slave.half.meta["theta_e_true"])
    after_m = (dm[:, cm["t_ns"]] - dm[0, cm["t_ns"]]) * 1e-9 >= TRANSIENT_S
    after_s = (ds[:, cs["t_ns"]] - dm[0, cm["t_ns"]]) * 1e-9 >= TRANSIENT_S
    th = ds[:, [cs[c] for c in THETA_COLUMNS]]
    assert result["theta_e_error_final"] == pytest.approx(np.abs(th[-1] - truth).tolist())
    assert result["theta_e_error_rms"] == pytest.approx(np.sqrt(np.mean((th[after_s] - truth) ** 2, axis=0)).tolist())
    assert np.all(np.array(result["theta_e_error_final"][:4]) < [1.0, 0.1, 3.0, 0.1])   # docs/arc.md's 8 s bounds
    th_r = dm[:, [cm[c] for c in THETA_COLUMNS]]
    assert result["theta_recv_final"] == th_r[-1].tolist()
    x = dm[:, [cm["x_m0_m"], cm["x_m1_m"]]] * 10.0
    v = dm[:, [cm["v_m0_m_s"], cm["v_m1_m_s"]]] * 10.0
    f_ref = np.column_stack(environment_force(truth, (x[:, 0], x[:, 1]), (v[:, 0], v[:, 1])))
    err = np.linalg.norm(dm[:, [cm["f_hat0_n"], cm["f_hat1_n"]]] - f_ref, axis=1)[after_m]
    assert result["force_prediction_rms_n"] == pytest.approx(np.sqrt(np.mean(err ** 2)))
    assert result["force_prediction_max_n"] == pytest.approx(err.max())
    e_o = np.linalg.norm(ds[:, [cs["x_o0_m"], cs["x_o1_m"]]] - ds[:, [cs["x_od0_m"], cs["x_od1_m"]]], axis=1)[after_s]
    assert result["object_error_max_m"] == pytest.approx(e_o.max()) and result["object_error_rms_m"] < 2e-3
    assert result["master_error_rms_m"] < 1e-4


def test_site_summary_counts_what_was_recorded(run, result, tmp_path):
    """A clean run: no dips, nothing non-finite. Then 100 steps of remote gain 0.5, three NaN
    positions and two steps with the estimator's frozen bit, written into the rows."""
    for role in ("master", "slave"):
        s = result["sites"][role]
        assert s["nonfinite_steps"] == 0 and s["remote_gain"]["dips"] == 0 and s["remote_gain"]["connected_step"] > 500
        assert s["state_bits_steps"]["estimator_frozen"] == 0
        assert s["stats_recorded"] is False and s["loop"]["overruns"] is None     # no stats.json: None, not a crash
    assert result["sites"]["slave"]["state_bits_steps"]["estimator_forgetting_capped"] > 0   # Gamma_e(0) on the bound
    p, dm, ds = run
    dm = dm.copy()
    ds = ds.copy()
    dm[6000:6100, p.master.columns.index("remote_gain")] = 0.5
    dm[7000:7003, p.master.columns.index("x_m1_m")] = math.nan
    ds[7500:7502, p.slave.columns.index("estimator_state")] = 1.0
    r = _audit(_save(run, tmp_path, master_rows=dm, slave_rows=ds))
    m = r["sites"]["master"]
    assert m["remote_gain"]["dips"] == 1 and m["remote_gain"]["steps_below_1"] == 100
    assert m["remote_gain"]["min_after_connected"] == 0.5
    assert m["nonfinite_steps"] == 3 and m["nonfinite_columns"] == ["x_m1_m"]
    assert r["sites"]["slave"]["state_bits_steps_after_transient"]["estimator_frozen"] == 2


def test_lags_that_cannot_be_read_are_null_with_the_reason(run, tmp_path):
    folders = _save(run, tmp_path)
    short = audit_arc(*folders, transient_s=6.0, lag_search_s=LAG_S)          # 2 s left: < 2 lag windows
    for key in ("force_prediction_lag_ms", "force_prediction_lead_ms", "received_force_lag_ms", "raw_force_lag_ms"):
        assert short[key] is None and short["lag_notes"][key].startswith("not measured: fewer than 2.4 s"), key
    assert short["force_prediction_rms_n"] is not None        # errors need no window
    late = audit_arc(*folders, transient_s=60.0)
    assert late["force_prediction_rms_n"] is None and late["theta_e_error_rms"] is None
    assert "no sample of both sites after the transient" in late["lag_notes"]["transient"]
    with pytest.raises(ConfigError, match="--transient-s"):
        audit_arc(*folders, transient_s=-1.0)


def test_without_the_operator_table_nothing_periodic_is_projected_out_and_it_says_so(run, tmp_path):
    p = run[0]
    op = p.master.half.meta.pop("operator")
    try:
        r = _audit(_save(run, tmp_path))
    finally:
        p.master.half.meta["operator"] = op
    assert r["operator_omega_rad_per_s"] == [] and r["lag_band_hz"] is None
    assert "no periodic input was projected out" in r["lag_notes"]["operator"]


def test_tdpc_and_arc_records_are_not_mixed(run, tmp_path):
    m_dir, s_dir = _save(run, tmp_path / "arc")
    with pytest.raises(ConfigError, match="these are arc records; this audit is for the tdpc channel"):
        audit(m_dir, s_dir)
    t = Pair(load_template("master"), load_template("slave"))
    t.step(50)
    save_site_records(t.slave, t.records("slave")[0], tmp_path / "tdpc_slave")
    with pytest.raises(ConfigError, match="the master ran the arc channel and the slave the tdpc channel"):
        audit_arc(m_dir, tmp_path / "tdpc_slave")
