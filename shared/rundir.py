"""The run directory: its layout, and the one place that writes and reads its files.

A run directory (``runs/<run id>/``) holds::

    config.toml        the resolved config of the run (shared.config.to_toml)
    metrics.jsonl      one line per training step (step, reward, puck, setpoint, action, alpha, ...)
    checkpoints/       ckpt-<step>/ {agent.pt, meta.json, state.pkl}, and `latest` naming the newest
    eval.json          the last evaluation: metrics per setpoint and overall
    eval_traj.npz      its paths (puck xy), setpoints, actions, skipped steps, released flags
    summary.json       `softstewart train`: the figures it prints with --json
    metrics.jsonl.gz   instead of metrics.jsonl in a kept copy of a finished run (services/runs/keep.py):
                       the log reduced to what the report reads, gzip'd

and, for a run on the bus (the supervisor's records and the learner service)::

    run.json           run id, algorithm, task, preset, rig, created/stopped (UTC), status
    events.jsonl       every lifecycle event
    transitions.jsonl  every control step
    learner.jsonl      the learner's periodic stats
    eval_<k>.json      each evaluation (eval.json is the last)
    learner/           the learner service's own: config.toml and checkpoints/ as above
    run.key            the run key agreed with its learner (shared.runkey), readable by the owner only

Every file is written so that a crash at any moment leaves the old or the new
version, never half of one: whole files go to a temporary sibling, are fsynced
and renamed over (``atomic_write``); JSON lines are appended, and a line torn
by a crash is cut off before the next one is written (``JsonlWriter``); a
checkpoint is a directory made under a temporary name and renamed into place
before ``latest`` moves to it. Checkpoints of the older layouts
(``ckpt-<step>/trainer.pkl``; a learner's ``agent.pt`` + ``learner.json``) still load.
"""

from __future__ import annotations

import contextlib
import errno
import gzip
import io
import json
import os
import pickle
import shutil
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

CONFIG = "config.toml"
RUN_META = "run.json"
METRICS = "metrics.jsonl"
METRICS_GZ = "metrics.jsonl.gz"
EVENTS = "events.jsonl"
TRANSITIONS = "transitions.jsonl"
LEARNER_LOG = "learner.jsonl"
EVAL = "eval.json"
RUN_KEY = "run.key"
EVAL_TRAJ = "eval_traj.npz"
SUMMARY = "summary.json"
CHECKPOINTS = "checkpoints"
LATEST = "latest"
LEARNER_DIR = "learner"

AGENT_FILE = "agent.pt"
META_FILE = "meta.json"
STATE_FILE = "state.pkl"
CHECKPOINT_FORMAT = 2
KEEP_CHECKPOINTS = 2

# the older layouts, read only
_OLD_TRAINER_STATE = "trainer.pkl"
_OLD_LEARNER_META = "learner.json"


class RunDirError(Exception):
    """A run directory or checkpoint that cannot be read (one line for the user)."""


# -- whole files ----------------------------------------------------------------------------------
def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def replace_dir(tmp: Path, final: Path) -> None:
    """Rename the complete directory ``tmp`` over ``final``; the old one goes only once the new one is in place."""
    if final.exists():
        old = final.with_name(f".old-{final.name}")
        if old.exists():
            shutil.rmtree(old)
        final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old)
    else:
        tmp.rename(final)
    _fsync_dir(final.parent)


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: int | None = None) -> Iterator[IO[bytes]]:
    """A binary file that appears at ``path`` only when the block ends without an error.

    Written to ``path.tmp``, fsynced and renamed over ``path``: readers see the old
    file or the new one, never half; on an error the temporary file is removed.
    ``mode`` (say 0o600): the file is created with these permissions before a byte is in it.
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        if mode is not None:
            tmp.unlink(missing_ok=True)  # a leftover could have wider permissions: make it afresh
            f = os.fdopen(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode), "wb")
        else:
            f = open(tmp, "wb")
        with f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def atomic_write(path: str | Path, data: bytes | str, mode: int | None = None) -> Path:
    """Write ``data`` to ``path`` all at once (see ``atomic_open``)."""
    with atomic_open(path, mode) as f:
        f.write(data.encode() if isinstance(data, str) else data)
    return Path(path)


def write_run_key(run_dir: str | Path, learner: str, key: bytes) -> Path:
    """Keep the run's key (and the learner it was agreed with) where a supervisor that continues the run
    finds it; only the owner may read it, since whoever reads it can seal commands as the learner."""
    return atomic_write(Path(run_dir) / RUN_KEY, json.dumps({"learner": learner, "key": key.hex()}), mode=0o600)


def read_run_key(run_dir: str | Path) -> tuple[str, bytes] | None:
    """(learner, key) kept by ``write_run_key``, or None when there is none; a RunDirError if it is damaged."""
    path = Path(run_dir) / RUN_KEY
    if not path.is_file():
        return None
    try:
        d = json.loads(path.read_text())
        learner, key = d["learner"], bytes.fromhex(d["key"])
        if not isinstance(learner, str) or not learner or len(key) != 32:
            raise ValueError("no learner, or a key that is not 32 bytes")
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise RunDirError(f"{path} is unreadable: {e}") from None
    return learner, key


def remove_run_key(run_dir: str | Path) -> None:
    """The run's learner offers no key (an older one): a key kept from before no longer applies."""
    (Path(run_dir) / RUN_KEY).unlink(missing_ok=True)


