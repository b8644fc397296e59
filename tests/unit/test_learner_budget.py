"""K from the budget: the deadline guard, the search the service runs, a budget-sized agent."""

import time

import numpy as np
import pytest

from services.learner.budget import DeadlineGuard, measure, size_samples
from services.learner.factory import make_agent
from services.learner.mbrl import BUDGET_START_SAMPLES
from shared.config import load_config, replace

pytestmark = pytest.mark.usefixtures("one_thread")


def small(**over):
    base = {
        "learner.algo": "mppi",
        "learner.samples": 0,
        "learner.horizon": 4,
        "learner.batch_size": 16,
        "learner.updates_per_step": 1,
        "learner.model_hidden": [16, 16],
        "task.burst_every_steps": 0,
        "compute.precision": "fp32",
        "task.train_steps": 100,
    }
    base.update(over)
    return replace(load_config("center"), **base)


def test_the_guard_shrinks_k_only_when_the_misses_rise():
    g = DeadlineGuard(window=100, max_miss_frac=0.02, shrink=0.75, k_min=64)
    # 2 misses in 100 acting ticks is within budget: K stays
    assert all(g.tick(i in (10, 60), 4096) is None for i in range(100))
    # the third miss in the window shrinks K once, then a fresh window starts
    assert g.tick(True, 4096) == 3072
    assert all(g.tick(i < 2, 3072) is None for i in range(100))
    # never below k_min, and never a "new" K that is not smaller
    g2 = DeadlineGuard(window=10, max_miss_frac=0.0, shrink=0.5, k_min=64)
    assert [g2.tick(True, 80) for _ in range(10)][-1] == 64
    assert [g2.tick(True, 64) for _ in range(10)][-1] is None


def test_a_budget_sized_agent_starts_small_and_plans_with_the_k_it_is_given(tmp_path):
    agent = make_agent(small())
    assert agent.samples == BUDGET_START_SAMPLES
    obs = np.zeros(9)
    agent.act(obs)
    assert agent.planner.last_weights.numel() == BUDGET_START_SAMPLES
    agent.set_samples(96)
    agent.act(obs)
    assert agent.samples == 96 and agent.planner.last_weights.numel() == 96
    # a checkpoint keeps the sized K (and the precision) for a resumed run
    agent.save(tmp_path / "a.pt")
    again = make_agent(small())
    again.load(tmp_path / "a.pt")
    assert again.samples == 96 and again.precision == agent.precision
    with pytest.raises(ValueError, match="samples"):
        agent.set_samples(0)


def test_the_search_sizes_k_to_the_period():
    cfg = small()
    # a 2 s period holds the paper's K with tiny nets: the search ends on it
    easy = size_samples(cfg.learner, cfg.compute, "fp32", rate_hz=0.5, iters=2)
    assert easy["samples"] == 4096 and easy["tried"][-1]["ok"]
    # a period no plan can hold: the smallest K, and the record says why
    hard = size_samples(cfg.learner, cfg.compute, "fp32", rate_hz=1e6, iters=2)
    assert hard["samples"] == 16 and not any(t["ok"] for t in hard["tried"])


def _first_change(g, missed: bool, samples: int, ticks: int, plan_ms: float | None = None):
    """(tick number from 1, new K) of the first change the guard asks for in ``ticks`` ticks, or None."""
    for i in range(1, ticks + 1):
        if (k := g.tick(missed, samples, plan_ms)) is not None:
            return i, k
    return None


