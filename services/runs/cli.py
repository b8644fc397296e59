"""CLI for the in-process run: ``softstewart train``, ``softstewart reproduce`` (sweeps of ``train``) and
``softstewart report``.

Both commands import their heavy parts (torch, the sim, matplotlib) inside the
command body. User mistakes end with one ``error: ...`` line on stderr and exit
code 2; Ctrl-C ends a run with a checkpoint and exit code 130.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Optional

import typer

from services.cliutil import ConfigOpt, PresetOpt, SetOpt, parse_sets
from services.cliutil import fail as _fail
from shared.config import ALGOS, TASKS


def resolve_config(
    *,
    algo: str | None,
    task: str | None,
    steps: int | None,
    seed: int | None,
    samples: int | None,
    horizon: int | None,
    device: str | None,
    config_file: Path | None,
    preset: str | None,
    fault_at: int | None = None,
    fault_kind: str | None = None,
    threads: int | None = None,
    sets: dict | None = None,
):
    """The run's Config from the options (preset ← --preset or --task, then --config, --set, then flags)."""
    from services.runs.trainer import TrainError
    from shared.config import ConfigError, load_config, preset_name, replace

    if algo is not None and algo not in ALGOS:
        raise TrainError(f"unknown algorithm {algo!r}; choose one of {', '.join(ALGOS)}")
    if task is not None and task not in TASKS:
        raise TrainError(f"unknown task {task!r}; choose one of {', '.join(TASKS)}")
    # each command-line option given → the config key(s) it overrides
    options = {
        ("learner.algo",): algo,
        ("task.train_steps",): steps,
        ("learner.seed", "sim.seed"): seed,
        ("learner.samples",): samples,
        ("learner.horizon",): horizon,
        ("compute.device",): device,
        ("compute.threads",): threads,
        ("supervisor.fault_at_step",): fault_at,
        ("supervisor.fault_kind",): fault_kind,
    }
    over = dict(sets or {})
    over.update({key: value for keys, value in options.items() if value is not None for key in keys})
    try:
        cfg = load_config(preset_name(preset, task), config_file, over)
        if steps is not None and cfg.task.curriculum_steps > 0 and not _sets_curriculum(config_file):
            # the curriculum ends at the same fraction of a shortened run as in the paper's
            # (50,000 of 100,000), where the α decay also starts
            base = load_config(preset_name(preset, task), config_file)
            frac = base.task.curriculum_steps / base.task.train_steps
            cfg = replace(cfg, **{"task.curriculum_steps": max(1, round(steps * frac))})
    except ConfigError as e:
        raise TrainError(str(e)) from None
    if task is not None and cfg.task.name != task:
        raise TrainError(f"--task {task} contradicts the preset/config, whose task is {cfg.task.name!r}")
    return cfg


def _sets_curriculum(config_file: Path | None) -> bool:
    """Whether the user's TOML sets task.curriculum_steps itself."""
    if config_file is None:
        return False
    import tomllib

    try:
        with open(config_file, "rb") as f:
            return "curriculum_steps" in tomllib.load(f).get("task", {})
    except (OSError, tomllib.TOMLDecodeError):
        return False  # load_config has already reported a bad file


def _resume_config(
    run_dir: Path, given: dict, steps: int | None, device: str | None, threads: int | None = None
):
    """The resumed run's own config; only --steps, --device and --threads may change it."""
    from services.runs.trainer import TrainError, read_run_config
    from shared.config import ConfigError, replace
    from shared.rundir import latest_checkpoint

    if not run_dir.is_dir():
        raise TrainError(f"--resume {run_dir}: no such run directory")
    cfg = read_run_config(run_dir)
    have = {
        "algo": cfg.learner.algo,
        "task": cfg.task.name,
        "seed": cfg.learner.seed,
        "samples": cfg.learner.samples,
        "horizon": cfg.learner.horizon,
    }
    for key, value in given.items():
        if value is not None and value != have[key]:
            raise TrainError(
                f"--resume {run_dir}: that run has {key} {have[key]!r}, not {value!r} "
                "(a resumed run keeps its config; only --steps, --device and --threads may change)"
            )
    if latest_checkpoint(run_dir) is None:
        raise TrainError(f"--resume {run_dir}: the run has no complete checkpoint")
    over = {}
    if steps is not None:
        over["task.train_steps"] = steps
    if device is not None:
        over["compute.device"] = device
    if threads is not None:
        over["compute.threads"] = threads
    try:
        return replace(cfg, **over) if over else cfg
    except ConfigError as e:
        raise TrainError(str(e)) from None


