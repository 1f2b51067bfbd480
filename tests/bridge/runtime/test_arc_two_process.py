"""End to end, ARC: the two chapter-7 site daemons as OS processes over zenoh and TCP, 500 ms
emulated each way, audited by ``hapbridge demo --channel arc`` (analysis/arc_audit.py).

One run per link (40 s of teleoperation, ~45 s with start and stop; the file takes ~95 s
on a quiet machine) is shared by the assertions of that link. The audit reads after its
default 10 s transient (the estimator's convergence), so ~30 s are analysed. Not fewer: the
lags are read in the probe's band (0.1-1.5 Hz) of what is left after the operator's sines are
projected out, and the slave's force carries the loop's jitter (the received position comes
in bursts, the reference speed limit engaged on 24-51 % of the slave's steps against 10 % on
the fake clock). With 16 s of teleoperation (6.6 s analysed) the lead was not a single lag in
3 runs of 4 (peaks 0.30-0.55) and +77 ms in the fourth; the 6.6 s windows of one 40 s TCP
run spread from -80 to +60 ms around the delay, its 30 s window read +11 ms.

The supervisor's watchdog (1 s instead of the shipped 100 ms) and stall rule (100 periods
instead of 5) are relaxed, as the TDPC end-to-end test relaxes its watchdog: on this shared
2-core machine the shipped values trip under the other developers' load (measured in a 22 s
run: 19 and 13 watchdog trips, 31 and 38 remote-gain dips), every trip freezes the slave's
reference, and that is the fault handling's experiment, not this one. Everything else
is the shipped configs.

Bounds, and what was measured in the two passing runs of 40 s (zenoh at a load of ~7, TCP at
~5; each site's records on the other's clock with the estimated offset, 58 and 4.5 us): the
prediction's lag behind F_e_ref below 5 ms (0.005, 0.007 ms), its RMS error below 0.1 N
(0.011, 0.011 N) and its largest below 0.5 N (0.026, 0.032 N); the lead over the slave's force
within -10..+50 ms of the measured forward delay (+26.0, +20.7 ms; fake clock +16 ms, offline
10 ms: H_r and the object, the slave's speed limit adds to it) and F_e fitting the prediction
sent one measured delay earlier to within 0..40 ms (14, 13 ms); the received force -10..+20 ms
from the measured backward delay (+0.9, +0.4 ms); the raw force -20..+60 ms from both delays
(+36, +23 ms); the estimate within docs/arc.md's 8 s bounds (final errors of [B_e1, B_e2, K_e1,
K_e2] [0.028, 0.0009, 0.24, 0.002] and [0.030, 0.0008, 0.25, 0.0025]); each loop ran at least
90 % of the overlap's periods (99.6 and 98.8 % for the slave); nothing non-finite.

The lead, the received force's lag and the raw force's round trip as whole-record
cross-correlation lags are asserted over TCP only; over zenoh the per-sample measures are
(the fit of F_e to the prediction sent one measured delay earlier, each received sample's
measured age): zenoh's loopback delay jitter (p99 14-43 ms above p50) leaves those
correlations' peaks at the 0.7 threshold (0.64-0.68 seen at the right lag), see
docs/arc_bridge.md, "Audit and demo".

Load (docs/arc_bridge.md, "Audit and demo"). When other processes freeze a site's loop for 0.3-1.2 s
(loads of 10-60, watchdog trips even at 1 s) the lead is not a single lag (peaks 0.14-0.43).
Over zenoh the lead's peak sits at the 0.7 threshold even without a stall: of three zenoh runs
at loads of 2-7 one passed, two peaked at 0.65 and 0.68 at the right lag (+24, +33 ms), their
forward delays' p99 43 and 14 ms above the p50 (TCP: 1-1.5 ms; both TCP runs at loads of 2-5
passed, the second with lead +16.7 ms, fit 12 ms, received +0.0 ms, raw +17.6 ms). A failure
message shows each site's trips, stalls, dips, overruns and latest step.
"""

from __future__ import annotations

import pytest

from hapbridge.cli import demo

pytestmark = pytest.mark.slow

TELEOPERATION_S = 40.0
DELAY_MS = 500.0
RELAXED = {role: {"loop": {"stall_periods": 100}} for role in ("master", "slave")}
THETA_BOUNDS = (1.0, 0.1, 3.0, 0.1)
"""Final |theta_e_hat - theta_e| on [B_e1, B_e2, K_e1, K_e2] (docs/arc.md: the offline 8 s bounds)."""


@pytest.fixture(scope="module", params=["zenoh", "tcp"])
def arc_run(request, tmp_path_factory):
    out = tmp_path_factory.mktemp(f"arc_{request.param}")
    result = demo.main(out, channel="arc", link=request.param, duration_s=TELEOPERATION_S, delay_ms=DELAY_MS,
                       rerun="off", quiet=True, watchdog_ms=1000.0, overrides=RELAXED)
    result["out"], result["link"] = out, request.param
    return result


