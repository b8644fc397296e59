"""Simulator throughput: control steps per second of one SoftStewartEnv at the centre task's 10 Hz.

Each control step is 100 physics substeps at 1 kHz plus the actuation chain,
the measurement and the reward. Prints one JSON object: medians over
several repeats of the env alone (smooth exploratory actions that keep the
puck moving, walls included), of the rig alone (physics without chain,
measurement or reward), and of the env closed-loop with the PD baseline;
and each one's CPU milliseconds per step (process time), which a loaded
host disturbs far less than the wall-clock rates.

    .venv/bin/python bench/bench_sim.py [--steps 500] [--repeats 7] [--code DIR]

``--code DIR`` measures the simulator of another checkout (an older commit's worktree) with this
bench, so two commits compare in one session, alternating, on the same measurement.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _actions(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n)[:, None]
    f = rng.uniform(0.02, 0.2, (1, 2))
    return np.clip(0.6 * np.sin(2 * np.pi * f * t) + 0.2 * rng.standard_normal((n, 2)), -1, 1)


def bench_env(cfg, steps: int) -> float:
    from services.sim import SoftStewartEnv

    env = SoftStewartEnv(cfg, seed=0, start_xy=(0.1, 0.05))
    acts = _actions(steps)
    t0, c0 = time.perf_counter(), time.process_time()
    for a in acts:
        env.step(a)
    return steps / (time.perf_counter() - t0), (time.process_time() - c0) / steps


def bench_rig(cfg, steps: int) -> float:
    from services.actuation.chain import CommandChain
    from services.sim.physics import Rig

    chain = CommandChain(cfg.actuation, cfg.geometry)
    ticks = [chain.command_to_ticks(a, 0.1) for a in _actions(steps)]
    rig = Rig(cfg, np.random.default_rng(0))
    rig.place_puck((0.1, 0.05))
    dt = 1.0 / cfg.task.control_hz
    t0, c0 = time.perf_counter(), time.process_time()
    for tk in ticks:
        rig.set_goal_ticks(tk)
        rig.step(dt)
    return steps / (time.perf_counter() - t0), (time.process_time() - c0) / steps


def bench_pd(cfg, steps: int) -> float:
    from services.sim import SoftStewartEnv
    from shared.controllers import PIDController

    env = SoftStewartEnv(cfg, seed=0)
    env.release(*env.corner(0))
    pd = PIDController.from_config(cfg)
    obs = env.observe()
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        obs = env.step(pd.act(obs))[0]
    return steps / (time.perf_counter() - t0), (time.process_time() - c0) / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=500, help="control steps per repeat")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--code", default=None, metavar="DIR",
                    help="measure the simulator code of this checkout instead (e.g. a worktree of an older commit)")
    ap.add_argument("--record", default=None, metavar="NAME",
                    help="also write the figures to docs/results/records/NAME.json")
    argv = sys.argv[1:]
    args = ap.parse_args(argv)
    from bench import results

    if args.record is not None and not results.valid_id(args.record):
        ap.error(f"--record {args.record!r}: use lower-case letters, digits and '-'")
    machine_text = results.machine() if args.record else ""
    code = REPO
    if args.code is not None and args.record is not None:
        ap.error("--record writes this checkout's commit: measure another checkout's code without it")
    if args.code is not None:
        code = Path(args.code).resolve()
        if not (code / "services" / "sim" / "physics.py").is_file():
            ap.error(f"--code {args.code}: no services/sim/physics.py there")
        sys.path.insert(0, str(code))

    from services.sim import physics
    from shared.config import load_config

    if Path(physics.__file__).resolve().parents[2] != code:
        ap.error(f"the simulator imported from {physics.__file__}, not from {code}")

    cfg = load_config("center")
    out: dict = {
        "bench": "sim",
        "control_hz": cfg.task.control_hz,
        "physics_hz": cfg.sim.physics_hz,
        "substeps_per_step": int(round(cfg.sim.physics_hz / cfg.task.control_hz)),
        "steps_per_repeat": args.steps,
        "repeats": args.repeats,
    }
    for name, fn in (("env", bench_env), ("rig", bench_rig), ("env_pd", bench_pd)):
        fn(cfg, min(100, args.steps))  # warm-up
        both = [fn(cfg, args.steps) for _ in range(args.repeats)]
        runs = [r for r, _ in both]
        # CPU time per step: what the code costs, whatever else shares the cores (the least is the least disturbed)
        out[f"{name}_cpu_ms_per_step"] = round(1e3 * min(c for _, c in both), 4)
        out[f"{name}_steps_per_s"] = round(statistics.median(runs), 1)
        # on a shared machine the best repeat is the least disturbed estimate of the code's own speed
        out[f"{name}_steps_per_s_best"] = round(max(runs), 1)
        out[f"{name}_steps_per_s_all"] = [round(r, 1) for r in runs]
    out["control_steps_per_s"] = out["env_steps_per_s"]
    out["real_time_factor"] = round(out["env_steps_per_s"] / cfg.task.control_hz, 1)
    out["target_steps_per_s"] = 1000
    out["goal_steps_per_s"] = 5000
    out["meets_target"] = out["env_steps_per_s"] >= 1000
    out["load_avg_1min"] = round(os.getloadavg()[0], 2)  # other processes sharing the CPU skew the figures
    out["cpus"] = os.cpu_count()
    out["commit"] = results.commit(code)  # which code the figures belong to (+dirty: uncommitted changes)
    out["machine"] = results.machine()
    if args.record:
        rows = [{"part": name, "median": out[f"{name}_steps_per_s"], "best": out[f"{name}_steps_per_s_best"]}
                for name in ("env", "rig", "env_pd")]
        results.record(
            args.record,
            "Simulator speed: control steps per second",
            results.reproducible("python bench/bench_sim.py", argv),
            [{"columns": [["part", "Part"], ["median", "Steps/s (median)"], ["best", "Steps/s (best)"]],
              "rows": rows}],
            machine_text=machine_text,
            order=950,
            setting=f"{out['substeps_per_step']} physics substeps per {out['control_hz']:g} Hz control step, "
                    f"{args.repeats} repeats of {args.steps} steps; real-time factor {out['real_time_factor']}.",
        )
    print(json.dumps(out))


if __name__ == "__main__":
    main()
