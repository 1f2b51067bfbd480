"""The verdicts of analysis/verdict.py on crafted dicts: a clean run passes with no
warning; each warning and each failure appears, with the threshold it was judged against."""

from __future__ import annotations

import copy

import pytest

from hapbridge.analysis import verdict
from hapbridge.analysis.verdict import Verdict


def _stats(role: str = "master", **edits) -> dict:
    """A clean site's stats.json (the keys the daemon writes), with ``edits`` applied by dotted path."""
    st = {
        "role": role, "duration_s": 10.5, "stop_reason": "hapbridge stop (control socket)", "warnings": [],
        "complete": True, "error": None,
        "loop": {"rate_hz": 1000.0, "steps": 10_000, "overruns": 3, "period_error_us": {"p50": 2.0, "p99": 40.0,
                                                                                          "max": 1500.0},
                 "records_dropped": 0, "recording_error": None, "rerun_chunks_skipped": 0},
        "link": {"samples_received": 9900, "lost": 10, "peer_refused": 0, "peer_mismatch": 0},
        "delay_ms": {"total": {"p50": 0.5, "p99": 3.0, "max": 7.0}, "rate_abs_max": 0.03, "eps": 1.0},
        "safety": {"watchdog_trips": 0, "loop_stalls": 0, "loop_stall_max_ms": 0.0, "nonfinite_inputs": 0,
                   "device_faults": 0, "remote_invalid": 0, "force_clamps": 0, "sensor_missing": 0},
        "limits": {"devices": [f"{role}-0", f"{role}-1"], "max_position_m": 1.0, "max_velocity_m_s": 5.0,
                   "watchdog_ms": 100.0, "force_limit_n": [10.0, 10.0]},
        "records_abs_max": {"pos_m[0]": 0.05, "cmd_n[0]": 0.3, "pos_m[1]": 0.04, "cmd_n[1]": 0.25, "t_ns": 1e12},
    }
    for path, value in edits.items():
        node = st
        *head, last = path.split(".")
        for k in head:
            node = node[k]
        node[last] = value
    return st


TDPC_AUDIT = {"channel_energy_min_j": 1.3e-15, "channel_energy_min_t_s": 0.0, "passive": True, "tolerance_j": 1e-9}


def test_a_clean_tdpc_pair_passes_with_no_warning():
    v = verdict.tdpc_pair(TDPC_AUDIT, {"master": _stats("master"), "slave": _stats("slave")})
    assert v.passed and v.warnings == []
    line = v.line()
    assert line.startswith("verdict: PASS: passive (E(t) min 1.3e-15 J >= -1e-09 J)")
    assert "devices within their limits (peak 5 % of the position limit, 3 % of the force limit; flagged from 90 %)" \
        in line and line.endswith("-- no warnings") and "\n" not in line


def test_a_pair_that_is_not_passive_fails_naming_when():
    audit = {**TDPC_AUDIT, "channel_energy_min_j": -0.02, "channel_energy_min_t_s": 3.25, "passive": False}
    v = verdict.tdpc_pair(audit, {"master": _stats("master"), "slave": _stats("slave")})
    assert not v.passed
    assert v.line().startswith("verdict: FAIL: NOT passive (E(t) min -0.02 J < -1e-09 J at t = 3.25 s)")
    # the bare form of an old audit (only "passive")
    assert not verdict.tdpc_pair({"passive": False}).passed and verdict.tdpc_pair({"passive": True}).passed


def test_a_site_that_did_not_finish_fails_the_pair():
    v = verdict.tdpc_pair(TDPC_AUDIT, {"master": _stats("master", complete=False, error="RuntimeError('x')"),
                                       "slave": _stats("slave")})
    assert not v.passed and "master records incomplete (RuntimeError('x'))" in v.line()