def _human(summary: dict) -> str:
    ev = summary["eval"]
    settled = ""
    if "settled_mean_error_m" in ev:
        settled = (
            f"settled (last {ev['settled_s_steps']} steps) {100 * ev['settled_mean_error_m']:.2f} "
            f"± {100 * ev['settled_std_error_m']:.2f} cm (rests {100 * ev['settled_offset_m']:.2f} cm off the "
            f"setpoint, wobbles {100 * ev['settled_wobble_m']:.2f} cm RMS about it); "
        )
    return (
        f"{summary['algo']}/{summary['task']} seed {summary['seed']}: {summary['steps']} steps, "
        f"eval ({ev['protocol']}, {ev['n_segments']} setpoints) mean error {100 * ev['mean_error_m']:.2f} "
        f"± {100 * ev['std_error_m']:.2f} cm, MSE {ev['mse_m2']:.2e} m², arc {ev['arc_length_m']:.3f} m; "
        f"{settled}plan p50 {summary['plan_ms_p50']:.1f} ms p99 {summary['plan_ms_p99']:.1f} ms; "
        f"{summary['wall_s']:.1f} s\nrun directory: {summary['run_dir']}"
    )


def register(app: typer.Typer) -> None:
    @app.command()
    def train(
        algo: Optional[str] = typer.Option(None, help="mppi | maxdiff | sac | pd (default: the config's)"),
        task: Optional[str] = typer.Option(None, help="center | arbitrary (selects the paper preset)"),
        steps: Optional[int] = typer.Option(
            None, help="training steps (default: the preset's, Table II); the curriculum scales with it"
        ),
        seed: Optional[int] = typer.Option(None, help="seed of agent, sim and curriculum"),
        samples: Optional[int] = typer.Option(None, help="MPPI samples"),
        horizon: Optional[int] = typer.Option(None, help="MPPI planning horizon"),
        device: Optional[str] = typer.Option(None, help="cpu | cuda | cuda:N"),
        threads: Optional[int] = typer.Option(None, help="torch CPU threads (0: one per core)"),
        out: Optional[Path] = typer.Option(
            None, help="run directory (default: runs/<algo>-<task>-s<seed>-<time>)"
        ),
        resume: Optional[Path] = typer.Option(None, help="continue this run from its last checkpoint"),
        config: ConfigOpt = None,
        preset: PresetOpt = None,
        set_: SetOpt = None,
        eval_steps: Optional[int] = typer.Option(None, help="shorten evaluation to N steps per setpoint"),
        fault_at: Optional[int] = typer.Option(None, help="inject a fault at this training step"),
        fault: Optional[str] = typer.Option(None, help="buckle | cut | wear (with --fault-at)"),
        as_json: bool = typer.Option(False, "--json", help="print the summary as one JSON line"),
    ) -> None:
        """Single-shot training on the simulated rig in one process, then the paper's evaluation."""
        from services.runs.trainer import Interrupted, Trainer, TrainError

        try:
            if resume is not None:
                if out is not None and out.resolve() != resume.resolve():
                    raise TrainError("--resume continues a run in its own directory; drop --out")
                for name, v in (("--config", config), ("--preset", preset), ("--fault-at", fault_at),
                                ("--set", set_ or None)):
                    if v is not None:
                        raise TrainError(f"{name} cannot change a resumed run; it keeps its config.toml")
                given = {"algo": algo, "task": task, "seed": seed, "samples": samples, "horizon": horizon}
                if algo is not None and algo not in ALGOS:
                    raise TrainError(f"unknown algorithm {algo!r}; choose one of {', '.join(ALGOS)}")
                if task is not None and task not in TASKS:
                    raise TrainError(f"unknown task {task!r}; choose one of {', '.join(TASKS)}")
                cfg = _resume_config(resume, given, steps, device, threads)
                run_dir = resume
            else:
                cfg = resolve_config(
                    algo=algo,
                    task=task,
                    steps=steps,
                    seed=seed,
                    samples=samples,
                    horizon=horizon,
                    device=device,
                    config_file=config,
                    preset=preset,
                    fault_at=fault_at,
                    fault_kind=fault,
                    threads=threads,
                    sets=parse_sets(set_),
                )
                if out is None:
                    stamp = time.strftime("%Y%m%d-%H%M%S")
                    out = (
                        Path(cfg.supervisor.runs_dir)
                        / f"{cfg.learner.algo}-{cfg.task.name}-s{cfg.learner.seed}-{stamp}"
                    )
                if (out / "config.toml").exists():
                    raise TrainError(
                        f"{out} already holds a run; --resume {out} continues it, or pick another --out"
                    )
                run_dir = out
            if eval_steps is not None and eval_steps <= 0:
                raise TrainError("--eval-steps must be > 0")
            try:
                trainer = Trainer(cfg, run_dir, resume=resume is not None, eval_steps=eval_steps)
            except ValueError as e:
                raise TrainError(str(e)) from None
            summary = trainer.run()
        except TrainError as e:
            _fail(str(e))
        except Interrupted as e:
            typer.echo(f"stopped: {e}", err=True)
            raise typer.Exit(130) from None
        except KeyboardInterrupt:
            # a second Ctrl-C, or one before the run started: the last complete checkpoint stands
            typer.echo("stopped: interrupted; the last complete checkpoint is kept", err=True)
            raise typer.Exit(130) from None
        except (ValueError, ModuleNotFoundError) as e:
            # bad values met inside the agent or sim (e.g. an unavailable device)
            _fail(str(e).splitlines()[0] if str(e) else type(e).__name__)
        if as_json:
            sys.stdout.write(json.dumps(summary) + "\n")
        else:
            typer.echo(_human(summary))

    @app.command()
    def reproduce(
        cells: str = typer.Option(
            "all", help="comma-separated cells (center-mppi, arbitrary-sac, fault-cut-maxdiff, "
            "nocurriculum-maxdiff, ...) or sets: all, table3, center, arbitrary, faults, ablation"),
        configs: str = typer.Option(
            "recommended", help="paper | recommended | a one-setting variant of recommended (rec-paper-k, "
            "rec-updates5, rec-eps-add, rec-no-bursts, rec-alpha-score), comma-separated, or the sets both, "
            "variants (named, unlike a --config FILE)"),
        seeds: str = typer.Option("0-4", help="seeds, e.g. 0-4 or 0,2 (the paper: five per cell)"),
        jobs: int = typer.Option(1, help="runs at the same time, each its own process"),
        device: Optional[str] = typer.Option(None, help="cpu | cuda | cuda:N for every run"),
        threads: Optional[int] = typer.Option(None, help="torch CPU threads per run (default 1 with --jobs > 1)"),
        steps: Optional[int] = typer.Option(None, help="every cell trains this many steps (smoke sweeps)"),
        steps_scale: float = typer.Option(1.0, help="scale every cell's Table II length (faults stay at mid-run)"),
        samples: Optional[int] = typer.Option(None, help="MPPI samples K for every run (default: the preset's)"),
        horizon: Optional[int] = typer.Option(None, help="MPPI horizon for every run"),
        eval_steps: Optional[int] = typer.Option(None, help="shorten each evaluation setpoint to N steps"),
        set_: SetOpt = None,
        out: Path = typer.Option(Path("runs/reproduce"), help="the sweep folder (run directories, logs)"),
        record: str = typer.Option("reproduce", help="the results record (docs/results/records/NAME.json)"),
        keep: Optional[Path] = typer.Option(
            None, help="keep a compact copy of each finished run here, and reuse the ones kept "
            "(default: docs/results/runs/RECORD, to commit beside the record)"),
        no_keep: bool = typer.Option(False, "--no-keep", help="keep no copy of the runs, reuse none"),
        headline: bool = typer.Option(True, help="its Table III is the README's headline table"),
        dry_run: bool = typer.Option(False, "--dry-run", help="print each run's state and command, run nothing"),
    ) -> None:
        """The paper's experiments: each cell × configuration × seed a `train` run, then the results page.

        Resumable: finished runs are skipped and a stopped sweep continues from its runs' checkpoints
        when the same command runs again; runs kept (--keep) by an earlier session count as finished.
        A stopped sweep records the runs that did finish, then exits 130.
        """
        from bench import results
        from services.runs import reproduce as rp
        from services.runs import sweep as sw
        from shared.config import PRESETS, ConfigError, load_config

        try:
            configs = rp.parse_names(configs, list(rp.CONFIGS), "configuration", rp.CONFIG_SETS)
            names = rp.parse_names(cells, list(rp.CELLS), "cell", rp.CELL_SETS)
            runs = rp.plan_runs(configs, names, rp.parse_seeds(seeds), steps=steps, steps_scale=steps_scale)
            if jobs < 1:
                raise rp.ReproduceError("--jobs must be >= 1")
            if not results.valid_id(record):
                raise rp.ReproduceError(f"--record {record!r}: use lower-case letters, digits and '-'")
            lacking = rp.missing_presets(configs, names, PRESETS)
            if lacking:
                raise rp.ReproduceError(f"this checkout has no preset {', '.join(lacking)} (shared/presets/), "
                                        "which the asked configuration needs")
            sets = parse_sets(set_)
            for c in configs:  # a bad --set fails here once, not in every run
                for task in {rp.CELLS[n].task for n in names}:
                    load_config(rp.CONFIGS[c][task], None, {**rp.config_sets(c), **sets})
            opts = rp.Options(samples=samples, horizon=horizon, eval_steps=eval_steps, device=device,
                              threads=threads if threads is not None else (1 if jobs > 1 else None), sets=sets)
            keep_dir = None if no_keep else (keep if keep is not None else results.results_dir() / "runs" / record)
            sweep = sw.Sweep(out, runs, opts, jobs=jobs, keep=keep_dir)
            if dry_run:
                plan = sweep.plan()
                for run, state, args in plan:
                    typer.echo(f"{run.key}\t{state}\t" + ("" if not args else "softstewart " + " ".join(args)))
                todo = [run for run, state, _ in plan if state not in ("done", "kept")]
                if todo:
                    typer.echo(sw.left_text(*sweep.compute_left(todo), len(todo)).strip(), err=True)
                return
            machine_text = results.machine() + (f"; runs on {device}" if device else "")
            outcome = sweep.run()
        except (rp.ReproduceError, ConfigError) as e:
            _fail(str(e))
        # the page holds every finished run of these folders, not only the ones this command asked for
        covers = sw.covering([out, keep_dir], runs, steps=steps, steps_scale=steps_scale)
        cover = [r for plan in covers for r in plan]
        page = [r for r in cover if r in outcome.done or (r not in runs and sweep.finished(r))]
        if page:  # a stopped sweep too: what finished is recorded, the rest noted as not finished
            argv = sys.argv[sys.argv.index("reproduce") + 1:] if "reproduce" in sys.argv else []
            failed = {r.key for r, _ in outcome.failed}
            left = [r for r in cover if r not in page and r.key not in failed]
            path = sw.write_results(
                out, page, list(dict.fromkeys(r.config for r in cover)), record_id=record,
                commands=[line for plan in covers for line in sw.cover_command(plan, argv)],
                machine_text=machine_text, headline=headline,
                failed=outcome.failed, unfinished=len(left),
                parked=sweep.parked([r for r in cover if r not in page]),
                left=sweep.compute_left(left) if left else None,
            )
            typer.echo(f"recorded {path}; the results page is regenerated")
        if outcome.interrupted:
            raise typer.Exit(130)
        if outcome.failed:
            raise typer.Exit(1)

    @app.command()
    def report(
        run_dirs: list[Path] = typer.Argument(..., help="one or more run directories"),
        out: Optional[Path] = typer.Option(
            None, help="where the PNGs and table go (default: RUN_DIR/report)"
        ),
    ) -> None:
        """Figures (reward curve, evaluation paths, log-MSE heatmap) and a Table III-like summary."""
        from services.runs.report import ReportError, make_report

        try:
            files = make_report(run_dirs, out)
        except ReportError as e:
            _fail(str(e))
        for f in files:
            typer.echo(str(f))
