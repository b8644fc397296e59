"""The pure command chain: action [Φ, Θ] ∈ [-1, 1]² → smoothed → roll/pitch → IK → ticks.

No I/O here: the actuation service wires this to the Dynamixel bus, and the
simulator's env drives its emulated servos through the very same object.
"""

from __future__ import annotations

import math

import numpy as np

from shared.config import ActuationConfig, GeometryConfig
from shared.kinematics import StewartGeometry, lengths_to_ticks

LEVEL = (0.0, 0.0)


class CommandChain:
    """Stateful chain: keeps the previous command (smoothing) and the last tilt (rate limit).

    Counters a user may want to see: ``clipped`` (actions outside [-1, 1]² or
    non-finite, clipped or zeroed), ``rate_limited`` and ``tick_limited``.
    """

    def __init__(self, act: ActuationConfig, geo: GeometryConfig, smoothing: float | None = None):
        self.cfg = act
        self.smoothing = act.smoothing if smoothing is None else smoothing
        self.servos = act.servos
        self.geometry = StewartGeometry(geo, np.array([s.nominal_len_m for s in act.servos]))
        self.offset_rad = np.zeros(6)  # neutral offsets (buckling: +240° on three servos)
        self.prev_action = np.zeros(2)
        self.tilt_rad = np.zeros(2)  # last commanded (roll, pitch) after limits
        self.clipped = 0
        self.rate_limited = 0
        self.tick_limited = 0

    def reset(self) -> None:
        self.prev_action[:] = 0.0
        self.tilt_rad[:] = 0.0

    def sanitize(self, action) -> np.ndarray:
        """Clip to [-1, 1]²; NaN/inf become 0 (level). Counts every altered action."""
        a = np.asarray(action, dtype=float).reshape(-1)
        if a.shape != (2,):
            raise ValueError(f"action must have 2 components [roll, pitch], got shape {np.shape(action)}")
        bad = ~np.isfinite(a)
        out = np.clip(np.where(bad, 0.0, a), -1.0, 1.0)
        if bad.any() or np.any(out != a):
            self.clipped += 1
        return out

    def smooth(self, action: np.ndarray) -> np.ndarray:
        """Weighted average with the previous command (Table II's action smoothing)."""
        w = self.smoothing
        out = w * self.prev_action + (1.0 - w) * action
        self.prev_action = out
        return out

    def action_to_tilt(self, action, dt_s: float | None = None) -> np.ndarray:
        """Sanitise, smooth, scale to ±tilt_max and slew-limit (if ``dt_s`` given): (roll, pitch) rad."""
        a = self.smooth(self.sanitize(action))
        target = a * self.cfg.tilt_max_rad
        if dt_s is not None and dt_s > 0:
            step = self.cfg.tilt_rate_max_rad_s * dt_s
            delta = target - self.tilt_rad
            if np.any(np.abs(delta) > step):
                self.rate_limited += 1
                delta = np.clip(delta, -step, step)
            target = self.tilt_rad + delta
        self.tilt_rad = target
        return target.copy()

    def tilt_to_ticks(self, roll_rad: float, pitch_rad: float) -> np.ndarray:
        """Goal ticks (6,) for a plate tilt, with neutral offsets and the tick limit applied."""
        lim = self.cfg.tilt_max_rad
        roll_rad = float(np.clip(roll_rad, -lim, lim))
        pitch_rad = float(np.clip(pitch_rad, -lim, lim))
        lengths = self.geometry.ik(roll_rad, pitch_rad)
        ticks = lengths_to_ticks(lengths, self.servos)
        ticks = ticks + np.rint(self.offset_rad * 4096 / (2 * math.pi)).astype(np.int64)
        neutral = np.array([s.neutral_ticks for s in self.servos]) + np.rint(
            self.offset_rad * 4096 / (2 * math.pi)
        ).astype(np.int64)
        lo, hi = neutral - self.cfg.tick_limit, neutral + self.cfg.tick_limit
        if np.any(ticks < lo) or np.any(ticks > hi):
            self.tick_limited += 1
        return np.clip(ticks, lo, hi)

    def level_ticks(self) -> np.ndarray:
        return self.tilt_to_ticks(0.0, 0.0)

    def command_to_ticks(self, action, dt_s: float | None = None) -> np.ndarray:
        roll, pitch = self.action_to_tilt(action, dt_s)
        return self.tilt_to_ticks(roll, pitch)

    def hold_level(self) -> np.ndarray:
        """Forget the command history and return level goal ticks (the safe state)."""
        self.reset()
        return self.level_ticks()

    def set_buckle(self, servo_ids, offset_rad: float | None = None) -> None:
        """Extend the neutral points of ``servo_ids`` by ``offset_rad`` (paper: 240°)."""
        off = self.cfg.buckle_offset_rad if offset_rad is None else offset_rad
        ids = [s.id for s in self.servos]
        for sid in servo_ids:
            if sid not in ids:
                raise ValueError(f"no servo with id {sid}; servos are {ids}")
            self.offset_rad[ids.index(sid)] = off * self.servos[ids.index(sid)].direction

    def clear_offsets(self) -> None:
        self.offset_rad[:] = 0.0
