"""The reproduce sweep's pure part (cells, run naming and state, train commands, findings) and its
figures and record drawn from run directories written here."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from bench import results
from services.runs import reproduce as rp
from services.runs import sweep as sw
from shared import rundir
from shared.config import load_config, replace, to_toml

# -- choosing and naming -----------------------------------------------------------------------


def test_cells_and_sets_expand_in_order_and_unknown_names_are_named():
    assert rp.parse_names("faults,center-mppi", list(rp.CELLS), "cell", rp.CELL_SETS) == [
        "fault-buckle-mppi", "fault-buckle-maxdiff", "fault-cut-mppi", "fault-cut-maxdiff", "center-mppi"]
    assert set(rp.parse_names("all", list(rp.CELLS), "cell", rp.CELL_SETS)) == set(rp.CELLS)
    with pytest.raises(rp.ReproduceError, match="unknown cell 'center-ppo'.*center-mppi"):
        rp.parse_names("center-ppo", list(rp.CELLS), "cell", rp.CELL_SETS)
    assert rp.parse_seeds("0-4") == [0, 1, 2, 3, 4] and rp.parse_seeds("3,0-1,3") == [3, 0, 1]
    with pytest.raises(rp.ReproduceError, match="--seeds"):
        rp.parse_seeds("a")


def test_the_cells_are_the_papers_experiments():
    c = rp.CELLS
    assert (c["center-mppi"].steps, c["center-sac"].steps, c["arbitrary-maxdiff"].steps) == (10_000, 50_000, 100_000)
    assert (c["fault-cut-maxdiff"].fault, c["fault-cut-maxdiff"].fault_at) == ("cut", 5_000)
    assert c["nocurriculum-maxdiff"].task == "arbitrary" and c["arbitrary-sac"].min_seeds == 2


def test_plan_scales_lengths_keeps_faults_at_mid_run_and_names_runs():
    runs = rp.plan_runs(["recommended", "paper"], ["center-maxdiff", "fault-buckle-mppi"], [0, 1], steps_scale=0.1)
    assert [r.key for r in runs[:4]] == ["recommended/center-maxdiff/s0", "recommended/center-maxdiff/s1",
                                         "recommended/fault-buckle-mppi/s0", "recommended/fault-buckle-mppi/s1"]
    assert len(runs) == 8 and {r.steps for r in runs} == {1000}
    assert {r.fault_at for r in runs if r.cell.fault} == {500} and {r.fault_at for r in runs if not r.cell.fault} == {0}
    assert runs[2].dir("sw").as_posix() == "sw/recommended/fault-buckle-mppi/s0"
    tiny = rp.plan_runs(["recommended"], ["fault-cut-mppi", "arbitrary-sac"], [0], steps=40)
    assert [(r.steps, r.fault_at) for r in tiny] == [(40, 20), (40, 0)]
    with pytest.raises(rp.ReproduceError, match="unknown configuration"):
        rp.plan_runs(["fancy"], ["center-mppi"], [0])


def test_configurations_name_presets_and_a_missing_one_is_reported():
    assert rp.missing_presets(["recommended"], ["center-mppi", "arbitrary-sac"], ["center", "arbitrary"]) == []
    assert rp.missing_presets(["paper"], ["arbitrary-sac"], ["center", "arbitrary"]) == ["paper-arbitrary"]


def test_train_arguments_for_a_new_and_a_resumed_run(tmp_path):
    run = rp.plan_runs(["recommended"], ["fault-cut-mppi"], [3], steps=400)[0]
    opts = rp.Options(samples=64, eval_steps=5, threads=1, sets={"task.eval_grid_points": 7})
    new = rp.train_args(run, tmp_path / "r", "fresh", opts)
    assert new[:2] == ["train", "--json"]
    text = " ".join(new)
    for part in ("--algo mppi", "--task center", "--preset center", "--seed 3", "--steps 400",
                 f"--out {tmp_path / 'r'}", "--fault-at 200 --fault cut", "--samples 64",
                 "--set task.eval_grid_points=7", "--threads 1", "--eval-steps 5"):
        assert part in text, part
    again = rp.train_args(run, tmp_path / "r", "resume", opts)
    assert again == ["train", "--json", "--resume", str(tmp_path / "r"), "--steps", "400", "--threads", "1",
                     "--eval-steps", "5"]
    nocur = rp.plan_runs(["paper"], ["nocurriculum-maxdiff"], [0])[0]
    assert "task.curriculum_steps=0" in rp.train_args(nocur, tmp_path, "fresh", rp.Options())
    assert "paper-arbitrary" in rp.train_args(nocur, tmp_path, "fresh", rp.Options())


def test_the_papers_arbitrary_runs_plan_with_one_cores_k_on_a_cpu_and_table_twos_on_a_gpu(tmp_path):
    from services.runs.cli import resolve_config

    def k(config, cell, **opts):
        args = rp.train_args(rp.plan_runs([config], [cell], [0])[0], tmp_path, "fresh", rp.Options(**opts))
        told = int(args[args.index("--samples") + 1]) if "--samples" in args else None
        sets = dict(a.split("=", 1) for a, flag in zip(args[1:], args[:-1], strict=True) if flag == "--set")
        cfg = resolve_config(task=rp.CELLS[cell].task, preset=rp.CONFIGS[config][rp.CELLS[cell].task], algo=None,
                             steps=None, seed=None, samples=told, horizon=None, device=None, config_file=None,
                             sets={key: int(v) for key, v in sets.items() if key == "learner.samples"})
        return cfg.learner.samples

    assert k("paper", "arbitrary-mppi") == k("paper", "nocurriculum-maxdiff") == rp.CPU_SAMPLES["paper", "arbitrary"]
    assert k("paper", "arbitrary-mppi", device="cuda") == 4096  # Table II's, where a GPU plans it
    assert k("paper", "center-mppi") == k("paper", "fault-cut-maxdiff") == 4096  # affordable on a CPU as written
    assert k("recommended", "arbitrary-mppi") == 512
    # the variant with paper's K plans what paper plans, on a CPU and on a GPU
    assert k("rec-paper-k", "arbitrary-mppi") == 1024 and k("rec-paper-k", "center-mppi") == 4096
    assert k("rec-paper-k", "arbitrary-mppi", device="cuda") == 4096
    sac = rp.train_args(rp.plan_runs(["paper"], ["arbitrary-sac"], [0])[0], tmp_path, "fresh", rp.Options())
    assert "--samples" not in sac  # SAC plans nothing: its run says no K it did not use
    assert k("paper", "arbitrary-mppi", samples=64) == 64  # the sweep's own K wins, as a --set of it does
    told = rp.train_args(rp.plan_runs(["paper"], ["arbitrary-mppi"], [0])[0], tmp_path, "fresh",
                         rp.Options(sets={"learner.samples": 64}))
    assert "--samples" not in told and "learner.samples=64" in told
    # a resumed run keeps the K it started with, whatever the sweep's device now
    assert "--samples" not in rp.train_args(rp.plan_runs(["paper"], ["arbitrary-mppi"], [0])[0], tmp_path, "resume",
                                            rp.Options())


def test_the_ablation_trains_at_the_full_radius_from_step_zero():
    from services.runs.cli import resolve_config
    from services.supervisor.curriculum import Curriculum

    cell = rp.CELLS["nocurriculum-maxdiff"]
    cfg = resolve_config(algo="maxdiff", task="arbitrary", steps=400, seed=0, samples=None, horizon=None,
                         device=None, config_file=None, preset="arbitrary", sets=cell.sets)
    assert cfg.task.curriculum_steps == 0  # a shortened run does not bring the ramp back
    cur = Curriculum.from_config(cfg)
    assert cur.radius_at(0) == cur.radius_at(10 ** 6) == cfg.task.curriculum_radius_m
    with_it = resolve_config(algo="maxdiff", task="arbitrary", steps=400, seed=0, samples=None, horizon=None,
                             device=None, config_file=None, preset="arbitrary")
    assert Curriculum.from_config(with_it).radius_at(0) < cfg.task.curriculum_radius_m / 2


def test_run_state_from_a_run_directorys_files():
    done = {"steps": 40, "eval": {"mean_error_m": 0.1}}
    assert rp.run_state(done, True, True, 40) == "done"
    assert rp.run_state(done, True, True, 80) == "resume"  # a finished run lengthened
    assert rp.run_state(None, True, True, 40) == "resume"  # killed mid-run
    assert rp.run_state(None, True, False, 40) == "restart"  # died before its first checkpoint
    assert rp.run_state(None, False, False, 40) == "fresh"
    with pytest.raises(rp.ReproduceError, match="already trained 40 steps"):
        rp.run_state(done, True, True, 20)


def test_a_sweep_keeps_the_settings_it_started_with(tmp_path):
    sw.check_settings(tmp_path, rp.Options(samples=32).settings())
    sw.check_settings(tmp_path, rp.Options(samples=32, device="cuda", threads=4).settings())  # may change
    with pytest.raises(rp.ReproduceError, match="samples: 32"):
        sw.check_settings(tmp_path, rp.Options(samples=64).settings())


# -- findings ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "better, worse, near, verdict",
    [
        ([1.0, 1.1, 0.9], [2.0, 2.1, 1.9], False, "reproduced"),
        ([2.0, 2.1, 1.9], [1.0, 1.1, 0.9], False, "not reproduced (the opposite)"),
        ([1.0, 2.0, 1.5], [1.2, 2.2, 1.7], False, "not reproduced (within the seeds' spread)"),
        ([1.0], [2.0, 2.1], False, "not decided (needs two seeds on each side)"),
        ([1.0, 2.0, 1.5], [1.2, 2.2, 1.7], True, "reproduced"),  # near-identical
        ([3.0, 3.1, 2.9], [1.0, 1.1, 0.9], True, "not reproduced (worse beyond the seeds' spread)"),
    ],
)
def test_a_claim_counts_only_beyond_the_seeds_spread(better, worse, near, verdict):
    cmp = rp.compare(better, worse, near)
    assert cmp["verdict"] == verdict
    assert cmp["lower_pct"] == pytest.approx(100 * (1 - np.mean(better) / np.mean(worse)))


def _summary(algo, task, seed, err, mse=None, settled=None, fault=None, steps=40):
    ev = {"protocol": "corners" if task == "center" else "grid", "mean_error_m": err, "std_error_m": err / 2,
          "mse_m2": mse if mse is not None else err**2, "arc_length_m": 0.5, "n_segments": 6,
          "steps_per_setpoint": 300, "settled_mean_error_m": settled if settled is not None else err,
          "settled_std_error_m": 0.001, "settled_offset_m": 0.002, "settled_wobble_m": 0.003}
    return {"algo": algo, "task": task, "seed": seed, "steps": steps, "samples": 512, "horizon": 20, "device": "cpu",
            "eval": ev, "train_wall_s": 600.0, "eval_wall_s": 60.0, "plan_ms_p50": 20.0, "fault": fault}


def test_tables_put_table_iii_beside_the_paper_and_state_the_findings():
    s = {
        ("recommended", "center-mppi"): [_summary("mppi", "center", k, e) for k, e in enumerate((0.020, 0.022, 0.018))],
        ("recommended", "center-maxdiff"): [_summary("maxdiff", "center", k, e)
                                            for k, e in enumerate((0.030, 0.033, 0.031))],
        ("recommended", "fault-cut-mppi"): [_summary("mppi", "center", k, 0.03, settled=0.05, fault="cut")
                                            for k in range(3)],
    }
    tables, data = rp.tables(s)
    t3 = tables[data["table3"]]
    row = next(r for r in t3["rows"] if r["algo"] == "NN-MPPI")
    assert row["err"] == pytest.approx(2.0) and row["std"] == pytest.approx(1.0) and row["paper_err"] == 1.98
    assert row["seeds"] == "3 (0-2)" and row["min"] == pytest.approx(11.0)
    found = {f["claim"]: f["verdict"] for f in data["findings"]}
    assert found["center-mppi-maxdiff"] == "reproduced"
    assert found["fault-cut-mppi"] == "not reproduced (worse beyond the seeds' spread)"
    assert "center-mppi-sac" not in found  # SAC did not run: no line
    faults = next(t for t in tables if t["caption"].startswith("Faults"))
    assert [(r["cond"], r["settled"]) for r in faults["rows"]] == [("intact", pytest.approx(2.0)),
                                                                   ("cut", pytest.approx(5.0))]
    page = results.render_page([{"id": "r", "title": "R", "commands": ["softstewart reproduce"], "commit": "0" * 40,
                                 "machine": "m", "date": "d", "tables": tables}])
    assert "| recommended | center | NN-MPPI | 40 | 512 | 3 (0-2) | 2.00 | 1.00 |" in page
    assert "| recommended | Centre task: NN-MPPI ahead of MaxDiff | 1.98 vs 3.72 cm (Table III) | 2.00 vs 3.13 cm" in page


# -- figures and the record from run directories -----------------------------------------------


def _write_run(path, cfg, rest_m):
    """A finished run directory whose evaluation puck ends each leg ``rest_m`` from its setpoint."""
    from services.supervisor import evaluation

    path.mkdir(parents=True)
    rundir.atomic_write(path / rundir.CONFIG, to_toml(cfg))
    w = rundir.JsonlWriter(path / rundir.METRICS)
    for k in range(50):
        w.write({"step": k, "reward": -1.0 - 0.01 * k, "puck_xy_m": [0.01, 0.0], "setpoint_xy_m": [0.0, 0.0]})
    w.close()
    segs = evaluation.plan(cfg)
    paths = []
    for seg in segs:
        start = np.asarray(seg.release_xy_m or (0.0, 0.0))
        end = np.asarray(seg.setpoint_xy_m) + [rest_m, 0.0]
        t = np.clip(np.linspace(0, 2, seg.steps + 1), 0, 1)[:, None]  # there by mid-trial, then at rest
        paths.append(start + t * (end - start))
    ev = evaluation.summarise(paths, segs, evaluation.settled_steps(cfg))
    ev["protocol"] = "corners" if cfg.task.name == "center" else "grid"
    traj = {"paths_xy_m": paths, "setpoints_xy_m": [s.setpoint_xy_m for s in segs],
            "actions": [np.zeros((s.steps, 2)) for s in segs], "skip_steps": [s.skip_steps for s in segs],
            "released": [s.release_xy_m is not None for s in segs]}
    rundir.write_eval(path, ev, traj)


def test_figures_over_seeds_from_run_directories(tmp_path):
    from services.runs import figures
    from services.runs.report import _load_run, make_report

    centre = replace(load_config("center"), **{"learner.algo": "mppi"})
    arb = replace(load_config("arbitrary"), **{"task.eval_grid_points": 19})
    dirs = []
    for seed in (0, 1):
        for name, cfg, rest in (
            ("center-mppi", centre, 0.01),
            ("fault-cut-mppi", replace(centre, **{"supervisor.fault_at_step": 25, "supervisor.fault_kind": "cut"}), 0.03),
            ("arbitrary-maxdiff", replace(arb, **{"learner.algo": "maxdiff"}), 0.02),
        ):
            d = tmp_path / name / f"s{seed}"
            _write_run(d, replace(cfg, **{"learner.seed": seed}), rest)
            dirs.append(d)
    runs = [_load_run(d) for d in dirs]
    groups = figures.group(runs)
    assert sorted(groups) == ["arbitrary-maxdiff", "center-mppi", "fault-cut-mppi"]
    # a trial's last 10 s are scored where the puck rests: 1 cm off intact, 3 cm off cut
    assert figures.settled_trial_errors(groups["center-mppi"][0]) == pytest.approx([0.01] * 6)
    assert figures.settled_trial_errors(groups["fault-cut-mppi"][1]) == pytest.approx([0.03] * 6)
    assert figures.position_reward(runs[0]) == pytest.approx(np.full(50, -250.0 * 25 * 0.01**2))

    made = figures.sweep_figures(runs, tmp_path / "figs", prefix="x-")
    names = sorted(p.name for p, _ in made)
    assert names == ["x-corner-paths.png", "x-faults.png", "x-grid-heatmap.png", "x-rewards-arbitrary.png",
                     "x-rewards-center.png"]
    assert all(p.stat().st_size > 10_000 for p, _ in made)
    files = {p.name for p in make_report([tmp_path / "center-mppi" / "s0", tmp_path / "fault-cut-mppi" / "s0"],
                                         tmp_path / "report")}
    assert {"faults.png", "corner-paths.png", "rewards-center.png", "table.md"} <= files  # report draws them too


def test_a_record_shows_its_figures_and_keeps_its_data_unrendered(tmp_path, monkeypatch):
    monkeypatch.setenv(results.RESULTS_ENV, str(tmp_path))
    path = results.record("sweep-x", "X", ["softstewart reproduce"],
                          [{"columns": [["a", "A"]], "rows": [{"a": 1}]}], machine_text="m",
                          figures=[{"path": "figures/sweep-x/a.png", "caption": "A figure"}],
                          data={"runs": [{"seed": 0, "eval": {"mean_error_m": math.pi}}]})
    rec = json.loads(path.read_text())
    assert rec["runs"][0]["eval"]["mean_error_m"] == math.pi
    page = (tmp_path / "results.md").read_text()
    assert "![A figure](figures/sweep-x/a.png)" in page and "3.14159" not in page
    assert json.loads((tmp_path / "results.json").read_text())["records"][0]["runs"] == rec["runs"]
    with pytest.raises(results.ResultsError, match="figures"):
        results.check_record({**rec, "figures": [{"path": 3}]}, "x")
    with pytest.raises(results.ResultsError, match="record key"):
        results.record("sweep-y", "Y", ["c"], [{"columns": [["a", "A"]], "rows": []}], machine_text="m",
                       data={"title": "clash"})


def test_a_run_that_a_train_is_running_now_is_not_started_again(tmp_path):
    runs = rp.plan_runs(["recommended"], ["center-mppi"], [0, 1], steps=10)
    sweep = sw.Sweep(tmp_path, runs, rp.Options(), stream=None)
    held = sw.lock(sweep.lock_path(runs[0]))  # as a train started by an earlier, killed sweep holds it
    try:
        assert [state for _, state, _ in sweep.plan()] == ["busy", "fresh"]
        assert sw.lock(sweep.lock_path(runs[0])) is None
    finally:
        os.close(held)
    assert [state for _, state, _ in sweep.plan()] == ["fresh", "fresh"]


def _note_many(folder: str, seed: int, n: int) -> None:
    runs = rp.plan_runs(["recommended"], ["center-mppi"], [seed], steps=10)
    for k in range(n):
        sw.note_start(Path(folder), runs[0], f"commit-{seed}-{k}")


def test_two_sweeps_sharing_a_folder_lose_none_of_each_others_notes(tmp_path):
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_note_many, args=(str(tmp_path), seed, 150)) for seed in (0, 1)]
    for p in procs:
        p.start()
    try:
        for p in procs:
            p.join(timeout=60)
            assert p.exitcode == 0
    finally:
        for p in procs:
            if p.is_alive():
                p.kill()
                p.join(timeout=10)
    commits = sw.run_commits(tmp_path)
    assert {k: len(v) for k, v in commits.items()} == {"recommended/center-mppi/s0": 150,
                                                      "recommended/center-mppi/s1": 150}
    assert sorted(p.name for p in tmp_path.iterdir()) == [sw.SWEEP_FILE]  # no lock file left beside it


def test_a_running_run_says_its_step_rate_and_time_left_from_its_log(tmp_path):
    import time
    from types import SimpleNamespace

    run = rp.plan_runs(["paper"], ["arbitrary-mppi"], [0], steps=100_000)[0]
    sweep = sw.Sweep(tmp_path, [run], rp.Options(), stream=None)
    d = run.dir(tmp_path)
    d.mkdir(parents=True)
    # resumed at step 40,000 ten minutes ago; 8,700 steps since, and a line half written
    child = SimpleNamespace(run=run, from_step=40_000, t0=time.monotonic() - 600)
    assert sweep.progress(child) == "paper/arbitrary-mppi/s0: starting"
    rows = "".join(f'{{"step":{k},"reward":-1.0}}\n' for k in range(40_000, 48_700))
    (d / rundir.METRICS).write_text(rows + '{"step":48700,"rew')
    assert sw.trained_to(d) == 48_699
    text = sweep.progress(child)
    assert text.startswith("paper/arbitrary-mppi/s0: step 48,700 of 100,000 (49 %), 870 steps/min, about 59 min"), text
    (d / rundir.METRICS).write_text('{"step":99999,"reward":-1.0}\n')
    assert sweep.progress(child) == "paper/arbitrary-mppi/s0: trained (100,000 steps); evaluating"
    assert sw.progress_text("k", 10, 100, 0, 0.0) == "k: step 11 of 100 (11 %)"  # no rate before a step of its own


def test_the_compute_left_comes_from_each_runs_own_rate_else_its_cells_else_a_like_cells():
    runs = {r.key: r for r in rp.plan_runs(["paper"], list(rp.CELLS), [0, 1, 2])}
    done = {("paper", "center-sac"): [{"steps": 50_000, "train_wall_s": 600.0, "eval_wall_s": 30.0},
                                      {"steps": 50_000, "train_wall_s": 660.0, "eval_wall_s": 30.0}],
            ("paper", "center-mppi"): [{"steps": 10_000, "train_wall_s": 2_000.0, "eval_wall_s": 100.0}]}
    started = {"paper/arbitrary-mppi/s0": (40_000, 2_400.0),  # 0.06 s a step, its own
               "paper/arbitrary-mppi/s1": (0, 0.0)}  # started, no step yet
    left = ["paper/arbitrary-mppi/s0", "paper/arbitrary-mppi/s1", "paper/center-sac/s2",
            "paper/arbitrary-maxdiff/s0", "paper/fault-cut-maxdiff/s0"]
    secs, unknown = rp.compute_left([runs[k] for k in left], done, started)
    assert secs == pytest.approx(
        0.06 * 60_000 + 0.06 * 100_000  # s0's rest, then s1 at s0's rate
        + 630.0 + 30.0  # its cell's finished runs, training and evaluation
        + 0.06 * 100_000  # MaxDiff plans like NN-MPPI on the same task (no evaluation timed yet)
        + 2_000.0 + 100.0)  # a fault run is a centre run
    assert unknown == []
    secs, unknown = rp.compute_left([runs["paper/arbitrary-sac/s0"], runs["paper/center-mppi/s1"]], done, {})
    assert secs == pytest.approx(2_100.0) and [r.key for r in unknown] == ["paper/arbitrary-sac/s0"]
    text = sw.left_text(3.6 * 3600, unknown, 2)
    assert "about 3.6 h of compute more" in text and "not counting 1 run(s) of `paper/arbitrary-sac`" in text
    assert sw.left_text(0.0, unknown, 1).startswith(" No estimate yet")
    # a variant costs like recommended, or like paper where it plans with paper's K
    done[("recommended", "center-mppi")] = [{"steps": 10_000, "train_wall_s": 500.0, "eval_wall_s": 50.0}]
    variants = {r.key: r for r in rp.plan_runs(["rec-eps-add", "rec-paper-k"], ["fault-cut-mppi"], [0])}
    assert rp.compute_left([variants["rec-eps-add/fault-cut-mppi/s0"]], done, {})[0] == pytest.approx(550.0)
    assert rp.compute_left([variants["rec-paper-k/fault-cut-mppi/s0"]], done, {})[0] == pytest.approx(2_100.0)


def test_the_compute_left_takes_the_rates_of_runs_trained_on_this_cpu_first():
    runs = {r.key: r for r in rp.plan_runs(["paper"], list(rp.CELLS), [0, 1, 2])}
    done = {("paper", "arbitrary-maxdiff"): [{"seed": 0, "steps": 100_000, "train_wall_s": 7_000.0,
                                              "eval_wall_s": 700.0}],
            ("paper", "arbitrary-mppi"): [{"seed": 0, "steps": 100_000, "train_wall_s": 8_000.0,
                                           "eval_wall_s": 800.0}]}
    started = {"paper/arbitrary-maxdiff/s1": (50_000, 12_000.0),  # 0.24 s a step, here
               "paper/arbitrary-mppi/s1": (10_000, 2_000.0)}  # 0.2 s a step, resumed here from elsewhere
    fast, slow = "AMD EPYC (family 25, model 1)", "AMD EPYC (family 23, model 1)"
    machines = {"paper/arbitrary-maxdiff/s0": [fast], "paper/arbitrary-mppi/s0": [fast],
                "paper/arbitrary-maxdiff/s1": [slow], "paper/arbitrary-mppi/s1": [fast, slow]}
    s2 = [runs["paper/arbitrary-maxdiff/s2"]]
    # on the slow CPU, the cell's run trained here sets the rate, its evaluation the cell's finished one's
    assert rp.compute_left(s2, done, started, machines, slow)[0] == pytest.approx(0.24 * 100_000 + 700.0)
    # on the fast CPU, or with no CPU named, the cell's finished run comes first, as before
    assert rp.compute_left(s2, done, started, machines, fast)[0] == pytest.approx(7_000.0 + 700.0)
    assert rp.compute_left(s2, done, started)[0] == pytest.approx(7_000.0 + 700.0)
    # nothing of its cell trained here alone: a like cell's run that was comes before its own cell's elsewhere
    mppi = [runs["paper/arbitrary-mppi/s2"]]
    assert rp.compute_left(mppi, done, started, machines, slow)[0] == pytest.approx(0.24 * 100_000 + 800.0)
    assert rp.compute_left(mppi, done, started, machines, "another CPU")[0] == pytest.approx(8_000.0 + 800.0)
    # a run finished here: its evaluation's time too is this CPU's
    done[("paper", "arbitrary-maxdiff")].append({"seed": 1, "steps": 100_000, "train_wall_s": 24_000.0,
                                                 "eval_wall_s": 2_000.0})
    assert rp.compute_left(s2, done, {}, machines, slow)[0] == pytest.approx(24_000.0 + 2_000.0)
    assert rp.compute_left(s2, done, {}, machines, fast)[0] == pytest.approx(7_000.0 + 700.0)
    assert rp.compute_left(s2, done, {})[0] == pytest.approx(15_500.0 + 1_350.0)  # every CPU's, as before


def test_the_page_names_the_runs_resumed_on_another_cpu():
    runs = rp.plan_runs(["paper"], ["center-mppi"], [0, 1, 2])
    zen3, zen1 = "AMD EPYC (family 25, model 1)", "AMD EPYC (family 23, model 1)"
    machines = {runs[0].key: [zen3], runs[1].key: [zen3, zen1]}
    text = sw.machines_note(runs, machines)
    assert f"{zen3} (2 run(s))" in text and f"{zen1} (1 run(s))" in text and "not recorded" in text
    assert "1 run(s) were resumed on another CPU" in text and f"`{runs[1].key}` (on {zen3} then {zen1})" in text
    assert "resumed on another CPU" not in sw.machines_note(runs[:1], machines)


def test_the_two_configurations_are_compared_cell_by_cell():
    s = {
        ("recommended", "center-mppi"): [_summary("mppi", "center", k, e) for k, e in enumerate((0.020, 0.021, 0.019))],
        ("paper", "center-mppi"): [_summary("mppi", "center", k, e) for k, e in enumerate((0.040, 0.042, 0.038))],
        ("recommended", "center-sac"): [_summary("sac", "center", k, e) for k, e in enumerate((0.05, 0.09, 0.07))],
        ("paper", "center-sac"): [_summary("sac", "center", k, e) for k, e in enumerate((0.06, 0.08, 0.07))],
    }
    tables, _ = rp.tables(s)
    both = next(t for t in tables if t["caption"].startswith("The two configurations"))
    assert [(r["cell"], r["verdict"]) for r in both["rows"]] == [
        ("center-mppi", "recommended better"), ("center-sac", "no difference beyond the seeds' spread")]
    assert "2.00 vs 4.00 cm (recommended's 50 % lower)" == both["rows"][0]["ours"]
    t3 = tables[0]
    assert [r["config"] for r in t3["rows"]] == ["paper", "paper", "recommended", "recommended"]


def test_a_finding_says_higher_when_the_paper_winner_is_behind():
    s = {("recommended", "arbitrary-maxdiff"): [_summary("maxdiff", "arbitrary", k, 0.05, mse=m)
                                                for k, m in enumerate((3e-3, 3.2e-3))],
         ("recommended", "arbitrary-mppi"): [_summary("mppi", "arbitrary", k, 0.05, mse=m)
                                             for k, m in enumerate((2e-3, 2.1e-3))]}
    tables, data = rp.tables(s)
    row = next(r for t in tables for r in t["rows"] if r.get("claim") == "Arbitrary setpoints: MaxDiff ahead of NN-MPPI")
    assert row["ours"] == "3.10e-03 vs 2.05e-03 m² (MSE 51 % higher)"
    assert row["verdict"] == "not reproduced (the opposite)"


# -- one setting at a time -------------------------------------------------------------------------
def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def test_the_variants_are_the_settings_paper_differs_in_one_at_a_time():
    import msgspec

    want = {k: v for _, (_, sets) in rp.VARIANTS.items() for k, v in sets.items()}
    for task in ("center", "arbitrary"):
        paper = _flat(msgspec.to_builtins(load_config(rp.CONFIGS["paper"][task])))
        rec = _flat(msgspec.to_builtins(load_config(rp.CONFIGS["recommended"][task])))
        assert {k: paper[k] for k in paper if paper[k] != rec.get(k) and k != "preset"} == want, task
    assert all(len(sets) == 1 for _, sets in rp.VARIANTS.values())
    # each variant is recommended's preset and its one setting, on either task
    run = rp.plan_runs(["rec-alpha-score"], ["center-maxdiff", "arbitrary-maxdiff"], [1])
    args = [" ".join(rp.train_args(r, f"/x/{r.cell.name}", "fresh", rp.Options(sets={"task.eval_grid_points": 7})))
            for r in run]
    assert "--preset center " in args[0] and "--preset arbitrary " in args[1]
    assert all('--set learner.alpha_units="score"' in a and "--set task.eval_grid_points=7" in a for a in args)
    assert rp.parse_names("variants,recommended", list(rp.CONFIGS), "configuration", rp.CONFIG_SETS) == [
        *rp.VARIANTS, "recommended"]


def _center(algo, errs):
    """A centre cell's summaries, one per seed, with these mean errors."""
    return [_summary(algo, "center", k, e) for k, e in enumerate(errs)]


