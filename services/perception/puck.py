"""The puck: Hough circles in the image, then a ray cast onto the top plate's plane.

``PuckDetector`` looks for the puck's rim (a circle of known physical radius,
so of a predictable radius in pixels once the plate's distance is known) first
in a window around its last position; when it is not there, over the whole
plate as the image shows it (the whole frame while the plate is unknown) at the
coarsest pyramid level where the rim is still ``_COARSE_MIN_R_PX`` pixels
wide, refined at full resolution around the coarse hit: a lost puck is found
again within the frame period on one core.

Pixels are those of the ideal pinhole camera ``K``: the detector reads the
frame through a ``RectifiedView`` (undistorted crops). ``ray_cast`` turns the
rim centre's pixel into plate coordinates: the pixel's ray meets the plane parallel to the plate surface at the
rim's height (``camera.puck_above_plate_m``); the hit, expressed in the plate
frame relative to the plate centre, is the puck position.

Hough's circle is where the puck is, not yet exactly where its rim is: the
strongest circular edge around it can be the puck's outline (the ring together
with its contact shadow, or with a wall it touches), whose centre lies a few
millimetres off the rim's. ``fit_rim`` therefore fits the rim itself: along
rays from Hough's centre it finds the ring's inner edge (bright ball to dark
ring, the strongest edge of the puck, touching nothing outside it) and the
ring's outer edge, and takes the centre of the circles through them, edge
points that disagree with a circle dropped (the crescent of a shadow, a wall).
The ball is 38 mm of the 50 mm ring (REFERENCE.md), so the two circles are
concentric with radii in that ratio.

A circle of the right size is not yet the puck: the puck is a dark ring
around a bright ball (the paper's ring with a Delrin ball; the sim draws the
same), so a candidate is taken only if its centre disc is at least
``perception.puck_contrast_min`` grey levels brighter than its rim annulus and
the rim darker than the plate around it. A puck-sized sticker of one colour,
or a shadow, is not.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from services.perception.calibration import RectifiedView
from services.perception.tags import PlatePose
from shared.config import CameraConfig, PerceptionConfig
from shared.kinematics import hexagon_vertices


@dataclass(frozen=True)
class PuckPixel:
    uv: np.ndarray  # (2,) rim centre, full-frame pixels
    radius_px: float
    full_search: bool  # found by the whole-frame search (the window missed)


class PuckDetector:
    def __init__(
        self, cam: CameraConfig, perc: PerceptionConfig, puck_radius_m: float, K: np.ndarray,
        plate_side_m: float = 0.24,
    ):
        self.cam, self.perc = cam, perc
        self.plate_side_m = plate_side_m
        self.puck_radius_m = puck_radius_m
        self.K = np.asarray(K, float)
        self._last_uv: np.ndarray | None = None
        self._last_r: float | None = None
        self.full_searches = 0
        self.wrong_looking = 0  # circles of the puck's size that did not look like the puck

    def reset(self) -> None:
        self._last_uv = None

    def expected_radius_px(self, plate: PlatePose | None) -> float | None:
        if plate is not None:
            rim_z = plate.centre_cam_m[2] + self.cam.puck_above_plate_m * plate.R_cam_plate[2, 2]  # camera z
            return self.puck_radius_m * self.K[0, 0] / max(float(rim_z), 1e-3)
        return self._last_r

    def detect(
        self,
        frame: RectifiedView | np.ndarray,
        plate: PlatePose | None,
        accept: Callable[[np.ndarray], bool] | None = None,
        whole_frame: bool = True,
    ) -> PuckPixel | None:
        """The puck's rim centre, or None. ``accept(uv)`` vets candidates (e.g. "its ray hits the plate");
        ``whole_frame=False``: only around the last position (a lost puck is searched for on a later frame)."""
        if isinstance(frame, np.ndarray):
            frame = RectifiedView(frame, None)
        ok = accept or (lambda uv: True)
        r_exp = self.expected_radius_px(plate)
        if r_exp is None:
            # no idea of the scale yet: anything from the base's distance up to 30 % of it
            r_lo = self.puck_radius_m * self.K[0, 0] / self.cam.height_above_base_m
            r_hi = r_lo / 0.3
        else:
            r_lo, r_hi = r_exp * (1 - self.perc.puck_radius_tol), r_exp * (1 + self.perc.puck_radius_tol)
        hit = None
        if self._last_uv is not None:
            hit = self._search(frame, self._last_uv, self.perc.puck_search_px, r_lo, r_hi)
            if hit is not None:
                hit = self._rim(frame, hit)
            if hit is not None and not (ok(hit[0]) and self.looks_like_puck(frame, *hit)):
                hit = None
        full = hit is None
        if full and not whole_frame:
            self._last_uv = None  # lost: the next frame that may search everywhere does
            return None
        if full:
            self.full_searches += 1
            for coarse in self._search_full(frame, r_lo, r_hi, plate):
                hit = self._search(frame, coarse, int(max(r_hi, 8) * 1.5), r_lo, r_hi)
                if hit is not None:
                    hit = self._rim(frame, hit)
                if hit is not None and ok(hit[0]) and self.looks_like_puck(frame, *hit):
                    break
                hit = None
        if hit is None:
            self._last_uv = None  # lost: the next frame searches everywhere
            return None
        self._last_uv, self._last_r = hit[0], hit[1]
        return PuckPixel(hit[0], hit[1], full)

    def _rim(self, frame: RectifiedView, hit: tuple[np.ndarray, float]) -> tuple[np.ndarray, float] | None:
        rim = fit_rim(frame, *hit)
        if rim is None:  # no ball inside a ring: a disc or a shadow of the puck's size
            self.wrong_looking += 1
        return rim

    def looks_like_puck(self, frame: RectifiedView, uv: np.ndarray, r: float) -> bool:
        """A bright centre inside a dark rim, the rim darker than what surrounds it."""
        win = _window(frame, uv, int(np.ceil(1.5 * r)) + 1, 4)
        if win is None:
            return False
        img, u0, v0, u1, v1 = win
        yy, xx = np.mgrid[v0:v1, u0:u1]
        rho = np.hypot(xx - uv[0], yy - uv[1]) / max(r, 1e-6)
        centre, rim, around = img[rho < 0.5], img[(rho > 0.82) & (rho < 0.97)], img[(rho > 1.15) & (rho < 1.45)]
        if not len(centre) or not len(rim) or not len(around):
            return False
        c, m, a = float(np.median(centre)), float(np.median(rim)), float(np.median(around))
        good = c - m >= self.perc.puck_contrast_min and a - m >= self.perc.puck_contrast_min / 2
        if not good:
            self.wrong_looking += 1
        return good

    def _hough(self, img: np.ndarray, r_lo: float, r_hi: float):
        img = cv2.GaussianBlur(img, (5, 5), 1.0)
        circles = cv2.HoughCircles(
            img,
            cv2.HOUGH_GRADIENT_ALT,
            dp=1.5,
            minDist=max(2.0 * r_lo, 4.0),
            param1=self.perc.hough_edge_threshold,
            param2=self.perc.hough_min_score,
            minRadius=max(int(np.floor(r_lo)), 2),
            maxRadius=int(np.ceil(r_hi)),
        )
        if circles is None:
            return []
        return [c for c in circles.reshape(-1, 3) if r_lo <= c[2] <= r_hi]

    def _search(self, frame: RectifiedView, centre: np.ndarray, half: int, r_lo: float, r_hi: float):
        h, w = frame.shape
        half = max(half, int(np.ceil(r_hi)) + 8)
        u0, v0 = max(int(centre[0]) - half, 0), max(int(centre[1]) - half, 0)
        u1, v1 = min(int(centre[0]) + half, w), min(int(centre[1]) + half, h)
        if u1 - u0 < 2 * r_lo or v1 - v0 < 2 * r_lo:
            return None
        cands = self._hough(frame.crop(u0, v0, u1, v1), r_lo, r_hi)
        if not cands:
            return None
        # the strongest circle close to where we looked (the list comes best first)
        c = min(cands[:3], key=lambda c: np.hypot(c[0] + u0 - centre[0], c[1] + v0 - centre[1]))
        return np.array([c[0] + u0, c[1] + v0], float), float(c[2])

    def _search_full(
        self, frame: RectifiedView, r_lo: float, r_hi: float, plate: PlatePose | None = None
    ) -> list[np.ndarray]:
        """Coarse candidate centres over the plate (or the whole frame), best first."""
        h, w = frame.shape
        u0, v0, u1, v1 = 0, 0, w, h
        if plate is not None:
            u0, v0, u1, v1 = self._plate_box(plate, w, h)
            if u1 - u0 < 2 * r_lo or v1 - v0 < 2 * r_lo:
                return []
        img = frame.crop(u0, v0, u1, v1) if plate is not None else frame.full()
        level = 0
        while r_lo / 2 ** (level + 1) >= _COARSE_MIN_R_PX:
            img = cv2.pyrDown(img)
            level += 1
        k = 2**level
        return [
            np.array(c[:2], float) * k + (k - 1) / 2 + (u0, v0) for c in self._hough(img, r_lo / k, r_hi / k)[:4]
        ]

    def _plate_box(self, plate: PlatePose, w: int, h: int) -> tuple[int, int, int, int]:
        """The image box around the plate's hexagon at the rim's height (with a rim's margin)."""
        pts = np.column_stack([hexagon_vertices(self.plate_side_m), np.full(6, self.cam.puck_above_plate_m)])
        p = pts @ plate.R_cam_plate.T + plate.centre_cam_m
        uv = (p @ self.K.T)[:, :2] / np.maximum(p[:, 2:3], 1e-3)
        m = 4
        u0, v0 = np.floor(uv.min(axis=0)).astype(int) - m
        u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + m
        return max(int(u0), 0), max(int(v0), 0), min(int(u1), w), min(int(v1), h)


_COARSE_MIN_R_PX = 8.0  # HOUGH_GRADIENT_ALT still finds a circle this small at a coarse level

BALL_OF_RING = 0.038 / 0.050  # the Delrin ball's diameter over the ring's (REFERENCE.md)
_RAYS = 48
_RHO = np.linspace(0.5, 1.3, 33)  # sample radii along each ray, in units of Hough's radius


def _circle_fit(pts: np.ndarray) -> tuple[np.ndarray, float] | None:
    """Least-squares circle (Kasa) through points (N, 2): centre, radius."""
    if len(pts) < 5:
        return None
    A = np.column_stack([2 * pts, np.ones(len(pts))])
    b = np.sum(pts**2, axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:2]
    r2 = sol[2] + c @ c
    return (c, float(np.sqrt(r2))) if r2 > 0 else None


def _robust_circle(pts: np.ndarray, tol_px: float) -> tuple[np.ndarray, float, np.ndarray] | None:
    """A circle fit, refitted twice without the points farther than ``tol_px`` from it."""
    keep = np.ones(len(pts), bool)
    fit = None
    for _ in range(3):
        fit = _circle_fit(pts[keep])
        if fit is None:
            return None
        d = np.abs(np.hypot(*(pts - fit[0]).T) - fit[1])
        keep = d <= max(tol_px, 2.5 * float(np.median(d[keep])))
    return (*fit, keep) if keep.sum() >= 5 else None


def _window(frame: RectifiedView, uv: np.ndarray, half: int, min_side: int):
    """The float32 pixels within ``half`` of ``uv``, clipped to the frame, and their box (u0, v0, u1, v1);
    None when the clipped box is narrower than ``min_side``."""
    h, w = frame.shape
    u0, v0 = max(int(uv[0]) - half, 0), max(int(uv[1]) - half, 0)
    u1, v1 = min(int(uv[0]) + half + 1, w), min(int(uv[1]) + half + 1, h)
    if u1 - u0 < min_side or v1 - v0 < min_side:
        return None
    return np.asarray(frame.crop(u0, v0, u1, v1), np.float32), u0, v0, u1, v1


def fit_rim(frame: RectifiedView, uv: np.ndarray, r: float) -> tuple[np.ndarray, float] | None:
    """The rim's centre and radius near Hough's circle (``uv``, ``r``), or None where nothing fits.

    Along ``_RAYS`` rays from ``uv``: the inner edge is the steepest fall (ball to ring) inside
    0.9 r, the outer edge the first steep rise beyond it (ring to whatever surrounds the puck). The
    centre is the inner edge circle's (the ball never touches anything), refined together with the
    outer edge points that lie on a concentric circle of the rim's size; the radius is the rim's.
    """
    win = _window(frame, uv, int(np.ceil(1.35 * r)) + 2, 8)
    if win is None:
        return None
    img, u0, v0, u1, v1 = win
    ang = np.linspace(0, 2 * np.pi, _RAYS, endpoint=False)
    cs, sn = np.cos(ang)[:, None], np.sin(ang)[:, None]
    rho = _RHO[None, :] * r
    mx = (uv[0] - u0 + rho * cs).astype(np.float32)
    my = (uv[1] - v0 + rho * sn).astype(np.float32)
    prof = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)  # (rays, samples)
    inside = (mx >= 0) & (my >= 0) & (mx <= u1 - u0 - 1) & (my <= v1 - v0 - 1)
    g = np.diff(prof, axis=1)  # between samples k and k+1
    mid = 0.5 * (_RHO[1:] + _RHO[:-1])
    step = _RHO[1] - _RHO[0]

    def subsample(k: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Each row's extremum at ``k`` refined by a parabola through its neighbours, in units of r."""
        ok = (k > 0) & (k < rows.shape[1] - 1)
        kc = np.clip(k, 1, rows.shape[1] - 2)
        n = np.arange(len(rows))
        a, b, c = rows[n, kc - 1], rows[n, kc], rows[n, kc + 1]
        den = a - 2 * b + c
        ok &= den != 0
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.clip(0.5 * (a - c) / np.where(ok, den, 1), -0.5, 0.5)
        return mid[k] + step * np.where(ok, t, 0).astype(np.float64)

    # every ray at once: the inner edge is the steepest fall in the band, then the first rise beyond it
    # as steep as half that fall, climbed to its top (the ring's outer edge)
    inner_band = (mid > 0.6) & (mid < 0.9)
    gi = np.where(inner_band[None, :], g, 0.0)
    k = np.argmin(gi, axis=1)
    rays = np.arange(_RAYS)
    fall = -gi[rays, k]
    use = inside.all(axis=1) & (fall >= 8.0)  # else no ball-to-ring edge on this ray
    r_inner = subsample(k, -gi)
    rise = np.where(mid[None, :] > (mid[k] + 0.12)[:, None], g, 0.0)
    steep = rise >= 0.5 * fall[:, None]
    has = use & steep.any(axis=1)
    j = np.argmax(steep, axis=1)
    top = (np.diff(rise, axis=1) <= 0) & (np.arange(rise.shape[1] - 1)[None, :] >= j[:, None])
    j_top = np.where(top.any(axis=1), np.argmax(top, axis=1), rise.shape[1] - 1)
    r_outer = subsample(j_top, rise)
    inner = [(int(i), float(r_inner[i])) for i in np.flatnonzero(use)]  # (ray, radius in units of r)
    outer = [(int(i), float(r_outer[i])) for i in np.flatnonzero(has)]
    if len(inner) < _RAYS // 3:
        return None

    def points(edges):
        i, rr = np.array([e[0] for e in edges]), np.array([e[1] for e in edges])
        return uv + (rr * r)[:, None] * np.column_stack([np.cos(ang[i]), np.sin(ang[i])])

    pts_in = points(inner)
    fit = _robust_circle(pts_in, tol_px=1.0)
    if fit is None:
        return None
    c, r_in, keep = fit
    r_rim = r_in / BALL_OF_RING
    if outer:
        pts_out = points(outer)
        d = np.abs(np.hypot(*(pts_out - c).T) - r_rim)
        on_rim = pts_out[d <= max(1.5, 0.06 * r_rim)]
        if len(on_rim) >= _RAYS // 4:
            # both edges give the centre (the outer points scaled onto the inner circle)
            f2 = _circle_fit(np.concatenate([pts_in[keep], c + (on_rim - c) * BALL_OF_RING]))
            if f2 is not None and np.hypot(*(f2[0] - c)) < 0.1 * r:
                c = f2[0]
            r_rim = float(np.median(np.hypot(*(on_rim - c).T)))
    return np.asarray(c, float), float(r_rim)


def ray_cast(uv: np.ndarray, plate: PlatePose, cam: CameraConfig, K: np.ndarray):
    """Puck position (x, y) in the plate frame, metres from the plate centre; None if the ray misses.

    ``uv`` is a pixel of the ideal pinhole camera ``K`` (already undistorted).
    """
    d = np.array([(uv[0] - K[0, 2]) / K[0, 0], (uv[1] - K[1, 2]) / K[1, 1], 1.0])
    n = plate.R_cam_plate[:, 2]
    q0 = plate.centre_cam_m + n * cam.puck_above_plate_m
    denom = float(n @ d)
    if abs(denom) < 1e-6:
        return None
    s = float(n @ q0) / denom
    if s <= 0:
        return None
    p_plate = plate.R_cam_plate.T @ (s * d - plate.centre_cam_m)
    return float(p_plate[0]), float(p_plate[1])
