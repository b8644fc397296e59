"""Kept runs (services/runs/keep.py): the compact copy a sweep commits beside its record, and what a later
sweep makes of it."""

from __future__ import annotations

import gzip
import json
import shutil

import numpy as np
import pytest

from services.runs import keep as kp
from services.runs import reproduce as rp
from services.runs import sweep as sw
from shared import rundir
from shared.config import load_config, replace, to_toml
from tests.unit.test_reproduce import _write_run


def _finished_run(path, steps, cfg=None, seed=0):
    """A finished run directory of ``steps`` training steps (a noisy log, a checkpoint, a summary)."""
    cfg = replace(cfg or load_config("center"), **{"learner.algo": "mppi", "learner.seed": seed})
    _write_run(path, cfg, 0.01)
    rng = np.random.default_rng(seed)
    r, (px, py), (ax, ay) = -1.0 + 0.1 * rng.standard_normal(steps), 0.05 * rng.standard_normal((2, steps)), \
        rng.standard_normal((2, steps))
    lines = [f'{{"step":{k},"reward":{r[k]:.5f},"puck_xy_m":[{px[k]:.5f},{py[k]:.5f}],"setpoint_xy_m":[0.0,0.0],'
             f'"action":[{ax[k]:.4f},{ay[k]:.4f}],"alpha":0.1,"plan_ms":1.234'
             + (',"fault":"cut"' if k == steps // 2 else "") + "}\n" for k in range(steps)]
    (path / rundir.METRICS).write_text("".join(lines))
    (path / rundir.CHECKPOINTS / "ckpt-000000010").mkdir(parents=True)
    (path / rundir.CHECKPOINTS / "ckpt-000000010" / rundir.AGENT_FILE).write_bytes(b"x" * 1000)
    ev = json.loads((path / rundir.EVAL).read_text())
    rundir.write_json(path / rundir.SUMMARY, {"steps": steps, "seed": seed, "eval": ev, "run_dir": str(path)})
    return path  # (a summary.json as the trainer wrote it before it left its run_dir out)


def test_a_kept_long_run_is_small_and_draws_the_same_curves(tmp_path):
    from services.runs import figures
    from services.runs.report import _load_run, make_report

    src = _finished_run(tmp_path / "run", 100_000)
    dest = kp.keep_run(src, tmp_path / "kept" / "recommended" / "center-mppi" / "s0")
    assert sorted(p.name for p in dest.iterdir()) == sorted([*kp.AS_IS, rundir.SUMMARY, rundir.METRICS_GZ])
    assert (dest / rundir.METRICS_GZ).stat().st_size < 200_000  # and no checkpoints
    for name in kp.AS_IS:
        assert (dest / name).read_bytes() == (src / name).read_bytes()
    # the summary as it was, but for the path of the machine that trained it (kept copies go into git)
    summary = json.loads((src / rundir.SUMMARY).read_text())
    assert str(tmp_path) not in (dest / rundir.SUMMARY).read_text()
    assert json.loads((dest / rundir.SUMMARY).read_text()) == {k: summary[k] for k in ("steps", "seed", "eval")}
    assert kp.same(src, dest)  # so a later sweep does not keep it again
    assert not list(dest.parent.glob(".tmp-*"))

    full, kept = _load_run(src), _load_run(dest)
    assert kept["block"] == 10 and len(kept["rewards"]) == 10_000
    assert kept["faults"] == full["faults"] == [(50_000, "cut")]  # the fault's own step, not its block's
    assert np.mean(kept["rewards"]) == pytest.approx(np.mean(full["rewards"]), abs=1e-5)
    assert np.mean(figures.position_reward(kept)) == pytest.approx(np.mean(figures.position_reward(full)), rel=1e-4)
    # the reward band over seeds of a kept run and a per-step one lies on the per-step one's
    s, m, _ = figures.band([(full["steps"], full["rewards"]), (kept["steps"], kept["rewards"])])
    s1, m1, _ = figures.band([(full["steps"], full["rewards"])])
    assert s.max() >= 99_990 and np.max(np.abs(m - m1)) < 0.01
    files = {p.name for p in make_report([dest], tmp_path / "report")}
    assert {"reward.png", "eval_paths.png", "table.md"} <= files



def test_a_short_run_keeps_every_step_and_a_cut_gzip_keeps_what_came_before(tmp_path):
    src = _finished_run(tmp_path / "run", 300)
    dest = kp.keep_run(src, tmp_path / "kept")
    rows = rundir.read_jsonl(dest / rundir.METRICS_GZ)
    assert [r["step"] for r in rows] == list(range(300)) and all(r["n"] == 1 for r in rows)
    assert [r["reward"] for r in rows] == [r["reward"] for r in rundir.read_jsonl(src / rundir.METRICS)]
    data = (dest / rundir.METRICS_GZ).read_bytes()
    again = kp.keep_run(src, tmp_path / "again")  # the same run kept again: the same bytes (nothing for git)
    assert (again / rundir.METRICS_GZ).read_bytes() == data
    (tmp_path / "cut.jsonl.gz").write_bytes(data[: len(data) // 2])
    cut = rundir.read_jsonl(tmp_path / "cut.jsonl.gz")
    assert 0 < len(cut) < 300 and cut == rows[: len(cut)]
    assert gzip.decompress(data).count(b"\n") == 300


def test_a_run_missing_a_file_is_not_kept_at_all(tmp_path):
    src = _finished_run(tmp_path / "run", 50)
    (src / rundir.EVAL_TRAJ).unlink()
    with pytest.raises(OSError):
        kp.keep_run(src, tmp_path / "kept" / "s0")
    assert not (tmp_path / "kept" / "s0").exists() and not list((tmp_path / "kept").iterdir())


def test_a_later_sweep_restores_kept_runs_of_its_length_and_trains_the_rest(tmp_path):
    runs = rp.plan_runs(["recommended"], ["center-mppi"], [0, 1, 2], steps=50)
    keep = tmp_path / "keep"
    first = tmp_path / "first"
    for run in runs[:2]:
        _finished_run(run.dir(first), 50, seed=run.seed)
    sw.note_start(first, runs[0], "abc123")
    other = rp.plan_runs(["recommended"], ["center-mppi"], [2], steps=60)[0]
    _finished_run(other.dir(tmp_path / "long"), 60, seed=2)
    s1 = sw.Sweep(first, runs[:2], rp.Options(), stream=None, keep=keep)
    sw.check_settings(keep, rp.Options().settings(), flag="--keep")  # as the sweep's run() does first
    for run in runs[:2]:
        s1.keep_run(run)
    kp.keep_run(other.dir(tmp_path / "long"), runs[2].dir(keep))  # seed 2 kept with 60 steps, not the plan's 50

    fresh = tmp_path / "fresh"
    s2 = sw.Sweep(fresh, runs, rp.Options(), stream=None, keep=keep)
    assert [state for _, state, _ in s2.plan()] == ["kept", "kept", "fresh"]
    for run in runs[:2]:
        s2.restore(run)
        assert sw.inspect(run, fresh) == "done"
        assert kp.same(run.dir(first), run.dir(fresh))  # the summary kept, as trained
    assert sw.run_commits(fresh) == {runs[0].key: ["abc123"]}  # the record still says which code trained it
    assert [state for _, state, _ in s2.plan()] == ["done", "done", "fresh"]

    _finished_run(runs[2].dir(fresh), 50, seed=2)
    s2.keep_run(runs[2])  # a kept run of another length is another sweep's: it is not replaced
    assert json.loads((runs[2].dir(keep) / rundir.SUMMARY).read_text())["steps"] == 60
    with pytest.raises(rp.ReproduceError, match="--keep"):
        sw.Sweep(tmp_path / "x", runs, rp.Options(samples=64), stream=None, keep=keep).plan()


def test_git_does_not_ignore_the_kept_runs():
    import subprocess
    from pathlib import Path

    from bench import results

    if shutil.which("git") is None:
        pytest.skip("no git")
    repo = Path(sw.REPO)
    kept = (results.RESULTS / "runs" / "reproduce" / "recommended" / "center-mppi" / "s0").relative_to(repo)
    paths = [str(kept / name) for name in (*kp.AS_IS, rundir.SUMMARY, rundir.METRICS_GZ)] + [
        str(kept.parents[2] / sw.SWEEP_FILE)]
    r = subprocess.run(["git", "check-ignore", *paths], cwd=repo, capture_output=True, text=True, timeout=30)
    if r.returncode == 128:
        pytest.skip(f"not a git checkout: {r.stderr.strip()}")
    assert r.returncode == 1 and r.stdout == "", f"ignored: {r.stdout}"


def _unfinished_run(path, steps, at, cfg=None):
    """A run directory of ``steps`` steps killed after step ``at + 4``, its checkpoint at ``at``."""
    cfg = replace(cfg or load_config("center"), **{"learner.algo": "mppi", "task.train_steps": steps})
    path.mkdir(parents=True)
    (path / rundir.CONFIG).write_text(to_toml(cfg))
    rows = [f'{{"step":{k},"reward":-1.0,"puck_xy_m":[0.0,0.0],"setpoint_xy_m":[0.0,0.0]}}\n' for k in range(at + 5)]
    size = len("".join(rows[:at]).encode())
    (path / rundir.METRICS).write_text("".join(rows))
    rundir.save_checkpoint(path, at, lambda p: p.write_bytes(b"agent-%d" % at), {"metrics_bytes": size},
                           {"rng": at})
    return path, size


def test_a_kept_run_restored_twice_is_copied_once(tmp_path):
    # two sweeps sharing a folder both restore the kept runs when they stop; the second must not replace
    # the directory the first is reading (FileNotFoundError on its summary.json before)
    run = rp.plan_runs(["recommended"], ["center-mppi"], [0], steps=50)[0]
    keep, fresh = tmp_path / "keep", tmp_path / "fresh"
    _finished_run(run.dir(tmp_path / "first"), 50)
    sw.Sweep(tmp_path / "first", [run], rp.Options(), stream=None, keep=keep).keep_run(run)
    s = sw.Sweep(fresh, [run], rp.Options(), stream=None, keep=keep)
    assert s.finished(run)
    marker = run.dir(fresh) / "read-by-the-other-sweep"
    marker.write_text("x")
    s.restore(run)
    assert marker.is_file() and sw.inspect(run, fresh) == "done"
    assert not (run.dir(fresh).parent / f".tmp-{run.dir(fresh).name}").exists()


def test_an_unfinished_run_is_parked_and_a_fresh_machine_resumes_it_from_there(tmp_path):
    run = rp.plan_runs(["recommended"], ["center-mppi"], [0], steps=50)[0]
    first, keep, fresh = tmp_path / "first", tmp_path / "keep", tmp_path / "fresh"
    src, size = _unfinished_run(run.dir(first), 50, 20)
    sw.note_start(first, run, "abc123", "CPU A (family 25, model 1)")
    s1 = sw.Sweep(first, [run], rp.Options(), stream=None, keep=keep)
    sw.check_settings(keep, rp.Options().settings(), flag="--keep")
    s1.park(run)
    dest = run.dir(keep)
    assert kp.parked_step(dest, 50) == 20 and kp.parked_step(dest, 60) is None  # another length: not this run's
    assert gzip.decompress((dest / rundir.METRICS_GZ).read_bytes()) == (src / rundir.METRICS).read_bytes()[:size]
    assert kp.park_run(src, dest) is None  # that step is parked already
    assert kp.kept_summary(dest) is None  # parked is not finished

    s2 = sw.Sweep(fresh, [run], rp.Options(), stream=None, keep=keep)
    [(_, state, args)] = s2.plan()
    assert state == "parked" and args[args.index("--resume") + 1] == str(run.dir(fresh))
    assert s2.unpark(run) == 20
    got = run.dir(fresh)
    assert (got / rundir.METRICS).read_bytes() == (src / rundir.METRICS).read_bytes()[:size]  # the log to the step
    ck = rundir.latest_checkpoint(got)
    assert ck.name == "ckpt-000000020" and (ck / rundir.AGENT_FILE).read_bytes() == b"agent-20"
    assert rundir.open_checkpoint(ck).state() == {"rng": 20}
    assert sw.run_commits(fresh) == {run.key: ["abc123"]}  # which code trained it so far, and on what
    assert sw.run_commits(fresh, "machines") == {run.key: ["CPU A (family 25, model 1)"]}
    assert sw.inspect(run, fresh) == "resume" and s2.plan()[0][1] == "resume"  # the sweep's own copy now

    # the sweep folder got further than what is parked: its own checkpoint wins
    rundir.save_checkpoint(got, 30, lambda p: p.write_bytes(b"agent-30"), {"metrics_bytes": size})
    assert s2.plan()[0][1] == "resume"
    # once the run is finished, its kept copy replaces the parked one
    shutil.rmtree(got)
    _finished_run(got, 50)
    s2.keep_run(run)
    assert kp.parked_step(dest) is None and kp.usable(kp.kept_summary(dest), 50)
    assert not (dest / rundir.CHECKPOINTS).exists()


def test_a_run_without_a_checkpoint_is_not_parked(tmp_path):
    run = rp.plan_runs(["recommended"], ["center-mppi"], [0], steps=50)[0]
    d = run.dir(tmp_path / "sweep")
    d.mkdir(parents=True)
    (d / rundir.CONFIG).write_text("")
    sw.Sweep(tmp_path / "sweep", [run], rp.Options(), stream=None, keep=tmp_path / "keep").park(run)
    assert not run.dir(tmp_path / "keep").exists()


def test_the_page_covers_every_finished_run_of_its_folders_not_only_the_asked_cells(tmp_path):
    sweep, keep = tmp_path / "sweep", tmp_path / "keep"
    asked = rp.plan_runs(["recommended"], ["arbitrary-mppi"], [0], steps=50)
    earlier = rp.plan_runs(["recommended"], ["center-mppi", "center-sac"], [0, 1, 2], steps=50)
    for run in earlier[:3]:  # center-mppi, three seeds: finished in the sweep folder
        _finished_run(run.dir(sweep), 50, seed=run.seed)
    kp.keep_run(_finished_run(tmp_path / "k", 50), earlier[3].dir(keep))  # center-sac s0: kept only
    _unfinished_run(earlier[4].dir(keep), 50, 20)  # center-sac s1: parked
    _finished_run(rp.plan_runs(["recommended"], ["center-maxdiff"], [7], steps=60)[0].dir(sweep), 60)  # other length
    (cover,) = sw.covering([sweep, keep], asked, steps=50)
    assert [r.key for r in cover] == [f"recommended/{c}/s{s}" for c in ("center-mppi", "center-sac", "arbitrary-mppi")
                                      for s in (0, 1, 2)]
    s = sw.Sweep(sweep, asked, rp.Options(), stream=None, keep=keep)
    sw.check_settings(keep, rp.Options().settings(), flag="--keep")
    assert [r.key for r in cover if s.finished(r)] == [r.key for r in earlier[:4]]  # the kept one restored
    assert sw.inspect(earlier[3], sweep) == "done" and not s.finished(earlier[4])
    assert sw.cover_command(cover, ["--cells", "arbitrary-mppi", "--seeds", "0", "--jobs", "2", "--out", "x"]) == [
        "softstewart reproduce --cells center-mppi,center-sac,arbitrary-mppi --seeds 0-2 --jobs 2"]
    every = rp.plan_runs(["paper", "recommended"], list(rp.CELLS), [0, 2], steps=50)
    assert sw.cover_command(every, ["--steps", "50"]) == [
        "softstewart reproduce --cells all --configs paper,recommended --seeds 0,2 --steps 50"]


def test_a_variant_is_covered_on_the_cells_it_ran_not_on_every_cell(tmp_path):
    sweep = tmp_path / "sweep"
    for run in rp.plan_runs(["recommended"], ["center-mppi", "arbitrary-sac"], [0], steps=50):
        _finished_run(run.dir(sweep), 50, seed=run.seed)
    # two variants on the buckled claim's cells (one seed of one parked), one on two centre cells and SAC's
    for v, cells in (("rec-no-bursts", ["center-mppi", "fault-buckle-mppi"]),
                     ("rec-paper-k", ["center-mppi", "fault-buckle-mppi"]),
                     ("rec-updates5", ["center-mppi", "center-sac", "center-maxdiff"])):
        for run in rp.plan_runs([v], cells, [0, 1], steps=50):
            _finished_run(run.dir(sweep), 50, seed=run.seed)
    parked = rp.plan_runs(["rec-no-bursts"], ["fault-buckle-mppi"], [2], steps=50)[0]
    _unfinished_run(parked.dir(sweep), 50, 20)
    _finished_run(sweep / "rec-paper-k" / "center-sac" / "s0", 50)  # a run of a cell the variant does not reach
    covers = sw.covering([sweep], [], steps=50)
    assert [sorted({r.key.rsplit("/", 1)[0] for r in plan}) for plan in covers] == [
        ["recommended/arbitrary-sac", "recommended/center-mppi"],
        ["rec-paper-k/center-mppi", "rec-paper-k/fault-buckle-mppi"],
        # updates per step reach the planners only: the variant trains no SAC of its own
        ["rec-updates5/center-maxdiff", "rec-updates5/center-mppi"],
        ["rec-no-bursts/center-mppi", "rec-no-bursts/fault-buckle-mppi"],
    ]
    assert [len(plan) for plan in covers] == [2, 4, 4, 6]  # no-bursts' seed 2 on its own cells, not on every cell
    assert [line for plan in covers for line in sw.cover_command(plan, ["--steps", "50"])] == [
        "softstewart reproduce --cells center-mppi,arbitrary-sac --seeds 0 --steps 50",
        "softstewart reproduce --cells center-mppi,fault-buckle-mppi --configs rec-paper-k --seeds 0,1 --steps 50",
        "softstewart reproduce --cells center-mppi,center-maxdiff --configs rec-updates5 --seeds 0,1 --steps 50",
        "softstewart reproduce --cells center-mppi,fault-buckle-mppi --configs rec-no-bursts --seeds 0-2 --steps 50",
    ]
    # variants that ran the same cells and seeds share one command
    _finished_run(rp.plan_runs(["rec-paper-k"], ["fault-buckle-mppi"], [2], steps=50)[0].dir(sweep), 50, seed=2)
    _finished_run(rp.plan_runs(["rec-paper-k"], ["center-mppi"], [2], steps=50)[0].dir(sweep), 50, seed=2)
    assert sw.cover_command(sw.covering([sweep], [], steps=50)[1], []) == [
        "softstewart reproduce --cells center-mppi,fault-buckle-mppi --configs rec-paper-k,rec-no-bursts --seeds 0-2"]


def test_the_committed_kept_runs_name_no_path_of_the_machine_that_trained_them():
    from bench import results

    summaries = sorted((results.RESULTS / "runs").rglob(rundir.SUMMARY))
    assert summaries, "no kept runs committed"
    for p in summaries:
        text = p.read_text()
        assert not set(json.loads(text)) & set(kp.MACHINE_KEYS) and '"/' not in text, p
