"""Camera intrinsics: an OpenCV calibration file, or the pinhole numbers in ``CameraConfig``.

The file is what ``cv2.calibrateCamera`` users save with ``cv2.FileStorage``
(YAML, JSON or XML): ``camera_matrix`` (3×3) and ``distortion_coefficients``
(or ``dist_coeffs``; 4, 5, 8, 12 or 14 values), optionally ``image_width`` and
``image_height``. The ROS camera_calibration layout (``camera_matrix:
{rows, cols, data}``) is read too. Anything missing or malformed is a
``CalibrationError`` naming the file and the problem.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.config import CameraConfig


class CalibrationError(ValueError):
    """The calibration file is missing or does not hold usable intrinsics."""


@dataclass(frozen=True)
class Intrinsics:
    K: np.ndarray  # (3, 3)
    dist: np.ndarray  # (n,) OpenCV distortion coefficients (zeros: none)
    width: int
    height: int
    source: str  # the file, or "config"


_DIST_NAMES = ("distortion_coefficients", "dist_coeffs", "distortion_coeffs", "D")
_DIST_LENGTHS = (4, 5, 8, 12, 14)


def _read_matrix(fs, name: str, path: str) -> np.ndarray | None:
    node = fs.getNode(name)
    if node.empty() or node.isNone():
        return None
    if node.isMap() and not node.getNode("data").empty():  # ROS layout
        data = node.getNode("data")
        vals = [data.at(i).real() for i in range(data.size())]
        rows = int(node.getNode("rows").real()) if not node.getNode("rows").empty() else len(vals)
        try:
            return np.array(vals, float).reshape(rows, -1)
        except ValueError:
            raise CalibrationError(f"{path}: `{name}` has {len(vals)} values, not {rows} rows") from None
    if node.isSeq():
        return np.array([node.at(i).real() for i in range(node.size())], float)
    m = node.mat()
    if m is None:
        raise CalibrationError(f"{path}: `{name}` is not a matrix")
    return np.asarray(m, float)


def load_calibration(path: str | Path, expect_size: tuple[int, int] | None = None) -> Intrinsics:
    """Read and check a calibration file; ``expect_size`` = (width, height) the camera will deliver."""
    import cv2

    path = str(path)
    if not Path(path).is_file():
        raise CalibrationError(f"camera calibration file not found: {path}")
    try:
        fs = cv2.FileStorage(path, cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as e:  # the binding wraps parse errors in SystemError
        cause = e.__cause__ if isinstance(e, SystemError) and e.__cause__ is not None else e
        detail = str(cause).strip().splitlines()[-1] if str(cause).strip() else type(cause).__name__
        raise CalibrationError(
            f"{path}: not a valid OpenCV FileStorage file (YAML/JSON/XML): {detail}"
        ) from None
    if not fs.isOpened():
        raise CalibrationError(f"{path}: cannot be read as an OpenCV FileStorage file (YAML/JSON/XML)")
    try:
        K = _read_matrix(fs, "camera_matrix", path)
        if K is None:
            raise CalibrationError(f"{path}: no `camera_matrix`")
        if K.size != 9:
            raise CalibrationError(f"{path}: `camera_matrix` must be 3x3, got {K.size} values")
        K = K.reshape(3, 3)
        if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1) > 1e-9:
            raise CalibrationError(
                f"{path}: `camera_matrix` needs fx, fy > 0 and a last row 0 0 1, got {K.tolist()}"
            )
        if abs(K[1, 0]) > 1e-9 or abs(K[2, 0]) > 1e-9 or abs(K[2, 1]) > 1e-9:
            raise CalibrationError(f"{path}: `camera_matrix` is not upper triangular: {K.tolist()}")
        dist = None
        for name in _DIST_NAMES:
            dist = _read_matrix(fs, name, path)
            if dist is not None:
                break
        if dist is None:
            raise CalibrationError(f"{path}: no `distortion_coefficients` (or `dist_coeffs`)")
        dist = dist.ravel()
        if dist.size not in _DIST_LENGTHS or not np.all(np.isfinite(dist)):
            raise CalibrationError(
                f"{path}: distortion coefficients must be {', '.join(map(str, _DIST_LENGTHS))} finite values, got {dist.size}"
            )
        w = fs.getNode("image_width")
        h = fs.getNode("image_height")
        width = int(w.real()) if not w.empty() else 0
        height = int(h.real()) if not h.empty() else 0
    finally:
        fs.release()
    if expect_size is not None and width and height and (width, height) != tuple(expect_size):
        raise CalibrationError(
            f"{path}: calibrated at {width}x{height} but the camera is configured for "
            f"{expect_size[0]}x{expect_size[1]} (intrinsics depend on the resolution)"
        )
    return Intrinsics(K, dist, width, height, path)


def intrinsics(cam: CameraConfig, base_dir: Path | None = None) -> Intrinsics:
    """From ``cam.calibration_file`` when set (relative paths from ``base_dir``), else fx, fy, cx, cy."""
    if cam.calibration_file:
        p = Path(cam.calibration_file)
        if not p.is_absolute() and base_dir is not None:
            p = base_dir / p
        return load_calibration(p, (cam.width, cam.height))
    K = np.array([[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]])
    return Intrinsics(K, np.zeros(5), cam.width, cam.height, "config")


def save_calibration(path: str | Path, K: np.ndarray, dist: np.ndarray, size: tuple[int, int]) -> None:
    """Write a file ``load_calibration`` reads (as ``cv2.calibrateCamera`` users do)."""
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    try:
        fs.write("image_width", int(size[0]))
        fs.write("image_height", int(size[1]))
        fs.write("camera_matrix", np.asarray(K, float))
        fs.write("distortion_coefficients", np.asarray(dist, float).reshape(1, -1))
    finally:
        fs.release()


class RectifiedView:
    """One frame seen through an ideal pinhole camera with matrix K: crops are undistorted on demand.

    Only the regions the trackers look at are remapped (a whole 1280×720 remap costs
    about as much as the rest of the pipeline); without distortion crops are plain views.
    """

    def __init__(self, gray: np.ndarray, maps: tuple[np.ndarray, np.ndarray] | None):
        self.gray = gray
        self.maps = maps
        self.shape = gray.shape
        self._full: np.ndarray | None = None

    def crop(self, u0: int, v0: int, u1: int, v1: int) -> np.ndarray:
        if self.maps is None:
            return self.gray[v0:v1, u0:u1]
        if self._full is not None:
            return self._full[v0:v1, u0:u1]
        import cv2

        m1, m2 = self.maps
        return cv2.remap(self.gray, m1[v0:v1, u0:u1], m2[v0:v1, u0:u1], cv2.INTER_LINEAR)

    def full(self) -> np.ndarray:
        if self.maps is None:
            return self.gray
        if self._full is None:
            import cv2

            self._full = cv2.remap(self.gray, *self.maps, cv2.INTER_LINEAR)
        return self._full


class Rectifier:
    """Undistortion maps for the calibrated lens (none when the distortion is zero)."""

    def __init__(self, K: np.ndarray, dist: np.ndarray | None, size: tuple[int, int]):
        self.K = np.asarray(K, float)
        self.maps = None
        if dist is not None and np.any(dist):
            import cv2

            self.maps = cv2.initUndistortRectifyMap(
                self.K, np.asarray(dist, float), None, self.K, size, cv2.CV_16SC2
            )
        self.size = size

    def view(self, gray: np.ndarray) -> RectifiedView:
        if self.maps is not None and gray.shape != (self.size[1], self.size[0]):
            raise ValueError(
                f"frame is {gray.shape[1]}x{gray.shape[0]}, the calibration is for {self.size[0]}x{self.size[1]}"
            )
        return RectifiedView(gray, self.maps)
