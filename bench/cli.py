"""``softstewart bench planner``: the planner benchmark on the command line (the work is in ``bench/planner.py``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from bench import results
from services.cliutil import SET_HELP, fail, load, parse_sets
from shared.config import DEFAULT_PRESET, MODEL_BASED_ALGOS, replace

bench_app = typer.Typer(help="Benchmarks that print JSON figures.", no_args_is_help=True)


@bench_app.command("planner")
def planner(
    algo: str = typer.Option("mppi", help="mppi or maxdiff"),
    samples: int = typer.Option(4096, help="K, sampled action sequences per plan"),
    horizon: int = typer.Option(20, help="H, steps per sequence"),
    iters: int = typer.Option(30, help="plans measured per configuration"),
    realtime: bool = typer.Option(
        True, help="search the largest K that holds the period with training running"
    ),
    rate_hz: float = typer.Option(15.0, help="control rate for the real-time search"),
    k_min: int = typer.Option(256, help="real-time search: smallest K tried (then doubled)"),
    k_max: int = typer.Option(16384, help="real-time search: largest K tried"),
    profile: bool = typer.Option(True, help="include the torch profiler's heaviest ops"),
    preset: str = typer.Option(DEFAULT_PRESET, help="config preset (center, arbitrary, paper, paper-arbitrary)"),
    config: Optional[Path] = typer.Option(None, help="TOML config file on top of the preset"),
    set_: Optional[list[str]] = typer.Option(None, "--set", help=SET_HELP),
    cores: Optional[int] = typer.Option(
        None, help="run on this many of the machine's cores, the training thread too (torch threads and plan "
        "workers at most as many unless --set): what one run of a --jobs 2 sweep holds on two cores"),
    as_json: bool = typer.Option(False, "--json", help="print the JSON only"),
    record: Optional[str] = typer.Option(
        None, "--record", metavar="NAME", help="also write the figures to docs/results/records/NAME.json"
    ),
) -> None:
    """Median/p99 plan time and GFLOP/s per precision against this machine's GEMM roofline; the largest real-time K."""
    if samples < 1 or horizon < 1 or iters < 1:
        fail("--samples, --horizon and --iters must be >= 1")
    if algo not in MODEL_BASED_ALGOS:
        fail(f"--algo must be mppi or maxdiff, got {algo!r}")
    if not rate_hz > 0:
        fail("--rate-hz must be > 0")
    if not 1 <= k_min <= k_max:
        fail("--k-min must be >= 1 and <= --k-max")
    if record is not None and not results.valid_id(record):
        fail(f"--record {record!r}: use lower-case letters, digits and '-'")
    machine_text = results.machine() if record else ""  # the whole machine's cores, before --cores pins
    cfg = load(preset, config, set_, extra={"learner.algo": algo, "learner.horizon": horizon})
    if cores is not None:
        from bench.procstat import pin_cores

        try:
            pinned = pin_cores(cores)
        except ValueError as e:
            fail(str(e))
        fit = {"compute.threads": cores, "compute.plan_workers": min(cfg.compute.plan_workers, cores)}
        cfg = replace(cfg, **{k: v for k, v in fit.items() if k not in parse_sets(set_)})
    from bench import planner as planbench

    try:
        out = planbench.run(
            cfg,
            algo=algo,
            samples=samples,
            horizon=horizon,
            iters=iters,
            realtime=realtime,
            rate_hz=rate_hz,
            profile=profile,
            k_min=k_min,
            k_max=k_max,
        )
    except ValueError as e:
        fail(str(e))
    if cores is not None:
        out["pinned_cores"] = pinned
    if record:
        args = ["--algo", algo, "--samples", str(samples), "--horizon", str(horizon), "--iters", str(iters),
                "--preset", preset]
        if realtime:
            args += ["--rate-hz", str(rate_hz), "--k-min", str(k_min), "--k-max", str(k_max)]
        else:
            args.append("--no-realtime")
        if not profile:
            args.append("--no-profile")
        if cores is not None:
            args += ["--cores", str(cores)]
        if config is not None:
            args += ["--config", str(config)]
        for item in set_ or []:
            args += ["--set", item]
        _record(record, results.reproducible("python -m services.cli bench planner", args), out, machine_text)
    if as_json:
        typer.echo(json.dumps(out, indent=2))
        return
    cpu = out["cpu"]
    typer.echo(f"{cpu['model']} ({cpu['cores']} cores; " + ", ".join(f for f, v in cpu["flags"].items() if v) + ")")
    roof = out["roofline"]
    for prec, c in out["plans"].items():
        typer.echo(
            f"{algo} K={samples} H={horizon} {prec} ({c.get('kernel', '?')}): {c['gflop_per_plan']} GFLOP/plan, median {c['plan_ms']['median']} ms, "
            f"p99 {c['plan_ms']['p99']} ms, {c['gflops_per_s']} GFLOP/s; {c.get('fraction_of_roofline', 0):.0%} of "
            f"this machine's {_prec(prec)} GEMM ({_roof(c, roof, prec)} GFLOP/s), the median of "
            f"{c.get('paired', {}).get('rounds', 1)} rounds, each its fastest plan against its GEMM's best"
        )
    if "core_scaling" in out:
        typer.echo(f"the GEMM on {out['plans']['fp32']['roofline_threads']} threads runs {out['core_scaling']}x "
                   "its one-thread rate" + ("" if out["core_scaling"] >= 1.6 else
                                            ": these cores do not scale now, read the one-core fraction"))
    p = out["precision"]
    typer.echo(f"compute.precision = {p['requested']}: plans in {p['precision']} ({p['reason']}; load {out['load_avg_1m_before']})")
    if "cuda" in out:
        g = out["cuda"]
        typer.echo(
            f"cuda median {g['plan_ms']['median']} ms, p99 {g['plan_ms']['p99']} ms, {g['gflops_per_s']} GFLOP/s"
        )
    if "realtime" in out:
        r = out["realtime"]
        typer.echo(
            f"largest K holding {r['rate_hz']} Hz ({r['period_ms']} ms) with {r['updates_per_step']} updates per step "
            f"running ({r['precision']}): {r['k_max']}"
        )


