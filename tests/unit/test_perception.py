"""The perception pipeline on rendered frames: what it reports against what was rendered."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from services.perception.estimator import Estimator, VelocityFilter
from services.perception.puck import ray_cast
from services.perception.tags import PlatePose
from services.sim.render import Renderer, camera_matrix
from services.sim.scenes import wander
from shared.config import load_config
from shared.kinematics import rotation

DEG = math.pi / 180
FPS = 60.0


@pytest.fixture(scope="module")
def cfg():
    cv2.setNumThreads(1)
    return load_config()


@pytest.fixture(scope="module")
def renderer(cfg):
    return Renderer(cfg, seed=7)


def trajectory(n: int, seed: int = 0):
    return list(wander(n, np.random.default_rng(seed), FPS, xy_m=(0.02, -0.03), v_mps=(0.25, -0.18),
                       tilt_step_rad=0.4 * DEG, wall_m=0.15))


def run(est, renderer, traj, t0_ns=1_000_000_000):
    # a frame before the first: it finds the tags everywhere and leaves the puck's whole-frame search to
    # the next frame (one whole-frame search a frame), so that every frame below has both
    est.process(renderer.render(*traj[0][:2]), t0_ns - int(1e9 / FPS))
    states = []
    for i, (rpy, xy, _) in enumerate(traj):
        img = renderer.render(rpy, xy)
        states.append(est.process(img, t0_ns + int(i * 1e9 / FPS)))
    return states


def test_tilt_within_half_a_degree_and_puck_within_3_mm(cfg, renderer):
    est = Estimator(cfg, camera_matrix(cfg))
    traj = trajectory(90)
    states = run(est, renderer, traj)
    assert all(s.plate_valid and s.puck_valid for s in states)
    tilt_err = np.array(
        [np.degrees(np.array(s.plate_rpy_rad) - rpy) for s, (rpy, _, _) in zip(states, traj, strict=True)]
    )
    puck_err = np.array(
        [np.hypot(*(np.array(s.puck_xy_m) - xy)) for s, (_, xy, _) in zip(states, traj, strict=True)]
    )
    assert np.abs(tilt_err[:, :2]).mean() < 0.5 and np.abs(tilt_err[:, 2]).mean() < 0.5
    assert np.percentile(np.abs(tilt_err[:, :2]), 95) < 1.0
    assert puck_err.mean() < 0.003 and puck_err.max() < 0.008
    # after the first frame both tags and the puck are tracked in their windows, not the whole frame
    assert est.tags.full_searches <= 2 and est.puck.full_searches <= 2


def test_velocity_follows_the_rolling_puck(cfg, renderer):
    est = Estimator(cfg, camera_matrix(cfg))
    v = np.array([0.3, -0.1])
    traj = [((1 * DEG, -2 * DEG, 0.0), np.array([-0.12, 0.06]) + v * i / FPS, v) for i in range(40)]
    states = run(est, renderer, traj)
    assert np.allclose(states[0].puck_vel_mps, 0.0)  # no history, no made-up motion
    errs = [np.hypot(*(np.array(s.puck_vel_mps) - v)) for s in states[10:]]  # after the filter settled
    assert np.mean(errs) < 0.03  # m/s, against |v| = 0.32 m/s


def test_lost_puck_is_flagged_and_found_again_anywhere(cfg, renderer):
    est = Estimator(cfg, camera_matrix(cfg))
    rpy = (2 * DEG, -1 * DEG, 0.0)
    t = 0
    s = est.process(renderer.render(rpy, (0.1, 0.1)), t)
    assert s.plate_valid and not s.puck_valid  # the tags' whole-frame search took this frame's
    s = est.process(renderer.render(rpy, (0.1, 0.1)), t + 8_000_000)
    assert s.puck_valid
    s = est.process(renderer.render(rpy, (0.1, 0.1), puck_visible=False), t + 16_000_000)
    assert s.plate_valid and not s.puck_valid
    # it reappears far from where it was lost: the whole-frame search finds it
    s = est.process(renderer.render(rpy, (-0.12, -0.05)), t + 32_000_000)
    assert s.puck_valid and np.hypot(s.puck_xy_m[0] + 0.12, s.puck_xy_m[1] + 0.05) < 0.004


def test_hidden_top_tag_is_held_briefly_then_the_plate_is_invalid(cfg, renderer):
    est = Estimator(cfg, camera_matrix(cfg))
    rpy = (1 * DEG, 1 * DEG, 0.0)
    img = renderer.render(rpy, (0.0, 0.0))
    R, c = renderer.plate_pose(rpy)
    u, v = renderer.project(c + R @ np.array([*cfg.camera.top_tag_xy_m, 0.0]))
    covered = img.copy()
    cv2.rectangle(
        covered, (int(u) - 60, int(v) - 60), (int(u) + 60, int(v) + 60), 90, -1
    )  # a hand over the tag
    hold_ns = int(cfg.perception.tag_hold_s * 1e9)
    assert est.process(img, 0).plate_valid
    assert est.process(covered, hold_ns // 2).plate_valid  # within the hold
    s = est.process(covered, hold_ns * 2)
    assert not s.plate_valid and not s.puck_valid
    assert est.process(img, hold_ns * 3).plate_valid


def test_frame_without_tags_is_invalid_not_an_error(cfg):
    est = Estimator(cfg, camera_matrix(cfg))
    s = est.process(np.full((cfg.camera.height, cfg.camera.width), 128, np.uint8), 5)
    assert not s.plate_valid and not s.puck_valid and s.capture_stamp_ns == 5


def test_ray_cast_recovers_a_point_on_a_tilted_plane(cfg):
    K = camera_matrix(cfg)
    R_cam_plate = np.diag([1.0, -1.0, -1.0]) @ rotation(0.1, -0.05, 0.2)
    centre = np.array([0.01, -0.02, 0.6])
    plate = PlatePose(R_cam_plate, centre, np.eye(3), (0.0, 0.0, 0.0))
    xy = (0.07, -0.11)
    p = centre + R_cam_plate @ np.array([xy[0], xy[1], cfg.camera.puck_above_plate_m])
    uv = (K @ p)[:2] / p[2]
    assert np.allclose(ray_cast(uv, plate, cfg.camera, K), xy, atol=1e-9)


def test_velocity_filter_converges_and_restarts_after_a_gap():
    f = VelocityFilter(cutoff_hz=8.0, max_gap_s=0.25)
    t_ns = 0
    for i in range(60):
        v = f.update(t_ns, (0.2 * i / 60, -0.1 * i / 60))
        t_ns += int(1e9 / 60)
    assert np.allclose(v, (0.2, -0.1), atol=1e-3)
    assert np.allclose(f.update(t_ns + int(1e9), (0.0, 0.0)), (0.0, 0.0))  # 1 s gap: no fake velocity
    assert np.allclose(f.update(t_ns + int(1e9), (5.0, 5.0)), (0.0, 0.0))  # a repeated stamp is ignored


def test_lens_distortion_from_the_calibration_is_undone(cfg, renderer):
    """Frames through a barrel-distorting lens: right with the calibration's distortion, worse without."""
    K = camera_matrix(cfg)
    dist = np.array([-0.18, 0.06, 0.0, 0.0, 0.0])
    h, w = cfg.camera.height, cfg.camera.width
    # where each pixel of the distorted image looks in the ideal pinhole image
    uv = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), -1).reshape(
        -1, 1, 2
    )
    ideal = cv2.undistortPoints(uv, K, dist, P=K).reshape(h, w, 2).astype(np.float32)
    traj = trajectory(30, seed=4)
    with_dist, without = Estimator(cfg, K, dist), Estimator(cfg, K)
    err_with, err_without, tilt_with = [], [], []
    for i, (rpy, xy, _) in enumerate(traj):
        img = cv2.remap(renderer.render(rpy, xy), ideal[..., 0], ideal[..., 1], cv2.INTER_LINEAR)
        a, b = with_dist.process(img, i), without.process(img, i)
        if i == 0:  # the tags' whole-frame search: the puck's comes on the next frame
            continue
        assert a.plate_valid and a.puck_valid
        err_with.append(np.hypot(*(np.array(a.puck_xy_m) - xy)))
        tilt_with.append(np.degrees(np.abs(np.array(a.plate_rpy_rad) - rpy)))
        if b.puck_valid:
            err_without.append(np.hypot(*(np.array(b.puck_xy_m) - xy)))
    assert np.mean(err_with) < 0.003 and np.mean(tilt_with) < 0.5
    assert not err_without or np.mean(err_without) > 2 * np.mean(err_with)


