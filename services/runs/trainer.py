"""The in-process single-shot run: simulated rig + agent + the supervisor's schedules, one process.

One continuous, reset-free episode, as on hardware: the env is reset once at
the very start, then only the setpoint moves (Algorithm 1's curriculum for the
arbitrary task), a scheduled fault may be injected mid-run, the schedule's
bursts hand the plate to the random-tilt actor for a few steps, and at the end
the evaluation protocol runs with learning off (no ``observe``/``update``,
``explore=False``, no entropy bonus). The puck is put down by hand only where
the evaluation protocol says so (``env.release``), each time on a level plate:
a zero command for ``evaluation.LEVEL_S`` first, as the paper starts its
evaluations "with no initial tilt".

The env is the sim's contract (``SoftStewartEnv``): ``step`` returns the
ground truth in ``info["puck_xy_m"]``, ``release`` the observation from the
release point.

Its run directory (``shared.rundir``: config.toml, metrics.jsonl,
checkpoints/, eval.json, eval_traj.npz, summary.json) is written so that a
crash or Ctrl-C at any moment leaves at least one complete checkpoint.
``resume`` continues from the newest complete checkpoint: agent (networks,
optimiser, replay buffer), schedule position, env state (pickled; the sim's RNG
included) and the metrics log (cut back to the checkpoint, so no step is
logged twice).

A disk that refuses a write (full, over quota, failing: ``rundir.is_disk_error``)
pauses the run, as the bus run pauses: the step whose row or checkpoint could
not be written waits, a message on the progress stream says what and why, the
write is tried again every ``disk_retry_s`` and the run continues when it
succeeds, nothing lost or written twice (``JsonlWriter`` cuts a refused line
back off). Ctrl-C meanwhile stops it with the last complete checkpoint kept.
A fresh run on a full disk is refused at once.
"""

from __future__ import annotations

import math
import pickle
import signal
import sys
import time
from collections import deque
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from services.learner.random_tilt import RandomTilt
from services.supervisor import evaluation
from services.supervisor.schedules import RunSchedule
from shared import rundir
from shared.config import Config, to_toml
from shared.rundir import atomic_write, checkpoint_dirs, latest_checkpoint


class TrainError(Exception):
    """A problem the user can act on (bad input, incompatible resume, diverged sim): one line, exit 2."""


class Interrupted(Exception):
    """Ctrl-C / SIGTERM: the run stopped cleanly after writing a checkpoint."""


DISK_RETRY_S = 5.0  # a paused run's writes are tried again this often: space freed by hand comes back in seconds


# -- run directory ------------------------------------------------------------------------------


def read_run_config(run_dir: Path) -> Config:
    """The config a run was started with (its config.toml)."""
    from shared.config import ConfigError, load_config

    path = Path(run_dir) / rundir.CONFIG
    if not path.is_file():
        raise TrainError(f"{run_dir} is not a run directory (no config.toml)")
    try:
        return load_config(path=path)
    except ConfigError as e:
        raise TrainError(f"{run_dir}: its config.toml does not load: {e}") from None


# -- the trainer --------------------------------------------------------------------------------


def _default_env(cfg: Config):
    from services.sim import SoftStewartEnv

    return SoftStewartEnv(cfg, seed=cfg.sim.seed)


def _default_agent(cfg: Config):
    from services.learner.factory import make_agent

    agent = make_agent(cfg)
    if cfg.learner.samples == 0 and hasattr(agent, "set_samples"):
        # a budget-sized K: the largest that would hold the task's period here, as the service sizes it
        from services.learner.budget import size_samples

        agent.set_samples(size_samples(cfg.learner, cfg.compute, agent.precision, cfg.task.control_hz)["samples"])
    return agent


def _puck_xy(info: dict) -> tuple[float, float]:
    """The ground-truth puck position the env reports with every step and reset."""
    v = info["puck_xy_m"]
    return float(v[0]), float(v[1])


