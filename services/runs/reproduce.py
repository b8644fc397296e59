"""The paper's experiments as a table of cells, and what a sweep over them has left to do (pure).

A *cell* is one row of the paper's experiments: a task, an algorithm and what
is done to the run (Table II's length, a fault at mid-run, no curriculum). A
sweep runs chosen cells × configurations × seeds, each run an ordinary
``softstewart train`` run directory at ``SWEEP/<config>/<cell>/s<seed>``; this
module names the runs, decides from a run directory's own files whether it is
finished, to be resumed or to be started, builds each run's ``train`` command
line, and turns the finished runs' summaries into the results page's tables
and the paper's findings, each marked reproduced or not. The subprocesses,
signals and files are ``services/runs/sweep.py``'s.

The paper's figures (Table III, the MSE ratios of Fig. 8, the fault and
curriculum claims) are quoted from the paper, "Single-shot reinforcement
learning of a soft Stewart platform", as printed.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from shared.config import MODEL_BASED_ALGOS

#: the configurations a cell can run under: (configuration, task) → the preset it starts from
CONFIGS: dict[str, dict[str, str]] = {
    # Table II as written: K = 4096 (on a CPU, the arbitrary task's: CPU_SAMPLES), Eq. 4 with its ε
    # added, no bursts, α in the paper's units
    "paper": {"center": "paper", "arbitrary": "paper-arbitrary"},
    # the project's recommended settings, sized for a small CPU (the default presets)
    "recommended": {"center": "center", "arbitrary": "arbitrary"},
}
#: one-setting variants of "recommended", each with one of the five settings "paper" differs in
#: (the paper preset's own, which a test checks): where the two configurations' outcomes differ,
#: the variant whose outcome is paper's names the setting that makes the difference
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "rec-paper-k": ("paper's K", {"learner.samples": 4096}),
    "rec-updates5": ("5 model updates per step", {"learner.updates_per_step": 5}),
    "rec-eps-add": ("Eq. 4's ε added", {"reward.eps_mode": "add"}),
    "rec-no-bursts": ("no bursts of random tilt", {"task.burst_every_steps": 0}),
    "rec-alpha-score": ("MaxDiff's α in score units", {"learner.alpha_units": "score"}),
}
CONFIGS.update({name: CONFIGS["recommended"] for name in VARIANTS})
#: the algorithms each variant's setting reaches (a test checks that the others act the same with and
#: without it): a variant's runs of another algorithm would be recommended's own runs over again, so
#: it trains none, and its findings take recommended's runs in their place
VARIANT_REACH: dict[str, tuple[str, ...]] = {
    "rec-paper-k": ("mppi", "maxdiff"),
    "rec-updates5": ("mppi", "maxdiff"),
    "rec-eps-add": ("mppi", "maxdiff", "sac"),
    "rec-no-bursts": ("mppi", "maxdiff", "sac"),
    "rec-alpha-score": ("maxdiff",),
}


def reaches(config: str, cell: str) -> bool:
    """Does ``config`` train runs of its own for ``cell`` (every configuration but a variant whose
    setting does not reach the cell's algorithm)?"""
    return config not in VARIANTS or CELLS[cell].algo in VARIANT_REACH[config]


def runs_of(config: str, cell: str) -> str:
    """The configuration whose runs of ``cell`` stand for ``config``'s."""
    return config if reaches(config, cell) else "recommended"
#: (configuration, task) → the K its runs plan with on a CPU, in place of the preset's: the paper's
#: arbitrary runs are 100,000 steps, about 6 h each on one core at K = 4096, so on a CPU they plan
#: with a quarter of it, within what one core holds in real time at 15 Hz with Table II's five
#: updates per step (the record planner-realtime-one-core), as the rig's own CPU would; a GPU
#: (--device cuda) plans Table II's 4096, and the page's K and Device columns say which ran
PAPER_CPU_SAMPLES = 1024
CPU_SAMPLES: dict[tuple[str, str], int] = {(c, "arbitrary"): PAPER_CPU_SAMPLES for c in ("paper", "rec-paper-k")}


def cpu_samples_text(config: str) -> str:
    """Where ``config``'s runs plan with another K on a CPU, for the page ("" where nowhere)."""
    return "".join(f", its {task} cells at K = {k} on a CPU" for (c, task), k in CPU_SAMPLES.items() if c == config)
#: named sets of configurations for ``--configs``
CONFIG_SETS: dict[str, tuple[str, ...]] = {"both": ("paper", "recommended"), "variants": tuple(VARIANTS)}
DEFAULT_CONFIG = "recommended"


def config_sets(config: str) -> dict[str, Any]:
    """The overrides a configuration puts on its preset (a variant's one setting; none for the others)."""
    return dict(VARIANTS[config][1]) if config in VARIANTS else {}


#: the paper's seed count per cell ("five different seeds of each algorithm")
PAPER_SEEDS = 5
ALGO_NAMES = {"mppi": "NN-MPPI", "maxdiff": "MaxDiff", "sac": "SAC", "pd": "PID"}


class ReproduceError(ValueError):
    """A sweep that cannot be planned or continued as asked (one line for the user)."""


@dataclass(frozen=True)
class Cell:
    """One experiment of the paper: what a run of it trains and how it is scored."""

    name: str
    group: str  # "table3" | "fault" | "ablation"
    task: str  # center | arbitrary
    algo: str
    steps: int  # Table II's training length
    fault: str | None = None  # buckle | cut, injected at fault_at
    fault_at: int = 0
    curriculum: bool = True  # False: the arbitrary task's full radius from step 0
    min_seeds: int = 3  # the floor: never fewer (2 for SAC on the arbitrary task and the ablation)

    @property
    def sets(self) -> dict[str, Any]:
        """Config overrides the cell needs beyond the preset (``train --set``)."""
        return {} if self.curriculum else {"task.curriculum_steps": 0}


def _cells() -> dict[str, Cell]:
    cells = [
        # Table III, centre: 10,000 steps; SAC at 5× ("We report SAC results from 50,000 training steps")
        Cell("center-mppi", "table3", "center", "mppi", 10_000),
        Cell("center-maxdiff", "table3", "center", "maxdiff", 10_000),
        Cell("center-sac", "table3", "center", "sac", 50_000),
        # Table III, arbitrary setpoints: 100,000 steps with Algorithm 1's curriculum
        Cell("arbitrary-mppi", "table3", "arbitrary", "mppi", 100_000),
        Cell("arbitrary-maxdiff", "table3", "arbitrary", "maxdiff", 100_000),
        Cell("arbitrary-sac", "table3", "arbitrary", "sac", 100_000, min_seeds=2),
        # the ablation: the arbitrary task without the curriculum
        Cell("nocurriculum-maxdiff", "ablation", "arbitrary", "maxdiff", 100_000, curriculum=False, min_seeds=2),
    ]
    # Fig. 9: half the HSAs buckled or cut "at the midpoint of each training episode"
    for kind in ("buckle", "cut"):
        for algo in ("mppi", "maxdiff"):
            cells.append(Cell(f"fault-{kind}-{algo}", "fault", "center", algo, 10_000, fault=kind, fault_at=5_000))
    return {c.name: c for c in cells}


CELLS: dict[str, Cell] = _cells()
#: named sets of cells for --cells
CELL_SETS = {
    "all": tuple(CELLS),
    "table3": tuple(n for n, c in CELLS.items() if c.group == "table3"),
    "center": tuple(n for n, c in CELLS.items() if c.group == "table3" and c.task == "center"),
    "arbitrary": tuple(n for n, c in CELLS.items() if c.group == "table3" and c.task == "arbitrary"),
    "faults": tuple(n for n, c in CELLS.items() if c.group == "fault"),
    "ablation": ("nocurriculum-maxdiff", "arbitrary-maxdiff"),
}

# -- the paper's figures --------------------------------------------------------------------------
#: Table III: (task, algo) → (Avg. Error, Avg. Std.), cm, on the hardware
PAPER_TABLE3: dict[tuple[str, str], tuple[float, float]] = {
    ("center", "mppi"): (1.98, 0.94),
    ("center", "maxdiff"): (3.72, 2.75),
    ("center", "sac"): (6.38, 5.83),
    ("arbitrary", "mppi"): (5.26, 1.13),
    ("arbitrary", "maxdiff"): (4.37, 0.91),
    ("arbitrary", "sac"): (6.51, 1.71),
}


@dataclass(frozen=True)
class Claim:
    """One of the paper's findings: ``better`` scores lower than ``worse`` on ``metric`` (or, with
    ``near``, ``better`` — the faulted cell — is not worse than ``worse``, the intact one)."""

    key: str
    text: str
    better: str  # cell name
    worse: str
    metric: str  # a key of a run's "eval" summary
    paper: str
    near: bool = False


CLAIMS: tuple[Claim, ...] = (
    Claim("center-mppi-maxdiff", "Centre task: NN-MPPI ahead of MaxDiff", "center-mppi", "center-maxdiff",
          "mean_error_m", "1.98 vs 3.72 cm (Table III)"),
    Claim("center-mppi-sac", "Centre task: NN-MPPI ahead of SAC (SAC at 5× the steps)", "center-mppi",
          "center-sac", "mean_error_m", "1.98 vs 6.38 cm (Table III)"),
    Claim("arbitrary-maxdiff-mppi", "Arbitrary setpoints: MaxDiff ahead of NN-MPPI", "arbitrary-maxdiff",
          "arbitrary-mppi", "mse_m2", "MSE 38 % lower (Fig. 8); 4.37 vs 5.26 cm (Table III)"),
    Claim("arbitrary-maxdiff-sac", "Arbitrary setpoints: MaxDiff ahead of SAC", "arbitrary-maxdiff",
          "arbitrary-sac", "mse_m2", "MSE 61 % lower (Fig. 8); 4.37 vs 6.51 cm (Table III)"),
    Claim("curriculum", "Arbitrary setpoints: the curriculum is necessary (MaxDiff with vs without)",
          "arbitrary-maxdiff", "nocurriculum-maxdiff", "mse_m2",
          "without it the puck \"frequently becomes stuck in a corner\" (no figure)"),
    *(
        Claim(f"fault-{kind}-{algo}", f"{ALGO_NAMES[algo]} {'buckled' if kind == 'buckle' else 'cut'} at "
              "mid-run ends near-identical to intact (last 10 s of each corner trial)", f"fault-{kind}-{algo}",
              f"center-{algo}", "settled_mean_error_m", "\"near-identical evaluation performance\" (Fig. 9)",
              near=True)
        for kind in ("buckle", "cut")
        for algo in ("mppi", "maxdiff")
    ),
)


# -- choosing cells and naming runs ---------------------------------------------------------------
def parse_names(text: str, known: Sequence[str], what: str, sets: dict[str, Sequence[str]] | None = None) -> list[str]:
    """Comma-separated names (or named sets) → the names in order, each once; unknown ones are an error."""
    out: list[str] = []
    for raw in text.split(","):
        name = raw.strip()
        if not name:
            continue
        group = (sets or {}).get(name)
        names = list(group) if group is not None else [name]
        for n in names:
            if n not in known:
                choices = ", ".join([*known, *(sets or {})])
                raise ReproduceError(f"unknown {what} {n!r}; choose from {choices}")
            if n not in out:
                out.append(n)
    if not out:
        raise ReproduceError(f"no {what} given")
    return out


def parse_seeds(text: str) -> list[int]:
    """``0,1,2`` or ``0-4`` (or a mix) → the seeds in order."""
    seeds: list[int] = []
    for raw in text.split(","):
        part = raw.strip()
        if not part:
            continue
        m = re.fullmatch(r"(\d+)-(\d+)", part)
        try:
            got = list(range(int(m[1]), int(m[2]) + 1)) if m else [int(part)]
        except ValueError:
            raise ReproduceError(f"--seeds takes integers and ranges like 0-4, got {part!r}") from None
        seeds += [s for s in got if s not in seeds]
    if not seeds:
        raise ReproduceError("no seeds given")
    return seeds


def scaled(steps: int, scale: float) -> int:
    """A Table II length shortened (or lengthened) by ``scale``, at least one step."""
    return max(1, round(steps * scale))


@dataclass(frozen=True)
class Run:
    """One run of the sweep: a cell under a configuration with one seed."""

    config: str
    cell: Cell
    seed: int
    steps: int
    fault_at: int  # 0: none

    @property
    def key(self) -> str:
        return f"{self.config}/{self.cell.name}/s{self.seed}"

    def dir(self, sweep: Path) -> Path:
        return Path(sweep) / self.config / self.cell.name / f"s{self.seed}"


def plan_runs(configs: Sequence[str], cells: Sequence[str], seeds: Sequence[int], *,
              steps: int | None = None, steps_scale: float = 1.0) -> list[Run]:
    """Every run of the sweep, cell by cell: ``steps`` replaces each cell's length, else ``steps_scale``
    scales it; a fault stays at the same fraction of the run (Table II: the midpoint). A variant
    plans no runs of a cell its setting does not reach (``reaches``)."""
    if steps is not None and steps <= 0:
        raise ReproduceError("--steps must be > 0")
    if not steps_scale > 0:
        raise ReproduceError("--steps-scale must be > 0")
    runs = []
    for config in configs:
        if config not in CONFIGS:
            raise ReproduceError(f"unknown configuration {config!r}; choose from {', '.join(CONFIGS)}")
        for name in cells:
            cell = CELLS[name]
            n = steps if steps is not None else scaled(cell.steps, steps_scale)
            fault_at = 0
            if cell.fault:
                fault_at = min(max(1, round(n * cell.fault_at / cell.steps)), n - 1)
                if n < 2:
                    raise ReproduceError(f"{name}: a fault needs a run of at least 2 steps")
            if reaches(config, name):
                runs.extend(Run(config, cell, seed, n, fault_at) for seed in seeds)
    return runs


def missing_presets(configs: Iterable[str], cells: Iterable[str], presets: Iterable[str]) -> list[str]:
    """The presets the asked configurations need that this checkout lacks."""
    have = set(presets)
    need = {CONFIGS[c][CELLS[n].task] for c in configs for n in cells}
    return sorted(need - have)


# -- what a run directory says ---------------------------------------------------------------------
def run_state(summary: dict | None, has_config: bool, has_checkpoint: bool, steps: int) -> str:
    """What a run of ``steps`` needs, from its directory's files.

    ``done``: its summary says it trained ``steps`` and was evaluated; ``resume``: a checkpoint to
    continue from (``train --resume``: a killed run, or a finished shorter one lengthened);
    ``restart``: it was started but died before its first checkpoint (nothing to keep); ``fresh``:
    no run there yet.
    """
    if summary is not None and summary.get("steps") == steps and summary.get("eval"):
        return "done"
    if summary is not None and isinstance(summary.get("steps"), int) and summary["steps"] > steps:
        raise ReproduceError(
            f"it already trained {summary['steps']} steps, more than the {steps} asked; "
            "use another --out for a shorter sweep"
        )
    if has_config and has_checkpoint:
        return "resume"
    if has_config:
        return "restart"
    return "fresh"


@dataclass(frozen=True)
class Options:
    """What every run of a sweep is trained with beyond its cell (the sweep's settings)."""

    samples: int | None = None
    horizon: int | None = None
    eval_steps: int | None = None
    device: str | None = None
    threads: int | None = None
    sets: dict[str, Any] = field(default_factory=dict)

    def settings(self) -> dict[str, Any]:
        """The settings a continued sweep must keep (the device and threads may change)."""
        return {"samples": self.samples, "horizon": self.horizon, "eval_steps": self.eval_steps,
                "sets": dict(sorted(self.sets.items()))}


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def run_samples(run: Run, opts: Options) -> int | None:
    """The K a new run is told to plan with: the sweep's ``--samples``, else its configuration's K on a
    CPU (``CPU_SAMPLES``; not for an algorithm that does not plan), else none (the preset's)."""
    if opts.samples is not None or "learner.samples" in opts.sets:
        return opts.samples
    if (opts.device or "cpu") != "cpu" or run.cell.algo not in MODEL_BASED_ALGOS:
        return None
    return CPU_SAMPLES.get((run.config, run.cell.task))


def train_args(run: Run, run_dir: Path, state: str, opts: Options) -> list[str]:
    """The ``softstewart train`` arguments of a run in ``state`` (``fresh``/``restart`` or ``resume``)."""
    args = ["train", "--json"]
    if state == "resume":
        args += ["--resume", str(run_dir), "--steps", str(run.steps)]
    else:
        preset = CONFIGS[run.config][run.cell.task]
        args += ["--algo", run.cell.algo, "--task", run.cell.task, "--preset", preset, "--seed", str(run.seed),
                 "--steps", str(run.steps), "--out", str(run_dir)]
        if run.fault_at:
            args += ["--fault-at", str(run.fault_at), "--fault", str(run.cell.fault)]
        samples = run_samples(run, opts)
        sets = {**config_sets(run.config), **opts.sets, **run.cell.sets}
        if samples is not None:  # the sweep's or the CPU's K, over a variant's
            sets.pop("learner.samples", None)
        for flag, v in (("--samples", samples), ("--horizon", opts.horizon)):
            if v is not None:
                args += [flag, str(v)]
        for key, v in sets.items():
            args += ["--set", f"{key}={_toml_value(v)}"]
    for flag, v in (("--device", opts.device), ("--threads", opts.threads), ("--eval-steps", opts.eval_steps)):
        if v is not None:
            args += [flag, str(v)]
    return args


# -- figures of finished runs ----------------------------------------------------------------------
def _mean(xs: Sequence[float]) -> float | None:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return sum(xs) / len(xs) if xs else None


def _sd(xs: Sequence[float]) -> float | None:
    """Sample standard deviation (over seeds), None below two values."""
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    if len(xs) < 2:
        return None
    m = sum(xs) / len(xs)
    return math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1))


