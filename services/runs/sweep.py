"""``softstewart reproduce``'s I/O: the sweep's runs as ``train`` subprocesses, then its results page.

Each run is ``python -m services.cli train ...`` in its own process session
(a Ctrl-C at the terminal reaches only the sweep), ``--jobs`` at a time, each
started and stopped by its own handle, its output appended to
``SWEEP/logs/<config>-<cell>-s<seed>.log``; it holds the run's lock (``.lock``
beside the log) while it lives. What a run needs is read from its
own directory every time (``reproduce.run_state``): a finished run is skipped,
a killed one resumes from its checkpoint (``train --resume``), so a sweep
stopped at any moment continues where it was by running the same command.
Every ``PROGRESS_EVERY_S`` it says where each running run is (``progress_text``: the step its
metrics log reached, and the rate this process trained at).
On SIGINT/SIGTERM the sweep sends each running ``train`` one SIGTERM (it
checkpoints and exits) and waits for it. ``SWEEP/sweep.json`` keeps the
settings every run was started with; a continued sweep must keep them.

Each finished run is also kept (``services/runs/keep.py``): a compact copy,
whole or absent, under ``KEEP/<run key>/`` (``reproduce --keep``; by default
beside the record, to be committed), made when the run finishes and, for runs
found finished in the sweep folder, when the sweep starts. A run that is not
finished in the sweep folder but kept with the plan's length is restored into
it (``kept`` in ``--dry-run``) and not trained again, so a sweep that spans
sessions on fresh machines goes on from what was committed. ``KEEP/sweep.json``
holds the settings its runs were trained with, which a sweep keeping into it
must share, and the commits each was trained at. A run not finished yet is
parked there (its newest checkpoint, every ``PARK_EVERY_S``, when it fails and
when the sweep stops); a later sweep with an older checkpoint or none puts it
back and resumes it (``parked`` in ``--dry-run``).

When the runs are done, or when the sweep was stopped with some done (trained
now or kept), the results page gets one record (``bench/results.py``: the
command, the commit, the machine, the tables of ``reproduce.tables``, every
run's figures; it says how many runs of its command are not finished, where
each parked one got to, and the compute they need: ``Sweep.compute_left``) and
the figures of ``services/runs/figures.py`` as PNG files under
``figures/<record>/``. The record covers every finished run of the
sweep and keep folders (``covering``): earlier commands' cells too, under the
commands that make them all (one for paper and recommended, one for each group of
variants that ran the same cells).
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, TextIO

from services.runs import keep as kp
from services.runs import reproduce as rp
from shared import rundir
from shared.process import stop_process

REPO = Path(__file__).resolve().parents[2]
SWEEP_FILE = "sweep.json"
#: how often a running run's newest checkpoint is parked in KEEP: a session cut off without warning
#: loses at most this much of each run once the parked copies are committed
PARK_EVERY_S = 600.0
#: how often the sweep says where each running run is: a 100,000-step run takes hours, and its log
#: is the trainer's, not the sweep's
PROGRESS_EVERY_S = 600.0


def inspect(run: rp.Run, sweep: Path) -> str:
    """The run's state from its directory (``reproduce.run_state``)."""
    d = run.dir(sweep)
    summary = None
    if (d / rundir.SUMMARY).is_file():
        try:
            summary = json.loads((d / rundir.SUMMARY).read_text())
        except (OSError, json.JSONDecodeError):
            summary = None
    try:
        return rp.run_state(summary, (d / rundir.CONFIG).is_file(), rundir.latest_checkpoint(d) is not None,
                            run.steps)
    except rp.ReproduceError as e:
        raise rp.ReproduceError(f"{run.key}: {e}") from None


def check_settings(sweep: Path, settings: dict, write: bool = True, flag: str = "--out") -> None:
    """Refuse to continue a sweep with other settings than it was started with; record them for a new one.

    The same holds for a folder of kept runs (``flag`` ``--keep``): its runs go into one record's tables.
    """
    path = Path(sweep) / SWEEP_FILE
    if not path.is_file() and not write:
        return
    with _sweep_file(sweep):
        data: dict = {}
        if path.is_file():
            try:
                data = json.loads(path.read_text())
                had = data.get("settings")
            except (OSError, json.JSONDecodeError, AttributeError):
                data, had = {}, None
            if had is not None and had != settings:
                diff = [k for k in sorted(set(had) | set(settings)) if had.get(k) != settings.get(k)]
                raise rp.ReproduceError(
                    f"{sweep} was started with other settings ({', '.join(f'{k}: {had.get(k)!r}' for k in diff)}); "
                    f"continue it with those, or use another {flag}"
                )
            if had is not None:
                return
        if write:
            rundir.atomic_write(path, json.dumps({**data, "settings": settings}, indent=1) + "\n")