def _check_obs(obs: Any, where: str) -> np.ndarray:
    o = np.asarray(obs, dtype=np.float64)
    if o.shape != (9,):
        raise TrainError(f"{where}: the env returned an observation of shape {o.shape}, expected (9,)")
    bad = np.flatnonzero(~np.isfinite(o))
    if bad.size:
        names = ["x", "y", "vx", "vy", "roll", "pitch", "yaw", "X", "Y"]
        raise TrainError(
            f"{where}: the observation holds NaN/inf in {', '.join(names[i] for i in bad)}; "
            "the run stops (its last checkpoint is kept)"
        )
    return o


class _Progress:
    """A one-line progress report on stderr (a \\r line on a terminal, sparse lines otherwise)."""

    def __init__(self, stream: TextIO | None, total: int, label: str, metric: str = "reward"):
        self.stream = stream
        self.metric = metric
        self.total = total
        self.label = label
        self.tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self.last = -math.inf
        self.start_step: int | None = None

    def __call__(self, step: int, reward_avg: float, force: bool = False) -> None:
        if self.stream is None:
            return
        now = time.perf_counter()
        if self.start_step is None:
            self.start_step = step
        period = 0.25 if self.tty else 10.0
        if not force and now - self.last < period:
            return
        self.last = now
        done = step - self.start_step
        rate = done / max(now - self.t0, 1e-9)
        eta = (self.total - step) / rate if rate > 0 else math.inf
        eta_s = f"{eta / 60:.1f} min" if math.isfinite(eta) else "?"
        line = (
            f"{self.label} {step}/{self.total} ({100 * step / max(self.total, 1):.0f}%)  "
            f"{self.metric} {reward_avg:9.2f}  {rate:6.1f} steps/s  eta {eta_s}"
        )
        if self.tty:
            self.stream.write("\r" + line + "\x1b[K")
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.stream is not None and self.tty:
            self.stream.write("\n")
            self.stream.flush()


class _StopFlag:
    """Turns the first SIGINT/SIGTERM into a flag checked between steps; a second one interrupts at once."""

    def __init__(self) -> None:
        self.set = False
        self._old: dict[int, Any] = {}

    def _handler(self, signum, frame):  # noqa: ARG002
        if self.set:
            raise KeyboardInterrupt
        self.set = True

    def __enter__(self):
        import threading

        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._old[s] = signal.signal(s, self._handler)
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        return False