def test_the_variant_whose_verdict_is_papers_is_named():
    s = {
        # recommended: MaxDiff ahead; paper: NN-MPPI ahead, as in the paper
        ("recommended", "center-mppi"): _center("mppi", (0.045, 0.044, 0.046)),
        ("recommended", "center-maxdiff"): _center("maxdiff", (0.029, 0.028, 0.030)),
        ("paper", "center-mppi"): _center("mppi", (0.036, 0.035, 0.037)),
        ("paper", "center-maxdiff"): _center("maxdiff", (0.044, 0.045, 0.043)),
        # α in score units moves MaxDiff behind; no bursts changes nothing
        ("rec-alpha-score", "center-mppi"): _center("mppi", (0.045, 0.044, 0.046)),
        ("rec-alpha-score", "center-maxdiff"): _center("maxdiff", (0.060, 0.058, 0.062)),
        ("rec-no-bursts", "center-mppi"): _center("mppi", (0.045, 0.044, 0.046)),
        ("rec-no-bursts", "center-maxdiff"): _center("maxdiff", (0.029, 0.030, 0.028)),
    }
    tables, _ = rp.tables(s)
    t = next(t for t in tables if t["caption"].startswith("One of paper's five settings"))
    rows = [(r["setting"], r["verdict"], r["like"]) for r in t["rows"] if r["claim"].startswith("Centre task: NN-MPPI")]
    assert rows == [
        ("none (recommended)", "not reproduced (the opposite)", "—"),
        ("all five (paper)", "reproduced", "—"),
        ("no bursts of random tilt", "not reproduced (the opposite)", "recommended's"),
        ("MaxDiff's α in score units", "reproduced", "paper's"),
    ]
    assert "Paper's setting" in results.render_page([{"id": "r", "title": "R", "commands": ["c"], "commit": "0" * 40,
                                                      "machine": "m", "date": "d", "tables": tables}])
    # a variant's runs are in that table and the cells' table, not beside the paper's Table III or findings
    for t in tables:
        configs = {r["config"] for r in t["rows"] if "config" in r}
        if t["caption"].startswith("Each cell's runs"):
            assert {"rec-alpha-score", "rec-no-bursts"} < configs
        else:
            assert configs <= {"paper", "recommended"}, t["caption"]


