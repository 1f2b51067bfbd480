"""Delay profiles and delay lines (bridge/delay.py)."""

import math

import numpy as np
import pytest

from hapbridge.bridge import delay
from hapbridge.errors import ConfigError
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