def clean(x: Any) -> Any:
    """JSON-ready: numpy → lists/floats, NaN/inf → None (JSON has no NaN)."""
    if isinstance(x, dict):
        return {str(k): clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return clean(x.tolist())
    if isinstance(x, (np.floating, float)):
        f = float(x)
        return f if np.isfinite(f) else None
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


def write_json(path: str | Path, obj: Any, indent: int | None = 1) -> Path:
    return atomic_write(path, json.dumps(clean(obj), indent=indent))


# -- JSON lines -----------------------------------------------------------------------------------
def repair_jsonl(path: str | Path) -> int:
    """Cut a torn last line (no newline: a crash mid-write) off ``path``; the bytes removed."""
    path = Path(path)
    if not path.is_file():
        return 0
    with open(path, "r+b") as f:
        size = f.seek(0, os.SEEK_END)
        if size == 0:
            return 0
        # find the last newline, reading back in blocks
        pos = size
        keep = 0
        while pos > 0:
            start = max(0, pos - 65536)
            f.seek(start)
            block = f.read(pos - start)
            i = block.rfind(b"\n")
            if i >= 0:
                keep = start + i + 1
                break
            pos = start
        if keep < size:
            f.truncate(keep)
            f.flush()
            os.fsync(f.fileno())
        return size - keep


# a write that fails for one of these is the disk's fault (full, over quota, failing), not the data's: the
# caller can wait for space and write again; anything else is a bug and raises as it is
DISK_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EROFS, errno.EFBIG})


def is_disk_error(e: BaseException) -> bool:
    """``e`` is a write that failed because of the disk (ENOSPC, EDQUOT, EIO, EROFS, EFBIG)."""
    return isinstance(e, OSError) and e.errno in DISK_ERRNOS


class JsonlWriter:
    """An append-only JSON-lines file, one line per ``write``, each line whole or not at all.

    Opening it cuts a line a crash left torn (so the next line is not glued to
    it), or cuts the file back to ``truncate_to`` bytes (a resumed run continues
    where its checkpoint left the log, so no step is logged twice). A write the
    disk refuses (full, say) is cut back off before the OSError is raised, so a
    retry of the same row after space returns leaves it once, never a torn half
    and a copy.
    """

    def __init__(self, path: str | Path, *, truncate_to: int | None = None):
        self.path = Path(path)
        if truncate_to is not None and self.path.exists():
            with open(self.path, "r+b") as f:
                f.truncate(truncate_to)
        repair_jsonl(self.path)
        # unbuffered: a line goes to the kernel in one write(), so a failure leaves no half of it in a buffer
        self._f = open(self.path, "ab", buffering=0)
        self._size = self._f.seek(0, os.SEEK_END)

    @property
    def closed(self) -> bool:
        return self._f.closed

    def _append(self, data: bytes) -> None:
        try:
            view = memoryview(data)
            while view:
                n = self._f.write(view)
                if not n:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self.path))
                view = view[n:]
        except OSError:
            # a short or failed write: cut what got through, so the file ends on a whole line
            with contextlib.suppress(OSError):
                os.truncate(self.path, self._size)
            with contextlib.suppress(OSError):
                self._f.seek(self._size)
            raise
        self._size += len(data)

    def write(self, row: dict) -> None:
        """Append one row; an OSError (the disk) leaves the file as it was before the call."""
        if self._f.closed:
            return
        self._append(json.dumps(clean(row), separators=(",", ":")).encode() + b"\n")

    def write_raw(self, text: str) -> None:
        """Bytes as they are (tests use it to tear a line as a crash would)."""
        self._f.write(text.encode())
        self._size = self._f.seek(0, os.SEEK_END)

    def sync(self) -> int:
        """Everything written is on disk; the file's size in bytes (a cut point for ``truncate_to``)."""
        os.fsync(self._f.fileno())
        return self._size

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


