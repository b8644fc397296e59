"""The webcam-like measurement: frame rate, delay, noise levels, velocity estimate, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from services.sim.measurement import Measurement
from shared.config import MeasurementConfig

H = 0.001


def _trace(t0, n, v=(0.0, 0.0), rpy=(0.0, 0.0, 0.0)):
    t = t0 + H * np.arange(1, n + 1)
    xy = np.outer(t, v)
    return t, xy, np.tile(rpy, (n, 1))


def _feed(meas, seconds, v=(0.0, 0.0), rpy=(0.0, 0.0, 0.0), chunk=100):
    meas.reset(0.0, (0.0, 0.0), rpy)
    t0 = 0.0
    while t0 < seconds - 1e-9:
        meas.record(*_trace(t0, chunk, v, rpy))
        t0 += chunk * H
    return t0


def test_a_moving_puck_is_seen_late_by_the_delay():
    cfg = MeasurementConfig(pos_noise_m=0.0, tilt_noise_rad=0.0, delay_s=0.05, rate_hz=60.0)
    meas = Measurement(cfg, np.random.default_rng(0))
    v = 0.2
    t = _feed(meas, 2.0, v=(v, 0.0))
    x, y, vx, vy = meas.read(t)[:4]
    lag = t - x / v
    assert 0.05 - 1e-6 <= lag <= 0.05 + 1 / 60 + 1e-6  # the delay, plus at most one frame period
    assert vx == pytest.approx(v, rel=1e-3) and vy == 0.0  # steady velocity estimate
    assert meas.frames_made == pytest.approx(2.0 * 60, abs=1)


def test_noise_levels_match_the_config_and_follow_the_seed():
    cfg = MeasurementConfig(pos_noise_m=0.001, tilt_noise_rad=0.004, delay_s=0.0, rate_hz=60.0)
    meas = Measurement(cfg, np.random.default_rng(1))
    meas.reset(0.0, (0.0, 0.0), (0.0, 0.0, 0.0))
    meas.record(*_trace(0.0, 20000))
    f = np.array(meas.frames)[1:]
    assert np.std(f[:, 1]) == pytest.approx(0.001, rel=0.15)
    assert np.std(f[:, 5]) == pytest.approx(0.004, rel=0.15)
    again = Measurement(cfg, np.random.default_rng(1))
    again.reset(0.0, (0.0, 0.0), (0.0, 0.0, 0.0))
    again.record(*_trace(0.0, 20000))
    assert np.array_equal(np.array(again.frames), np.array(meas.frames))


def test_before_the_first_delivered_frame_the_reset_state_is_returned():
    cfg = MeasurementConfig(delay_s=0.07)
    meas = Measurement(cfg, np.random.default_rng(0))
    meas.reset(0.0, (0.05, -0.02), (0.01, 0.0, 0.0))
    meas.record(*_trace(0.0, 30, v=(1.0, 0.0)))
    assert meas.read(0.03)[:2] == pytest.approx([0.05, -0.02])