def test_a_misaligned_camera_does_not_change_the_plate_relative_to_the_base(cfg):
    """The plate is measured against the base tag: a camera mounted askew must not bias roll/pitch/yaw."""
    from shared.config import replace

    askew = replace(
        cfg, **{"camera.mount_rpy_rad": (2 * DEG, -3 * DEG, 6 * DEG), "camera.mount_xy_m": (0.02, -0.015)}
    )
    r = Renderer(askew, seed=5)
    est = Estimator(askew, camera_matrix(askew))
    traj = trajectory(30, seed=2)
    states = run(est, r, traj)
    assert all(s.plate_valid and s.puck_valid for s in states)
    tilt = np.array(
        [
            np.degrees(np.abs(np.array(s.plate_rpy_rad) - rpy))
            for s, (rpy, _, _) in zip(states, traj, strict=True)
        ]
    )
    puck = [np.hypot(*(np.array(s.puck_xy_m) - xy)) for s, (_, xy, _) in zip(states, traj, strict=True)]
    assert tilt.mean(axis=0).max() < 0.5 and np.mean(puck) < 0.003


def test_base_tag_is_remeasured_every_nth_frame_and_its_loss_still_counts(cfg, renderer):
    est = Estimator(cfg, camera_matrix(cfg))
    n = cfg.perception.base_tag_every_n
    img = renderer.render((1 * DEG, -1 * DEG, 0.0), (0.0, 0.05))
    frame_ns = int(1e9 / FPS)
    for i in range(3 * n):
        assert est.process(img, i * frame_ns).plate_valid
    assert est.tags.full_searches == 1  # the first frame found both
    # top every frame after the first, base every n-th, and the first frame's two hits measured in their windows
    assert est.tags.roi_searches == (3 * n - 1) + (3 - 1) + 2
    bx, by = cfg.camera.base_tag_xy_m
    u, v = renderer.project(np.array([bx, by, 0.0]))
    covered = img.copy()
    cv2.rectangle(covered, (int(u) - 55, int(v) - 55), (int(u) + 55, int(v) + 55), 60, -1)
    t = 3 * n * frame_ns
    states = [
        est.process(covered, t + k * frame_ns) for k in range(n + int(cfg.perception.tag_hold_s * FPS) + 2)
    ]
    assert states[0].plate_valid and not states[-1].plate_valid  # held briefly, then lost
    assert est.process(img, t + 100 * frame_ns).plate_valid  # found again at once


