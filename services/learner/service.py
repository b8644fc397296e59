"""The learner service: the agent on the bus, acting at the task's rate while it learns.

Two threads:

* the **control thread** (the main thread) wakes once per control period
  (``task.control_hz``, in sim time when the sim publishes its clock), builds
  the observation [x, y, ẋ, ẏ, φ, θ, ψ, X, Y] from the latest State and
  Setpoint, calls ``agent.act`` and publishes a Command. It never acts on a
  stale (older than ``learner_service.state_max_age_s``) or invalid state, nor
  without a fresh Schedule in train or eval: then it publishes nothing, and
  actuation's command watchdog holds the plate level. On the Schedule's burst
  steps (``random_tilt``) the action comes from the run's random-tilt actor
  instead of the agent. Consecutive acting steps
  make transitions (obs_t, a_t, r_{t+1}, obs_{t+1}); a hold breaks the chain.
* the **training thread** takes those transitions, calls ``agent.observe`` and
  ``agent.update`` (at most one ``update()`` per transition, and it never owes
  more than ``max_update_debt`` of them, so it cannot fall behind without
  bound), and writes checkpoints.

Concurrency choice: the model-based agents (mppi, maxdiff) plan through a
snapshot of the model's weights (``PlanNet``, rebuilt when the weights change),
so their ``act`` runs concurrently with ``update`` and the plan never waits for
a gradient step. ``observe``, ``update`` and checkpoints (which read the replay
buffer) are serialised by one agent lock on the training side; for the other
agents (sac, pd), whose ``act`` reads the very networks ``update`` changes,
``act`` takes that lock too, so a plan may wait for at most one ``update()``
call; the deadline misses in LearnerStats show what that costs.

A run is announced by the supervisor's Schedule (run id); the learner asks the
supervisor for that run's config (``{"op": "config"}`` on its queryable, with a
fresh Diffie-Hellman public that agrees the run key every Command of the run is
sealed with: ``shared.runkey``), builds the agent, and checkpoints it into
``<runs_dir>/<run_id>/learner/checkpoints/`` (``shared.rundir``'s one checkpoint scheme) every ``learner.checkpoint_every_steps``
transitions and on SIGTERM. ``--resume DIR`` loads the newest such checkpoint
(DIR: the run directory, its ``learner/``, or one checkpoint) and continues that run.

Nothing is lost on a crash: a learner that opens a run observes the training
transitions of the run's ``transitions.jsonl`` its checkpoint does not hold (all
of them when it has none), so one killed between checkpoints comes back with its
whole buffer; it keeps the commands it sent, with their observations, and answers
``{"op": "commands"}`` on ``softstewart/<rig>/learner/rpc`` so a supervisor that
was down while they went out records them as the steps they were; a checkpoint
the disk refuses holds it (no command, the plate level) with an alert until one
can be written.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.learner.random_tilt import RandomTilt
from shared import rundir, runkey
from shared import schemas as s
from shared.config import MODEL_BASED_ALGOS, Config, load_config, replace, to_toml
from shared.observation import observation, usable
from shared.reward import reward_from_obs

log = logging.getLogger("softstewart.learner")

# commands kept for a supervisor that missed them (it died): a minute at 60 Hz covers its restart
HELD_COMMANDS = 4096


class LearnerError(RuntimeError):
    """A problem the learner reports in one line (bad checkpoint, unknown run)."""


# -- pure parts -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Decision:
    """What the control thread does this period: act (with the observation) or hold (why)."""

    act: bool
    reason: str  # "act", or why it holds: no_schedule, not_running, no_setpoint, stale_state, invalid_state, ...
    obs: np.ndarray | None = None
    explore: bool = False
    alpha: float = 0.0
    random_tilt: bool = False  # a burst step: the random-tilt actor acts, not the agent


def decide(
    state: s.State | None,
    setpoint: s.Setpoint | None,
    schedule: s.Schedule | None,
    *,
    last_state_seq: int | None,
    run_id: str | None,
) -> Decision:
    """Whether to act on this state (pure). ``state``/``schedule`` are None when absent or stale."""
    if schedule is None:
        return Decision(False, "no_schedule")
    if schedule.phase not in ("train", "eval"):
        return Decision(False, "not_running")
    if run_id is None or schedule.run_id != run_id:
        return Decision(False, "no_agent")
    if setpoint is None:
        return Decision(False, "no_setpoint")
    if state is None:
        return Decision(False, "stale_state")
    if not usable(state):
        return Decision(False, "invalid_state")
    if last_state_seq is not None and state.seq == last_state_seq:
        # the same estimate twice: perception stalled for a whole period
        return Decision(False, "stale_state")
    training = schedule.phase == "train"
    return Decision(
        True,
        "act",
        observation(state, setpoint.xy_m),
        explore=training,
        alpha=float(schedule.alpha) if training else 0.0,
        random_tilt=training and schedule.random_tilt,
    )


class TransitionChain:
    """Consecutive acting steps → (obs_t, a_t, r_{t+1}, obs_{t+1}, capture_ns of obs_t); ``cut()`` on every hold."""

    def __init__(self, reward_cfg):
        self.reward_cfg = reward_cfg
        self._prev: tuple[np.ndarray, np.ndarray, bool, int] | None = None

    def step(self, obs: np.ndarray, action: np.ndarray, learn: bool, capture_ns: int = 0) -> tuple | None:
        out = None
        if self._prev is not None:
            pobs, pact, plearn, pcap = self._prev
            if plearn and learn:
                nxt = obs.copy()
                nxt[7:9] = pobs[7:9]  # the agent learns where the puck went under the setpoint it aimed at
                out = (pobs, pact, float(reward_from_obs(nxt, pact, self.reward_cfg)), nxt, pcap)
        self._prev = (obs, np.asarray(action, dtype=np.float64), learn, int(capture_ns))
        return out

    def cut(self) -> None:
        self._prev = None


def transitions_from_records(rows, after_capture_ns: int = -1) -> list[tuple]:
    """The training transitions of a run's ``transitions.jsonl`` rows (pure), in step order, as the
    learner's chain makes them: (obs, action, reward, next_obs, capture_ns) of every training step with
    a next observation whose state was captured after ``after_capture_ns`` (what a checkpoint holds).

    The supervisor records each step from the same State and setpoint the learner acted on, with the
    same reward, so a learner that lost its buffer (killed before a checkpoint) gets it back from them.
    """
    out: dict[int, tuple] = {}
    for r in rows:
        try:
            if r.get("phase") != "train" or r.get("reward") is None or r.get("next_obs") is None:
                continue
            cap = int(r.get("capture_ns", 0))
            if cap <= after_capture_ns:
                continue
            obs = np.asarray(r["obs"], dtype=np.float64)
            nxt = np.asarray(r["next_obs"], dtype=np.float64)
            act = np.asarray(r["action"], dtype=np.float64)
            rew = float(r["reward"])
        except (KeyError, TypeError, ValueError, AttributeError):
            continue  # a damaged row is not experience
        if obs.shape != (9,) or nxt.shape != (9,) or act.shape != (2,):
            continue
        if not (np.all(np.isfinite(obs)) and np.all(np.isfinite(nxt)) and np.all(np.isfinite(act))
                and math.isfinite(rew)):
            continue
        out[int(r.get("step", -1))] = (obs, act, rew, nxt, cap)
    return [out[k] for k in sorted(out)]


class LatencyStats:
    """Plan latency percentiles over a sliding window and a deadline-miss count."""

    def __init__(self, window: int = 1000):
        self.plan_ms: deque[float] = deque(maxlen=window)
        self.deadline_misses = 0
        self.skipped_periods = 0
        self.ticks = 0
        self.acted = 0
        self.holds: dict[str, int] = {}

    def add_plan(self, ms: float) -> None:
        self.plan_ms.append(ms)

    def percentiles(self) -> tuple[float, float]:
        if not self.plan_ms:
            return 0.0, 0.0
        a = np.asarray(self.plan_ms)
        return float(np.percentile(a, 50)), float(np.percentile(a, 99))


# -- checkpoints ------------------------------------------------------------------------------
def checkpoint_dir_for(cfg: Config, run_id: str) -> Path:
    """The learner's own directory of run ``run_id`` (its config.toml and checkpoints/)."""
    if cfg.learner_service.checkpoint_dir:
        return Path(cfg.learner_service.checkpoint_dir) / run_id
    return Path(cfg.supervisor.runs_dir) / run_id / rundir.LEARNER_DIR


