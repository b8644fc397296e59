"""`softstewart reproduce` end to end on a tiny budget: real `train` subprocesses on the sim, the results
page and figures it writes (into a scratch results folder), a second call that skips the finished runs,
the kept copies a sweep in a fresh folder reuses, and a stopped sweep that records what finished and keeps
its runs' checkpoints, parked for a later session on a fresh machine."""

from __future__ import annotations

import json
import signal
import time

import pytest

from shared.rundir import latest_checkpoint, read_jsonl
from tests.procs import Proc, run_cli

TINY = ["--seeds", "0", "--samples", "32", "--horizon", "5", "--eval-steps", "5",
        "--set", "task.eval_grid_points=7"]
#: a kept run's files (services/runs/keep.py): no checkpoints, no logs
KEPT_FILES = ["config.toml", "eval.json", "eval_traj.npz", "metrics.jsonl.gz", "summary.json"]


@pytest.mark.slow
def test_reproduce_runs_two_cells_writes_the_page_and_skips_finished_runs(tmp_path):
    results = tmp_path / "results"
    env = {"SOFTSTEWART_RESULTS_DIR": str(results)}
    sweep = tmp_path / "sweep"
    args = ["reproduce", "--cells", "center-mppi,arbitrary-sac", "--steps", "40", "--jobs", "2",
            "--out", str(sweep), *TINY]
    r = run_cli(*args, timeout=240, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "2 to run, 2 at a time" in r.stderr

    for cell in ("center-mppi", "arbitrary-sac"):
        run = sweep / "recommended" / cell / "s0"
        summary = json.loads((run / "summary.json").read_text())
        assert summary["steps"] == 40 and summary["seed"] == 0
        assert (run / "eval_traj.npz").is_file() and latest_checkpoint(run) is not None
    assert json.loads((sweep / "recommended" / "arbitrary-sac" / "s0" / "eval.json").read_text())["n_segments"] == 7

    trained = json.loads((sweep / "sweep.json").read_text())["runs"]  # the commit each run was trained at
    assert sorted(trained) == ["recommended/arbitrary-sac/s0", "recommended/center-mppi/s0"]
    assert all(len(c) == 1 and len(c[0]) >= 40 for c in trained.values())
    from bench.procstat import cpu_model

    cpus = json.loads((sweep / "sweep.json").read_text())["machines"]  # and the CPU it was trained on
    assert cpus == {k: [cpu_model()] for k in trained}

    rec = json.loads((results / "records" / "reproduce.json").read_text())
    assert [r["cell"] for r in rec["runs"]] == ["center-mppi", "arbitrary-sac"]
    assert any(f"trained on {cpu_model()} (2 run(s))" in n for n in rec["notes"]), rec["notes"]
    assert rec["commands"][0].startswith("softstewart reproduce --cells center-mppi,arbitrary-sac")
    assert str(tmp_path) not in json.dumps(rec["commands"])  # no path of this machine in the record
    t3 = rec["tables"][rec["headline"]]
    rows = {(row["task"], row["algo"]): row for row in t3["rows"]}
    assert rows[("center", "NN-MPPI")]["paper_err"] == 1.98 and rows[("arbitrary", "SAC")]["paper_err"] == 6.51
    ran = {f"{r['config']}/{r['cell']}": r["eval"]["mean_error_m"] for r in rec["runs"]}
    assert rows[("center", "NN-MPPI")]["err"] == pytest.approx(100 * ran["recommended/center-mppi"])

    page = (results / "results.md").read_text()
    assert "Table III beside the paper" in page and "| recommended | arbitrary | SAC |" in page
    figs = {f["path"] for f in rec["figures"]}
    assert figs == {f"figures/reproduce/recommended-{n}.png"
                    for n in ("rewards-center", "rewards-arbitrary", "corner-paths", "grid-heatmap")}
    for f in figs:
        assert (results / f).stat().st_size > 10_000 and f"]({f})" in page
    assert json.loads((results / "results.json").read_text())["records"][0]["id"] == "reproduce"

    first = {c: (sweep / "recommended" / c / "s0" / "summary.json").stat().st_mtime_ns
             for c in ("center-mppi", "arbitrary-sac")}
    r = run_cli(*args, timeout=120, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "2 finished, 0 to run" in r.stderr and "start" not in r.stderr
    for c, mtime in first.items():
        assert (sweep / "recommended" / c / "s0" / "summary.json").stat().st_mtime_ns == mtime
    assert json.loads((results / "records" / "reproduce.json").read_text())["runs"] == rec["runs"]

    # each finished run was kept beside the record, without its checkpoints
    kept = results / "runs" / "reproduce"
    for c in ("center-mppi", "arbitrary-sac"):
        assert sorted(p.name for p in (kept / "recommended" / c / "s0").iterdir()) == KEPT_FILES
        for d in (kept, sweep):  # nor a path of this machine in the summaries committed
            assert str(tmp_path) not in (d / "recommended" / c / "s0" / "summary.json").read_text()
    # a later session: a fresh sweep folder, the same kept runs; nothing is trained and the page is the same
    fresh = [a if a != str(sweep) else str(tmp_path / "fresh") for a in args]
    r = run_cli(*fresh, "--dry-run", timeout=60, env=env)
    assert r.returncode == 0 and r.stdout.splitlines() == [
        "recommended/center-mppi/s0\tkept\t", "recommended/arbitrary-sac/s0\tkept\t"], r.stdout + r.stderr
    r = run_cli(*fresh, timeout=120, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "restored 2 kept run(s)" in r.stderr and "0 to run" in r.stderr and "start" not in r.stderr
    again = json.loads((results / "records" / "reproduce.json").read_text())
    assert again["tables"] == rec["tables"] and again["runs"] == rec["runs"]
    assert {f["path"] for f in again["figures"]} == figs
    r = run_cli("report", str(kept / "recommended" / "arbitrary-sac" / "s0"), "--out", str(tmp_path / "report"),
                timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    assert {"reward.png", "eval_paths.png", "mse_heatmap.png"} <= {p.name for p in (tmp_path / "report").iterdir()}


@pytest.mark.slow
def test_a_stopped_sweep_records_what_finished_keeps_its_runs_checkpoints_and_continues_them(tmp_path):
    sweep = tmp_path / "sweep"
    results = tmp_path / "results"
    env = {"SOFTSTEWART_RESULTS_DIR": str(results)}
    args = ["reproduce", "--cells", "center-mppi,center-sac", "--steps", "200", "--out", str(sweep), *TINY]
    proc = Proc(*args, env=env, name="reproduce")
    first = sweep / "recommended" / "center-mppi" / "s0"
    run = sweep / "recommended" / "center-sac" / "s0"
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and len(list(read_jsonl(run / "metrics.jsonl"))) < 20:
            time.sleep(0.2)
        assert len(list(read_jsonl(run / "metrics.jsonl"))) >= 20, proc.output()[-3000:]
        proc.signal(signal.SIGINT)  # as Ctrl-C at the terminal: only the sweep gets it
        assert proc.wait(120) == 130, proc.output()[-3000:]
        assert "stopping 1 run(s)" in proc.output()
    finally:
        proc.stop()
    # the run that finished before the stop is on the page, the other one named as not finished
    assert (first / "summary.json").is_file()
    rec = json.loads((results / "records" / "reproduce.json").read_text())
    assert [r["cell"] for r in rec["runs"]] == ["center-mppi"]
    assert any("1 run(s) of the command below are not finished yet" in n for n in rec["notes"]), rec["notes"]
    assert (results / "runs" / "reproduce" / "recommended" / "center-mppi" / "s0" / "metrics.jsonl.gz").is_file()
    ck = latest_checkpoint(run)
    assert ck is not None, proc.output()[-3000:]
    step = json.loads((ck / "meta.json").read_text())["step"]
    assert 20 <= step < 200 and step == len(list(read_jsonl(run / "metrics.jsonl")))  # no logged step lost
    assert any(f"`recommended/center-sac/s0` at step {step:,}" in n for n in rec["notes"]), rec["notes"]
    assert any("They need about" in n and "h of compute more" in n and "not counting" not in n
               for n in rec["notes"]), rec["notes"]  # the stopped run's own rate estimates it
    assert not (run / "summary.json").exists()
    r = run_cli(*args, "--dry-run", timeout=60, env=env)
    assert r.returncode == 0, r.stderr
    assert f"recommended/center-sac/s0\tresume\tsoftstewart train --json --resume {run} --steps 200" in r.stdout
    assert "recommended/center-mppi/s0\tdone\t" in r.stdout
    assert "They need about" in r.stderr, r.stderr  # the stopped run's rest, at its own rate
    changed = [a if a != "32" else "64" for a in args]  # --samples 64: not what the sweep started with
    r = run_cli(*changed, "--dry-run", timeout=60, env=env)
    assert r.returncode == 2 and "started with other settings" in r.stderr

    # the stopped run's checkpoint is parked beside the kept runs: a later session on a fresh machine
    # (a fresh sweep folder, the committed keep) goes on from it instead of from step 0
    parked = results / "runs" / "reproduce" / "recommended" / "center-sac" / "s0"
    assert latest_checkpoint(parked).name == ck.name and not (parked / "summary.json").exists()
    assert f"parked recommended/center-sac/s0 at step {step:,}" in proc.output()
    fresh = [a if a != str(sweep) else str(tmp_path / "fresh") for a in args]
    r = run_cli(*fresh, timeout=240, env=env)  # the same command continues the run from its checkpoint
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"(resume from step {step:,}, parked by an earlier session, 200 steps)" in r.stderr
    assert "They need about" in r.stderr and "h of compute more" in r.stderr  # at the parked run's rate
    run = tmp_path / "fresh" / "recommended" / "center-sac" / "s0"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["resumed_from"] == step and summary["steps"] == 200
    assert [rec["step"] for rec in read_jsonl(run / "metrics.jsonl")] == list(range(200))
    assert (parked / "summary.json").is_file() and not (parked / "checkpoints").exists()  # kept now, not parked
    rec = json.loads((results / "records" / "reproduce.json").read_text())
    assert [r["cell"] for r in rec["runs"]] == ["center-mppi", "center-sac"]
    assert not any("not finished" in n for n in rec["notes"])


@pytest.mark.parametrize(
    "args, message",
    [
        (["--cells", "center-ppo"], "unknown cell 'center-ppo'"),
        (["--configs", "fancy"], "unknown configuration 'fancy'"),
        (["--seeds", "x"], "--seeds takes integers"),
        (["--set", "learner.nope=1"], "unknown field `nope`"),
        (["--jobs", "0"], "--jobs must be >= 1"),
    ],
)
def test_bad_input_gives_one_line_and_exit_2_before_any_run(tmp_path, args, message):
    r = run_cli("reproduce", "--out", str(tmp_path / "sweep"), "--dry-run", *args, timeout=60)
    assert r.returncode == 2 and message in r.stderr, r.stderr
    assert not (tmp_path / "sweep").exists()
