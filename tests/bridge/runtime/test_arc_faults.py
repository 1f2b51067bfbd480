"""The ARC channel under real faults, as two daemon processes over TCP: the slave frozen
for 0.5 s (SIGSTOP) and resumed, the slave killed mid-task and restarted. The operator's
hand is on the master: the predicted environment force ramps out, never steps; the
simulated team holds the object; both sites recover."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from hapbridge.analysis.records import load_records
from hapbridge.bridge import launch

from .harness import freeze, stop_sites

pytestmark = pytest.mark.slow

WATCHDOG_MS = 100.0
RAMP_MS = 20.0
DELAY_MS = 100.0


def _start(out, **kw):
    m_cfg, s_cfg = launch.site_configs(out, link="tcp", rerun="off", watchdog_ms=WATCHDOG_MS, delay_ms=DELAY_MS,
                                       channel="arc", **kw)
    master = launch.SiteProcess(m_cfg, out / "master", launch.control_socket_of(m_cfg))
    slave = launch.SiteProcess(s_cfg, out / "slave", launch.control_socket_of(s_cfg))
    assert launch.wait_connected([master, slave], 40.0), master.log_text() + slave.log_text()
    return s_cfg, master, slave


def _ramp_out_ms(dm, cm, t_from_ns):
    """From the master's last fresh estimate before ``t_from_ns`` + a gap: ms until the
    predicted force driving its target is 0, and the largest change of it in one period."""
    t = dm[:, cm["t_ns"]]
    fresh = dm[:, cm["fresh_samples"]] > 0
    fe = np.abs(dm[:, [cm["f_env0_n"], cm["f_env1_n"]]]).max(axis=1)
    before = np.flatnonzero(fresh & (t < t_from_ns))
    last = before[-1]
    gap = np.flatnonzero(fresh[last + 1:])
    end = last + 1 + (gap[0] if gap.size else len(t) - last - 1)
    zero = np.flatnonzero(fe[last:end] == 0.0)
    assert zero.size, "the predicted force never reached 0 during the gap"
    return (t[last + zero[0]] - t[last]) * 1e-6, (t[end] - t[last]) * 1e-6


def test_a_frozen_slave_ramps_the_predicted_force_out_the_team_holds_and_both_recover(tmp_path):
    out = tmp_path / "run"
    _, master, slave = _start(out)
    try:
        time.sleep(4.0)
        t_stop = time.perf_counter_ns()          # one host: the daemons' clock
        freeze(slave, 0.5)
        time.sleep(3.0)
    finally:
        codes = stop_sites(master, slave)
    assert codes == [0, 0], master.log_text() + slave.log_text()
    dm, cm, _ = load_records(out / "master")
    ds, cs, _ = load_records(out / "slave")
    # master: within watchdog + ramp + one period of its last fresh estimate the predicted force is 0
    out_ms, gap_ms = _ramp_out_ms(dm, cm, t_stop + int(DELAY_MS * 1e6) + 5_000_000)
    assert gap_ms > 400.0, gap_ms
    assert out_ms <= WATCHDOG_MS + RAMP_MS + 1.0 + 1.0, out_ms     # (+1 ms: the loop period's quantisation)
    g = dm[:, cm["remote_gain"]]
    assert np.diff(g).min() >= -1.0 / RAMP_MS - 1e-9                # never faster than the ramp
    t = dm[:, cm["t_ns"]]
    later = t > t_stop + 1_500_000_000                               # 1 s after the slave resumed (before the stop)
    back = later & (g == 1.0)
    assert back.any() and np.abs(dm[back][:, [cm["f_env0_n"], cm["f_env1_n"]]]).max() > 0.0   # ramped back in
    # the command on the operator's hand never moved by more than the slew limit per period
    step = np.abs(np.diff(dm[:, [cm["cmd0_n"], cm["cmd1_n"]]], axis=0)).max()
    assert step <= 4.0 + 1e-9                                        # 10 % of the 40 N limit
    # slave: the stall is a fault; the object reference froze and the object was held near it
    t_s = ds[:, cs["t_ns"]]
    gap = int(np.argmax(np.diff(t_s)))
    assert (t_s[gap + 1] - t_s[gap]) * 1e-6 > 400.0
    gs = ds[:, cs["remote_gain"]]
    after = np.arange(gap + 1, min(gap + 1 + 60, len(t_s)))
    assert gs[gap + 2] < 1.0 and np.ptp(ds[after, cs["x_in0_m"]]) < 1e-4   # ramping out from the step after
    k_m = 10.0
    x_o = ds[after][:, [cs["x_o0_m"], cs["x_o1_m"]]]
    x_in = ds[after][:, [cs["x_in0_m"], cs["x_in1_m"]]]
    assert np.abs(x_o - k_m * x_in).max() < 5e-3
    assert np.isfinite(ds[:, cs["tau_max_nm"]]).all()
    back = np.flatnonzero((t_s > t_stop + 1_500_000_000) & (gs == 1.0))
    assert back.size > 500                                                          # recovered ...
    x_od = ds[back][:, [cs["x_od0_m"], cs["x_od1_m"]]]
    assert np.abs(ds[back][:, [cs["x_o0_m"], cs["x_o1_m"]]] - x_od).max() < 5e-3   # ... and tracking again


def test_a_killed_slave_leaves_the_master_safe_and_a_restarted_one_is_followed(tmp_path):
    out = tmp_path / "run"
    s_cfg, master, slave = _start(out)
    try:
        time.sleep(3.0)
        t_kill = time.perf_counter_ns()
        os.kill(slave.proc.pid, signal.SIGKILL)
        slave.wait(5)
        time.sleep(1.0)
        slave2 = launch.SiteProcess(s_cfg, out / "slave2", launch.control_socket_of(s_cfg))
        assert launch.wait_connected([master, slave2], 30.0), master.log_text() + slave2.log_text()
        time.sleep(2.0)
    finally:
        codes = stop_sites(master, slave2)
    assert codes == [0, 0], master.log_text() + slave2.log_text()
    dm, cm, _ = load_records(out / "master")
    out_ms, gap_ms = _ramp_out_ms(dm, cm, t_kill + int(DELAY_MS * 1e6) + 5_000_000)
    assert out_ms <= WATCHDOG_MS + RAMP_MS + 2.0, out_ms
    # the killed slave's records are readable up to shortly before the kill
    ds, cs, _ = load_records(out / "slave")
    assert (t_kill - ds[-1, cs["t_ns"]]) * 1e-9 < 1.0
    # the master follows the new slave: fresh estimates, the gain back to 1
    d2, c2, _ = load_records(out / "slave2")
    t = dm[:, cm["t_ns"]]
    back = t[(t > d2[0, c2["t_ns"]]) & (dm[:, cm["remote_gain"]] == 1.0)]
    assert back.size and (back[0] - d2[0, c2["t_ns"]]) * 1e-9 < 2.0
    step = np.abs(np.diff(dm[:, [cm["cmd0_n"], cm["cmd1_n"]]], axis=0)).max()
    assert step <= 4.0 + 1e-9
