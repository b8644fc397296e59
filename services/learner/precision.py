"""The planner's precision chosen by measurement (``compute.precision = "auto"``).

Machines of this project's kind differ: an Intel Xeon with AMX runs a bf16 GEMM
of the rollout's shapes several times faster than fp32, an AMD Zen without fast
bf16 many times slower. So at start the learner times both rollouts on its real
shapes (K, H, hidden, the engine's workers and chunks) and checks that bf16 plans
as fp32 does on probe states of a model fitted to synthetic puck transitions:

* the weighted first action (MPPI's softmax at the planner's λ over the same
  samples) is within ``ACTION_TOL`` of fp32's, in action units (range [-1, 1]),
  on every probe but at most ``MISS_FRAC`` of them;
* fp32's best sample is among bf16's ``TOP`` best, on every probe but at most
  ``MISS_FRAC`` of them (with λ = 0.1 the plan is nearly best-of-K: a swapped
  best sample is a different plan).

It keeps bf16 when it agrees and is at least ``MIN_SPEEDUP`` times faster. Pure logic apart from the timing:
``agreement`` compares score vectors and is what the unit tests drive.

Training updates are chosen the same way (``choose_updates``): the same fitted model
takes ``UPDATE_STEPS`` Adam steps on the same batches in fp32 and under bf16 autocast;
bf16 is kept only when its losses stay within ``LOSS_TOL`` of fp32's and it is at least
``MIN_SPEEDUP`` times faster (a batch of 128 through 200-wide nets is mostly per-op
overhead on a CPU, which autocast's casts only add to).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
import torch

from services.learner.model import PRED_DIMS, DynamicsModel, PlanNet, RolloutEngine, bf16_available

ACTION_TOL = 0.05  # |Δa0| in action units: 0.4° of tilt at the 8° full scale
TOP = 4  # fp32's best sample must rank among bf16's TOP best
MISS_FRAC = 0.125  # probes allowed to miss either test (near-ties between two good samples)
PROBES = 8
# bf16 must beat fp32 by this much: near a tie the pick would flip from run to run with the
# machine's load, and a run's plans with it
MIN_SPEEDUP = 1.25
UPDATE_STEPS = 30  # Adam steps per precision in the training check
LOSS_TOL = 0.05  # |Δ mean loss| / fp32's mean loss over the check's last third


@dataclass(frozen=True)
class Agreement:
    """How a low-precision rollout's plans compare with fp32's on the same samples."""

    ok: bool
    probes: int
    action_err_max: float  # worst |Δ weighted first action| over the probes
    action_misses: int  # probes beyond ACTION_TOL
    rank_misses: int  # probes where fp32's best is not among the low precision's TOP
    score_rel_err: float  # median over probes of max |Δscore| / spread of fp32's scores


@dataclass(frozen=True)
class PrecisionChoice:
    """What ``choose`` picked and why (reported in LearnerStats and the run's records)."""

    precision: str  # the one planning: fp32 or bf16
    requested: str  # auto, fp32, bf16
    fp32_ms: float | None = None  # rollout time of the real shapes (fastest of a few)
    bf16_ms: float | None = None
    agreement: Agreement | None = None
    reason: str = ""
    # the rollout's kernels in that precision: "fused-avx2" / "fused-c" (fp32, rollout_kernels.c),
    # "torch" (fp32 where that C could not be built: see kernel_why), "onednn-bf16"
    kernel: str = ""
    kernel_why: str = ""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def weighted_first_action(score: torch.Tensor, u0: torch.Tensor, temperature: float) -> torch.Tensor:
    """MPPI's softmax-weighted first action Σ_k w_k u_k,0 (``u0`` [K, nu]) at temperature λ."""
    w = torch.softmax((score.double() - score.double().max()) / temperature, 0)
    return (w[:, None] * u0.double()).sum(0)


def agreement(
    ref: list[torch.Tensor],
    low: list[torch.Tensor],
    u0: list[torch.Tensor],
    temperature: float,
    *,
    action_tol: float = ACTION_TOL,
    top: int = TOP,
    miss_frac: float = MISS_FRAC,
) -> Agreement:
    """Compare per-probe scores [K] of fp32 (``ref``) and a low precision (``low``) on the same samples."""
    if not ref or len(ref) != len(low) or len(ref) != len(u0):
        raise ValueError("agreement needs one fp32 and one low-precision score vector per probe")
    errs, rank_miss, rel = [], 0, []
    for r, lo, a in zip(ref, low, u0, strict=True):
        if not (torch.isfinite(lo).all() and torch.isfinite(r).all()):
            errs.append(float("inf"))
            rank_miss += 1
            rel.append(float("inf"))
            continue
        errs.append(float((weighted_first_action(r, a, temperature) - weighted_first_action(lo, a, temperature)).abs().max()))
        best = int(r.argmax())
        k = min(top, lo.numel())
        if best not in lo.topk(k).indices.tolist():
            rank_miss += 1
        spread = float(r.max() - r.min()) or 1.0
        rel.append(float((lo - r).abs().max()) / spread)
    act_miss = sum(e > action_tol for e in errs)
    allowed = int(miss_frac * len(ref))
    return Agreement(
        ok=act_miss <= allowed and rank_miss <= allowed,
        probes=len(ref),
        action_err_max=round(max(errs), 5),
        action_misses=act_miss,
        rank_misses=rank_miss,
        score_rel_err=round(float(np.median(rel)), 6),
    )


def synthetic_transitions(n: int, seed: int = 0):
    """``n`` random but plausible (obs, action, reward, next_obs) of the puck on a tilting plate."""
    rng = np.random.default_rng(seed)
    obs = np.zeros(9)
    for _ in range(n):
        a = rng.uniform(-1, 1, 2)
        nxt = obs.copy()
        nxt[2:4] = 0.9 * obs[2:4] + 0.02 * a + rng.normal(0, 0.005, 2)
        nxt[0:2] = np.clip(obs[0:2] + 0.066 * nxt[2:4], -0.18, 0.18)
        nxt[4:6] = 0.1 * a
        yield obs, a, -float((nxt[:2] ** 2).sum()) * 6250, nxt
        obs = nxt


@functools.lru_cache(maxsize=4)
def probe_model(hidden: tuple[int, ...], seed: int = 0, n: int = 512, updates: int = 40) -> tuple[DynamicsModel, np.ndarray]:
    """A model of the real shapes fitted briefly to synthetic transitions, and probe states from them.

    Cached: the planner's and the updates' precision checks share one fit (callers copy, never train it).

    A fresh model predicts almost nothing (its output layers start tiny), so every plan
    would agree; a fitted one gives scores spread as a learning run's are.
    """
    from services.learner.replay import ReplayBuffer
    from shared.observation import ACT_DIM, OBS_DIM

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a batch of 128 gains nothing from more, and on a busy host OpenMP stalls
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = DynamicsModel(hidden)
        buf = ReplayBuffer(OBS_DIM, ACT_DIM, n, PRED_DIMS, seed=seed)
        states = []
        for o, a, r, o2 in synthetic_transitions(n, seed):
            buf.add(o, a, r, o2)
            states.append(o)
        model.set_normaliser(**buf.normaliser())
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        for _ in range(updates):
            loss, _ = model.loss(buf.sample(128), 0.95)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    torch.set_num_threads(threads)
    rng = np.random.default_rng(seed + 1)
    return model, np.asarray(states)[rng.integers(0, n, PROBES)]


def _best_ms(fns: dict[str, Callable[[], Any]], reps: int) -> dict[str, float]:
    """The fastest of ``reps`` timings of each function, taken in turns: on a machine shared with
    other work the minimum is what the kernel costs, and turns share the load between them."""
    for fn in fns.values():
        fn()  # warm: buffers, oneDNN primitives
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(reps):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t0)
    return {k: v * 1e3 for k, v in best.items()}


