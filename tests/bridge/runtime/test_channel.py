"""The channel-half interface: every half is a ChannelHalf, one factory builds them by
(channel, role), the site never asks which, and the time a half reports a fault at is the
step's."""

from __future__ import annotations

import ast
import inspect
import math
import typing
from pathlib import Path

import numpy as np
import pytest

from hapbridge.bridge.runtime import channel, site
from hapbridge.bridge.runtime.channel import HALVES, ChannelHalf, make_half

from .harness import Pair, load_template

P = 1_000_000


def _pair(ch: str) -> Pair:
    m, s = load_template("master", ch), load_template("slave", ch)
    for d in (m, s):
        d["monitor"] = {"rerun": "off"}
    return Pair(m, s, net_delay_ns=300_000)


@pytest.fixture(scope="module", params=["tdpc", "arc"])
def pair(request):
    p = _pair(request.param)
    p.step(50)
    return p


def test_every_half_is_a_channel_half_with_its_signatures(pair):
    hints = typing.get_type_hints(ChannelHalf)
    for s in (pair.master, pair.slave):
        half = s.half
        assert isinstance(half, ChannelHalf)
        for name, t in hints.items():                       # the attributes, of the declared kinds
            value = getattr(half, name)
            base = typing.get_origin(t) or t
            assert isinstance(value, base if base is not typing.Sequence else (list, tuple)), (name, value)
        for name, member in vars(ChannelHalf).items():      # the methods, with the protocol's parameters
            if callable(member) and not name.startswith("_"):
                want = list(inspect.signature(member).parameters)
                got = ["self", *inspect.signature(getattr(half, name)).parameters]
                assert got == want, (type(half).__name__, name, got, want)
        other = pair.slave if s is pair.master else pair.master
        assert half.n_remote == len(other.half.sent)          # what one sends is what the other expects
        assert half.session_ports == other.half.session_ports and half.sample_values == other.half.sample_values
        m2s, s2m = half.sample_values
        assert (len(half.sent), half.n_remote) == ((m2s, s2m) if s is pair.master else (s2m, m2s))
        assert list(half.columns) == s.columns[len(s.columns) - len(half.columns):]


def test_one_factory_keyed_by_channel_and_role(pair):
    for s in (pair.master, pair.slave):
        assert make_half is site.make_half                    # the site builds its half there, nowhere else
        assert type(s.half) is HALVES[s.cfg.channel, s.role].__self__
    assert set(HALVES) == {("tdpc", "master"), ("tdpc", "slave"), ("arc", "master"), ("arc", "slave")}


def test_the_site_never_branches_on_the_channel_or_the_role():
    """No comparison in site.py (or channel.py) reads a channel or a role: what differs between
    them is the half's business (the role names the site's id in the frames, a table lookup)."""
    for mod in (site, channel):
        tree = ast.parse(Path(mod.__file__).read_text())
        for node in ast.walk(tree):
            if isinstance(node, (ast.Compare, ast.If, ast.IfExp)):
                text = ast.unparse(node.test if isinstance(node, (ast.If, ast.IfExp)) else node)
                assert "channel" not in text and "role" not in text, f"{mod.__name__}: {text}"


def _first_fault(site_) -> tuple[int, str, str]:
    return next(e for e in site_.sup.events if e[1] in ("nonfinite_command", "nonfinite_input", "device_fault"))


@pytest.mark.parametrize("ch,role", [("tdpc", "master"), ("tdpc", "slave"), ("arc", "master"), ("arc", "slave")])
def test_a_law_that_gives_nan_is_a_fault_stamped_at_its_step(ch, role, monkeypatch):
    """At step 300 the law of one port returns NaN: the command is never sent to the device, the
    port is faulted (its command ramps out), and the event carries that step's time -- not t = 0,
    as the ARC halves stamped it before -- so stats.json's t_s is the step's."""
    p = _pair(ch)
    s = p.master if role == "master" else p.slave
    p.step(300)
    half = s.half
    if ch == "tdpc":
        real = half.port_law
        monkeypatch.setattr(half, "port_law", lambda i, *a: math.nan if i == 0 else real(i, *a))
    elif role == "master":
        monkeypatch.setattr(half.law, "step", lambda *a, **k: [math.nan, 0.0])
    else:
        monkeypatch.setattr(half.laws, "step", lambda *a, **k: np.full_like(half.tau, math.nan))
    now = p.clock()
    p.step(1)
    t_ns, kind, detail = _first_fault(s)
    assert kind == "nonfinite_command" and "non-finite" in detail and t_ns == now
    ev = s.sup.summary(s.t0_ns)["events"]
    fault = next(e for e in ev if e["kind"] == "nonfinite_command")
    assert fault["t_s"] == pytest.approx(300 * 1e-3, abs=1e-9)
    assert s.sup.nonfinite_commands == 1 and s.sup.faulted[0]
    p.step(30)                                                    # 30 > the 20 ms ramp
    data, col = p.records(role)
    if (ch, role) == ("arc", "slave"):      # the team's torques: the last good ones times the ramp gain
        assert np.isfinite(data[:, col["tau_max_nm"]]).all() and data[-1, col["plant_gain"]] == 0.0
    else:
        cmd = data[:, col["cmd1_n" if ch == "arc" else "cmd_n[0]"]]
        assert np.isfinite(cmd).all() and abs(cmd[-1]) < 1e-9              # ramped out, never NaN on the device
