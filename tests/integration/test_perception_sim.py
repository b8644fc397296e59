"""`sim serve` renders, `perception` estimates: the State matches the sim's own truth."""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from tests.procs import REPO


def _has_sim_serve() -> bool:
    out = subprocess.run(
        [sys.executable, "-m", "services.cli", "sim", "serve", "--help"],
        cwd=REPO,
        capture_output=True,
        timeout=60,
    )
    return out.returncode == 0


def test_perception_follows_the_simulated_rig(router, procs):
    from shared.bus import Subscriber, open_session

    if not _has_sim_serve():
        pytest.skip("`sim serve` is not registered in this checkout")

    # the nominal plant: a randomised one's camera error and latency are the next test's subject
    sim = procs.start(
        "sim", "serve", "--connect", router, "--start", "0.08", "-0.05", "--set", "sim.plant=nominal", name="sim"
    )
    perc = procs.start("perception", "--connect", router, "--report-s", "2", name="perception")
    truths: list = []
    lock = threading.Lock()

    def keep_truth(m):
        with lock:
            truths.append(m)

    with open_session(connect=[router]) as session:
        Subscriber(session, "truth", "sim", on_msg=keep_truth)
        states = Subscriber(session, "state", "sim")
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and states.received < 60:
            assert sim.alive(), sim.output()
            assert perc.alive(), perc.output()
            time.sleep(0.1)
        assert states.received >= 60, f"{sim.output()}\n{perc.output()}"
        n0, t0 = states.received, time.monotonic()
        got = []
        while time.monotonic() - t0 < 3.0:
            m = states.wait_next(1.0)
            if m is not None:
                got.append(m)
        rate = (states.received - n0) / (time.monotonic() - t0)
    with lock:
        stamps = np.array([t.sim_time_ns for t in truths])
        tr = list(truths)
    # the frame was rendered from the truth at its capture stamp; compare with the nearest truth sample
    tilt_err, puck_err = [], []
    for m in got:
        assert m.plate_valid and m.puck_valid, m
        t = tr[int(np.argmin(np.abs(stamps - m.capture_stamp_ns)))]
        tilt_err.append(np.degrees(np.abs(np.array(m.plate_rpy_rad) - t.plate_rpy_rad)))
        puck_err.append(np.hypot(*(np.array(m.puck_xy_m) - t.puck_xy_m)))
    assert np.mean(tilt_err) < 0.5 and np.mean(puck_err) < 0.003, (np.mean(tilt_err, 0), np.mean(puck_err))
    # sim (1 kHz physics + rendering) and perception share this machine's cores with the test, so only
    # "it streams" is asserted here; the 60 Hz rate is test_perception_service's job
    assert rate >= 20, f"{rate:.1f} states/s\n{perc.output()}"


def test_a_randomised_plants_frames_on_the_bus_are_late_and_miscalibrated_as_drawn(router, procs):
    """`sim serve` on a randomised plant: its frames carry the calibration error and the extra latency that
    the seed draws for the in-process env too (here several times the default spread, to stand out)."""
    import cv2

    from services.perception.estimator import Estimator
    from services.sim.physics import Rig, rig_rng
    from services.sim.render import camera_matrix
    from services.sim.service import camera_delay_s
    from shared import schemas
    from shared.bus import Publisher, Subscriber, open_session
    from shared.config import load_config
    from tests.unit.test_sim_camera import LOUD, SEED

    if not _has_sim_serve():
        pytest.skip("`sim serve` is not registered in this checkout")
    cv2.setNumThreads(1)
    over = {"sim.plant": "randomised", **LOUD}
    cfg = load_config("center", overrides=over)
    err = Rig(cfg, rig_rng(SEED)).params.camera  # what the env draws for this seed
    delay = camera_delay_s(cfg, err)
    assert delay > 0.05
    sets = [a for k, v in over.items() for a in ("--set", f"{k}={v!r}" if isinstance(v, str) else f"{k}={v}")]
    sim = procs.start(
        "sim", "serve", "--connect", router, "--preset", "center", "--seed", str(SEED),
        "--real-time-factor", "0.5", "--start", "0.05", "0.03", *sets, name="sim",
    )
    frames: list = []
    truths: list = []
    lock = threading.Lock()

    def keep(store):
        def on_msg(m):
            with lock:
                store.append(m)
                del store[:-400]
        return on_msg

    with open_session(connect=[router]) as session:
        Subscriber(session, "frame", "sim", on_msg=keep(frames))
        Subscriber(session, "truth", "sim", on_msg=keep(truths))
        release = Publisher(session, "release", "sim")
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and len(frames) < 30:
            assert sim.alive(), sim.output()
            time.sleep(0.1)
        assert len(frames) >= 30, sim.output()
        with lock:
            recent, truth = list(frames[-8:]), truths[-1]
        release.put(schemas.Release(xy_m=(-0.06, -0.05)))
        time.sleep(3.0)
        with lock:
            after_f, after_t = list(frames), list(truths)

    def gray(m):
        return np.frombuffer(m.data, np.uint8).reshape(m.height, m.width)

    # calibration: the puck at rest and the limp, nearly level plate read as the error says
    est = Estimator(cfg, camera_matrix(cfg))
    states = [est.process(gray(m), m.capture_stamp_ns) for m in recent]
    est.close()
    assert all(s.plate_valid and s.puck_valid for s in states[2:]), est.last_rejection
    p = np.mean([s.puck_xy_m for s in states[2:]], axis=0)
    rpy = np.mean([s.plate_rpy_rad for s in states[2:]], axis=0)
    c, s = math.cos(err.rotation_rad), math.sin(err.rotation_rad)
    want = err.scale * np.array([[c, -s], [s, c]]) @ np.array(truth.puck_xy_m) + np.array(err.offset_m)
    assert np.hypot(*(want - truth.puck_xy_m)) > 0.004
    assert np.hypot(*(p - want)) < 0.25 * np.hypot(*(want - truth.puck_xy_m)) + 0.001, (p, want, truth.puck_xy_m)
    for k in range(2):  # perception's own tilt error on a head-on tag is several mrad: a loose check
        assert abs(rpy[k] - truth.plate_rpy_rad[k] - err.tilt_bias_rad[k]) < 0.3 * abs(err.tilt_bias_rad[k]) + 0.01

    # latency: the release shows in the truth at once, in the frames the drawn extra latency later
    t_truth = next(m.sim_time_ns for m in after_t if np.hypot(m.puck_xy_m[0] + 0.06, m.puck_xy_m[1] + 0.05) < 1e-6)
    after_f.sort(key=lambda m: m.capture_stamp_ns)
    t_frame = None
    for a, b in zip(after_f, after_f[1:], strict=False):
        if b.capture_stamp_ns > t_truth - 200_000_000 and np.count_nonzero(cv2.absdiff(gray(a), gray(b)) > 60) > 300:
            t_frame = b.capture_stamp_ns
            break
    assert t_frame is not None, "no frame showed the release"
    lag = (t_frame - t_truth) * 1e-9
    period = 1.0 / cfg.camera.fps
    # the first capture after the release is up to a frame period after it, the truth up to 10 ms after it
    assert delay - 0.012 <= lag <= delay + 2 * period + 0.002, (lag, delay)
