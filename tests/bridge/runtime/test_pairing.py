"""Mutual pairing on a fake clock, several sites on one shared medium (as zenoh is): a site
uses a peer's samples and drives its devices only while that peer has adopted it too.

A person's hand is on every device: a second site of one role started with the same config
(a twin) must never feel a remote force or see its slaves move while its counterpart is
paired with another incarnation, and it takes over only when that pairing ends.
"""

from __future__ import annotations

import numpy as np
import pytest

from hapbridge.bridge.runtime.site_log import SiteLog

from .harness import Bus, load_template

CHANNELS = ["tdpc", "arc"]


class BusLink:
    """What the site log asks of a link, for sites on a :class:`Bus`."""

    def where(self) -> str:
        return "the bus"

    def diagnosis(self) -> dict:
        return {"kind": "bus", "connected": True}


def _pair_on_a_bus(channel: str) -> Bus:
    bus = Bus()
    bus.add("master", load_template("master", channel))
    bus.add("slave", load_template("slave", channel))
    bus.step(500 if channel == "tdpc" else 1200)  # the ARC configs delay each way by 500 ms
    m, s = bus.sites["master"], bus.sites["slave"]
    assert m.receiver.paired and s.receiver.paired and not m.sup.safe and not s.sup.safe
    return bus


def _never_driven(bus: Bus, name: str, rows=slice(None)) -> None:
    """The site never took a remote sample and its remote gain stayed 0: the safe state."""
    d, c = bus.records(name)
    d = d[rows]
    assert d.shape[0] > 0
    assert d[:, c["fresh_samples"]].sum() == 0
    assert d[:, c["remote_gain"]].max() == 0.0 and d[:, c["safe"]].min() == 1.0


@pytest.mark.parametrize("channel,end", [("tdpc", "quiet"), ("tdpc", "bye"), ("arc", "quiet")])
def test_a_twin_slave_stays_safe_and_takes_over_only_when_the_pairing_ends(channel, end):
    bus = _pair_on_a_bus(channel)
    m, s = bus.sites["master"], bus.sites["slave"]
    twin = bus.add("twin", load_template("slave", channel))
    bus.step(3000)  # three HELLO periods
    _never_driven(bus, "twin")
    rx = twin.receiver
    # the master's stream is addressed to the slave: every sample dropped on arrival
    assert rx.dropped["not_paired"] > 2500 and rx.dropped["unknown_boot"] == 0
    assert rx.peer_boot == m.boot and rx.peer_pairs == s.boot and not rx.paired
    assert twin.seq_out == 0 and twin.samples_held_back == 3000  # it sent the master no sample
    if channel == "tdpc":  # the twin's slaves hold their position (the hand feels no step)
        d, c = bus.records("twin")
        for i in range(twin.n):
            assert np.ptp(d[:, c[f"pos_m[{i}]"]]) < 1e-9
    # the master keeps its slave: the twin's HELLOs are refused, nothing else changes
    assert m.receiver.peer_boot == s.boot and m.receiver.boot_rejected >= 2 and m.receiver.paired
    dm, cm = bus.records("master")
    assert dm[-3000:, cm["safe"]].max() == 0.0
    story = SiteLog(twin, BusLink()).story(bus.clock())[1]
    assert f"the master at the bus is paired with another slave, boot {s.boot:08x}" in story
    assert "safe state" in story
    # the pairing ends: the slave goes quiet (killed, unplugged), or says goodbye
    if end == "bye":
        s.hello(bus.clock(), bye=True)
        bus.step(1)
    bus.muted.add("slave")
    n_before = bus.records("twin")[0].shape[0]
    bus.step(2500 if channel == "tdpc" else 3000)  # the watchdog (quiet), the twin's next HELLO, the delay
    assert m.receiver.peer_boot == twin.boot and m.receiver.paired and rx.paired
    # the master says with whom it is paired now (the twin had adopted it already: paired at once)
    paired = [d for _, k, d in m.sup.events if k == "paired"]
    assert paired == [f"{s.boot:08x}", f"{twin.boot:08x}"], paired
    d, c = bus.records("twin")
    assert d[-300:, c["remote_gain"]].min() == 1.0 and d[n_before:, c["fresh_samples"]].sum() > 300
    # it ramped in, it did not step in
    assert np.max(np.abs(np.diff(d[:, c["remote_gain"]]))) <= 1.0 / (twin.cfg.safety.ramp_ms) + 1e-9


@pytest.mark.parametrize("channel", CHANNELS)
def test_a_twin_master_stays_safe_and_the_pair_goes_on(channel):
    """The other role (masters on one router): the slave keeps its master, the twin master
    feels no remote force, and the real master names the second master site."""
    bus = _pair_on_a_bus(channel)
    m, s = bus.sites["master"], bus.sites["slave"]
    twin = bus.add("twin", load_template("master", channel))
    bus.step(3000)
    _never_driven(bus, "twin")
    assert twin.receiver.dropped["not_paired"] > 2500 and twin.seq_out == 0
    assert s.receiver.peer_boot == m.boot and s.receiver.boot_rejected >= 2 and s.receiver.paired
    ds, cs = bus.records("slave")
    assert ds[-3000:, cs["safe"]].max() == 0.0
    assert "is paired with another master, boot" in SiteLog(twin, BusLink()).story(bus.clock())[1]
    # the real master heard a second master site say HELLO: refused by its role, and named
    assert m.receiver.refused["role"] >= 2 and "another master site" in m.receiver.last_refusal.text
    assert m.receiver.paired and not m.sup.safe


@pytest.mark.parametrize("role", ["master", "slave"])
def test_two_sites_of_one_role_refuse_each_other_and_say_why(role):
    """The slave PC given the master's config (or the other way round): each refuses the
    other by its role, says so, and no sample flows; both stay safe."""
    bus = Bus()
    a = bus.add("a", load_template(role))
    b = bus.add("b", load_template(role))
    bus.step(3000)
    for name, site in (("a", a), ("b", b)):
        _never_driven(bus, name)
        rx = site.receiver
        assert rx.peer_boot is None and rx.refused["role"] >= 3 and site.seq_out == 0
        assert f"this site is a {role} too" in rx.last_refusal.text and "check role in" in rx.last_refusal.text
        assert "check role in" in SiteLog(site, BusLink()).story(bus.clock())[1]


def test_a_hello_of_another_session_or_channel_is_named():
    """Frames of another session (or channel) are refused by the decoder as before, and a HELLO
    among them is judged so that the refusal names the difference."""
    tdpc_m = load_template("master")
    other = load_template("slave")
    other["session"] = tdpc_m["session"] + 1
    bus = Bus()
    m = bus.add("master", tdpc_m)
    bus.add("slave", other)
    bus.step(1500)
    rx = m.receiver
    assert rx.peer_boot is None and rx.refused["session"] >= 1
    assert rx.decoder.counts["rejected"]["session"] >= 1
    assert f"is in session {other['session']} " in rx.last_refusal.text
    arc = Bus()
    am = arc.add("master", load_template("master", "arc"))
    tdpc_s = load_template("slave")  # a TDPC slave for an ARC master, in its session
    tdpc_s["session"] = load_template("master", "arc")["session"]
    arc.add("slave", tdpc_s)
    arc.step(1500)
    assert am.receiver.refused["channel"] >= 1 and "the tdpc channel" in am.receiver.last_refusal.text
