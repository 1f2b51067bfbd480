"""Calibration: sheet scale, tare, two-point, sign and axis, low-pass, TOML files."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hapbridge.drivers.force_sensor import calibration as cm
from hapbridge.drivers.force_sensor.calibration import Calibration, ChannelCalibration
from hapbridge.errors import ConfigError


def test_sheet_scale_closed_form():
    # 44.48 N cell, 2 mV/V, 10 V, gain 100, 1e6 counts/V: full scale is 2 V at the ADC = 2e6 counts.
    assert cm.sheet_scale_n_per_count(44.48, 2.0, 10.0, 100.0, 1e6) == pytest.approx(44.48 / 2e6, rel=1e-12)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_sheet_scale_refuses_bad_values_by_name(bad):
    with pytest.raises(ConfigError, match="excitation_v"):
        cm.sheet_scale_n_per_count(44.48, 2.0, bad, 100.0, 1e6)


def test_tare_is_the_mean_at_rest():
    rng = np.random.default_rng(1)
    samples = np.array([100.0, -50.0]) + rng.normal(0, 3, (500, 2))
    np.testing.assert_allclose(cm.tare_offsets(samples), samples.mean(axis=0))
    np.testing.assert_allclose(cm.tare_offsets(samples), [100.0, -50.0], atol=0.5)


@given(offset=st.floats(-1e6, 1e6), scale=st.floats(1e-7, 1e-2), sign=st.sampled_from([1, -1]),
       f1=st.floats(-100, 100), df=st.floats(0.5, 100))
def test_two_point_recovers_the_line(offset, scale, sign, f1, df):
    f2 = f1 + df
    c1 = offset + f1 / (sign * scale)
    c2 = offset + f2 / (sign * scale)
    o, s, g = cm.two_point(c1, f1, c2, f2)
    assert g == sign
    assert s == pytest.approx(scale, rel=1e-6)
    assert o == pytest.approx(offset, rel=1e-6, abs=1e-3)


def test_two_point_refuses_degenerate_points():
    with pytest.raises(ConfigError, match="force_2_n"):
        cm.two_point(1.0, 5.0, 2.0, 5.0)
    with pytest.raises(ConfigError, match="same reading"):
        cm.two_point(3.0, 0.0, 3.0, 5.0)


def test_sign_and_axis_mapping():
    cal = Calibration((ChannelCalibration(axis=2, sign=-1, offset_counts=10.0, scale_n_per_count=0.5),
                       ChannelCalibration(axis=0, sign=1, offset_counts=0.0, scale_n_per_count=2.0),
                       ChannelCalibration(axis=2, sign=1, offset_counts=0.0, scale_n_per_count=1.0)))
    ch = cal.channel_forces(np.array([14.0, 3.0, 1.0]))
    np.testing.assert_allclose(ch, [-2.0, 6.0, 1.0])
    np.testing.assert_allclose(cal.force_n(ch), [6.0, 0.0, -1.0])  # two channels add on z
    np.testing.assert_allclose(cal.counts_for(ch), [14.0, 3.0, 1.0])
    assert cal.channel_force(0, 14.0) == pytest.approx(-2.0)


@pytest.mark.parametrize("cutoff_hz, rate_hz", [(5.0, 1000.0), (50.0, 2000.0), (200.0, 1000.0)])
def test_low_pass_step_response_matches_closed_form(cutoff_hz, rate_hz):
    lp = cm.ChannelLowPass(cutoff_hz, 1)
    dt = 1.0 / rate_hz
    lp.step(0, 0.0, dt)  # primed at rest
    k = np.arange(1, 400)
    y = np.array([lp.step(0, 1.0, dt) for _ in k])
    np.testing.assert_allclose(y, 1.0 - np.exp(-2 * math.pi * cutoff_hz * k * dt), rtol=1e-9, atol=1e-12)


def test_low_pass_off_passes_through():
    lp = cm.ChannelLowPass(0.0, 2)
    assert lp.step(1, 3.5, 1e-3) == 3.5 and lp.step(1, -1.0, 1e-3) == -1.0


def test_toml_round_trip(tmp_path):
    cal = Calibration((ChannelCalibration(axis=1, sign=-1, offset_counts=1234.5, scale_n_per_count=2.5e-6,
                                          source="two-point"),), cutoff_hz=150.0)
    p = tmp_path / "c.toml"
    cm.save_calibration(cal, p, comment="test")
    text = p.read_text()
    assert 'axis = "y"' in text and "scale_n_per_count" in text and text.startswith("#")
    assert cm.load_calibration(p) == cal


def test_sheet_table_in_config():
    t = {"cutoff_hz": 100.0, "channels": [{"axis": "z", "offset_counts": 5.0, "sheet": {
        "capacity_n": 44.48, "rated_output_mv_per_v": 2.0, "excitation_v": 10.0, "gain": 100.0,
        "adc_counts_per_v": 1e6}}]}
    cal = Calibration.from_table(t)
    assert cal.channels[0].scale_n_per_count == pytest.approx(44.48 / 2e6)
    assert cal.channels[0].source == "sheet"


@pytest.mark.parametrize("table, key", [
    ({"channels": []}, "calibration.channels"),
    ({"channels": [{"scale_n_per_count": 1.0, "axis": "w"}]}, "calibration.channels[0].axis"),
    ({"channels": [{"scale_n_per_count": 1.0, "sign": 2}]}, "calibration.channels[0].sign"),
    ({"channels": [{"scale_n_per_count": -1.0}]}, "calibration.channels[0].scale_n_per_count"),
    ({"channels": [{"offset_counts": 0.0}]}, "calibration.channels[0].scale_n_per_count"),
    ({"channels": [{"scale_n_per_count": 1.0, "gain": 3}]}, "calibration.channels[0].gain"),
    ({"channels": [{"scale_n_per_count": 1.0, "sheet": {}}]}, "calibration.channels[0].sheet"),
    ({"channels": [{"sheet": {"capacity_n": 1.0}}]}, "calibration.channels[0].sheet.rated_output_mv_per_v"),
    ({"cutoff_hz": -1.0, "channels": [{"scale_n_per_count": 1.0}]}, "calibration.cutoff_hz"),
    ({"version": 2, "channels": [{"scale_n_per_count": 1.0}]}, "calibration.version"),
    ({"chanels": []}, "calibration.chanels"),
])
def test_bad_tables_name_the_key(table, key):
    with pytest.raises(ConfigError) as ei:
        Calibration.from_table(table)
    assert ei.value.key == key


def test_missing_and_broken_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        cm.load_calibration(tmp_path / "nope.toml")
    (tmp_path / "bad.toml").write_text("channels = [")
    with pytest.raises(ConfigError, match="not valid TOML"):
        cm.load_calibration(tmp_path / "bad.toml")