@contextlib.contextmanager
def _sweep_file(folder: Path) -> Iterator[None]:
    """Hold ``folder``'s ``sweep.json`` for one read-modify-write: two sweeps may share a folder
    (their runs' locks keep them apart), and a note one of them adds must not be lost to the other's.
    The lock is on the folder itself, so a kept folder gets no lock file to commit."""
    import fcntl

    Path(folder).mkdir(parents=True, exist_ok=True)
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def lock(path: Path) -> int | None:
    """An exclusive lock on ``path`` (its open descriptor), or None while another process holds it.

    The ``train`` of a run inherits its lock, so a run is never trained twice at once, even when
    the sweep that started it was killed and its ``train`` goes on.
    """
    import fcntl

    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


def note_start(sweep: Path, run: rp.Run, commit: str | None, machine: str | None = None) -> None:
    """Add the commit a run (re)starts at, and the CPU it runs on, to ``sweep.json`` (the record says
    which code trained it, and on what: a sweep spans sessions, and their machines differ)."""
    path = Path(sweep) / SWEEP_FILE
    with _sweep_file(sweep):
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            data = {}
        for what, value in (("runs", commit), ("machines", machine)):
            if value is None:
                continue
            seen = data.setdefault(what, {}).setdefault(run.key, [])
            if value not in seen:
                seen.append(value)
        rundir.atomic_write(path, json.dumps(data, indent=1) + "\n")


def run_commits(sweep: Path, field: str = "runs") -> dict[str, list[str]]:
    """{run key: the commits it was trained at}, from ``sweep.json`` (``field="machines"``: the CPUs)."""
    try:
        return json.loads((Path(sweep) / SWEEP_FILE).read_text()).get(field, {})
    except (OSError, json.JSONDecodeError):
        return {}


def copy_notes(src: Path, dest: Path, run: rp.Run) -> None:
    """The commits and CPUs ``src``'s ``sweep.json`` has for ``run``, added to ``dest``'s."""
    machines = run_commits(src, "machines").get(run.key, [])
    for c in run_commits(src).get(run.key, []):
        note_start(dest, run, c)
    for m in machines:
        note_start(dest, run, None, m)


class _Child:
    """One ``train`` subprocess, in its own session, stopped by its own handle; it holds its run's lock."""

    def __init__(self, run: rp.Run, args: list[str], log_path: Path, lock_fd: int, env: dict | None = None,
                 from_step: int = 0):
        self.run = run
        self.t0 = time.monotonic()
        self.from_step = from_step  # where this process starts training: its rate is from there
        self.lock_fd = lock_fd
        log_path.parent.mkdir(parents=True, exist_ok=True)
        self.log = open(log_path, "ab")  # noqa: SIM115 - closed in close()
        self.log.write(f"\n===== {time.strftime('%Y-%m-%d %H:%M:%S')} train {' '.join(args[1:])}\n".encode())
        self.log.flush()
        try:
            self.p = subprocess.Popen(
                [sys.executable, "-m", "services.cli", *args], cwd=REPO, stdout=self.log,
                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
                env={**os.environ, **(env or {})}, pass_fds=(lock_fd,),
            )
        except BaseException:
            self.close()
            raise

    def poll(self) -> int | None:
        return self.p.poll()

    def terminate(self) -> None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)

    def stop(self, timeout_s: float) -> int | None:
        """After ``terminate`` (the run checkpoints): wait, then SIGKILL its process group. No second SIGTERM:
        the trainer takes one as "stop now", without the checkpoint."""
        rc = stop_process(self.p, timeout_s, kill_wait_s=10, terminate=False)
        self.close()
        return rc

    def close(self) -> None:
        if not self.log.closed:
            self.log.close()
        if self.lock_fd >= 0:
            os.close(self.lock_fd)
            self.lock_fd = -1

    def tail(self, n: int = 3) -> str:
        try:
            text = Path(self.log.name).read_text(errors="replace").replace("\r", "\n")
        except OSError:
            return ""
        return " | ".join([x for x in text.splitlines() if x.strip()][-n:])


