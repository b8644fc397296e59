"""K from the budget: the largest sample count whose plans hold the control period here.

"Holds" means what the learner service needs: with a training thread running
``agent.update()`` (``updates_per_step`` gradient steps) once per plan, the p99
plan time fits ``headroom`` of the period and training keeps up (its backlog
stays under one update). The schedule is the service's: the control thread
plans, then hands the training thread its transition, and the update has the
rest of the period to itself; only an update longer than that slack runs into
the next plan, and slows it. (The next plan starts as soon as the update is
done, not at the next period, so the search costs little more than its plans.)
Measured on a synthetic agent of the run's shapes, precision and compute
settings (its buffer holds plausible transitions so ``update`` runs), never on
the run's own agent, whose state the search must not touch.

``max_realtime_samples`` is the search (powers of two, then bisection);
``DeadlineGuard`` is the pure rule that shrinks K when the misses rise, and grows it back when they hold.
``bench/planner.py`` reports the same search.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

import msgspec
import numpy as np

from services.learner.precision import synthetic_transitions
from services.learner.rollout_kernels import match_blas_threads
from shared.config import ComputeConfig, LearnerConfig

PAPER_SAMPLES = 4096
SERVICE_HEADROOM = 0.8  # the plan's p99 may use this much of the period: the rest is the loop's own work


def stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {
        "median": round(float(np.median(a)), 3),
        "p99": round(float(np.percentile(a, 99)), 3),
        "mean": round(float(a.mean()), 3),
        "min": round(float(a.min()), 3),
        "max": round(float(a.max()), 3),
        "n": len(ms),
    }


def replace_struct(cfg, **kw: Any):
    return msgspec.structs.replace(cfg, **kw)


def synthetic_agent(lcfg: LearnerConfig, ccfg: ComputeConfig, n_transitions: int = 512):
    """A model-based agent whose buffer holds random but plausible transitions (so ``update`` runs)."""
    from services.learner.mbrl import ModelBasedAgent

    agent = ModelBasedAgent(lcfg, algo=lcfg.algo, compute=ccfg)
    obs = np.zeros(9)
    for obs, a, r, nxt in synthetic_transitions(n_transitions, lcfg.seed):
        agent.observe(obs, a, r, nxt)
    agent.update()  # real normaliser statistics, as in a running agent
    return agent, nxt


def measure(
    lcfg: LearnerConfig,
    ccfg: ComputeConfig,
    *,
    iters: int = 30,
    warmup: int = 3,
    train: bool = False,
    period_s: float = 1 / 15,
    agent_obs=None,
) -> dict[str, Any]:
    """Plan-time statistics of one configuration (optionally with a training thread running)."""
    agent, obs = agent_obs if agent_obs is not None else synthetic_agent(lcfg, ccfg)
    try:
        for _ in range(warmup):
            agent.act(obs)
        upd_ms: list[float] = []
        cond = threading.Condition()
        pending = [0]  # updates handed to the trainer and not yet done
        stop = threading.Event()

        def trainer() -> None:
            match_blas_threads()  # as the learner service's training thread does
            while True:
                with cond:
                    cond.wait_for(lambda: pending[0] > 0 or stop.is_set())
                    if stop.is_set():
                        return
                t0 = time.perf_counter()
                agent.update()
                upd_ms.append((time.perf_counter() - t0) * 1e3)
                with cond:
                    pending[0] -= 1
                    cond.notify_all()

        th = threading.Thread(target=trainer, daemon=True) if train else None
        if th is not None:
            th.start()
        ms: list[float] = []
        cpu_ms: list[float] = []
        try:
            for _ in range(iters):
                c0 = time.process_time()
                t0 = time.perf_counter()
                agent.act(obs)
                ms.append((time.perf_counter() - t0) * 1e3)
                cpu_ms.append((time.process_time() - c0) * 1e3)
                if th is not None:
                    with cond:  # the transition to the trainer; the rest of the period is its own
                        pending[0] += 1
                        cond.notify_all()
                        cond.wait_for(lambda: pending[0] == 0, timeout=max(0.0, t0 + period_s - time.perf_counter()))
        finally:
            with cond:
                backlog = pending[0]
                stop.set()
                cond.notify_all()
            if th is not None:
                th.join(timeout=30)
        out: dict[str, Any] = {
            "samples": agent.samples,
            "precision": agent.precision,
            "plan_ms": stats(ms),
            # CPU seconds the whole process spent per plan (all threads; with training, the part of an
            # update that ran into the plan too): on a shared machine, cpu_ms / cores estimates the
            # uncontended plan time
            "process_cpu_ms_per_plan": stats(cpu_ms)["median"],
        }
        if train:
            out["update_ms"] = stats(upd_ms) if upd_ms else None
            out["updates_during_run"] = len(upd_ms)
            out["update_backlog"] = backlog  # updates still owed when the plans ended
        return out
    finally:
        if agent_obs is None:
            agent.close()


def max_realtime_samples(
    lcfg: LearnerConfig,
    ccfg: ComputeConfig,
    *,
    rate_hz: float = 15.0,
    iters: int = 30,
    k_min: int = 64,
    k_max: int = 16384,
    refine_steps: int = 3,
    headroom: float = 1.0,
) -> dict[str, Any]:
    """Largest K whose p99 plan time with training running fits ``headroom``/rate_hz (powers of two, then bisection).

    One synthetic agent serves every K tried (``set_samples``), so the search costs plans, not builds.
    """
    period_ms = 1e3 / rate_hz
    tried: list[dict[str, Any]] = []
    agent, obs = synthetic_agent(replace_struct(lcfg, samples=k_min), ccfg)

    def ok(k: int) -> bool:
        agent.set_samples(k)
        r = measure(lcfg, ccfg, iters=iters, train=True, period_s=1 / rate_hz, agent_obs=(agent, obs))
        upd = r.get("update_ms") or {"median": 0.0}
        good = r["plan_ms"]["p99"] <= headroom * period_ms and r["update_backlog"] <= 1
        tried.append(
            {
                "samples": k,
                "plan_p99_ms": r["plan_ms"]["p99"],
                "plan_median_ms": r["plan_ms"]["median"],
                "update_median_ms": upd["median"],
                "update_backlog": r["update_backlog"],
                "ok": good,
            }
        )
        return good

    try:
        lo, hi = 0, None
        k = k_min
        while True:
            if not ok(k):
                hi = k
                break
            lo = k
            if k >= k_max:
                break
            k = min(k * 2, k_max)  # doubling, ending on k_max itself
        while not lo and hi is not None and hi // 2 >= 16:  # even k_min fails: go down
            k = hi // 2
            if ok(k):
                lo = k
            else:
                hi = k
        if lo and hi:
            step = max(1, min(64, lo // 4))
            for _ in range(refine_steps):
                mid = (lo + hi) // 2 // step * step
                if mid <= lo or mid >= hi:
                    break
                if ok(mid):
                    lo = mid
                else:
                    hi = mid
    finally:
        agent.close()
    return {
        "period_ms": round(period_ms, 3),
        "headroom": headroom,
        "precision": agent.precision,
        "k_max": lo,
        "first_failing": hi,
        "tried": tried,
    }


def size_samples(
    lcfg: LearnerConfig, ccfg: ComputeConfig, precision: str, rate_hz: float, *, iters: int = 15
) -> dict[str, Any]:
    """The K a budget-sized run (``learner.samples = 0``) plans with on this machine, with the search's record.

    Searched up to the paper's K at the agent's chosen ``precision`` and ``SERVICE_HEADROOM``;
    16 when not even that holds the period (the plan is then as cheap as it gets).
    """
    found = max_realtime_samples(
        lcfg,
        replace_struct(ccfg, precision=precision),
        rate_hz=rate_hz,
        iters=iters,
        k_min=256,
        k_max=PAPER_SAMPLES,
        refine_steps=2,
        headroom=SERVICE_HEADROOM,
    )
    found["samples"] = max(16, int(found["k_max"]))
    return found


class DeadlineGuard:
    """Shrinks K when the control loop misses too many deadlines, and grows it back when they hold
    (pure: the service feeds it ticks).

    Over the last ``window`` acting ticks, more than ``max_miss_frac`` of a window missed → a smaller K,
    then a fresh window, so one bad second costs one step. The guard acts once ``min_ticks`` ticks of a
    window show that, not only when the window is full: a K sized on a quieter machine than the running
    stack's misses every other period, and waiting a whole window per step cost hundreds of misses. The
    new K is ``shrink`` of the old, or less where the window's plans say so: a plan's time is its GEMMs',
    so K × ``target_ms`` / (the window's p90 plan time) is the K whose plans fit (at most a
    ``max_cut`` in one step; a multiple of 16, at least ``k_min``).
    After ``quiet_windows`` windows in a row without a single miss, K grows by ``shrink``'s factor, up to
    ``ceiling`` (the K sized at start): a passing load (a browser starting, a compile) must not cost
    the rest of the run its plan. A growth that the misses undo within one window doubles the quiet
    time the next one waits for, so a machine that cannot hold the larger K pays a few misses ever
    more rarely.
    """

    def __init__(self, window: int = 200, max_miss_frac: float = 0.01, shrink: float = 0.8, k_min: int = 64,
                 ceiling: int | None = None, quiet_windows: int = 10, target_ms: float | None = None,
                 min_ticks: int = 20, max_cut: float = 0.25):
        self.window, self.max_miss_frac, self.shrink, self.k_min = window, max_miss_frac, shrink, k_min
        self.ceiling, self.target_ms, self.max_cut = ceiling, target_ms, max_cut
        self.min_ticks = min(min_ticks, window)
        self.quiet_ticks = quiet_windows * window  # ticks without a miss before K grows
        self._ticks: deque[bool] = deque(maxlen=window)
        self._plan_ms: deque[float] = deque(maxlen=window)
        self._since_miss = 0
        self._probation = 0  # ticks left in which a shrink undoes the last growth

    def tick(self, missed: bool, samples: int, plan_ms: float | None = None) -> int | None:
        """Record one acting tick (with its plan's time, if it planned); a new K when the misses call for a
        smaller one or have held off, else None."""
        self._ticks.append(bool(missed))
        if plan_ms is not None:
            self._plan_ms.append(float(plan_ms))
        self._since_miss = 0 if missed else self._since_miss + 1
        self._probation = max(0, self._probation - 1)
        if len(self._ticks) >= self.min_ticks and sum(self._ticks) > self.max_miss_frac * self.window:
            factor = self.shrink
            if self.target_ms is not None and len(self._plan_ms) >= self.min_ticks:
                p90 = float(np.percentile(self._plan_ms, 90))
                factor = min(factor, max(self.max_cut, self.target_ms / p90))
            self._ticks.clear()
            self._plan_ms.clear()
            if self._probation > 0:  # the last growth did not hold
                self.quiet_ticks *= 2
                self._probation = 0
            k = max(self.k_min, int(samples * factor) // 16 * 16)
            return k if k < samples else None
        if self.ceiling is not None and samples < self.ceiling and self._since_miss >= self.quiet_ticks:
            self._since_miss = 0
            self._probation = self.window
            return min(self.ceiling, -(-int(samples / self.shrink) // 16) * 16)
        return None