def _context(a: dict) -> str:
    """What a failing assertion shows: the disturbances that explain most failures under load."""
    return "; ".join(f"{r}: trips {s['safety']['watchdog_trips']}, stalls {s['safety']['loop_stalls']}, dips "
                     f"{s['remote_gain']['dips']}, overruns {s['loop']['overruns']}, latest step "
                     f"{(s['loop'].get('period_error_us') or {}).get('max')} us late" for r, s in a["sites"].items()) \
        + f"; notes {a['lag_notes']}"


def test_the_prediction_is_undelayed(arc_run):
    a = arc_run["audit"]
    assert a["analysed_s"] > TELEOPERATION_S - 12.0, _context(a)
    assert a["clock_offset_source"] == "both sites" and abs(a["clock_offset_us"]) < 1000.0, a["clock_offset_source"]
    assert a["force_prediction_lag_ms"] is not None and abs(a["force_prediction_lag_ms"]) < 5.0, _context(a)
    assert a["force_prediction_rms_n"] < 0.1 and a["force_prediction_max_n"] < 0.5, _context(a)


def test_the_prediction_leads_the_slave_force_by_the_measured_forward_delay(arc_run):
    a = arc_run["audit"]
    fwd = a["forward_delay_ms"]
    assert DELAY_MS <= fwd["p50"] < DELAY_MS + 10.0 and fwd["emulated_p50"] == pytest.approx(DELAY_MS), fwd
    # per sample: F_e fits the prediction sent one measured delay earlier (each sample's own
    # delay, so the link's jitter does not smear it), both links
    assert 0.0 <= a["force_prediction_lead_beyond_delay_ms"] <= 40.0, _context(a)
    if arc_run["link"] == "tcp":
        # and as one lag of the whole records: over zenoh its correlation peak sits at the 0.7
        # threshold (forward delay p99 14-43 ms above its p50 on loopback, TCP 1-1.5 ms), so
        # that reading is a TCP check; zenoh's is the per-sample fit above
        assert a["force_prediction_lead_ms"] is not None, _context(a)
        assert -10.0 < a["force_prediction_lead_minus_forward_delay_ms"] < 50.0, (a["force_prediction_lead_ms"], fwd,
                                                                                  _context(a))


def test_the_received_force_is_one_backward_delay_late(arc_run):
    a = arc_run["audit"]
    bwd, fwd = a["backward_delay_ms"], a["forward_delay_ms"]
    assert DELAY_MS <= bwd["p50"] < DELAY_MS + 10.0, bwd  # per sample: F_e arrives one measured delay old
    if arc_run["link"] != "tcp":
        return  # the whole-record correlations below are read over TCP (zenoh's jitter: module docstring)
    assert a["received_force_lag_ms"] is not None, _context(a)
    assert -10.0 < a["received_force_lag_minus_backward_delay_ms"] < 20.0, (a["received_force_lag_ms"], bwd,
                                                                            _context(a))
    assert a["raw_force_lag_ms"] is not None, _context(a)
    assert -20.0 < a["raw_force_lag_ms"] - fwd["p50"] - bwd["p50"] < 60.0, (a["raw_force_lag_ms"], _context(a))


def test_the_estimate_converges_on_both_sites(arc_run):
    a = arc_run["audit"]
    for key in ("theta_e_error_final", "theta_recv_error_final"):
        assert all(e < b for e, b in zip(a[key][:4], THETA_BOUNDS)), (key, a[key])
        assert a[key][4:] == [0.0, 0.0]                 # C_e is known (its box is [0, 0])
    assert all(e < 3 * b for e, b in zip(a["theta_e_error_rms"][:4], THETA_BOUNDS)), a["theta_e_error_rms"]
    assert a["object_error_rms_m"] < 5e-3 and a["master_error_rms_m"] < 1e-3, _context(a)


def test_nothing_is_non_finite_and_the_summary_says_what_was_measured(arc_run):
    from hapbridge.analysis.arc_audit import summary_lines

    a = arc_run["audit"]
    for role, s in a["sites"].items():
        assert s["nonfinite_steps"] == 0 and s["safety"]["nonfinite_inputs"] == 0, (role, s["nonfinite_columns"])
        assert s["stats_recorded"] and s["loop"]["steps"] > 0.9 * 1000 * a["overlap_s"], s["loop"]
        assert s["state_bits_steps"]["estimator_frozen"] == 0
    text = "\n".join(summary_lines(a))
    lead = a["force_prediction_lead_ms"]
    assert f"lead over the slave's force: {'n/a' if lead is None else f'{lead:.1f} ms'};" in text
    assert "period error p50/p99/max" in text
    assert (arc_run["out"] / "audit.json").is_file()


def test_the_demo_s_verdict_judges_what_the_audit_measured(arc_run):
    """The verdict (analysis/verdict.py) of the same run: bounded and the prediction not
    delayed, the ARC master's device judged against its limits from stats.json."""
    v = arc_run["verdict"]
    a = arc_run["audit"]
    assert v.passed, v.line()
    assert "bounded (no non-finite value in either site's records)" in v.met
    assert f"force prediction not delayed (lag {a['force_prediction_lag_ms']:.3g} ms, |lag| <= 5 ms)" in v.met
    st = arc_run["stats"]["master"]
    assert st["limits"]["devices"] and {"x_m0_m", "x_m1_m"} <= set(st["records_abs_max"])
