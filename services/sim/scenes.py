"""Synthetic runs to render: plate and puck motions for the perception tests and benchmark (pure, seeded)."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

DEG = math.pi / 180


def wander(
    n: int,
    rng: np.random.Generator,
    fps: float,
    xy_m=(0.0, 0.0),
    v_mps=(0.3, -0.2),
    tilt_step_rad: float = 0.3 * DEG,
    wall_m: float = 0.16,
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``n`` frames of a plausible run: roll and pitch wander within ±8° (yaw ±1°) by steps of
    ``tilt_step_rad``, the puck rolls at constant speed and bounces off walls ``wall_m`` from the
    centre. Each frame is (plate roll/pitch/yaw, puck xy, puck velocity), copies."""
    rpy = np.zeros(3)
    xy, v = np.array(xy_m, float), np.array(v_mps, float)
    for _ in range(n):
        rpy = rpy + rng.normal(0, tilt_step_rad, 3)
        rpy[:2] = np.clip(rpy[:2], -8 * DEG, 8 * DEG)
        rpy[2] = np.clip(rpy[2], -1 * DEG, 1 * DEG)
        xy = xy + v / fps
        for k in range(2):
            if abs(xy[k]) > wall_m:
                v[k] = -v[k]
        yield rpy.copy(), xy.copy(), v.copy()
