"""ChArUco detection and per-view board pose (PnP) with quality gates and an ambiguity check.

OpenCV ≥ 4.14 is required: older ``CharucoDetector`` releases return corners shifted by about
+0.4..0.5 px (opencv#25539), which costs ~0.5-0.8 mm of depth at 0.7 m.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.calibration.board import BoardSpec, _cv2, make_cv_board
from metadp_deploy.calibration.geometry import Mat4, make_transform, rotation_angle

MIN_OPENCV = (4, 14)


class OpenCVVersionError(RuntimeError):
    """The installed OpenCV has the ChArUco corner bias (older than 4.14)."""


def check_opencv_version(version: str | None = None) -> None:
    """Raise :class:`OpenCVVersionError` if ``version`` (default: the installed cv2) is older than 4.14."""
    text = version if version is not None else str(_cv2().__version__)
    parts = []
    for piece in text.split(".")[:2]:
        digits = "".join(ch for ch in piece if ch.isdigit())
        parts.append(int(digits) if digits else 0)
    if tuple(parts) < MIN_OPENCV:
        raise OpenCVVersionError(
            f"OpenCV {text} shifts ChArUco corners by ~0.5 px (opencv#25539); install "
            "opencv-python-headless>=4.14"
        )


@dataclasses.dataclass(frozen=True)
class Detection:
    """The ChArUco corners found in one image.

    Attributes:
        ids: ``(n,)`` int32 ChArUco corner ids.
        image_points: ``(n, 2)`` float64 pixel coordinates (OpenCV: x right, y down, pixel centres at
            integers).
        object_points: ``(n, 3)`` float64 corner positions in the board frame, metres.
        n_markers: ArUco markers found.
    """

    ids: NDArray[np.int32]
    image_points: NDArray[np.float64]
    object_points: NDArray[np.float64]
    n_markers: int

    @property
    def n_corners(self) -> int:
        """Number of ChArUco corners found."""
        return int(self.ids.shape[0])


class BoardDetector:
    """Finds a ChArUco board in images (keeps the OpenCV detector between calls)."""

    def __init__(self, spec: BoardSpec) -> None:
        cv2 = _cv2()
        check_opencv_version()
        self.spec = spec
        self.board = make_cv_board(spec)
        self._detector = cv2.aruco.CharucoDetector(self.board)

    def detect(self, image: NDArray[Any]) -> Detection | None:
        """Detect the board in an ``(H, W)`` grey or ``(H, W, 3)`` RGB uint8 image.

        Returns None when no ChArUco corner is found.
        """
        cv2 = _cv2()
        img = np.asarray(image)
        if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)):
            raise ValueError(f"image: expected (H, W) or (H, W, 3) uint8, got {img.shape} {img.dtype}")
        gray = img if img.ndim == 2 else cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2GRAY)
        corners, ids, _marker_corners, marker_ids = self._detector.detectBoard(gray)
        if ids is None or corners is None or len(ids) == 0:
            return None
        obj, imgp = self.board.matchImagePoints(corners, ids)
        return Detection(
            ids=np.asarray(ids, dtype=np.int32).reshape(-1),
            image_points=np.asarray(imgp, dtype=np.float64).reshape(-1, 2),
            object_points=np.asarray(obj, dtype=np.float64).reshape(-1, 3),
            n_markers=0 if marker_ids is None else len(marker_ids),
        )


@dataclasses.dataclass(frozen=True)
class PnPGate:
    """Acceptance thresholds for one view.

    Attributes:
        min_corners: fewest ChArUco corners.
        max_rms_px: largest reprojection RMS, pixels.
        max_tilt_deg: largest angle between the viewing ray and the board normal, degrees.
        min_ambiguity_ratio: the second IPPE solution must explain the corners at least this many times
            worse (RMS ratio) than the best one, else the view is ambiguous (planar flip).
    """

    min_corners: int = 12
    max_rms_px: float = 1.0
    max_tilt_deg: float = 60.0
    min_ambiguity_ratio: float = 2.5

    def __post_init__(self) -> None:
        if self.min_corners < 4:
            raise ValueError(f"min_corners: need at least 4, got {self.min_corners}")
        if not self.max_rms_px > 0.0:
            raise ValueError(f"max_rms_px: expected > 0, got {self.max_rms_px}")
        if not 0.0 < self.max_tilt_deg < 90.0:
            raise ValueError(f"max_tilt_deg: expected (0, 90), got {self.max_tilt_deg}")
        if not self.min_ambiguity_ratio >= 1.0:
            raise ValueError(f"min_ambiguity_ratio: expected >= 1, got {self.min_ambiguity_ratio}")


@dataclasses.dataclass(frozen=True)
class BoardPose:
    """The board's pose in one view.

    Attributes:
        T_cam_board: ``(4, 4)`` board frame in the camera (OpenCV) frame, metres.
        rms_px: reprojection RMS of the corners, pixels.
        n_corners: corners used.
        tilt_deg: angle between the viewing ray to the board centre and the board normal, degrees.
        ambiguity_ratio: RMS of the second-best planar solution divided by the best one's.
    """

    T_cam_board: Mat4
    rms_px: float
    n_corners: int
    tilt_deg: float
    ambiguity_ratio: float


class ViewRejected(ValueError):
    """A view failed a gate; ``reason`` says which and by how much."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def _check_intrinsics(K: NDArray[np.float64], dist: NDArray[np.float64]) -> tuple[Any, Any]:
    Km = np.asarray(K, dtype=np.float64)
    if Km.shape != (3, 3) or not np.all(np.isfinite(Km)) or Km[0, 0] <= 0 or Km[1, 1] <= 0:
        raise ValueError(f"K: expected a finite 3x3 camera matrix with fx, fy > 0, got {Km.tolist()}")
    d = np.asarray(dist, dtype=np.float64).reshape(-1)
    if d.size not in (0, 4, 5, 8, 12, 14) or not np.all(np.isfinite(d)):
        raise ValueError(f"dist: expected 0, 4, 5, 8, 12 or 14 finite coefficients, got {d.tolist()}")
    return Km, d if d.size else np.zeros(5)


