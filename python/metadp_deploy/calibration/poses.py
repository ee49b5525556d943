"""Automatic calibration poses: orientation spread of at least ±S about every axis, reachability and
collision checked, and the board predicted to stay in view.

The generator moves a *moving frame* ``M`` rigidly attached to the hand: the board (eye-to-hand) or
the camera (eye-in-hand), with a nominal mount ``T_hand_M`` that only needs to be roughly right (a few
cm). Each candidate rotates ``M`` about a pivot (the board centre as seen at the start pose) by
``Rx(a) Ry(b) Rz(c)`` with ``|a|, |b|, |c| <= S`` expressed in ``M``'s own axes, and shifts it by a
small translation. Because the start view ``T_cam_board`` is measured, the board's pose in every
candidate view is predicted exactly (up to the mount error) and checked: all four outer corners inside
the image, tilt below the PnP gate. The first six candidates are the extremes ±S about x, y and z, so
the accepted set always spans the full range; the others are uniform in the cube.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.calibration.board import BoardSpec
from metadp_deploy.calibration.geometry import (
    Mat4,
    euler_xyz_to_matrix,
    invert,
    make_transform,
    matrix_to_pose,
    matrix_to_rotvec,
    pose_to_matrix,
)
from metadp_deploy.calibration.handeye import MODES, Mode

logger = logging.getLogger(__name__)

#: ``check(q) -> None`` if the configuration ``(dof,)`` is collision-free, else a short reason.
CollisionCheck = Callable[[NDArray[np.float64]], str | None]


class PoseGenerationError(RuntimeError):
    """Not enough reachable, collision-free poses with the board in view."""


@dataclasses.dataclass(frozen=True)
class PoseGenConfig:
    """Pose generator settings.

    Attributes:
        n_poses: poses to produce (at least 6: the ± extremes about each axis are always included).
        spread_deg: S, the half range of the rotation about each axis of the moving frame, degrees.
        translation_m: half range of the pivot shift along each axis of the moving frame, metres.
        max_tilt_deg: largest predicted board tilt (keep below the PnP gate).
        min_tilt_deg: smallest predicted tilt (fronto-parallel views are PnP-ambiguous).
        image_margin_px: visible corners must lie this far inside the image.
        min_visible_fraction: share of the board's inner corners that must be in view.
        path_checks: collision checks along each joint-space segment between consecutive poses.
        max_candidates: candidates tried before giving up.
        seed: random seed.
    """

    n_poses: int = 25
    spread_deg: float = 30.0
    translation_m: float = 0.04
    max_tilt_deg: float = 55.0
    min_tilt_deg: float = 4.0
    image_margin_px: float = 8.0
    min_visible_fraction: float = 0.75
    path_checks: int = 5
    max_candidates: int = 3000
    seed: int = 0

    def __post_init__(self) -> None:
        if not 3 <= self.n_poses <= 500:
            raise ValueError(f"n_poses: expected 3..500, got {self.n_poses}")
        if not 0.0 < self.spread_deg <= 60.0:
            raise ValueError(f"spread_deg: expected (0, 60], got {self.spread_deg}")
        if not 0.0 <= self.translation_m <= 0.3:
            raise ValueError(f"translation_m: expected [0, 0.3] m, got {self.translation_m}")
        if not 0.0 <= self.min_tilt_deg < self.max_tilt_deg < 90.0:
            raise ValueError(
                f"tilt: expected 0 <= min_tilt_deg < max_tilt_deg < 90, got {self.min_tilt_deg}, "
                f"{self.max_tilt_deg}"
            )


@dataclasses.dataclass(frozen=True)
class PosePlan:
    """Generated poses, in visiting order.

    Attributes:
        q: ``(n, dof)`` joint targets, rad.
        T_base_hand: ``(n, 4, 4)`` hand poses.
        T_cam_board: ``(n, 4, 4)`` predicted board poses in the camera.
        angles_deg: ``(n, 3)`` the rotation about the moving frame's x, y, z of each pose, degrees.
        rejected: candidates rejected per reason.
    """

    q: NDArray[np.float64]
    T_base_hand: NDArray[np.float64]
    T_cam_board: NDArray[np.float64]
    angles_deg: NDArray[np.float64]
    rejected: dict[str, int]

    @property
    def spread_deg(self) -> NDArray[np.float64]:
        """``(3, 2)`` min and max rotation about each moving-frame axis, degrees."""
        return np.stack([self.angles_deg.min(axis=0), self.angles_deg.max(axis=0)], axis=1)


def board_view_ok(
    T_cam_board: Mat4,
    spec: BoardSpec,
    K: NDArray[np.float64],
    size: tuple[int, int],
    *,
    margin_px: float,
    min_tilt_deg: float,
    max_tilt_deg: float,
    min_visible_fraction: float = 0.75,
) -> str | None:
    """None if enough of the board's corners project inside the image at an acceptable tilt, else the reason.

    ChArUco corners are identified individually, so a partly visible board still gives a valid view;
    ``min_visible_fraction`` of the inner corners must lie ``margin_px`` inside the image.
    """
    pts = spec.corner_points()
    pc = pts @ T_cam_board[:3, :3].T + T_cam_board[:3, 3]
    if np.any(pc[:, 2] <= 0.05):
        return "board behind camera"
    uv = pc[:, :2] / pc[:, 2:3] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    w, h = size
    inside = (
        (uv[:, 0] >= margin_px)
        & (uv[:, 1] >= margin_px)
        & (uv[:, 0] <= w - 1 - margin_px)
        & (uv[:, 1] <= h - 1 - margin_px)
    )
    if float(inside.mean()) < min_visible_fraction:
        return "board leaves the image"
    centre = T_cam_board[:3, :3] @ spec.center + T_cam_board[:3, 3]
    tilt = math.degrees(
        math.acos(max(-1.0, min(1.0, float(centre @ T_cam_board[:3, 2]) / float(np.linalg.norm(centre)))))
    )
    if tilt > max_tilt_deg:
        return "board too oblique"
    if tilt < min_tilt_deg:
        return "board fronto-parallel"
    return None


def generate_poses(
    kinematics: Any,
    q_start: NDArray[np.float64],
    *,
    mode: Mode,
    T_hand_moving: Mat4,
    T_cam_board_start: Mat4,
    spec: BoardSpec,
    K: NDArray[np.float64],
    image_size: tuple[int, int],
    collision_check: CollisionCheck | None = None,
    config: PoseGenConfig | None = None,
) -> PosePlan:
    """Generate calibration poses around the start configuration.

    Args:
        kinematics: an object with ``forward(q) -> (7,) pose`` and ``solve(pose, q_near) -> q`` that raises
            on an unreachable pose (:class:`metadp_deploy.motion.ArmKinematics`).
        q_start: ``(dof,)`` joints at the start pose, where the board is in view.
        mode: eye-to-hand (moving frame = board) or eye-in-hand (moving frame = camera).
        T_hand_moving: nominal ``T_hand_board`` (eye-to-hand) or ``T_hand_cam`` (eye-in-hand).
        T_cam_board_start: the board pose measured (PnP) at the start pose.
        spec: the board.
        K: ``(3, 3)`` camera intrinsics; image_size: ``(width, height)``.
        collision_check: returns a reason for a configuration in collision (default: none checked).
        config: generator settings.

    Raises:
        PoseGenerationError: fewer than ``config.n_poses`` poses pass, or an extreme of the spread is
            unreachable; the message lists the rejection counts.
    """
    cfg = config or PoseGenConfig()
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {list(MODES)}, got {mode!r}")
    rng = np.random.default_rng(cfg.seed)
    q0 = np.asarray(q_start, dtype=np.float64)
    T_base_hand0 = pose_to_matrix(kinematics.forward(q0))
    T_base_M0 = T_base_hand0 @ T_hand_moving
    T_cb0 = np.asarray(T_cam_board_start, dtype=np.float64)
    # pivot: the board centre in the moving frame at the start pose
    c_cam = T_cb0[:3, :3] @ spec.center + T_cb0[:3, 3]
    pivot = spec.center.copy() if mode == "eye-to-hand" else c_cam
    s = cfg.spread_deg
    extremes = [np.eye(3)[i] * sign * s for i in range(3) for sign in (1.0, -1.0)]
    accepted: list[tuple[NDArray[np.float64], Mat4, Mat4, NDArray[np.float64]]] = []
    rejected: dict[str, int] = {}

    def reject(reason: str) -> None:
        rejected[reason] = rejected.get(reason, 0) + 1

    def try_candidate(angles: NDArray[np.float64], shift: NDArray[np.float64]) -> bool:
        R = euler_xyz_to_matrix(*np.radians(angles))
        T_M0_M = make_transform(R, pivot - R @ pivot + shift)
        T_cb = T_cb0 @ T_M0_M if mode == "eye-to-hand" else invert(T_M0_M) @ T_cb0
        why = board_view_ok(
            T_cb,
            spec,
            K,
            image_size,
            margin_px=cfg.image_margin_px,
            min_tilt_deg=cfg.min_tilt_deg,
            max_tilt_deg=cfg.max_tilt_deg,
            min_visible_fraction=cfg.min_visible_fraction,
        )
        if why:
            reject(why)
            return False
        T_bh = T_base_M0 @ T_M0_M @ invert(T_hand_moving)
        try:
            q = np.asarray(kinematics.solve(matrix_to_pose(T_bh), q0), dtype=np.float64)
        except Exception as exc:  # IKError and friends: unreachable / limits / branch / singular
            reject(f"unreachable ({getattr(exc, 'reason', type(exc).__name__)})")
            return False
        if collision_check is not None:
            why = collision_check(q)
            if why:
                reject(f"collision ({why})")
                return False
        accepted.append((q, T_bh, T_cb, angles))
        return True

    for ext in extremes:
        ok = False
        for attempt in range(60):
            jitter = np.zeros(3) if attempt == 0 else rng.uniform(-0.3 * s, 0.3 * s, 3) * (ext == 0)
            # widen the shift as attempts fail: a far-out extreme may need the pivot moved to be reachable
            shift = (
                np.zeros(3) if attempt == 0 else rng.uniform(-1, 1, 3) * cfg.translation_m * (1 + attempt / 8)
            )
            if try_candidate(ext + jitter, shift):
                ok = True
                break
        if not ok:
            axis = "xyz"[int(np.argmax(np.abs(ext)))]
            raise PoseGenerationError(
                f"cannot reach {ext[np.argmax(np.abs(ext))]:+.0f} deg about the moving frame's {axis} axis "
                f"with the board in view (rejections: {rejected}); start from a pose with more room around it"
            )
    tries = 0
    while len(accepted) < cfg.n_poses and tries < cfg.max_candidates:
        tries += 1
        try_candidate(rng.uniform(-s, s, 3), rng.uniform(-1, 1, 3) * cfg.translation_m)
    if len(accepted) < cfg.n_poses:
        raise PoseGenerationError(
            f"only {len(accepted)} of {cfg.n_poses} poses are reachable, collision-free and keep the "
            "board in view "
            f"after {tries} candidates (rejections: {rejected})"
        )
    order = _order_by_travel(q0, [a[0] for a in accepted])
    if collision_check is not None and cfg.path_checks > 0:
        _check_paths(q0, [accepted[i][0] for i in order], collision_check, cfg.path_checks)
    plan = PosePlan(
        q=np.stack([accepted[i][0] for i in order]),
        T_base_hand=np.stack([accepted[i][1] for i in order]),
        T_cam_board=np.stack([accepted[i][2] for i in order]),
        angles_deg=np.stack([accepted[i][3] for i in order]),
        rejected=rejected,
    )
    logger.info(
        "generated %d poses; rotation spread about x/y/z: %s deg; rejected: %s",
        len(order),
        ", ".join(f"[{lo:+.0f}, {hi:+.0f}]" for lo, hi in plan.spread_deg),
        rejected,
    )
    return plan


def _order_by_travel(q0: NDArray[np.float64], qs: list[NDArray[np.float64]]) -> list[int]:
    """Greedy nearest-neighbour order in joint space (max-norm), starting at ``q0``."""
    left = list(range(len(qs)))
    order: list[int] = []
    cur = q0
    while left:
        j = min(left, key=lambda i: float(np.abs(qs[i] - cur).max()))
        order.append(j)
        left.remove(j)
        cur = qs[j]
    return order


def _check_paths(
    q0: NDArray[np.float64], qs: list[NDArray[np.float64]], check: CollisionCheck, n: int
) -> None:
    prev = q0
    for k, q in enumerate(qs):
        for s in np.linspace(0.0, 1.0, n + 2)[1:-1]:
            why = check(prev + s * (q - prev))
            if why:
                raise PoseGenerationError(f"the joint-space path to pose {k} passes a collision ({why})")
        prev = q


def relative_rotation_deg(T_a: Mat4, T_b: Mat4) -> NDArray[np.float64]:
    """Axis-angle vector (degrees, ``(3,)``) of the rotation from ``T_a`` to ``T_b`` in ``T_a``'s axes."""
    return np.asarray(np.degrees(matrix_to_rotvec(T_a[:3, :3].T @ T_b[:3, :3])), dtype=np.float64)
