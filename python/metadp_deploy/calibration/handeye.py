"""Hand-eye solve: several OpenCV methods, an agreement check, and a joint reprojection refinement.

Frames: ``base`` (robot base), ``hand`` (the frame whose pose the robot reports, the TCP; the flange
when the TCP offset is zero), ``cam`` (OpenCV camera), ``board`` (ChArUco board frame).

- **eye-to-hand**: the camera is fixed, the board rides on the hand. Unknowns: ``T_base_cam`` (the
  result) and ``T_hand_board`` (the board mount, solved for free).
- **eye-in-hand**: the camera rides on the hand, the board is fixed. Unknowns: ``T_hand_cam`` (the
  result) and ``T_base_board``.

Each view contributes ``T_base_hand`` (robot forward kinematics) and ``T_cam_board`` (PnP). OpenCV's
``calibrateHandEye`` solves eye-to-hand when it is given the *inverse* FK in its ``gripper2base`` slot
(its output is then ``T_base_cam``); ``calibrateRobotWorldHandEye`` (SHAH, LI) also returns the board
mount directly.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.calibration.board import _cv2
from metadp_deploy.calibration.detection import Detection, reprojection_residuals
from metadp_deploy.calibration.geometry import (
    Mat4,
    average_transforms,
    invert,
    make_transform,
    matrix_to_rotvec,
    rotvec_to_matrix,
    transform_error,
)

logger = logging.getLogger(__name__)

Mode = Literal["eye-to-hand", "eye-in-hand"]
MODES: tuple[Mode, ...] = ("eye-to-hand", "eye-in-hand")

#: Hand-eye methods (``cv2.calibrateHandEye``) and robot-world methods (``cv2.calibrateRobotWorldHandEye``).
HAND_EYE_METHODS = ("TSAI", "PARK", "HORAUD", "ANDREFF", "DANIILIDIS")
ROBOT_WORLD_METHODS = ("SHAH", "LI")
ALL_METHODS = HAND_EYE_METHODS + ROBOT_WORLD_METHODS
#: Methods whose agreement is required by default (the most accurate ones in our twin study).
DEFAULT_AGREEMENT_METHODS = ("PARK", "DANIILIDIS", "SHAH", "LI")


class CalibrationError(RuntimeError):
    """The calibration cannot produce a trustworthy result; the message says why and what to do."""


class DegeneratePoseSetError(CalibrationError):
    """The views do not rotate the hand enough about every axis."""


class MethodDisagreementError(CalibrationError):
    """The hand-eye methods disagree by more than the threshold."""


@dataclasses.dataclass(frozen=True)
class View:
    """One accepted calibration view.

    Attributes:
        T_base_hand: ``(4, 4)`` hand pose in the base frame (robot FK), metres.
        T_cam_board: ``(4, 4)`` board pose in the camera frame (PnP), metres.
        detection: the detected corners (for reprojection residuals).
    """

    T_base_hand: Mat4
    T_cam_board: Mat4
    detection: Detection


@dataclasses.dataclass(frozen=True)
class MethodResult:
    """One method's answer.

    Attributes:
        T_camera: ``T_base_cam`` (eye-to-hand) or ``T_hand_cam`` (eye-in-hand).
        T_target: ``T_hand_board`` (eye-to-hand) or ``T_base_board`` (eye-in-hand).
        rms_px: reprojection RMS of all corners through the kinematic chain, pixels.
    """

    T_camera: Mat4
    T_target: Mat4
    rms_px: float


@dataclasses.dataclass(frozen=True)
class HandEyeSolution:
    """The result of :func:`solve_hand_eye`.

    Attributes:
        mode: eye-to-hand or eye-in-hand.
        method: name of the method whose answer is ``T_camera`` (``"<METHOD>+refine"`` when refined).
        T_camera: camera pose (see :class:`MethodResult`).
        T_target: board pose (see :class:`MethodResult`).
        per_method: every method's answer.
        view_rms_px: ``(n_views,)`` reprojection RMS per view through the chain, pixels.
        spread_translation_m: largest distance of an agreeing method's camera position from the median one.
        spread_rotation_rad: largest rotation of an agreeing method's camera orientation from the most
            central method's.
        inliers: the agreement methods within the thresholds of the consensus.
        rotation_range_deg: ``(3,)`` range of the hand's rotation about its x, y, z axes across views.
    """

    mode: Mode
    method: str
    T_camera: Mat4
    T_target: Mat4
    per_method: dict[str, MethodResult]
    view_rms_px: NDArray[np.float64]
    spread_translation_m: float
    spread_rotation_rad: float
    rotation_range_deg: NDArray[np.float64]
    inliers: tuple[str, ...] = ()


def rotation_ranges_deg(T_base_hand: Sequence[Mat4]) -> NDArray[np.float64]:
    """Range (max - min) of the hand's rotation about its own x, y, z axes across poses, ``(3,)`` degrees.

    Each pose's rotation relative to the mean orientation is written as an axis-angle vector in the mean
    hand frame; the range is taken per component.
    """
    mean = average_transforms(list(T_base_hand))[:3, :3]
    rv = np.array([matrix_to_rotvec(mean.T @ np.asarray(T)[:3, :3]) for T in T_base_hand])
    return np.asarray(np.degrees(rv.max(axis=0) - rv.min(axis=0)), dtype=np.float64)


def check_pose_diversity(T_base_hand: Sequence[Mat4], *, min_range_deg: float = 30.0) -> NDArray[np.float64]:
    """Require the hand to rotate by at least ``min_range_deg`` (total range) about each of its axes.

    Returns the ranges ``(3,)`` degrees. Raises :class:`DegeneratePoseSetError` naming the axes that fall
    short.
    """
    ranges = rotation_ranges_deg(T_base_hand)
    short = [f"{axis} {r:.1f} deg" for axis, r in zip("xyz", ranges, strict=True) if r < min_range_deg]
    if short:
        raise DegeneratePoseSetError(
            f"degenerate pose set: the hand's rotation range about {', '.join(short)} is below "
            f"{min_range_deg:g} deg; small rotations make the hand-eye translation unobservable "
            f"(errors of several mm). Spread the orientations by at least ±{min_range_deg / 2:g} deg "
            "about every axis."
        )
    return ranges


def _split(Ts: Sequence[Mat4]) -> tuple[list[Any], list[Any]]:
    return [np.asarray(T[:3, :3], dtype=np.float64) for T in Ts], [
        np.asarray(T[:3, 3], dtype=np.float64).reshape(3, 1) for T in Ts
    ]


def _target_from_camera(views: Sequence[View], T_camera: Mat4, mode: Mode) -> Mat4:
    if mode == "eye-to-hand":
        ests = [invert(v.T_base_hand) @ T_camera @ v.T_cam_board for v in views]
    else:
        ests = [v.T_base_hand @ T_camera @ v.T_cam_board for v in views]
    return average_transforms(ests)


def predicted_board_in_camera(T_base_hand: Mat4, T_camera: Mat4, T_target: Mat4, mode: Mode) -> Mat4:
    """``T_cam_board`` predicted from the robot pose and a calibration (no image needed)."""
    if mode == "eye-to-hand":
        return invert(T_camera) @ T_base_hand @ T_target
    return invert(T_camera) @ invert(T_base_hand) @ T_target


def chain_residuals(
    views: Sequence[View], T_camera: Mat4, T_target: Mat4, mode: Mode, K: Any, dist: Any
) -> list[NDArray[np.float64]]:
    """Per-view ``(n_i, 2)`` pixel residuals of the corners predicted through robot + calibration."""
    out = []
    for v in views:
        T = predicted_board_in_camera(v.T_base_hand, T_camera, T_target, mode)
        out.append(reprojection_residuals(T, v.detection.object_points, v.detection.image_points, K, dist))
    return out


def _rms_all(res: list[NDArray[np.float64]]) -> float:
    stacked = np.concatenate(res, axis=0)
    return float(np.sqrt(np.mean(np.sum(stacked * stacked, axis=1))))


def _solve_method(views: Sequence[View], mode: Mode, method: str) -> tuple[Mat4, Mat4]:
    cv2 = _cv2()
    T_hand = [v.T_base_hand for v in views]
    T_pnp = [v.T_cam_board for v in views]
    if method in HAND_EYE_METHODS:
        robot = [invert(T) for T in T_hand] if mode == "eye-to-hand" else T_hand
        Rg, tg = _split(robot)
        Rt, tt = _split(T_pnp)
        R, t = cv2.calibrateHandEye(Rg, tg, Rt, tt, method=getattr(cv2, f"CALIB_HAND_EYE_{method}"))
        T_camera = make_transform(R, np.asarray(t).reshape(3))
        return T_camera, _target_from_camera(views, T_camera, mode)
    if method in ROBOT_WORLD_METHODS:
        robot = T_hand if mode == "eye-to-hand" else [invert(T) for T in T_hand]
        Rw, tw = _split(T_pnp)
        Rb, tb = _split(robot)
        flag = getattr(cv2, f"CALIB_ROBOT_WORLD_HAND_EYE_{method}")
        R_bw, t_bw, R_gc, t_gc = cv2.calibrateRobotWorldHandEye(Rw, tw, Rb, tb, method=flag)
        T_gripper2cam = make_transform(R_gc, np.asarray(t_gc).reshape(3))
        T_base2world = make_transform(R_bw, np.asarray(t_bw).reshape(3))
        # eye-to-hand: gripper2cam = T_cam_base, base2world = T_board_hand.
        # eye-in-hand: gripper2cam = T_cam_hand, base2world = T_board_base.
        return invert(T_gripper2cam), invert(T_base2world)
    raise ValueError(f"method: expected one of {list(ALL_METHODS)}, got {method!r}")


def _perturb(T: Mat4, d: NDArray[np.float64]) -> Mat4:
    return make_transform(rotvec_to_matrix(d[:3]), d[3:]) @ T


def refine_reprojection(
    views: Sequence[View],
    T_camera: Mat4,
    T_target: Mat4,
    mode: Mode,
    K: Any,
    dist: Any,
    *,
    iterations: int = 15,
) -> tuple[Mat4, Mat4, float]:
    """Jointly refine camera and board poses by Levenberg-Marquardt on the corner reprojection error.

    Residuals are the pixel errors of all corners of all views predicted through the robot poses; the
    12 unknowns are left-multiplied twists of ``T_camera`` and ``T_target``. Returns the refined
    ``(T_camera, T_target, rms_px)``.
    """
    x = np.zeros(12)
    base_c, base_t = np.asarray(T_camera), np.asarray(T_target)

    def residual(p: NDArray[np.float64]) -> NDArray[np.float64]:
        res = chain_residuals(views, _perturb(base_c, p[:6]), _perturb(base_t, p[6:]), mode, K, dist)
        return np.concatenate(res, axis=0).reshape(-1)

    r = residual(x)
    cost = float(r @ r)
    lam = 1e-3
    steps = np.array([1e-6] * 3 + [1e-6] * 3 + [1e-6] * 3 + [1e-6] * 3)
    for _ in range(iterations):
        J = np.empty((r.size, 12))
        for k in range(12):
            dx = np.zeros(12)
            dx[k] = steps[k]
            J[:, k] = (residual(x + dx) - r) / steps[k]
        JTJ = J.T @ J
        g = J.T @ r
        improved = False
        for _try in range(8):
            delta = -np.linalg.solve(JTJ + lam * np.diag(np.diag(JTJ) + 1e-12), g)
            r_new = residual(x + delta)
            c_new = float(r_new @ r_new)
            if c_new < cost:
                x, r, lam = x + delta, r_new, max(lam / 3.0, 1e-9)
                improved = cost - c_new > 1e-12 * cost
                cost = c_new
                break
            lam *= 4.0
        if not improved:
            break
    n_pts = r.size // 2
    return _perturb(base_c, x[:6]), _perturb(base_t, x[6:]), math.sqrt(cost / max(n_pts, 1))


def solve_hand_eye(
    views: Sequence[View],
    mode: Mode,
    K: Any,
    dist: Any,
    *,
    methods: Sequence[str] = ALL_METHODS,
    agreement_methods: Sequence[str] = DEFAULT_AGREEMENT_METHODS,
    max_spread_mm: float = 2.0,
    max_spread_deg: float = 0.2,
    min_agreeing: int = 3,
    min_views: int = 10,
    min_rotation_range_deg: float = 30.0,
    refine: bool = True,
) -> HandEyeSolution:
    """Solve the hand-eye problem with several methods, check they agree and pick the best answer.

    The agreement methods' camera positions are compared with their median: at least ``min_agreeing``
    of them must lie within ``max_spread_mm`` / ``max_spread_deg`` of the consensus (the others are
    reported and ignored). The answer is the agreeing method with the lowest chain reprojection RMS, then
    (``refine``) refined jointly on the reprojection error; the refined answer is kept only if it lowers
    the RMS.

    Raises:
        ValueError: unknown mode or method.
        CalibrationError: fewer than ``min_views`` views.
        DegeneratePoseSetError: not enough rotation about some hand axis.
        MethodDisagreementError: the agreement methods' camera poses differ by more than the thresholds.
    """
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {list(MODES)}, got {mode!r}")
    unknown = [m for m in (*methods, *agreement_methods) if m not in ALL_METHODS]
    if unknown:
        raise ValueError(f"methods: unknown {unknown}; expected a subset of {list(ALL_METHODS)}")
    if len(views) < max(3, min_views):
        raise CalibrationError(
            f"too few valid views: {len(views)} < {max(3, min_views)}; capture more poses with the "
            "board in view"
        )
    ranges = check_pose_diversity([v.T_base_hand for v in views], min_range_deg=min_rotation_range_deg)
    per_method: dict[str, MethodResult] = {}
    for m in dict.fromkeys([*methods, *agreement_methods]):
        try:
            T_cam, T_tgt = _solve_method(views, mode, m)
        except Exception as exc:  # an OpenCV failure of one method must not hide the others
            logger.warning("hand-eye method %s failed: %s", m, exc)
            continue
        rms = _rms_all(chain_residuals(views, T_cam, T_tgt, mode, K, dist))
        per_method[m] = MethodResult(T_camera=T_cam, T_target=T_tgt, rms_px=rms)
    agree = [m for m in agreement_methods if m in per_method]
    if len(agree) < 2:
        raise CalibrationError(f"fewer than two agreement methods produced a result: {agree}")
    positions = np.stack([per_method[m].T_camera[:3, 3] for m in agree])
    centre = np.median(positions, axis=0)
    ref = min(agree, key=lambda m: float(np.linalg.norm(per_method[m].T_camera[:3, 3] - centre)))
    dist_t = {m: float(np.linalg.norm(per_method[m].T_camera[:3, 3] - centre)) for m in agree}
    dist_r = {m: transform_error(per_method[m].T_camera, per_method[ref].T_camera)[1] for m in agree}
    inliers = [
        m for m in agree if dist_t[m] * 1e3 <= max_spread_mm and math.degrees(dist_r[m]) <= max_spread_deg
    ]
    logger.info(
        "hand-eye methods: %s",
        ", ".join(f"{m} rms {per_method[m].rms_px:.3f} px" for m in per_method),
    )
    need = min(min_agreeing, len(agree))
    if len(inliers) < need:
        detail = "; ".join(f"{m}: {dist_t[m] * 1e3:.2f} mm, {math.degrees(dist_r[m]):.3f} deg" for m in agree)
        raise MethodDisagreementError(
            f"hand-eye methods disagree: only {len(inliers)} of {len(agree)} agree within "
            f"{max_spread_mm:g} mm / "
            f"{max_spread_deg:g} deg of the consensus (need {need}; {detail}); check the board size, the "
            "intrinsics and that the robot was at rest at every capture"
        )
    spread_t = max(dist_t[m] for m in inliers)
    spread_r = max(dist_r[m] for m in inliers)
    outliers = [m for m in agree if m not in inliers]
    if outliers:
        logger.warning(
            "hand-eye methods %s deviate from the consensus by more than %g mm / %g deg (ignored)",
            outliers,
            max_spread_mm,
            max_spread_deg,
        )
    best_name = min(inliers, key=lambda m: per_method[m].rms_px)
    best = per_method[best_name]
    method, T_camera, T_target, rms = best_name, best.T_camera, best.T_target, best.rms_px
    if refine:
        T_c2, T_t2, rms2 = refine_reprojection(views, T_camera, T_target, mode, K, dist)
        if rms2 < rms:
            method, T_camera, T_target, rms = f"{best_name}+refine", T_c2, T_t2, rms2
    per_view = np.array(
        [
            float(np.sqrt(np.mean(np.sum(r * r, axis=1))))
            for r in chain_residuals(views, T_camera, T_target, mode, K, dist)
        ]
    )
    return HandEyeSolution(
        mode=mode,
        method=method,
        T_camera=T_camera,
        T_target=T_target,
        per_method=per_method,
        view_rms_px=per_view,
        spread_translation_m=spread_t,
        spread_rotation_rad=spread_r,
        rotation_range_deg=ranges,
        inliers=tuple(inliers),
    )
