"""The per-site control logic on a fake clock: two sites in lock-step over a
simulated wire (no threads, no sockets)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hapbridge.drivers.base import DeviceSpec, HapticDevice, Sample, Status

from .harness import Pair, load_template

MS = 1_000_000


def _pair(delay_s: float = 0.0, **kw) -> Pair:
    m, s = load_template("master"), load_template("slave")
    m["delay"] = {"backward": {"kind": "constant", "value_s": delay_s}}
    s["delay"] = {"forward": {"kind": "constant", "value_s": delay_s}}
    return Pair(m, s, **kw)


def test_samples_flow_both_ways_and_total_delay_is_network_plus_emulated():
    p = _pair(delay_s=0.03, net_delay_ns=2 * MS)
    p.step(1500)
    for role in ("master", "slave"):
        site = p.master if role == "master" else p.slave
        assert site.receiver.seq.accepted > 1400
        d = site.delay_summary()
        # network 2 ms exactly (wire), emulated 30 ms, release quantised to the 1 ms loop
        assert d["network"]["p50"] == pytest.approx(2.0, abs=1e-6)
        assert d["emulated"]["p50"] == pytest.approx(30.0, abs=1e-6)
        assert 32.0 - 1e-6 <= d["total"]["p50"] <= 33.0 + 1e-6
        assert d["total"]["max"] <= 33.0 + 1e-6
    # the slaves moved toward the wall following the masters
    data, c = p.records("slave")
    assert np.nanmax(data[:, c["pos_m[0]"]]) > 0.005


def test_switching_tdpc_keeps_the_summed_channel_energy_nonnegative_with_delay():
    p = _pair(delay_s=0.1, net_delay_ns=1 * MS)
    p.step(4000)  # 4 s: masters push the slaves into the wall (contact)
    dm, cm = p.records("master")
    ds, cs = p.records("slave")
    assert np.nanmax(ds[:, cs["pos_m[0]"]]) > 0.01  # in contact with the wall at 0.01 m
    energy = dm[:, cm["energy_j"]] + ds[:, cs["energy_j"]]  # same fake clock: aligned rows
    assert energy.min() >= -1e-9
    assert energy[-1] > 0


def test_without_passivity_control_the_same_run_is_not_passive():
    """The check above can fail: mode none (thesis Case 0) with the same delay."""
    m, s = load_template("master"), load_template("slave")
    for d in (m, s):
        d["controller"]["mode"] = "none"
    m["delay"] = {"backward": {"kind": "constant", "value_s": 0.1}}
    s["delay"] = {"forward": {"kind": "constant", "value_s": 0.1}}
    p = Pair(m, s, net_delay_ns=MS)
    p.step(4000)
    dm, cm = p.records("master")
    ds, cs = p.records("slave")
    energy = dm[:, cm["energy_j"]] + ds[:, cs["energy_j"]]
    assert energy.min() < -1e-4


def test_watchdog_trips_within_one_period_and_ramps_remote_force_to_zero():
    p = _pair(net_delay_ns=MS)
    p.step(2000)
    assert not p.master.sup.safe
    p.s2m.cut = True  # the slave's frames stop arriving
    p.step(400)
    sup = p.master.sup
    assert sup.watchdog_trips == 1
    trip = [e for e in sup.events if e[1] == "watchdog_trip"][0][0]
    last_fresh = sup.last_fresh_ns
    wd = sup.watchdog_ns
    assert last_fresh + wd < trip <= last_fresh + wd + p.period_ns
    dm, c = p.records("master")
    t = dm[:, c["t_ns"]]
    f_mc = dm[:, c["f_mc_n[0]"]]
    g = dm[:, c["remote_gain"]]
    # ramped, never stepped: the gain changes by at most period/ramp per step
    assert np.abs(np.diff(g)).max() <= p.period_ns / sup.ramp_ns + 1e-12
    # remote force reaches zero within watchdog + ramp + one period of the last fresh sample
    after = t >= last_fresh + wd + sup.ramp_ns + p.period_ns
    assert after.any() and np.all(f_mc[after] == 0.0)
    # and the master still feels local damping (PC active whenever it moves)
    moving = after & (np.abs(dm[:, c["vel_m_s[0]"]]) > 1e-4)
    assert np.all(dm[moving, c["pc_active[0]"]] == 1.0)
    # recovery with a ramp-in when samples return
    p.s2m.cut = False
    p.step(300)
    assert any(e[1] == "watchdog_recover" for e in sup.events)
    assert p.master.sup.remote.value == 1.0


class NanAfter(HapticDevice):
    """A 1-DOF double whose readings turn non-finite between two times (a sensor glitch)."""

    type_name = "nan-after"

    def __init__(self, clock, start_ns: int, stop_ns: int) -> None:
        super().__init__()
        self.spec = DeviceSpec("nan", "test", 1, 1, 10.0, 1e3, 10.0, 1.0, 1000.0)
        self.clock = clock
        self.start_ns, self.stop_ns = start_ns, stop_ns
        self.commands = []

    def _open(self):
        pass

    def _close(self):
        pass

    def _read(self):
        now = self.clock()
        x = math.nan if self.start_ns <= now < self.stop_ns else 0.001 * math.sin(now * 1e-9)
        return Sample(now, self._next_seq(), np.array([x]), np.array([0.0 if math.isnan(x) else 0.001]), status=Status.SIMULATED)

    def _apply_force(self, f):
        self.commands.append(float(f[0]))


def test_nan_from_a_device_gives_safe_state_and_event_and_never_a_command():
    m, s = load_template("master"), load_template("slave")
    from hapbridge.sim_devices.clock import FakeClock

    clock_holder = {}

    def clk():
        return clock_holder["c"]()

    t_bad = 1_000_000_000 + 500 * MS
    devs = [NanAfter(clk, t_bad, t_bad + 50 * MS), NanAfter(clk, 10**18, 10**18)]
    clock = FakeClock(1_000_000_000)  # the devices share the pair's clock
    clock_holder["c"] = clock
    p = Pair(m, s, net_delay_ns=MS, master_devices=devs, clock=clock)
    p.step(1000)
    sup = p.master.sup
    kinds = [e[1] for e in sup.events]
    assert "nonfinite_input" in kinds and "device_recover" in kinds
    assert sup.nonfinite_inputs >= 1
    assert all(math.isfinite(f) for f in devs[0].commands)
    # the bad port sent 0 (never NaN) while faulted; the slave never saw a bad value
    assert p.slave.sup.remote_invalid == 0
    dm, c = p.records("master")
    t = dm[:, c["t_ns"]]
    bad = (t >= t_bad) & (t < t_bad + 50 * MS)
    assert np.all(dm[bad, c["v_sent_m_s[0]"]] == 0.0)
    # the faulted port's command ramps down, never steps
    cmd = dm[:, c["dev_gain[0]"]]
    assert np.abs(np.diff(cmd)).max() <= p.period_ns / sup.ramp_ns + 1e-12


def test_loss_duplication_reordering_counters_and_bounded_forces():
    kw = {"s2m": {"loss": 0.05, "duplicate": 0.03, "reorder": 0.03, "seed": 7},
          "m2s": {"loss": 0.05, "duplicate": 0.03, "reorder": 0.03, "seed": 8}}
    p = _pair(delay_s=0.02, net_delay_ns=MS, wire_kw=kw)
    p.step(3000)
    for wire in (p.s2m, p.m2s):  # a clean tail, so every loss is followed by a delivered frame
        wire.loss = wire.duplicate = wire.reorder = 0.0
    p.step(100)
    for wire, site in ((p.s2m, p.master), (p.m2s, p.slave)):
        inj = wire.injected
        seq = site.receiver.seq
        assert inj["lost"] > 50 and inj["duplicated"] > 30 and inj["reordered"] > 30
        assert seq.lost == inj["lost"]
        assert seq.duplicates == inj["duplicated"]
        assert seq.reordered == inj["reordered"]
    dm, cm = p.records("master")
    ds, cs = p.records("slave")
    for d, c in ((dm, cm), (ds, cs)):
        for i in range(2):
            assert np.all(np.isfinite(d[:, c[f"cmd_n[{i}]"]]))
            assert np.abs(d[:, c[f"cmd_n[{i}]"]]).max() <= 10.0
    energy = dm[:, cm["energy_j"]] + ds[:, cs["energy_j"]]
    assert energy.min() >= -1e-9


def test_out_of_range_remote_value_is_refused_with_an_event():
    p = _pair(net_delay_ns=MS)
    p.step(100)
    from hapbridge.bridge.net import protocol

    # a frame of another incarnation than the peer's is not even looked at
    stranger = protocol.encode(protocol.Frame(protocol.MsgType.SAMPLES, p.slave.cfg.session, 1, 0, 101, p.clock(),
                                              (5000.0, 0.0), boot=p.slave.boot ^ 1, peer_boot=p.master.boot))
    p.master.receiver.on_frame(stranger, p.clock())
    p.step(2)
    assert p.master.receiver.dropped["unknown_boot"] == 1 and p.master.sup.remote_invalid == 0
    # one with the peer's boot (sniffed from the wire) is checked and refused by its value
    bad = protocol.encode(protocol.Frame(protocol.MsgType.SAMPLES, p.slave.cfg.session, 1, 0, 102, p.clock(),
                                         (5000.0, 0.0), boot=p.slave.boot, peer_boot=p.master.boot))
    p.master.receiver.on_frame(bad, p.clock())
    p.step(5)
    assert p.master.sup.remote_invalid == 1
    assert any(e[1] == "remote_invalid" for e in p.master.sup.events)
    assert max(abs(x) for x in p.master.receiver.values) < 1000.0


@pytest.mark.parametrize("action", ["warn", "safe", "refuse"])
def test_measured_delay_rate_above_eps_is_acted_on(action):
    m, s = load_template("master"), load_template("slave")
    for d in (m, s):
        d["controller"]["eps"] = 0.2
        d["safety"]["on_delay_rate"] = action
    # T(t) = 0.1 + 0.05 sin(10 t): |dT/dt| up to 0.5 > eps = 0.2
    s["delay"] = {"forward": {"kind": "sines", "offset_s": 0.1, "terms": [[0.05, 10.0]]}}
    m["delay"] = {"backward": {"kind": "constant", "value_s": 0.0}}
    p = Pair(m, s, net_delay_ns=MS)
    p.step(1500)
    sl = p.slave
    assert 0.3 < sl.receiver.rate.abs_max < 0.7  # measured from the samples, block-averaged
    events = [e for e in sl.sup.events if e[1] == "delay_rate"]
    assert events and "eps = 0.2" in events[0][2]
    assert (sl.sup.stop_reason is not None) == (action == "refuse")
    data, c = p.records("slave")
    after = data[:, c["t_ns"]] > events[0][0]
    safe_after = (data[after, c["safe"]] == 1.0).sum()
    if action == "safe":
        assert safe_after > 50  # forced into the safe state while the rate exceeds eps
    else:
        assert safe_after == 0
    # the master side saw a constant delay: no event there
    assert not [e for e in p.master.sup.events if e[1] == "delay_rate"]


@pytest.mark.slow
def test_stalls_and_bursts_keep_the_channel_passive():
    """A loaded machine: the master's loop stalls 40 ms every 300 ms and the wire
    holds frames back for 60 ms every 250 ms, then delivers them at once."""
    p = _pair(delay_s=0.03, net_delay_ns=MS)
    for k in range(5000):
        if (k % 250) >= 60:
            p.m2s.deliver()
            p.s2m.deliver()
        now = p.clock()
        if (k % 300) >= 40:
            p.master.step(now, 0)
        p.slave.step(now, 0)
        p.m2s.enqueue()
        p.s2m.enqueue()
        p.clock.advance_ns(p.period_ns)
    dm, cm = p.records("master")
    ds, cs = p.records("slave")
    # align the slave's integral to the master's steps (zero-order hold, as the audit does)
    idx = np.searchsorted(ds[:, cs["t_ns"]], dm[:, cm["t_ns"]], side="right") - 1
    energy = dm[:, cm["energy_j"]] + ds[idx, cs["energy_j"]]
    assert dm.shape[0] < 4400 and np.nanmax(ds[:, cs["pos_m[0]"]]) > 0.01
    assert energy.min() >= -1e-9, energy.min()


def test_channel_on_a_chosen_axis_of_3dof_devices_and_other_axes_held():
    """Masters move along their y axis (operator on axis 1), slaves carry the channel
    on z with the sign flipped; the remaining axes are held by the local spring-damper."""
    m, s = load_template("master"), load_template("slave")
    for d in m["devices"]:
        d["options"]["dof"] = 3
        d["options"]["operator"]["axis"] = 1  # the hand holds the other axes at 0
        d["axis"] = 1
    for d in s["devices"]:
        d["options"]["dof"] = 3
        d["options"]["initial_position_m"] = [0.01, -0.02, 0.0]  # held there by the site's spring-damper
        d["options"]["environment"] = {"kind": "free"}
        d["axis"] = 2
        d["sign"] = -1.0  # channel forward = device -z
    p = Pair(m, s, net_delay_ns=MS)
    p.step(1500)
    for site in (p.master, p.slave):
        for dev, cfg in zip(site.devices, site.cfg.devices):
            others = [a for a in range(3) if a != cfg.axis]
            start = np.array(site.half.io[cfg.port].hold_x)
            assert np.abs(dev.x[others] - start[others]).max() < 2e-3  # held near where they started
    ds, cs = p.records("slave")
    # channel position = sign * z: the slaves moved toward -z while the masters moved +y
    assert np.nanmax(ds[:, cs["pos_m[0]"]]) > 0.005
    assert min(dev.x[2] for dev in p.slave.devices) < -0.004


@pytest.mark.parametrize("channel", ["tdpc", "arc"])
def test_clock_pings_of_either_channel_are_answered_and_give_an_offset(channel):
    """A ping carries its site's channel kind: a peer of the ARC channel decodes only ARC
    frames, so a ping without it was refused (reason ``channel``) and no ARC record had a
    clock-offset estimate."""
    from hapbridge.bridge.net.clock_sync import ClockOffsetEstimator

    p = Pair(load_template("master", channel), load_template("slave", channel))
    for site in (p.master, p.slave):
        site.receiver.clock_sync = ClockOffsetEstimator()
    p.step(20)
    for site in (p.master, p.slave):
        site.ping(p.clock())
    p.step(5)
    for site in (p.master, p.slave):
        rx = site.receiver
        assert rx.decoder.counts["rejected"]["channel"] == 0
        assert rx.pings_answered == 1 and rx.pongs == 1
        assert rx.offset_valid and rx.offset_ns == 0          # one fake clock, a symmetric wire