def cell_stats(summaries: Sequence[dict]) -> dict[str, Any]:
    """Per cell: the mean over seeds of each figure, the spread of the seeds' mean errors, compute."""
    ev = [s["eval"] for s in summaries]
    keys = ("mean_error_m", "std_error_m", "mse_m2", "arc_length_m", "settled_mean_error_m",
            "settled_std_error_m", "settled_offset_m", "settled_wobble_m")
    out: dict[str, Any] = {"seeds": sorted(s["seed"] for s in summaries), "n": len(summaries)}
    for k in keys:
        vals = [e.get(k) for e in ev]
        out[k] = _mean(vals)
        out[k + "_per_seed"] = vals
        out[k + "_seed_sd"] = _sd(vals)
    out["compute_s"] = sum(s.get("train_wall_s", 0.0) + s.get("eval_wall_s", 0.0) for s in summaries)
    out["compute_s_per_run"] = out["compute_s"] / len(summaries) if summaries else None
    out["samples"] = sorted({s.get("samples") for s in summaries if s.get("samples") is not None})
    out["devices"] = sorted({str(s.get("device")) for s in summaries if s.get("device") is not None})
    out["steps"] = sorted({s.get("steps") for s in summaries})
    out["plan_ms_p50"] = _mean([s.get("plan_ms_p50") for s in summaries])
    return out


