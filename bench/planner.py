"""Planner benchmark: plan latency in each precision against the machine's own GEMM roofline,
and the largest sample count that holds the control period.

Used by ``softstewart bench planner`` and ``bench/bench_planner.py``; prints
JSON. FLOPs are counted as 2·m·n·k per GEMM over every layer of both nets
(dynamics and value) and every step the rollout runs (``plan_flops``: MPPI
wants no predicted states, so the last step's dynamics is not run nor counted);
MaxDiff's 4×4 covariances and the softmax are not counted.

The roofline is measured in the same run: the rollout's dominant GEMM (a chunk of
rows through an h×h hidden layer) on as many threads as the planner uses, in fp32
(MKL's GEMM through ``torch.mm``: no bias, which the fused rollout folds into its next
pass) and bf16 (oneDNN), the best of several repeats; the planner's
fraction is its GFLOP/s over the roofline of the same precision, the median over
rounds that each time a few plans right after a roofline, the best of each against the
best of the other (``paired_fraction``).

"With training running" and "holds the period": see ``services/learner/budget.py``
(the search the learner service also runs for ``learner.samples = 0``). The
machine may be shared: every result carries the 1-minute load average before and after.
"""

from __future__ import annotations

import itertools
import os
import threading
import time
from typing import Any

import numpy as np
import torch

from services.learner import budget
from services.learner.budget import replace_struct as replace_learner
from services.learner.mbrl import set_threads
from services.learner.model import RolloutEngine, bf16_available
from services.learner.rollout_kernels import match_blas_threads
from shared.config import ComputeConfig, LearnerConfig, replace

CPU_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16")


def plan_flops(samples: int, horizon: int, hidden: tuple[int, ...], with_states: bool) -> int:
    """FLOPs of one plan's rollout (see the module docstring)."""
    from services.learner.model import ACT_DIM, PRED_DIMS

    dims = (PRED_DIMS + ACT_DIM, *hidden)
    per_net = sum(2 * a * b for a, b in zip(dims[:-1], dims[1:], strict=True))
    value = per_net + 2 * dims[-1]  # one value evaluation: hidden stack + output
    dynamics = per_net + 2 * dims[-1] * PRED_DIMS  # one dynamics step: hidden stack + Δs
    dyn_steps = horizon if with_states else horizon - 1  # MPPI skips the last, unused dynamics step
    return samples * (horizon * value + dyn_steps * dynamics)


FLOP_FORMULA = (
    "K*(H*(2*(9*h1 + h1*h2) + 2*h2) + H'*(2*(9*h1 + h1*h2) + 2*h2*7)), value net H times, dynamics net "
    "H' = H (MaxDiff) or H-1 (MPPI) times, 2*m*n*k per GEMM"
)


def _breakdown(agent, obs: np.ndarray, iters: int) -> dict[str, float]:
    """Median ms of the plan's parts: noise, rollout (the GEMMs), the rest (softmax, update, copies);
    and of the weight snapshot, whose costly base is built by ``update`` (training thread)."""
    from services.learner.model import PlanNet

    p = agent.planner
    x0 = torch.as_tensor(obs, dtype=torch.float32)
    dims = p.bonus_dims({"alpha": agent.cfg.alpha})
    parts: dict[str, list[float]] = {
        "snapshot_base_in_update": [],
        "snapshot_setpoint": [],
        "noise": [],
        "rollout": [],
        "total_plan": [],
    }
    for _ in range(iters):
        tb = time.perf_counter()
        rows = agent.engine.rows_for(agent.samples)
        base = PlanNet.base(agent.model).lowered(agent.precision, rows)
        t0 = time.perf_counter()
        base.with_setpoint(x0[7:9], agent.device, agent.precision, rows)
        t1 = time.perf_counter()
        eta = p.sample_noise()
        t2 = time.perf_counter()
        u = (p.nominal.unsqueeze(0) + eta).clamp_(-1, 1)
        agent.engine.rollout(agent._plan, x0, u, dims)
        t3 = time.perf_counter()
        agent.act(obs)
        t4 = time.perf_counter()
        parts["snapshot_base_in_update"].append((t0 - tb) * 1e3)
        parts["snapshot_setpoint"].append((t1 - t0) * 1e3)
        parts["noise"].append((t2 - t1) * 1e3)
        parts["rollout"].append((t3 - t2) * 1e3)
        parts["total_plan"].append((t4 - t3) * 1e3)
    med = {k: float(np.median(v)) for k, v in parts.items()}
    med["weights_softmax_update_rest"] = med["total_plan"] - med["noise"] - med["rollout"]
    return {k: round(v, 3) for k, v in med.items()}


