"""The warm-up's smooth random tilt (pure, seeded)."""

import numpy as np
import pytest

from services.learner.warmup import Warmup


def test_stationary_spread_correlation_and_bounds():
    w = Warmup(std=0.5, beta=0.9, seed=0)
    a = np.array([w.next() for _ in range(5000)])
    assert np.all(np.abs(a) <= 1.0)
    assert a[500:].std() == pytest.approx(0.5, rel=0.15)  # clipping trims the tails a little
    lag1 = np.corrcoef(a[:-1, 0], a[1:, 0])[0, 1]
    assert lag1 == pytest.approx(0.9, abs=0.05)


def test_seeded_and_resumable():
    a, b = Warmup(0.6, 0.9, seed=4), Warmup(0.6, 0.9, seed=4)
    assert np.array_equal(a.next(), b.next())
    c = Warmup(0.6, 0.9, seed=99)
    c.load_state_dict(a.state_dict())
    assert np.array_equal([a.next() for _ in range(5)], [c.next() for _ in range(5)])
    assert not np.array_equal(Warmup(0.6, 0.9, seed=5).next(), Warmup(0.6, 0.9, seed=6).next())


def test_bad_parameters_are_clear_errors():
    with pytest.raises(ValueError, match="std"):
        Warmup(0.0, 0.9)
    with pytest.raises(ValueError, match="beta"):
        Warmup(0.5, 1.0)
