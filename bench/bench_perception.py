"""Perception benchmark on one core: renderer cost, pipeline rate and latency, accuracy against the truth.

    .venv/bin/python bench/bench_perception.py [--frames 600] [--noise 2.0] [--quad-sigma 0.8] [--cpu 0] [--bus 5]

Renders a plausible run at 1280×720 (tilts wandering within ±8°, the puck
rolling and bouncing off the walls, a few frames where it is hidden so the
whole-frame reacquisition is exercised), feeds every frame to the perception
pipeline in this process, and prints one JSON object: render ms (p50/p99/max,
the sim's 60 Hz budget is ~8 ms), pipeline latency per frame (frame in → State
out, p50/p99/max), the rate that latency allows, the cost of a whole-frame
search, the cost of a re-acquisition (every ``--reacquire-every``-th frame the
estimator forgets where the tags and the puck were, as after everything was
lost: each frame until both are found again is timed, the tags' whole-frame
search on the first and the puck's on the next), and the errors against the rendered truth. OpenCV runs one thread,
pupil-apriltags ``nthreads`` = 1, and the process is pinned to one CPU.

``--bus S`` adds the distributed figure: a router and `softstewart perception`
as processes, this process publishing rendered 1280×720 frames at 60 Hz for S
seconds (on all allowed CPUs, not pinned); reported are the states per second
and the end-to-end latency (frame published → its State received, through the
router both ways).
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

REACQ_FRAMES = 3  # a re-acquisition not done within this many frames counts as not found


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=600)
    p.add_argument("--noise", type=float, default=2.0, help="sensor noise, grey levels (camera.noise_std)")
    p.add_argument("--cpu", type=int, default=-1, help="pin to this CPU (-1: the first one allowed)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quad-sigma", type=float, default=None, help="perception.quad_sigma (default: the config's)")
    p.add_argument("--reacquire-every", type=int, default=10, help="forget everything every n-th frame (0: never)")
    p.add_argument("--bus", type=float, default=0.0, help="also run the service over a router for S seconds")
    from bench import results

    results.add_record_option(p)
    argv = sys.argv[1:] if argv is None else argv
    a = p.parse_args(argv)
    machine_text = results.machine() if a.record else ""

    allowed = sorted(os.sched_getaffinity(0))
    cpu = allowed[0] if a.cpu < 0 else a.cpu
    os.sched_setaffinity(0, {cpu})
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    import cv2
    import numpy as np

    from services.perception.estimator import Estimator
    from services.sim.render import Renderer, camera_matrix
    from services.sim.scenes import wander
    from shared.config import load_config, replace

    cv2.setNumThreads(1)
    over = {"camera.noise_std": a.noise, "perception.nthreads": 1}
    if a.quad_sigma is not None:
        over["perception.quad_sigma"] = a.quad_sigma
    cfg = replace(load_config(), **over)
    r = Renderer(cfg, seed=a.seed)
    est = Estimator(cfg, camera_matrix(cfg))
    rng = np.random.default_rng(a.seed)
    fps = cfg.camera.fps

    render_ms, proc_ms, full_ms, tags_ms, puck_ms, reacq_ms, reacq_cpu_ms = [], [], [], [], [], [], []
    n_reacq = n_reacq_ok = 0
    reacq_frame = 0  # 0, or which frame of a re-acquisition this is (1: the one after everything was forgotten)
    reacq_frames: list[int] = []  # frames each re-acquisition took
    tilt_err, yaw_err, puck_err, vel_err = [], [], [], []
    n_plate = n_puck = n_visible = 0
    frames_for_bus: list = []
    for i, (rpy, xy, v) in enumerate(wander(a.frames, rng, fps, v_mps=(0.3, -0.2), tilt_step_rad=0.3 * DEG,
                                            wall_m=0.16)):
        hidden = i % 200 in range(100, 104)  # a hand over the puck now and then
        if i < 120:
            frames_for_bus.append((rpy.copy(), xy.copy()))
        t0 = time.perf_counter()
        img = r.render(rpy, xy, puck_visible=not hidden)
        t1 = time.perf_counter()
        reacquire = a.reacquire_every > 0 and i > 0 and i % a.reacquire_every == 0 and not hidden
        if reacquire:
            est.forget()
            t1 = time.perf_counter()
            reacq_frame = 1
        elif reacq_frame:
            if hidden:
                reacq_frame = 0  # a hand over the puck mid-way: not a re-acquisition to time
            else:
                reacq_frame += 1
        reacquire = reacq_frame > 0
        fulls = est.puck.full_searches + est.tags.full_searches
        c1 = time.thread_time()
        s = est.process(img, int(i * 1e9 / fps))
        t2 = time.perf_counter()
        c2 = time.thread_time()
        render_ms.append((t1 - t0) * 1e3)
        if reacquire:  # each frame until both are found again (one whole-frame search a frame)
            reacq_ms.append((t2 - t1) * 1e3)
            reacq_cpu_ms.append((c2 - c1) * 1e3)
            if reacq_frame == 1:
                n_reacq += 1
            if s.plate_valid and s.puck_valid:
                n_reacq_ok += 1
                reacq_frames.append(reacq_frame)
                reacq_frame = 0
            elif reacq_frame >= REACQ_FRAMES:
                reacq_frame = 0
        elif est.puck.full_searches + est.tags.full_searches > fulls:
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

    all_ms = np.array(proc_ms + full_ms + reacq_ms)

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
        "search_decimate": cfg.perception.search_decimate,
        "quad_sigma": cfg.perception.quad_sigma,
        "render_ms": {"p50": q(render_ms, 50), "p99": q(render_ms, 99), "max": round(max(render_ms), 3)},
        "latency_ms": {"p50": q(all_ms, 50), "p99": q(all_ms, 99), "max": round(float(all_ms.max()), 3)},
        "tracking_ms": {"p50": q(proc_ms, 50), "p99": q(proc_ms, 99)},
        "tracking_stage_ms_p50": {"tags": q(tags_ms, 50), "puck": q(puck_ms, 50)},
        "full_search_ms": {
            "count": len(full_ms),
            "p50": q(full_ms, 50),
            "max": round(max(full_ms), 3) if full_ms else None,
        },
        # everything forgotten, then each frame (in to State out) until the tags and the puck are found again:
        # the tags' whole-frame search on the first, a lost puck's on the next
        "reacquisition_ms": {
            "count": n_reacq,
            "found_frac": round(n_reacq_ok / max(n_reacq, 1), 4),
            "frames_max": max(reacq_frames) if reacq_frames else None,
            "p50": q(reacq_ms, 50),
            "p99": q(reacq_ms, 99),
            "max": round(max(reacq_ms), 3) if reacq_ms else None,
        },
        # the CPU time of the same frames: what the search costs, whatever else shares the core
        "reacquisition_cpu_ms": {
            "p50": q(reacq_cpu_ms, 50),
            "p99": q(reacq_cpu_ms, 99),
            "max": round(max(reacq_cpu_ms), 3) if reacq_cpu_ms else None,
        },
        "reacquisition_within_frame_period": bool(reacq_ms and np.percentile(reacq_ms, 99) < 1e3 / fps),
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
    if a.bus > 0:
        images = [r.render(*f) for f in frames_for_bus]
        os.sched_setaffinity(0, allowed)  # the processes of a distributed run get the machine's cores
        out["bus"] = bus_bench(a.bus, images, cfg)
    if a.record:
        ra, rc, lat = out["reacquisition_ms"], out["reacquisition_cpu_ms"], out["latency_ms"]
        results.record(
            a.record,
            f"Perception on one core: tracking and re-acquisition (quad_sigma {cfg.perception.quad_sigma:g})",
            results.reproducible("python bench/bench_perception.py", argv),
            [{"columns": [["what", "Frames"], ["n", "Count"], ["p50", "p50 ms"], ["p99", "p99 ms"],
                          ["max", "max ms"]],
              "rows": [
                  {"what": "every frame (wall)", "n": a.frames, **{k: lat[k] for k in ("p50", "p99", "max")}},
                  {"what": "re-acquisition, each frame of it (wall)", "n": ra["count"],
                   **{k: ra[k] for k in ("p50", "p99", "max")}},
                  {"what": "re-acquisition, each frame of it (CPU time)", "n": ra["count"],
                   **{k: rc[k] for k in ("p50", "p99", "max")}},
              ]}],
            machine_text=machine_text,
            order=420,
            setting=f"1280×720 rendered frames, sensor noise {a.noise:g} grey levels, quad_decimate "
                    f"{cfg.perception.quad_decimate:g}, whole-frame search at decimation "
                    f"{cfg.perception.search_decimate:g}; one pinned core, OpenCV and apriltag one thread; every "
                    f"{a.reacquire_every}th frame the tags and puck forgotten, then each frame timed until both are "
                    f"found again (one whole-frame search a frame: the tags', then the puck's). The frame period "
                    f"is {1e3 / fps:.1f} ms; found again: {ra['found_frac']:.0%}, within {ra['frames_max']} "
                    f"frames. Puck error "
                    f"{out['puck_err_mm']['mean']} mm mean, {out['puck_err_mm']['max']} mm max; tilt error "
                    f"{out['tilt_err_deg']['mean']}° mean. Load average at the end "
                    f"{out['loadavg_1min_at_end']} (wall figures include other work on the core).",
        )
    print(json.dumps(out))
    return 0


def bus_bench(seconds: float, images: list, cfg) -> dict:
    """Router + perception processes; frames published from here at the camera rate; latency to the State."""
    import signal
    import subprocess
    import threading

    import numpy as np

    from shared.bus import Publisher, Subscriber, open_session
    from shared.schemas import Frame
    from tests.procs import REPO, free_port, wait_port

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    cli = [sys.executable, "-m", "services.cli"]
    procs = []
    lat_ms, lock = [], threading.Lock()
    try:
        procs.append(subprocess.Popen([*cli, "router", "--listen", ep], cwd=REPO, stderr=subprocess.DEVNULL))
        if not wait_port(port, 15):
            return {"error": "router did not start"}
        procs.append(
            subprocess.Popen(
                [*cli, "perception", "--connect", ep, "--source", "zenoh"],
                cwd=REPO,
                stderr=subprocess.DEVNULL,
            )
        )

        def on_state(m):
            with lock:
                lat_ms.append((time.time_ns() - m.capture_stamp_ns) / 1e6)

        with open_session(connect=[ep]) as session:
            sub = Subscriber(session, "state", "sim", on_msg=on_state)
            pub = Publisher(session, "frame", "sim")
            data = [im.tobytes() for im in images]
            order = list(range(len(data))) + list(range(len(data) - 2, 0, -1))
            period = 1.0 / cfg.camera.fps
            t_next, k, t_measure, n_measure = time.monotonic(), 0, None, 0
            t_end = time.monotonic() + 20 + seconds
            while time.monotonic() < t_end:
                if t_measure is None and sub.received >= 30:  # warmed up: start counting
                    t_measure, n_measure = time.monotonic(), sub.received
                    with lock:
                        lat_ms.clear()
                    t_end = t_measure + seconds
                d = data[order[k % len(order)]]
                pub.put(
                    Frame(
                        capture_stamp_ns=time.time_ns(),
                        width=cfg.camera.width,
                        height=cfg.camera.height,
                        data=d,
                    )
                )
                k += 1
                t_next += period
                time.sleep(max(0.0, t_next - time.monotonic()))
            if t_measure is None:
                return {"error": "no states from the perception service"}
            rate = (sub.received - n_measure) / (time.monotonic() - t_measure)
            pub.close()
        with lock:
            lat = np.array(lat_ms)
        return {
            "seconds": seconds,
            "frames_hz": cfg.camera.fps,
            "states_per_s": round(rate, 1),
            "e2e_latency_ms": {
                "p50": round(float(np.percentile(lat, 50)), 2),
                "p99": round(float(np.percentile(lat, 99)), 2),
            },
        }
    finally:
        for pr in reversed(procs):
            pr.send_signal(signal.SIGTERM)
            try:
                pr.wait(5)
            except subprocess.TimeoutExpired:
                pr.kill()
                pr.wait(5)


if __name__ == "__main__":
    raise SystemExit(main())
