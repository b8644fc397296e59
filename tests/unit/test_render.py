"""The sim's camera renderer: frames a user (and pupil-apriltags) would recognise as the rig."""

from __future__ import annotations

import numpy as np
import pytest

from services.sim.render import Renderer, camera_matrix, render, tag_image
from shared.config import load_config, replace

DEG = np.pi / 180


@pytest.fixture(scope="module")
def cfg():
    return load_config()


@pytest.fixture(scope="module")
def renderer(cfg):
    return Renderer(cfg, seed=3)


@pytest.fixture(scope="module")
def detector():
    from pupil_apriltags import Detector

    from services.perception.tags import destroy_detector

    det = Detector(families="tag36h11", nthreads=1, quad_decimate=2.0)
    yield det
    destroy_detector(det)  # the library's own destructor can segfault


def test_frame_has_the_configured_size_and_changes_with_the_plate(renderer, cfg):
    a = renderer.render((0.0, 0.0, 0.0), (0.0, 0.0))
    b = renderer.render((5 * DEG, -3 * DEG, 0.0), (0.0, 0.0))
    assert a.shape == (cfg.camera.height, cfg.camera.width) and a.dtype == np.uint8
    assert np.mean(np.abs(a.astype(int) - b.astype(int))) > 3  # a tilt moves the whole plate


def test_both_tags_decode_where_they_are_projected(renderer, cfg, detector):
    K = camera_matrix(cfg)
    for rpy in [(0, 0, 0), (8 * DEG, 0, 0), (0, -8 * DEG, 0.03), (-8 * DEG, 8 * DEG, -0.03)]:
        img = renderer.render(rpy, (0.1, -0.1))
        dets = {d.tag_id: d for d in detector.detect(img)}
        assert set(dets) == {cfg.camera.top_tag_id, cfg.camera.base_tag_id}, rpy
        R, c = renderer.plate_pose(rpy)
        tx, ty = cfg.camera.top_tag_xy_m
        top_px = renderer.project(c + R @ np.array([tx, ty, 0.0]))
        bx, by = cfg.camera.base_tag_xy_m
        base_px = renderer.project(np.array([bx, by, 0.0]))
        assert np.hypot(*(dets[cfg.camera.top_tag_id].center - top_px)) < 1.0
        assert np.hypot(*(dets[cfg.camera.base_tag_id].center - base_px)) < 1.0
    assert K[0, 0] == cfg.camera.fx


def test_tag_pose_from_a_frame_matches_the_rendered_pose(renderer, cfg, detector):
    """Library pose of the top tag ≈ truth: R_cam_tag = R_cam_base · R_plate · TAG_IN_PLANE."""
    from services.sim.render import R_BASE_CAM, TAG_IN_PLANE
    from shared.kinematics import rotation

    c = cfg.camera
    rpy = (4 * DEG, -6 * DEG, 0.02)
    img = renderer.render(rpy, (0.0, 0.1))
    dets = detector.detect(
        img, estimate_tag_pose=True, camera_params=(c.fx, c.fy, c.cx, c.cy), tag_size=c.top_tag_size_m
    )
    top = next(d for d in dets if d.tag_id == c.top_tag_id)
    R_true = R_BASE_CAM.T @ rotation(*rpy) @ TAG_IN_PLANE
    ang = np.degrees(np.arccos(np.clip((np.trace(top.pose_R.T @ R_true) - 1) / 2, -1, 1)))
    assert ang < 1.0


def test_puck_is_a_dark_ring_around_a_bright_ball_where_projected(renderer, cfg):
    rpy, xy = (3 * DEG, 2 * DEG, 0.0), (-0.08, 0.12)
    img = renderer.render(rpy, xy).astype(int)
    u, v = renderer.puck_pixel(rpy, xy)
    r_px = cfg.geometry.puck_radius_m * cfg.camera.fx / 0.6
    ball = img[int(v) + 2, int(u) + 2]
    ring = img[int(v), int(u + 0.88 * r_px)]
    plate = img[int(v), int(u + 1.6 * r_px)]
    assert ball > 170 and ring < 90 and 120 < plate < 200


def test_noise_varies_per_frame_with_the_configured_strength(cfg):
    r = Renderer(replace(cfg, **{"camera.noise_std": 3.0}), seed=1)
    a = r.render((0, 0, 0), (0, 0)).astype(float)
    b = r.render((0, 0, 0), (0, 0)).astype(float)
    patch = (slice(300, 420), slice(400, 560))  # plain plate, no puck or tag
    d = (a - b)[patch]
    assert 3.0 * np.sqrt(2) * 0.8 < d.std() < 3.0 * np.sqrt(2) * 1.2
    quiet = Renderer(replace(cfg, **{"camera.noise_std": 0.0}))
    assert np.array_equal(quiet.render((0, 0, 0), (0, 0)), quiet.render((0, 0, 0), (0, 0)))


def test_render_function_takes_a_truth_like_object(cfg):
    class Truth:
        plate_rpy_rad = (0.05, 0.0, 0.0)
        puck_xy_m = (0.0, 0.05)
        plate_z_m = 0.13

    img = render(Truth(), cfg)
    assert img.shape == (cfg.camera.height, cfg.camera.width)


def test_tag_image_has_quiet_zone_and_rejects_bad_ids():
    t = tag_image(5, 4)
    assert t.shape == (40, 40)
    assert (t[:4] == 255).all() and (t[4:8, 4:36] == 0).all()  # white pad, then the black border
    with pytest.raises(ValueError, match="0..586"):
        tag_image(600, 4)


@pytest.mark.parametrize("tag_xy", [(0.27, 0.06), (0.05, -0.05)])
def test_top_tag_can_sit_elsewhere_and_is_drawn_there(cfg, detector, tag_xy):
    moved = replace(cfg, **{"camera.top_tag_xy_m": tag_xy})
    r = Renderer(moved)
    rpy = (3 * DEG, -2 * DEG, 0.0)
    img = r.render(rpy, (-0.1, 0.1))
    dets = {d.tag_id: d for d in detector.detect(img)}
    R, c = r.plate_pose(rpy)
    want = r.project(c + R @ np.array([tag_xy[0], tag_xy[1], 0.0]))
    assert cfg.camera.top_tag_id in dets and np.hypot(*(dets[cfg.camera.top_tag_id].center - want)) < 1.0
