"""The run directory: everything needed to audit a run and redraw the paper's figures.

``runs_dir/<run_id>/`` holds

* ``config.toml``     the resolved config of the run (``shared.config.to_toml``)
* ``run.json``        run id, algorithm, task, preset, rig, created/stopped (UTC), final status
* ``events.jsonl``    every lifecycle event: start, pause, resume, setpoint, fault, eval_*, stop, service_*
* ``transitions.jsonl`` every control step: obs_t, a_t, r_{t+1}, obs_{t+1}, setpoint, phase, stamps
* ``metrics.jsonl``   one line per training step, as the in-process trainer writes it (step = training
                      step, reward, puck_xy_m, setpoint_xy_m, action, alpha, fault when one was injected)
* ``learner.jsonl``   the learner's periodic stats (plan latency, deadline misses, losses)
* ``eval.json``       the last evaluation summary (``evaluation.summarise``), ``eval_<k>.json`` for each,
                      and ``eval_traj.npz`` (paths, setpoints, actions), the files ``softstewart report`` reads

Files are line-buffered JSON, flushed on every write, so a crash loses at most
the line being written and a run can be inspected while it goes on.

``TransitionAssembler`` is the pure part: it pairs each command with the
state it was computed from and completes the transition when the next
command (carrying the next observation) arrives; the reward is the paper's,
from ``shared.reward``, on the next observation and the action taken.
"""

from __future__ import annotations

import json
import re
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from shared.config import Config, RewardConfig, to_toml
from shared.reward import reward_from_obs

RUN_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")


def check_run_id(run_id: str) -> str:
    if not RUN_ID_RE.match(run_id or ""):
        raise ValueError(
            f"bad run id {run_id!r}: use letters, digits, '.', '_' or '-' (at most 100, not starting with a dot)"
        )
    return run_id


def new_run_id(algo: str, task: str, now: datetime | None = None) -> str:
    now = now or datetime.now(UTC)
    return f"{now:%Y%m%d-%H%M%S}-{task}-{algo}"


