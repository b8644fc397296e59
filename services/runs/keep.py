"""Kept runs: a compact, report-complete copy of each finished run of a sweep, to commit beside its record.

Sessions of this project run on fresh machines and only what is committed to
git survives them, while a full sweep takes longer than one session. So
``softstewart reproduce`` copies each finished run to ``KEEP/<run key>/``
(default ``docs/results/runs/<record>/``): its config.toml, eval.json and
eval_traj.npz as they are, its summary.json but for the path of the machine
that trained it (``kept_form``), and ``metrics.jsonl.gz``, the
training log reduced to what the report and the figures read (``compact``).
Checkpoints, transitions and logs are left behind, so a kept run can be
reported on and counted in the tables but not trained further. A later sweep
with the same KEEP restores a kept run into its folder instead of training it
again.

A run that is not finished yet is *parked* there instead (``park_run``): its
config.toml, its newest complete checkpoint and its training log up to that
checkpoint, byte for byte (gzipped). A 100,000-step run takes longer than
what is left of most sessions, and without this a session's part of it was
lost with the machine. A later sweep puts a parked run back (``unpark_run``)
and resumes it from that checkpoint; once it finishes, its kept copy replaces
the parked one.

A copy is made under a temporary name and renamed into place, so a kept run is
whole or absent, never half of one.
"""

from __future__ import annotations

import gzip
import json
import math
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from shared import rundir

#: the files of a run kept as they are (the training log is kept compacted, as ``rundir.METRICS_GZ``;
#: the summary as ``kept_form``)
AS_IS = (rundir.CONFIG, rundir.EVAL, rundir.EVAL_TRAJ)
# keys of a summary.json that name the machine it was written on (runs trained before the trainer left
# them out): a kept copy, committed to git, goes without them
MACHINE_KEYS = ("run_dir",)


def kept_form(summary: dict) -> dict:
    """``summary`` as a kept copy holds it: without ``MACHINE_KEYS``."""
    return {k: v for k, v in summary.items() if k not in MACHINE_KEYS}


#: at most this many rows in a kept training log (see ``block_steps``)
MAX_ROWS = 10_000


# -- the compact training log (pure) -------------------------------------------------------------
def block_steps(steps: int) -> int:
    """How many training steps one row of a kept log averages: 1 up to 10,000 steps, 10 for 100,000.

    The report smooths the reward over 1 % of a run and the figures over 2 %, i.e. over at least 100
    rows of a log of ``MAX_ROWS``, so block means that fine change no curve drawn; a row per step of a
    100,000-step run would be megabytes in git for every seed of every cell.
    """
    return max(1, math.ceil(int(steps) / MAX_ROWS))