def test_k_grows_back_to_its_start_size_after_a_passing_load_and_backs_off_when_it_cannot_hold():
    g = DeadlineGuard(window=10, max_miss_frac=0.0, shrink=0.5, k_min=64, ceiling=512, quiet_windows=2)
    # a burst of misses (a browser starting): K halves once the window has seen them
    assert _first_change(g, True, 512, 10) == (10, 256)
    # two whole windows without a miss: back to the start size, never above it
    assert _first_change(g, False, 256, 100) == (20, 512)
    assert _first_change(g, False, 512, 100) is None
    # a miss long after the growth: K shrinks, and the next growth waits the usual 20 ticks
    assert _first_change(g, True, 512, 10) == (1, 256)
    assert _first_change(g, False, 256, 100) == (20, 512)
    # a growth the misses undo at once: the next one waits twice as long
    assert _first_change(g, True, 512, 10) == (1, 256)
    assert _first_change(g, False, 256, 100) == (40, 512)


def test_a_k_the_running_stack_cannot_hold_is_cut_to_what_its_plans_say_within_a_few_ticks():
    # sized at 1024 for 80 ms plans; the running stack makes them 160 ms, every period missed
    g = DeadlineGuard(window=200, max_miss_frac=0.01, shrink=0.8, k_min=64, target_ms=80.0, min_ticks=20)
    # after 20 ticks, not a whole window; to the K whose plans take 80 ms
    assert _first_change(g, True, 1024, 200, plan_ms=160.0) == (20, 512)
    # plans just over the target: the usual step, never a cut smaller than shrink's
    g = DeadlineGuard(window=200, max_miss_frac=0.01, shrink=0.8, target_ms=80.0)
    assert _first_change(g, True, 1000, 200, plan_ms=90.0) == (20, 800)
    # one step cuts at most to max_cut of K, however slow the window's plans were
    g = DeadlineGuard(window=200, max_miss_frac=0.01, target_ms=80.0, max_cut=0.25)
    assert _first_change(g, True, 1024, 200, plan_ms=1000.0) == (20, 256)
    # a miss now and then within the budget: no change, whatever the plan times
    g = DeadlineGuard(window=200, max_miss_frac=0.01, target_ms=80.0)
    assert all(g.tick(i % 100 == 0, 1024, plan_ms=160.0) is None for i in range(1, 400))


def test_without_a_ceiling_the_guard_only_shrinks():
    g = DeadlineGuard(window=10, max_miss_frac=0.0, shrink=0.5, k_min=64)
    assert [g.tick(True, 512) for _ in range(10)][-1] == 256
    assert all(g.tick(False, 256) is None for _ in range(1000))


class _TimedAgent:
    """An agent whose plan and update take known times and log when they ran."""

    samples, precision = 64, "fp32"

    def __init__(self, plan_s: float, update_s: float):
        self.plan_s, self.update_s, self.log = plan_s, update_s, []

    def _busy(self, what: str, dur: float) -> None:
        t0 = time.perf_counter()
        time.sleep(dur)
        self.log.append((what, t0, time.perf_counter()))

    def act(self, obs):
        self._busy("plan", self.plan_s)

    def update(self):
        self._busy("update", self.update_s)


def test_the_search_trains_in_the_slack_after_each_plan_as_the_service_does():
    cfg = small()
    # an update that fits the period's slack runs after its plan and is done before the next one
    agent = _TimedAgent(plan_s=0.01, update_s=0.02)
    r = measure(cfg.learner, cfg.compute, iters=6, warmup=0, train=True, period_s=0.2, agent_obs=(agent, None))
    plans = [(a, b) for w, a, b in agent.log if w == "plan"]
    updates = [(a, b) for w, a, b in agent.log if w == "update"]
    assert r["updates_during_run"] == len(updates) == 6 and r["update_backlog"] == 0
    for (_, p1), (u0, u1), (n0, _) in zip(plans[:-1], updates, plans[1:], strict=False):
        assert p1 <= u0 and u1 <= n0  # never beside a plan
    # updates longer than the period fall behind: the search sees the backlog
    slow = _TimedAgent(plan_s=0.005, update_s=0.15)
    r = measure(cfg.learner, cfg.compute, iters=6, warmup=0, train=True, period_s=0.05, agent_obs=(slow, None))
    assert r["update_backlog"] >= 2
