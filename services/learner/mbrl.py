"""The model-based agent: NN-MPPI (``algo="mppi"``), or MaxDiff with the entropy bonus (``"maxdiff"``).

Combines the learned model (``model.py``), the single-shot replay buffer
(``replay.py``) and the planner (``mppi.py`` / ``maxdiff.py``) behind the
``Agent`` interface. Per control step:

* ``act(obs, explore, alpha)`` plans through a snapshot of the model's weights
  (``PlanNet``, rebuilt only after an update or a setpoint change), so a
  trainer thread may call ``update()`` (or ``save``) while a plan runs. It
  always plans: random tilt (the run schedule's bursts) is the trainer's and
  the learner service's to send (``services/learner/random_tilt.py``);
* ``observe`` stores the transition (and fills the previous one's next action);
* ``update`` runs ``updates_per_step`` Adam steps once the buffer holds a batch.

The planner's precision (``compute.precision``) is settled when the agent is built
(``precision.choose``: "auto" times fp32 and bf16 on these shapes), and
``learner.samples = 0`` starts from ``BUDGET_START_SAMPLES`` until whoever runs the
agent sizes K to the control period (``set_samples``, ``services/learner/budget.py``).

Bad input: an observation, action or reward with a NaN/inf raises
``ValueError`` naming the dims; nothing is stored or planned from it.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import torch

from services.learner.maxdiff import MaxDiff
from services.learner.model import (
    PRECISIONS,
    PRED_DIMS,
    DynamicsModel,
    PlanNet,
    RolloutEngine,
    bf16_available,
)
from services.learner.mppi import MPPI
from services.learner.precision import PrecisionChoice, UpdateChoice, choose, choose_updates
from services.learner.replay import ReplayBuffer, check_finite
from shared.agent import ACT_DIM, OBS_DIM, Agent
from shared.config import MAXDIFF_EXPLORE_DIMS, MODEL_BASED_ALGOS, ComputeConfig, LearnerConfig

#: Table II's discount of the value head's bootstrap target
VALUE_GAMMA = 0.95
#: L2 penalty of the model's Adam steps: keeps the weights of a small single-shot buffer from growing
WEIGHT_DECAY = 1e-4
#: the replay buffer's least size: twice the paper's longest run, so a single-shot run never evicts
REPLAY_CAPACITY = 200_000


def resolve_device(name: str) -> torch.device:
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"compute.device is {name!r} but CUDA is not available on this machine")
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"compute.device must be cpu or cuda[:N], got {name!r}")
    return dev


def make_adam(params, **kw) -> torch.optim.Adam:
    """Adam with the fused kernel (one pass over all parameters): the per-tensor loop of the
    default implementation costs a few ms per step on a small CPU, time the planner needs."""
    params = list(params)
    try:
        return torch.optim.Adam(params, fused=True, **kw)
    except (RuntimeError, ValueError):  # a device without a fused kernel
        return torch.optim.Adam(params, foreach=True, **kw)


def set_threads(cfg: ComputeConfig) -> None:
    """torch's intra-op threads for this process: ``cfg.threads``, or 1 when the planner
    splits its samples over its own ``plan_workers`` threads (each then runs single-threaded)."""
    n = cfg.threads if cfg.threads > 0 else (1 if cfg.plan_workers > 1 else 0)
    if n > 0 and torch.get_num_threads() != n:
        torch.set_num_threads(n)


BUDGET_START_SAMPLES = 512  # K before a budget-sized run (learner.samples = 0) is sized
PAPER_SAMPLES = 4096  # the paper's K: the size "auto" precision is timed at when K is not fixed


def _runs_here(precision: str, device: torch.device) -> bool:
    return precision == "fp32" or (device.type == "cpu" and bf16_available())


def as_obs(obs: Any) -> np.ndarray:
    """The observation as float64 (9,), or a ValueError naming what is wrong."""
    o = np.asarray(obs, dtype=np.float64)
    if o.shape != (OBS_DIM,):
        raise ValueError(f"observation must have shape ({OBS_DIM},), got {o.shape}")
    check_finite("observation", o)
    return o


class ModelBasedAgent(Agent):
    """NN-MPPI (``algo="mppi"``) or MaxDiff (``algo="maxdiff"``); ``name`` is the algorithm."""

    def __init__(
        self,
        cfg: LearnerConfig,
        *,
        algo: str,
        min_capacity: int = 0,
        compute: ComputeConfig | None = None,
    ):
        if algo not in MODEL_BASED_ALGOS:
            raise ValueError(f"the model-based agent runs {' or '.join(MODEL_BASED_ALGOS)}, not {algo!r}")
        self.cfg = cfg
        self.compute = compute = compute or ComputeConfig()
        self.name = algo
        self.entropy = algo == "maxdiff"
        self.device = resolve_device(compute.device)
        set_threads(compute)
        self.engine = RolloutEngine(self.device, compute.plan_workers, compute.plan_chunk_rows)
        samples = cfg.samples or BUDGET_START_SAMPLES
        self.precision_choice: PrecisionChoice = choose(
            compute.precision,
            self.engine,
            tuple(cfg.model_hidden),
            samples=cfg.samples or PAPER_SAMPLES,
            horizon=cfg.horizon,
            temperature=cfg.temperature,
            noise_std=cfg.noise_std,
            with_states=self.entropy,
            seed=cfg.seed,
        )
        self.precision = self.precision_choice.precision
        self.update_choice: UpdateChoice = choose_updates(
            compute.precision,
            tuple(cfg.model_hidden),
            self.device,
            batch_size=cfg.batch_size,
            gamma=VALUE_GAMMA,
            seed=cfg.seed,
        )
        self._update_bf16 = self.update_choice.precision == "bf16"
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            self.model = DynamicsModel(cfg.model_hidden).to(self.device)
        self.opt = make_adam(self.model.parameters(), lr=cfg.lr, weight_decay=WEIGHT_DECAY)
        # single-shot: nothing is ever evicted during a run of the configured length
        self.buffer = ReplayBuffer(
            OBS_DIM, ACT_DIM, max(REPLAY_CAPACITY, min_capacity), PRED_DIMS, seed=cfg.seed + 1
        )
        common = dict(
            nx=OBS_DIM,
            nu=ACT_DIM,
            horizon=cfg.horizon,
            samples=samples,
            temperature=cfg.temperature,
            noise_std=cfg.noise_std,
            rollout=self._rollout,
            device=self.device,
            seed=cfg.seed + 2,
        )
        if self.entropy:
            self.planner: MPPI = MaxDiff(
                explore_dims=MAXDIFF_EXPLORE_DIMS, alpha=cfg.alpha, alpha_units=cfg.alpha_units, **common
            )
        else:
            self.planner = MPPI(**common)
        # _lock guards the model's weights (update vs. snapshot); _act_lock the planner's state
        # (act vs. checkpoint). Order: _act_lock before _lock.
        self._lock = threading.Lock()
        self._act_lock = threading.Lock()
        self._model_version = 0
        self._plan_key: tuple | None = None
        self._plan: PlanNet | None = None
        self._base: PlanNet = self._lowered_base()
        self.updates_done = 0  # gradient steps
        self.steps_observed = 0
        self.last_plan_ms = 0.0
        #: how many samples the last plan's update really averaged (1/Σw²; 1 = the best sample alone)
        self.last_effective_samples = 0.0

    # -- planning -----------------------------------------------------------------------------
    def _rollout(self, x0, u, state_dims):
        assert self._plan is not None
        return self.engine.rollout(self._plan, x0, u, state_dims)

    def _plan_net(self, obs: np.ndarray) -> None:
        sp = (float(obs[7]), float(obs[8]))
        with self._lock:
            base, version = self._base, self._model_version
        rows = self.engine.rows_for(self.planner.samples)
        key = (version, sp, rows)
        if key != self._plan_key:
            if base.precision != "fp32" and base.rows != rows:  # K changed since the last update
                with self._lock:
                    base = PlanNet.base(self.model).lowered(self.precision, rows)
            self._plan = base.with_setpoint(torch.tensor(sp), self.device, self.precision, rows)
            self._plan_key = key

    @property
    def samples(self) -> int:
        """K, the action sequences each plan samples."""
        return self.planner.samples

    def set_samples(self, k: int) -> None:
        """Plan with ``k`` samples from the next ``act`` on (a budget-sized run's K)."""
        if k < 1:
            raise ValueError(f"samples must be >= 1, got {k}")
        with self._act_lock:
            self.planner.samples = int(k)

    def _refresh_base(self) -> None:
        # the bulk of the snapshot (normalisation folded into copied weights), built in the
        # thread that changed the weights, so the control thread only folds in its setpoint
        base = self._lowered_base()
        with self._lock:
            self._base = base
            self._model_version += 1

    def _lowered_base(self) -> PlanNet:
        # in bf16 the packing happens here too, for the chunk size the next plans use
        return PlanNet.base(self.model).lowered(self.precision, self.engine.rows_for(self.planner.samples))

    def act(self, obs: np.ndarray, *, explore: bool = True, alpha: float | None = None) -> np.ndarray:
        o = as_obs(obs)
        if alpha is not None and not (np.isfinite(alpha) and alpha >= 0):
            raise ValueError(f"alpha must be finite and >= 0, got {alpha}")
        a_eff = (self.cfg.alpha if alpha is None else float(alpha)) if (self.entropy and explore) else 0.0
        with self._act_lock:
            t0 = time.perf_counter()
            self._plan_net(o)
            u0 = self.planner.command(torch.as_tensor(o, dtype=torch.float32), alpha=a_eff)
            a = u0.cpu().numpy().astype(np.float64)  # also waits for a CUDA plan to finish
            self.last_plan_ms = (time.perf_counter() - t0) * 1e3
            self.last_effective_samples = self.planner.effective_samples()
        return a

    def close(self) -> None:
        """Stop the planner's worker threads (idle ones also end with the interpreter)."""
        self.engine.close()

    # -- learning -----------------------------------------------------------------------------
    def observe(self, obs, action, reward, next_obs) -> None:
        self.buffer.add(obs, action, reward, next_obs)
        self.steps_observed += 1

    def ready(self) -> bool:
        return len(self.buffer) >= self.cfg.batch_size

    def update(self) -> dict[str, float]:
        if not self.ready():
            return {}
        norm = self.buffer.normaliser()
        sums: dict[str, float] = {}
        skipped = 0
        with self._lock:
            self.model.set_normaliser(**norm)
        for _ in range(self.cfg.updates_per_step):
            batch = self.buffer.sample(self.cfg.batch_size, self.device)
            with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self._update_bf16):
                loss, parts = self.model.loss(batch, VALUE_GAMMA)
            if not torch.isfinite(loss):
                # a diverging step would poison every weight and, through them, every plan
                skipped += 1
                continue
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            with self._lock:
                self.opt.step()
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + v
            self.updates_done += 1
        self._refresh_base()
        n = max(1, self.cfg.updates_per_step - skipped)
        out = {k: v / n for k, v in sums.items()}
        if skipped:
            out["skipped_nonfinite"] = float(skipped)
        return out

    # -- checkpoints --------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        with self._act_lock, self._lock:
            return {
                "model": {k: v.detach().cpu().clone() for k, v in self.model.state_dict().items()},
                "opt": self.opt.state_dict(),
                "buffer": self.buffer.state_dict(),
                "planner": self.planner.state_dict(),
                "precision": self.precision,
                "samples": self.planner.samples,
                "updates_done": self.updates_done,
                "steps_observed": self.steps_observed,
                "model_version": self._model_version,
            }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        with self._act_lock, self._lock:
            self.model.load_state_dict(state["model"])
            self.opt.load_state_dict(state["opt"])
            self.buffer.load_state_dict(state["buffer"])
            self.planner.load_state_dict(state["planner"])
            # a resumed run plans as it did (the precision chosen at its start, a budget-sized K),
            # unless this machine cannot run that precision
            saved = state.get("precision")
            if self.compute.precision == "auto" and saved in PRECISIONS and _runs_here(saved, self.device):
                self.precision = saved
            if "samples" in state and not self.cfg.samples:
                self.planner.samples = int(state["samples"])
            self.updates_done = state["updates_done"]
            self.steps_observed = state["steps_observed"]
            self._model_version = state["model_version"]
            self._plan_key = None
        self._refresh_base()
