"""SoftStewartEnv: the simulated rig as a reset-free gymnasium environment.

One ``step(a)`` is one control period (1 / cfg.task.control_hz): the action
goes through the actuation chain the real rig uses
(``CommandChain.command_to_ticks``: clip and count, smooth, tilt, rigid IK,
goal ticks), the ticks become the emulated servos' goals, the physics
advances the period in >= 1 kHz substeps, and the observation is what a
webcam pipeline would deliver (noise and delay, ``services.sim.measurement``).

- observation (float32, 9): [x, y, ẋ, ẏ, φ, θ, ψ, X, Y] — puck position and
  velocity relative to the plate centre (m, m/s, plate frame), plate roll,
  pitch, yaw (rad), setpoint (m);
- action (float32, 2): [Φ, Θ] ∈ [-1, 1]², roll and pitch commands; outside
  values are clipped and counted (``info["clipped"]``), never an error;
- reward: the paper's (``shared.reward``) on the observation and the clipped
  action; ``info["reward_true"]`` is the same on the true state;
- never terminates and never truncates: single-shot runs have no episodes.
  ``reset`` exists for gymnasium (and seeding) and is meant to be called once;
  calling it again rebuilds the rig from the seed, with the same physical
  plant (drawn from the seed the env was made with).

Beyond gymnasium: ``set_setpoint(x, y)``, ``inject(fault, level=None)``
("buckle", "cut", "wear", "clear"), ``release(x, y)`` (puck at rest at a
point, for evaluation releases; returns the observation there),
``observe()``, ``corner(k)``, the ground truth in ``info`` (``puck_xy_m``,
``puck_vel_mps``, ``plate_rpy_rad``, ``t_s``, ``error_m``, ``clipped``, …)
and the parts themselves: ``env.rig`` (``services.sim.physics.Rig``),
``env.chain``, ``env.measurement``.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from services.actuation.chain import CommandChain
from services.sim.measurement import Measurement
from services.sim.physics import Rig, rig_rng
from services.sim.puck import corner_xy, inside
from shared.config import Config
from shared.kinematics import hexagon_apothem
from shared.reward import reward
from shared.schemas import OPERATOR_FAULTS

FAULTS = OPERATOR_FAULTS

_POS_LIM_M = 0.3  # beyond the plate's circumradius (0.24 m)
_VEL_LIM_MPS = 5.0
_ANG_LIM_RAD = math.pi


class SoftStewartEnv(gym.Env):
    """The soft Stewart platform with a puck, simulated; see the module docstring."""

    metadata = {"render_modes": []}

    def __init__(self, cfg: Config | None = None, seed: int | None = None, start_xy=None):
        super().__init__()
        self.cfg = Config() if cfg is None else cfg
        self.dt_s = 1.0 / self.cfg.task.control_hz
        self._seed = self.cfg.sim.seed if seed is None else int(seed)
        # the plant is the one this seed draws, for the env's life: a reset with another seed
        # (new noise, as a resumed run's fallback does) keeps the same physical rig
        self._plant_seed = self._seed
        self.apothem_m = hexagon_apothem(self.cfg.geometry.plate_side_m) - self.cfg.geometry.puck_radius_m
        self._start_xy = self._check_xy(self.cfg.sim.start_xy_m if start_xy is None else start_xy, "start")
        hi = np.array(
            [_POS_LIM_M, _POS_LIM_M, _VEL_LIM_MPS, _VEL_LIM_MPS, _ANG_LIM_RAD, _ANG_LIM_RAD, _ANG_LIM_RAD]
            + [_POS_LIM_M, _POS_LIM_M],
            dtype=np.float32,
        )
        self.observation_space = gym.spaces.Box(-hi, hi, dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._obs_lo, self._obs_hi = -hi, hi
        self._build(self._seed, self._start_xy)

    # ----- construction -----------------------------------------------------------------------

    def _build(self, seed: int, start_xy) -> None:
        meas_ss = np.random.SeedSequence(seed).spawn(2)[1]
        self.chain = CommandChain(self.cfg.actuation, self.cfg.geometry)
        plant_rng = rig_rng(self._plant_seed) if seed != self._plant_seed else None
        self.rig = Rig(self.cfg, rig_rng(seed), plant_rng)
        self.measurement = Measurement(
            self.cfg.sim.measurement, np.random.default_rng(meas_ss), camera=self.rig.params.camera
        )
        self.setpoint_xy_m = np.zeros(2)
        self.faults: list[str] = []
        self.steps = 0
        self.rig.set_goal_ticks(self.chain.level_ticks())
        self.release(*start_xy)
        self._last_action = np.zeros(2)

    def _check_xy(self, xy, what: str) -> tuple[float, float]:
        try:
            x, y = (float(v) for v in xy)
        except (TypeError, ValueError):
            raise ValueError(f"{what} must be two numbers (x, y) in metres, got {xy!r}") from None
        if not (math.isfinite(x) and math.isfinite(y)) or not inside(x, y, self.apothem_m, tol=1e-9):
            raise ValueError(
                f"{what} ({x}, {y}) m is not on the plate: the puck's centre must stay within "
                f"{self.apothem_m:.3f} m of the centre across the flats"
            )
        return x, y

    # ----- gymnasium --------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._seed = int(seed)
        start = self._start_xy
        if options and "start_xy" in options:
            start = self._check_xy(options["start_xy"], "start")
        self._build(self._seed, start)
        return self._observe(), self._info(np.zeros(2))

    def step(self, action):
        ticks = self.chain.command_to_ticks(action, self.dt_s)  # clips and counts bad actions
        a = np.asarray(action, dtype=float).reshape(-1)
        applied = np.clip(np.where(np.isfinite(a), a, 0.0), -1.0, 1.0)
        self.rig.set_goal_ticks(ticks)
        self.rig.step(self.dt_s)
        tr = self.rig.trace
        self.measurement.record(tr.t_s, tr.puck_xy_m, tr.plate_rpy_rad)
        self.steps += 1
        obs = self._observe()
        t = self.rig.truth()
        # the reward the agent gets (measured state) and the true one, in one batched call
        r, r_true = reward(
            np.array([obs[0:2], t.puck_xy_m]),
            np.array([obs[2:4], t.puck_vel_mps]),
            self.setpoint_xy_m,
            applied,
            self.cfg.reward,
        )
        self._last_action = applied
        return obs, float(r), False, False, self._info(applied, t, float(r_true))

    def _observe(self) -> np.ndarray:
        m = self.measurement.read(self.rig.t_s)
        obs = np.empty(9, np.float32)
        obs[:7] = m
        obs[7:] = self.setpoint_xy_m
        return np.clip(obs, self._obs_lo, self._obs_hi)

    def _info(self, applied: np.ndarray, t=None, r_true: float | None = None) -> dict:
        if t is None:
            t = self.rig.truth()
        if r_true is None:
            r_true = reward(t.puck_xy_m, t.puck_vel_mps, self.setpoint_xy_m, applied, self.cfg.reward)
        d = t.puck_xy_m - self.setpoint_xy_m
        err = math.hypot(d[0], d[1])
        return {
            "t_s": t.t_s,
            "step": self.steps,
            "puck_xy_m": t.puck_xy_m,
            "puck_vel_mps": t.puck_vel_mps,
            "plate_rpy_rad": t.plate_rpy_rad,
            "plate_z_m": t.plate_z_m,
            "setpoint_xy_m": self.setpoint_xy_m.copy(),
            "error_m": err,
            "reward_true": r_true,
            "action_applied": np.asarray(applied, float),
            "tilt_cmd_rad": self.chain.tilt_rad.copy(),
            "goal_ticks": self.rig.goal_ticks.copy(),
            "servo_ticks": t.servo_ticks,
            "clipped": self.chain.clipped,
            "rate_limited": self.chain.rate_limited,
            "tick_limited": self.chain.tick_limited,
            "faults": list(self.faults),
            "buckled": t.buckled,
            "cut": t.cut,
            "wear": t.wear,
            "wall_hits": t.wall_hits,
            "puck_at_rest": t.puck_at_rest,
        }

    # ----- beyond gymnasium -------------------------------------------------------------------

    def observe(self) -> np.ndarray:
        """The observation as of now (what the last step returned, with the current setpoint)."""
        return self._observe()

    def set_setpoint(self, x: float, y: float) -> None:
        """Where the puck should be (plate frame, m); appears as obs[7:9] from the next observation."""
        self.setpoint_xy_m = np.array(self._check_xy((x, y), "setpoint"))

    def release(self, x: float, y: float) -> np.ndarray:
        """Put the puck at rest at (x, y) m (evaluation releases); returns the observation from there.

        The camera history restarts at the release point, so no velocity spike follows.
        """
        x, y = self._check_xy((x, y), "release point")
        self.rig.place_puck((x, y))
        t = self.rig.truth()
        self.measurement.reset(t.t_s, t.puck_xy_m, t.plate_rpy_rad)
        return self._observe()

    def corner(self, k: int = 0) -> tuple[float, float]:
        """Corner k (0: +x, counter-clockwise) of the region the puck's centre can reach."""
        return corner_xy(self.apothem_m, k)

    def inject(self, fault: str, level: float | None = None) -> None:
        """Apply a fault now: "buckle", "cut", "wear" (level 0..1, default 1) or "clear"."""
        if fault not in FAULTS:
            raise ValueError(f"unknown fault {fault!r}; choose one of {', '.join(FAULTS)}")
        if fault == "buckle":
            # the +240° neutral offsets are the command side's doing, as on the rig; the physics
            # buckles the struts that end up far past their neighbours
            self.chain.set_buckle(self.cfg.actuation.buckle_servo_ids)
        elif fault == "cut":
            self.rig.inject("cut")
        elif fault == "wear":
            self.rig.inject("wear", level=level)
        else:
            self.chain.clear_offsets()
            self.rig.inject("clear")
            self.faults.clear()
            return
        self.faults.append(fault if level is None else f"{fault}:{level:g}")