@pytest.mark.parametrize("edits,expected", [
    ({"safety.watchdog_trips": 5}, "master watchdog tripped 5x (threshold 0: each is a safe-state episode, no "
                                   "sample for 100 ms)"),
    ({"safety.loop_stalls": 11, "safety.loop_stall_max_ms": 99.6},
     "master loop stalled 11x, longest 100 ms (threshold 0: the process was stopped or starved)"),
    ({"loop.overruns": 164}, "master overran 164 of 10000 steps (1.6 %, threshold 1 %)"),
    ({"loop.period_error_us.p99": 690.0}, "master period error p99 690 us (threshold 250 us, a quarter period)"),
    ({"safety.nonfinite_inputs": 2}, "master: 2 non-finite readings refused (threshold 0)"),
    ({"safety.device_faults": 1}, "master: 1 device faults (threshold 0)"),
    ({"safety.sensor_missing": 7}, "master: 7 steps without a force-sensor reading (threshold 0)"),
    ({"safety.force_clamps": 3}, "master: 3 commands clamped at the force limit (threshold 0)"),
    # the chapter-3 masters of issue 21: 0.97 m against a 1 m position limit
    ({"records_abs_max.pos_m[1]": 0.97},
     "master master-1 reached 0.97 m, 97 % of its position limit 1 m (safety.max_position_m; flagged from 90 %)"),
    ({"records_abs_max.cmd_n[0]": 9.5}, "master master-0 commanded 9.5 N, 95 % of its force limit 10 N"),
    ({"link.samples_received": 0, "link.lost": 0},
     "master received no sample from its peer: it ran in the safe state all along (no peer)"),
    ({"link.lost": 500}, "master lost 500 samples of 10400 (4.8 %, threshold 1 %)"),
    ({"link.peer_refused": 12}, "master: 12 frames of a refused peer (threshold 0)"),
    ({"delay_ms.rate_abs_max": 1.3}, "master delay rate |dT/dt| reached 1.3, above controller.eps = 1"),
    ({"loop.recording_error": "No space left on device writing out/records.arrow"},
     "master recording stopped: No space left on device"),
    ({"loop.rerun_chunks_skipped": 4}, "master: 4 chunks left out of run.rrd (records.arrow has them; threshold 0)"),
    ({"warnings": ["no peer after 10 s (loop.wait_peer_s); starting in the safe state"]},
     "master: 1 start-up warning(s) in its log, the first: no peer after 10 s"),
])
def test_each_warning_is_named_with_its_threshold(edits, expected):
    v = verdict.tdpc_pair(TDPC_AUDIT, {"master": _stats("master", **edits), "slave": _stats("slave")})
    assert v.passed, v.line()  # a warning never fails the run
    assert len(v.warnings) == 1 and v.warnings[0].startswith(expected), v.warnings
    assert "1 warning(s) to read: " + v.warnings[0] in v.line()


def test_the_limit_line_is_left_out_when_a_device_is_near_a_limit_or_the_stats_are_old():
    near = verdict.tdpc_pair(TDPC_AUDIT, {"master": _stats("master", **{"records_abs_max.pos_m[0]": 0.95})})
    assert "devices within their limits" not in near.line() and len(near.warnings) == 1
    old = _stats("master")
    del old["limits"], old["records_abs_max"]
    v = verdict.tdpc_pair(TDPC_AUDIT, {"master": old})
    assert v.warnings == [] and "devices within" not in v.line()  # not judged, not claimed


def test_the_arc_master_s_two_axes_are_one_device():
    st = _stats("master", records_abs_max={"x_m0_m": 0.01, "x_m1_m": 0.93, "cmd0_n": 1.0, "cmd1_n": 2.0},
                limits={"devices": ["master-arm"], "max_position_m": 1.0, "force_limit_n": [20.0]})
    (w,) = verdict.site_warnings(st)
    assert w.startswith("master master-arm reached 0.93 m, 93 % of its position limit 1 m")


ARC_AUDIT = {"channel": "arc", "force_prediction_lag_ms": 0.004, "lag_notes": {},
             "sites": {"master": {"nonfinite_steps": 0, "loop": {}, "safety": {"watchdog_trips": 0}},
                       "slave": {"nonfinite_steps": 0, "loop": {}, "safety": {"watchdog_trips": 0}}}}


def test_an_arc_pair_passes_when_bounded_and_the_prediction_is_not_delayed():
    v = verdict.arc_pair(ARC_AUDIT, {"master": _stats("master"), "slave": _stats("slave")})
    assert v.passed and v.warnings == []
    assert v.line().startswith("verdict: PASS: bounded (no non-finite value in either site's records); force "
                               "prediction not delayed (lag 0.004 ms, |lag| <= 5 ms)")


def test_an_arc_pair_fails_on_non_finite_values_or_a_delayed_prediction():
    bad = copy.deepcopy(ARC_AUDIT)
    bad["sites"]["slave"]["nonfinite_steps"] = 12
    assert verdict.arc_pair(bad).line().startswith("verdict: FAIL: NOT bounded (non-finite values: slave 12 steps)")
    late = {**ARC_AUDIT, "force_prediction_lag_ms": 480.0}
    v = verdict.arc_pair(late)
    assert not v.passed and "force prediction DELAYED (lag 480 ms, |lag| > 5 ms)" in v.line()


def test_an_arc_lag_that_cannot_be_read_is_a_warning_with_the_reason():
    short = {**ARC_AUDIT, "force_prediction_lag_ms": None,
             "lag_notes": {"force_prediction_lag_ms": "not measured: 1.5 s analysed, all transient"}}
    v = verdict.arc_pair(short)
    assert v.passed and v.warnings == ["the prediction lag could not be judged: not measured: 1.5 s analysed, all "
                                       "transient"]


