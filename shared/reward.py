"""The paper's reward, Eq. 1-4: r = a·P + b·V + c·A.

Normalisation (the paper: "position, distance and velocity terms are in metres
and m/s, normalised to approximately [-2, 2]"): every distance is multiplied by
``pos_scale`` (= 5, the factor written in Eq. 2) and every velocity by
``vel_scale`` (= 5) before use, so with Δ̃ = 5·(setpoint − puck), ṽ = 5·v:

    P = −(Δ̃x² + Δ̃y²)                                  (Eq. 2, exactly)
    V = −d̃²·(ṽ·Δ̃)²   if ṽ·Δ̃ < 0 (moving away), else 0   (Eq. 3), d̃ = ‖Δ̃‖
    A = −(Φ² + Θ²) / (|Δ̃x| + |Δ̃y| + ε)                 (Eq. 4)

Δ points from the puck to the setpoint. Φ, Θ are the agent's actions in
[-1, 1]. Works elementwise on numpy arrays (batched) too.

ε keeps A finite at the setpoint; its size decides how A weighs against P near
the setpoint. Default 0.5 in normalised units (an L1 distance of 10 cm): a
full-scale action at the setpoint then costs at most c·2/ε = 200, the same order
as the position term across the plate (a·P ≈ −275 at a corner). With a small ε
(0.1 was tried) the action cost near the setpoint dwarfs the position cost of a
few centimetres, and NN-MPPI learned to leave the puck resting in the static
friction dead zone ~3 cm off the setpoint rather than pay for the tilt that
moves it (sim, 10,000 steps: 5.2 cm evaluation error).

Even at ε = 0.5, a planner that keeps jittering (E|a|² ≈ 0.3 for NN-MPPI here)
earns most at rest about 2 cm off the setpoint: moving out, the action cost
falls faster than the position cost grows. ``eps_mode = "floor"`` divides by
max(|Δx|+|Δy|, ε) instead, Eq. 4 itself outside the ε ball and flat inside it,
so the setpoint is the best place to rest. Alone on the centre task it centred
the puck in training but did not improve the corner evaluation (the puck then
hardly left the middle); together with bursts of random tilt that keep throwing
the puck out (``learner.burst_every_steps``) it did, and the centre preset uses
both (README, Configuration), though the bursts with ``"add"`` did about as well
on the three seeds tried. ``"add"`` stays the library default.
"""

from __future__ import annotations

import numpy as np

from shared.config import RewardConfig


def action_denominator(l1, eps: float, mode: str = "add"):
    """Eq. 4's |Δ̃x| + |Δ̃y| (a numpy array or torch tensor) kept off zero: + eps ("add") or at least eps ("floor")."""
    return l1.clip(min=eps) if mode == "floor" else l1 + eps


def reward_terms(puck_xy, puck_vel, setpoint_xy, action, cfg: RewardConfig = RewardConfig()):
    """(P, V, A) for arrays with a trailing dimension of 2."""
    puck_xy = np.asarray(puck_xy, dtype=float)
    d = cfg.pos_scale * (np.asarray(setpoint_xy, dtype=float) - puck_xy)
    v = cfg.vel_scale * np.asarray(puck_vel, dtype=float)
    a = np.asarray(action, dtype=float)
    P = -(d[..., 0] ** 2 + d[..., 1] ** 2)
    vd = v[..., 0] * d[..., 0] + v[..., 1] * d[..., 1]
    dist2 = d[..., 0] ** 2 + d[..., 1] ** 2
    V = np.where(vd < 0, -dist2 * vd**2, 0.0)
    l1 = np.abs(d[..., 0]) + np.abs(d[..., 1])
    A = -(a[..., 0] ** 2 + a[..., 1] ** 2) / action_denominator(l1, cfg.eps, cfg.eps_mode)
    return P, V, A


def reward(puck_xy, puck_vel, setpoint_xy, action, cfg: RewardConfig = RewardConfig()):
    """r = a·P + b·V + c·A (a float for single inputs, an array for batches)."""
    P, V, A = reward_terms(puck_xy, puck_vel, setpoint_xy, action, cfg)
    r = cfg.a * P + cfg.b * V + cfg.c * A
    return float(r) if np.ndim(r) == 0 else r


def reward_from_obs(obs, action, cfg: RewardConfig = RewardConfig()):
    """Reward from the 9-dim observation [x, y, ẋ, ẏ, φ, θ, ψ, X, Y]."""
    obs = np.asarray(obs, dtype=float)
    return reward(obs[..., 0:2], obs[..., 2:4], obs[..., 7:9], action, cfg)
