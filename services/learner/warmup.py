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
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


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

    def state_dict(self) -> dict[str, Any]:
        return {"a": self.a.copy(), "rng": self.rng.bit_generator.state}

    def load_state_dict(self, st: dict[str, Any]) -> None:
        self.a = np.asarray(st["a"], dtype=float).copy()
        self.rng.bit_generator.state = st["rng"]
