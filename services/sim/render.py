"""The sim's camera: ground truth (plate pose, puck position) → a grayscale frame with real AprilTags.

A pinhole camera (intrinsics from ``CameraConfig``) hangs ``height_above_base_m``
above the base, looking down; image +u is base +x, image +v is base −y, up to
the mount's misalignment (``camera.mount_rpy_rad``, ``camera.mount_xy_m``; zero
by default), which perception must not care about: it measures the plate
relative to the base tag, not to the camera.
The scene is two planes, each a precomputed texture projected by a homography:

* the base plane (z = 0): a table, the base plate and the base tag (tag36h11,
  ``base_tag_id``). The camera is fixed relative to it, so it is rendered once.
* the top plate: the hexagon with its walls and a tab beyond the +x corner that
  carries the top tag (``top_tag_id``), warped per frame into the plate's
  bounding box only.

Then the puck (a dark ring around a bright ball, drawn with sub-pixel circles)
and sensor noise (a pre-generated Gaussian bank, viewed at a random offset per
frame) are added. Everything costly is done in ``__init__``; ``render`` costs
one ROI warp, a few circles and two saturating adds (see bench/bench_perception.py).

Tags are drawn with OpenCV's ``DICT_APRILTAG_36h11`` (the same codes
pupil-apriltags decodes), padded with the one-cell white quiet zone and turned
180° into the apriltag library's canonical orientation. A tag lies in its
plane with tag x = plane x, tag y = −plane y, tag z = −plane z (into the
plane), i.e. ``R_plane_tag = TAG_IN_PLANE``; perception uses the same constant.

A randomised plant's camera error (``services.sim.physics.CameraError``, the one the
in-process env's measurement applies) is rendered as the calibration mistakes that cause
it, so perception, which assumes the configured geometry, makes the same mistakes: the top
tag glued slightly tilted (roll/pitch bias), turned (the plate frame's rotation) and shifted
(the puck position offset) on the plate, and the puck's rim circle higher or lower than
``camera.puck_above_plate_m`` (ray-cast onto the assumed height, positions scale about the
camera's axis). ``tag_pose_in_plate`` and ``rim_height_m`` are those mappings.

Use::

    r = Renderer(cfg)                       # once (builds textures, ~0.1 s)
    r = Renderer(cfg, camera_error=rig.params.camera)   # a randomised plant's calibration error
    img = r.render(plate_rpy_rad, puck_xy_m, plate_xyz_m=None)   # (H, W) uint8

or ``render(truth_like, cfg)`` with any object carrying ``plate_rpy_rad`` and
``puck_xy_m`` (and optionally ``plate_xyz_m`` or ``plate_z_m``), e.g. ``Rig.truth()``.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from shared.config import CameraConfig, Config
from shared.kinematics import hexagon_vertices, neutral_plate_height_m, rotation

# Pose of a tag in the plane it is glued to (see the module docstring).
TAG_IN_PLANE = np.diag([1.0, -1.0, -1.0])

# Camera orientation: columns are the camera axes in base coordinates (x right, y down in the
# image, z along the optical axis, pointing down).
R_BASE_CAM = np.diag([1.0, -1.0, -1.0])

_TEX_PX_PER_M = 2000.0  # top-plate texture resolution (the camera sees ~1450 px/m at the plate)
_BASE_PX_PER_M = 1400.0


def tag_image(tag_id: int, cells_px: int) -> np.ndarray:
    """tag36h11 ``tag_id`` in the apriltag library's canonical orientation, with its white quiet zone.

    Returns a (10·cells_px)² uint8 image (0 black, 255 white); the black square is the middle 8 cells.
    """
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    if not 0 <= tag_id < 587:
        raise ValueError(f"tag36h11 has ids 0..586, got {tag_id}")
    marker = cv2.aruco.generateImageMarker(d, tag_id, 8 * cells_px, borderBits=1)
    marker = np.ascontiguousarray(marker[::-1, ::-1])  # OpenCV draws it turned 180°
    return cv2.copyMakeBorder(marker, cells_px, cells_px, cells_px, cells_px, cv2.BORDER_CONSTANT, value=255)


def tag_pose_in_plate(cam: CameraConfig, error=None) -> tuple[np.ndarray, np.ndarray]:
    """Where the top tag really is on the plate: (R_plate_tagplane (3, 3), its centre (3,)).

    Perception takes the tag to sit square at ``top_tag_xy_m``, ``top_tag_above_plate_m``; a tag
    really at R_X, x_X gives it the plate frame R_X·(that), so a point p of the plate reads as
    R_Xᵀ(p − x_X) + c. With R_X = rotation(bias_roll, bias_pitch, −rotation) and x_X = R_X(c − offset)
    that is rotation·p + offset in the plate (to first order), and the plate's roll and pitch read
    ``tilt_bias_rad`` high (its yaw ``rotation_rad`` low). ``error`` None: square, where configured.
    """
    c = np.array([cam.top_tag_xy_m[0], cam.top_tag_xy_m[1], cam.top_tag_above_plate_m])
    if error is None:
        return np.eye(3), c
    R = rotation(error.tilt_bias_rad[0], error.tilt_bias_rad[1], -error.rotation_rad)
    return R, R @ (c - np.array([error.offset_m[0], error.offset_m[1], 0.0]))


def rim_height_m(cfg: Config, scale: float = 1.0) -> float:
    """How high the puck's rim circle must be for perception, ray-casting onto the configured height,
    to read positions ``scale`` times too far from the camera's axis (level plate at its neutral height)."""
    if not (scale > 0 and math.isfinite(scale)):
        raise ValueError(f"camera scale must be a positive number, got {scale}")
    h = cfg.camera.puck_above_plate_m
    d = cfg.camera.height_above_base_m - neutral_plate_height_m(cfg.geometry, cfg.actuation.servos)
    return d - (d - h) / scale