def compare(
    engine: RolloutEngine,
    model: DynamicsModel,
    states: np.ndarray,
    *,
    samples: int,
    horizon: int,
    temperature: float,
    noise_std: float,
    with_states: bool,
    low: str = "bf16",
    reps: int = 5,
    seed: int = 0,
    low_net: Callable[[PlanNet], PlanNet] | None = None,
) -> tuple[float, float, Agreement]:
    """(fp32 ms, low ms, Agreement) of rollouts of ``samples``×``horizon`` from ``states``
    (the times: the fastest of ``reps``).

    ``low_net`` may replace the low-precision snapshot (the tests corrupt it with it).
    """
    gen = torch.Generator().manual_seed(seed)
    base = PlanNet.base(model)
    rows = engine.rows_for(samples)
    dims = (0, 1, 2, 3) if with_states else None
    ref, lows, u0s = [], [], []
    nets = {}
    for i, st in enumerate(states):
        x0 = torch.as_tensor(st, dtype=torch.float32)
        hi = base.with_setpoint(x0[7:9], engine.device, "fp32")
        lo = base.with_setpoint(x0[7:9], engine.device, low, rows)
        if low_net is not None:
            lo = low_net(lo)
        u = (torch.randn(samples, horizon, 2, generator=gen) * noise_std).clamp_(-1, 1)
        ref.append(engine.rollout(hi, x0, u, dims)[0].clone())
        lows.append(engine.rollout(lo, x0, u, dims)[0].clone())
        u0s.append(u[:, 0])
        if i == 0:
            nets = {"fp32": (hi, x0, u), low: (lo, x0, u)}
    times = _best_ms(
        {name: (lambda n=net, x=x0, uu=u: engine.rollout(n, x, uu, dims)) for name, (net, x0, u) in nets.items()},
        reps,
    )
    return times["fp32"], times[low], agreement(ref, lows, u0s, temperature)