def read_jsonl(path: str | Path) -> list[dict]:
    """Rows of a JSON-lines file (gzip'd when its name ends in .gz); a torn or damaged line is skipped.

    A gzip'd file cut short keeps the rows before the cut, as a plain one torn by a crash does.
    """
    rows = []
    path = Path(path)
    if not path.is_file():
        return rows
    f: IO[bytes]
    with open(path, "rb") as raw_f:
        f = gzip.GzipFile(fileobj=raw_f, mode="rb") if path.name.endswith(".gz") else raw_f
        try:
            for raw in f:
                try:
                    rows.append(json.loads(raw))
                except (json.JSONDecodeError, UnicodeDecodeError):
                    continue
        except (EOFError, OSError, zlib.error):  # a damaged or truncated gzip stream: what came before stands
            if f is raw_f:
                raise
    return rows


def read_metrics(run_dir: str | Path) -> list[dict]:
    """The rows of a run's metrics log: ``metrics.jsonl``, else a kept copy's ``metrics.jsonl.gz``."""
    d = Path(run_dir)
    return read_jsonl(d / METRICS) if (d / METRICS).is_file() else read_jsonl(d / METRICS_GZ)


def write_jsonl_gz(path: str | Path, rows: list[dict]) -> Path:
    """``rows`` as gzip'd JSON lines, all at once (``atomic_open``); the same rows give the same bytes
    (no time stamp in the gzip header), so a file kept in git does not change when written again."""
    buf = io.BytesIO()
    with gzip.GzipFile(fileobj=buf, mode="wb", compresslevel=9, mtime=0, filename="") as g:
        for row in rows:
            g.write(json.dumps(clean(row), separators=(",", ":")).encode() + b"\n")
    return atomic_write(path, buf.getvalue())


# -- checkpoints ----------------------------------------------------------------------------------
def _complete(d: Path) -> bool:
    return (d / AGENT_FILE).is_file() and ((d / META_FILE).is_file() or (d / _OLD_TRAINER_STATE).is_file())


def checkpoint_dirs(owner: str | Path) -> list[Path]:
    """The complete checkpoints in ``owner/checkpoints`` (a run directory or a learner's), oldest first."""
    root = Path(owner) / CHECKPOINTS
    if not root.is_dir():
        return []
    out = [p for p in root.iterdir() if p.is_dir() and p.name.startswith("ckpt-") and _complete(p)]
    return sorted(out, key=lambda p: p.name)


def latest_checkpoint(owner: str | Path) -> Path | None:
    """The checkpoint ``latest`` names, else the newest complete one, else None."""
    root = Path(owner) / CHECKPOINTS
    named = root / LATEST
    if named.is_file():
        p = root / named.read_text().strip()
        if p.name and _complete(p):
            return p
    dirs = checkpoint_dirs(owner)
    return dirs[-1] if dirs else None


def find_checkpoint(path: str | Path) -> Path | None:
    """The newest checkpoint at ``path``: a checkpoint itself, a run directory, or a learner directory.

    A run directory's own checkpoints come first, then its learner's; the old
    learner layout (``agent.pt`` + ``learner.json`` in the directory) counts too.
    """
    p = Path(path)
    if _complete(p):
        return p
    for owner in (p, p / LEARNER_DIR):
        ck = latest_checkpoint(owner)
        if ck is not None:
            return ck
        if (owner / AGENT_FILE).is_file() and (owner / _OLD_LEARNER_META).is_file():
            return owner
    return None


@dataclass(frozen=True)
class Checkpoint:
    """One checkpoint: the agent's file, its JSON metadata and (if written) the pickled rest."""

    dir: Path
    meta: dict

    @property
    def agent_path(self) -> Path:
        return self.dir / AGENT_FILE

    def state(self) -> dict:
        """What JSON cannot hold (RNG states, a pickled env); {} when none was written."""
        path = self.dir / STATE_FILE
        if self.meta.get("format") == 1:  # the old trainer layout: all of it in trainer.pkl
            return dict(self.meta)
        if not path.is_file():
            return {}
        try:
            with open(path, "rb") as f:
                return pickle.load(f)
        except Exception as e:  # a damaged file: say which
            raise RunDirError(f"checkpoint {self.dir}: {STATE_FILE} is unreadable: {e}") from None


