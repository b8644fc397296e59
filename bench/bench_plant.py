"""The simulated plant's open-loop signature, and the PID baseline on it: one JSON object on stdout.

For the nominal plant intact, buckled, cut and worn, and for ``--seeds``
randomised intact plants (the default for training and evaluation), through
the real actuation chain onto ``services.sim.physics.Rig``:

- tilt gain per direction: achieved / commanded tilt, +roll, −roll, +pitch,
  −pitch (a ``--tilt`` step, held ``--hold`` seconds from the level plate);
  ``asymmetry``: the largest |g+ − g−| / mean(g+, g−) of the two axes;
- the main mode: frequency and damping ratio of the plate's ringing after a
  fast small pitch step (zero crossings and the logarithmic decrement);
- hysteresis: the width (achieved pitch, descending minus ascending branch at
  zero command) of the loop a slow triangle pitch command draws;
- ``ext_effect``: plate motion when servo 1 turns 400 ticks further, over
  what the same turn does to an intact plate (buckled: its buckled strut);
- dead zone: the commanded tilt, as a fraction of the action range, at which
  a puck at rest at the centre starts to slide under a slow pitch ramp;
- the PID (``shared.controllers.PIDController`` from the config's gains):
  corner releases as the evaluation does them (six corners, 30 s each),
  mean error and the "settled" error over each release's last 10 s.

The randomised plants' figures are summarised as mean, std, min and max.

    .venv/bin/python bench/bench_plant.py [--seeds 10] [--pid-corners 6]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import time

import numpy as np


def _cfg(plant: str, seed: int):
    from shared.config import load_config, replace

    cfg = load_config("center")
    if hasattr(cfg.sim, "plant"):
        cfg = replace(cfg, **{"sim.plant": plant})
    else:  # the code before the randomised plant existed: its randomise switch
        cfg = replace(cfg, **{"sim.randomise": plant == "randomised"})
    return replace(cfg, **{"sim.seed": seed})


def _rig(cfg, seed):
    from services.actuation.chain import CommandChain
    from services.sim.physics import Rig

    chain = CommandChain(cfg.actuation, cfg.geometry, smoothing=0.0)
    rig = Rig(cfg, np.random.default_rng(seed))
    rig.set_goal_ticks(chain.level_ticks())
    return rig, chain


def _apply(fault, rig, chain, cfg):
    if fault == "buckle":
        chain.set_buckle(cfg.actuation.buckle_servo_ids)
    elif fault == "cut":
        rig.inject("cut")
    elif fault == "worn":
        rig.inject("wear", level=1.0)
    _hold(rig, chain.level_ticks(), 3.0)


def _hold(rig, ticks, seconds, dt=0.01):
    rig.set_goal_ticks(ticks)
    out = []
    for _ in range(int(round(seconds / dt))):
        rig.step(dt)
        out.append(rig.truth().plate_rpy_rad[:2].copy())
    return np.array(out)


def _fresh(cfg, seed, fault):
    rig, chain = _rig(cfg, seed)
    _apply(fault, rig, chain, cfg)
    return rig, chain


def tilt_gains(cfg, seed, fault, tilt, hold):
    gains = {}
    for name, axis, sign in (("+roll", 0, 1), ("-roll", 0, -1), ("+pitch", 1, 1), ("-pitch", 1, -1)):
        rig, chain = _fresh(cfg, seed, fault)
        base = _hold(rig, chain.level_ticks(), 1.0)[-1]
        cmd = [0.0, 0.0]
        cmd[axis] = sign * tilt
        got = _hold(rig, chain.tilt_to_ticks(*cmd), hold)[-1]
        gains[name] = float((got[axis] - base[axis]) / (sign * tilt))
    asym = max(
        abs(gains["+roll"] - gains["-roll"]) / (0.5 * (gains["+roll"] + gains["-roll"])),
        abs(gains["+pitch"] - gains["-pitch"]) / (0.5 * (gains["+pitch"] + gains["-pitch"])),
    )
    return gains, float(asym)


def mode(cfg, seed, fault, tilt=0.03):
    rig, chain = _fresh(cfg, seed, fault)
    _hold(rig, chain.level_ticks(), 1.0)
    r = _hold(rig, chain.tilt_to_ticks(0.0, tilt), 1.0, dt=0.001)[:, 1]
    # the ringing about the slow part of the response (servo approach, creep): a 60 ms centred
    # moving average is that slow part for the 8-16 Hz modes of these plants
    k = 61
    slow = np.convolve(np.pad(r, k // 2, mode="edge"), np.ones(k) / k, mode="valid")
    osc = (r - slow)[30:700]  # after the servos' fast approach, before the ringing drowns in noise
    s = np.sign(osc)
    cross = np.nonzero(np.diff(s) != 0)[0]
    if len(cross) < 4:
        return None, None
    half = np.diff(cross[:9]) * 0.001
    freq = 1.0 / (2.0 * float(np.mean(half)))
    peaks = [np.abs(osc[a : b + 1]).max() for a, b in zip(cross[:-1], cross[1:], strict=False)]
    deltas = [math.log(peaks[j] / peaks[j + 2]) for j in range(min(4, len(peaks) - 2)) if peaks[j + 2] > 0]
    if not deltas:
        return freq, None
    d = float(np.mean(deltas))
    return freq, d / math.sqrt(4 * math.pi**2 + d * d)


def hysteresis(cfg, seed, fault):
    return loop_width(*_fresh(cfg, seed, fault))


def loop_width(rig, chain, amp=0.06, period=20.0, dt=0.02):
    """Achieved pitch at zero command, descending minus ascending branch, of a triangle pitch command's
    second cycle (``tests/unit/test_sim_hsa.py`` measures its loops with this too)."""
    n = int(period / dt)
    cmds, got = [], []
    for cycle in range(2):
        for k in range(n):
            ph = k / n
            c = amp * (4 * ph if ph < 0.25 else 2 - 4 * ph if ph < 0.75 else 4 * ph - 4)
            rig.set_goal_ticks(chain.tilt_to_ticks(0.0, c))
            rig.step(dt)
            if cycle == 1:
                cmds.append(c)
                got.append(rig.truth().plate_rpy_rad[1])
    cmds, got = np.array(cmds), np.array(got)
    up = np.diff(cmds, prepend=cmds[0] - 1) > 0
    # achieved pitch at zero command on the descending and the ascending branch
    i_down = int(np.argmin(np.where(~up, np.abs(cmds), np.inf)))
    i_up = int(np.argmin(np.where(up, np.abs(cmds), np.inf)))
    return float(got[i_down] - got[i_up])


def ext_effect(cfg, seed, fault, servo=0, ticks=400):
    def move(fault_):
        rig, chain = _fresh(cfg, seed, fault_)
        base_t = chain.level_ticks()
        base = _hold(rig, base_t, 1.5)[-1]
        more = base_t.copy()
        more[servo] += ticks
        return float(np.abs(_hold(rig, more, 1.5)[-1] - base).max())

    return move(fault) / move(None)


def dead_zone(cfg, seed, fault, ramp_s=15.0, top=0.4):
    out = []
    for sign in (1, -1):
        rig, chain = _fresh(cfg, seed, fault)
        rig.place_puck((0.0, 0.0))
        dt = 0.01
        n = int(ramp_s / dt)
        frac = float("nan")
        for k in range(n):
            a = top * (k + 1) / n
            rig.set_goal_ticks(chain.tilt_to_ticks(0.0, sign * a * cfg.actuation.tilt_max_rad))
            rig.step(dt)
            if math.hypot(*rig.truth().puck_xy_m) > 0.002:
                frac = a
                break
        out.append(frac)
    return float(np.nanmean(out)) if not all(math.isnan(v) for v in out) else None


def pid(cfg, seed, fault, corners):
    from services.sim.env import SoftStewartEnv
    from shared.controllers import PIDController

    env = SoftStewartEnv(cfg, seed=seed)
    if fault == "buckle":
        env.inject("buckle")
    elif fault == "cut":
        env.inject("cut")
    elif fault == "worn":
        env.inject("wear", level=1.0)
    steps = int(round(30.0 * cfg.task.control_hz))
    settled = int(round(10.0 * cfg.task.control_hz))
    level = int(round(cfg.task.eval_level_s * cfg.task.control_hz))
    agent = PIDController.from_config(cfg)
    means, tails = [], []
    for _ in range(int(round(3.0 * cfg.task.control_hz))):  # let a fault settle in
        env.step(np.zeros(2))
    for k in range(corners):
        for _ in range(level):
            env.step(np.zeros(2))
        obs = env.release(*env.corner(k))
        agent.reset()
        errs = []
        for _ in range(steps):
            obs, _, _, _, info = env.step(agent.act(obs, explore=False))
            errs.append(info["error_m"])
        means.append(float(np.mean(errs)))
        tails.append(float(np.mean(errs[-settled:])))
    return float(np.mean(means)), float(np.mean(tails))


def signature(cfg, seed, fault, args) -> dict:
    gains, asym = tilt_gains(cfg, seed, fault, args.tilt, args.hold)
    f, z = mode(cfg, seed, fault)
    out = {
        "tilt_gain": {k: round(v, 4) for k, v in gains.items()},
        "asymmetry": round(asym, 4),
        "mode_hz": None if f is None else round(f, 2),
        "damping_ratio": None if z is None else round(z, 3),
        "hysteresis_deg": round(math.degrees(hysteresis(cfg, seed, fault)), 4),
        "ext_effect": round(ext_effect(cfg, seed, fault), 4),
        "dead_zone_frac": None if (d := dead_zone(cfg, seed, fault)) is None else round(d, 4),
    }
    if args.pid_corners > 0:
        m, s = pid(cfg, seed, fault, args.pid_corners)
        out["pid_corner_cm"] = round(100 * m, 3)
        out["pid_settled_cm"] = round(100 * s, 3)
    return out


def _flat(d: dict, prefix="") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def _spread(sigs: list[dict]) -> dict:
    flat = [_flat(s) for s in sigs]
    out = {}
    for k in flat[0]:
        vals = [f[k] for f in flat if f[k] is not None]
        if vals:
            out[k] = {
                "mean": round(statistics.mean(vals), 4),
                "std": round(statistics.pstdev(vals), 4),
                "min": round(min(vals), 4),
                "max": round(max(vals), 4),
            }
    return out


def _commit() -> str | None:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5, check=True
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10, help="randomised plants (seeds 0..N-1)")
    ap.add_argument("--tilt", type=float, default=0.06, help="step of commanded tilt, rad")
    ap.add_argument("--hold", type=float, default=3.0, help="seconds a step is held before reading the gain")
    ap.add_argument("--pid-corners", type=int, default=6, help="corner releases per plant (0: no PID)")
    ap.add_argument("--plants", default="intact,buckle,cut,worn", help="nominal plants to measure")
    args = ap.parse_args()
    t0 = time.perf_counter()
    out: dict = {"bench": "plant", "commit": _commit(), "cpu": platform.processor() or platform.machine()}
    nominal = {}
    for p in [s for s in args.plants.split(",") if s]:
        fault = None if p == "intact" else p
        nominal[p] = signature(_cfg("nominal", 0), 0, fault, args)
    out["nominal"] = nominal
    if args.seeds > 0:
        sigs = [signature(_cfg("randomised", s), s, None, args) for s in range(args.seeds)]
        out["randomised"] = {"seeds": args.seeds, "spread": _spread(sigs), "per_seed": sigs}
    if "intact" in nominal and "pid_corner_cm" in nominal["intact"]:
        ref = nominal["intact"]
        factors = {p: round(v["pid_corner_cm"] / ref["pid_corner_cm"], 3) for p, v in nominal.items()}
        settled = {p: round(v["pid_settled_cm"] / ref["pid_settled_cm"], 3) for p, v in nominal.items()}
        if args.seeds > 0:
            rnd = [s["pid_corner_cm"] for s in out["randomised"]["per_seed"]]
            factors["randomised_mean"] = round(statistics.mean(rnd) / ref["pid_corner_cm"], 3)
            rnd = [s["pid_settled_cm"] for s in out["randomised"]["per_seed"]]
            settled["randomised_mean"] = round(statistics.mean(rnd) / ref["pid_settled_cm"], 3)
        out["pid_corner_factor_vs_intact"] = factors
        out["pid_settled_factor_vs_intact"] = settled
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    out["load_avg_1min"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