def choose(requested: str, engine: RolloutEngine, hidden: tuple[int, ...], **kw: Any) -> PrecisionChoice:
    """The precision the planner uses (``_choose``), with the kernels the engine runs it on."""
    c = _choose(requested, engine, hidden, **kw)
    return replace(c, kernel=engine.kernel(c.precision), kernel_why=engine.kernel_why)


def _choose(
    requested: str,
    engine: RolloutEngine,
    hidden: tuple[int, ...],
    *,
    samples: int,
    horizon: int,
    temperature: float,
    noise_std: float,
    with_states: bool,
    seed: int = 0,
) -> PrecisionChoice:
    """The precision the planner uses: ``requested`` unless "auto", then the fastest that agrees."""
    if requested == "fp32":
        return PrecisionChoice("fp32", requested, reason="asked for")
    if engine.device.type != "cpu":
        if requested == "bf16":
            raise ValueError("compute.precision = bf16 plans on the CPU (oneDNN); use fp32 or auto on a GPU")
        return PrecisionChoice("fp32", requested, reason="bf16 planning is CPU-only")
    if not bf16_available():
        if requested == "bf16":
            raise ValueError("compute.precision = bf16 needs oneDNN bf16 kernels, which this torch or this CPU lacks")
        return PrecisionChoice("fp32", requested, reason="no oneDNN bf16 kernels on this torch and CPU")
    if requested == "bf16":
        return PrecisionChoice("bf16", requested, reason="asked for")
    model, states = probe_model(hidden, seed)
    t32, t16, agr = compare(
        engine,
        model,
        states,
        samples=samples,
        horizon=horizon,
        temperature=temperature,
        noise_std=noise_std,
        with_states=with_states,
        seed=seed,
    )
    if not agr.ok:
        pick, why = "fp32", "bf16 plans disagree with fp32's"
    elif t32 >= MIN_SPEEDUP * t16:
        pick, why = "bf16", f"bf16 {t32 / t16:.2f}x faster and agrees"
    else:
        pick, why = "fp32", f"bf16 not {MIN_SPEEDUP}x faster here ({t32 / t16:.2f}x)"
    return PrecisionChoice(pick, requested, round(t32, 3), round(t16, 3), agr, why)


