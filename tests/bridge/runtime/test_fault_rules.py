"""The rules behind the fault handling, on a fake clock: sequence jumps, stalls,
ramps, the slew limit, the shutdown ramp, the age rule and peer identity."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from hapbridge.bridge.config import DeviceConfig, SafetyConfig
from hapbridge.bridge.net import protocol
from hapbridge.bridge.runtime.device_io import DeviceIO
from hapbridge.bridge.runtime.safety import Ramp, SafetySupervisor
from hapbridge.bridge.runtime.stats import SeqTracker
from hapbridge.sim_devices.point_mass import PointMassDevice

from .harness import Pair, load_template, reincarnate

P = 1_000_000


# --- sequence tracking --------------------------------------------------------------


def test_one_frame_far_ahead_is_not_adopted_and_the_real_stream_goes_on():
    t = SeqTracker()
    for s in range(1, 101):
        assert t.observe(s) == 1
    assert t.observe(2**31 - 1) == -1  # a forged jump: held, not used
    assert all(t.observe(s) == 1 for s in range(101, 201))  # the real sender is not locked out
    assert t.highest == 200 and t.seq_jumps == 1 and t.resyncs == 0 and t.lost == 0


def test_a_jump_confirmed_by_consecutive_frames_is_followed():
    t = SeqTracker(max_jump=1000, confirm=3)
    for s in range(1, 51):
        t.observe(s)
    far = 50 + 5000  # a long outage, or a sender that restarted its counter
    assert [t.observe(far + k) for k in range(4)] == [-1, -1, 1, 1]
    assert t.highest == far + 3 and t.resyncs == 1


def test_reset_forgets_the_stream_for_a_new_peer():
    t = SeqTracker()
    for s in range(1, 7001):
        t.observe(s)
    assert t.observe(1) == -1  # far behind: too old
    t.reset()
    assert [t.observe(s) for s in (1, 2, 3)] == [1, 1, 1] and t.highest == 3


# --- ramps and the supervisor ---------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(1, 400 * P), min_size=5, max_size=60), st.lists(st.booleans(), min_size=60, max_size=60))
def test_a_ramp_never_moves_more_than_one_period_per_update_however_long_the_gap(gaps, targets):
    r = Ramp(20 * P, 1.0, max_step_ns=P)
    t = 0
    prev = r.update(t)
    for gap, tg in zip(gaps, targets):
        r.target = 1.0 if tg else 0.0
        t += gap
        v = r.update(t)
        assert abs(v - prev) <= P / (20 * P) + 1e-12
        prev = v


def test_a_loop_stall_is_a_fault_then_recovers_with_a_ramp():
    sup = SafetySupervisor(1, SafetyConfig(watchdog_ms=100, ramp_ms=20), eps=1.0, period_ns=P)
    t = 0
    for _ in range(50):  # fresh samples every period: gain ramps to 1
        sup.remote_fresh(t)
        g = sup.update(t)
        t += P
    assert g == 1.0
    t += 150 * P  # the process was stopped 150 ms
    sup.remote_fresh(t)  # ... and a fresh sample is there at once
    sup.loop_stall(t, 151 * P)
    gains = [sup.update(t)]
    assert sup.safe and gains[0] == 1.0  # the safe state starts here: the ramp out starts at the next period
    kinds = [e[1] for e in sup.events]
    assert "loop_stall" in kinds
    for _ in range(60):
        t += P
        sup.remote_fresh(t)
        gains.append(sup.update(t))
    assert np.all(np.abs(np.diff(gains)) <= 1 / 20 + 1e-12)
    assert min(gains) == 0.0 and gains[-1] == 1.0  # out for the ramp, back in after it
    kinds = [e[1] for e in sup.events]
    assert kinds.count("stall_recover") == 1 and "watchdog_trip" not in kinds  # the samples never went stale


def test_shutdown_ramps_every_gain_out_and_nothing_ramps_back_in():
    sup = SafetySupervisor(2, SafetyConfig(watchdog_ms=100, ramp_ms=20, recover_samples=2), eps=1.0, period_ns=P)
    t = 0
    for _ in range(30):
        sup.remote_fresh(t)
        sup.update(t)
        t += P
    sup.device_bad(1, t, "glitch", nonfinite=False)
    sup.begin_shutdown(t)
    for _ in range(25):
        t += P
        sup.remote_fresh(t)
        sup.update(t)
        sup.device_good(1, t)  # the fault ends during the shutdown: it must not ramp back in
        sup.device_gain(0, t)
        sup.device_gain(1, t)
    assert sup.forces_out and [e[1] for e in sup.events].count("shutdown") == 1


# --- the slew limit --------------------------------------------------------------------


@settings(max_examples=80, deadline=None)
@given(st.lists(st.floats(-50.0, 50.0), min_size=2, max_size=40), st.integers(1, 3))
def test_no_command_sequence_moves_a_device_more_than_the_slew_limit_per_period(forces, dof):
    dev = PointMassDevice(dof=dof, mass_kg=0.1, max_force_n=100.0)
    dev.open()
    dev.activate()
    sup = SafetySupervisor(1, SafetyConfig(watchdog_ms=100, ramp_ms=20), eps=1.0, period_ns=P)
    io = DeviceIO(0, DeviceConfig("d", "point-mass", 0, max_force_n=10.0, max_force_step_n=0.7), dev, sup,
                  max_position_m=1.0, max_velocity_m_s=5.0)
    prev = np.zeros(dof)
    for k, f in enumerate(forces):
        io.read(k * P)
        if k % 7 == 3:
            io.set_faulted()
        else:
            io.set_command(f)
        io.write(k * P)
        now = dev.last_force_n.copy()
        assert np.linalg.norm(now - prev) <= 0.7 + 1e-9
        assert np.linalg.norm(now) <= 10.0 + 1e-9
        prev = now
    if abs(forces[0]) > 0.7:
        assert sup.force_slew_limited > 0  # the very first command already had to be cut


# --- the age rule and peer identity on two fake-clock sites -------------------------------


def _pair(**kw):
    m, s = load_template("master"), load_template("slave")
    m["delay"] = {"backward": {"kind": "constant", "value_s": 0.0}}
    s["delay"] = {"forward": {"kind": "constant", "value_s": 0.2}}  # emulated: excluded from the age
    return Pair(m, s, net_delay_ns=P, **kw)


def test_emulated_delay_is_not_age_but_a_frame_held_in_the_network_is():
    p = _pair()
    p.step(1500)
    assert p.slave.receiver.dropped["stale"] == 0 and not p.slave.sup.safe  # 200 ms emulated, 1 ms network
    p.m2s.delay_ns = 150 * P  # the wire now holds every frame 150 ms: older than the watchdog
    p.step(600)
    # frames arrive from the 150th step on and are released 200 ms later: 250 of them, all stale
    assert p.slave.receiver.dropped["stale"] >= 240 and p.slave.sup.safe
    data, c = p.records("slave")
    used_stale = (data[:, c["safe"]] == 0) & (data[:, c["remote_age_ms"]] > 101.0)
    assert not used_stale.any()


def test_a_restarted_peer_is_adopted_when_the_old_one_is_quiet_and_refused_while_it_sends():
    p = _pair()
    p.step(800)
    rx = p.master.receiver
    old = p.slave.boot
    # a second incarnation says HELLO while the real slave is still sending: refused
    intruder = protocol.encode(protocol.Frame(protocol.MsgType.HELLO, p.slave.session, 1, 0, 0, p.clock(),
                                              p.slave.hello_body, boot=old ^ 0x5A5A))
    rx.on_frame(intruder, p.clock())
    p.step(50)
    assert rx.peer_boot == old and rx.boot_rejected == 1 and not p.master.sup.safe
    # the real slave goes quiet (crashed), a new one starts and says HELLO: adopted at once
    p.s2m.cut = True
    p.step(300)
    assert p.master.sup.safe
    new_boot = old ^ 0x00FF
    reincarnate(p.slave, new_boot)
    p.s2m.cut = False
    p.slave.hello(p.clock())
    p.step(200)
    assert rx.peer_boot == new_boot and rx.peer_restarts == 1 and not p.master.sup.safe
    assert rx.seq.highest is not None and rx.seq.highest < 300  # the tracker started again


def test_nothing_is_sent_before_the_peer_said_hello():
    m, s = load_template("master"), load_template("slave")
    p = Pair(m, s, net_delay_ns=P)
    p.slave.outbox.q.clear()  # the slave's HELLO is lost, and so is everything after it
    p.s2m.cut = True
    p.step(100)
    assert p.master.receiver.peer_boot is None
    assert p.master.samples_held_back == 100 and p.master.seq_out == 0  # the master sent no sample
    assert math.isnan(p.master.receiver.held_age_ms(p.clock()))


def test_a_hello_of_a_differently_configured_peer_is_refused_and_counted():
    """A HELLO whose port layout, channel parameter, role or agreement digest differ from this
    site's, or of another session: the peer is never adopted, nothing is sent to it, and each
    refusal is counted by reason with a sentence that names the difference."""
    p = _pair()
    p.step(300)
    rx = p.master.receiver
    real = rx.peer_boot
    body = p.slave.hello_body
    bad = {"ports": (body._replace(n_values=body.n_values + 1), p.slave.session),     # one more slave port
           "parameter": (body._replace(parameter=10.0), p.slave.session),            # another channel parameter
           "role": (p.master.hello_body, p.slave.session),                           # a second master site
           "digest": (body._replace(digest=bytes(16)), p.slave.session),             # another build's agreement
           "session": (body, p.slave.session + 1)}                                   # another session
    for reason, (hello, session) in bad.items():
        frame = protocol.encode(protocol.Frame(protocol.MsgType.HELLO, session, 1, 0, 0, p.clock(), hello,
                                               boot=real ^ 0x1111))
        rx.on_frame(frame, p.clock())
        p.step(5)
        assert rx.last_refusal.reason == reason, rx.last_refusal
        assert rx.check_hello(frame, "127.0.0.1:9") == reason  # the TCP handshake refuses it the same way
    assert rx.peer_boot == real and rx.boot_rejected == 0 and not p.master.sup.safe
    assert rx.peer_mismatch == 2 * len(bad) and all(rx.refused[r] == 2 for r in bad)
    texts = [d for _, k, d in p.master.sup.events if k == "peer_mismatch"]
    assert len(texts) == len(bad)  # one event per reason
    assert f"is in session {p.slave.session + 1} " in texts[-1] and f"session is {p.slave.session} " in texts[-1]
    role = next(t for t in texts if "a master site; this site is a master too" in t or "another master site" in t)
    assert "check role in" in role