def _utc() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _clean(x: Any) -> Any:
    """JSON-ready: numpy → lists/floats, NaN/inf → None (JSON has no NaN)."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, (np.floating, float)):
        f = float(x)
        return f if np.isfinite(f) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


class RunRecorder:
    """Writes one run directory. Creating it for an existing run id is an error (no overwrite)."""

    def __init__(self, runs_dir: str | Path, run_id: str, cfg: Config, meta: dict[str, Any], *, resume: bool = False):
        check_run_id(run_id)
        self.dir = Path(runs_dir) / run_id
        if self.dir.exists() and not resume and (self.dir / "run.json").exists():
            raise FileExistsError(f"run directory {self.dir} already exists; choose another run id")
        self.dir.mkdir(parents=True, exist_ok=True)
        self.run_id = run_id
        self.meta = {"run_id": run_id, "created_utc": _utc(), "status": "running", **meta}
        if not resume:
            (self.dir / "config.toml").write_text(to_toml(cfg))
        self._write_meta()
        self._files = {
            name: open(self.dir / f"{name}.jsonl", "a", buffering=1)
            for name in ("events", "transitions", "metrics", "learner")
        }
        self.n_transitions = 0
        self.n_evals = len(list(self.dir.glob("eval_*.json")))

    def _write_meta(self) -> None:
        tmp = self.dir / "run.json.tmp"
        tmp.write_text(json.dumps(_clean(self.meta), indent=1))
        tmp.replace(self.dir / "run.json")

    def _line(self, name: str, row: dict) -> None:
        f = self._files[name]
        if f.closed:
            return
        f.write(json.dumps(_clean(row), separators=(",", ":")) + "\n")

    def event(self, kind: str, step: int, data: dict[str, Any] | None = None) -> None:
        self._line("events", {**(data or {}), "t_ns": time.time_ns(), "step": step, "kind": kind})

    def transition(self, row: dict) -> None:
        self._line("transitions", row)
        self.n_transitions += 1

    def metrics(self, row: dict) -> None:
        self._line("metrics", row)

    def learner(self, row: dict) -> None:
        self._line("learner", row)

    def evaluation(self, summary: dict) -> Path:
        """Write an evaluation summary; its ``traj`` part (if any) goes to ``eval_traj.npz``."""
        summary = dict(summary)
        traj = summary.pop("traj", None)
        path = self.dir / f"eval_{self.n_evals}.json"
        text = json.dumps(_clean(summary), indent=1)
        path.write_text(text)
        tmp = self.dir / "eval.json.tmp"
        tmp.write_text(text)
        tmp.replace(self.dir / "eval.json")
        if traj and traj.get("paths_xy_m"):
            self._write_traj(traj)
        self.n_evals += 1
        return path

    def _write_traj(self, traj: dict) -> None:
        n = max(len(p) for p in traj["paths_xy_m"])
        m = max((len(a) for a in traj["actions"]), default=0)

        def pad(rows, length, width=2):
            # legs cut short (a lost state) are padded with their last row so they stack
            out = np.zeros((len(rows), length, width))
            for i, r in enumerate(rows):
                r = np.asarray(r, float).reshape(-1, width)
                if len(r):
                    out[i, : len(r)] = r
                    out[i, len(r) :] = r[-1]
            return out

        tmp = self.dir / "eval_traj.npz.tmp"
        with open(tmp, "wb") as f:
            np.savez_compressed(
                f,
                paths_xy_m=pad(traj["paths_xy_m"], n),
                setpoints_xy_m=np.asarray(traj["setpoints_xy_m"], float),
                actions=pad(traj["actions"], m),
                skip_steps=np.asarray(traj["skip_steps"]),
                released=np.asarray(traj["released"], bool),
            )
        tmp.replace(self.dir / "eval_traj.npz")

    def update_meta(self, **fields: Any) -> None:
        self.meta.update(fields)
        self._write_meta()

    def close(self, status: str = "stopped") -> None:
        self.meta.update(status=status, stopped_utc=_utc(), transitions=self.n_transitions)
        self._write_meta()
        for f in self._files.values():
            if not f.closed:
                f.close()


def read_jsonl(path: str | Path) -> list[dict]:
    """Rows of a JSON-lines file; a torn last line (crash mid-write) is skipped."""
    rows = []
    for line in Path(path).read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def recorded_progress(run_dir: str | Path) -> dict[str, Any]:
    """Where a recorded run got to: next step, next training step, faults injected, its metadata.

    For a supervisor that continues a run its predecessor recorded (after a crash).
    """
    d = Path(run_dir)
    if not (d / "config.toml").is_file() or not (d / "run.json").is_file():
        raise ValueError(f"{d} is not a run directory (no config.toml / run.json)")
    step = train_step = 0
    if (d / "transitions.jsonl").is_file():
        for r in read_jsonl(d / "transitions.jsonl"):
            step = max(step, int(r.get("step", -1)) + 1)
            if r.get("phase") == "train" and "train_step" in r:
                train_step = max(train_step, int(r["train_step"]) + 1)
    faults = []
    if (d / "events.jsonl").is_file():
        for e in read_jsonl(d / "events.jsonl"):
            if e.get("kind") == "fault" and "fault" in e:
                faults.append((int(e.get("step", 0)), str(e["fault"])))
            step = max(step, int(e.get("step", 0)))
    return {"step": step, "train_step": train_step, "faults": faults,
            "meta": json.loads((d / "run.json").read_text())}


@dataclass
class _Pending:
    step: int
    phase: str
    obs: np.ndarray
    action: np.ndarray
    state_seq: int
    capture_ns: int
    command_stamp_ns: int
    extra: dict


class TransitionAssembler:
    """Pairs consecutive control steps into transitions (obs_t, a_t, r_{t+1}, obs_{t+1}).

    ``add(...)`` takes the observation a step's command was computed from and the
    action; it returns the *previous* step's completed transition row (or None).
    A gap (a pause, a lost state) breaks the chain: ``cut()`` ends the pending
    step with no next observation, so no transition spans a hold.
    """

    def __init__(self, reward_cfg: RewardConfig = RewardConfig()):
        self.reward_cfg = reward_cfg
        self._pending: _Pending | None = None

    def add(
        self,
        step: int,
        phase: str,
        obs: np.ndarray,
        action,
        *,
        state_seq: int = -1,
        capture_ns: int = 0,
        command_stamp_ns: int = 0,
        extra: dict | None = None,
    ) -> dict | None:
        """``extra``: more fields of this step's row (training step, alpha, fault)."""
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape != (9,):
            raise ValueError(f"observation must have shape (9,), got {obs.shape}")
        act = np.asarray(action, dtype=np.float64).reshape(2)
        out = None
        p = self._pending
        if p is not None:
            # the next observation as the agent learns it: the puck where it went, under the setpoint it aimed at
            nxt = obs.copy()
            nxt[7:9] = p.obs[7:9]
            out = self._row(p, nxt)
        self._pending = _Pending(step, phase, obs, act, state_seq, capture_ns, command_stamp_ns, dict(extra or {}))
        return out

    def cut(self) -> dict | None:
        """End the chain: the pending step is returned without a next observation (reward None)."""
        p, self._pending = self._pending, None
        return None if p is None else self._row(p, None)

    def _row(self, p: _Pending, nxt: np.ndarray | None) -> dict:
        r = float(reward_from_obs(nxt, p.action, self.reward_cfg)) if nxt is not None else None
        return {
            "step": p.step,
            "phase": p.phase,
            "obs": p.obs.tolist(),
            "action": p.action.tolist(),
            "reward": r,
            "next_obs": nxt.tolist() if nxt is not None else None,
            "setpoint_xy_m": p.obs[7:9].tolist(),
            "state_seq": p.state_seq,
            "capture_ns": p.capture_ns,
            "command_stamp_ns": p.command_stamp_ns,
            **p.extra,
        }