def open_checkpoint(ckpt_dir: str | Path) -> Checkpoint:
    """Read one checkpoint's metadata (any layout); a RunDirError names what is wrong."""
    d = Path(ckpt_dir)
    try:
        if (d / META_FILE).is_file():
            meta = json.loads((d / META_FILE).read_text())
        elif (d / _OLD_TRAINER_STATE).is_file():
            with open(d / _OLD_TRAINER_STATE, "rb") as f:
                meta = pickle.load(f)
        elif (d / _OLD_LEARNER_META).is_file():
            meta = {**json.loads((d / _OLD_LEARNER_META).read_text()), "format": 0}
        else:
            raise RunDirError(f"{d} is not a checkpoint (no {META_FILE})")
    except RunDirError:
        raise
    except Exception as e:
        raise RunDirError(f"checkpoint {d} is unreadable: {e}") from None
    if not isinstance(meta, dict):
        raise RunDirError(f"checkpoint {d} is unreadable: its metadata is not a mapping")
    if not (d / AGENT_FILE).is_file():
        raise RunDirError(f"checkpoint {d} has no {AGENT_FILE}")
    return Checkpoint(d, meta)


def save_checkpoint(
    owner: str | Path,
    step: int,
    save_agent: Callable[[Path], None],
    meta: dict,
    state: dict | None = None,
    *,
    keep: int = KEEP_CHECKPOINTS,
) -> Path:
    """Write ``owner/checkpoints/ckpt-<step>/`` whole, point ``latest`` at it, drop all but the newest ``keep``.

    ``save_agent(path)`` writes the agent's file; ``meta`` must be JSON (the step
    and format are added); ``state`` is pickled. The checkpoint is made under a
    temporary name and renamed into place, so a crash at any moment leaves at
    least one complete checkpoint; the same step written again replaces the old
    one only once the new one is complete.
    """
    root = Path(owner) / CHECKPOINTS
    root.mkdir(parents=True, exist_ok=True)
    name = f"ckpt-{int(step):09d}"
    tmp = root / f".tmp-{name}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        save_agent(tmp / AGENT_FILE)
        atomic_write(tmp / META_FILE, json.dumps(clean({**meta, "format": CHECKPOINT_FORMAT, "step": int(step)}),
                                                 indent=1))
        if state is not None:
            with atomic_open(tmp / STATE_FILE) as f:
                pickle.dump(state, f)
    except BaseException:
        # a full disk (or a crash of save_agent): the half-made checkpoint must not hold the space
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    final = root / name
    replace_dir(tmp, final)
    atomic_write(root / LATEST, name + "\n")
    for stale in checkpoint_dirs(owner)[:-keep]:
        shutil.rmtree(stale, ignore_errors=True)
    return final


# -- evaluation files -----------------------------------------------------------------------------
def _pad(rows, length: int, width: int = 2) -> np.ndarray:
    """Rows of unequal length stacked, each padded with its last row (a leg cut short by a lost state)."""
    out = np.zeros((len(rows), length, width))
    for i, r in enumerate(rows):
        r = np.asarray(r, float).reshape(-1, width)
        if len(r):
            out[i, : len(r)] = r
            out[i, len(r) :] = r[-1]
    return out


def write_eval(run_dir: str | Path, summary: dict, traj: dict | None = None, *, index: int | None = None) -> Path:
    """The evaluation files: ``eval.json`` (and ``eval_<index>.json``), and ``eval_traj.npz`` from ``traj``.

    ``traj`` has ``paths_xy_m`` (per segment, its puck positions), ``setpoints_xy_m``,
    ``actions``, ``skip_steps`` and ``released``, as lists or arrays. Returns the
    path of the JSON written for this evaluation.
    """
    d = Path(run_dir)
    text = json.dumps(clean(summary), indent=1)
    path = d / EVAL
    if index is not None:
        path = atomic_write(d / f"eval_{index}.json", text)
    atomic_write(d / EVAL, text)
    if traj and len(traj.get("paths_xy_m", ())):
        paths = traj["paths_xy_m"]
        acts = traj["actions"]
        with atomic_open(d / EVAL_TRAJ) as f:
            np.savez_compressed(
                f,
                paths_xy_m=_pad(paths, max(len(p) for p in paths)),
                setpoints_xy_m=np.asarray(traj["setpoints_xy_m"], float),
                actions=_pad(acts, max((len(a) for a in acts), default=0)),
                skip_steps=np.asarray(traj["skip_steps"], int),
                released=np.asarray(traj["released"], bool),
            )
    return path


def read_eval(run_dir: str | Path) -> tuple[dict | None, dict[str, np.ndarray] | None]:
    """(eval.json, eval_traj.npz's arrays), each None when absent; a RunDirError if damaged."""
    d = Path(run_dir)
    ev = traj = None
    try:
        if (d / EVAL).is_file():
            ev = json.loads((d / EVAL).read_text())
        if (d / EVAL_TRAJ).is_file():
            with np.load(d / EVAL_TRAJ) as z:
                traj = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise RunDirError(f"{d}: the evaluation files are unreadable: {e}") from None
    return ev, traj