def costs_like(config: str) -> str:
    """The configuration whose steps cost about what ``config``'s do: a variant's is recommended's,
    or paper's where it plans with paper's K; any other's, its own."""
    if config not in VARIANTS:
        return config
    return "paper" if "learner.samples" in VARIANTS[config][1] else "recommended"


def _like(a: Cell, b: Cell) -> bool:
    """Cells whose steps cost about the same: one task, and both planners or neither."""
    return a.task == b.task and (a.algo == "sac") == (b.algo == "sac")


def compute_left(runs: Sequence[Run], finished: dict[tuple[str, str], list[dict]],
                 started: dict[str, tuple[int, float]], machines: dict[str, list[str]] | None = None,
                 here: str | None = None) -> tuple[float, list[Run]]:
    """The compute (s) the unfinished ``runs`` still need, and those with no estimate yet.

    A run's training time a step is the first there is of: its own so far (``started``: the step and
    training wall time of its newest checkpoint, by run key), its cell's finished runs' (``finished``:
    their summaries, by configuration and cell), its cell's started runs', then the same two of the
    configuration's like cells (``_like``; a variant's: also those of the configuration it costs like,
    ``costs_like``); its evaluation costs what its cell's finished runs' did, else a like cell's. The
    figures are the machines' that trained those runs; where ``machines`` (the CPUs that trained each run,
    by key) and ``here`` (this CPU) are given, for both figures the cell's and then the like cells' runs
    trained on this CPU alone come first, since the CPUs of this project's machines train at rates far apart.
    """

    def cell(key: str) -> tuple[str, str]:
        config, name, _ = key.split("/")
        return config, name

    def ours(key: str) -> bool:
        return (machines or {}).get(key) == [here]

    def done(match, only_here: bool) -> list[dict]:
        return [s for k, ss in finished.items() if match(*k) for s in ss
                if not only_here or ours(f"{k[0]}/{k[1]}/s{s.get('seed')}")]

    def rate(match, only_here: bool) -> float | None:
        per = [s["train_wall_s"] / s["steps"] for s in done(match, only_here)
               if s.get("train_wall_s") and s.get("steps")]
        return _mean(per) if per else _mean([w / n for k, (n, w) in started.items() if n > 0
                                             and match(*cell(k)) and (not only_here or ours(k))])

    total, unknown = 0.0, []
    for run in runs:
        def same(c: str, n: str, run: Run = run) -> bool:
            return (c, n) == (run.config, run.cell.name)

        def like(c: str, n: str, run: Run = run) -> bool:
            return c in (run.config, costs_like(run.config)) and n in CELLS and _like(CELLS[n], run.cell)

        order = [(m, h) for h in (True, False) for m in (same, like) if here is not None or not h]
        step, wall = started.get(run.key, (0, 0.0))
        per_step = wall / step if step > 0 else next(
            (r for m, h in order if (r := rate(m, h)) is not None), None)
        if per_step is None:
            unknown.append(run)
            continue
        evals = [_mean([s.get("eval_wall_s") for s in done(m, h)]) for m, h in order]
        total += per_step * max(0, run.steps - step) + next((e for e in evals if e), 0.0)
    return total, unknown


