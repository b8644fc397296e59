"""The paper's figures over seeds, drawn from run directories grouped by cell (``reproduce.cell_of``).

- ``rewards-<task>.png`` (Fig. 5a): training reward per algorithm, the mean over
  seeds of each run's moving average with a band of ± one std across seeds;
  the total reward and its position term ``a·P`` (Eq. 2, from the logged puck
  position and setpoint).
- ``corner-paths.png`` (Fig. 4): the evaluation paths from the six corners per
  algorithm, one colour per seed.
- ``grid-heatmap.png`` (Fig. 8): log₁₀ of the MSE at each grid point per
  algorithm, averaged over seeds, on one colour scale.
- ``faults.png`` (Fig. 9): intact vs buckled vs cut per algorithm: the mean
  distance over the last 10 s of each corner trial, one point per trial.

``softstewart report`` draws them for several runs, ``softstewart reproduce``
for its sweep; each returns (file, caption) pairs. Matplotlib's Agg backend.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from services.runs.report import _plate, lattice_cells, smooth
from services.runs.reproduce import ALGO_NAMES, CELLS, cell_of

#: points per band curve (the runs' moving averages are sampled at these many steps)
BAND_POINTS = 300
#: the heatmap's floor (m²): an RMS error of 0.3 mm, below what the camera resolves
MSE_FLOOR_M2 = 1e-7


def _seeds(n: int) -> str:
    return f"{n} seed" + ("" if n == 1 else "s")


def run_cell(run: dict) -> str:
    c = run["cfg"]
    fault = c.supervisor.fault_kind if c.supervisor.fault_at_step > 0 else None
    return cell_of(c.task.name, c.learner.algo, fault, c.task.curriculum_steps)


def group(runs: list[dict]) -> dict[str, list[dict]]:
    """Runs by cell, seeds in order."""
    out: dict[str, list[dict]] = defaultdict(list)
    for run in sorted(runs, key=lambda r: r["cfg"].learner.seed):
        out[run_cell(run)].append(run)
    return dict(out)


def _label(cell: str) -> str:
    c = CELLS.get(cell)
    if c is None:
        return cell
    name = ALGO_NAMES.get(c.algo, c.algo)
    if not c.curriculum:
        name += ", no curriculum"
    return name


def position_reward(run: dict) -> np.ndarray:
    """Per logged step, the reward's position term a·P (the whole reward at zero velocity and action);
    a kept run's log holds it already, as block means (``services/runs/keep.py``)."""
    from shared.reward import reward

    if run.get("position_rewards") is not None:
        return np.asarray(run["position_rewards"], float)
    puck, sp = run["puck_xy"], run["setpoint_xy"]
    zeros = np.zeros_like(puck)
    return np.asarray(reward(puck, zeros, sp, zeros, run["cfg"].reward), float).reshape(-1)


