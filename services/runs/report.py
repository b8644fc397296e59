"""The run report: the paper's pictures as PNG and a Table III-like Markdown summary.

Per run: the training reward curve (``reward.png``), the evaluation paths on
the hexagonal plate (``eval_paths.png``) and, for the 98-point grid, the
log-MSE heatmap over the plate (``mse_heatmap.png``). For several runs also
``table.md`` (one row per run, then mean error ± std aggregated per
algorithm and task, as Table III averages the seeds' errors and stds),
``rewards.png`` with every run's smoothed reward curve, and the paper's
figures over seeds (``services/runs/figures.py``: reward bands, corner paths,
grid heatmaps, intact vs faulted).

Reads only the run directory's config.toml, metrics.jsonl (a kept run's
metrics.jsonl.gz, ``services/runs/keep.py``), eval.json and eval_traj.npz
(``shared.rundir``; written by ``train`` and by a run on the bus alike); draws
with matplotlib's Agg backend, no display needed.
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from shared import rundir


class ReportError(Exception):
    """A run directory that cannot be reported on (one line for the user)."""


def _load_run(run_dir: Path) -> dict:
    from shared.config import ConfigError, load_config

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ReportError(f"{run_dir}: no such run directory")
    if not (run_dir / rundir.CONFIG).is_file():
        raise ReportError(f"{run_dir} is not a run directory (no config.toml)")
    try:
        cfg = load_config(path=run_dir / rundir.CONFIG)
    except ConfigError as e:
        raise ReportError(f"{run_dir}: {e}") from None
    from services.runs.keep import is_compact

    steps, rewards, faults, puck, setpoint, position = [], [], [], [], [], []
    rows = rundir.read_metrics(run_dir)  # a line cut by a crash is skipped
    compact = is_compact(rows)
    block = max([int(rec.get("n", 1)) for rec in rows] or [1]) if compact else 1
    for rec in rows:
        if "step" not in rec or "reward" not in rec:
            continue
        steps.append(rec["step"])
        rewards.append(rec["reward"])
        if compact:  # a kept run: block means, the position term computed when it was kept
            position.append(rec.get("position_reward", math.nan))
        else:
            puck.append(rec.get("puck_xy_m", (math.nan, math.nan)))
            setpoint.append(rec.get("setpoint_xy_m", (math.nan, math.nan)))
        if "fault" in rec:
            faults.append((rec.get("fault_step", rec["step"]), rec["fault"]))
    try:
        ev, traj = rundir.read_eval(run_dir)
    except rundir.RunDirError as e:
        raise ReportError(str(e)) from None
    if not steps and ev is None:
        raise ReportError(f"{run_dir}: nothing to report yet (no metrics, no evaluation)")
    return {
        "dir": run_dir,
        "cfg": cfg,
        "steps": np.asarray(steps),
        "rewards": np.asarray(rewards, float),
        "puck_xy": np.asarray(puck, float).reshape(-1, 2),
        "setpoint_xy": np.asarray(setpoint, float).reshape(-1, 2),
        "faults": faults,
        "position_rewards": np.asarray(position, float) if compact else None,
        "block": block,
        "eval": ev,
        "traj": traj,
    }


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average (shorter at the start)."""
    v = np.asarray(values, float)
    if window <= 1 or v.size == 0:
        return v
    c = np.cumsum(np.insert(v, 0, 0.0))
    n = np.arange(1, v.size + 1)
    lo = np.maximum(n - window, 0)
    return (c[n] - c[lo]) / (n - lo)


def _plate(ax, cfg) -> None:
    from matplotlib.patches import Polygon

    from services.supervisor.evaluation import reachable_apothem_m
    from shared.kinematics import hexagon_vertices

    ax.add_patch(
        Polygon(hexagon_vertices(cfg.geometry.plate_side_m) * 100, closed=True, fill=False, lw=2, color="k")
    )
    inner = hexagon_vertices(1.0) * reachable_apothem_m(cfg) / math.cos(math.pi / 6) * 100
    ax.add_patch(Polygon(inner, closed=True, fill=False, lw=0.8, ls="--", color="0.5"))
    r = cfg.geometry.plate_side_m * 100 * 1.05
    ax.set_xlim(-r, r)
    ax.set_ylim(-r, r)
    ax.set_aspect("equal")
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("y (cm)")