def reprojection_residuals(
    T_cam_board: Mat4,
    object_points: NDArray[np.float64],
    image_points: NDArray[np.float64],
    K: Any,
    dist: Any,
) -> NDArray[np.float64]:
    """Per-corner pixel residual vectors ``(n, 2)`` of the board pose ``T_cam_board``."""
    cv2 = _cv2()
    rvec, _ = cv2.Rodrigues(np.asarray(T_cam_board[:3, :3], dtype=np.float64))
    proj, _ = cv2.projectPoints(
        object_points.reshape(-1, 1, 3), rvec, T_cam_board[:3, 3].reshape(3, 1), K, dist
    )
    return np.asarray(proj.reshape(-1, 2) - image_points, dtype=np.float64)


def _rms(res: NDArray[np.float64]) -> float:
    return float(np.sqrt(np.mean(np.sum(res * res, axis=1))))


def estimate_board_pose(
    detection: Detection,
    K: NDArray[np.float64],
    dist: NDArray[np.float64],
    spec: BoardSpec,
    gate: PnPGate | None = None,
) -> BoardPose:
    """PnP for one detection: IPPE (both planar solutions, for the ambiguity check), then LM refinement.

    Raises:
        ViewRejected: too few corners, ambiguous (planar flip possible), too oblique or a high RMS.
        ValueError: malformed intrinsics.
    """
    cv2 = _cv2()
    g = gate or PnPGate()
    Km, d = _check_intrinsics(K, dist)
    n = detection.n_corners
    if n < g.min_corners:
        raise ViewRejected(f"too few corners: {n} < {g.min_corners}")
    obj = detection.object_points.reshape(-1, 1, 3)
    img = detection.image_points.reshape(-1, 1, 2)
    _, rvecs, tvecs, _errs = cv2.solvePnPGeneric(obj, img, Km, d, flags=cv2.SOLVEPNP_IPPE)
    candidates = []
    for rv, tv in zip(rvecs, tvecs, strict=True):
        rv2, tv2 = cv2.solvePnPRefineLM(obj, img, Km, d, rv.copy(), tv.copy())
        R, _ = cv2.Rodrigues(rv2)
        T = make_transform(R, tv2.reshape(3))
        if T[2, 3] <= 0.0:
            continue  # behind the camera
        res = reprojection_residuals(T, detection.object_points, detection.image_points, Km, d)
        candidates.append((_rms(res), T))
    if not candidates:
        raise ViewRejected("no PnP solution in front of the camera")
    candidates.sort(key=lambda c: c[0])
    rms, T = candidates[0]
    # The second planar solution only matters if refinement kept it distinct (a real second minimum).
    distinct = [c for c in candidates[1:] if rotation_angle(c[1][:3, :3].T @ T[:3, :3]) > math.radians(1.0)]
    ratio = distinct[0][0] / max(rms, 1e-9) if distinct else math.inf
    if ratio < g.min_ambiguity_ratio:
        raise ViewRejected(
            f"ambiguous PnP: the planar-flip solution fits {ratio:.2f}x as well (need >= "
            f"{g.min_ambiguity_ratio})"
        )
    if rms > g.max_rms_px:
        raise ViewRejected(f"reprojection RMS {rms:.3f} px > {g.max_rms_px} px")
    centre = T[:3, :3] @ spec.center + T[:3, 3]
    ray = centre / np.linalg.norm(centre)
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(ray @ T[:3, 2])))))
    if tilt > g.max_tilt_deg:
        raise ViewRejected(f"board too oblique: tilt {tilt:.1f} deg > {g.max_tilt_deg} deg")
    return BoardPose(T_cam_board=T, rms_px=rms, n_corners=n, tilt_deg=tilt, ambiguity_ratio=ratio)


def calibrate_intrinsics(
    detections: list[Detection], image_size: tuple[int, int], *, min_views: int = 8
) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """Camera intrinsics from several board views (``cv2.calibrateCamera``; the ChArUco variant is absent).

    Args:
        detections: detections with at least 6 corners each (others are skipped).
        image_size: ``(width, height)`` pixels.
        min_views: fewest usable views.

    Returns:
        ``(K (3, 3), dist (5,), rms_px)``.

    Raises:
        ValueError: fewer than ``min_views`` usable views.
    """
    cv2 = _cv2()
    use = [d for d in detections if d.n_corners >= 6]
    if len(use) < min_views:
        raise ValueError(f"intrinsics: need at least {min_views} views with >= 6 corners, got {len(use)}")
    obj = [d.object_points.astype(np.float32).reshape(-1, 1, 3) for d in use]
    img = [d.image_points.astype(np.float32).reshape(-1, 1, 2) for d in use]
    rms, K, dist, _r, _t = cv2.calibrateCamera(obj, img, image_size, None, None)
    return np.asarray(K, dtype=np.float64), np.asarray(dist, dtype=np.float64).reshape(-1), float(rms)
