"""Step-indexed schedules of a single-shot run: setpoint, MaxDiff α, scheduled fault.

Everything is a pure function of the control step (the paper's Table II counts
in steps, not seconds), so a resumed run, the supervisor service and the
in-process trainer all see the same schedule.

α schedule: α = learner.alpha for the first ``alpha_hold_frac`` (½) of
``task.train_steps`` — which for the arbitrary task is also the end of the
curriculum — then decays to 0 at the last training step. The paper only says
"α decays after remaining constant during the first half"; the default decay
is a half cosine (smooth at both ends, so the planner's objective changes
slowly at first), ``linear`` is the alternative. After train_steps α is 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from shared.config import Config

from .curriculum import Curriculum

CENTRE = (0.0, 0.0)


def alpha_at(
    step: int, alpha0: float, train_steps: int, hold_frac: float = 0.5, decay: str = "cosine"
) -> float:
    """MaxDiff temperature at a training step."""
    if step < 0:
        raise ValueError("alpha schedule: step must be >= 0")
    if train_steps <= 0:
        raise ValueError("alpha schedule: train_steps must be > 0")
    if decay not in ("cosine", "linear", "none"):
        raise ValueError(f"alpha schedule: unknown decay {decay!r} (cosine, linear, none)")
    if decay == "none":
        return alpha0
    hold = hold_frac * train_steps
    if step < hold:
        return alpha0
    span = train_steps - hold
    if span <= 0 or step >= train_steps:
        return 0.0
    u = (step - hold) / span  # 0 → 1 over the decay
    if decay == "linear":
        return alpha0 * (1.0 - u)
    return alpha0 * 0.5 * (1.0 + math.cos(math.pi * u))


@dataclass(frozen=True)
class StepPlan:
    """What the schedule asks of one control step."""

    setpoint_xy_m: tuple[float, float]
    new_setpoint: bool  # the setpoint changes at this step
    alpha: float
    fault: str | None  # fault to inject before this step, if any


class RunSchedule:
    """The whole training schedule of one run: ``at(step)`` → StepPlan."""

    def __init__(self, cfg: Config, seed: int | None = None):
        t = cfg.task
        self.train_steps = t.train_steps
        self.alpha0 = cfg.learner.alpha
        self.hold_frac = cfg.supervisor.alpha_hold_frac
        self.decay = cfg.supervisor.alpha_decay
        self.fault_at_step = cfg.supervisor.fault_at_step
        self.fault_kind = cfg.supervisor.fault_kind
        # the centre task has a fixed setpoint; steps_per_setpoint = 0 says so for any task
        self.curriculum = (
            Curriculum.from_config(cfg, seed) if t.name == "arbitrary" and t.steps_per_setpoint > 0 else None
        )

    def setpoint(self, step: int) -> tuple[float, float]:
        return CENTRE if self.curriculum is None else self.curriculum.setpoint(step)

    def alpha(self, step: int) -> float:
        return alpha_at(step, self.alpha0, self.train_steps, self.hold_frac, self.decay)

    def at(self, step: int) -> StepPlan:
        new = step == 0 or (self.curriculum is not None and self.curriculum.is_change(step))
        fault = self.fault_kind if self.fault_at_step > 0 and step == self.fault_at_step else None
        return StepPlan(self.setpoint(step), new, self.alpha(step), fault)