@dataclass(frozen=True)
class UpdateChoice:
    """The arithmetic of the model's training updates, chosen like the planner's (``choose_updates``)."""

    precision: str  # fp32 or bf16 (autocast)
    requested: str
    fp32_ms: float | None = None  # one update (loss, backward, Adam): median CPU ms over the check
    bf16_ms: float | None = None
    loss_rel_err: float | None = None  # |Δ mean loss| / fp32's over the check's last third
    reason: str = ""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def loss_agreement(ref: list[float], low: list[float], tol: float = LOSS_TOL) -> tuple[bool, float]:
    """Whether a low-precision training path keeps fp32's losses: finite, and its mean over the
    last third within ``tol`` (relative) of fp32's. Returns (ok, relative error)."""
    if not ref or len(ref) != len(low):
        raise ValueError("loss_agreement needs two loss curves of the same, non-zero length")
    if not all(np.isfinite(low)):
        return False, float("inf")
    tail = max(1, len(ref) // 3)
    r, lo = float(np.mean(ref[-tail:])), float(np.mean(low[-tail:]))
    err = abs(lo - r) / max(abs(r), 1e-12)
    return err <= tol, round(err, 6)


def update_losses(
    model: DynamicsModel, batches: list, gamma: float, device: torch.device
) -> dict[str, tuple[list[float], float]]:
    """{"fp32" | "bf16": (losses, median CPU ms per update)} of two copies of ``model`` trained on
    ``batches`` by Adam, one in fp32 and one under bf16 autocast, a step of each in turn.

    Taking turns and timing the thread's own CPU keeps the comparison fair on a busy machine:
    neither path gets a quieter moment, and time spent descheduled is not counted.
    """
    import copy

    runs = {}
    for name in ("fp32", "bf16"):
        m = copy.deepcopy(model).to(device)
        runs[name] = (m, torch.optim.Adam(m.parameters(), lr=1e-3), [], [])
    for b in batches:
        for name, (m, opt, losses, ms) in runs.items():
            t0 = time.thread_time()
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=name == "bf16"):
                loss, _ = m.loss(b, gamma)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            ms.append((time.thread_time() - t0) * 1e3)
    return {name: (losses, float(np.median(ms))) for name, (_, _, losses, ms) in runs.items()}


def choose_updates(
    requested: str,
    hidden: tuple[int, ...],
    device: torch.device,
    *,
    batch_size: int,
    gamma: float,
    seed: int = 0,
) -> UpdateChoice:
    """The precision of training updates: fp32 unless "auto" measures that bf16 pays and keeps the losses.

    ``compute.precision = "bf16"`` asks for bf16 *planning*; training stays fp32 then, since
    only the measurement can say that bf16 training pays here.
    """
    if requested != "auto":
        return UpdateChoice("fp32", requested, reason="fp32 unless auto measures that bf16 pays")
    if device.type == "cpu" and not torch.backends.mkldnn.is_available():
        return UpdateChoice("fp32", requested, reason="no oneDNN bf16 kernels on this torch and CPU")
    from services.learner.replay import ReplayBuffer
    from shared.observation import ACT_DIM, OBS_DIM

    model, _ = probe_model(hidden, seed)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            buf = ReplayBuffer(OBS_DIM, ACT_DIM, 512, PRED_DIMS, seed=seed)
            for o, a, r, o2 in synthetic_transitions(512, seed + 2):
                buf.add(o, a, r, o2)
            batches = [buf.sample(batch_size, device) for _ in range(UPDATE_STEPS)]
            both = update_losses(model, batches, gamma, device)
    finally:
        torch.set_num_threads(threads)
    (ref, t32), (low, t16) = both["fp32"], both["bf16"]
    ok, err = loss_agreement(ref, low)
    if not ok:
        pick, why = "fp32", f"bf16 training losses drift {err:.1%} from fp32's"
    elif t32 >= MIN_SPEEDUP * t16:
        pick, why = "bf16", f"bf16 updates {t32 / t16:.2f}x faster, losses within {err:.1%}"
    else:
        pick, why = "fp32", f"bf16 updates not {MIN_SPEEDUP}x faster here ({t32 / t16:.2f}x)"
    return UpdateChoice(pick, requested, round(t32, 3), round(t16, 3), err, why)