def profile_ops(lcfg: LearnerConfig, ccfg: ComputeConfig, iters: int = 3, top: int = 8) -> list[dict[str, Any]]:
    """Self CPU ms per plan of the heaviest aten ops (torch profiler)."""
    from torch.profiler import ProfilerActivity, profile

    agent, obs = budget.synthetic_agent(lcfg, ccfg)
    try:
        agent.act(obs)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(iters):
                agent.act(obs)
        rows = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)[:top]
        return [
            {
                "op": e.key,
                "self_ms_per_plan": round(e.self_cpu_time_total / 1e3 / iters, 3),
                "calls": e.count // iters,
            }
            for e in rows
        ]
    finally:
        agent.engine.close()


def cpu_info() -> dict[str, Any]:
    """The CPU's model name and the SIMD / matrix flags that decide which precision pays."""
    from bench.procstat import cpu_model

    flags: set[str] = set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags") and ":" in line:
                    flags = set(line.split(":", 1)[1].split())
                    break
    except OSError:
        pass
    return {"model": cpu_model(), "flags": {f: f in flags for f in CPU_FLAGS}, "cores": os.cpu_count()}


def gemm_roofline(rows: int, hidden: int, threads: int, reps: int = 7, gemms: int = 20,
                  kinds: tuple[str, ...] = ("fp32", "bf16")) -> dict[str, Any]:
    """GFLOP/s of ``threads`` concurrent [rows, h] @ [h, h] GEMMs, fp32 (mm) and bf16 (oneDNN).

    Each thread single-threaded on its own operands, as the planner's workers run (or one
    thread with torch's intra-op threads when the planner has one worker), ``gemms`` GEMMs per
    thread in all, pulled from a shared counter; best of ``reps``.
    """
    out: dict[str, Any] = {"shape": [rows, hidden, hidden], "threads": threads}
    for kind in [k for k in kinds if k == "fp32" or (k == "bf16" and bf16_available())]:
        def make(kind: str = kind):
            a = torch.randn(rows, hidden)
            w = torch.randn(hidden, hidden) / hidden**0.5
            b = torch.randn(hidden)
            if kind == "fp32":
                o = torch.empty(rows, hidden)
                return lambda: torch.mm(a, w.t(), out=o)
            ab, wb, bb = a.bfloat16(), w.bfloat16(), b.bfloat16()
            wp = torch.ops.mkldnn._reorder_linear_weight(wb, rows)
            return lambda: torch.ops.mkldnn._linear_pointwise(ab, wp, bb, "none", [], "")

        fns = [make() for _ in range(threads)]
        best = float("inf")
        for _ in range(reps):
            barrier = threading.Barrier(threads)
            spans: list[tuple[float, float]] = []
            # the threads pull the GEMMs from one counter, as the planner's workers pull its chunks:
            # a core that a shared host slows down for a while then does fewer of them
            counter = itertools.count()

            def work(fn, barrier=barrier, spans=spans, counter=counter) -> None:
                match_blas_threads()  # as the planner's workers run MKL
                with torch.inference_mode():
                    fn()  # warm, untimed
                    barrier.wait()
                    t0 = time.perf_counter()
                    while next(counter) < gemms * threads:
                        fn()
                    spans.append((t0, time.perf_counter()))

            ths = [threading.Thread(target=work, args=(fn,)) for fn in fns[1:]]
            for th in ths:
                th.start()
            work(fns[0])
            for th in ths:
                th.join()
            # only the timed GEMMs, from the first thread's start to the last one's end
            best = min(best, max(e for _, e in spans) - min(b for b, _ in spans))
        flops = 2 * rows * hidden * hidden * gemms * threads
        out[f"{kind}_gflops_per_s"] = round(flops / best / 1e9, 1)
    return out