def compact(rows: Sequence[dict], position: Sequence[float], block: int) -> list[dict]:
    """The per-step rows of ``metrics.jsonl`` as rows of ``block`` consecutive steps.

    Each row: ``step`` (the block's first), ``n`` (steps in it), the means of ``reward`` and of
    ``position_reward`` (``position``: each step's a·P, which the reward figures draw beside the
    reward), and ``fault`` with its exact ``fault_step`` when the block holds the fault. What else a
    step logged (actions, α, losses, plan times) no figure reads.
    """
    keep = [i for i, r in enumerate(rows) if "step" in r and "reward" in r]
    steps = np.asarray([int(rows[i]["step"]) for i in keep], int)
    if not steps.size:
        return []
    rewards = np.asarray([rows[i]["reward"] for i in keep], float)
    pos = np.asarray(position, float)[keep]
    # blocks of consecutive rows whose steps share step // block (a resumed run's log is in step order)
    starts = np.flatnonzero(np.r_[True, np.diff(steps // block) != 0])
    counts = np.diff(np.r_[starts, steps.size])
    r_mean = np.add.reduceat(rewards, starts) / counts
    p_mean = np.add.reduceat(pos, starts) / counts
    out = [{"step": int(steps[a]), "n": int(n), "reward": round(float(r), 5), "position_reward": round(float(p), 5)}
           for a, n, r, p in zip(starts, counts, r_mean, p_mean, strict=True)]
    for i in keep:
        if "fault" in rows[i]:
            b = int(np.searchsorted(starts, keep.index(i), side="right")) - 1
            out[b]["fault"], out[b]["fault_step"] = rows[i]["fault"], int(rows[i]["step"])
    return out


def is_compact(rows: Sequence[dict]) -> bool:
    """Whether a metrics log's rows are ``compact``'s (a kept run's), not one per step."""
    return bool(rows) and "n" in rows[0] and "position_reward" in rows[0]


def usable(summary: dict | None, steps: int) -> bool:
    """Whether a kept run counts as a finished run of ``steps``.

    Only one of the same length: the length is part of the experiment (Table II's, or the --steps
    asked), and a kept copy has no checkpoint that a longer run could resume from.
    """
    return summary is not None and summary.get("steps") == steps and bool(summary.get("eval"))


# -- the copies (I/O) ---------------------------------------------------------------------------
def kept_summary(dest: Path) -> dict | None:
    """The summary of the complete kept copy at ``dest``, or None (none there, or a file missing)."""
    dest = Path(dest)
    if not all((dest / name).is_file() for name in (*AS_IS, rundir.SUMMARY, rundir.METRICS_GZ)):
        return None
    try:
        return json.loads((dest / rundir.SUMMARY).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _position_terms(run_dir: Path, rows: list[dict]) -> list[float]:
    from shared.config import load_config
    from shared.reward import reward

    cfg = load_config(path=run_dir / rundir.CONFIG)
    nan2 = (math.nan, math.nan)
    puck = np.asarray([r.get("puck_xy_m", nan2) for r in rows], float).reshape(-1, 2)
    sp = np.asarray([r.get("setpoint_xy_m", nan2) for r in rows], float).reshape(-1, 2)
    zeros = np.zeros_like(puck)
    return np.asarray(reward(puck, zeros, sp, zeros, cfg.reward), float).reshape(-1).tolist()


def _copy_into(dest: Path, fill) -> Path:
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".tmp-{dest.name}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        fill(tmp)
        rundir.replace_dir(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest


def keep_run(run_dir: Path, dest: Path) -> Path:
    """Copy the finished run at ``run_dir`` to ``dest``, compacting its training log; returns ``dest``."""
    src = Path(run_dir)

    def fill(tmp: Path) -> None:
        for name in AS_IS:
            rundir.atomic_write(tmp / name, (src / name).read_bytes())
        summary = json.loads((src / rundir.SUMMARY).read_text())
        rundir.write_json(tmp / rundir.SUMMARY, kept_form(summary))
        if (src / rundir.METRICS).is_file():
            rows = rundir.read_jsonl(src / rundir.METRICS)
            steps = summary["steps"]
            rundir.write_jsonl_gz(tmp / rundir.METRICS_GZ,
                                  compact(rows, _position_terms(src, rows), block_steps(steps)))
        else:  # a run restored from a kept copy: its log is compact already
            rundir.atomic_write(tmp / rundir.METRICS_GZ, (src / rundir.METRICS_GZ).read_bytes())

    return _copy_into(dest, fill)


def restore_run(kept: Path, run_dir: Path) -> Path:
    """Put the kept copy at ``kept`` in place of ``run_dir`` (whatever an unfinished run left there)."""
    src = Path(kept)

    def fill(tmp: Path) -> None:
        for name in (*AS_IS, rundir.SUMMARY, rundir.METRICS_GZ):
            rundir.atomic_write(tmp / name, (src / name).read_bytes())

    return _copy_into(run_dir, fill)


# -- parked runs: an unfinished run's newest checkpoint (I/O) ------------------------------------------
def _checkpoint_meta(owner: Path) -> dict | None:
    """The metadata of the newest complete checkpoint in ``owner``, or None (none there, or unreadable)."""
    ck = rundir.latest_checkpoint(owner)
    try:
        return None if ck is None else rundir.open_checkpoint(ck).meta
    except rundir.RunDirError:
        return None


def checkpoint_step(owner: Path) -> int | None:
    """The step of the newest complete checkpoint in ``owner`` (a run directory or a parked run), or None."""
    try:
        return int(_checkpoint_meta(owner)["step"])
    except (KeyError, TypeError, ValueError):
        return None


def checkpoint_progress(owner: Path) -> tuple[int, float] | None:
    """The step of the newest complete checkpoint in ``owner`` and the training wall time (s) it took
    over all its resumes, or None: no checkpoint, or one without them."""
    try:
        meta = _checkpoint_meta(owner)
        return int(meta["step"]), float(meta["train_wall_s"])
    except (KeyError, TypeError, ValueError):
        return None


def parked_step(dest: Path, steps: int | None = None) -> int | None:
    """The step of the run parked at ``dest`` (``park_run``), or None: nothing parked there whole, or
    (given ``steps``) a run of another length parked there (another sweep's, as with ``usable``)."""
    dest = Path(dest)
    if (dest / rundir.SUMMARY).exists() or not (dest / rundir.METRICS_GZ).is_file():
        return None
    if steps is not None and train_steps(dest) != steps:
        return None
    return checkpoint_step(dest)


def train_steps(run_dir: Path) -> int | None:
    """The training length ``run_dir``'s config.toml asks for, or None (no config there, or unreadable)."""
    import tomllib

    try:
        return int(tomllib.loads((Path(run_dir) / rundir.CONFIG).read_text())["task"]["train_steps"])
    except (OSError, ValueError, KeyError, TypeError, tomllib.TOMLDecodeError):
        return None


def _put_checkpoint(owner: Path, name: str, files: dict[str, bytes]) -> None:
    box = owner / rundir.CHECKPOINTS / name
    box.mkdir(parents=True)
    for f, data in files.items():
        rundir.atomic_write(box / f, data)
    rundir.atomic_write(owner / rundir.CHECKPOINTS / rundir.LATEST, name + "\n")


def park_run(run_dir: Path, dest: Path) -> int | None:
    """Park the unfinished run at ``run_dir`` in ``dest``: its config, its newest checkpoint and its
    log up to that checkpoint. Returns the step parked, or None when the run has no checkpoint yet or
    ``dest`` parks that step already. The train may go on writing meanwhile: what is copied is
    complete (a checkpoint is whole once ``latest`` names it, and the log's first ``metrics_bytes``
    bytes were synced before it was written)."""
    src = Path(run_dir)
    ck = rundir.latest_checkpoint(src)
    if ck is None:
        return None
    meta = rundir.open_checkpoint(ck).meta
    step, size = int(meta["step"]), int(meta["metrics_bytes"])
    if parked_step(dest) == step:
        return None
    config = (src / rundir.CONFIG).read_bytes()
    files = {p.name: p.read_bytes() for p in ck.iterdir() if p.is_file()}
    with open(src / rundir.METRICS, "rb") as f:
        log = f.read(size)
    if len(log) != size:
        raise ValueError(f"{src / rundir.METRICS} is shorter than its checkpoint says ({len(log)} < {size} bytes)")

    def fill(tmp: Path) -> None:
        rundir.atomic_write(tmp / rundir.CONFIG, config)
        _put_checkpoint(tmp, ck.name, files)
        rundir.atomic_write(tmp / rundir.METRICS_GZ, gzip.compress(log, mtime=0))

    _copy_into(dest, fill)
    return step


def unpark_run(parked: Path, run_dir: Path) -> int:
    """Put the run parked at ``parked`` in place of ``run_dir``, ready for ``train --resume``; its step."""
    src = Path(parked)
    step = parked_step(src)
    if step is None:
        raise ValueError(f"{src} parks no whole run")
    ck = rundir.latest_checkpoint(src)

    def fill(tmp: Path) -> None:
        rundir.atomic_write(tmp / rundir.CONFIG, (src / rundir.CONFIG).read_bytes())
        _put_checkpoint(tmp, ck.name, {p.name: p.read_bytes() for p in ck.iterdir() if p.is_file()})
        rundir.atomic_write(tmp / rundir.METRICS, gzip.decompress((src / rundir.METRICS_GZ).read_bytes()))

    _copy_into(run_dir, fill)
    return step


def same(run_dir: Path, dest: Path) -> bool:
    """Whether ``dest`` already keeps this very run (the same summary, as a kept copy holds it)."""
    kept = kept_summary(dest)
    try:
        return kept is not None and kept_form(json.loads((Path(run_dir) / rundir.SUMMARY).read_text())) == kept
    except (OSError, json.JSONDecodeError):
        return False
