"""The in-process `train` on a disk that fills: it pauses, says why, and continues when space returns.

As the bus run does (tests/integration/test_crash.py): the step whose metrics row or checkpoint the disk
refuses waits, and the run goes on from it, every step logged once, no torn line, when there is space.
"""

from __future__ import annotations

import errno
import io
import json
import threading
import types

import pytest

from services.runs.trainer import Interrupted, Trainer
from shared import rundir
from shared.config import load_config, replace
from tests.e2e.test_train_smoke import CountingPD, PointPuckEnv
from tests.integration.test_crash import _fill, tiny_disk

pytestmark = [pytest.mark.timeout(120)]


class FillingEnv(PointPuckEnv):
    """Calls ``on_step(n)`` before each step (the test fills the disk from there)."""

    def __init__(self, cfg, on_step):
        super().__init__(cfg, cfg.sim.seed)
        self.on_step = on_step

    def __getstate__(self):  # the checkpoint pickles the env: not the test's callback
        return {k: v for k, v in self.__dict__.items() if k != "on_step"}

    def step(self, a):
        if self.on_step is not None:
            self.on_step(self.n)
        return super().step(a)


def _cfg(steps):
    return replace(load_config("center"), **{"learner.algo": "pd", "task.train_steps": steps,
                                             "learner.checkpoint_every_steps": 25})


def _trainer(cfg, run_dir, on_step, out):
    return Trainer(cfg, run_dir, eval_steps=5, progress=out, disk_retry_s=0.05,
                   env_factory=lambda c: FillingEnv(c, on_step), agent_factory=lambda c: CountingPD())


def _check_whole(run_dir, steps):
    text = (run_dir / rundir.METRICS).read_text()
    rows = [json.loads(x) for x in text.splitlines()]
    assert text.endswith("\n") and [r["step"] for r in rows] == list(range(steps))  # each once, in order
    assert rundir.latest_checkpoint(run_dir).name == f"ckpt-{steps:09d}"
    assert json.loads((run_dir / rundir.EVAL).read_text())["n_segments"] > 0


def test_a_disk_that_refuses_writes_pauses_the_run_until_it_takes_them(tmp_path, monkeypatch):
    full, ckpt_full = threading.Event(), threading.Event()  # every write refused; checkpoints only
    real_append, real_save = rundir.JsonlWriter._append, rundir.save_checkpoint

    def append(self, data):
        if full.is_set():
            raise OSError(errno.ENOSPC, "No space left on device", str(self.path))
        return real_append(self, data)

    def save(*a, **k):
        if full.is_set() or ckpt_full.is_set():
            raise OSError(errno.EDQUOT, "Disk quota exceeded")
        return real_save(*a, **k)

    monkeypatch.setattr(rundir.JsonlWriter, "_append", append)
    monkeypatch.setattr(rundir, "save_checkpoint", save)
    stepped_while_full = []

    def on_step(n):
        if full.is_set() or ckpt_full.is_set():
            stepped_while_full.append(n)
        if n == 40:  # the row of step 40 is refused
            full.set()
            threading.Timer(0.6, full.clear).start()
        if n == 74:  # the checkpoint after step 74 (at 75) is refused
            ckpt_full.set()
            threading.Timer(0.6, ckpt_full.clear).start()

    out = io.StringIO()
    run = tmp_path / "run"
    summary = _trainer(_cfg(100), run, on_step, out).run()
    assert summary["steps"] == 100 and summary["disk_pauses"] == 2
    assert summary["disk_wait_s"] >= 1.0 and summary["train_wall_s"] < summary["wall_s"] - 1.0
    assert stepped_while_full == []  # nothing stepped while the disk was full: the run waited
    text = out.getvalue()
    assert "paused at step 40: the metrics log cannot be written (No space left on device" in text
    assert "paused at step 75: a checkpoint cannot be written (Disk quota exceeded" in text
    assert text.count("space again after") == 2
    _check_whole(run, 100)


def test_ctrl_c_while_the_disk_is_full_stops_with_the_last_checkpoint_kept(tmp_path):
    t = Trainer(_cfg(10), tmp_path / "run", progress=None, disk_retry_s=0.01)

    def refuse():
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(Interrupted, match="while the disk was full; the last complete checkpoint is kept"):
        t._written("the metrics log", refuse, types.SimpleNamespace(set=True))
    with pytest.raises(OSError, match="Bad file"):  # not the disk: raised as it is
        t._written("x", lambda: (_ for _ in ()).throw(OSError(errno.EBADF, "Bad file descriptor")))


def test_a_real_full_disk_pauses_the_run_and_freeing_space_continues_it(tmp_path):
    with tiny_disk(tmp_path / "disk", "2m") as disk:
        filled = {}

        def on_step(n):
            if n == 30:
                filled["file"] = _fill(disk)
                threading.Timer(1.0, filled["file"].unlink).start()

        out = io.StringIO()
        summary = _trainer(_cfg(80), disk / "run", on_step, out).run()
        assert summary["steps"] == 80 and summary["disk_pauses"] >= 1, out.getvalue()
        # the first write that finds no room (a row fits into the file's last page; a checkpoint does not)
        assert "cannot be written (No space left on device" in out.getvalue()
        assert "space again after" in out.getvalue()
        _check_whole(disk / "run", 80)


def test_a_fresh_run_on_a_full_disk_is_refused_with_a_clear_message(tmp_path):
    from services.runs.trainer import TrainError

    with tiny_disk(tmp_path / "disk", "1m") as disk:
        _fill(disk)
        with pytest.raises(TrainError, match="cannot start, its files cannot be written"):
            _trainer(_cfg(10), disk / "run", None, None).run()