def find_checkpoint(path: str | Path) -> rundir.Checkpoint:
    """The newest learner checkpoint at ``path`` (a run directory, its learner directory, or a checkpoint)."""
    ck = rundir.find_checkpoint(path)
    if ck is None:
        raise LearnerError(f"--resume {path}: no learner checkpoint there (expected {rundir.LEARNER_DIR}/"
                           f"{rundir.CHECKPOINTS}/ckpt-<step>/ with {rundir.AGENT_FILE} and {rundir.META_FILE})")
    try:
        opened = rundir.open_checkpoint(ck)
    except rundir.RunDirError as e:
        raise LearnerError(str(e)) from None
    if "run_id" not in opened.meta:
        raise LearnerError(f"--resume {path}: {ck} is not a learner checkpoint (no run id in it)")
    return opened


def _config_of(ckpt: rundir.Checkpoint) -> Path:
    """The run config a learner checkpoint was made with: in its learner directory (or, old layout, beside it)."""
    for d in (ckpt.dir, ckpt.dir.parent.parent):
        if (d / rundir.CONFIG).is_file():
            return d / rundir.CONFIG
    raise LearnerError(f"checkpoint {ckpt.dir}: no {rundir.CONFIG} in its learner directory")


# -- the service ------------------------------------------------------------------------------
class LearnerService:
    """Wires the agent to the bus. ``run()`` blocks until ``stop`` is set."""

    def __init__(
        self,
        cfg: Config,
        session,
        *,
        device: str | None = None,
        resume: str | Path | None = None,
        stop: threading.Event | None = None,
        make_agent=None,
    ):
        from shared.bus import Publisher, Subscriber
        from shared.clock import SimClock

        self.cfg = cfg
        self.session = session
        self.device = device
        self.stop = stop or threading.Event()
        self._make_agent = make_agent
        rig = cfg.bus.rig
        self.rig = rig
        self.clock = SimClock()
        self.sub_state = Subscriber(session, "state", rig)
        self.sub_setpoint = Subscriber(session, "setpoint", rig)
        self.sub_schedule = Subscriber(session, "schedule", rig)
        self.sub_clock = Subscriber(session, "clock", rig, on_msg=lambda m: self.clock.on_tick(m.sim_time_ns))
        self.pub_cmd = Publisher(session, "command", rig, clock=self.clock.now_ns)
        self.pub_stats = Publisher(session, "learner_stats", rig, clock=self.clock.now_ns)
        self.pub_alert = Publisher(session, "alert", rig)
        from shared.topics import QUERY_LEARNER, query_key

        self.queryable = session.declare_queryable(query_key(rig, QUERY_LEARNER))
        # every command this learner sent in its current run, with the observation it was computed from:
        # a supervisor that was down while they went out records them when it returns
        self.sent: deque[tuple[s.Command, list, str]] = deque(maxlen=HELD_COMMANDS)
        # who this learner is on the bus, for its whole life: actuation and the supervisor count a
        # command only from the identity that fetched the run's config
        self.identity = str(session.zid())
        self.stats = LatencyStats()
        self.agent = None
        self.run_cfg: Config | None = None
        self.run_id: str | None = None
        self.run_key: bytes | None = None  # agreed with the supervisor for run_id: every Command is sealed with it
        self.ckpt_dir: Path | None = None
        self.agent_lock = threading.Lock()
        self._snapshot = False
        self.transitions: queue.Queue = queue.Queue(maxsize=10_000)
        self.chain: TransitionChain | None = None
        self.updates = 0
        self.observed = 0
        self.last_losses: dict[str, float] = {}
        self.rewards: deque[float] = deque(maxlen=200)
        self.last_error = ""
        self._train_thread: threading.Thread | None = None
        self._train_stop = threading.Event()
        self._ckpt_lock = threading.Lock()
        self._last_ckpt_at = 0
        self._resume_ckpt = find_checkpoint(resume) if resume else None
        self._resume_meta = self._resume_ckpt.meta if self._resume_ckpt else None
        self._last_state_seq: int | None = None
        self._rephase = False
        self._ckpt_request = False
        self._stopped_saved = False
        self._retry_open_at = 0.0
        self._mode = "hold"
        self._schedule_step = 0
        self.tilt: RandomTilt | None = None
        self._tilt_lock = threading.Lock()
        self._last_capture_ns = -1  # the newest state whose transition the agent has observed
        self.disk_error = ""  # why the last checkpoint could not be written ("" when it was)
        self._ckpt_retry_at = 0.0
        self._guard = None  # a budget-sized run's DeadlineGuard

    # -- agent per run ------------------------------------------------------------------------
    def _fetch_run_config(self, run_id: str) -> tuple[Config, bytes | None]:
        """The run's config from the supervisor, and the run key agreed with it on the way (a fresh
        Diffie-Hellman each time; None from an older supervisor, which answers no ``dh``)."""
        from shared.bus import BusError, request
        from shared.topics import query_key

        pair = runkey.KeyPair()
        try:
            rep = request(
                self.session,
                query_key(self.rig),
                {"op": "config", "run_id": run_id, "learner": self.identity, "dh": pair.public},
            )
        except BusError as e:
            raise LearnerError(f"cannot get the config of run {run_id} from the supervisor: {e}") from None
        if not rep.get("ok"):
            raise LearnerError(f"supervisor: {rep.get('error', 'no config')}")
        if rep.get("run_id") != run_id or not rep.get("current"):
            # a Schedule naming a run the supervisor is not running (forged, or stale): keep what we have
            raise LearnerError(f"the supervisor is not running run {run_id}: its Schedule is ignored")
        key = None
        if rep.get("dh") is not None:
            try:
                key = runkey.derive(pair, rep["dh"], run_id, self.identity)
            except ValueError as e:
                raise LearnerError(f"the supervisor's run key offer is unusable: {e}") from None
        tmp = Path(self._ckpt_root(run_id)) / rundir.CONFIG
        tmp.parent.mkdir(parents=True, exist_ok=True)
        rundir.atomic_write(tmp, rep["toml"])
        return load_config(path=tmp), key

    def _ckpt_root(self, run_id: str) -> Path:
        return checkpoint_dir_for(self.cfg, run_id)

    def _local_overrides(self, cfg: Config) -> Config:
        """This host's choices win over the run's: where the bus is, which device, where checkpoints go."""
        over: dict[str, Any] = {
            "bus.rig": self.cfg.bus.rig,
            "bus.connect": list(self.cfg.bus.connect),
            "learner_service.checkpoint_dir": self.cfg.learner_service.checkpoint_dir,
            "supervisor.runs_dir": self.cfg.supervisor.runs_dir,
        }
        if self.device:
            over["compute.device"] = self.device
        return replace(cfg, **over)

    def _build_agent(self, cfg: Config):
        if cfg.compute.threads == 0 and not cfg.compute.device.startswith("cuda"):
            # two compute threads (planning, training) share the cores: torch's default of one
            # intra-op thread per core each oversubscribes them, and its spinning workers then make
            # a plan several times slower on a busy host (measured: 8x at 256 samples on 2 cores)
            import torch

            torch.set_num_threads(max(1, (os.cpu_count() or 2) // 2))
        if self._make_agent is not None:
            return self._make_agent(cfg)
        from services.learner.factory import make_agent

        return make_agent(cfg)

    def _size_samples(self, agent, cfg: Config) -> None:
        """``learner.samples = 0``: K is the largest that holds the period with training running here."""
        if cfg.learner.samples != 0 or not hasattr(agent, "set_samples"):
            return
        from services.learner.budget import size_samples

        found = size_samples(cfg.learner, cfg.compute, agent.precision, cfg.task.control_hz)
        agent.set_samples(found["samples"])
        log.info("K sized to the %g Hz period: %d samples in %s (%s)", cfg.task.control_hz, found["samples"],
                 agent.precision, ", ".join(f"{t['samples']}:{t['plan_p99_ms']:.0f}ms" for t in found["tried"]))

    def _open_run(self, run_id: str) -> None:
        """Make (or load) the agent of run ``run_id``.

        The run's config is fetched (and the supervisor confirms the run is its current one) before
        the agent in hand is closed: a Schedule for a run that cannot be fetched changes nothing.
        """
        meta, ckpt = self._resume_meta, self._resume_ckpt
        # raises LearnerError (the current agent is kept); also makes this learner the run's, to the
        # supervisor, when it resumes from a checkpoint
        fetched, key = self._fetch_run_config(run_id)
        self._close_run()
        auto = False
        if meta is None:
            # a run being continued (its supervisor or `up` restarted) goes on from its own learner's
            # checkpoint, as with --resume: a restart must not start the agent from nothing
            own = self._own_checkpoint(run_id)
            if own is not None:
                meta, ckpt, auto = own.meta, own, True
                log.info("run %s has a learner checkpoint: continuing from %s", run_id, own.dir)
        agent = None
        if meta is not None and meta.get("run_id") == run_id:
            cfg_path = _config_of(ckpt)
            cfg = self._local_overrides(load_config(path=cfg_path))
            agent = self._build_agent(cfg)
            try:
                agent.load(ckpt.agent_path)
            except (ValueError, KeyError, RuntimeError, OSError) as e:
                if not auto:
                    raise LearnerError(f"cannot load checkpoint {ckpt.dir}: {e}") from None
                log.warning("cannot load checkpoint %s (%s): starting afresh", ckpt.dir, e)
                agent = None
        if agent is not None:
            self.observed = int(meta.get("observed", 0))
            self.updates = int(meta.get("updates", 0))
            tilt = RandomTilt.for_seed(cfg.learner.seed)
            if meta.get("random_tilt") is not None:
                tilt.load_state_dict(meta["random_tilt"])
            # the transitions after the checkpoint come back from the records (an older checkpoint does
            # not say where it ended, so it takes none: a duplicate is worse than a gap)
            self._last_capture_ns = int(meta["last_capture_ns"]) if "last_capture_ns" in meta else None
            self.ckpt_dir = cfg_path.parent  # the learner directory: new checkpoints go beside the old
            self._resume_meta = None  # used once
            log.info("resumed run %s from %s (%d transitions)", run_id, ckpt.dir, self.observed)
        else:
            if meta is not None and not auto:
                log.warning("--resume checkpoint is for run %s, not %s: starting fresh", meta.get("run_id"), run_id)
            cfg = self._local_overrides(fetched)
            self.ckpt_dir = self._ckpt_root(run_id)
            earlier = [n for n in (rundir.CHECKPOINTS, rundir.AGENT_FILE, "learner.json") if (self.ckpt_dir / n).exists()]
            if earlier:
                # a fresh agent must not overwrite what an earlier learner of this run learned
                keep = self.ckpt_dir / f"prev-{int(time.time())}"
                keep.mkdir(parents=True, exist_ok=True)
                for n in earlier:
                    (self.ckpt_dir / n).replace(keep / n)
                log.warning("run %s already had a learner checkpoint it cannot continue from; moved it to %s",
                            run_id, keep)
            agent = self._build_agent(cfg)
            self._size_samples(agent, cfg)
            self.observed = 0
            self.updates = 0
            tilt = RandomTilt.for_seed(cfg.learner.seed)
            self._last_capture_ns = -1
        if self._last_capture_ns is not None:
            self._rebuild_from_records(agent, run_id)
        else:
            self._last_capture_ns = -1
        self.ckpt_dir.mkdir(parents=True, exist_ok=True)
        rundir.atomic_write(self.ckpt_dir / rundir.CONFIG, to_toml(cfg))
        self.agent = agent
        with self._tilt_lock:
            self.tilt = tilt
        self.run_cfg = cfg
        self.run_id = run_id
        self.run_key = key
        self._snapshot = getattr(agent, "name", "") in MODEL_BASED_ALGOS  # they plan through a weight snapshot
        if self._snapshot and cfg.learner.samples == 0:
            from services.learner.budget import SERVICE_HEADROOM, DeadlineGuard

            # the K sized at start is as far as it grows back; a cut aims at the plan time K was sized for
            self._guard = DeadlineGuard(ceiling=agent.samples, target_ms=SERVICE_HEADROOM * 1e3 / cfg.task.control_hz)
        else:
            self._guard = None
        self.chain = TransitionChain(cfg.reward)
        self.sent.clear()
        # what lives now (torch's modules, the agent, its rebuilt buffer) lives as long as the run: out of the
        # collector's sight, so that a full collection mid-run (it scans all of them) cannot stall plans for
        # several periods
        gc.collect()
        gc.freeze()
        self.stats = LatencyStats()  # building the agent is not a missed deadline
        self._stopped_saved = False
        self._rephase = True
        self._last_ckpt_at = self.observed
        self._train_stop.clear()
        self._train_thread = threading.Thread(target=self._train_loop, name="learner-train", daemon=True)
        self._train_thread.start()
        log.info("run %s: agent %s on %s (plans: %s; updates: %s)", run_id, agent.name, cfg.compute.device,
                 getattr(agent, "precision_choice", "no planner"), getattr(agent, "update_choice", "-"))

    def _own_checkpoint(self, run_id: str) -> rundir.Checkpoint | None:
        """The newest readable checkpoint of run ``run_id`` in this learner's directory for it, if any."""
        try:
            ck = find_checkpoint(self._ckpt_root(run_id))
            _config_of(ck)
        except LearnerError:
            return None
        return ck if ck.meta.get("run_id") == run_id else None

    def _rebuild_from_records(self, agent, run_id: str) -> int:
        """Observe the run's recorded training transitions the agent does not hold yet (its checkpoint's end
        onwards; all of them without a checkpoint): a learner killed between checkpoints loses no experience."""
        path = Path(self.cfg.supervisor.runs_dir) / run_id / rundir.TRANSITIONS
        if not path.is_file():
            return 0
        n = 0
        for obs, act, r, nxt, cap in transitions_from_records(rundir.read_jsonl(path), self._last_capture_ns):
            try:
                agent.observe(obs, act, r, nxt)
            except ValueError:
                continue
            n += 1
            self.observed += 1
            self.rewards.append(r)
            self._last_capture_ns = max(self._last_capture_ns, cap)
        if n:
            log.info("run %s: %d transitions rebuilt from its records (%s)", run_id, n, path)
        return n

    def _close_run(self) -> None:
        if self._train_thread is not None:
            self._train_stop.set()
            self._train_thread.join(timeout=30)
            self._train_thread = None
        if self.agent is not None:
            self._drain()
            try:
                self.checkpoint()
            except OSError as e:
                log.error("run %s: the last checkpoint could not be written (%s); the next learner rebuilds "
                          "from the last one and the run's records", self.run_id, e)
        self.agent = None
        self.run_id = None
        self.run_key = None

    # -- training thread ----------------------------------------------------------------------
    def _drain(self) -> int:
        n = 0
        while True:
            try:
                item = self.transitions.get_nowait()
            except queue.Empty:
                return n
            self._observe(*item)
            n += 1

    def _observe(self, obs, act, r, nxt, capture_ns: int = 0) -> None:
        try:
            with self.agent_lock:
                self.agent.observe(obs, act, r, nxt)
        except ValueError as e:  # a non-finite value: dropped, never learned from
            self.last_error = f"observe: {e}"
            return
        self.observed += 1
        self.rewards.append(r)
        self._last_capture_ns = max(self._last_capture_ns, int(capture_ns))

    def _train_loop(self) -> None:
        from services.learner.rollout_kernels import match_blas_threads

        match_blas_threads()  # MKL in this thread with torch's thread count, not one per core
        debt = 0
        every = self.run_cfg.learner.checkpoint_every_steps
        cap = self.cfg.learner_service.max_update_debt
        while not self._train_stop.is_set():
            try:
                item = self.transitions.get(timeout=0.1)
            except queue.Empty:
                item = None
            if item is not None:
                self._observe(*item)
                debt = min(debt + 1 + self._drain(), cap)
            sched = self.sub_schedule.latest()
            if debt > 0 and sched is not None and sched.learning and sched.phase == "train":
                try:
                    with self.agent_lock:
                        losses = self.agent.update()
                except Exception as e:  # a learning bug must not stop control; it is reported
                    self.last_error = f"update: {e!r}"
                    log.exception("update failed")
                    losses = {}
                debt -= 1
                if losses:
                    self.updates += 1
                    self.last_losses = {k: float(v) for k, v in losses.items()}
            due = self.observed - self._last_ckpt_at >= every or self._ckpt_request
            if due and time.monotonic() >= self._ckpt_retry_at:
                self._ckpt_request = False
                self._try_checkpoint()

    def _try_checkpoint(self) -> None:
        """A checkpoint the disk refuses holds the learner (no command: the run makes no step it could lose,
        the plate is held level) with an alert, and is tried again every few seconds until it is written."""
        try:
            self.checkpoint()
        except OSError as e:
            if not rundir.is_disk_error(e):
                raise
            msg = (f"run {self.run_id}: the learner's checkpoint cannot be written to {self.ckpt_dir} "
                   f"({e.strerror or e}); it holds the plate level until there is space again")
            if msg != self.disk_error:
                log.error("%s", msg)
                self.pub_alert.put(s.Alert(source="learner", level="error", message=msg))
            self.disk_error = msg
            self._ckpt_retry_at = time.monotonic() + 2.0
            self._ckpt_request = True
            return
        if self.disk_error:
            self.disk_error = ""
            msg = f"run {self.run_id}: the learner's checkpoints are written again; it acts again"
            log.info("%s", msg)
            self.pub_alert.put(s.Alert(source="learner", level="info", message=msg))

    def checkpoint(self) -> Path | None:
        """Agent + metadata as one checkpoint ``ckpt-<transitions observed>`` of the learner directory."""
        if self.agent is None or self.ckpt_dir is None:
            return None
        with self._ckpt_lock, self.agent_lock:
            with self._tilt_lock:
                tilt = self.tilt.state_dict() if self.tilt is not None else None
            meta = {
                "run_id": self.run_id,
                "algo": self.agent.name,
                "observed": self.observed,
                "updates": self.updates,
                "schedule_step": self._schedule_step,
                "random_tilt": tilt,
                "last_capture_ns": self._last_capture_ns,
                "saved_unix_s": time.time(),
            }
            path = rundir.save_checkpoint(self.ckpt_dir, self.observed, self.agent.save, meta)
            self._last_ckpt_at = self.observed
        return path

    # -- control thread -----------------------------------------------------------------------
    def _period_ns(self) -> int:
        hz = (self.run_cfg or self.cfg).task.control_hz
        return int(round(1e9 / hz))

    def _publish_stats(self) -> None:
        p50, p99 = self.stats.percentiles()
        r = float(np.mean(self.rewards)) if self.rewards else 0.0
        self.pub_stats.put(
            s.LearnerStats(
                step=self._schedule_step,
                mode=self._mode,
                plan_ms_p50=p50,
                plan_ms_p99=p99,
                deadline_misses=self.stats.deadline_misses + self.stats.skipped_periods,
                updates=self.updates,
                reward=r if math.isfinite(r) else 0.0,
                losses=dict(self.last_losses),
                run_id=self.run_id or "",
                sender=self.identity,
                precision=str(getattr(self.agent, "precision", "")),
                samples=int(getattr(self.agent, "samples", 0) or 0),
            )
        )

    def _tick(self, deadline_ns: int) -> None:
        lsc = self.cfg.learner_service
        sched = self.sub_schedule.latest(max_age_s=lsc.schedule_max_age_s)
        if sched is not None:
            self._schedule_step = sched.step
            if sched.phase == "stopped" and sched.run_id == self.run_id and self.agent is not None:
                if not self._stopped_saved:
                    self._ckpt_request = True  # the run is over: its final checkpoint
                    self._stopped_saved = True
            if (
                sched.phase in ("train", "eval", "paused")
                and sched.run_id
                and sched.run_id != self.run_id
                and time.monotonic() >= self._retry_open_at
            ):
                try:
                    self._open_run(sched.run_id)
                except (LearnerError, ValueError, OSError) as e:  # bad config, no CUDA, unreadable checkpoint
                    self._fail_once(f"run {sched.run_id}: {e}")
                    self._retry_open_at = time.monotonic() + 5.0  # not every period
                    return
        state = self.sub_state.latest(max_age_s=lsc.state_max_age_s)
        d = decide(state, self.sub_setpoint.latest(), sched, last_state_seq=self._last_state_seq, run_id=self.run_id)
        if d.act and self.disk_error:
            d = Decision(False, "disk_full")
        self.stats.ticks += 1
        if not d.act:
            self.stats.holds[d.reason] = self.stats.holds.get(d.reason, 0) + 1
            self._mode = "hold"
            if self.chain is not None:
                self.chain.cut()
            return
        t0 = time.perf_counter()
        try:
            if d.random_tilt:
                with self._tilt_lock:
                    a = self.tilt.act(sched.step)
            elif self._snapshot:
                a = self.agent.act(d.obs, explore=d.explore, alpha=d.alpha)
            else:
                with self.agent_lock:
                    a = self.agent.act(d.obs, explore=d.explore, alpha=d.alpha)
            a = np.clip(np.asarray(a, dtype=np.float64).reshape(2), -1.0, 1.0)
            if not np.all(np.isfinite(a)):
                raise ValueError(f"non-finite action {a}")
        except ValueError as e:
            self._fail_once(f"act: {e}")
            self.chain.cut()
            return
        plan_ms = None if d.random_tilt else (time.perf_counter() - t0) * 1e3
        if plan_ms is not None:  # the latency figures are the planner's
            self.stats.add_plan(plan_ms)
        key = self.run_key
        cmd = self.pub_cmd.put(
            s.Command(
                action=(float(a[0]), float(a[1])),
                source="learner",
                state_seq=state.seq,
                state_capture_ns=state.capture_stamp_ns,
                run_id=self.run_id or "",
                sender=self.identity,
                obs=tuple(float(v) for v in d.obs),
            ),
            seal=None if key is None else (lambda c: runkey.seal(key, c)),
        )
        self.sent.append((cmd, d.obs.tolist(), sched.phase))
        missed = self.clock.now_ns() > deadline_ns
        if missed:
            self.stats.deadline_misses += 1
        if self._guard is not None:
            k = self._guard.tick(missed, self.agent.samples, plan_ms)
            if k is not None:
                grew = k > self.agent.samples
                self.agent.set_samples(k)
                if grew:
                    log.info("deadlines held for %d steps: planning with K = %d again", self._guard.quiet_ticks, k)
                else:
                    log.warning("deadline misses rose: planning with K = %d from now on", k)
        self.stats.acted += 1
        self._last_state_seq = state.seq
        self._mode = "train" if d.explore else "eval"
        tr = self.chain.step(d.obs, a, learn=sched.learning and sched.phase == "train",
                             capture_ns=state.capture_stamp_ns)
        if tr is not None:
            try:
                self.transitions.put_nowait(tr)
            except queue.Full:
                self.last_error = "training thread is behind: transition dropped"

    def answer_queries(self) -> None:
        """``{"op": "commands", "run_id", "after_stamp_ns"}``: the commands sent for that run after that stamp
        (oldest first: each its wire form as JSON, the observation it was computed from and its phase),
        for a supervisor that missed them."""
        from shared.bus import answer_requests

        answer_requests(self.queryable, self._commands_after, log, refused=(ValueError, TypeError))

    def _commands_after(self, req: dict) -> dict:
        import msgspec

        if req.get("op") != "commands":
            raise ValueError("the learner answers only {\"op\": \"commands\", \"run_id\", \"after_stamp_ns\"}")
        run_id, after = str(req.get("run_id", "")), int(req.get("after_stamp_ns", 0))
        held = [{"command": msgspec.to_builtins(c), "obs": obs, "phase": phase}
                for c, obs, phase in list(self.sent) if c.run_id == run_id and c.stamp_ns > after]
        return {"run_id": run_id, "sender": self.identity, "commands": held,
                "complete": len(self.sent) < (self.sent.maxlen or 0) or
                (bool(self.sent) and self.sent[0][0].stamp_ns <= after)}

    def _fail_once(self, msg: str) -> None:
        if msg != self.last_error:
            log.error("%s", msg)
            self.pub_alert.put(s.Alert(source="learner", level="error", message=msg))
        self.last_error = msg

    def run(self) -> None:
        """The control loop: one tick per control period of the (sim or wall) clock."""
        next_stats = time.monotonic()
        period = self._period_ns()
        next_t = self.clock.now_ns() + period
        try:
            while not self.stop.is_set():
                reached = self.clock.sleep_until(next_t, max_wall_s=0.25)
                if self.stop.is_set():
                    break
                now = self.clock.now_ns()
                if now < next_t - 5 * period:  # the clock jumped back (wall → sim, or a restarted sim)
                    next_t = now + period
                    continue
                if reached:
                    late = now - next_t
                    if late >= period:  # whole periods slipped by (an overloaded host): count them, re-phase
                        self.stats.skipped_periods += int(late // period)
                        next_t = now
                    self._tick(next_t + period)
                    period = self._period_ns()
                    next_t += period
                    if self._rephase:  # a run was opened in that tick (seconds): start its clock afresh
                        self._rephase = False
                        next_t = self.clock.now_ns() + period
                self.answer_queries()
                if time.monotonic() >= next_stats:
                    self._publish_stats()
                    next_stats = time.monotonic() + self.cfg.learner_service.stats_period_s
        finally:
            self._close_run()

    def close(self) -> None:
        for x in (self.sub_state, self.sub_setpoint, self.sub_schedule, self.sub_clock, self.pub_cmd, self.pub_stats,
                  self.pub_alert):
            x.close()
        try:
            self.queryable.undeclare()
        except Exception:
            pass