def compare(better: Sequence[float], worse: Sequence[float], near: bool = False) -> dict[str, Any]:
    """Is ``better`` (per-seed figures) lower than ``worse``, beyond the seeds' spread?

    The difference of the means counts when it exceeds twice its standard error (Welch's, from
    the seeds' sample variances). ``near``: the claim is that ``better`` is *not worse*, which holds
    unless it is higher by more than that.
    """
    b = [x for x in better if x is not None and math.isfinite(x)]
    w = [x for x in worse if x is not None and math.isfinite(x)]
    out: dict[str, Any] = {"n_better": len(b), "n_worse": len(w)}
    if not b or not w:
        out["verdict"] = "not run"
        return out
    mb, mw = sum(b) / len(b), sum(w) / len(w)
    out.update(mean_better=mb, mean_worse=mw, lower_pct=100 * (1 - mb / mw) if mw > 0 else None)
    sb, sw = _sd(b), _sd(w)
    if sb is None or sw is None:
        out["verdict"] = "not decided (needs two seeds on each side)"
        return out
    se = math.sqrt(sb**2 / len(b) + sw**2 / len(w))
    out["se"] = se
    diff = mw - mb  # > 0: better is lower
    if near:
        out["verdict"] = "not reproduced (worse beyond the seeds' spread)" if -diff > 2 * se else "reproduced"
    elif diff > 2 * se:
        out["verdict"] = "reproduced"
    elif -diff > 2 * se:
        out["verdict"] = "not reproduced (the opposite)"
    else:
        out["verdict"] = "not reproduced (within the seeds' spread)"
    return out


