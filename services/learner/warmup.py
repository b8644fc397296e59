"""Smooth random actions for the first steps of a single-shot run (the warm-up phase).

A reset-free centre run spends almost all of its steps with the puck within a
few centimetres of the centre once the planner works, so the replay buffer
holds little of what an evaluation from the corners needs: a puck far out, or
crossing the plate fast. The warm-up drives the plate with a smooth random
tilt before the planner takes over, so the model and its value head see the
whole plate from the start:

    a_t = clip(β·a_{t−1} + sqrt(1 − β²)·σ·ε_t, −1, 1),  ε_t ~ N(0, I)

an AR(1) (discrete Ornstein-Uhlenbeck) process with stationary std σ and a
correlation time of about 1/(1 − β) control steps: with σ = 0.6, β = 0.9 the
plate holds a tilt well past the puck's static friction (|a| ≈ 0.3) for about
a second, long enough to send the puck across the plate, then turns it.
Pure and seeded; its state (last action, generator) goes into checkpoints.

The warm-up fills the buffer once, and mostly with the puck against a wall.
Bursts (``burst_every`` > 0) repeat a short stretch of the same random tilt
every ``burst_every`` steps all through training: each throws the puck out
across the plate, and the planner then brings it back, so the buffer keeps
gaining what an evaluation from the corners asks for, recoveries from far
out at speed, long after the puck is first balanced. Nothing is teleported:
it is the reset-free stand-in for releasing the puck from a corner.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def random_phase(step: int, warmup_steps: int, burst_every: int = 0, burst_steps: int = 0) -> bool:
    """Whether control step ``step`` (0-based) takes a random tilt: the warm-up, or a burst.

    Bursts are the steps k·burst_every … k·burst_every + burst_steps − 1 for k ≥ 1.
    """
    if step < warmup_steps:
        return True
    return burst_every > 0 and step >= burst_every and step % burst_every < burst_steps


def burst_starts(step: int, warmup_steps: int, burst_every: int) -> bool:
    """Whether ``step`` is the first step of a burst (the tilt then starts again from level)."""
    return burst_every > 0 and step >= max(burst_every, warmup_steps) and step % burst_every == 0


class Warmup:
    """``next()`` → the next action (2,) in [-1, 1]."""

    def __init__(self, std: float, beta: float, seed: int = 0, act_dim: int = 2):
        if not std > 0:
            raise ValueError(f"warm-up std must be > 0, got {std}")
        if not 0.0 <= beta < 1.0:
            raise ValueError(f"warm-up beta must be in [0, 1), got {beta}")
        self.std, self.beta = float(std), float(beta)
        self.rng = np.random.default_rng(seed)
        self.a = np.zeros(act_dim)

    def next(self) -> np.ndarray:
        eps = self.rng.standard_normal(self.a.shape)
        self.a = np.clip(self.beta * self.a + math.sqrt(1.0 - self.beta**2) * self.std * eps, -1.0, 1.0)
        return self.a.copy()

    def restart(self) -> None:
        """Start the tilt again from level (the next burst), the generator running on."""
        self.a[:] = 0.0

    def state_dict(self) -> dict[str, Any]:
        return {"a": self.a.copy(), "rng": self.rng.bit_generator.state}

    def load_state_dict(self, st: dict[str, Any]) -> None:
        self.a = np.asarray(st["a"], dtype=float).copy()
        self.rng.bit_generator.state = st["rng"]
