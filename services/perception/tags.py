"""AprilTag poses of the top and base plates, and the plate's roll/pitch/yaw relative to the base.

``TagTracker`` finds the two tag36h11 tags with pupil-apriltags. Once a tag has
been seen it is searched first in a small region of interest around its last
corners (a crop with shifted principal point), which costs a fraction of a
full-frame search; a tag not found there is searched in the whole frame, at a
coarser decimation (``perception.search_decimate``: quads of a tag ~90 px wide
are still found at a quarter of the resolution, in a fraction of the time), and
each hit is then measured again in its own window at ``quad_decimate``, so a
pose never comes from the coarse corners.

Tags are decoded by pupil-apriltags; each pose is solved from the four
corners (``square_pose``: OpenCV's IPPE for squares, the calibrated pinhole
intrinsics; the library's own pose estimate leaks C memory on every call).
Neither knows lens distortion, so they are given undistorted pixels: the tracker reads its regions through a ``RectifiedView`` (only the
searched crops are remapped), and all pixel coordinates here are those of the
ideal pinhole camera ``K``.

Conventions: a pose maps tag coordinates to camera coordinates
(``p_cam = R @ p_tag + t``); tag frame as in the apriltag library (x right,
y down on the printed tag, z into it). A tag is glued flat on its plane with
``R_plane_tag = TAG_IN_PLANE`` (the same constant the sim's renderer uses).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from services.perception.calibration import RectifiedView
from shared.config import CameraConfig, PerceptionConfig
from shared.kinematics import euler_from_rotation

TAG_IN_PLANE = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class TagPose:
    tag_id: int
    R: np.ndarray  # (3, 3) camera ← tag
    t: np.ndarray  # (3,) tag centre in the camera frame, metres
    corners_px: np.ndarray  # (4, 2) in full-frame pixels
    margin: float  # decision margin (decode confidence)
    residual_px: float = 0.0  # RMS distance of the detected corners from the fitted pose's projection


@dataclass(frozen=True)
class PlatePose:
    """The top plate relative to the camera and to the base."""

    R_cam_plate: np.ndarray
    centre_cam_m: np.ndarray  # plate centre (on the plate surface) in the camera frame
    R_base_plate: np.ndarray
    rpy_rad: tuple[float, float, float]


def plate_pose(top: TagPose, base: TagPose, cam: CameraConfig) -> PlatePose:
    """Plate pose from the two tag poses and where the top tag sits on the plate (config)."""
    R_cam_plate = top.R @ TAG_IN_PLANE.T
    R_cam_base = base.R @ TAG_IN_PLANE.T
    tag_in_plate = np.array([cam.top_tag_xy_m[0], cam.top_tag_xy_m[1], cam.top_tag_above_plate_m])
    centre = top.t - R_cam_plate @ tag_in_plate
    R_base_plate = R_cam_base.T @ R_cam_plate
    return PlatePose(R_cam_plate, centre, R_base_plate, euler_from_rotation(R_base_plate))


def make_detector(perc: PerceptionConfig, decimate: float | None = None):
    """A pupil-apriltags tag36h11 Detector with the configured settings (free it with ``destroy_detector``)."""
    from pupil_apriltags import Detector

    return Detector(
        families="tag36h11",
        nthreads=perc.nthreads,
        quad_decimate=perc.quad_decimate if decimate is None else decimate,
        quad_sigma=perc.quad_sigma,
        refine_edges=1,
        decode_sharpening=perc.decode_sharpening,
    )


def destroy_detector(det) -> None:
    """Free a Detector's C side in the safe order, and disarm its own ``__del__``.

    pupil-apriltags' ``__del__`` frees the tag families before the detector, whose
    destructor still reads them: an intermittent segfault, typically at interpreter
    exit. Freeing the detector first, then the families, is the apriltag library's
    documented order.
    """
    ptr = getattr(det, "tag_detector_ptr", None)
    if ptr is None:
        return
    det.tag_detector_ptr = None  # the library's __del__ now does nothing
    libc = det.libc
    libc.apriltag_detector_destroy.restype = None
    libc.apriltag_detector_destroy(ptr)
    for family, tf in det.tag_families.items():
        fn = getattr(libc, f"{family}_destroy")
        fn.restype = None
        fn(tf)
    det.tag_families = {}


# the tag's corners in its own frame, in pupil-apriltags' order (x right, y down, z into the tag)
_CORNERS_UNIT = np.array([[-1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [1.0, -1.0, 0.0], [-1.0, -1.0, 0.0]]) / 2


def corner_residual_px(R: np.ndarray, t: np.ndarray, size_m: float, corners_px: np.ndarray, K: np.ndarray) -> float:
    """RMS pixel distance between the detected corners and those the fitted pose projects.

    A square tag seen whole fits its pose to a fraction of a pixel; a tag partly covered (a strip
    over one edge) is no longer a square's projection, and no pose fits its corners well.
    """
    p = (R @ (_CORNERS_UNIT * size_m).T).T + t
    uv = (K @ p.T).T
    uv = uv[:, :2] / uv[:, 2:3]
    return float(np.sqrt(np.mean(np.sum((uv - corners_px) ** 2, axis=1))))


class TagTracker:
    """Finds the top and base tags in each frame; remembers where they were to search there first."""

    def __init__(self, cam: CameraConfig, perc: PerceptionConfig, K: np.ndarray):
        self.cam, self.perc = cam, perc
        self.K = np.asarray(K, float)
        self.sizes = {cam.top_tag_id: cam.top_tag_size_m, cam.base_tag_id: cam.base_tag_size_m}
        if len(self.sizes) != 2:
            raise ValueError("camera.top_tag_id and camera.base_tag_id must differ")
        self._det = make_detector(perc)
        self._coarse = make_detector(perc, perc.search_decimate)  # the whole-frame search
        # run when the tracker is collected, or at interpreter exit before module teardown
        self._finalizer = weakref.finalize(self, destroy_detector, self._det)
        self._finalizer_coarse = weakref.finalize(self, destroy_detector, self._coarse)
        self._last: dict[int, np.ndarray] = {}  # tag id → last corners (full-frame px)
        self.full_searches = 0
        self.roi_searches = 0

    def reset(self) -> None:
        self._last.clear()

    def close(self) -> None:
        self._finalizer()
        self._finalizer_coarse()

    def detect(self, frame: RectifiedView | np.ndarray, ids: set[int] | None = None) -> dict[int, TagPose]:
        """Poses of the configured tags (or of ``ids`` among them) in the frame, by id.

        ``frame`` is a view, or an undistorted uint8 H×W image.
        """
        if isinstance(frame, np.ndarray):
            frame = RectifiedView(frame, None)
        wanted = set(self.sizes) if ids is None else set(ids) & set(self.sizes)
        found: dict[int, TagPose] = {}
        for tag_id in wanted & set(self._last):
            p = self._window(frame, tag_id, self._last[tag_id])
            if p is not None:
                found[tag_id] = p
        missing = wanted - set(found)
        if missing:
            self.full_searches += 1
            coarse = {}
            for d in self._coarse.detect(np.ascontiguousarray(frame.full())):
                if d.tag_id in missing and d.hamming <= self.perc.max_hamming:
                    coarse.setdefault(int(d.tag_id), np.asarray(d.corners, float))
            for tag_id, corners in coarse.items():  # measured again at full detail in its window
                p = self._window(frame, tag_id, corners)
                if p is not None:
                    found[tag_id] = p
        for tag_id in wanted:
            if tag_id in found:
                self._last[tag_id] = found[tag_id].corners_px
            else:
                self._last.pop(tag_id, None)
        return found

    def _window(self, frame: RectifiedView, tag_id: int, corners: np.ndarray) -> TagPose | None:
        """The tag searched in a window around ``corners`` (full-frame pixels), or None."""
        h, w = frame.shape
        m = self.perc.tag_roi_margin_px
        u0, v0 = np.floor(corners.min(axis=0)).astype(int) - m
        u1, v1 = np.ceil(corners.max(axis=0)).astype(int) + m
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, w), min(v1, h)
        if u1 - u0 < 16 or v1 - v0 < 16:
            return None
        self.roi_searches += 1
        for p in self._run(frame.crop(u0, v0, u1, v1), (u0, v0)):
            if p.tag_id == tag_id:
                return p
        return None

    def _run(self, img: np.ndarray, offset: tuple[int, int]) -> list[TagPose]:
        du, dv = offset
        img = np.ascontiguousarray(img)
        out = []
        # decode only: pupil-apriltags' own pose (estimate_tag_pose=True) leaks C memory on every call
        # (tests/unit/test_perception_plausible.py keeps it off); the pose is solved here from the corners instead
        for d in self._det.detect(img):
            size = self.sizes.get(d.tag_id)
            if size is None or d.hamming > self.perc.max_hamming:
                continue
            if d.decision_margin < self.perc.min_decision_margin:
                continue
            corners = np.asarray(d.corners, float) + (du, dv)
            pose = square_pose(corners, size, self.K)
            if pose is None:
                continue
            R, t = pose
            res = corner_residual_px(R, t, size, corners, self.K)
            out.append(TagPose(int(d.tag_id), R, t, corners, float(d.decision_margin), res))
        return out


def square_pose(corners_px: np.ndarray, size_m: float, K: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Camera ← tag pose of a square tag from its four corners (IPPE for squares), or None.

    ``corners_px`` in pupil-apriltags' order, pixels of the ideal pinhole camera ``K``.
    """
    import cv2

    ok, rvec, tvec = cv2.solvePnP(
        _CORNERS_UNIT * size_m, np.asarray(corners_px, np.float64).reshape(4, 1, 2), K, None,
        flags=cv2.SOLVEPNP_IPPE_SQUARE,
    )
    if not ok:
        return None
    R, _ = cv2.Rodrigues(rvec)
    return R, tvec.ravel()