# -- the results page's record ----------------------------------------------------------------------
def _cm(x: float | None) -> float | None:
    return None if x is None else 100 * x


def _k(stats: dict) -> str:
    return " / ".join(str(k) for k in stats["samples"]) or "—"


def _min(x: float | None) -> float | None:
    return None if x is None else x / 60


def tables(summaries: dict[tuple[str, str], list[dict]]) -> tuple[list[dict], dict[str, Any]]:
    """The record's tables from {(config, cell): [summary per seed]}; also the figures as data."""
    stats = {key: cell_stats(runs) for key, runs in summaries.items() if runs}
    configs = [c for c in CONFIGS if any(k[0] == c for k in stats)]
    main = [c for c in configs if c not in VARIANTS]  # a variant's runs: in the table of paper's settings
    cm, mins = ".2f", ".1f"

    def cells_of(group: str):
        for config in main:
            for name, cell in CELLS.items():
                if cell.group == group and (config, name) in stats:
                    yield config, cell, stats[(config, name)]

    t3_rows = []
    for config, cell, st in cells_of("table3"):
        paper = PAPER_TABLE3.get((cell.task, cell.algo), (None, None))
        t3_rows.append({
            "config": config, "task": cell.task, "algo": ALGO_NAMES[cell.algo], "steps": st["steps"],
            "k": _k(st) if cell.algo != "sac" else "—", "seeds": f"{st['n']} ({seed_text(st['seeds'])})",
            "err": _cm(st["mean_error_m"]), "std": _cm(st["std_error_m"]),
            "spread": _cm(st["mean_error_m_seed_sd"]), "mse": st["mse_m2"], "arc": st["arc_length_m"],
            "paper_err": paper[0], "paper_std": paper[1], "min": _min(st["compute_s_per_run"]),
            "device": ", ".join(st["devices"]),
        })
    t3 = {
        "caption": "Table III beside the paper (whose figures are from the hardware): mean over seeds of each "
                   "run's mean distance error (Avg. Error) and of its standard deviation (Avg. Std.), the spread "
                   "of the seeds' mean errors, the MSE, the mean arc length of an evaluation path, and compute "
                   "per run.",
        "columns": [["config", "Config"], ["task", "Task"], ["algo", "Algorithm"], ["steps", "Steps"], ["k", "K"],
                    ["seeds", "Seeds"], ["err", "Avg. error (cm)", cm], ["std", "Avg. std (cm)", cm],
                    ["spread", "Seed spread (cm)", cm], ["mse", "MSE (m²)", ".2e"], ["arc", "Arc (m)", ".2f"],
                    ["paper_err", "Paper avg. error (cm)", cm], ["paper_std", "Paper avg. std (cm)", cm],
                    ["min", "Compute per run (min)", mins], ["device", "Device"]],
        "rows": t3_rows,
    }
    fault_rows = []
    for config in main:
        for algo in ("mppi", "maxdiff"):
            for cond, name in (("intact", f"center-{algo}"), ("buckled", f"fault-buckle-{algo}"),
                               ("cut", f"fault-cut-{algo}")):
                st = stats.get((config, name))
                if st is None or not any((config, f"fault-{k}-{algo}") in stats for k in ("buckle", "cut")):
                    continue
                fault_rows.append({
                    "config": config, "algo": ALGO_NAMES[algo], "cond": cond, "seeds": st["n"],
                    "settled": _cm(st["settled_mean_error_m"]), "settled_std": _cm(st["settled_std_error_m"]),
                    "spread": _cm(st["settled_mean_error_m_seed_sd"]), "offset": _cm(st["settled_offset_m"]),
                    "wobble": _cm(st["settled_wobble_m"]), "err": _cm(st["mean_error_m"]),
                    "arc": st["arc_length_m"], "min": _min(st["compute_s_per_run"]),
                })
    faults = {
        "caption": "Faults at mid-run (three HSAs buckled or cut; Fig. 9), scored like the paper over the last "
                   "10 s of each corner trial: the mean distance, its std, the seeds' spread, where the puck "
                   "rests (offset) and how much it moves about that (wobble); then the whole trial's error.",
        "columns": [["config", "Config"], ["algo", "Algorithm"], ["cond", "HSAs"], ["seeds", "Seeds"],
                    ["settled", "Last 10 s error (cm)", cm], ["settled_std", "Last 10 s std (cm)", cm],
                    ["spread", "Seed spread (cm)", cm], ["offset", "Offset (cm)", cm], ["wobble", "Wobble (cm)", cm],
                    ["err", "Whole trial error (cm)", cm], ["arc", "Arc (m)", ".2f"],
                    ["min", "Compute per run (min)", mins]],
        "rows": fault_rows,
    }
    abl_rows = []
    for config in main:
        pair = [(config, "arbitrary-maxdiff"), (config, "nocurriculum-maxdiff")]
        if pair[1] not in stats:
            continue
        for key in pair:
            st = stats.get(key)
            if st is None:
                continue
            abl_rows.append({
                "config": config, "curriculum": key[1] == "arbitrary-maxdiff", "seeds": st["n"],
                "err": _cm(st["mean_error_m"]), "std": _cm(st["std_error_m"]),
                "spread": _cm(st["mean_error_m_seed_sd"]), "mse": st["mse_m2"], "arc": st["arc_length_m"],
                "min": _min(st["compute_s_per_run"]),
            })
    ablation = {
        "caption": "The curriculum's effect: MaxDiff on arbitrary setpoints with Algorithm 1's curriculum and "
                   "with the full radius from step 0.",
        "columns": [["config", "Config"], ["curriculum", "Curriculum"], ["seeds", "Seeds"],
                    ["err", "Avg. error (cm)", cm], ["std", "Avg. std (cm)", cm], ["spread", "Seed spread (cm)", cm],
                    ["mse", "MSE (m²)", ".2e"], ["arc", "Arc (m)", ".2f"], ["min", "Compute per run (min)", mins]],
        "rows": abl_rows,
    }
    finding_rows, findings = [], []
    for config in configs:
        for claim in CLAIMS:
            if not (reaches(config, claim.better) or reaches(config, claim.worse)):
                continue  # a variant whose setting reaches neither side: recommended's finding over again
            b = stats.get((runs_of(config, claim.better), claim.better))
            w = stats.get((runs_of(config, claim.worse), claim.worse))
            if b is None or w is None:
                continue
            cmp = compare(b[claim.metric + "_per_seed"], w[claim.metric + "_per_seed"], claim.near)
            unit = "MSE" if claim.metric == "mse_m2" else "error"
            ours = _ours_text(cmp, claim.metric, unit)
            findings.append({"config": config, "claim": claim.key, "ours": ours, **cmp})
            if config in VARIANTS:
                continue
            finding_rows.append({"config": config, "claim": claim.text, "paper": claim.paper, "ours": ours,
                                 "seeds": f"{cmp['n_better']} / {cmp['n_worse']}", "verdict": cmp["verdict"]})
    findings_table = {
        "caption": "The paper's findings, computed from the runs above: a difference counts when it exceeds twice "
                   "its standard error over seeds (Welch); \"near-identical\" holds unless the faulted runs are "
                   "worse by more than that.",
        "columns": [["config", "Config"], ["claim", "Claim"], ["paper", "Paper"], ["ours", "Here (mean over seeds)"],
                    ["seeds", "Seeds"], ["verdict", "Verdict"]],
        "rows": finding_rows,
    }
    setting_rows = []
    by_claim = {(f["config"], f["claim"]): f for f in findings}
    for claim in CLAIMS:
        rec, pap = by_claim.get(("recommended", claim.key)), by_claim.get(("paper", claim.key))
        variants = [v for v in VARIANTS if (v, claim.key) in by_claim]
        if rec is None or not variants:
            continue
        differ = _differ(pap, rec)
        for config, setting in (("recommended", "none (recommended)"), ("paper", "all five (paper)"),
                                *((v, VARIANTS[v][0]) for v in variants)):
            f = by_claim.get((config, claim.key))
            if f is None:
                continue
            like = "—"
            if config in VARIANTS and differ:
                like = {pap["verdict"]: "paper's", rec["verdict"]: "recommended's"}.get(f["verdict"], "neither")
            setting_rows.append({"claim": claim.text, "setting": setting, "ours": f["ours"],
                                 "seeds": f"{f['n_better']} / {f['n_worse']}", "verdict": f["verdict"], "like": like})
    settings = {
        "caption": "One of paper's five settings at a time on recommended (`--configs variants`): where the two "
                   "configurations' verdicts on a claim differ, a variant whose verdict is paper's names a setting "
                   "that makes the difference.",
        "columns": [["claim", "Claim"], ["setting", "Paper's setting"], ["ours", "Here (mean over seeds)"],
                    ["seeds", "Seeds"], ["verdict", "Verdict"], ["like", "Verdict as"]],
        "rows": setting_rows,
    }
    both_rows = []
    if len(main) > 1:
        for name, cell in CELLS.items():
            a, b = stats.get(("recommended", name)), stats.get(("paper", name))
            if a is None or b is None:
                continue
            metric = "settled_mean_error_m" if cell.fault else ("mse_m2" if cell.task == "arbitrary" else "mean_error_m")
            cmp = compare(a[metric + "_per_seed"], b[metric + "_per_seed"])
            verdict = {"reproduced": "recommended better", "not reproduced (the opposite)": "paper better"}.get(
                cmp["verdict"], "no difference beyond the seeds' spread"
                if cmp["verdict"].endswith("spread)") else cmp["verdict"])
            both_rows.append({"cell": name, "metric": metric, "ours": _ours_text(cmp, metric, "recommended's"),
                              "seeds": f"{cmp['n_better']} / {cmp['n_worse']}", "verdict": verdict})
    both = {
        "caption": "The two configurations side by side, cell by cell (recommended vs paper; the metric each "
                   "cell is judged by): a difference counts beyond twice its standard error over seeds.",
        "columns": [["cell", "Cell"], ["metric", "Metric"], ["ours", "Recommended vs paper"], ["seeds", "Seeds"],
                    ["verdict", "Outcome"]],
        "rows": both_rows,
    }
    cells_table = {
        "caption": "Each cell's runs: seeds, steps, K, device, plan time and compute (train + evaluation).",
        "columns": [["config", "Config"], ["cell", "Cell"], ["seeds", "Seeds"], ["steps", "Steps"], ["k", "K"],
                    ["device", "Device"], ["plan", "Plan p50 (ms)", ".1f"], ["min", "Compute per run (min)", mins],
                    ["total_h", "Compute, all seeds (h)", ".2f"]],
        "rows": [
            {"config": c, "cell": n, "seeds": seed_text(st["seeds"]), "steps": st["steps"],
             "k": _k(st) if CELLS[n].algo != "sac" else "—",
             "device": ", ".join(st["devices"]), "plan": st["plan_ms_p50"], "min": _min(st["compute_s_per_run"]),
             "total_h": st["compute_s"] / 3600}
            for (c, n), st in sorted(stats.items(), key=lambda kv: (configs.index(kv[0][0]), list(CELLS).index(kv[0][1])))
        ],
    }
    out = [t for t in (t3, faults, ablation, findings_table, both, settings, cells_table) if t["rows"]]
    data = {"cells": {f"{c}/{n}": st for (c, n), st in stats.items()}, "findings": findings,
            "differences": difference_notes(findings, {k: st["seeds"] for k, st in stats.items()}),
            "table3": 0 if t3_rows else None}  # the index of Table III among the tables (the headline)
    return out, data


