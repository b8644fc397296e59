"""Perception is never confidently wrong (issue 18): covered tags, impossible poses, things that are not the puck.

Frames come from the sim's renderer (sensor noise on); the pipeline is the real one (pupil-apriltags,
OpenCV). Used to: a 3 mm strip over one edge of the top tag (5 % of it) gave valid states 5° off with
the puck up to 4 cm off; a puck-sized sticker of another colour was taken for the puck.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from services.perception.calibration import intrinsics
from services.perception.estimator import Estimator
from services.sim.render import Renderer
from shared.config import load_config


@pytest.fixture(scope="module")
def rig():
    cfg = load_config("center")
    return cfg, Renderer(cfg, seed=3), intrinsics(cfg.camera)


def _poses(n, seed):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield (rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 0.0), (rng.uniform(-0.13, 0.13), rng.uniform(-0.13, 0.13))


def _strip(img, corners, frac, edge):
    """Paint a strip of plate-white over one edge of a tag: frac of its side, mostly over the black border."""
    a, b = corners[edge], corners[(edge + 1) % 4]
    d = corners[(edge + 3) % 4] - corners[edge]
    d = d / np.linalg.norm(d)
    w = frac * np.linalg.norm(b - a)
    poly = np.array([a - d * w * 0.3, b - d * w * 0.3, b + d * w * 0.7, a + d * w * 0.7])
    cv2.fillConvexPoly(img, np.round(poly).astype(np.int32), 230)


def test_a_strip_over_one_edge_of_the_top_tag_makes_the_plate_invalid_not_wrong(rig):
    cfg, r, intr = rig
    est = Estimator(cfg, intr.K, intr.dist)
    locate = Estimator(cfg, intr.K, intr.dist).tags
    clean_valid, wrong = 0, []
    for i, (rpy, puck) in enumerate(_poses(16, 1)):
        img = r.render(rpy, puck)
        st = est.process(img, i * 16_666_667)
        if not st.puck_valid:  # the tags were searched everywhere after the strip: the puck's turn is next
            st = est.process(img, (i + 0.25) * 16_666_667)
        clean_valid += st.plate_valid and st.puck_valid
        locate.reset()
        corners = locate.detect(img.copy())[cfg.camera.top_tag_id].corners_px
        _strip(img, corners, 0.05, i % 4)
        st = est.process(img, (i + 0.5) * 16_666_667)
        if st.plate_valid:
            wrong.append(math.degrees(math.hypot(st.plate_rpy_rad[0] - rpy[0], st.plate_rpy_rad[1] - rpy[1])))
        if st.puck_valid:
            assert math.dist(st.puck_xy_m, puck) < 0.005
    assert clean_valid == 16
    assert all(e < 1.0 for e in wrong), wrong  # whatever is still called valid is right
    assert est.stats.implausible >= 12 and est.last_rejection


def test_a_puck_sized_sticker_of_another_colour_is_not_the_puck(rig, monkeypatch):
    cfg, r, intr = rig

    def run():
        est = Estimator(cfg, intr.K, intr.dist)
        taken = 0
        for i, (rpy, puck) in enumerate(_poses(10, 2)):
            img = r.render(rpy, puck, puck_visible=False)
            uv = r.puck_pixel(rpy, puck)
            rad = cfg.geometry.puck_radius_m * cfg.camera.fx / (cfg.camera.height_above_base_m - 0.14)
            cv2.circle(img, (int(uv[0]), int(uv[1])), int(rad), (60, 130, 235)[i % 3], -1, cv2.LINE_AA)
            taken += est.process(img, i * 16_666_667).puck_valid
        return taken, est

    taken, est = run()
    assert taken == 0 and est.puck.wrong_looking > 0
    # the checks are what refuse it (no ball-to-ring edge for the rim fit, the wrong contrast):
    # without them the same stickers are taken
    from services.perception import puck as puck_mod

    monkeypatch.setattr(puck_mod.PuckDetector, "looks_like_puck", lambda self, frame, uv, r: True)
    monkeypatch.setattr(puck_mod, "fit_rim", lambda frame, uv, r: (uv, r))
    assert run()[0] >= 5


def test_the_struts_bound_the_plate_and_a_buckle_widens_what_they_reach(rig):
    from services.perception.plausible import PlausibleCheck
    from services.perception.tags import TAG_IN_PLANE, PlatePose, TagPose
    from shared.kinematics import rotation

    cfg, _, _ = rig
    chk = PlausibleCheck(cfg)
    # the camera looks straight down on the base frame; the base tag at its configured place
    R_cam_base = np.diag([1.0, -1.0, -1.0])
    t_base = np.array([0.0, 0.0, 1.0])
    bx, by = cfg.camera.base_tag_xy_m
    base = TagPose(1, R_cam_base @ TAG_IN_PLANE, t_base + R_cam_base @ np.array([bx, by, 0.0]), np.zeros((4, 2)), 90)

    def plate(rpy, dz, xy=(0.0, 0.0)):
        from services.perception.tags import euler_from_rotation

        R = rotation(*rpy)
        centre = t_base + R_cam_base @ np.array([xy[0], xy[1], chk.geo.height_m + dz])
        return PlatePose(R_cam_base @ R, centre, R, euler_from_rotation(R))

    assert chk.check(plate((0.05, -0.03, 0.0), 0.0), base) == ""
    assert chk.check(plate((0.05, -0.03, 0.0), -0.010), base) == ""  # worn struts: a lower plate
    assert "strut" in chk.check(plate((0.05, -0.03, 0.0), 0.020), base)  # 2 cm up: nothing holds it there
    assert "tilt" in chk.check(plate((0.3, 0.0, 0.0), 0.0), base)
    # three buckled struts (1, 3, 5) 3 cm longer: the pose the rigid model gives for those lengths
    ext = np.array([0.03 if s.id in cfg.actuation.buckle_servo_ids else 0.0 for s in cfg.actuation.servos])
    x, y, z, ro, pi, ya = chk.geo.fk(chk.geo.ik(0.0, 0.0) + ext)
    buckled = plate((ro, pi, ya), z - chk.geo.height_m, (x, y))
    assert "strut" in chk.check(buckled, base)  # not reachable by the healthy rig ...
    chk.set_buckled(cfg.actuation.buckle_servo_ids)
    assert chk.check(buckled, base) == ""  # ... but after a buckle fault it is
    chk.set_buckled((), on=False)
    assert "strut" in chk.check(buckled, base)


def test_tag_poses_are_solved_here_not_by_the_librarys_leaking_pose_estimate(rig, monkeypatch):
    """pupil-apriltags' estimate_tag_pose=True leaks ~3 KB of C memory per tag per call: perception grew
    15 MiB a minute. The tracker decodes only and solves the pose from the corners (same accuracy)."""
    from pupil_apriltags import Detector

    cfg, r, intr = rig
    est = Estimator(cfg, intr.K, intr.dist)
    calls = []
    real = Detector.detect

    def spy(self, img, estimate_tag_pose=False, camera_params=None, tag_size=None):
        calls.append(estimate_tag_pose)
        return real(self, img, estimate_tag_pose, camera_params, tag_size)

    monkeypatch.setattr(Detector, "detect", spy)
    errs = []
    for i, (rpy, puck) in enumerate(_poses(6, 4)):
        st = est.process(r.render(rpy, puck), i * 16_666_667)
        assert st.plate_valid
        errs.append(math.degrees(math.hypot(st.plate_rpy_rad[0] - rpy[0], st.plate_rpy_rad[1] - rpy[1])))
    assert calls and not any(calls)
    assert max(errs) < 1.0 and all(p.residual_px < 0.5 for p in est.last_tags.values())