def test_a_puck_like_circle_off_the_plate_is_not_taken_for_the_puck(cfg, renderer):
    est = Estimator(cfg, camera_matrix(cfg))
    rpy, xy = (2 * DEG, 1 * DEG, 0.0), (-0.05, 0.12)
    img = renderer.render(rpy, xy)
    r_px = int(cfg.geometry.puck_radius_m * cfg.camera.fx / 0.6)
    for u, v in ((150, 620), (1180, 640)):  # coasters on the table, crisper than the real puck
        cv2.circle(img, (u, v), r_px + 4, 20, -1, cv2.LINE_AA)
        cv2.circle(img, (u, v), int(r_px * 0.76), 250, -1, cv2.LINE_AA)
    est.process(img, 0)  # first frame: the tags' whole-frame search
    s = est.process(img, 8_000_000)  # then the puck's
    assert s.puck_valid and np.hypot(s.puck_xy_m[0] - xy[0], s.puck_xy_m[1] - xy[1]) < 0.004
    hidden = renderer.render(rpy, xy, puck_visible=False)
    cv2.circle(hidden, (150, 620), r_px + 4, 20, -1, cv2.LINE_AA)
    cv2.circle(hidden, (150, 620), int(r_px * 0.76), 250, -1, cv2.LINE_AA)
    assert not est.process(hidden, 16_000_000).puck_valid  # only the decoy is left: no puck, not the decoy