def _decided(verdict: str) -> bool:
    return verdict.startswith(("reproduced", "not reproduced"))


def _differ(paper: dict | None, recommended: dict | None) -> bool:
    """Do the two configurations' findings on a claim reach different verdicts (both decided)?"""
    return (paper is not None and recommended is not None and _decided(paper["verdict"])
            and _decided(recommended["verdict"]) and paper["verdict"] != recommended["verdict"])


def difference_notes(findings: Sequence[dict], seeds: dict[tuple[str, str], Sequence[int]]) -> list[str]:
    """For each claim on which ``paper`` and ``recommended`` differ, the page's line on which of paper's
    settings makes the difference: the variants whose verdict is paper's, with their runs, or the
    command that runs the variants not decided yet.

    ``seeds``: the seeds that finished, by (configuration, cell).
    """
    by = {(f["config"], f["claim"]): f for f in findings}

    def shown(v: str, cell: str) -> str:  # the runs that stand for variant v's of cell
        return f"`{runs_of(v, cell)}/{cell}` seeds {seed_text(seeds[(runs_of(v, cell), cell)])}"

    def alone(vs: list[str], claim: Claim) -> str:  # each variant's setting, with the runs that show it
        return "; ".join(f"{VARIANTS[v][0]} alone ({shown(v, claim.better)}, {shown(v, claim.worse)})" for v in vs)

    notes = []
    for claim in CLAIMS:
        pap, rec = by.get(("paper", claim.key)), by.get(("recommended", claim.key))
        if not _differ(pap, rec):
            continue
        assert pap is not None and rec is not None
        makers, others, undecided = [], [], []
        inert = [v for v in VARIANTS if not (reaches(v, claim.better) or reaches(v, claim.worse))]
        for v in VARIANTS:
            if v in inert:
                continue
            f = by.get((v, claim.key))
            if f is None or not _decided(f["verdict"]):
                undecided.append(v)
            else:
                (makers if f["verdict"] == pap["verdict"] else others).append(v)

        text = (f"`paper` and `recommended` differ on \"{claim.text}\" (paper: {pap['verdict']}; "
                f"recommended: {rec['verdict']}).")
        if makers:
            one = len(makers) == 1
            text += (f" Paper's verdict comes back on recommended with {alone(makers, claim)}: the setting"
                     f"{'' if one else 's'} that make{'s' if one else ''} the difference.")
        elif not undecided:
            text += (" None of paper's settings that reach these algorithms brings paper's verdict back on "
                     "recommended alone: they make the difference together.")
        if others:
            text += f" It does not come back with {alone(others, claim)}."
        if undecided:
            n = max(CELLS[claim.better].min_seeds, CELLS[claim.worse].min_seeds)
            which = "variants" if len(undecided) + len(inert) == len(VARIANTS) else ",".join(undecided)
            lead = "Of the others, the" if makers else ("The other" if others else "The")
            text += (f" {lead} one-setting variants that would "
                     f"{'name the setting' if not makers else 'add to it'} are not decided yet "
                     f"({len(undecided)} of {len(VARIANTS) - len(inert)}): `softstewart reproduce --configs "
                     f"{which} --cells {claim.better},{claim.worse} --seeds {seed_text(range(n), ',')}`.")
        if inert:
            text += (" " + " and ".join(VARIANTS[v][0] for v in inert)
                     + f" reach{'es' if len(inert) == 1 else ''} neither algorithm.")
        notes.append(text)
    return notes