def paired_fraction(agent, obs: np.ndarray, flops: int, rows: int, hidden: int, threads: int, precision: str,
                    rounds: int = 9, plans: int = 5) -> dict[str, Any]:
    """The plan's fraction of the roofline, each round's plans timed right after that round's roofline.

    A shared host's speed drifts over seconds (other tenants), and a roofline measured once before
    or after the plans moved the fraction by ±5 %; the median of per-round ratios cancels the drift.
    Both sides of a round take their best time (the roofline its best of 3 repeats, the plans their
    fastest of ``plans``): a neighbour only ever slows either down, and a best against a median had
    read the plans' share of that slowing as the kernels' own.
    """
    fractions, roofs = [], []
    for _ in range(rounds):
        roof = gemm_roofline(rows, hidden, threads, reps=3, kinds=(precision,))[f"{precision}_gflops_per_s"]
        best = float("inf")
        for _ in range(plans):
            t0 = time.perf_counter()
            agent.act(obs)
            best = min(best, time.perf_counter() - t0)
        fractions.append(flops / best / 1e9 / roof)
        roofs.append(roof)
    return {"fraction": round(float(np.median(fractions)), 3), "rounds": rounds, "plans_per_round": plans,
            "per_round": [round(f, 3) for f in fractions], "roofline_gflops_per_s_median": round(
                float(np.median(roofs)), 1)}