class Trainer:
    """One single-shot run in one process. ``run()`` trains (or resumes), evaluates, returns the summary."""

    def __init__(
        self,
        cfg: Config,
        run_dir: str | Path,
        *,
        resume: bool = False,
        eval_steps: int | None = None,
        progress: TextIO | None = sys.stderr,
        env_factory: Callable[[Config], Any] = _default_env,
        agent_factory: Callable[[Config], Any] = _default_agent,
        disk_retry_s: float = DISK_RETRY_S,
    ):
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.resume = resume
        self.eval_steps = eval_steps
        self.progress_stream = progress
        self.env_factory = env_factory
        self.agent_factory = agent_factory
        self.schedule = RunSchedule(cfg)
        self.tilt = RandomTilt.for_seed(cfg.learner.seed)
        # fail before any training if the evaluation cannot be planned
        self.eval_plan = evaluation.plan(cfg, eval_steps)
        self.step = 0
        self.plan_ms: list[float] = []
        self.train_wall_s = 0.0
        self.fault_injected = False
        self.resumed_from: int | None = None
        self.env: Any = None
        self.agent: Any = None
        self.obs: np.ndarray | None = None
        self.puck_xy: tuple[float, float] = (0.0, 0.0)
        self.setpoint: tuple[float, float] = (0.0, 0.0)
        self._metrics: rundir.JsonlWriter | None = None
        self._metrics_bytes = 0
        self.disk_retry_s = disk_retry_s
        self.disk_pauses = 0  # times the run waited for the disk
        self.disk_wait_s = 0.0  # and for how long in all

    # -- a disk that refuses writes -----------------------------------------------------------
    def _say(self, text: str) -> None:
        if self.progress_stream is not None:
            self.progress_stream.write(("\n" if getattr(self.progress_stream, "isatty", lambda: False)() else "")
                                       + text + "\n")
            self.progress_stream.flush()

    def _written(self, what: str, write: Callable[[], Any], stop: _StopFlag | None = None) -> Any:
        """``write()``, waited for while the disk refuses it (the run pauses); any other error raises."""
        t_pause = None
        while True:
            try:
                out = write()
            except OSError as e:
                if not rundir.is_disk_error(e):
                    raise
                if t_pause is None:
                    t_pause = time.monotonic()
                    self.disk_pauses += 1
                    self._say(
                        f"[train] paused at step {self.step}: {what} cannot be written ({e.strerror or e}"
                        f"{': ' + str(e.filename) if e.filename else ''}); the run continues when there is "
                        f"space (tried again every {self.disk_retry_s:g} s; Ctrl-C stops it, keeping the last "
                        "complete checkpoint)"
                    )
                if stop is not None and stop.set:
                    raise Interrupted(
                        f"interrupted at step {self.step} while the disk was full; the last complete checkpoint "
                        "is kept, --resume continues from it"
                    ) from None
                time.sleep(self.disk_retry_s)
                continue
            if t_pause is not None:
                waited = time.monotonic() - t_pause
                self.disk_wait_s += waited
                self._say(f"[train] space again after {waited:.1f} s: {what} written, the run continues")
            return out

    # -- set-up -----------------------------------------------------------------------------
    def _start_fresh(self) -> None:
        # build first: a bad device or sim setting must not leave a half-made run directory behind
        self.env = self.env_factory(self.cfg)
        self.agent = self.agent_factory(self.cfg)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        try:
            atomic_write(self.run_dir / rundir.CONFIG, to_toml(self.cfg))
            atomic_write(self.run_dir / rundir.METRICS, b"")
        except OSError as e:
            if not rundir.is_disk_error(e):
                raise
            raise TrainError(f"{self.run_dir}: the run cannot start, its files cannot be written "
                             f"({e.strerror or e}); free some space and start it again") from None
        self._metrics_bytes = 0
        obs, info = self.env.reset(seed=self.cfg.sim.seed)
        self.obs = _check_obs(obs, "reset")
        self.puck_xy = _puck_xy(info)

    def _load(self) -> None:
        ck = latest_checkpoint(self.run_dir)
        if ck is None:
            raise TrainError(f"{self.run_dir} has no complete checkpoint to resume from")
        try:
            opened = rundir.open_checkpoint(ck)
            st = {**opened.state(), **opened.meta}
        except rundir.RunDirError as e:
            raise TrainError(str(e)) from None
        if st.get("format") not in (1, rundir.CHECKPOINT_FORMAT) or "metrics_bytes" not in st:
            raise TrainError(f"checkpoint {ck} is not a checkpoint of `softstewart train` (format "
                             f"{st.get('format')!r}; this trainer reads 1 and {rundir.CHECKPOINT_FORMAT})")
        if st["algo"] != self.cfg.learner.algo or st["task"] != self.cfg.task.name:
            raise TrainError(
                f"checkpoint {ck} is a {st['algo']}/{st['task']} run, not {self.cfg.learner.algo}/{self.cfg.task.name}"
            )
        if self.cfg.task.train_steps < st["step"]:
            raise TrainError(
                f"{self.run_dir} has already trained {st['step']} steps; --steps must be at least that"
            )
        self.agent = self.agent_factory(self.cfg)
        try:
            self.agent.load(opened.agent_path)
        except (ValueError, KeyError, RuntimeError) as e:
            raise TrainError(f"checkpoint {ck}: the agent does not load: {e}") from None
        self.env = None
        if st.get("env") is not None:
            try:
                self.env = pickle.loads(st["env"])
            except Exception:
                self.env = None
        if self.env is None:
            # the env could not be saved: a fresh one with the puck put down where it was
            self.env = self.env_factory(self.cfg)
            self.env.reset(seed=self.cfg.sim.seed + st["step"])
            if st["fault_injected"]:
                self.env.inject(self.cfg.supervisor.fault_kind)
            self.env.release(*st["puck_xy"])
            self.env.set_setpoint(*st["setpoint"])
        self.step = st["step"]
        self.obs = np.asarray(st["obs"], dtype=np.float64)
        self.puck_xy = tuple(st["puck_xy"])
        self.setpoint = tuple(st["setpoint"])
        self.plan_ms = list(st["plan_ms"])
        self.train_wall_s = st["train_wall_s"]
        self.fault_injected = st["fault_injected"]
        if st.get("random_tilt") is not None:
            self.tilt.load_state_dict(st["random_tilt"])
        self.resumed_from = self.step
        if "np_random" in st and st["np_random"] is not None:
            np.random.set_state(st["np_random"])
        if st.get("torch_rng") is not None:
            import torch

            torch.set_rng_state(st["torch_rng"])
        # the log continues exactly where the checkpoint left it (cut when the writer opens it)
        self._metrics_bytes = int(st["metrics_bytes"])
        # the config.toml now records the extended length
        self._written("config.toml", lambda: atomic_write(self.run_dir / rundir.CONFIG, to_toml(self.cfg)))

    # -- checkpoints ------------------------------------------------------------------------
    def checkpoint(self) -> Path:
        """Write a complete checkpoint for the current step; keep the previous until this one is in place."""
        import torch

        if self._metrics is not None:
            self._metrics_bytes = self._metrics.sync()
        try:
            env_blob = pickle.dumps(self.env)
        except Exception:
            env_blob = None  # resume then rebuilds the env around the puck's position
        meta = {
            "algo": self.cfg.learner.algo,
            "task": self.cfg.task.name,
            "obs": self.obs.tolist(),
            "puck_xy": list(self.puck_xy),
            "setpoint": list(self.setpoint),
            "train_wall_s": self.train_wall_s,
            "fault_injected": self.fault_injected,
            "random_tilt": self.tilt.state_dict(),
            "metrics_bytes": self._metrics_bytes,
        }
        state = {
            "plan_ms": np.asarray(self.plan_ms, np.float32),
            "env": env_blob,
            "np_random": np.random.get_state(),
            "torch_rng": torch.get_rng_state(),
        }
        return rundir.save_checkpoint(self.run_dir, self.step, self.agent.save, meta, state)

    # -- training ---------------------------------------------------------------------------
    def train(self, stop: _StopFlag | None = None) -> None:
        cfg = self.cfg
        total = cfg.task.train_steps
        every = cfg.learner.checkpoint_every_steps
        rewards: deque[float] = deque(maxlen=200)
        prog = _Progress(self.progress_stream, total, f"[train {cfg.learner.algo}/{cfg.task.name}]")
        t_start = time.perf_counter()
        wall_before = self.train_wall_s
        wait_before = self.disk_wait_s

        def wall() -> float:  # training time, without the time paused for the disk
            return wall_before + time.perf_counter() - t_start - (self.disk_wait_s - wait_before)

        self._metrics = rundir.JsonlWriter(self.run_dir / rundir.METRICS, truncate_to=self._metrics_bytes)
        try:
            while self.step < total:
                if stop is not None and stop.set:
                    self.train_wall_s = wall()
                    self._written("a checkpoint", self.checkpoint, stop)
                    raise Interrupted(
                        f"interrupted at step {self.step}; checkpoint written, --resume continues"
                    )
                step = self.step
                plan = self.schedule.at(step)
                if plan.fault is not None and not self.fault_injected:
                    self.env.inject(plan.fault)
                    self.fault_injected = True
                if plan.new_setpoint or plan.setpoint_xy_m != self.setpoint:
                    self.env.set_setpoint(*plan.setpoint_xy_m)
                    self.setpoint = plan.setpoint_xy_m
                    # the observation's setpoint part follows at once: the agent sees the new goal
                    self.obs = self.obs.copy()
                    self.obs[7:9] = self.setpoint
                if plan.random_tilt:  # a burst: the random-tilt actor drives, the agent learns from it
                    action = self.tilt.act(step)
                else:
                    action = np.asarray(
                        self.agent.act(self.obs, explore=True, alpha=plan.alpha), dtype=np.float64
                    )
                    self.plan_ms.append(float(getattr(self.agent, "last_plan_ms", 0.0)))
                next_obs, reward, _term, _trunc, info = self.env.step(action)
                next_obs = _check_obs(next_obs, f"step {step}")
                reward = float(reward)
                if not math.isfinite(reward):
                    raise TrainError(f"step {step}: the env returned a non-finite reward; the run stops")
                self.agent.observe(self.obs, action, reward, next_obs)
                losses = self.agent.update() or {}
                self.puck_xy = _puck_xy(info)
                self.obs = next_obs
                rewards.append(reward)
                line = {
                    "step": step,
                    "reward": round(reward, 5),
                    "puck_xy_m": [round(self.puck_xy[0], 5), round(self.puck_xy[1], 5)],
                    "setpoint_xy_m": [round(self.setpoint[0], 5), round(self.setpoint[1], 5)],
                    "action": [round(float(action[0]), 4), round(float(action[1]), 4)],
                    "alpha": round(plan.alpha, 6),
                }
                if plan.random_tilt:
                    line["random_tilt"] = True
                else:
                    line["plan_ms"] = round(self.plan_ms[-1], 3)
                    ess = getattr(self.agent, "last_effective_samples", None)
                    if ess is not None:
                        line["effective_samples"] = round(float(ess), 2)
                if losses:
                    line["losses"] = {k: round(float(v), 6) for k, v in losses.items()}
                if plan.fault is not None:
                    line["fault"] = plan.fault
                self._written("the metrics log", partial(self._metrics.write, line), stop)
                self.step = step + 1
                prog(self.step, float(np.mean(rewards)))
                if self.step % every == 0 and self.step < total:
                    self.train_wall_s = wall()
                    self._written("a checkpoint", self.checkpoint, stop)
            self.train_wall_s = wall()
            if (
                self.resumed_from is None
                or self.step > self.resumed_from
                or not checkpoint_dirs(self.run_dir)
            ):
                self._written("a checkpoint", self.checkpoint, stop)
            prog(self.step, float(np.mean(rewards)) if rewards else 0.0, force=True)
        finally:
            prog.close()
            self._metrics.close()
            self._metrics = None

    # -- evaluation -------------------------------------------------------------------------
    def evaluate(self, stop: _StopFlag | None = None) -> dict:
        """The task's evaluation protocol with learning and exploration off."""
        segs = self.eval_plan
        total = sum(s.steps for s in segs)
        protocol = evaluation.protocol(self.cfg)
        prog = _Progress(self.progress_stream, total, f"[eval {protocol}]", "error cm")
        paths, actions, plan_ms = [], [], []
        obs = self.obs
        puck = self.puck_xy
        done = 0
        err: deque[float] = deque(maxlen=200)
        level_steps = int(round(evaluation.LEVEL_S * self.cfg.task.control_hz))
        try:
            for k, seg in enumerate(segs):
                if seg.release_xy_m is not None:
                    # the paper releases the puck on a level plate: hold a zero command first
                    for _ in range(level_steps):
                        obs = _check_obs(self.env.step(np.zeros(2))[0], f"evaluation levelling {k}")
                    obs = _check_obs(self.env.release(*seg.release_xy_m), f"evaluation release {k}")
                    puck = seg.release_xy_m
                self.env.set_setpoint(*seg.setpoint_xy_m)
                obs = obs.copy()
                obs[7:9] = seg.setpoint_xy_m
                path = [puck]
                acts = []
                for t in range(seg.steps):
                    if stop is not None and stop.set:
                        raise Interrupted("interrupted during evaluation; the training checkpoint is kept")
                    a = np.asarray(self.agent.act(obs, explore=False, alpha=0.0), dtype=np.float64)
                    plan_ms.append(float(getattr(self.agent, "last_plan_ms", 0.0)))
                    obs, _r, _te, _tr, info = self.env.step(a)
                    obs = _check_obs(obs, f"evaluation segment {k} step {t}")
                    puck = _puck_xy(info)
                    path.append(puck)
                    acts.append(a)
                    err.append(math.dist(puck, seg.setpoint_xy_m))
                    done += 1
                    prog(done, float(np.mean(err)) * 100)
                paths.append(np.asarray(path))
                actions.append(np.asarray(acts))
            prog(done, float(np.mean(err)) * 100 if err else 0.0, force=True)
        finally:
            prog.close()
        result = evaluation.summarise(paths, segs, evaluation.settled_steps(self.cfg))
        result["protocol"] = protocol
        result["steps_per_setpoint"] = segs[0].steps
        result["skip_steps"] = segs[0].skip_steps
        result["plan_ms_p50"] = float(np.percentile(plan_ms, 50)) if plan_ms else 0.0
        result["trained_steps"] = self.step
        traj = {
            "paths_xy_m": paths,
            "setpoints_xy_m": [s.setpoint_xy_m for s in segs],
            "actions": actions,
            "skip_steps": [s.skip_steps for s in segs],
            "released": [s.release_xy_m is not None for s in segs],
        }
        self._written("the evaluation", lambda: rundir.write_eval(self.run_dir, result, traj), stop)
        return result

    # -- the whole run ----------------------------------------------------------------------
    def run(self) -> dict:
        t0 = time.perf_counter()
        if self.resume:
            self._load()
        else:
            self._start_fresh()
        with _StopFlag() as stop:
            self.train(stop)
            t1 = time.perf_counter()
            ev = self.evaluate(stop)
        t2 = time.perf_counter()
        pm = np.asarray(self.plan_ms, float)
        summary = {
            "algo": self.cfg.learner.algo,
            "task": self.cfg.task.name,
            "steps": self.step,
            "seed": self.cfg.learner.seed,
            "samples": int(getattr(self.agent, "samples", self.cfg.learner.samples)),
            "horizon": self.cfg.learner.horizon,
            "device": self.cfg.compute.device,
            "precision": choice.as_dict() if (choice := getattr(self.agent, "precision_choice", None)) else None,
            "update_precision": u.as_dict() if (u := getattr(self.agent, "update_choice", None)) else None,
            "eval": {
                "protocol": ev["protocol"],
                "mean_error_m": ev["mean_error_m"],
                "std_error_m": ev["std_error_m"],
                "mse_m2": ev["mse_m2"],
                "arc_length_m": ev["arc_length_m"],
                "n_segments": ev["n_segments"],
                "steps_per_setpoint": ev["steps_per_setpoint"],
                **{k: v for k, v in ev.items() if k.startswith("settled_")},
            },
            "plan_ms_p50": float(np.percentile(pm, 50)) if pm.size else 0.0,
            "plan_ms_p99": float(np.percentile(pm, 99)) if pm.size else 0.0,
            "train_steps_per_s": (self.step - (self.resumed_from or 0)) / max(t1 - t0, 1e-9),
            "train_wall_s": self.train_wall_s,
            "eval_wall_s": t2 - t1,
            "wall_s": t2 - t0,
            "resumed_from": self.resumed_from,
            "fault": self.cfg.supervisor.fault_kind if self.fault_injected else None,
            "disk_pauses": self.disk_pauses,
            "disk_wait_s": round(self.disk_wait_s, 3),
        }
        # the file is in the run directory, so its path (this machine's) stays out of it and of kept copies
        self._written("summary.json", lambda: rundir.write_json(self.run_dir / rundir.SUMMARY, summary))
        return {**summary, "run_dir": str(self.run_dir)}