def _pct(x: float | None) -> str:
    return "" if x is None else f"{x:.0f} %"


def _ours_text(cmp: dict, metric: str, unit: str) -> str:
    if "mean_better" not in cmp:
        return ""
    scale, fmt = (1.0, ".2e") if metric == "mse_m2" else (100.0, ".2f")
    suffix = " m²" if metric == "mse_m2" else " cm"
    text = f"{format(cmp['mean_better'] * scale, fmt)} vs {format(cmp['mean_worse'] * scale, fmt)}{suffix}"
    pct = cmp.get("lower_pct")
    if pct is not None:
        text += f" ({unit} {_pct(abs(pct))} {'lower' if pct >= 0 else 'higher'})"
    return text


def seed_text(seeds: Sequence[int], sep: str = ", ") -> str:
    """0, 1, 2, 3, 4 → 0-4; 0, 2 → 0, 2 (``sep=","``: as ``--seeds`` takes them)."""
    s = sorted(seeds)
    if len(s) > 2 and s == list(range(s[0], s[-1] + 1)):
        return f"{s[0]}-{s[-1]}"
    return sep.join(map(str, s))


def cell_of(task: str, algo: str, fault_kind: str | None, curriculum_steps: int) -> str:
    """The cell a run belongs to, from its config (``softstewart report`` groups any runs by it)."""
    if fault_kind:
        return f"fault-{fault_kind}-{algo}"
    if task == "arbitrary" and curriculum_steps == 0:
        return f"nocurriculum-{algo}"
    return f"{task}-{algo}"