def test_puck_detector_passes_over_candidates_the_caller_rejects(cfg, renderer):
    from services.perception.puck import PuckDetector

    img = renderer.render((0.0, 0.0, 0.0), (0.1, 0.0))
    r_px = int(cfg.geometry.puck_radius_m * cfg.camera.fx / 0.6)
    cv2.circle(img, (150, 620), r_px + 4, 20, -1, cv2.LINE_AA)
    cv2.circle(img, (150, 620), int(r_px * 0.76), 250, -1, cv2.LINE_AA)
    det = PuckDetector(cfg.camera, cfg.perception, cfg.geometry.puck_radius_m, camera_matrix(cfg))
    real = renderer.puck_pixel((0.0, 0.0, 0.0), (0.1, 0.0))
    got = det.detect(img, None, accept=lambda uv: np.hypot(*(uv - real)) > 100)  # "the real one is not it"
    assert got is not None and np.hypot(got.uv[0] - 150, got.uv[1] - 620) < 3
    assert det.detect(img, None, accept=lambda uv: False) is None


def test_the_rim_is_fitted_not_the_outline_at_the_walls(cfg, renderer):
    """Against the walls, with a shadow of the ring's own grey sticking out on one side (an outline
    wider than the rim), the puck's centre is the rim's: within a fraction of a pixel."""
    est = Estimator(cfg, camera_matrix(cfg))
    rng = np.random.default_rng(3)
    to_wall = cfg.geometry.plate_side_m * math.sqrt(3) / 2 - 0.012 - cfg.geometry.puck_radius_m

    def disc(img, c, rad, grey):
        cv2.circle(img, tuple(int(x) for x in np.round(np.asarray(c) * 16)), int(round(rad * 16)), grey, -1,
                   cv2.LINE_AA, 4)

    px_err, mm_err = [], []
    for k in range(24):
        a = k * math.pi / 12 + rng.uniform(-0.1, 0.1)  # every wall and corner
        xy = to_wall / math.cos(a % (math.pi / 3) - math.pi / 6) * np.array([math.cos(a), math.sin(a)])
        rpy = np.array([*rng.uniform(-6, 6, 2) * DEG, 0.0])
        img = renderer.render(rpy, xy, puck_visible=False)
        uv = renderer.puck_pixel(rpy, xy)
        R, c = renderer.plate_pose(rpy)
        rim = c + R @ np.array([xy[0], xy[1], cfg.camera.puck_above_plate_m])
        r_px = cfg.geometry.puck_radius_m * cfg.camera.fx / float(renderer.R_base_cam[:, 2] @ (rim - renderer.cam_pos))
        out = rng.uniform(0, 2 * math.pi)
        disc(img, uv + 0.3 * r_px * np.array([math.cos(out), math.sin(out)]), r_px, 60)  # the outline's bulge
        disc(img, uv, r_px, 48)  # the ring
        disc(img, uv, r_px * 0.76, 200)  # the ball
        est.process(img, int(k * 1e9 / FPS))  # the tags found (everywhere, if this tilt moved them far)
        est.puck.reset()  # each frame's puck from the whole-frame search
        st = est.process(img, int((k + 0.5) * 1e9 / FPS))
        assert st.puck_valid, k
        px_err.append(math.dist(est.last_puck.uv, uv))
        mm_err.append(math.dist(st.puck_xy_m, xy) * 1e3)
    assert max(px_err) < 0.4, px_err  # Hough's circle alone takes the bulged outline here
    assert max(mm_err) < 3.0, mm_err
