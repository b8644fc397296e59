"""The warm-up's smooth random tilt (pure, seeded)."""

import numpy as np
import pytest

from services.learner.warmup import Warmup, burst_starts, random_phase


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


def test_random_phase_is_the_warmup_then_a_burst_every_period():
    steps = [s for s in range(1000) if random_phase(s, warmup_steps=100, burst_every=300, burst_steps=20)]
    assert steps == list(range(100)) + list(range(300, 320)) + list(range(600, 620)) + list(range(900, 920))
    assert [s for s in range(1000) if burst_starts(s, 100, 300)] == [300, 600, 900]
    # no bursts by default: the warm-up alone, then the planner for good
    assert [s for s in range(1000) if random_phase(s, 50)] == list(range(50))
    # a burst never starts inside the warm-up
    assert [s for s in range(700) if burst_starts(s, 400, 300)] == [600]


def test_restart_levels_the_tilt_and_keeps_the_generator():
    w = Warmup(0.6, 0.9, seed=1)
    for _ in range(50):
        w.next()
    level = Warmup(0.6, 0.9, seed=99)
    level.load_state_dict({"a": np.zeros(2), "rng": w.rng.bit_generator.state})
    tilted = Warmup(0.6, 0.9, seed=99)
    tilted.load_state_dict(w.state_dict())
    w.restart()
    a = w.next()
    np.testing.assert_array_equal(a, level.next())  # the next burst starts from level ...
    assert not np.array_equal(a, tilted.next())  # ... not from where the last one ended
