"""control/filters.py: the experiments' differentiate-and-filter velocity."""

import math

import numpy as np
import pytest

from hapbridge.control.filters import DifferentiatingLowPass, low_pass_coefficient
from hapbridge.errors import ConfigError


def test_ramp_response_is_the_continuous_first_order_response():
    wc, dt, slope = 3.0, 0.001, 0.2
    f = DifferentiatingLowPass(wc, dt)
    out = [f.step(slope * k * dt) for k in range(3000)]
    # sample k has seen k differences of a constant slope: v = slope (1 - exp(-wc k dt))
    k = np.arange(3000)
    np.testing.assert_allclose(out, slope * (1 - np.exp(-wc * k * dt)), rtol=1e-9, atol=1e-12)


def test_sine_is_attenuated_like_the_transfer_function():
    wc, dt, w = 3.0, 0.001, 12.0
    f = DifferentiatingLowPass(wc, dt)
    t = np.arange(20000) * dt
    v = np.array([f.step(math.sin(w * tk)) for tk in t])
    amp = np.abs(v[-5000:]).max()
    assert amp == pytest.approx(w * wc / math.hypot(w, wc), rel=0.01)


def test_coefficient_and_bad_cutoff():
    assert low_pass_coefficient(3.0, 0.001) == pytest.approx(1 - math.exp(-0.003))
    with pytest.raises(ConfigError):
        DifferentiatingLowPass(0.0, 0.001)
    with pytest.raises(ConfigError):
        DifferentiatingLowPass(3.0, -1.0)
