"""Perception benchmark on one core: renderer cost, pipeline rate and latency, accuracy against the truth.

    .venv/bin/python bench/bench_perception.py [--frames 600] [--noise 2.0] [--cpu 0]

Renders a plausible run at 1280×720 (tilts wandering within ±8°, the puck
rolling and bouncing off the walls, a few frames where it is hidden so the
whole-frame reacquisition is exercised), feeds every frame to the perception
pipeline in this process, and prints one JSON object: render ms (p50/p99/max,
the sim's 60 Hz budget is ~8 ms), pipeline latency per frame (frame in → State
out, p50/p99/max), the rate that latency allows, the cost of a whole-frame
search, and the errors against the rendered truth. OpenCV runs one thread,
pupil-apriltags ``nthreads`` = 1, and the process is pinned to one CPU.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DEG = math.pi / 180


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=600)
    p.add_argument("--noise", type=float, default=2.0, help="sensor noise, grey levels (camera.noise_std)")
    p.add_argument("--cpu", type=int, default=-1, help="pin to this CPU (-1: the first one allowed)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)

    allowed = sorted(os.sched_getaffinity(0))
    cpu = allowed[0] if a.cpu < 0 else a.cpu
    os.sched_setaffinity(0, {cpu})
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    import cv2
    import numpy as np

    from services.perception.estimator import Estimator
    from services.sim.render import Renderer, camera_matrix
    from shared.config import load_config, replace

    cv2.setNumThreads(1)
    cfg = replace(load_config(), **{"camera.noise_std": a.noise, "perception.nthreads": 1})
    r = Renderer(cfg, seed=a.seed)
    est = Estimator(cfg, camera_matrix(cfg))
    rng = np.random.default_rng(a.seed)
    fps = cfg.camera.fps

    rpy = np.zeros(3)
    xy, v = np.array([0.0, 0.0]), np.array([0.3, -0.2])
    render_ms, proc_ms, full_ms, tags_ms, puck_ms = [], [], [], [], []
    tilt_err, yaw_err, puck_err, vel_err = [], [], [], []
    n_plate = n_puck = n_visible = 0
    for i in range(a.frames):
        rpy = rpy + rng.normal(0, 0.3 * DEG, 3)
        rpy[:2] = np.clip(rpy[:2], -8 * DEG, 8 * DEG)
        rpy[2] = np.clip(rpy[2], -1 * DEG, 1 * DEG)
        xy = xy + v / fps
        for k in range(2):
            if abs(xy[k]) > 0.16:
                v[k] = -v[k]
        hidden = i % 200 in range(100, 104)  # a hand over the puck now and then
        t0 = time.perf_counter()
        img = r.render(rpy, xy, puck_visible=not hidden)
        t1 = time.perf_counter()
        fulls = est.puck.full_searches + est.tags.full_searches
        s = est.process(img, int(i * 1e9 / fps))
        t2 = time.perf_counter()
        render_ms.append((t1 - t0) * 1e3)
        if est.puck.full_searches + est.tags.full_searches > fulls:
            full_ms.append((t2 - t1) * 1e3)
        else:
            proc_ms.append((t2 - t1) * 1e3)
            tags_ms.append(est.last_stage_ms[0])
            puck_ms.append(est.last_stage_ms[1])
        n_plate += s.plate_valid
        n_visible += not hidden
        if s.plate_valid:
            e = np.degrees(np.abs(np.array(s.plate_rpy_rad) - rpy))
            tilt_err.extend(e[:2])
            yaw_err.append(e[2])
        if s.puck_valid and not hidden:
            n_puck += 1
            puck_err.append(math.hypot(*(np.array(s.puck_xy_m) - xy)) * 1e3)
            if np.all(np.abs(xy) < 0.13):  # away from wall bounces, where the true velocity jumps
                vel_err.append(math.hypot(*(np.array(s.puck_vel_mps) - v)))

    all_ms = np.array(proc_ms + full_ms)

    def q(x, p):
        return round(float(np.percentile(x, p)), 3) if len(x) else None

    out = {
        "bench": "perception",
        "frames": a.frames,
        "size": [cfg.camera.width, cfg.camera.height],
        "cpu": cpu,
        "loadavg_1min_at_end": round(os.getloadavg()[0], 2),  # other work on the machine skews the timings
        "noise_std": a.noise,
        "quad_decimate": cfg.perception.quad_decimate,
        "render_ms": {"p50": q(render_ms, 50), "p99": q(render_ms, 99), "max": round(max(render_ms), 3)},
        "latency_ms": {"p50": q(all_ms, 50), "p99": q(all_ms, 99), "max": round(float(all_ms.max()), 3)},
        "tracking_ms": {"p50": q(proc_ms, 50), "p99": q(proc_ms, 99)},
        "tracking_stage_ms_p50": {"tags": q(tags_ms, 50), "puck": q(puck_ms, 50)},
        "full_search_ms": {
            "count": len(full_ms),
            "p50": q(full_ms, 50),
            "max": round(max(full_ms), 3) if full_ms else None,
        },
        "fps_one_core": round(1e3 / float(all_ms.mean()), 1),
        "keeps_60hz": bool(np.percentile(all_ms, 99) < 1e3 / 60),
        "plate_valid_frac": round(n_plate / a.frames, 4),
        "puck_valid_frac_when_visible": round(n_puck / max(n_visible, 1), 4),
        "tilt_err_deg": {
            "mean": round(float(np.mean(tilt_err)), 4),
            "p95": q(tilt_err, 95),
            "max": round(float(np.max(tilt_err)), 4),
        },
        "yaw_err_deg": {"mean": round(float(np.mean(yaw_err)), 4), "p95": q(yaw_err, 95)},
        "puck_err_mm": {
            "mean": round(float(np.mean(puck_err)), 3),
            "p95": q(puck_err, 95),
            "max": round(float(np.max(puck_err)), 3),
        },
        "vel_err_mps": {"mean": round(float(np.mean(vel_err)), 4), "p95": q(vel_err, 95)},
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
