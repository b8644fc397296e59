"""Kept runs: a compact, report-complete copy of each finished run of a sweep, to commit beside its record.

Sessions of this project run on fresh machines and only what is committed to
git survives them, while a full sweep takes longer than one session. So
``softstewart reproduce`` copies each finished run to ``KEEP/<run key>/``
(default ``docs/results/runs/<record>/``): its config.toml, summary.json,
eval.json and eval_traj.npz as they are, and ``metrics.jsonl.gz``, the
training log reduced to what the report and the figures read (``compact``).
Checkpoints, transitions and logs are left behind, so a kept run can be
reported on and counted in the tables but not trained further. A later sweep
with the same KEEP restores a kept run into its folder instead of training it
again.

A copy is made under a temporary name and renamed into place, so a kept run is
whole or absent, never half of one.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from shared import rundir

#: the files of a run kept as they are (the training log is kept compacted, as ``rundir.METRICS_GZ``)
AS_IS = (rundir.CONFIG, rundir.SUMMARY, rundir.EVAL, rundir.EVAL_TRAJ)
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
    if not all((dest / name).is_file() for name in (*AS_IS, rundir.METRICS_GZ)):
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
        if (src / rundir.METRICS).is_file():
            rows = rundir.read_jsonl(src / rundir.METRICS)
            steps = json.loads((src / rundir.SUMMARY).read_text())["steps"]
            rundir.write_jsonl_gz(tmp / rundir.METRICS_GZ,
                                  compact(rows, _position_terms(src, rows), block_steps(steps)))
        else:  # a run restored from a kept copy: its log is compact already
            rundir.atomic_write(tmp / rundir.METRICS_GZ, (src / rundir.METRICS_GZ).read_bytes())

    return _copy_into(dest, fill)


def restore_run(kept: Path, run_dir: Path) -> Path:
    """Put the kept copy at ``kept`` in place of ``run_dir`` (whatever an unfinished run left there)."""
    src = Path(kept)

    def fill(tmp: Path) -> None:
        for name in (*AS_IS, rundir.METRICS_GZ):
            rundir.atomic_write(tmp / name, (src / name).read_bytes())

    return _copy_into(run_dir, fill)


def same(run_dir: Path, dest: Path) -> bool:
    """Whether ``dest`` already keeps this very run (the same summary, byte for byte)."""
    try:
        return (Path(run_dir) / rundir.SUMMARY).read_bytes() == (Path(dest) / rundir.SUMMARY).read_bytes() \
            and kept_summary(dest) is not None
    except OSError:
        return False
