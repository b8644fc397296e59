"""The learned dynamics model with its value head, and the fast batched rollout MPPI plans through.

Two MLPs on [s, a] (s the 9-dim observation, a the 2-dim action):

* dynamics: hidden ``cfg.model_hidden`` ReLU → Δs for the *predicted* dims
  (0..6: puck position, velocity, plate angles); the setpoint dims 7, 8 are
  carried unchanged, they are constant within a rollout. A Gaussian with one
  learned, state-independent log-std per predicted dim.
* value: hidden ``cfg.model_hidden`` ReLU → a scalar SARSA value
  Q(s, a), trained on r + γ·Q(s', a') (γ = ``cfg.value_gamma``, single-shot: no done).

Loss = 0.5·value MSE + Gaussian NLL of the next state, both in normalised
units: inputs are standardised with the replay buffer's running mean/std
(m, m/s and rad differ by orders of magnitude), Δs is predicted standardised,
and the value is measured in units of the reward's running std.

``PlanNet.from_model`` folds all of that normalisation into plain weight
matrices once per plan, so the rollout is nothing but GEMMs, in-place ReLUs
and one add per step, on preallocated buffers (see ``RolloutEngine``).

Two precisions (``compute.precision``; ``services/learner/precision.py`` picks one
by measurement): "fp32", on a CPU one C call per chunk of samples (``rollout_kernels``:
the 200² layers on MKL's sgemm, the thin layers, ReLUs and heads fused around them), else
MKL's ``addmm`` into preallocated buffers; "bf16", oneDNN
linear layers with the bias and ReLU fused and the weights prepacked for the chunk
size, on machines with bf16 matrix units (AMX) several times faster than fp32. In
bf16 only the net's weights and activations are rounded: the state the rollout
steps and the scores it sums stay fp32.

A rollout scores Σ_t Q(s_t, u_t), the sum of the value head over the horizon
(the MaxDiff authors' score).
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Sequence

import torch
from torch import nn

from services.learner import rollout_kernels
from shared.observation import ACT_DIM, OBS_DIM

PRED_DIMS = 7  # dims 0..6 are predicted; 7, 8 (setpoint) are carried
PRECISIONS = ("fp32", "bf16")
OUT_INIT = 3e-3
LOG_STD_MIN, LOG_STD_MAX = -10.0, 2.0  # a collapsing variance would make the NLL unbounded


def mlp(n_in: int, hidden: Sequence[int], n_out: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    last = n_in
    for h in hidden:
        layers += [nn.Linear(last, h), nn.ReLU()]
        last = h
    layers.append(nn.Linear(last, n_out))
    return nn.Sequential(*layers)


class DynamicsModel(nn.Module):
    """Δs model + SARSA value head, with normalisation statistics as buffers.

    Shapes: ``s`` [B, 9], ``a`` [B, 2]. ``forward`` returns the standardised
    Δs mean [B, 7] and the value in reward-std units [B].
    """

    def __init__(self, hidden: Sequence[int] = (200, 200)):
        super().__init__()
        self.hidden = tuple(int(h) for h in hidden)
        n_in = OBS_DIM + ACT_DIM
        self.dyn = mlp(n_in, self.hidden, PRED_DIMS)
        self.val = mlp(n_in, self.hidden, 1)
        self.log_std = nn.Parameter(torch.zeros(PRED_DIMS))
        # small output layers: an untrained model predicts "nothing moves, nothing is worth
        # anything", so the first plans are the noise around a zero action, not arbitrary pushes
        with torch.no_grad():
            for out in (self.dyn[-1], self.val[-1]):
                out.weight.uniform_(-OUT_INIT, OUT_INIT)
                out.bias.uniform_(-OUT_INIT, OUT_INIT)
        self.register_buffer("s_mean", torch.zeros(OBS_DIM))
        self.register_buffer("s_std", torch.ones(OBS_DIM))
        self.register_buffer("d_mean", torch.zeros(PRED_DIMS))
        self.register_buffer("d_std", torch.ones(PRED_DIMS))
        self.register_buffer("r_std", torch.ones(()))

    def set_normaliser(self, s_mean, s_std, d_mean, d_std, r_std) -> None:
        with torch.no_grad():
            self.s_mean.copy_(torch.as_tensor(s_mean, dtype=torch.float32))
            self.s_std.copy_(torch.as_tensor(s_std, dtype=torch.float32))
            self.d_mean.copy_(torch.as_tensor(d_mean, dtype=torch.float32))
            self.d_std.copy_(torch.as_tensor(d_std, dtype=torch.float32))
            self.r_std.copy_(torch.as_tensor(r_std, dtype=torch.float32))

    def _inp(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return torch.cat([(s - self.s_mean) / self.s_std, a], dim=-1)

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self._inp(s, a)
        return self.dyn(x), self.val(x).squeeze(-1)

    def value_n(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Q(s, a) in reward-std units [B]."""
        return self.val(self._inp(s, a)).squeeze(-1)

    def predict_next(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Mean next observation [B, 9] in physical units (setpoint carried)."""
        d_n, _ = self.forward(s, a)
        nxt = s.clone()
        nxt[..., :PRED_DIMS] = s[..., :PRED_DIMS] + self.d_mean + self.d_std * d_n
        return nxt

    def value(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Q(s, a) in reward units [B]."""
        return self.r_std * self.value_n(s, a)

    def loss(self, batch: dict[str, torch.Tensor], gamma: float) -> tuple[torch.Tensor, dict[str, float]]:
        """0.5·value MSE + Gaussian NLL on one batch (keys of ``ReplayBuffer.sample``)."""
        s, a, r, s2 = batch["obs"], batch["act"], batch["rew"], batch["next_obs"]
        d_n, q_n = self.forward(s, a)
        target_d = (s2[:, :PRED_DIMS] - s[:, :PRED_DIMS] - self.d_mean) / self.d_std
        log_std = self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        inv_var = torch.exp(-2.0 * log_std)
        nll = (0.5 * (d_n - target_d) ** 2 * inv_var + log_std).sum(-1).mean()
        nll = nll + 0.5 * PRED_DIMS * math.log(2 * math.pi)
        with torch.no_grad():
            # SARSA bootstrap with the next action actually taken; rows whose next
            # action is unknown (a gap in the chain) fall back to the reward alone
            # and are masked out of the value loss.
            q_next = self.value_n(s2, batch["next_act"])
            target_q = r / self.r_std + gamma * q_next * batch["has_next"]
        mask = batch["has_next"]
        n_valid = mask.sum().clamp_min(1.0)
        mse = (((q_n - target_q) ** 2) * mask).sum() / n_valid
        total = 0.5 * mse + nll
        return total, {"model_nll": float(nll.detach()), "value_mse": float(mse.detach())}


class PlanNet:
    """The model's weights, normalisation folded in, laid out for the planner's rollout.

    Built from a ``DynamicsModel`` and the current setpoint (constant over a
    plan, so its first-layer contribution is folded into the bias). The
    weights are copies: a trainer thread may update the model while a plan runs.
    """

    def __init__(self, tensors: dict[str, torch.Tensor], n_hidden_layers: int, precision: str = "fp32"):
        self.t = tensors
        self.n_hidden_layers = n_hidden_layers
        self.precision = precision
        self.rows = 0  # a lowered snapshot's packing hint (rows per chunk)
        self.sp_cols: dict[str, torch.Tensor] = {}
        self.b0_32: dict[str, torch.Tensor] = {}  # a lowered snapshot's first-layer biases, fp32
        self.setpoint: torch.Tensor | None = None  # [2], set by ``with_setpoint``

    @classmethod
    def from_model(
        cls,
        model: DynamicsModel,
        setpoint: torch.Tensor,
        device: torch.device | str = "cpu",
        precision: str = "fp32",
        rows: int = 1024,
    ) -> PlanNet:
        """The snapshot for one setpoint (``base(model).with_setpoint(setpoint, device, precision, rows)``)."""
        return cls.base(model).with_setpoint(setpoint, device, precision, rows)

    @classmethod
    @torch.no_grad()
    def base(cls, model: DynamicsModel) -> PlanNet:
        """The setpoint-independent snapshot, on the CPU (built once per update, in the training thread)."""
        inv = 1.0 / model.s_std
        dyn = [m for m in model.dyn if isinstance(m, nn.Linear)]
        val = [m for m in model.val if isinstance(m, nn.Linear)]
        t: dict[str, torch.Tensor] = {}
        sp_cols: dict[str, torch.Tensor] = {}
        for name, layers in (("d", dyn), ("v", val)):
            w1 = layers[0].weight  # [h, 11]: (x - mean)/std folded into W and b
            w_obs = w1[:, :OBS_DIM] * inv
            # rows [s(7) | u(2)]; the setpoint's columns go into the bias per setpoint.
            # Separate, contiguous outputs per net: a GEMM reading a column slice of a
            # fused [K, 2h] activation is ~20 % slower than one reading a contiguous [K, h].
            t[f"w{name}0"] = torch.cat([w_obs[:, :PRED_DIMS], w1[:, OBS_DIM:]], 1).t().contiguous()
            t[f"b{name}0"] = (layers[0].bias - w_obs @ model.s_mean).contiguous()
            sp_cols[name] = w_obs[:, PRED_DIMS:OBS_DIM].t().contiguous()  # [2, h]
            for i in range(1, len(layers) - 1):
                t[f"w{name}{i}"] = layers[i].weight.t().contiguous()
                t[f"b{name}{i}"] = layers[i].bias.contiguous()
        # outputs: Δs = d_mean + d_std·out (physical units), Q = r_std·out (reward units).
        # Kept as [n_out, h] and used transposed: thin GEMMs are ~2.5× faster that way.
        t["wd_out"] = (dyn[-1].weight * model.d_std[:, None]).contiguous()
        t["bd_out"] = (dyn[-1].bias * model.d_std + model.d_mean).contiguous()
        # the fp32 rollout computes Δsᵀ = W·hᵀ, [8, rows]: MKL's kernels run that GEMM (its long side
        # the rows) about twice as fast as h·Wᵀ's 7 columns, and 8 rows (one zero) fill their registers
        pad = -(-PRED_DIMS // 8) * 8 - PRED_DIMS
        t["wd_out_t"] = torch.cat([t["wd_out"], t["wd_out"].new_zeros(pad, t["wd_out"].shape[1])]).contiguous()
        t["bd_out_t"] = torch.cat([t["bd_out"], t["bd_out"].new_zeros(pad)])[:, None].contiguous()
        t["wv_out"] = (val[-1].weight[0] * model.r_std).contiguous()
        t["bv_out"] = (val[-1].bias[0] * model.r_std).reshape(())
        n = len(dyn) - 1
        t = {k: v.detach().to("cpu", torch.float32) for k, v in t.items()}
        net = cls(t, n)
        net.sp_cols = {k: v.detach().to("cpu", torch.float32) for k, v in sp_cols.items()}
        return net

    @torch.no_grad()
    def with_setpoint(
        self,
        setpoint: torch.Tensor,
        device: torch.device | str = "cpu",
        precision: str = "fp32",
        rows: int = 1024,
    ) -> PlanNet:
        """This snapshot with the setpoint folded into the first layer's bias, on ``device``.

        ``precision="bf16"`` (CPU only) lays the weights out for oneDNN, prepacked for
        chunks of ``rows`` rows (a hint: other row counts give the same results).
        """
        if precision not in PRECISIONS:
            raise ValueError(f"compute.precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
        if precision != self.precision:
            if self.precision != "fp32":
                raise ValueError(f"a {self.precision} snapshot cannot plan in {precision}: lower an fp32 one")
            return self.lowered(precision, rows, device).with_setpoint(setpoint, device, precision, rows)
        sp = torch.as_tensor(setpoint, dtype=torch.float32).cpu().reshape(2)
        t = dict(self.t)
        for name in ("d", "v"):
            extra = sp @ self.sp_cols[name]
            if precision == "fp32":
                t[f"b{name}0"] = self.t[f"b{name}0"] + extra
            else:
                t[f"b{name}0"] = (self.b0_32[name] + extra).to(torch.bfloat16)
        net = PlanNet({k: v.to(device) for k, v in t.items()}, self.n_hidden_layers, precision)
        net.rows = self.rows
        net.setpoint = sp.to(device)
        return net

    @torch.no_grad()
    def lowered(self, precision: str, rows: int = 1024, device: torch.device | str = "cpu") -> PlanNet:
        """This fp32 snapshot in ``precision``, its weights packed for chunks of ``rows`` (setpoint not folded).

        Packing costs milliseconds: the agent lowers in the training thread, after each update,
        so the control thread only folds in its setpoint.
        """
        if precision == "fp32":
            return self
        if precision not in PRECISIONS:
            raise ValueError(f"compute.precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
        if torch.device(device).type != "cpu":
            raise ValueError("compute.precision = bf16 plans on the CPU (oneDNN); use fp32 on a GPU")
        net = PlanNet(_onednn_layout(self.t, self.n_hidden_layers, max(1, int(rows))), self.n_hidden_layers, precision)
        net.rows = max(1, int(rows))
        net.sp_cols = self.sp_cols
        net.b0_32 = {name: self.t[f"b{name}0"] for name in ("d", "v")}
        return net

    @property
    def hidden(self) -> tuple[int, ...]:
        return tuple(self.t[f"bd{i}"].shape[0] for i in range(self.n_hidden_layers))


@functools.cache
def bf16_available() -> bool:
    """Whether the oneDNN bf16 linear kernels the rollout uses run on this torch *and* this CPU.

    Probed by running them once: oneDNN refuses to pack bf16 weights on a CPU without
    AVX-512 (BW/VL/DQ) or AVX-NE-CONVERT (an AMD Zen 1, say), and a flag check would
    have to track oneDNN's own list. They may still be slow where they run.
    """
    if not (torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")):
        return False
    try:
        w = torch.ops.mkldnn._reorder_linear_weight(torch.ones(4, 8, dtype=torch.bfloat16), 2)
        torch.ops.mkldnn._linear_pointwise(torch.ones(2, 8, dtype=torch.bfloat16), w,
                                           torch.zeros(4, dtype=torch.bfloat16), "relu", [], "")
    except RuntimeError:
        return False
    return True


def _onednn_layout(t: dict[str, torch.Tensor], n_layers: int, rows: int) -> dict[str, torch.Tensor]:
    """fp32 ``PlanNet`` tensors → bf16 [out, in] weights prepacked for oneDNN, bf16 biases.

    The value head's output bias stays an fp32 scalar (added once per plan), and its output
    weights are kept in fp32 too (``wv_out32``) for the first step, which centres the rest.
    """
    if not bf16_available():
        raise ValueError("compute.precision = bf16 needs oneDNN bf16 kernels, which this torch or this CPU lacks")
    bf = torch.bfloat16
    out: dict[str, torch.Tensor] = {}
    for name in ("d", "v"):
        for i in range(n_layers):
            w = t[f"w{name}{i}"].t().contiguous().to(bf)  # stored [in, out] for addmm
            out[f"w{name}{i}"] = torch.ops.mkldnn._reorder_linear_weight(w, rows)
            out[f"b{name}{i}"] = t[f"b{name}{i}"].to(bf)
    out["wd_out"] = t["wd_out"].to(bf)  # [7, h]
    out["bd_out"] = t["bd_out"].to(bf)
    out["wv_out"] = t["wv_out"].to(bf).reshape(1, -1)  # [1, h]
    out["wv_out32"] = t["wv_out"]
    out["bv_out"] = t["bv_out"]
    return out


class RolloutEngine:
    """Runs ``PlanNet`` rollouts on preallocated buffers, optionally split over worker threads.

    ``workers`` > 1 splits the K samples into that many blocks, each rolled
    out by its own thread with single-threaded kernels (the caller sets
    ``torch.set_num_threads(1)``): on a small CPU shared with a training
    thread this avoids OpenMP's fork/join barriers, which stall badly when
    one of their threads is descheduled. The samples are cut into chunks of
    ``chunk_rows`` rows (0: one chunk per worker) that the workers pull from a
    shared counter, so a worker that loses its core to another thread does
    not hold up the plan.
    """

    def __init__(
        self,
        device: torch.device | str = "cpu",
        workers: int = 1,
        chunk_rows: int = 0,
        fused: bool = True,
    ):
        self.device = torch.device(device)
        if workers < 1:
            raise ValueError(f"rollout workers must be >= 1, got {workers}")
        if self.device.type != "cpu":
            workers, chunk_rows = 1, 0  # one CUDA stream; splitting only adds launches
        self.workers = workers
        self.chunk_rows = chunk_rows
        # the fp32 CPU rollout in C where this machine builds it (rollout_kernels.py)
        self.kernels, self._kernels_why = (None, "not asked") if not fused else (
            rollout_kernels.load() if self.device.type == "cpu" else (None, "not on a CPU"))
        self._pool = None
        if workers > 1:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(workers - 1, thread_name_prefix="rollout")
        self._bufs: dict[int, dict[str, torch.Tensor]] = {}

    def kernel(self, precision: str = "fp32") -> str:
        """Which kernels a rollout in ``precision`` runs now: "onednn-bf16", "fused-avx2" / "fused-c", or "torch".

        The fused kernels are single-threaded: with torch's intra-op threads above one (a single
        planner worker on a multi-core machine), torch's ops run the rollout instead.
        """
        if precision == "bf16":
            return "onednn-bf16"
        if self.kernels is None or torch.get_num_threads() != 1:
            return "torch"
        return self.kernels.name

    def torch_ops_only(self) -> None:
        """Roll out on torch's ops even where the fused kernels run (to compare the two)."""
        self.kernels, self._kernels_why = None, "not asked"

    @property
    def kernel_why(self) -> str:
        """Why the fp32 rollout runs on torch's ops ("" when it runs the fused kernels)."""
        if self.kernels is None:
            return self._kernels_why
        n = torch.get_num_threads()
        return "" if n == 1 else f"torch runs {n} intra-op threads, the fused kernels one"

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def rows_for(self, k: int) -> int:
        """Rows per chunk a K-sample rollout is cut into (the bf16 weights are packed for it)."""
        n_workers = min(self.workers if self._pool is not None else 1, k)
        per_worker = -(-k // n_workers)
        return min(per_worker, self.chunk_rows) if self.chunk_rows > 0 else per_worker

    def _buffers(self, worker: int, rows: int, hidden: tuple[int, ...]) -> dict[str, torch.Tensor]:
        b = self._bufs.get(worker)
        if b is None or b["x"].shape[0] != rows or b["hidden"] != hidden:
            dev = self.device
            b = {"hidden": hidden, "x": torch.empty(rows, PRED_DIMS + ACT_DIM, device=dev)}
            b["x16"] = torch.empty(rows, PRED_DIMS + ACT_DIM, dtype=torch.bfloat16, device=dev)
            for name in ("d", "v"):
                for i, h in enumerate(hidden):
                    b[f"{name}{i}"] = torch.empty(rows, h, device=dev)
            b["dT"] = torch.empty(-(-PRED_DIMS // 8) * 8, rows, device=dev)
            b["s8"] = torch.zeros(rows, -(-PRED_DIMS // 8) * 8, device=dev)  # the fused rollout's scratch
            b["fa"] = torch.empty(rows * max(hidden), device=dev)
            b["fb"] = torch.empty(rows * max(hidden), device=dev)
            b["q"] = torch.empty(rows, device=dev)
            self._bufs[worker] = b
        return b

    def rollout(
        self,
        net: PlanNet,
        x0: torch.Tensor,
        u: torch.Tensor,
        state_dims: Sequence[int] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Score K action sequences from one start state.

        x0: [9] start observation (physical units). u: [K, H, 2] actions.
        Returns (score [K], states [K, H, len(state_dims)] holding s_1..s_H on those
        dims, or None when ``state_dims`` is None). The score is Σ_t Q(s_t, u_t); the
        dynamics step after the last value is skipped when no states are wanted.
        """
        k, horizon, _ = u.shape
        dev = self.device
        x0 = x0.to(dev)
        u_t = u.transpose(0, 1).contiguous()  # [H, K, 2]: each step reads a contiguous block
        score = torch.zeros(k, device=dev)
        states = None
        dims = None
        if state_dims is not None:
            dims = torch.as_tensor(list(state_dims), device=dev, dtype=torch.long)
            states = torch.empty(horizon, k, len(state_dims), device=dev)
        n_workers = min(self.workers if self._pool is not None else 1, k)
        rows = self.rows_for(k)
        chunks = [(c0, min(c0 + rows, k)) for c0 in range(0, k, rows)]
        # workers pull chunks from a shared counter: when the training thread takes a core
        # from one worker, the other rolls out more of the chunks instead of waiting for it
        counter = itertools.count()

        def work(worker: int) -> None:
            rollout_kernels.match_blas_threads()  # MKL in this thread as torch says (1 in split workers)
            with torch.inference_mode():
                buf = self._buffers(worker, rows, net.hidden)
                if net.precision == "bf16":
                    kernel = self._rollout_rows_bf16
                elif self.kernel() != "torch" and all(
                        x.dtype == torch.float32 for x in (u_t, net.t["wv0"], *(() if states is None else (states,)))):
                    kernel = functools.partial(self._rollout_rows_fused, self.kernels)
                else:
                    kernel = self._rollout_rows
                while (i := next(counter)) < len(chunks):
                    kernel(net, buf, x0, u_t, *chunks[i], score, states, dims)

        futures = [self._pool.submit(work, w) for w in range(1, n_workers)]
        try:
            work(0)
        finally:
            for f in futures:
                f.result()
        return score, (states.transpose(0, 1) if states is not None else None)

    @staticmethod
    def _start_rows(buf, x0, n):
        """Views of a worker's buffers for n rows: x = [s | u], s set to the start state, and Q."""
        x = buf["x"][:n]
        s = x[:, :PRED_DIMS]
        s.copy_(x0[:PRED_DIMS].expand(n, PRED_DIMS))
        return x, s, buf["q"][:n]

    @staticmethod
    def _rollout_rows(net, buf, x0, u_t, c0, c1, score, states, dims) -> None:
        t = net.t
        n = c1 - c0
        horizon = u_t.shape[0]
        x, s, q = RolloutEngine._start_rows(buf, x0, n)
        sc = score[c0:c1]
        n_layers = net.n_hidden_layers
        d_t = buf["dT"][:, :n]  # Δsᵀ, padded to 8 rows (see ``PlanNet.base``)
        b_dout = t["bd_out_t"].expand(-1, n)
        for step in range(horizon):
            x[:, PRED_DIMS:].copy_(u_t[step, c0:c1])
            # one net's layers after the other, each ReLU right after its GEMM: a layer reads the
            # activations the one before it has just written, while they are still in cache
            hv = x
            for i in range(n_layers):
                hv = torch.addmm(t[f"bv{i}"], hv, t[f"wv{i}"], out=buf[f"v{i}"][:n]).relu_()
            torch.mv(hv, t["wv_out"], out=q)
            sc.add_(q)
            if step == horizon - 1 and states is None:
                break
            hd = x
            for i in range(n_layers):
                hd = torch.addmm(t[f"bd{i}"], hd, t[f"wd{i}"], out=buf[f"d{i}"][:n]).relu_()
            torch.addmm(b_dout, t["wd_out_t"], hd.t(), out=d_t)
            s.add_(d_t[:PRED_DIMS].t())
            if states is not None:
                states[step, c0:c1] = s.index_select(1, dims)
        sc.add_(t["bv_out"] * horizon)

    @staticmethod
    def _rollout_rows_fused(kern, net, buf, x0, u_t, c0, c1, score, states, dims) -> None:
        # the whole chunk in one call of rollout_kernels.c (each net's first layer with its ReLU, the
        # 200² layers on torch's own sgemm, the heads with the ReLU before them and the state update)
        n = c1 - c0
        s = buf["s8"][:n]  # s padded to 8 columns: the dynamics head's zero row adds 0 to the eighth
        s[:, :PRED_DIMS].copy_(x0[:PRED_DIMS].expand(n, PRED_DIMS))
        sc = score[c0:c1]
        kern.rollout(net.t, net.n_hidden_layers, s, u_t[:, c0:c1], (buf["fa"], buf["fb"]), sc,
                     None if states is None else states[:, c0:c1], [] if dims is None else dims.tolist())
        sc.add_(net.t["bv_out"] * u_t.shape[0])

    @staticmethod
    def _rollout_rows_bf16(net, buf, x0, u_t, c0, c1, score, states, dims) -> None:
        # oneDNN linear layers, bias + ReLU fused, bf16 activations; s and the score stay fp32.
        # Q is large beside its spread over the samples (thousands of reward units, against
        # hundreds), and a bf16 Q would be rounded to its magnitude's 8 bits: the first step's
        # values come out in fp32, and their mean is a bias (added in oneDNN's fp32 accumulator)
        # that centres every later step's Q before it is rounded.
        lin = torch.ops.mkldnn._linear_pointwise
        t = net.t
        n = c1 - c0
        horizon = u_t.shape[0]
        s = buf["x"][:n, :PRED_DIMS]
        s.copy_(x0[:PRED_DIMS].expand(n, PRED_DIMS))
        x = buf["x16"][:n]
        sc = score[c0:c1]
        n_layers = net.n_hidden_layers
        for step in range(horizon):
            x[:, :PRED_DIMS].copy_(s)
            x[:, PRED_DIMS:].copy_(u_t[step, c0:c1])
            hv = x
            for i in range(n_layers):
                hv = lin(hv, t[f"wv{i}"], t[f"bv{i}"], "relu", [], "")
            if step == 0:
                q0 = torch.mv(hv.float(), t["wv_out32"])
                centre = q0.mean()
                shift = (-centre).to(torch.bfloat16).reshape(1)
                sc.add_(q0)
            else:
                sc.add_(lin(hv, t["wv_out"], shift, "none", [], "")[:, 0])
            if step == horizon - 1 and states is None:
                break
            hd = x
            for i in range(n_layers):
                hd = lin(hd, t[f"wd{i}"], t[f"bd{i}"], "relu", [], "")
            s.add_(lin(hd, t["wd_out"], t["bd_out"], "none", [], ""))
            if states is not None:
                states[step, c0:c1] = s.index_select(1, dims)
        # the shift as rounded to bf16 is what oneDNN subtracted on the later steps
        sc.add_(t["bv_out"] * horizon - shift.float() * (horizon - 1))
