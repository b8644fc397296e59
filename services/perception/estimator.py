"""From a grayscale frame to a ``State``: tags → plate pose, puck → plate coordinates, velocity, validity.

``Estimator.process(gray, capture_stamp_ns)`` is the whole perception pipeline
for one frame, pure apart from its own memory (last tag poses, last puck
pixel, velocity filter); the service only feeds it frames and publishes what it
returns. Validity:

* ``plate_valid``: both tags seen in this frame, or a lost one seen within
  ``perception.tag_hold_s`` (its last pose stands in; a tag flickering for a
  frame should not make the platform drop to level), each fitted well (corner
  residual), and the pose one the struts can hold (``plausible.PlausibleCheck``):
  a partly covered tag gives a confident, wrong pose, and a wrong plate would
  put the puck centimetres off. The base tag, fixed under
  the camera, is looked for every ``perception.base_tag_every_n``-th frame only
  (every frame while it is lost); in between its last measured pose is used.
* ``puck_valid``: the plate is valid, the puck was found in this frame and its
  ray hit lies on the plate. When it is not, the last position is kept in the
  message (flagged invalid) and the velocity filter restarts on reacquisition.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from services.perception.calibration import Rectifier
from services.perception.plausible import PlausibleCheck
from services.perception.puck import PuckDetector, PuckPixel, ray_cast
from services.perception.tags import PlatePose, TagPose, TagTracker, plate_pose
from shared.config import Config
from shared.schemas import Detections, State


class VelocityFilter:
    """First-order low-pass on the finite-difference velocity, with the true frame spacing."""

    def __init__(self, cutoff_hz: float, max_gap_s: float = 0.25):
        self.cutoff_hz = cutoff_hz
        self.max_gap_s = max_gap_s
        self.reset()

    def reset(self) -> None:
        self._t_ns: int | None = None
        self._xy = np.zeros(2)
        self.vel = np.zeros(2)

    def update(self, t_ns: int, xy) -> np.ndarray:
        xy = np.asarray(xy, float)
        if self._t_ns is not None and t_ns <= self._t_ns:
            return self.vel  # a repeated or out-of-order frame says nothing about motion
        if self._t_ns is None or (t_ns - self._t_ns) * 1e-9 > self.max_gap_s:
            # first sample, or the puck was lost for long: no usable difference
            self.vel = np.zeros(2)
            self._t_ns, self._xy = t_ns, xy
            return self.vel
        dt = (t_ns - self._t_ns) * 1e-9
        raw = (xy - self._xy) / dt
        alpha = 1.0 - math.exp(-2 * math.pi * self.cutoff_hz * dt)
        self.vel = self.vel + alpha * (raw - self.vel)
        self._t_ns, self._xy = t_ns, xy
        return self.vel


@dataclass
class Stats:
    frames: int = 0
    plate_valid: int = 0
    puck_valid: int = 0
    tag_held: int = 0
    implausible: int = 0  # frames whose tags were seen but whose plate pose was not believed
    process_ms: list[float] = field(default_factory=list)  # recent per-frame times (ring of 1000)

    def add_time(self, ms: float) -> None:
        if len(self.process_ms) >= 1000:
            del self.process_ms[:500]
        self.process_ms.append(ms)


def _inside_hexagon(xy, side_m: float, margin_m: float) -> bool:
    apothem = side_m * math.sqrt(3) / 2 + margin_m
    for k in range(6):
        a = math.pi / 6 + k * math.pi / 3
        if xy[0] * math.cos(a) + xy[1] * math.sin(a) > apothem:
            return False
    return True


class Estimator:
    """The perception pipeline; one instance per camera, called from one thread."""

    def __init__(self, cfg: Config, K: np.ndarray, dist: np.ndarray | None = None):
        self.cfg = cfg
        self.cam, self.perc = cfg.camera, cfg.perception
        self.K = np.asarray(K, float)
        self.rectifier = Rectifier(self.K, dist, (self.cam.width, self.cam.height))
        self.tags = TagTracker(self.cam, self.perc, self.K)
        self.puck = PuckDetector(self.cam, self.perc, cfg.geometry.puck_radius_m, self.K, cfg.geometry.plate_side_m)
        self.vel = VelocityFilter(self.perc.vel_filter_hz)
        self.plausible = PlausibleCheck(cfg)
        self.last_rejection = ""
        self._held: dict[int, tuple[TagPose, int]] = {}  # tag id → (pose, capture ns)
        self._frame_i = 0
        self._base_failed = True
        self._last_xy = (0.0, 0.0)
        self._last_rpy = (0.0, 0.0, 0.0)
        self.last_plate: PlatePose | None = None
        self.last_tags: dict[int, TagPose] = {}  # poses used for the last frame (seen, or held)
        self.last_puck: PuckPixel | None = None
        self.last_stage_ms = (0.0, 0.0)  # (tags + plate pose, puck) of the last frame
        self.stats = Stats()

    def forget(self) -> None:
        """Forget where the tags and the puck were: the next frame is searched whole, as after losing both."""
        self.tags.reset()
        self.puck.reset()
        self._held.clear()
        self._base_failed = True

    def close(self) -> None:
        """Free the tag detector now (it is also freed when the estimator is collected)."""
        self.tags.close()

    def _pose(self, found: dict[int, TagPose], tag_id: int, t_ns: int) -> TagPose | None:
        if tag_id in found:
            self._held[tag_id] = (found[tag_id], t_ns)
            return found[tag_id]
        held = self._held.get(tag_id)
        if held is not None and 0 <= (t_ns - held[1]) * 1e-9 <= self.perc.tag_hold_s:
            self.stats.tag_held += 1
            return held[0]
        return None

    def process(self, gray: np.ndarray, capture_stamp_ns: int) -> State:
        """The State for one frame (seq and stamp_ns left for the publisher to fill)."""
        t0 = time.perf_counter()
        if gray.ndim == 3:
            gray = cv2.cvtColor(gray, cv2.COLOR_BGR2GRAY)
        view = self.rectifier.view(gray)
        # the base does not move under a fixed camera: re-measure it every n-th frame, or until found again
        base_id = self.cam.base_tag_id
        base_due = (
            self._base_failed or base_id not in self._held or self._frame_i % self.perc.base_tag_every_n == 0
        )
        self._frame_i += 1
        tag_searches = self.tags.full_searches
        found = self.tags.detect(view, None if base_due else {self.cam.top_tag_id})
        # one whole-frame search per frame, so that a frame fits its period on a slow core: a frame whose
        # tags were searched everywhere leaves a lost puck's whole-frame search to the next one
        puck_may_search_whole = self.tags.full_searches == tag_searches
        badly_fitted = [i for i, p in found.items() if not self.plausible.tag_ok(p)]
        for i in badly_fitted:  # a tag no pose fits is not seen (and not held for the next frames)
            del found[i]
            self._held.pop(i, None)
        if base_due:
            self._base_failed = base_id not in found
        else:
            found[base_id] = self._held[base_id][0]  # last measured, not lost: as good as fresh
        t_tags = time.perf_counter()
        top = self._pose(found, self.cam.top_tag_id, capture_stamp_ns)
        base = self._pose(found, self.cam.base_tag_id, capture_stamp_ns)
        self.last_tags = {i: p for i, p in ((self.cam.top_tag_id, top), (base_id, base)) if p is not None}
        plate = plate_pose(top, base, self.cam) if top is not None and base is not None else None
        why = f"tag {badly_fitted[0]} fits no pose" if badly_fitted else ""
        if plate is not None:
            why = self.plausible.check(plate, base)
            if why:
                plate = None
                self._held.pop(self.cam.top_tag_id, None)
        if why:
            self.stats.implausible += 1
            self.last_rejection = why
        self.last_plate = plate
        plate_valid = plate is not None
        if plate_valid:
            self._last_rpy = tuple(float(a) for a in plate.rpy_rad)

        puck_valid = False
        px = None
        if plate_valid:

            def on_plate(uv) -> bool:  # a circle whose ray misses the plate is not the puck
                xy = ray_cast(uv, plate, self.cam, self.K)
                return xy is not None and _inside_hexagon(xy, self.cfg.geometry.plate_side_m, 0.01)

            px = self.puck.detect(view, plate, on_plate, whole_frame=puck_may_search_whole)
        self.last_puck = px
        self.last_stage_ms = ((t_tags - t0) * 1e3, (time.perf_counter() - t_tags) * 1e3)  # tags, puck
        if px is not None:
            puck_valid = True
            self._last_xy = ray_cast(px.uv, plate, self.cam, self.K)
        # a missed frame keeps the filter; a long loss restarts it (VelocityFilter.max_gap_s)
        vel = self.vel.update(capture_stamp_ns, self._last_xy) if puck_valid else self.vel.vel

        st = self.stats
        st.frames += 1
        st.plate_valid += plate_valid
        st.puck_valid += puck_valid
        st.add_time((time.perf_counter() - t0) * 1e3)
        return State(
            capture_stamp_ns=int(capture_stamp_ns),
            puck_xy_m=(float(self._last_xy[0]), float(self._last_xy[1])),
            puck_vel_mps=(float(vel[0]), float(vel[1])),
            plate_rpy_rad=self._last_rpy,
            puck_valid=puck_valid,
            plate_valid=plate_valid,
        )


def detections(est: Estimator, state: State) -> Detections:
    """What the estimator saw in its last frame, in pixels, for a live view (see ``Detections``)."""
    ids = tuple(est.last_tags)
    corners = tuple(float(x) for i in ids for x in np.asarray(est.last_tags[i].corners_px, float).ravel())
    H: tuple[float, ...] = ()
    plate = est.last_plate
    if plate is not None:
        R = plate.R_cam_plate
        M = np.column_stack([R[:, 0], R[:, 1], R[:, 2] * est.cam.puck_above_plate_m + plate.centre_cam_m])
        H = tuple(float(x) for x in (est.K @ M).ravel())
    px = est.last_puck
    return Detections(
        capture_stamp_ns=state.capture_stamp_ns,
        width=int(est.cam.width),
        height=int(est.cam.height),
        tag_ids=tuple(int(i) for i in ids),
        tag_corners_px=corners,
        puck_found=px is not None,
        puck_uv_px=(float(px.uv[0]), float(px.uv[1])) if px is not None else (0.0, 0.0),
        puck_radius_px=float(px.radius_px) if px is not None else 0.0,
        plate_to_px=H,
    )


def draw_overlay(gray: np.ndarray, est: Estimator, state: State) -> np.ndarray:
    """The frame as perception saw it, for bring-up on a rig: tags, puck rim, the state in text (BGR).

    Pixels are drawn in the rectified (undistorted) image, where the estimator works.
    """
    img = cv2.cvtColor(est.rectifier.view(gray).full(), cv2.COLOR_GRAY2BGR)
    for tag_id, pose in est.last_tags.items():
        pts = np.round(pose.corners_px).astype(np.int32)
        cv2.polylines(img, [pts], True, (0, 200, 0) if state.plate_valid else (0, 0, 255), 2)
        cv2.putText(
            img,
            str(tag_id),
            tuple(int(x) for x in pts.mean(axis=0)),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.8,
            (0, 200, 255),
            2,
        )
    if est.last_puck is not None:
        u, v = (int(round(x)) for x in est.last_puck.uv)
        cv2.circle(img, (u, v), int(round(est.last_puck.radius_px)), (255, 128, 0), 2)
        cv2.drawMarker(img, (u, v), (255, 128, 0), cv2.MARKER_CROSS, 12, 2)
    r, p, y = (math.degrees(a) for a in state.plate_rpy_rad)
    lines = [
        f"plate {'ok' if state.plate_valid else 'INVALID'}  roll {r:+.2f}  pitch {p:+.2f}  yaw {y:+.2f} deg",
        f"puck {'ok' if state.puck_valid else 'INVALID'}  x {state.puck_xy_m[0] * 1e3:+.1f}  y {state.puck_xy_m[1] * 1e3:+.1f} mm"
        f"  v {state.puck_vel_mps[0]:+.2f} {state.puck_vel_mps[1]:+.2f} m/s",
    ]
    for i, text in enumerate(lines):
        cv2.putText(img, text, (12, 30 + 30 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 255, 255), 2)
    return img
