"""The sim's camera on the bus path has the plant's camera error: one seed, one camera, on both paths.

A randomised plant draws a camera latency and a calibration error; the in-process env's measurement
applies them to its observations, and ``sim serve`` must give perception frames with the same error
(the tag glued askew, the puck's rim at another height) and the same latency (frames delivered late).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from services.actuation.chain import CommandChain
from services.perception.estimator import Estimator
from services.sim import SoftStewartEnv
from services.sim.physics import Rig, rig_rng
from services.sim.render import Renderer, camera_matrix
from services.sim.service import DelayedFrames, camera_delay_s
from shared.config import load_config

# calibration errors several times the default spread, so they stand out of perception's own
# systematic tilt error (a few mrad for a 6 cm tag seen nearly head-on)
LOUD = {
    "sim.spread.cam_tilt_bias_rad": 0.04,
    "sim.spread.cam_rotation_rad": 0.05,
    "sim.spread.cam_offset_m": 0.008,
    "sim.spread.cam_scale_frac": 0.04,
    "sim.spread.latency_s": 0.15,
}
SEED = 2  # draws a sizeable error of every kind under LOUD (asserted below)


@pytest.fixture(scope="module")
def loud():
    cv2.setNumThreads(1)
    return load_config("center", overrides={"sim.plant": "randomised", **LOUD})


def _read(cfg, renderer, xy, frames=8):
    """Perception's mean puck position and plate roll/pitch/yaw over frames of a level plate."""
    est = Estimator(cfg, camera_matrix(cfg))
    states = [est.process(renderer.render((0.0, 0.0, 0.0), xy), 1_000_000_000 + i * 16_666_667) for i in range(frames)]
    assert all(s.plate_valid and s.puck_valid for s in states[2:]), est.last_rejection
    est.close()
    return np.mean([s.puck_xy_m for s in states[2:]], axis=0), np.mean([s.plate_rpy_rad for s in states[2:]], axis=0)


def test_one_seed_draws_one_camera_for_the_env_and_for_sim_serve(loud):
    for seed in (0, SEED, 7):
        env_cam = SoftStewartEnv(loud, seed=seed).rig.params.camera
        serve_cam = Rig(loud, rig_rng(seed)).params.camera  # what SimServer builds
        assert env_cam == serve_cam
    nominal = load_config("center", overrides={"sim.plant": "nominal", **LOUD})
    assert Rig(nominal, rig_rng(SEED)).params.camera is None
    assert camera_delay_s(nominal, None) == 0.0


def test_frames_of_a_randomised_plant_carry_its_calibration_error(loud):
    err = Rig(loud, rig_rng(SEED)).params.camera
    assert min(abs(b) for b in err.tilt_bias_rad) > 0.02 and abs(err.rotation_rad) > 0.03
    assert abs(err.scale - 1) > 0.015 and math.hypot(*err.offset_m) > 0.004
    plain, askew = Renderer(loud, seed=4), Renderer(loud, seed=4, camera_error=err)
    c, s = math.cos(err.rotation_rad), math.sin(err.rotation_rad)
    A = err.scale * np.array([[c, -s], [s, c]])
    moved = []
    for xy in [(0.0, 0.0), (0.1, 0.05), (-0.08, 0.09), (0.05, -0.11)]:
        p0, rpy0 = _read(loud, plain, xy)
        p1, rpy1 = _read(loud, askew, xy)
        want = A @ np.array(xy) + np.array(err.offset_m)
        # the puck where the env's measurement puts it: scaled, rotated and offset (to perception's
        # accuracy, and to first order: the tag's large tilt here also tilts the plane it ray-casts onto)
        assert np.hypot(*(p0 - xy)) < 0.001
        assert np.hypot(*(p1 - want)) < 0.25 * np.hypot(*(want - xy)) + 0.0008, (p1, want)
        moved.append(np.hypot(*(p1 - p0)))
        # the plate reads tilted by the bias (and turned by the rotation) although it is level
        shift = rpy1 - rpy0
        for k in range(2):
            assert abs(shift[k] - err.tilt_bias_rad[k]) < 0.3 * abs(err.tilt_bias_rad[k]) + 0.005, (shift, err)
        assert abs(shift[2] + err.rotation_rad) < 0.005
    assert np.mean(moved) > 0.005  # the error is well beyond perception's own


def test_the_nominal_plant_renders_the_configured_camera():
    cfg = load_config("center", overrides={"sim.plant": "nominal"})
    cam = Rig(cfg, rig_rng(SEED)).params.camera
    assert cam is None
    a = Renderer(cfg, seed=4).render((0.02, -0.01, 0.001), (0.05, 0.02))
    b = Renderer(cfg, seed=4, camera_error=cam).render((0.02, -0.01, 0.001), (0.05, 0.02))
    assert np.array_equal(a, b)


@pytest.mark.parametrize("plant", ["randomised", "nominal"])
def test_frames_arrive_the_plants_extra_latency_after_their_capture(plant):
    """A step in the plate's tilt shows in the delivered frames the drawn latency (beyond the nominal) late;
    on the nominal plant within a frame period."""
    loud = load_config("center", overrides={"sim.plant": plant, **LOUD})
    rig = Rig(loud, rig_rng(SEED))
    chain = CommandChain(loud.actuation, loud.geometry, smoothing=0.0)
    rig.set_goal_ticks(chain.level_ticks())
    delay = camera_delay_s(loud, rig.params.camera)
    if plant == "nominal":
        assert rig.params.camera is None and delay == 0.0
    else:
        assert delay == pytest.approx(rig.params.camera.delay_s - loud.sim.measurement.delay_s)
        assert delay > 0.05
    frames = DelayedFrames(delay)
    period = 1.0 / loud.camera.fps
    renderer = Renderer(loud, seed=1, camera_error=rig.params.camera)
    est = Estimator(loud, camera_matrix(loud))
    step_at = 0.5
    seen = []  # (delivery time, perceived roll, pitch, yaw)
    truth = []  # (time, true roll, pitch, yaw) from the step on
    t_next = 0.0
    h = rig.h
    stepped = False
    while rig.t_s < 1.0:
        if rig.t_s >= step_at and not stepped:
            rig.set_goal_ticks(chain.tilt_to_ticks(0.08, 0.0))
            stepped = True
        if rig.t_s + h / 2 >= t_next:
            tr = rig.truth()
            frames.capture(tr.t_s, (tr.plate_rpy_rad, tr.puck_xy_m, tr.plate_z_m))
            t_next += period
        for rpy, xy, z in frames.due(rig.t_s + h / 2):
            st = est.process(renderer.render(rpy, xy, (0.0, 0.0, z)), int(rig.t_s * 1e9) + 1)
            seen.append((rig.t_s, st.plate_rpy_rad))
        rig.step(h)
        if stepped:
            truth.append((rig.t_s, rig.truth().plate_rpy_rad))
    est.close()
    seen_ref = np.median([r for t, r in seen if t < step_at], axis=0)
    truth_ref = truth[0][1]

    def moved(rpy, ref):
        return np.abs(np.asarray(rpy)[:2] - ref[:2]).max() > 0.01

    t_truth = next(t for t, r in truth if moved(r, truth_ref))
    t_frame = next(t for t, r in seen if t >= step_at and moved(r, seen_ref))
    # the first frame captured after the plate moved is at most one frame period later, then held
    assert delay - 0.002 <= t_frame - t_truth <= delay + period + 0.002, (t_frame - t_truth, delay)
