"""Lags read from a cross-correlation, and why the scenarios add a probe to the operator's input."""

import math

import numpy as np
import pytest

from hapbridge.analysis.lags import cross_correlation_lag_s
from hapbridge.sim_devices.models import ForceSignalOperator

DT = 2e-3


def signals(probe_n, lag_s, seconds=20.0):
    t = np.arange(0.0, seconds, DT)
    op = ForceSignalOperator([0.5, 1.0], [math.pi, math.pi], probe_amplitude_n=probe_n, probe_seed=7)
    x = np.array([op.value(v) for v in t])
    y = np.array([op.value(v - lag_s) for v in t])
    return x, y


PI = (math.pi,)


@pytest.mark.parametrize("lag_s", [0.0, 0.5, 1.0, 2.0])
def test_lag_of_a_delayed_copy_is_found_with_the_probe(lag_s):
    x, y = signals(0.1, lag_s)
    lag, peak = cross_correlation_lag_s(x, y, DT, 2.5, PI)
    assert lag == pytest.approx(lag_s, abs=5e-3)
    assert peak == pytest.approx(1.0, abs=0.05)


def test_without_the_probe_a_two_second_lag_cannot_be_told_from_none():
    """The thesis input alone has period 2 s: a copy 2 s late correlates as well at lag 0 as at 2 s
    (2T = 2 s with T = 1 s is the ch7_smms_delay1s case), and a 1 s lag reads as +-1 s. With the
    periodic part projected out, nothing is left to correlate: the lag is reported as unknown."""
    x, y = signals(0.0, 2.0)
    assert cross_correlation_lag_s(x, y, DT, 0.05)[1] == pytest.approx(1.0, abs=2e-2)   # lag 0 fits as well
    assert cross_correlation_lag_s(x, y, DT, 2.5)[1] == pytest.approx(1.0, abs=2e-2)    # as the truth
    assert math.isnan(cross_correlation_lag_s(x, y, DT, 2.5, PI)[0])


def test_lag_sign_is_y_behind_x():
    x, y = signals(0.1, 0.3)
    assert cross_correlation_lag_s(x, y, DT, 1.0, PI)[0] == pytest.approx(0.3, abs=5e-3)
    assert cross_correlation_lag_s(y, x, DT, 1.0, PI)[0] == pytest.approx(-0.3, abs=5e-3)