def _title(run: dict) -> str:
    c = run["cfg"]
    return f"{c.learner.algo} / {c.task.name} / seed {c.learner.seed}"


def plot_reward(run: dict, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.8))
    s, r = run["steps"], run["rewards"]
    win = max(1, len(r) // 100)
    block = run.get("block", 1)
    ax.plot(s, r, color="0.8", lw=0.5, label="per step" if block == 1 else f"per {block} steps")
    ax.plot(s, smooth(r, win), color="C0", lw=1.5, label=f"mean of {win * block} steps")
    cfg = run["cfg"]
    if cfg.task.name == "arbitrary" and 0 < cfg.task.curriculum_steps <= (s.max() if s.size else 0):
        ax.axvline(cfg.task.curriculum_steps, color="C2", ls="--", lw=1, label="curriculum complete")
    for step, kind in run["faults"]:
        ax.axvline(step, color="C3", ls=":", lw=1.5, label=f"fault: {kind}")
    ax.set_xlabel("training step")
    ax.set_ylabel("reward")
    ax.set_title(f"Training reward — {_title(run)}")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_paths(run: dict, path: Path) -> Path:
    import matplotlib.pyplot as plt

    traj, ev = run["traj"], run["eval"]
    fig, ax = plt.subplots(figsize=(6, 6))
    _plate(ax, run["cfg"])
    paths = traj["paths_xy_m"] * 100
    sps = traj["setpoints_xy_m"] * 100
    cmap = plt.get_cmap("viridis" if len(paths) > 10 else "tab10")
    for k, p in enumerate(paths):
        col = cmap(k / max(len(paths) - 1, 1)) if len(paths) > 10 else cmap(k)
        ax.plot(p[:, 0], p[:, 1], color=col, lw=1.0 if len(paths) <= 10 else 0.6)
        if traj["released"][k]:
            ax.plot(p[0, 0], p[0, 1], "o", color=col, ms=5)
    ax.plot(sps[:, 0], sps[:, 1], "kx", ms=4 if len(sps) > 10 else 8, mew=1.5, label="setpoints")
    ax.plot([], [], "ko", ms=5, label="release")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(
        f"Evaluation ({ev['protocol']}) — {_title(run)}\n"
        f"mean error {100 * ev['mean_error_m']:.2f} ± {100 * ev['std_error_m']:.2f} cm, "
        f"arc {ev['arc_length_m']:.2f} m",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def lattice_cells(pts: np.ndarray) -> list:
    """One hexagon patch per point of a triangular lattice (its Voronoi cell), in the points' units."""
    from matplotlib.patches import RegularPolygon

    if len(pts) < 2:
        return [RegularPolygon((x, y), 6, radius=1.0) for x, y in pts]
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    np.fill_diagonal(d, np.inf)
    h = float(np.median(d.min(axis=1)))  # lattice spacing
    # a lattice point's Voronoi cell is a hexagon of circumradius h/√3; orient it by the lattice
    j = int(np.argmin(d[0]))
    theta = math.atan2(*(pts[j] - pts[0])[::-1]) % (math.pi / 3)
    return [RegularPolygon((x, y), 6, radius=h / math.sqrt(3), orientation=theta) for x, y in pts]


def plot_heatmap(run: dict, path: Path) -> Path:
    import matplotlib.pyplot as plt
    from matplotlib.collections import PatchCollection

    ev = run["eval"]
    pts = np.array([s["setpoint_xy_m"] for s in ev["segments"]]) * 100
    mse = np.array([s["mse_m2"] for s in ev["segments"]])
    logm = np.log10(np.maximum(mse, 1e-12))
    fig, ax = plt.subplots(figsize=(6.4, 5.6))
    coll = PatchCollection(lattice_cells(pts), cmap="magma_r", edgecolor="w", linewidth=0.4)
    coll.set_array(logm)
    ax.add_collection(coll)
    _plate(ax, run["cfg"])
    cb = fig.colorbar(coll, ax=ax, shrink=0.85)
    cb.set_label("log₁₀ MSE (m²)")
    ax.set_title(f"Log-MSE over the plate — {_title(run)}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_rewards_overlay(runs: list[dict], path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.8))
    colours: dict[str, str] = {}
    labelled: set[str] = set()
    for run in runs:
        if not run["rewards"].size:
            continue
        algo = f"{run['cfg'].learner.algo}/{run['cfg'].task.name}"  # one colour per algorithm and task
        col = colours.setdefault(algo, f"C{len(colours) % 10}")
        win = max(1, len(run["rewards"]) // 50)
        label = None if algo in labelled else algo
        labelled.add(algo)
        ax.plot(run["steps"], smooth(run["rewards"], win), color=col, lw=1, alpha=0.8, label=label)
    ax.set_xlabel("training step")
    ax.set_ylabel("reward (smoothed)")
    ax.set_title("Training reward, all runs")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def table(runs: list[dict]) -> str:
    """Markdown: one row per run, then per algorithm and task the mean (over runs) of mean error and std."""
    rows = [
        "| run | algo | task | seed | steps | mean error (cm) | std (cm) | MSE (m²) | arc length (m) |",
        "| --- | --- | --- | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for run in runs:
        ev, c = run["eval"], run["cfg"]
        if ev is None:
            continue
        groups[(c.learner.algo, c.task.name)].append(ev)
        rows.append(
            f"| {run['dir'].name} | {c.learner.algo} | {c.task.name} | {c.learner.seed} | "
            f"{ev.get('trained_steps', '')} | {100 * ev['mean_error_m']:.2f} | {100 * ev['std_error_m']:.2f} | "
            f"{ev['mse_m2']:.2e} | {ev['arc_length_m']:.3f} |"
        )
    rows += [
        "",
        "| algo | task | runs | avg. error (cm) | avg. std (cm) | spread of errors across runs (cm) |",
        "| --- | --- | ---: | ---: | ---: | ---: |",
    ]
    for (algo, task), evs in sorted(groups.items()):
        me = np.array([e["mean_error_m"] for e in evs]) * 100
        sd = np.array([e["std_error_m"] for e in evs]) * 100
        rows.append(
            f"| {algo} | {task} | {len(evs)} | {me.mean():.2f} ± {sd.mean():.2f} | {sd.mean():.2f} | {me.std():.2f} |"
        )
    return "\n".join(rows) + "\n"


def make_report(run_dirs: list[Path], out: Path | None = None) -> list[Path]:
    """Draw every figure the runs allow; returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    if not run_dirs:
        raise ReportError("give at least one run directory")
    runs = [_load_run(Path(d)) for d in run_dirs]
    if out is None:
        out = runs[0]["dir"] / "report" if len(runs) == 1 else runs[0]["dir"].parent / "report"
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    for run in runs:
        prefix = "" if len(runs) == 1 else run["dir"].name + "-"
        if run["rewards"].size:
            files.append(plot_reward(run, out / f"{prefix}reward.png"))
        if run["traj"] is not None and run["eval"] is not None:
            files.append(plot_paths(run, out / f"{prefix}eval_paths.png"))
        if (
            run["eval"] is not None
            and run["eval"].get("protocol") == "grid"
            and len(run["eval"]["segments"]) >= 3
        ):
            files.append(plot_heatmap(run, out / f"{prefix}mse_heatmap.png"))
    (out / "table.md").write_text(table(runs))
    files.append(out / "table.md")
    if len(runs) > 1:
        from services.runs.figures import sweep_figures

        files.append(plot_rewards_overlay(runs, out / "rewards.png"))
        files += [path for path, _caption in sweep_figures(runs, out)]  # the paper's figures over seeds
    return files