def camera_matrix(cfg: Config) -> np.ndarray:
    c = cfg.camera
    return np.array([[c.fx, 0.0, c.cx], [0.0, c.fy, c.cy], [0.0, 0.0, 1.0]])


class Renderer:
    """Renders frames of the rig; build once, call ``render`` per frame (not thread-safe)."""

    def __init__(self, cfg: Config, seed: int = 0, noise_bank: int = 4, camera_error=None):
        """``camera_error``: a randomised plant's ``CameraError`` (None: the configured geometry exactly)."""
        cam = cfg.camera
        self.cfg = cfg
        self.w, self.h = cam.width, cam.height
        self.K = camera_matrix(cfg)
        # a real camera is never mounted exactly square to the base: the mount's error is configurable
        self.cam_pos = np.array([cam.mount_xy_m[0], cam.mount_xy_m[1], cam.height_above_base_m])
        self.R_base_cam = rotation(*cam.mount_rpy_rad) @ R_BASE_CAM
        self.plate_z0_m = neutral_plate_height_m(cfg.geometry, cfg.actuation.servos)
        if self.plate_z0_m >= cam.height_above_base_m - 0.05:
            raise ValueError("camera.height_above_base_m must be well above the top plate")
        self.side_m = cfg.geometry.plate_side_m
        self.puck_r_m = cfg.geometry.puck_radius_m
        self.rng = np.random.default_rng(seed)
        err = camera_error
        self._tag_apart = err is not None and (
            err.scale != 1.0 or err.rotation_rad != 0.0 or any(err.offset_m) or any(err.tilt_bias_rad)
        )
        self.tag_R, self.tag_xyz = tag_pose_in_plate(cam, err if self._tag_apart else None)
        self.rim_m = rim_height_m(cfg, err.scale) if self._tag_apart else cam.puck_above_plate_m
        self._build_top_texture()
        if self._tag_apart:
            self._build_tag_texture()
        self.background = self._render_base()
        self._build_noise(noise_bank)

    # ----- precomputation -------------------------------------------------------------------

    def _build_top_texture(self) -> None:
        cam, s = self.cfg.camera, self.side_m
        tx, ty = cam.top_tag_xy_m
        tag_half = cam.top_tag_size_m * 10 / 8 / 2  # with the quiet zone
        # a tab carrying the tag, from inside the +x corner out past the tag (for a tag placed beyond
        # that corner; a tag placed on the plate sits on the hexagon, the tab then hidden under it)
        tab_x0, tab_x1 = min(s * 0.85, tx - tag_half - 0.01), tx + tag_half + 0.012
        tab_hy = tag_half + 0.012
        x0, x1 = min(-s, tab_x0) - 0.01, max(s, tab_x1) + 0.01
        y1 = max(s * math.sqrt(3) / 2, abs(ty) + tab_hy) + 0.01
        y0 = -y1
        self._tex_origin = (x0, y1)  # texture pixel (0, 0) is plate (x0, y1): texture "up" is plate +y
        k = _TEX_PX_PER_M
        tw, th = int(math.ceil((x1 - x0) * k)), int(math.ceil((y1 - y0) * k))

        def to_px(xy):
            xy = np.asarray(xy, float)
            return np.stack([(xy[..., 0] - x0) * k, (y1 - xy[..., 1]) * k], axis=-1)

        hexv = hexagon_vertices(s)
        tab = np.array(
            [[tab_x0, ty - tab_hy], [tab_x1, ty - tab_hy], [tab_x1, ty + tab_hy], [tab_x0, ty + tab_hy]]
        )
        self._outline_m = [hexv, tab]  # plate-frame polygons that make the top plate's silhouette

        tex = np.zeros((th, tw), np.float32)
        cv2.fillPoly(tex, [np.round(to_px(tab) * 16).astype(np.int32)], 205.0, cv2.LINE_AA, 4)
        cv2.fillPoly(tex, [np.round(to_px(hexv) * 16).astype(np.int32)], 120.0, cv2.LINE_AA, 4)  # wall tops
        wall_m = 0.012
        inner = hexagon_vertices(s - wall_m / (math.sqrt(3) / 2))
        cv2.fillPoly(tex, [np.round(to_px(inner) * 16).astype(np.int32)], 172.0, cv2.LINE_AA, 4)
        # a lamp off to one side: the plate is brighter towards -x,+y
        yy, xx = np.mgrid[0:th, 0:tw].astype(np.float32)
        px, py = x0 + xx / k, y1 - yy / k
        shade = 1.0 - 0.12 * ((px + 0.1) ** 2 + (py - 0.1) ** 2) / (s * s)
        tex *= shade
        # the tag (after shading: printed tags are matte and strongly contrasting); a tag glued askew
        # is a plane of its own (``_build_tag_texture``)
        if not self._tag_apart:
            _paste_tag(tex, cam.top_tag_id, cam.top_tag_size_m, to_px(np.array([tx, ty])), k, white=225.0)
        self.top_tex = np.clip(tex, 0, 255).astype(np.uint8)
        self._tex_k = k

    def _build_tag_texture(self) -> None:
        """The top tag with its quiet zone as a texture of its own plane (its centre the plane's origin).

        The texture is the crop of the top plate's texture that the tag would cover, on the same texel
        grid, so a tag in its configured place renders as it does printed on the plate (perception's
        tilt is sensitive to a tenth of a pixel at the tag's corners).
        """
        cam, k = self.cfg.camera, self._tex_k
        x0, y1 = self._tex_origin
        tx, ty = cam.top_tag_xy_m
        half = cam.top_tag_size_m * 10 / 8 / 2
        side = int(math.ceil(2 * half * k)) + 4
        cu, cv_ = (tx - x0) * k, (y1 - ty) * k  # the tag centre on the top texture's grid
        iu, iv = math.floor(cu - side / 2), math.floor(cv_ - side / 2)
        tex = np.full((side, side), 225.0, np.float32)
        _paste_tag(tex, cam.top_tag_id, cam.top_tag_size_m, np.array([cu - iu, cv_ - iv]), k, white=225.0)
        self.tag_tex = np.clip(tex, 0, 255).astype(np.uint8)
        # texture pixel (u, v) → tag plane (x, y): the plate's texel (u + iu, v + iv), less the tag's place
        self._tag_A = np.array([[1 / k, 0, x0 + iu / k - tx], [0, -1 / k, y1 - iv / k - ty], [0, 0, 1]])
        self._tag_quad = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])

    def _draw_tag(self, img: np.ndarray, R: np.ndarray, c: np.ndarray) -> None:
        R_tag = R @ self.tag_R
        origin = c + R @ self.tag_xyz
        Hm = self._plane_homography(R_tag, origin) @ self._tag_A
        quad = self.project(origin + np.column_stack([self._tag_quad, np.zeros(4)]) @ R_tag.T)
        u0, v0 = np.floor(quad.min(axis=0)).astype(int) - 1
        u1, v1 = np.ceil(quad.max(axis=0)).astype(int) + 2
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, self.w), min(v1, self.h)
        if u1 <= u0 or v1 <= v0:
            return
        T = np.array([[1, 0, -u0], [0, 1, -v0], [0, 0, 1]], float)
        warped = cv2.warpPerspective(self.tag_tex, T @ Hm, (u1 - u0, v1 - v0), flags=cv2.INTER_LINEAR)
        mask = np.zeros((v1 - v0, u1 - u0), np.uint8)
        cv2.fillConvexPoly(mask, np.round((quad - (u0, v0)) * 16).astype(np.int32), 255, cv2.LINE_8, 4)
        cv2.copyTo(warped, mask, img[v0:v1, u0:u1])

    def _render_base(self) -> np.ndarray:
        """The base plane as the camera sees it (static): table, base plate, base tag, lighting."""
        cam = self.cfg.camera
        k = _BASE_PX_PER_M
        H = cam.height_above_base_m
        half_x = (max(cam.cx, self.w - cam.cx) / cam.fx) * H + 0.05
        half_y = (max(cam.cy, self.h - cam.cy) / cam.fy) * H + 0.05
        x0, y1 = -half_x, half_y
        tw, th = int(2 * half_x * k), int(2 * half_y * k)

        def to_px(xy):
            xy = np.asarray(xy, float)
            return np.stack([(xy[..., 0] - x0) * k, (y1 - xy[..., 1]) * k], axis=-1)

        tex = np.full((th, tw), 70.0, np.float32)  # table
        # wood-ish low-frequency texture so the table is not a flat field
        g = self.rng.normal(0, 1, (th // 40 + 2, tw // 40 + 2)).astype(np.float32)
        tex += 8 * cv2.resize(g, (tw, th), interpolation=cv2.INTER_CUBIC)
        base_hex = hexagon_vertices(self.cfg.geometry.base_radius_m + 0.05)
        cv2.fillPoly(tex, [np.round(to_px(base_hex) * 16).astype(np.int32)], 95.0, cv2.LINE_AA, 4)
        bx, by = cam.base_tag_xy_m
        pad = cam.base_tag_size_m * 10 / 8 / 2 + 0.015
        card = np.array(
            [[bx - pad, by - pad], [bx + pad, by - pad], [bx + pad, by + pad], [bx - pad, by + pad]]
        )
        cv2.fillPoly(tex, [np.round(to_px(card) * 16).astype(np.int32)], 200.0, cv2.LINE_AA, 4)
        _paste_tag(tex, cam.base_tag_id, cam.base_tag_size_m, to_px(np.array([bx, by])), k, white=215.0)
        tex = np.clip(tex, 0, 255).astype(np.uint8)
        # texture pixel → base plane (z = 0) → image
        A_tex = np.array([[1 / k, 0, x0], [0, -1 / k, y1], [0, 0, 1]])
        Hm = self._plane_homography(np.eye(3), np.zeros(3)) @ A_tex
        img = cv2.warpPerspective(tex, Hm, (self.w, self.h), flags=cv2.INTER_AREA, borderValue=70)
        # vignetting of the lens
        yy, xx = np.mgrid[0 : self.h, 0 : self.w].astype(np.float32)
        r2 = ((xx - cam.cx) / cam.fx) ** 2 + ((yy - cam.cy) / cam.fy) ** 2
        return np.clip(img * (1.0 - 0.25 * r2), 0, 255).astype(np.uint8)

    def _build_noise(self, n: int) -> None:
        std = self.cfg.camera.noise_std
        self._noise = []
        if std <= 0:
            return
        self._pad = 64
        for _ in range(n):
            z = self.rng.normal(0.0, std, (self.h + self._pad, self.w + self._pad))
            self._noise.append(
                (np.clip(z, 0, 255).round().astype(np.uint8), np.clip(-z, 0, 255).round().astype(np.uint8))
            )

    # ----- geometry ---------------------------------------------------------------------------

    def _plane_homography(self, R_base_plane: np.ndarray, origin_base: np.ndarray) -> np.ndarray:
        """Homography from plane coordinates (x, y, 1) to image pixels."""
        R_cam_base = self.R_base_cam.T
        Rc = R_cam_base @ R_base_plane
        t = R_cam_base @ (np.asarray(origin_base, float) - self.cam_pos)
        return self.K @ np.column_stack([Rc[:, 0], Rc[:, 1], t])

    def project(self, p_base: np.ndarray) -> np.ndarray:
        """Pixel (u, v) of base-frame points (..., 3)."""
        p = (np.asarray(p_base, float) - self.cam_pos) @ self.R_base_cam  # = R_cam_base @ (p - C)
        uvw = p @ self.K.T
        return uvw[..., :2] / uvw[..., 2:3]

    def plate_pose(self, plate_rpy_rad, plate_xyz_m=None) -> tuple[np.ndarray, np.ndarray]:
        """(R_base_plate, plate centre in the base frame)."""
        R = rotation(*plate_rpy_rad)
        c = np.array([0.0, 0.0, self.plate_z0_m]) if plate_xyz_m is None else np.asarray(plate_xyz_m, float)
        return R, c

    def puck_pixel(self, plate_rpy_rad, puck_xy_m, plate_xyz_m=None) -> np.ndarray:
        """Where the centre of the puck's rim circle appears (for tests)."""
        R, c = self.plate_pose(plate_rpy_rad, plate_xyz_m)
        p = c + R @ np.array([puck_xy_m[0], puck_xy_m[1], self.rim_m])
        return self.project(p)

    # ----- per frame --------------------------------------------------------------------------

    def render(self, plate_rpy_rad, puck_xy_m, plate_xyz_m=None, puck_visible: bool = True) -> np.ndarray:
        """One (height, width) uint8 frame for this plate pose and puck position (plate frame)."""
        R, c = self.plate_pose(plate_rpy_rad, plate_xyz_m)
        img = self.background.copy()
        # the texture lives in the tag plane (the mount offset lifts the whole printed surface)
        origin = c + R[:, 2] * self.cfg.camera.top_tag_above_plate_m
        k = self._tex_k
        x0, y1 = self._tex_origin
        A_tex = np.array([[1 / k, 0, x0], [0, -1 / k, y1], [0, 0, 1]])
        Hm = self._plane_homography(R, origin) @ A_tex
        # silhouette of the plate in the image; warp only its bounding box
        polys = []
        for poly in self._outline_m:
            pts3 = origin + np.column_stack([poly, np.zeros(len(poly))]) @ R.T
            polys.append(self.project(pts3))
        allp = np.concatenate(polys)
        u0, v0 = np.floor(allp.min(axis=0)).astype(int) - 1
        u1, v1 = np.ceil(allp.max(axis=0)).astype(int) + 2
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, self.w), min(v1, self.h)
        if u1 > u0 and v1 > v0:
            T = np.array([[1, 0, -u0], [0, 1, -v0], [0, 0, 1]], float)
            roi = img[v0:v1, u0:u1]
            warped = cv2.warpPerspective(self.top_tex, T @ Hm, (u1 - u0, v1 - v0), flags=cv2.INTER_LINEAR)
            mask = np.zeros((v1 - v0, u1 - u0), np.uint8)
            for poly in polys:  # one call each: overlapping polygons in one fillPoly call cancel out
                cv2.fillConvexPoly(
                    mask, np.round((poly - (u0, v0)) * 16).astype(np.int32), 255, cv2.LINE_8, 4
                )
            cv2.copyTo(warped, mask, roi)
        if self._tag_apart:
            self._draw_tag(img, R, c)
        if puck_visible:
            self._draw_puck(img, R, c, puck_xy_m)
        if self._noise:
            pos, neg = self._noise[int(self.rng.integers(len(self._noise)))]
            dy, dx = self.rng.integers(0, self._pad, 2)
            cv2.add(img, pos[dy : dy + self.h, dx : dx + self.w], dst=img)
            cv2.subtract(img, neg[dy : dy + self.h, dx : dx + self.w], dst=img)
        return img

    def _draw_puck(self, img: np.ndarray, R: np.ndarray, c: np.ndarray, puck_xy_m) -> None:
        h = self.rim_m
        p_rim = c + R @ np.array([puck_xy_m[0], puck_xy_m[1], h])
        p_floor = c + R @ np.array([puck_xy_m[0], puck_xy_m[1], 0.0])
        depth = float(self.R_base_cam[:, 2] @ (p_rim - self.cam_pos))
        r_px = self.puck_r_m * self.cfg.camera.fx / depth
        S = 16  # cv2 shift=4: 1/16 px precision

        def circle(center, radius, value):
            cu, cv_ = np.round(np.asarray(center) * S).astype(int)
            cv2.circle(img, (int(cu), int(cv_)), int(round(radius * S)), int(value), -1, cv2.LINE_AA, 4)

        # soft contact shadow, offset away from the lamp
        circle(self.project(p_floor + np.array([0.004, -0.004, 0.0])), r_px * 1.02, 95)
        uv = self.project(p_rim)
        circle(uv, r_px, 48)  # dark ring
        circle(uv, r_px * 0.76, 200)  # the Delrin ball (38 mm of 50 mm)
        circle(uv + (-0.18 * r_px, -0.18 * r_px), r_px * 0.42, 228)  # its lit cap
        circle(uv + (-0.25 * r_px, -0.25 * r_px), r_px * 0.15, 245)


_CACHE: dict[int, Renderer] = {}


def render(truth_like, cfg: Config) -> np.ndarray:
    """Render a frame for any object with ``plate_rpy_rad`` and ``puck_xy_m`` (a Renderer is cached per cfg)."""
    r = _CACHE.get(id(cfg))
    if r is None or r.cfg is not cfg:
        r = _CACHE[id(cfg)] = Renderer(cfg)
    xyz = getattr(truth_like, "plate_xyz_m", None)
    if xyz is None and getattr(truth_like, "plate_z_m", None) is not None:
        xyz = (0.0, 0.0, float(truth_like.plate_z_m))
    return r.render(truth_like.plate_rpy_rad, truth_like.puck_xy_m, xyz)


def _paste_tag(
    tex: np.ndarray, tag_id: int, edge_m: float, centre_px: np.ndarray, px_per_m: float, white: float
) -> None:
    """Draw tag ``tag_id`` (black edge ``edge_m``, with its white border) centred at ``centre_px`` into ``tex``.

    Grey levels 25 (black) to ``white``: printed tags are matte and strongly contrasting.
    The tag image has 10 cells across (8 of black edge plus the quiet zone), scaled to the exact physical size.
    """
    cells_px = max(2, int(round(edge_m / 8 * px_per_m)))
    timg = tag_image(tag_id, cells_px).astype(np.float32)
    timg = 25.0 + timg * (white - 25.0) / 255.0
    size_px = edge_m * 10 / 8 * px_per_m
    A = np.array(
        [
            [size_px / timg.shape[1], 0, centre_px[0] - size_px / 2],
            [0, size_px / timg.shape[0], centre_px[1] - size_px / 2],
        ]
    )
    th, tw = tex.shape
    cv2.warpAffine(timg, A, (tw, th), dst=tex, flags=cv2.INTER_AREA, borderMode=cv2.BORDER_TRANSPARENT)
