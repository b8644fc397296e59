"""Maximum Diffusion (MaxDiff) planning: MPPI plus a trajectory-entropy bonus.

Score of sample k: S_k + α·½·log det Σ̂_k, where Σ̂_k is the sample covariance
of sample k's predicted states s_1..s_H over the exploration dims (plus a tiny
jitter so a collapsed trajectory gives a large negative, not −inf). With more
spread-out (more "diffusive") predicted paths the bonus grows, which is what
decorrelates the single-shot agent's experience (Berrueta et al. 2024).

α is measured in score units (``alpha_units="score"``, as written in the paper), or
per unit of the plan's score spread (``"std"``): the bonus is then α·σ(S)·½·log det Σ̂,
so α keeps its meaning whatever the scale of the reward and of the learned value.
On this task the difference is large: the summed SARSA values of 512 samples spread
by σ(S) ≈ 1,000-15,000 reward units, their entropies by ≈ 1-1.5 nats, so in score
units α = 0.1 moves next to no weight and MaxDiff plans as NN-MPPI does. In
"std" units (the default) it explores: centre task (sim, 10,000 steps, K = 512),
steps 1,000-5,000 with the puck over 10 cm out were 3-9 % (5 seeds) against
0-5 % in score units (3 seeds). Its corner evaluation was no better for it:
3.99 ± 4.56 cm over 5 seeds (2.21 to 5.74 per seed) against 3.81 ± 4.52 over 3
(bench/bench_learning.py). With the planner noise σ = 0.5 it reached 2.40 cm on
seeds 0-2 (NN-MPPI 3.28 cm), 3.32 cm on seeds 3-5 (NN-MPPI 4.02 cm): 2.86 cm over
the six (NN-MPPI 3.65 cm). With the centre preset's floored action cost and bursts
of random tilt on top (README, Configuration): 2.27 cm over the six (NN-MPPI 2.33).

α comes per ``command(x0, alpha=...)`` (the supervisor schedules it by step);
``alpha=0`` is evaluation: plain MPPI. The horizon must exceed the number of
exploration dims, otherwise Σ̂_k is singular for every sample.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from services.learner.mppi import MPPI, check_units, score_spread


def trajectory_entropy(states: torch.Tensor, jitter: float = 1e-6) -> torch.Tensor:
    """½·log det of each trajectory's sample covariance. states [K, H, d] → [K]."""
    k, horizon, d = states.shape
    if horizon <= d:
        raise ValueError(f"horizon ({horizon}) must exceed the number of exploration dims ({d})")
    x = states - states.mean(dim=1, keepdim=True)
    cov = x.transpose(1, 2) @ x / (horizon - 1)
    cov = cov + jitter * torch.eye(d, device=states.device, dtype=states.dtype)
    _, logdet = torch.linalg.slogdet(cov)
    return 0.5 * logdet


class MaxDiff(MPPI):
    """MPPI whose score adds α·½·log det Σ̂ over ``explore_dims``. ``command(x0, alpha=α)``."""

    def __init__(
        self,
        *,
        explore_dims: Sequence[int],
        alpha: float = 0.1,
        jitter: float = 1e-6,
        alpha_units: str = "score",
        **kw: Any,
    ):
        super().__init__(**kw)
        self.alpha_units = check_units("alpha_units", alpha_units)
        self.explore_dims = tuple(int(d) for d in explore_dims)
        if not self.explore_dims:
            raise ValueError("MaxDiff needs at least one exploration dim")
        if any(d < 0 or d >= self.nx for d in self.explore_dims):
            raise ValueError(f"explore_dims {self.explore_dims} must index the {self.nx}-dim state")
        if self.horizon <= len(self.explore_dims):
            raise ValueError(
                f"horizon ({self.horizon}) must exceed the number of exploration dims ({len(self.explore_dims)})"
            )
        self.alpha = float(alpha)
        self.jitter = jitter

    def _alpha(self, ctx: dict[str, Any]) -> float:
        a = ctx.get("alpha")
        return self.alpha if a is None else float(a)

    def bonus_dims(self, ctx: dict[str, Any]) -> Sequence[int] | None:
        return self.explore_dims if self._alpha(ctx) > 0 else None

    def bonus(
        self, states: torch.Tensor | None, ctx: dict[str, Any], score: torch.Tensor
    ) -> torch.Tensor | float:
        alpha = self._alpha(ctx)
        if alpha <= 0 or states is None:
            return 0.0
        if self.alpha_units == "std":
            spread = score_spread(score)
            alpha = alpha * (1.0 if spread is None else spread)
        return alpha * trajectory_entropy(states, self.jitter)