def band(curves: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(steps, mean, std or None) over seeds of their moving averages, up to the shortest run's last step.

    Each run is smoothed over 2 % of its own rows and read at the same steps, so a kept run's
    block means (``services/runs/keep.py``) and another run's per-step log share one band.
    """
    last = min(float(np.asarray(s)[-1]) for s, _ in curves)
    first = max(float(np.asarray(s)[0]) for s, _ in curves)
    n = min(int(np.sum(np.asarray(s) <= last)) for s, _ in curves)
    grid = np.unique(np.linspace(first, last, max(1, min(n, BAND_POINTS))).round())
    ys = np.stack([np.interp(grid, np.asarray(s, float), smooth(v, max(1, len(v) // 50))) for s, v in curves])
    return grid, ys.mean(axis=0), (ys.std(axis=0) if len(ys) > 1 else None)


def plot_reward_bands(groups: dict[str, list[dict]], task: str, path: Path) -> Path | None:
    import matplotlib.pyplot as plt

    cells = [c for c in groups if c in CELLS and CELLS[c].task == task and CELLS[c].group != "fault"
             and any(r["rewards"].size for r in groups[c])]
    if not cells:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), layout="constrained")
    for k, cell in enumerate(cells):
        runs = [r for r in groups[cell] if r["rewards"].size]
        style = "--" if not CELLS[cell].curriculum else "-"
        for ax, values in ((axes[0], [r["rewards"] for r in runs]), (axes[1], [position_reward(r) for r in runs])):
            s, m, sd = band([(r["steps"], v) for r, v in zip(runs, values, strict=True)])
            ax.plot(s, m, color=f"C{k}", ls=style, lw=1.4, label=f"{_label(cell)} ({_seeds(len(runs))})")
            if sd is not None:
                ax.fill_between(s, m - sd, m + sd, color=f"C{k}", alpha=0.2, lw=0)
    for ax, what in zip(axes, ("reward", "position term a·P"), strict=True):
        ax.set_xlabel("training step")
        ax.set_ylabel(what)
        ax.set_title(f"{task} task: {what} (moving average, ± std over seeds)", fontsize=10)
    axes[0].legend(fontsize=8, loc="lower right")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _panels(n: int, size: float = 4.2):
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, n, figsize=(size * n + 1.0, size + 0.6), squeeze=False, layout="constrained")
    return fig, list(axes[0])


def plot_corner_paths(groups: dict[str, list[dict]], path: Path) -> Path | None:
    import matplotlib.pyplot as plt

    cells = [c for c in ("center-mppi", "center-maxdiff", "center-sac") if c in groups
             and any(r["traj"] is not None for r in groups[c])]
    if not cells:
        return None
    fig, axes = _panels(len(cells))
    for ax, cell in zip(axes, cells, strict=True):
        runs = [r for r in groups[cell] if r["traj"] is not None]
        _plate(ax, runs[0]["cfg"])
        for k, run in enumerate(runs):
            for p in run["traj"]["paths_xy_m"]:
                p = np.asarray(p) * 100
                ax.plot(p[:, 0], p[:, 1], color=f"C{k % 10}", lw=0.7, alpha=0.8)
                ax.plot(p[0, 0], p[0, 1], "o", color=f"C{k % 10}", ms=3)
            ax.plot([], [], color=f"C{k % 10}", label=f"seed {run['cfg'].learner.seed}")
        ax.plot(0, 0, "kx", ms=8, mew=1.5)
        err = np.mean([r["eval"]["mean_error_m"] for r in runs]) * 100
        arc = np.mean([r["eval"]["arc_length_m"] for r in runs])
        ax.set_title(f"{_label(cell)}: {err:.2f} cm, arc {arc:.2f} m", fontsize=10)
        ax.legend(fontsize=7, loc="upper right")
    fig.suptitle("Evaluation from the six corners (centre task)", fontsize=11)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_grid_heatmaps(groups: dict[str, list[dict]], path: Path) -> Path | None:
    import matplotlib.pyplot as plt
    from matplotlib.collections import PatchCollection
    from matplotlib.colors import Normalize

    maps = {}
    for cell in ("arbitrary-mppi", "arbitrary-maxdiff", "arbitrary-sac", "nocurriculum-maxdiff"):
        evs = [r["eval"] for r in groups.get(cell, []) if r["eval"] is not None and r["eval"].get("protocol") == "grid"]
        if not evs or len({len(e["segments"]) for e in evs}) != 1 or len(evs[0]["segments"]) < 3:
            continue
        pts = np.array([s["setpoint_xy_m"] for s in evs[0]["segments"]]) * 100
        mse = np.mean([[s["mse_m2"] for s in e["segments"]] for e in evs], axis=0)
        maps[cell] = (pts, np.log10(np.maximum(mse, MSE_FLOOR_M2)), len(evs), float(np.mean([e["mse_m2"] for e in evs])))
    if not maps:
        return None
    allv = np.concatenate([m[1] for m in maps.values()])
    norm = Normalize(vmin=float(allv.min()), vmax=float(allv.max()) if allv.max() > allv.min() else float(allv.min()) + 1)
    fig, axes = _panels(len(maps))
    coll = None
    for ax, (cell, (pts, logm, n, mse)) in zip(axes, maps.items(), strict=True):
        coll = PatchCollection(lattice_cells(pts), cmap="magma_r", norm=norm, edgecolor="w", linewidth=0.4)
        coll.set_array(logm)
        ax.add_collection(coll)
        _plate(ax, groups[cell][0]["cfg"])
        ax.set_title(f"{_label(cell)} ({_seeds(n)}): MSE {mse:.2e} m²", fontsize=10)
    cb = fig.colorbar(coll, ax=axes, shrink=0.85)
    cb.set_label("log₁₀ MSE (m²), mean over seeds")
    fig.suptitle("Arbitrary setpoints: log-MSE at each grid point", fontsize=11)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def settled_trial_errors(run: dict) -> list[float]:
    """Mean distance from the setpoint over the last 10 s (``evaluation.settled_steps``) of each trial."""
    from services.supervisor.evaluation import settled_steps

    n = max(1, settled_steps(run["cfg"]))
    out = []
    for p, sp in zip(run["traj"]["paths_xy_m"], run["traj"]["setpoints_xy_m"], strict=True):
        tail = np.asarray(p, float)[1:][-n:]
        out.append(float(np.linalg.norm(tail - np.asarray(sp, float), axis=1).mean()))
    return out


def plot_faults(groups: dict[str, list[dict]], path: Path) -> Path | None:
    import matplotlib.pyplot as plt

    algos = [a for a in ("mppi", "maxdiff") if any(f"fault-{k}-{a}" in groups for k in ("buckle", "cut"))]
    if not algos:
        return None
    fig, axes = _panels(len(algos), size=4.6)
    rng = np.random.default_rng(0)  # the points' horizontal jitter only
    for ax, algo in zip(axes, algos, strict=True):
        data, labels = [], []
        for cond, cell in (("intact", f"center-{algo}"), ("buckled", f"fault-buckle-{algo}"),
                           ("cut", f"fault-cut-{algo}")):
            runs = [r for r in groups.get(cell, []) if r["traj"] is not None]
            if not runs:
                continue
            vals = [100 * e for r in runs for e in settled_trial_errors(r)]
            data.append(vals)
            labels.append(f"{cond}\n({_seeds(len(runs))})")
        ax.boxplot(data, showfliers=False)
        ax.set_xticks(range(1, len(labels) + 1), labels)
        for k, vals in enumerate(data):
            ax.plot(k + 1 + rng.uniform(-0.12, 0.12, len(vals)), vals, "o", color=f"C{k}", ms=3, alpha=0.7)
        ax.set_ylabel("distance from the centre, last 10 s of a trial (cm)")
        ax.set_title(ALGO_NAMES[algo], fontsize=10)
        ax.set_ylim(bottom=0)
    fig.suptitle("HSAs buckled or cut at mid-run: last 10 s of each corner trial", fontsize=11)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def sweep_figures(runs: list[dict], out: Path, prefix: str = "") -> list[tuple[Path, str]]:
    """Every figure the runs allow, into ``out``; returns (file, caption) pairs."""
    import matplotlib

    matplotlib.use("Agg")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    groups = group(runs)
    made: list[tuple[Path, str]] = []
    for task in ("center", "arbitrary"):
        p = plot_reward_bands(groups, task, out / f"{prefix}rewards-{task}.png")
        if p is not None:
            made.append((p, f"Training reward on the {task} task per algorithm: total and position term, "
                            "mean over seeds with ± one std (Fig. 5a)."))
    for fn, name, caption in (
        (plot_corner_paths, "corner-paths.png", "Evaluation paths from the six corners, one colour per seed (Fig. 4)."),
        (plot_grid_heatmaps, "grid-heatmap.png", "Log-MSE at each of the grid's points, mean over seeds (Fig. 8)."),
        (plot_faults, "faults.png", "Intact vs buckled vs cut: mean distance over the last 10 s of each corner trial "
                                    "(Fig. 9)."),
    ):
        p = fn(groups, out / f"{prefix}{name}")
        if p is not None:
            made.append((p, caption))
    return made

