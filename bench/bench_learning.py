"""Learning benchmark: `softstewart train` for each algorithm × seed, then a JSON summary on stdout.

    .venv/bin/python bench/bench_learning.py --profile paper --algos mppi,maxdiff,sac \
        --seeds 0,1,2,3,4 --task center --out runs/bench-center

``--profile quick`` (the default, so that ``just bench`` finishes in minutes on
a laptop) trains 300 steps with 256 samples × 10 steps and evaluates 30 steps
per setpoint; ``--profile paper`` keeps the preset's Table II values (10,000 /
100,000 steps, 4096 × 20, full evaluation). Explicit flags override either.

Each run is its own subprocess (``python -m services.cli train ... --json``)
with its own run directory ``OUT/<algo>-s<seed>``. Built for long, unattended
benchmarks: a run that fails or times out is recorded with its error and the
others go on; a run directory that already holds a finished run of the asked
length is reused; one with a checkpoint is resumed (so re-running the same
command after a crash or Ctrl-C picks up where it stopped). Progress lines go
to stderr; the last stdout line is the JSON summary (also written to
OUT/bench_learning.json): per run the trainer's summary, per algorithm the
mean evaluation error and std over its seeds (as Table III averages them),
the plan latency and the time taken. ``--record NAME`` also writes them, with
the command, commit and machine, to the results page (``bench/results.py``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from shared.config import ALGOS  # noqa: E402
from shared.rundir import latest_checkpoint  # noqa: E402

PROFILES = {
    "quick": {"steps": 300, "samples": 256, "horizon": 10, "eval_steps": 30},
    "paper": {},  # the preset's Table II values
}


def _csv(text: str, cast=str) -> list:
    return [cast(x) for x in text.split(",") if x.strip()]


def _parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--algos", default="mppi,maxdiff,sac", help="comma-separated: mppi,maxdiff,sac,pd")
    p.add_argument("--seeds", default="0", help="comma-separated integers")
    p.add_argument("--task", default="center", choices=("center", "arbitrary"))
    p.add_argument("--steps", type=int, default=None, help="training steps (default: the preset's)")
    p.add_argument("--samples", type=int, default=None)
    p.add_argument("--horizon", type=int, default=None)
    p.add_argument("--device", default=None)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads per run (1 with --jobs > 1)")
    p.add_argument("--jobs", type=int, default=1, help="runs at the same time (each its own process)")
    p.add_argument("--preset", default=None, help="e.g. paper (default: the task's)")
    p.add_argument("--config", default=None, help="TOML merged over the preset")
    p.add_argument("--eval-steps", type=int, default=None, help="shorten the evaluation (smoke runs)")
    p.add_argument("--out", default=None, help="benchmark directory (default: runs/bench-<task>-<time>)")
    p.add_argument("--timeout-s", type=float, default=0, help="per-run wall limit; 0 = none")
    p.add_argument("--fresh", action="store_true", help="never reuse or resume existing run directories")
    from bench.results import add_record_option

    add_record_option(p, " and regenerate the results page")
    p.add_argument(
        "--profile", default="quick", choices=tuple(PROFILES), help="default sizes (flags override)"
    )
    # `just bench ARGS` hands the same arguments to every bench: ignore the ones meant for others
    a, unknown = p.parse_known_args(argv)
    if unknown:
        print(f"[bench] ignoring arguments for other benches: {' '.join(unknown)}", file=sys.stderr)
    for key, value in PROFILES[a.profile].items():
        if getattr(a, key) is None:
            setattr(a, key, value)
    a.algos = _csv(a.algos)
    bad = [x for x in a.algos if x not in ALGOS]
    if bad:
        p.error(f"unknown algorithm(s) {', '.join(bad)}; choose from {', '.join(ALGOS)}")
    try:
        a.seeds = _csv(a.seeds, int)
    except ValueError:
        p.error("--seeds takes comma-separated integers")
    if not a.algos or not a.seeds:
        p.error("need at least one algorithm and one seed")
    if a.steps is not None and a.steps <= 0:
        p.error("--steps must be > 0")
    if a.jobs < 1:
        p.error("--jobs must be >= 1")
    if a.threads is None and a.jobs > 1:
        a.threads = 1  # parallel runs on one CPU must not each claim every core
    return a


def _last_json(text: str) -> dict | None:
    for line in reversed(text.strip().splitlines()):
        line = line.strip()
        if line.startswith("{"):
            try:
                return json.loads(line)
            except json.JSONDecodeError:
                return None
    return None


def _one(a: argparse.Namespace, algo: str, seed: int, run_dir: Path) -> dict:
    """Train (or reuse / resume) one run; never raises."""
    summary_file = run_dir / "summary.json"
    if not a.fresh and summary_file.is_file():
        try:
            s = json.loads(summary_file.read_text())
            wanted = {"steps": a.steps, "samples": a.samples, "horizon": a.horizon}
            if all(v is None or s.get(k) == v for k, v in wanted.items()):
                s["reused"] = True
                return {"ok": True, **s}
        except json.JSONDecodeError:
            pass
    cmd = [sys.executable, "-m", "services.cli", "train", "--json"]
    resumable = not a.fresh and (run_dir / "config.toml").is_file() and latest_checkpoint(run_dir) is not None
    if resumable:
        cmd += ["--resume", str(run_dir)]
    else:
        if run_dir.exists() and a.fresh:
            import shutil

            shutil.rmtree(run_dir)
        cmd += ["--algo", algo, "--task", a.task, "--seed", str(seed), "--out", str(run_dir)]
        for flag, v in (("--samples", a.samples), ("--horizon", a.horizon), ("--preset", a.preset)):
            if v is not None:
                cmd += [flag, str(v)]
        if a.config:
            cmd += ["--config", a.config]
    if a.steps is not None:
        cmd += ["--steps", str(a.steps)]
    if a.device:
        cmd += ["--device", a.device]
    if a.threads is not None:
        cmd += ["--threads", str(a.threads)]
    if a.eval_steps is not None:
        cmd += ["--eval-steps", str(a.eval_steps)]
    t0 = time.perf_counter()
    try:
        r = subprocess.run(
            cmd,
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            timeout=a.timeout_s if a.timeout_s > 0 else None,
        )
    except subprocess.TimeoutExpired:
        return {
            "ok": False,
            "algo": algo,
            "seed": seed,
            "error": f"timed out after {a.timeout_s:.0f} s",
            "wall_s": time.perf_counter() - t0,
            "run_dir": str(run_dir),
        }
    s = _last_json(r.stdout)
    if r.returncode != 0 or s is None:
        tail = [x for x in r.stderr.replace("\r", "\n").splitlines() if x.strip()][-3:]
        return {
            "ok": False,
            "algo": algo,
            "seed": seed,
            "rc": r.returncode,
            "error": " | ".join(tail),
            "wall_s": time.perf_counter() - t0,
            "run_dir": str(run_dir),
        }
    return {"ok": True, "resumed": resumable, **s}


def _mean(xs: list[float]) -> float | None:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return sum(xs) / len(xs) if xs else None


def aggregate(results: list[dict]) -> dict:
    per: dict[str, dict] = {}
    for algo in dict.fromkeys(r["algo"] for r in results):
        ok = [r for r in results if r["algo"] == algo and r["ok"]]
        errs = [r["eval"]["mean_error_m"] for r in ok]
        per[algo] = {
            "runs_ok": len(ok),
            "runs_failed": sum(1 for r in results if r["algo"] == algo and not r["ok"]),
            "mean_error_m": _mean(errs),
            "std_error_m": _mean([r["eval"]["std_error_m"] for r in ok]),
            "seed_spread_m": (
                math.sqrt(_mean([(e - _mean(errs)) ** 2 for e in errs])) if len(errs) > 1 else None
            ),
            "mse_m2": _mean([r["eval"]["mse_m2"] for r in ok]),
            "settled_mean_error_m": _mean([r["eval"].get("settled_mean_error_m", math.nan) for r in ok]),
            "settled_std_error_m": _mean([r["eval"].get("settled_std_error_m", math.nan) for r in ok]),
            "settled_offset_m": _mean([r["eval"].get("settled_offset_m", math.nan) for r in ok]),
            "settled_wobble_m": _mean([r["eval"].get("settled_wobble_m", math.nan) for r in ok]),
            "arc_length_m": _mean([r["eval"]["arc_length_m"] for r in ok]),
            "plan_ms_p50": _mean([r["plan_ms_p50"] for r in ok]),
            "plan_ms_p99": _mean([r["plan_ms_p99"] for r in ok]),
            "wall_s_mean": _mean([r["wall_s"] for r in ok]),
        }
    return per


def _cm(x: float | None) -> float | None:
    return None if x is None else round(100 * x, 2)


def record(a: argparse.Namespace, argv: list[str], summary: dict, machine_text: str) -> Path:
    """The run's figures as a results record (``bench/results.py``): per algorithm, then per run."""
    from bench import results

    per = summary["per_algo"]
    ok = [r for r in summary["runs"] if r["ok"]]
    first = ok[0] if ok else {}
    cm = ".2f"
    algo_table = {
        "columns": [["algo", "Algorithm"], ["runs", "Runs"], ["per_seed_cm", "Mean error per seed (cm)", cm],
                    ["mean_cm", "Mean (cm)", cm], ["std_cm", "Std (cm)", cm], ["settled_cm", "Settled (cm)", cm],
                    ["offset_cm", "Offset (cm)", cm], ["wobble_cm", "Wobble (cm)", cm],
                    ["seed_spread_cm", "Seed spread (cm)", cm], ["plan_p50_ms", "Plan p50 (ms)", ".1f"],
                    ["plan_p99_ms", "Plan p99 (ms)", ".1f"], ["wall_min", "Wall per run (min)", ".1f"]],
        "rows": [
            {
                "algo": algo,
                "runs": f"{f['runs_ok']} ok" + (f", {f['runs_failed']} failed" if f["runs_failed"] else ""),
                "per_seed_cm": [_cm(r["eval"]["mean_error_m"]) for r in ok if r["algo"] == algo],
                "mean_cm": _cm(f["mean_error_m"]),
                "std_cm": _cm(f["std_error_m"]),
                "settled_cm": _cm(f["settled_mean_error_m"]),
                "offset_cm": _cm(f["settled_offset_m"]),
                "wobble_cm": _cm(f["settled_wobble_m"]),
                "seed_spread_cm": _cm(f["seed_spread_m"]),
                "plan_p50_ms": f["plan_ms_p50"],
                "plan_p99_ms": f["plan_ms_p99"],
                "wall_min": None if f["wall_s_mean"] is None else f["wall_s_mean"] / 60,
            }
            for algo, f in per.items()
        ],
    }
    protocol = first.get("eval", {}).get("protocol", "?")
    setting = (
        f"{a.task} task in the sim, {first.get('steps', a.steps)} steps, K = {first.get('samples', a.samples)}, "
        f"H = {first.get('horizon', a.horizon)}, {protocol} evaluation; seeds {', '.join(map(str, a.seeds))}, "
        f"{a.jobs} run(s) at a time."
    )
    return results.record(
        a.record,
        f"Learning: {a.task} task, `{a.preset or 'default'}` preset ({', '.join(a.algos)})",
        results.reproducible("python bench/bench_learning.py", argv),
        [algo_table],
        machine_text=machine_text,
        setting=setting,
    )


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    a = _parse(argv)
    machine_text = None
    if a.record:
        from bench import results

        machine_text = results.machine()  # the load before the runs start
    out = Path(a.out) if a.out else REPO / "runs" / f"bench-{a.task}-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    jobs = [(algo, seed) for algo in a.algos for seed in a.seeds]

    def report(k: int, res: dict) -> None:
        tag = f"[bench] {k + 1}/{len(jobs)} {res['algo']} seed {res['seed']}"
        if res["ok"]:
            ev = res["eval"]
            print(
                f"{tag}: mean error {100 * ev['mean_error_m']:.2f} ± {100 * ev['std_error_m']:.2f} cm, "
                f"{res['wall_s']:.0f} s",
                file=sys.stderr,
                flush=True,
            )
        else:
            print(f"{tag}: FAILED: {res['error']}", file=sys.stderr, flush=True)

    def one(k: int) -> dict:
        algo, seed = jobs[k]
        res = _one(a, algo, seed, out / f"{algo}-s{seed}")
        res.setdefault("algo", algo)
        res.setdefault("seed", seed)
        report(k, res)
        return res

    print(f"[bench] {len(jobs)} runs, {a.jobs} at a time → {out}", file=sys.stderr, flush=True)
    try:
        if a.jobs == 1:
            results = [one(k) for k in range(len(jobs))]
        else:
            from concurrent.futures import ThreadPoolExecutor

            # threads only wait on subprocesses; the runs themselves are separate processes
            with ThreadPoolExecutor(max_workers=a.jobs) as pool:
                results = list(pool.map(one, range(len(jobs))))
    except KeyboardInterrupt:
        print("[bench] interrupted; re-run the same command to resume", file=sys.stderr)
        return 130
    summary = {
        "bench": "learning",
        "task": a.task,
        "profile": a.profile,
        "steps": a.steps,
        "samples": a.samples,
        "horizon": a.horizon,
        "seeds": a.seeds,
        "out": str(out),
        "wall_s": time.perf_counter() - t0,
        "load_avg_1m": os.getloadavg()[0],  # timings on a shared machine mean little without it
        "per_algo": aggregate(results),
        "runs": results,
    }
    (out / "bench_learning.json").write_text(json.dumps(summary, indent=1))
    if a.record:
        path = record(a, argv, summary, machine_text)
        print(f"[bench] recorded {path}; its results page regenerated", file=sys.stderr)
    print(json.dumps(summary))
    return 0 if all(r["ok"] for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
