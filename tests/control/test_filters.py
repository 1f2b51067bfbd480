"""control/filters.py: the one first-order low-pass coefficient, the reference-rate
filter and the experiments' differentiate-and-filter velocity."""

import math

import numpy as np
import pytest

from hapbridge.control.filters import (
    DifferentiatingLowPass,
    filtered_rate,
    low_pass_coefficient,
    low_pass_coefficient_tau,
)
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


def test_coefficient_gives_the_continuous_step_response_at_irregular_steps():
    # y += a (1 - y) with a = 1 - exp(-w dt_k) is exact for any sequence of steps
    wc = 2 * math.pi * 50.0
    steps = np.random.default_rng(3).uniform(1e-4, 3e-3, size=200)
    y, t = 0.0, 0.0
    for h in steps:
        y += low_pass_coefficient(wc, h) * (1.0 - y)
        t += h
        assert y == pytest.approx(1.0 - math.exp(-wc * t), rel=1e-12, abs=1e-15)


def test_coefficient_limits_and_time_constant_form():
    assert low_pass_coefficient(0.0, 0.001) == 0.0        # no cutoff: the output holds
    assert low_pass_coefficient(30.0, 0.0) == 0.0         # no time passed
    assert 0.0 < low_pass_coefficient(1.0, 1e-3) < low_pass_coefficient(100.0, 1e-3) < 1.0
    for tau, dt in ((0.01, 0.001), (0.05, 0.001), (2.0, 0.02)):
        assert low_pass_coefficient_tau(tau, dt) == low_pass_coefficient(1.0 / tau, dt)
        assert low_pass_coefficient_tau(tau, dt) == pytest.approx(1.0 - math.exp(-dt / tau), rel=1e-13)
        # the forward-Euler gain dt / (tau + dt) is only its first-order approximation
        assert low_pass_coefficient_tau(tau, dt) > dt / (tau + dt)


def test_filtered_rate_follows_a_slope_change_like_the_continuous_filter():
    dt, tau, s1, s2 = 1e-3, 0.01, 0.5, -1.5
    x = np.array([0.0, 0.0])
    x_prev = rate = None
    out = []
    for k in range(200):
        out.append(filtered_rate(x, x_prev, rate, dt, tau))
        x_prev, rate = x, out[-1]
        x = x + dt * np.array([s1 if k < 50 else s2, 0.0])
    out = np.array(out)
    np.testing.assert_array_equal(out[0], 0.0)           # no previous sample yet: rate 0
    # from rest, the rate of a ramp rises like the continuous filter's, then relaxes to the new slope
    k = np.arange(51)
    np.testing.assert_allclose(out[:51, 0], s1 * (1 - np.exp(-k * dt / tau)), rtol=1e-12, atol=1e-15)
    m = np.arange(1, 150)
    np.testing.assert_allclose(out[51:, 0], s2 + (out[50, 0] - s2) * np.exp(-m * dt / tau), rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(out[:, 1], 0.0)
    # tau = 0: the unfiltered backward difference
    np.testing.assert_allclose(filtered_rate(np.array([1.0]), np.array([0.0]), np.array([5.0]), 0.5, 0.0), [2.0])
