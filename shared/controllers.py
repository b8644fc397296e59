"""The classical baseline: a PID on the puck's position error, through the tilt → acceleration model.

The puck on a plate commanded to roll φ, pitch θ accelerates at about
A·(sin θ, −sin φ) in the plate frame (R = Rz Ry Rx, gravity R^T·[0, 0, −g]:
positive pitch pushes toward +x, positive roll toward −y), A measured on the
rig like a lab would (``bench/tune_pid.py``, into ``cfg.pid``). The controller
asks for the acceleration a = kp·e + ki·∫e − kd·v (e = setpoint − puck) and
inverts that model to roll/pitch commands, scaled to the action range by the
chain's tilt limit. Static friction leaves a dead zone of a couple of
degrees in which a plain PD leaves the puck stuck centimetres away, so a
friction compensation term adds the breakaway acceleration toward the
setpoint (ramped in over the last centimetre) and a small integral trims
what remains; the integral only runs near the setpoint and is clamped, so
corner starts do not wind it up.

Velocity: the observation's own estimate (60 Hz finite differences) is
noisy; the controller blends it with the difference of successive
observations over its own, longer control period.

It knows the world only through observations (no simulator import), so it
runs unchanged against the sim env, the learner service or the rig.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.agent import Agent
from shared.kinematics import G_MPS2


@dataclass(frozen=True)
class PIDGains:
    """Gains and model constants of the baseline (SI units)."""

    kp_per_s2: float = 2.5
    """Commanded puck acceleration per metre of position error."""
    kd_per_s: float = 2.2
    """Commanded deceleration per m/s of puck velocity."""
    ki_per_s3: float = 1.5
    """Acceleration per metre·second of accumulated error (beats static friction)."""
    i_limit_m_s: float = 0.02
    """Clamp on the accumulated error, metre·seconds."""
    i_zone_m: float = 0.04
    """The integral only accumulates within this distance of the setpoint (anti wind-up)."""
    stiction_mps2: float = 0.3
    """Friction compensation: extra acceleration toward the setpoint (the dead zone's breakaway level)."""
    stiction_band_m: float = 0.01
    """...ramped in over this distance from the setpoint, so the puck is not kicked around it."""
    accel_per_rad: float = 0.8 * G_MPS2
    """Model: puck acceleration = accel_per_rad·sin(commanded tilt), measured on the rig (bench/tune_pid.py)."""
    tilt_max_rad: float = 8 * math.pi / 180
    """The chain's tilt for |action| = 1 (cfg.actuation.tilt_max_rad)."""
    vel_blend: float = 0.5
    """Weight of the observation's velocity vs. the controller's own position difference."""


class PIDController(Agent):
    """``act(obs)`` → [Φ, Θ] ∈ [-1, 1]²; stateful (integral, last observation); ``reset()`` clears it."""

    name = "pd"

    def __init__(self, gains: PIDGains | None = None, dt_s: float = 0.1):
        if not dt_s > 0:
            raise ValueError(f"dt_s must be positive, got {dt_s}")
        self.gains = PIDGains() if gains is None else gains
        self.dt_s = float(dt_s)
        self.reset()

    @classmethod
    def from_config(cls, cfg) -> PIDController:
        """Gains from ``cfg.pid`` (tuned on the nominal plant), the chain's tilt limit and the control period."""
        p = cfg.pid
        g = PIDGains(
            kp_per_s2=p.kp_per_s2,
            kd_per_s=p.kd_per_s,
            ki_per_s3=p.ki_per_s3,
            i_limit_m_s=p.i_limit_m_s,
            i_zone_m=p.i_zone_m,
            stiction_mps2=p.stiction_mps2,
            stiction_band_m=p.stiction_band_m,
            accel_per_rad=p.accel_per_rad,
            tilt_max_rad=cfg.actuation.tilt_max_rad,
            vel_blend=p.vel_blend,
        )
        return cls(g, dt_s=1.0 / cfg.task.control_hz)

    def reset(self) -> None:
        self.integral = np.zeros(2)
        self._prev_xy: np.ndarray | None = None
        self._prev_sp: np.ndarray | None = None

    def act(self, obs: np.ndarray, *, explore: bool = True, alpha: float | None = None) -> np.ndarray:
        o = np.asarray(obs, dtype=float).reshape(-1)
        if o.shape != (9,):
            raise ValueError(f"observation must have 9 components, got shape {np.shape(obs)}")
        g = self.gains
        xy, v_obs, sp = o[0:2], o[2:4], o[7:9]
        if self._prev_sp is None or not np.array_equal(sp, self._prev_sp):
            self.integral[:] = 0.0  # a new setpoint: old error history means nothing
        if self._prev_xy is None:
            v = v_obs
        else:
            v = g.vel_blend * v_obs + (1.0 - g.vel_blend) * (xy - self._prev_xy) / self.dt_s
        self._prev_xy, self._prev_sp = xy.copy(), sp.copy()
        e = sp - xy
        if math.hypot(e[0], e[1]) < g.i_zone_m:
            self.integral = np.clip(self.integral + e * self.dt_s, -g.i_limit_m_s, g.i_limit_m_s)
        else:
            self.integral *= 0.8
        dist = math.hypot(e[0], e[1])
        acc = g.kp_per_s2 * e + g.ki_per_s3 * self.integral - g.kd_per_s * v
        if dist > 0:
            acc += g.stiction_mps2 * min(1.0, dist / g.stiction_band_m) * e / dist
        scale = g.accel_per_rad
        pitch = math.asin(max(-1.0, min(1.0, acc[0] / scale)))
        roll = -math.asin(max(-1.0, min(1.0, acc[1] / scale)))
        return np.clip(np.array([roll, pitch]) / g.tilt_max_rad, -1.0, 1.0)

    def state_dict(self) -> dict:
        # the last observation and setpoint too, so a resumed run's first action equals the uninterrupted one's
        return {
            "integral": self.integral.tolist(),
            "prev_xy": None if self._prev_xy is None else self._prev_xy.tolist(),
            "prev_sp": None if self._prev_sp is None else self._prev_sp.tolist(),
            "gains": dict(self.gains.__dict__),
            "dt_s": self.dt_s,
        }

    def load_state_dict(self, state: dict) -> None:
        self.integral = np.asarray(state.get("integral", [0.0, 0.0]), float)
        prev_xy, prev_sp = state.get("prev_xy"), state.get("prev_sp")
        self._prev_xy = None if prev_xy is None else np.asarray(prev_xy, float)
        self._prev_sp = None if prev_sp is None else np.asarray(prev_sp, float)