def plan_stats(lcfg: LearnerConfig, ccfg: ComputeConfig, iters: int, breakdown: bool = True,
               fused: bool = True) -> dict[str, Any]:
    """Plan-time statistics and GFLOP/s of one configuration (no training), with a time breakdown, and
    its fraction of the machine's GEMM roofline in the same precision (``paired_fraction``).

    ``fused=False`` plans with torch ops only (the fp32 rollout without ``rollout_kernels.c``), to show
    what the fused kernels gain in the same run."""
    agent, obs = budget.synthetic_agent(lcfg, ccfg)
    try:
        if not fused:
            agent.engine.torch_ops_only()
        out = {"kernel": agent.engine.kernel(ccfg.precision)}
        out.update(budget.measure(lcfg, ccfg, iters=iters, agent_obs=(agent, obs)))
        flops = plan_flops(lcfg.samples, lcfg.horizon, tuple(lcfg.model_hidden), lcfg.algo == "maxdiff")
        out["gflops_per_s"] = round(flops / (out["plan_ms"]["median"] * 1e-3) / 1e9, 2)
        out["gflop_per_plan"] = round(flops / 1e9, 3)
        out["rows_per_chunk"] = rows = agent.engine.rows_for(lcfg.samples)
        workers = min(ccfg.plan_workers, -(-lcfg.samples // max(1, rows)))
        out["roofline_threads"] = threads = workers if workers > 1 else torch.get_num_threads()
        out["paired"] = paired_fraction(agent, obs, flops, rows, max(lcfg.model_hidden), threads,
                                        ccfg.precision)
        out["fraction_of_roofline"] = out["paired"]["fraction"]
        if breakdown:
            out["breakdown_ms"] = _breakdown(agent, obs, iters=max(5, iters // 3))
        return out
    finally:
        agent.close()


def run(
    cfg,
    *,
    algo: str,
    samples: int,
    horizon: int,
    iters: int = 30,
    realtime: bool = True,
    rate_hz: float | None = None,
    profile: bool = True,
    cuda: bool = True,
    k_min: int = 256,
    k_max: int = 16384,
) -> dict[str, Any]:
    """The whole benchmark as one JSON-able dict (``cfg``: a ``shared.config.Config``)."""
    from services.learner.precision import choose

    if algo not in ("mppi", "maxdiff"):
        raise ValueError(f"bench planner --algo must be mppi or maxdiff, got {algo!r}")
    cfg = replace(cfg, **{"learner.algo": algo, "learner.samples": samples, "learner.horizon": horizon})
    lcfg = cfg.learner
    ccfg = replace_learner(cfg.compute, device="cpu")
    rate = rate_hz if rate_hz is not None else cfg.task.control_hz
    out: dict[str, Any] = {
        "algo": algo,
        "samples": samples,
        "horizon": horizon,
        "hidden": list(lcfg.model_hidden),
        "flop_formula": FLOP_FORMULA,
        "torch": torch.__version__,
        "cpu": cpu_info(),
        "threads": ccfg.threads,
        "plan_workers": ccfg.plan_workers,
        "plan_chunk_rows": ccfg.plan_chunk_rows,
        "load_avg_1m_before": round(os.getloadavg()[0], 2),
    }
    # the precision the learner would pick here (compute.precision, "auto" by default)
    set_threads(ccfg)
    engine = RolloutEngine("cpu", ccfg.plan_workers, ccfg.plan_chunk_rows)
    try:
        chosen = choose(
            ccfg.precision,
            engine,
            tuple(lcfg.model_hidden),
            samples=samples,
            horizon=horizon,
            temperature=lcfg.temperature,
            noise_std=lcfg.noise_std,
            with_states=algo == "maxdiff",
            seed=lcfg.seed,
        )
    finally:
        engine.close()
    out["precision"] = chosen.as_dict()
    # the training updates' arithmetic, chosen the same way ("auto": bf16 only where it pays)
    from services.learner.mbrl import VALUE_GAMMA
    from services.learner.precision import choose_updates

    out["updates"] = choose_updates(
        "auto", tuple(lcfg.model_hidden), torch.device("cpu"), batch_size=lcfg.batch_size, gamma=VALUE_GAMMA,
        seed=lcfg.seed,
    ).as_dict()
    precisions = ["fp32"] + (["bf16"] if bf16_available() else [])
    out["plans"] = {}
    for prec in precisions:
        out["plans"][prec] = plan_stats(lcfg, replace_learner(ccfg, precision=prec), iters)
    fp32 = out["plans"]["fp32"]
    if fp32["kernel"] != "torch":  # the same plans on torch ops alone: what the fused kernels gain
        out["plans"]["fp32-torch"] = plan_stats(lcfg, replace_learner(ccfg, precision="fp32"), iters,
                                                breakdown=False, fused=False)
    if fp32["roofline_threads"] > 1:
        # one worker on one core against one core's GEMM: the kernels' own efficiency. A host whose
        # cores do not scale (vCPUs on one core's SMT siblings, a busy neighbour) lowers the W-thread
        # GEMM more than a plan, whose light passes overlap the other worker's GEMMs: it can pass 100 %
        one = replace_learner(ccfg, precision="fp32", plan_workers=1, threads=1)
        out["plans"]["fp32-one-core"] = plan_stats(lcfg, one, iters, breakdown=False)
        set_threads(ccfg)
        out["core_scaling"] = round(fp32["paired"]["roofline_gflops_per_s_median"]
                                    / out["plans"]["fp32-one-core"]["paired"]["roofline_gflops_per_s_median"], 2)
    out["roofline"] = gemm_roofline(fp32["rows_per_chunk"], max(lcfg.model_hidden), fp32["roofline_threads"])
    out["torch_threads"] = torch.get_num_threads()
    pick = replace_learner(ccfg, precision=chosen.precision)
    if profile:
        out["top_ops"] = profile_ops(lcfg, pick)
    if cuda and torch.cuda.is_available():
        out["cuda"] = budget.measure(lcfg, replace_learner(ccfg, device="cuda", precision="fp32"), iters=iters)
    if realtime:
        out["realtime"] = {
            "rate_hz": rate,
            "updates_per_step": lcfg.updates_per_step,
            "batch_size": lcfg.batch_size,
        }
        out["realtime"].update(
            budget.max_realtime_samples(lcfg, pick, rate_hz=rate, iters=iters, k_min=k_min, k_max=k_max)
        )
    out["load_avg_1m_after"] = round(os.getloadavg()[0], 2)
    return out