def trained_to(run_dir: Path) -> int | None:
    """The last step ``run_dir``'s metrics.jsonl holds (read from its end; a line being written is
    skipped), or None before its first."""
    try:
        with open(Path(run_dir) / rundir.METRICS, "rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - 8192))
            tail = f.read()
    except OSError:
        return None
    for line in reversed(tail.splitlines()):
        try:
            step = json.loads(line).get("step")
        except (ValueError, AttributeError):
            continue
        if isinstance(step, int):
            return step
    return None


def progress_text(key: str, step: int | None, total: int, gained: int, secs: float) -> str:
    """Where a running run is: its step of ``total``, and, from the ``gained`` steps this process
    trained in ``secs``, its rate and the training time left."""
    if step is None:
        return f"{key}: starting"
    if step + 1 >= total:
        return f"{key}: trained ({total:,} steps); evaluating"
    text = f"{key}: step {step + 1:,} of {total:,} ({100 * (step + 1) / total:.0f} %)"
    if gained > 0 and secs > 0:
        per_min = 60 * gained / secs
        text += f", {per_min:,.0f} steps/min, about {(total - step - 1) / per_min:,.0f} min of training left"
    return text


@dataclass
class Outcome:
    done: list[rp.Run] = field(default_factory=list)
    failed: list[tuple[rp.Run, str]] = field(default_factory=list)
    interrupted: bool = False


class Sweep:
    """The runs of one sweep folder, ``jobs`` at a time."""

    def __init__(self, sweep: Path, runs: list[rp.Run], opts: rp.Options, jobs: int = 1,
                 stream: TextIO | None = sys.stderr, stop_timeout_s: float = 120.0, poll_s: float = 0.5,
                 keep: Path | None = None, park_every_s: float = PARK_EVERY_S,
                 progress_every_s: float = PROGRESS_EVERY_S):
        if jobs < 1:
            raise rp.ReproduceError("--jobs must be >= 1")
        self.sweep = Path(sweep)
        self.runs = runs
        self.opts = opts
        self.jobs = jobs
        self.stream = stream
        self.stop_timeout_s = stop_timeout_s
        self.poll_s = poll_s
        self.keep = None if keep is None else Path(keep)
        self.park_every_s = park_every_s
        self.progress_every_s = progress_every_s
        self._stop = threading.Event()

    def say(self, text: str) -> None:
        if self.stream is not None:
            self.stream.write(f"[reproduce] {text}\n")
            self.stream.flush()

    def log_path(self, run: rp.Run) -> Path:
        return self.sweep / "logs" / f"{run.config}-{run.cell.name}-s{run.seed}.log"

    def lock_path(self, run: rp.Run) -> Path:
        return self.sweep / "logs" / f"{run.config}-{run.cell.name}-s{run.seed}.lock"

    def busy(self, run: rp.Run) -> bool:
        """Whether a ``train`` (of this or an earlier sweep) is running the run now."""
        if not self.lock_path(run).exists():
            return False
        fd = lock(self.lock_path(run))
        if fd is None:
            return True
        os.close(fd)
        return False

    def plan(self) -> list[tuple[rp.Run, str, list[str]]]:
        """(run, state, train arguments) for every run, finished ones with no arguments; a run that a
        ``train`` is running now is ``busy``; one not finished here but kept whole in ``keep`` is ``kept``."""
        check_settings(self.sweep, self.opts.settings(), write=False)
        if self.keep is not None:
            check_settings(self.keep, self.opts.settings(), write=False, flag="--keep")
        out = []
        for run in self.runs:
            state = "busy" if self.busy(run) else inspect(run, self.sweep)
            if state not in ("done", "busy") and self.keep is not None:
                if kp.usable(kp.kept_summary(run.dir(self.keep)), run.steps):
                    state = "kept"
                else:
                    parked = kp.parked_step(run.dir(self.keep), run.steps)
                    own = kp.checkpoint_step(run.dir(self.sweep)) if state == "resume" else None
                    if parked is not None and (own is None or parked > own):
                        state = "parked"  # a later checkpoint than the sweep folder's, from an earlier session
            args = [] if state in ("done", "busy", "kept") else rp.train_args(
                run, run.dir(self.sweep), "resume" if state == "parked" else state, self.opts)
            out.append((run, state, args))
        return out

    def keep_run(self, run: rp.Run) -> None:
        """Copy a finished run into ``keep`` (with the commits it was trained at), unless it is there already.

        A kept copy of another length is left as it is: it is another sweep's run, and the copy is all
        that is left of it once its sweep folder is gone.
        """
        if self.keep is None:
            return
        dest = run.dir(self.keep)
        had = kp.kept_summary(dest)
        if had is not None and had.get("steps") != run.steps:
            self.say(f"{run.key}: not kept; {self.keep} keeps it with {had.get('steps')} steps, not "
                     f"{run.steps} (use another --keep or --record)")
            return
        if not kp.same(run.dir(self.sweep), dest):
            try:
                kp.keep_run(run.dir(self.sweep), dest)
            except (OSError, ValueError, KeyError) as e:  # the disk, or a run directory missing a file
                self.say(f"{run.key}: could not keep it in {self.keep}: {e}")
                return
        copy_notes(self.sweep, self.keep, run)

    def restore(self, run: rp.Run) -> None:
        """Put a kept run into the sweep folder, as if trained there (the commits it was trained at too).

        Two sweeps sharing a folder write their pages at the same stop: the copy is made under the folder's
        lock and only where the run is not there finished already, so neither replaces a run the other reads.
        """
        assert self.keep is not None
        with _sweep_file(self.sweep):
            try:
                there = inspect(run, self.sweep) == "done"
            except rp.ReproduceError:
                there = False
            if not there:
                kp.restore_run(run.dir(self.keep), run.dir(self.sweep))
        copy_notes(self.keep, self.sweep, run)

    def park(self, run: rp.Run) -> None:
        """Park the unfinished run's newest checkpoint in ``keep`` (with the commits it was trained at),
        so that a later session on a fresh machine resumes it from there (``keep.park_run``)."""
        if self.keep is None:
            return
        try:
            step = kp.park_run(run.dir(self.sweep), run.dir(self.keep))
        except (OSError, ValueError, KeyError, rundir.RunDirError) as e:  # the disk, or a checkpoint replaced
            self.say(f"{run.key}: could not park it in {self.keep}: {e}")  # while it was read; tried again later
            return
        if step is not None:
            copy_notes(self.sweep, self.keep, run)
            self.say(f"parked {run.key} at step {step:,} in {self.keep}")

    def unpark(self, run: rp.Run) -> int:
        """Put the run parked in ``keep`` into the sweep folder (the commits it was trained at too)."""
        assert self.keep is not None
        step = kp.unpark_run(run.dir(self.keep), run.dir(self.sweep))
        copy_notes(self.keep, self.sweep, run)
        return step

    def finished(self, run: rp.Run) -> bool:
        """Whether ``run`` (of the page, not of this sweep's plan) is finished here, or kept and now restored."""
        try:
            if inspect(run, self.sweep) == "done":
                return True
        except rp.ReproduceError:  # a longer run of another sweep in the folder: not this page's
            return False
        if self.keep is not None and kp.usable(kp.kept_summary(run.dir(self.keep)), run.steps):
            self.restore(run)
            return True
        return False

    def parked(self, runs: list[rp.Run]) -> dict[str, int]:
        """The step each of ``runs`` is parked at in ``keep``, for those parked there."""
        steps = {r.key: kp.parked_step(r.dir(self.keep), r.steps) for r in runs} if self.keep is not None else {}
        return {k: n for k, n in steps.items() if n is not None}

    def progress(self, child: _Child) -> str:
        step = trained_to(child.run.dir(self.sweep))
        gained = 0 if step is None else step + 1 - child.from_step
        return progress_text(child.run.key, step, child.run.steps, gained, time.monotonic() - child.t0)

    def compute_left(self, left: list[rp.Run]) -> tuple[float, list[rp.Run]]:
        """The compute (s) the unfinished runs ``left`` still need (``reproduce.compute_left``), from every
        run of the sweep and keep folders, of any length: the finished ones' summaries, the others'
        newest checkpoints (here or parked), with the CPUs ``sweep.json`` says trained them, so that rates
        measured on this CPU come first; and those with no estimate yet."""
        started: dict[str, tuple[int, float]] = {}
        finished: dict[tuple[str, str], dict[str, dict]] = {}
        for base in (self.sweep, self.keep):  # the sweep's own copy of a run first
            for d in sorted(Path(base).glob("*/*/s*")) if base is not None else []:
                config, cell, seed = d.parts[-3:]
                try:
                    summary = json.loads((d / rundir.SUMMARY).read_text())
                except (OSError, ValueError):
                    summary = None
                if isinstance(summary, dict) and summary.get("eval"):
                    finished.setdefault((config, cell), {}).setdefault(seed, summary)
                elif (got := kp.checkpoint_progress(d)) is not None:
                    key = f"{config}/{cell}/{seed}"
                    started[key] = max(started.get(key, got), got)
        machines: dict[str, list[str]] = {}
        for base in (self.keep, self.sweep):
            for key, cpus in (run_commits(base, "machines") if base is not None else {}).items():
                machines[key] = list(dict.fromkeys(machines.get(key, []) + cpus))
        return rp.compute_left(left, {k: list(v.values()) for k, v in finished.items()}, started, machines,
                               self.cpu)

    @functools.cached_property
    def cpu(self) -> str:
        """The CPU this sweep trains on (``procstat.cpu_model``), read once: noted for each run it starts,
        and the one whose runs' rates the compute estimate takes first."""
        from bench.procstat import cpu_model

        return cpu_model()

    def request_stop(self, *_):
        self._stop.set()

    def run(self) -> Outcome:
        import shutil

        from bench.results import commit as current_commit

        check_settings(self.sweep, self.opts.settings())
        if self.keep is not None:
            check_settings(self.keep, self.opts.settings(), flag="--keep")
        commit = current_commit()
        res = Outcome()
        todo = []
        restored = 0
        for run, state, args in self.plan():
            if state == "done":
                res.done.append(run)
                self.keep_run(run)
            elif state == "kept":
                self.restore(run)
                res.done.append(run)
                restored += 1
            elif state == "busy":
                res.failed.append((run, "a train of an earlier sweep is still running it"))
                self.say(f"{run.key}: a train of an earlier sweep is still running it; skipped")
            else:
                todo.append((run, state, args))
        if restored:
            self.say(f"restored {restored} kept run(s) from {self.keep}; they are not trained again")
        self.say(f"{len(self.runs)} runs in {self.sweep}: {len(res.done)} finished, {len(todo)} to run, "
                 f"{self.jobs} at a time")
        if todo:
            self.say(left_text(*self.compute_left([r for r, _, _ in todo]), len(todo)).strip())
        running: list[_Child] = []
        old = {}
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                old[s] = signal.signal(s, self.request_stop)
        total = len(todo)
        started = 0
        next_park = time.monotonic() + self.park_every_s
        next_progress = time.monotonic() + self.progress_every_s
        try:
            while (todo or running) and not self._stop.is_set():
                while todo and len(running) < self.jobs and not self._stop.is_set():
                    run, state, args = todo.pop(0)
                    fd = lock(self.lock_path(run))
                    if fd is None:
                        res.failed.append((run, "a train of an earlier sweep is still running it"))
                        continue
                    try:
                        how, from_step = "new", 0
                        if state == "restart":  # died before its first checkpoint: nothing in it to keep
                            shutil.rmtree(run.dir(self.sweep))
                        run.dir(self.sweep).parent.mkdir(parents=True, exist_ok=True)
                        if state == "parked":
                            from_step = self.unpark(run)
                            how = f"resume from step {from_step:,}, parked by an earlier session"
                        elif state == "resume":
                            from_step = kp.checkpoint_step(run.dir(self.sweep)) or 0
                            how = f"resume from step {from_step:,}"
                    except OSError:
                        os.close(fd)
                        raise
                    note_start(self.sweep, run, commit, self.cpu)
                    started += 1
                    self.say(f"{started}/{total} start {run.key} ({how}, {run.steps:,} steps)")
                    running.append(_Child(run, args, self.log_path(run), fd, from_step=from_step))
                for child in list(running):
                    rc = child.poll()
                    if rc is None:
                        continue
                    running.remove(child)
                    child.close()
                    mins = (time.monotonic() - child.t0) / 60
                    state = inspect(child.run, self.sweep)
                    if rc == 0 and state == "done":
                        res.done.append(child.run)
                        ev = json.loads((child.run.dir(self.sweep) / rundir.SUMMARY).read_text())["eval"]
                        self.say(f"done {child.run.key}: {100 * ev['mean_error_m']:.2f} ± "
                                 f"{100 * ev['std_error_m']:.2f} cm, {mins:.1f} min")
                        self.keep_run(child.run)
                    else:
                        why = f"exit {rc}: {child.tail()}"
                        res.failed.append((child.run, why))
                        self.say(f"FAILED {child.run.key} ({why}); log {self.log_path(child.run)}")
                        self.park(child.run)
                if running and time.monotonic() >= next_park:
                    for child in running:
                        self.park(child.run)
                    next_park = time.monotonic() + self.park_every_s
                if running and time.monotonic() >= next_progress:
                    for child in running:
                        self.say(self.progress(child))
                    next_progress = time.monotonic() + self.progress_every_s
                if running or todo:
                    self._stop.wait(self.poll_s)
        finally:
            if running:
                self.say(f"stopping {len(running)} run(s); each writes a checkpoint first")
            for child in running:
                child.terminate()
            for child in running:
                child.stop(self.stop_timeout_s)
            for child in running:
                self.park(child.run)
            for s, h in old.items():
                signal.signal(s, h)
        if self._stop.is_set() and (running or todo):
            res.interrupted = True
            self.say("stopped; the same command continues the sweep from the runs' checkpoints")
        return res


# -- what the page covers ----------------------------------------------------------------------------
def _length(run_dir: Path) -> int | None:
    """The training length of the run (finished, unfinished, kept or parked) at ``run_dir``."""
    try:
        steps = json.loads((run_dir / rundir.SUMMARY).read_text()).get("steps")
        if isinstance(steps, int):
            return steps
    except (OSError, json.JSONDecodeError, AttributeError):
        pass
    return kp.train_steps(run_dir)


def covering(folders: list[Path | None], runs: list[rp.Run], *, steps: int | None = None,
             steps_scale: float = 1.0) -> list[list[rp.Run]]:
    """The plans of the commands that cover ``runs`` and every run of the same lengths found in
    ``folders`` (the sweep folder, its keep): one for ``paper`` and ``recommended``, the union of
    their cells and seeds; one for each group of variants that ran the same cells and seeds.

    The results page is these whole plans, not only what one command asked: a sweep run one cell at a
    time into the same folders then still writes a page with every cell, and the page's commands are
    the ones that make all of it. A variant answers the claims of the cells it ran: a plan of it on
    every cell would count runs nobody needs as not finished.
    """
    found: dict[str, tuple[set[str], set[int]]] = {}

    def add(config: str, cell: str, seed: int) -> None:
        cells, seeds = found.setdefault(config, (set(), set()))
        cells.add(cell)
        seeds.add(seed)

    for r in runs:
        add(r.config, r.cell.name, r.seed)
    for base in folders:
        if base is None or not Path(base).is_dir():
            continue
        for cdir in sorted(p for p in Path(base).iterdir() if p.name in rp.CONFIGS and p.is_dir()):
            for celldir in sorted(p for p in cdir.iterdir() if p.name in rp.CELLS and p.is_dir()):
                for sdir in celldir.iterdir():
                    m = re.fullmatch(r"s(\d+)", sdir.name)
                    if not m or not sdir.is_dir():
                        continue
                    want = rp.plan_runs([cdir.name], [celldir.name], [int(m[1])], steps=steps,
                                        steps_scale=steps_scale)  # none: a cell the variant does not reach
                    if want and _length(sdir) == want[0].steps:
                        add(cdir.name, celldir.name, int(m[1]))
    main = [c for c in rp.CONFIGS if c in found and c not in rp.VARIANTS]
    groups = [(main, set().union(*(found[c][0] for c in main)), set().union(*(found[c][1] for c in main)))]
    by_runs: dict[tuple[frozenset, frozenset], list[str]] = {}
    for v in (v for v in rp.VARIANTS if v in found):
        by_runs.setdefault((frozenset(found[v][0]), frozenset(found[v][1])), []).append(v)
    groups += [(variants, cells, seeds) for (cells, seeds), variants in by_runs.items()]
    plans = [rp.plan_runs(configs, [n for n in rp.CELLS if n in cells], sorted(seeds), steps=steps,
                          steps_scale=steps_scale) for configs, cells, seeds in groups if configs]
    return [p for p in plans if p]


def cover_command(cover: list[rp.Run], argv: list[str]) -> list[str]:
    """The command lines that make the page of ``cover`` (``argv``: the command that ran)."""
    from bench import results

    cells = list(dict.fromkeys(r.cell.name for r in cover))
    configs = list(dict.fromkeys(r.config for r in cover))
    cell_arg = "all" if cells == list(rp.CELLS) else ",".join(cells)
    seed_arg = rp.seed_text({r.seed for r in cover}, sep=",")
    prefix = f"softstewart reproduce --cells {cell_arg}" + (
        "" if configs == ["recommended"] else f" --configs {','.join(configs)}") + f" --seeds {seed_arg}"
    return results.reproducible(prefix, argv, drop=("--out", "--keep", "--cells", "--configs", "--seeds"))


# -- results -----------------------------------------------------------------------------------------
def summaries(sweep: Path, runs: list[rp.Run]) -> dict[tuple[str, str], list[dict]]:
    out: dict[tuple[str, str], list[dict]] = {}
    for run in runs:
        s = json.loads((run.dir(sweep) / rundir.SUMMARY).read_text())
        out.setdefault((run.config, run.cell.name), []).append(s)
    return out


def _setting(sums: dict[tuple[str, str], list[dict]], configs: list[str], variants: list[str] = ()) -> str:
    evals = {}
    for (_config, name), runs in sums.items():
        ev = runs[0]["eval"]
        evals.setdefault(rp.CELLS[name].task, (ev["protocol"], ev["n_segments"], ev["steps_per_setpoint"]))
    parts = [f"{task}: {proto}, {n} setpoints × {steps} steps" for task, (proto, n, steps) in sorted(evals.items())]
    presets = "; ".join(f"`{c}`: presets {', '.join(sorted(set(rp.CONFIGS[c].values())))}{rp.cpu_samples_text(c)}"
                        for c in configs)
    if variants:
        presets += ("; and one-setting variants of recommended ("
                    + ", ".join(f"`{v}`: {rp.VARIANTS[v][0]}" for v in variants)
                    + "), whose runs are in the table of paper's settings and the cells' table only")
    return (
        "The paper's experiments on the simulated rig (its default plant), each run an ordinary "
        "`softstewart train` run directory: single-shot, reset-free training, then the task's evaluation with "
        f"learning and exploration off ({'; '.join(parts)}). Configurations: {presets}."
    )


def run_rows(sweep: Path, runs: list[rp.Run]) -> list[dict]:
    """Every run's figures (results.json), in the plan's order."""
    rows = []
    for run in runs:
        s = json.loads((run.dir(sweep) / rundir.SUMMARY).read_text())
        rows.append({
            "config": run.config, "cell": run.cell.name, "seed": run.seed, "steps": s["steps"],
            "samples": s.get("samples"), "horizon": s.get("horizon"), "device": s.get("device"),
            "fault": s.get("fault"), "eval": s["eval"], "plan_ms_p50": s.get("plan_ms_p50"),
            "plan_ms_p99": s.get("plan_ms_p99"), "train_wall_s": s.get("train_wall_s"),
            "eval_wall_s": s.get("eval_wall_s"),
        })
    return rows


def left_text(seconds: float, unknown: list[rp.Run], n: int) -> str:
    """The sentence on the compute ``n`` unfinished runs still need (the page's, the sweep's start's)."""
    if len(unknown) >= n:
        return " No estimate yet of the compute they need: nothing like them has trained in these folders."
    text = (f" They need about {seconds / 3600:,.1f} h of compute more, one run per core (each at its own "
            "training rate so far, else its cell's or a like cell's, those trained on this CPU first, plus "
            "their evaluations' time)")
    if unknown:
        cells = sorted({f"`{r.config}/{r.cell.name}`" for r in unknown})
        text += f", not counting {len(unknown)} run(s) of {', '.join(cells)}, like none trained yet"
    return text + "."


def machines_note(runs: list[rp.Run], machines: dict[str, list[str]]) -> str:
    """Which CPUs trained the runs, and which runs were resumed on another CPU than they started on: their
    compute adds both machines' wall times, and CPUs of this project's kind train at rates far apart."""
    on: dict[str, int] = {}
    mixed = []
    for run in runs:
        cpus = machines.get(run.key) or ["a CPU not recorded (trained before the sweep noted it)"]
        for m in cpus:
            on[m] = on.get(m, 0) + 1
        if len(cpus) > 1:
            mixed.append(f"`{run.key}` (on {' then '.join(cpus)})")
    text = ("The runs were trained on " + ", ".join(f"{m} ({n} run(s))" for m, n in sorted(on.items()))
            + ": compute per run is that machine's (its training wall time over all its resumes, "
            "plus its last evaluation's)")
    if mixed:
        text += (f"; {len(mixed)} run(s) were resumed on another CPU, so their compute adds the machines' "
                 "times: " + ", ".join(mixed))
    return text + "."


def write_results(sweep: Path, runs: list[rp.Run], configs: list[str], *, record_id: str, commands: list[str],
                  machine_text: str, headline: bool = True, failed: list[tuple[rp.Run, str]] | None = None,
                  unfinished: int = 0, parked: dict[str, int] | None = None,
                  left: tuple[float, list[rp.Run]] | None = None) -> Path:
    """The sweep's record and figures in the results folder; returns the record's path.

    ``unfinished``: the runs of the page's command that are not done yet (the record says so);
    ``parked``: the steps those of them parked in the keep folder got to, by run key; ``left``: the
    compute they still need and those not estimated (``Sweep.compute_left``).
    """
    from bench import results
    from services.runs import figures
    from services.runs.report import _load_run

    sums = summaries(sweep, runs)
    tables, data = rp.tables(sums)
    fig_dir = results.results_dir() / "figures" / record_id
    fig_dir.mkdir(parents=True, exist_ok=True)
    for old in fig_dir.glob("*.png"):  # this record's figures only: drawn afresh below
        old.unlink()
    figs = []
    main = [c for c in configs if c not in rp.VARIANTS]  # a variant's runs are in its table of settings only
    variants = [c for c in configs if c in rp.VARIANTS]
    for config in main:
        loaded = [_load_run(run.dir(sweep)) for run in runs if run.config == config]
        for path, caption in figures.sweep_figures(loaded, fig_dir, prefix=f"{config}-"):
            figs.append({"path": f"figures/{record_id}/{path.name}", "caption": f"`{config}`: {caption}"})
    notes = []
    for (config, name), ss in sorted(sums.items()):
        floor = rp.CELLS[name].min_seeds
        if len(ss) < floor:
            notes.append(f"`{config}/{name}`: {len(ss)} seed(s), below the {floor} the experiment needs "
                         f"(the paper: {rp.PAPER_SEEDS}).")
    notes += data.pop("differences")
    for run, why in failed or []:
        notes.append(f"`{run.key}` failed ({why}); not in the tables.")
    if unfinished:
        many = len(commands) > 1
        notes.append(f"{unfinished} run(s) of the command{'s' if many else ''} below are not finished yet; the "
                     f"tables hold the {len(runs)} that are. The same command{'s continue' if many else ' continues'} "
                     "them" + (
                         ", the parked ones from their checkpoints: " + ", ".join(
                             f"`{k}` at step {n:,}" for k, n in parked.items()) if parked else "") + "."
                     + (left_text(*left, unfinished) if left else ""))
    trained: dict[str, int] = {}
    commits = run_commits(sweep)
    for run in runs:
        for c in commits.get(run.key, []):
            trained[c] = trained.get(c, 0) + 1
    now = results.commit()
    if trained and set(trained) != {now}:
        notes.append("The runs were trained at commit(s) " + ", ".join(
            f"`{c[:12]}{' with uncommitted changes' if c.endswith('+dirty') else ''}` ({n} run(s))"
            for c, n in sorted(trained.items())) + "; the page was made at the commit below.")
    notes.append(machines_note(runs, run_commits(sweep, "machines")))
    return results.record(
        record_id,
        f"The paper's experiments reproduced ({', '.join(f'`{c}`' for c in main)})",
        commands,
        tables,
        machine_text=machine_text,
        order=5,
        setting=_setting(sums, main, variants),
        notes=notes,
        headline=data.pop("table3") if headline else None,
        figures=figs,
        data={"runs": run_rows(sweep, runs), **data},
    )