def _prec(key: str) -> str:
    """A plan entry's precision ("fp32-torch": fp32 on torch ops alone)."""
    return key.split("-")[0]


def _kernels(kernel: str) -> str:
    return "torch ops" if kernel == "torch" else f"{kernel} kernels"


def _roof(plan: dict, roof: dict, prec: str) -> float | None:
    """The GEMM rate a plan's fraction was taken of: the median of its paired rounds' rooflines."""
    return plan.get("paired", {}).get("roofline_gflops_per_s_median", roof.get(_prec(prec) + "_gflops_per_s"))


def _record(name: str, commands: list[str], out: dict, machine_text: str) -> None:
    roof = out.get("roofline", {})
    rows = [{"device": f"cpu, {_prec(prec)}, {_kernels(m.get('kernel', 'torch'))}"
             + (", one worker on one core" if prec.endswith("one-core") else ""),
             "median_ms": m["plan_ms"]["median"], "p99_ms": m["plan_ms"]["p99"], "gflops": m["gflops_per_s"], "gflop_per_plan": m["gflop_per_plan"],
             "roofline": _roof(m, roof, prec), "fraction": m.get("fraction_of_roofline")}
            for prec, m in out.get("plans", {}).items()]
    if "cuda" in out:
        m = out["cuda"]
        rows.append({"device": "cuda", "median_ms": m["plan_ms"]["median"], "p99_ms": m["plan_ms"]["p99"],
                     "gflops": m["gflops_per_s"], "gflop_per_plan": m["gflop_per_plan"]})
    tables = [{"columns": [["device", "Device, precision"], ["median_ms", "Median (ms)"], ["p99_ms", "p99 (ms)"],
                           ["gflops", "GFLOP/s"], ["gflop_per_plan", "GFLOP per plan"],
                           ["roofline", "This machine's GEMM (GFLOP/s)"], ["fraction", "Fraction of it"]],
               "rows": rows}]
    if "core_scaling" in out:
        tables[0]["caption"] = (f"The fraction is of the GEMM on as many threads as the planner's workers; that "
                                f"GEMM ran {out['core_scaling']}x its one-thread rate in this run.")
    if "realtime" in out:
        r = out["realtime"]
        tables.append({"caption": "Largest K holding the period with training running:",
                       "columns": [["rate_hz", "Rate (Hz)"], ["period_ms", "Period (ms)"], ["k_max", "K"],
                                   ["first_failing", "First failing K"]],
                       "rows": [{k: r.get(k) for k in ("rate_hz", "period_ms", "k_max", "first_failing")}]})
    pinned = (f"Pinned to {len(out['pinned_cores'])} of the machine's cores, the training thread too. "
              if "pinned_cores" in out else "")
    results.record(
        name,
        f"Planner speed: {out['algo']} K = {out['samples']}, H = {out['horizon']}",
        commands,
        tables,
        machine_text=machine_text,
        order=900,
        setting=pinned + f"{out['flop_formula']}; torch {out['torch']}, 1-minute load {out['load_avg_1m_before']} "
                f"before and {out['load_avg_1m_after']} after.",
    )


def register(app: typer.Typer) -> None:
    app.add_typer(bench_app, name="bench")
