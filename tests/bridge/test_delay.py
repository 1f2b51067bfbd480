"""Delay profiles and delay lines (bridge/delay.py)."""

import math

import numpy as np
import pytest

from hapbridge.bridge import delay
from hapbridge.errors import ConfigError
from hapbridge.offline import delay_lines
from hapbridge.validate import Table

THESIS_TM = {"kind": "sines", "offset_s": 0.15, "terms": [[0.02, 8.0], [0.06, 7.0], [0.07, 5.0]]}
THESIS_TS = {"kind": "sines", "offset_s": 0.2, "terms": [[0.01, 10.0], [0.1, 6.0], [0.05, 3.0]]}


def test_thesis_profiles_rates_below_one():
    tm = delay.make_profile(THESIS_TM)
    ts = delay.make_profile(THESIS_TS)
    t = np.linspace(0, 50, 200001)
    for prof in (tm, ts):
        v = prof.values(t)
        rate = np.gradient(v, t)
        assert np.abs(rate).max() <= prof.max_rate() + 1e-6
        assert prof.max_rate() < 1.0          # eps = 1 covers them (table 3.3)
        assert v.min() >= prof.min_delay_s() - 1e-12 and v.min() > 0
        assert prof(1.3) == pytest.approx(float(prof.values(np.array([1.3]))[0]))
    assert tm(0.0) == pytest.approx(0.15)
    assert tm(1.0) == pytest.approx(0.15 + 0.02 * math.sin(8) + 0.06 * math.sin(7) + 0.07 * math.sin(5))


def test_constant_and_trace(tmp_path):
    c = delay.make_profile({"kind": "constant", "value_s": 0.5})
    assert c(3.0) == 0.5 and c.max_rate() == 0.0
    f = tmp_path / "d.csv"
    f.write_text("t_s,delay_s\n0,0.1\n1,0.3\n2,0.3\n")
    tr = delay.profile_from_table(Table({"kind": "trace", "file": "d.csv"}, "channel.delay.forward"), base_dir=tmp_path)
    assert tr(0.5) == pytest.approx(0.2) and tr(-1) == 0.1 and tr(5) == 0.3
    assert tr.max_rate() == pytest.approx(0.2)


@pytest.mark.parametrize("cfg,key", [
    ({"kind": "constant", "value_s": -0.1}, "value_s"),
    ({"kind": "sines", "offset_s": 0.1, "terms": [[0.2, 1.0]]}, "offset_s"),
    ({"kind": "sines", "offset_s": 0.1, "terms": [[0.2]]}, "terms"),
    ({"kind": "constant", "value_s": 0.1, "extra": 1}, "extra"),
    ({"kind": "wobbly"}, "kind"),
])
def test_bad_profiles_name_the_key(cfg, key):
    with pytest.raises(ConfigError) as ei:
        delay.make_profile(cfg, key="channel.delay.forward")
    assert ei.value.key.endswith(key)


def test_trace_with_negative_delay_is_rejected(tmp_path):
    f = tmp_path / "d.csv"
    f.write_text("0,0.1\n1,-0.01\n")
    with pytest.raises(ConfigError, match=">= 0"):
        delay.make_profile({"kind": "trace", "file": str(f)})


def test_delay_line_interpolates_and_holds():
    dl = delay_lines.DelayLine(8, initial=7.0)
    assert dl.at(1.0) == 7.0
    for k in range(5):
        dl.push(0.1 * k, float(k * k))
    assert dl.at(-1.0) == 0.0                  # first value held before history
    assert dl.at(0.15) == pytest.approx(2.5)   # between 1 and 4
    assert dl.at(10.0) == 16.0                 # newest held
    assert dl.delayed(0.4, 0.1) == pytest.approx(9.0)
    assert not dl.push(0.0, 99.0) and dl.dropped == 1
    for k in range(5, 20):                     # wrap the ring
        dl.push(0.1 * k, float(k * k))
    assert len(dl) == 8
    assert dl.at(0.1 * 15.5) == pytest.approx((225 + 256) / 2)
    assert dl.at(0.0) == 144.0                 # oldest kept sample (k = 12)


def test_delay_line_nonuniform_vectors():
    dl = delay_lines.DelayLine(16, width=2)
    ts = [0.0, 0.001, 0.0035, 0.004, 0.009]
    for t in ts:
        dl.push(t, [t, -2 * t])
    for q in np.linspace(0, 0.009, 37):
        np.testing.assert_allclose(dl.at(q), [q, -2 * q], atol=1e-15)


def test_vectorised_lookup_matches_delay_line():
    dt = 0.001
    n = 2000
    t = np.arange(n) * dt
    prof = delay.make_profile(THESIS_TS)
    x = np.sin(7 * t) + 0.3 * t
    i0, w = delay_lines.delay_lookup_indices(t, prof.values(t), dt)
    dl = delay_lines.DelayLine(n)
    for k in range(n):
        # at step k the receiver holds samples 0..k-1
        got = dl.delayed(t[k], prof(t[k])) if k else dl.at(0.0)
        want = (1 - w[k]) * x[i0[k]] + w[k] * x[min(i0[k] + 1, n - 1)] if k else x[0]
        if k:
            assert got == pytest.approx(want, abs=1e-12)
        dl.push(t[k], x[k])
    # integer-sample constant delays are exact
    i0, w = delay_lines.delay_lookup_indices(t, np.full(n, 0.5), dt)
    assert np.all(w == 0) and i0[1000] == 500 and i0[10] == 0