def test_where_the_configurations_differ_the_page_says_which_setting_or_how_to_find_it():
    s = {
        # paper: NN-MPPI ahead of SAC; recommended: within the spread
        ("recommended", "center-mppi"): _center("mppi", (0.045, 0.030, 0.060)),
        ("recommended", "center-sac"): _center("sac", (0.050, 0.090, 0.070)),
        ("paper", "center-mppi"): _center("mppi", (0.033, 0.032, 0.034)),
        ("paper", "center-sac"): _center("sac", (0.090, 0.095, 0.085)),
        # the same verdict on both: no line
        ("recommended", "center-maxdiff"): _center("maxdiff", (0.045, 0.030, 0.060)),
        ("paper", "center-maxdiff"): _center("maxdiff", (0.033, 0.050, 0.040)),
        # one seed on a side is not decided: no line either
        ("paper", "fault-cut-mppi"): [_summary("mppi", "center", 0, 0.03, settled=0.09, fault="cut")],
        ("recommended", "fault-cut-mppi"): [_summary("mppi", "center", k, 0.03, settled=0.01, fault="cut")
                                            for k in range(3)],
    }
    _, data = rp.tables(s)
    (note,) = data["differences"]
    assert note.startswith('`paper` and `recommended` differ on "Centre task: NN-MPPI ahead of SAC')
    assert "(paper: reproduced; recommended: not reproduced (within the seeds' spread))" in note
    assert ("not decided yet (4 of 4): `softstewart reproduce --configs variants --cells center-mppi,center-sac "
            "--seeds 0-2`") in note
    assert note.endswith("MaxDiff's α in score units reaches neither algorithm.")  # no runs to ask for

    # paper's K brings paper's verdict back (SAC plans nothing: recommended's SAC runs stand for it);
    # Eq. 4's ε does not
    s[("rec-paper-k", "center-mppi")] = _center("mppi", (0.030, 0.031, 0.032))
    s[("rec-eps-add", "center-mppi")] = _center("mppi", (0.045, 0.030, 0.060))
    s[("rec-eps-add", "center-sac")] = _center("sac", (0.050, 0.090, 0.070))
    (note,) = rp.tables(s)[1]["differences"]
    assert ("with paper's K alone (`rec-paper-k/center-mppi` seeds 0-2, `recommended/center-sac` seeds 0-2): "
            "the setting that makes the difference.") in note
    assert ("It does not come back with Eq. 4's ε added alone (`rec-eps-add/center-mppi` seeds 0-2, "
            "`rec-eps-add/center-sac` seeds 0-2).") in note
    assert "not decided yet (2 of 4): `softstewart reproduce --configs rec-updates5,rec-no-bursts " in note

    for v in ("rec-paper-k", "rec-updates5", "rec-no-bursts"):  # every setting alone: recommended's verdict
        for c in ("center-mppi", "center-sac"):
            s[(v, c)] = s[("rec-eps-add", c)]
    (note,) = rp.tables(s)[1]["differences"]
    assert ("None of paper's settings that reach these algorithms brings paper's verdict back on recommended "
            "alone: they make the difference together.") in note


def test_a_variant_trains_only_the_algorithms_its_setting_reaches():
    runs = rp.plan_runs(["rec-alpha-score", "rec-paper-k", "rec-no-bursts"], ["center-mppi", "center-sac",
                                                                              "center-maxdiff"], [0])
    assert [r.key for r in runs] == [
        "rec-alpha-score/center-maxdiff/s0", "rec-paper-k/center-mppi/s0", "rec-paper-k/center-maxdiff/s0",
        "rec-no-bursts/center-mppi/s0", "rec-no-bursts/center-sac/s0", "rec-no-bursts/center-maxdiff/s0"]
    assert rp.runs_of("rec-paper-k", "center-sac") == "recommended" and rp.runs_of("paper", "center-sac") == "paper"