def test_an_arc_pair_without_stats_reads_the_audit_s_own_safety_counters():
    a = copy.deepcopy(ARC_AUDIT)
    a["sites"]["master"]["safety"] = {"watchdog_trips": 5, "loop_stalls": 11}
    v = verdict.arc_pair(a)
    assert [w.split(" (")[0] for w in v.warnings] == ["master watchdog tripped 5x", "master loop stalled 11x"]


def test_one_site_s_run_says_it_stopped_cleanly_and_that_passivity_needs_both():
    v = verdict.site_run(_stats("slave"))
    line = v.line()
    assert v.passed and line.startswith("verdict: PASS: stopped cleanly (stop: hapbridge stop (control socket)), "
                                        "forces ramped out")
    assert "passivity not judged on one site (it needs both records: hapbridge audit MASTER_DIR SLAVE_DIR)" in line
    assert not verdict.site_run(_stats("slave", error="RuntimeError('boom')")).passed


TDPC_SUMMARY = {"controller": "switching", "channel_energy_min_j": 0.0, "nonfinite_values": 0,
                "nonfinite_commands_refused": 0, "first_nonfinite_s": None, "warnings": [],
                "weights": {"per_port_ok": True},
                "masters": [{"position_final_m": 0.42, "displayed_force_peak_n": 2.3}],
                "slaves": [{"position_max_m": 0.04}]}


def test_a_tdpc_scenario_passes_and_flags_the_masters_near_the_position_limit():
    assert verdict.scenario(TDPC_SUMMARY).line() == ("verdict: PASS: passive (E(t) min 0 J >= -1e-09 J); bounded "
                                                      "(every recorded value finite) -- no warnings")
    drift = {**TDPC_SUMMARY, "masters": [{"position_final_m": 0.965, "displayed_force_peak_n": 2.3}]}
    (w,) = verdict.scenario(drift).warnings
    assert w == ("master 0 ends at 0.965 m, 96 % of the 1 m position limit a site applies (safety.max_position_m; "
                 "flagged from 90 %)")


def test_a_tdpc_scenario_fails_when_not_passive_or_not_finite_but_not_without_pcs():
    assert not verdict.scenario({**TDPC_SUMMARY, "channel_energy_min_j": -3.0}).passed
    v = verdict.scenario({**TDPC_SUMMARY, "nonfinite_values": 4, "first_nonfinite_s": 2.5})
    assert "NOT bounded (4 non-finite values, the first at t = 2.5 s)" in v.line()
    none = verdict.scenario({**TDPC_SUMMARY, "controller": "none", "channel_energy_min_j": -159.0})
    assert none.passed and "no PCs (controller none): passivity not claimed, E(t) min -159 J" in none.line()
    agg = verdict.scenario({**TDPC_SUMMARY, "weights": {"per_port_ok": False}})
    assert agg.warnings == ["weights meet only the thesis' aggregate condition (3.36), not the per-port one"]


def test_an_arc_scenario_uses_the_runner_s_bounds_and_the_prediction_lag():
    s = {"theta_e_true": [1.0], "bounded": True, "failure": None, "nonfinite_steps": 0,
         "bounds": {"object_error_max_m": 0.3}, "force_prediction_lag_ms": 0.1, "theta_e_within_bounds": True}
    assert verdict.scenario(s).line() == ("verdict: PASS: bounded (within the scenario's bounds: object_error_max_m "
                                          "0.3); force prediction not delayed (lag 0.1 ms, |lag| <= 5 ms) -- no "
                                          "warnings")
    failed = {**s, "bounded": False, "failure": "object error 0.41 m > 0.3 m", "failed_at_s": 4.2}
    assert verdict.scenario(failed).line().startswith("verdict: FAIL: NOT bounded from t = 4.2 s: object error "
                                                      "0.41 m > 0.3 m")


def test_a_mobile_scenario_is_bounded_with_its_constraints_held():
    s = {"chapter": 5, "nonfinite_values": 0, "stopped_early": None, "constraint_violation_max": 3e-9}
    assert verdict.scenario(s).passed
    assert not verdict.scenario({**s, "constraint_violation_max": 0.01}).passed
    assert "NOT bounded: stopped early (singular)" in verdict.scenario({**s, "stopped_early": "singular"}).line()


def test_the_line_lists_failures_first():
    v = Verdict(met=["a"], failed=["B"], warnings=["w1", "w2"])
    assert v.line() == "verdict: FAIL: B; a -- 2 warning(s) to read: w1; w2"
    assert Verdict().line() == "verdict: PASS: no invariant to judge -- no warnings"
