"""RGB-D cameras of the twin in the OpenCV convention, rendered with PyBullet's CPU renderer.

Every camera reports OpenCV intrinsics ``K`` (3×3; x right, y down, z forward; the centre of the top-left
pixel is ``(0, 0)``) and its camera-to-world pose ``T_world_cam`` (4×4). A rendered frame carries RGB
uint8, depth as float32 metres and as uint16 millimetres (like a RealSense z16 stream with depth scale
0.001), and the segmentation mask (PyBullet body id per pixel, -1 background).

Conventions measured for PyBullet 3.2.7's TinyRenderer (see the calibration reference): the projection
built from ``K`` needs a pixel offset of ``(0, +1)`` in ``(u, v)`` so that the rendered image matches the
OpenCV projection; depth buffer values ``d`` become metres with ``z = f n / (f - (f - n) d)``.

Two rigs (:func:`make_rig`): ``"paper"`` — one static 640×480 RGB-D camera (the paper's real setup; use
:func:`center_crop` for its 256×256 centre crop) and ``"rlbench"`` — front, left_shoulder,
right_shoulder and wrist at 256×256, the wrist camera moving with the hand.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from metadp_deploy.sim.world import SimWorld, pose_to_matrix

__all__ = [
    "RIG_NAMES",
    "CameraIntrinsics",
    "CameraMount",
    "CameraSpec",
    "RenderedFrame",
    "SimCamera",
    "center_crop",
    "deproject",
    "look_at",
    "make_rig",
]

RIG_NAMES = ("paper", "rlbench")

# The OpenGL camera looks along -z with y up; the OpenCV camera along +z with y down.
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])
# TinyRenderer pixel offset (u0, v0) that makes the render match OpenCV K (measured, calibration reference).
_PIXEL_OFFSET = (0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics (no distortion), pixels.

    Attributes:
        width, height: image size.
        fx, fy: focal lengths.
        cx, cy: principal point (OpenCV: pixel centres at integer coordinates).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1:
            raise ValueError(f"width/height: expected positive pixels, got {self.width}x{self.height}")
        if (
            not all(math.isfinite(v) for v in (self.fx, self.fy, self.cx, self.cy))
            or self.fx <= 0
            or self.fy <= 0
        ):
            raise ValueError(f"fx/fy/cx/cy: expected finite values and positive focal lengths, got {self}")

    @classmethod
    def from_fov(cls, width: int, height: int, fov_y_deg: float) -> CameraIntrinsics:
        """Square pixels with vertical field of view ``fov_y_deg`` and a centred principal point."""
        if not 1.0 < fov_y_deg < 179.0:
            raise ValueError(f"fov_y_deg: expected 1..179 degrees, got {fov_y_deg}")
        f = height / 2 / math.tan(math.radians(fov_y_deg) / 2)
        return cls(width, height, f, f, (width - 1) / 2, (height - 1) / 2)

    @property
    def K(self) -> NDArray[np.float64]:
        """The 3×3 OpenCV camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


#: RealSense D435-like colour intrinsics at 640×480 (the paper's camera; typical values, not a unit's).
D435_640x480 = CameraIntrinsics(640, 480, 615.0, 615.0, 319.5, 239.5)


@dataclasses.dataclass(frozen=True)
class CameraMount:
    """A camera carried by a link: ``T_link_cam`` (4×4, OpenCV camera frame) on link ``link`` of ``body``."""

    body: int
    link: int
    T_link_cam: NDArray[np.float64]


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """One camera.

    Attributes:
        name: camera name (``"front"``, ``"wrist"``, ...).
        intrinsics: pinhole model.
        T_world_cam: camera-to-world pose for a static camera (4×4); ignored when ``mount`` is set.
        mount: link mount for a moving camera.
        near, far: clipping planes, metres (depth outside is invalid, 0).
        depth_noise: standard deviation of depth noise at 1 m, metres (grows with z²; 0 for none).
        dropout: fraction of depth pixels set invalid (0) at random.
    """

    name: str
    intrinsics: CameraIntrinsics
    T_world_cam: NDArray[np.float64] | None = None
    mount: CameraMount | None = None
    near: float = 0.02
    far: float = 4.0
    depth_noise: float = 0.0
    dropout: float = 0.0

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("name: expected a non-empty camera name")
        if self.T_world_cam is None and self.mount is None:
            raise ValueError(f"camera {self.name!r}: give T_world_cam (static) or mount (moving)")
        if self.T_world_cam is not None and np.asarray(self.T_world_cam).shape != (4, 4):
            raise ValueError(f"camera {self.name!r}: T_world_cam must be 4x4")
        if not 0 < self.near < self.far:
            raise ValueError(f"camera {self.name!r}: expected 0 < near < far, got {self.near}, {self.far}")
        if self.depth_noise < 0 or not 0 <= self.dropout < 1:
            raise ValueError(f"camera {self.name!r}: depth_noise >= 0 and 0 <= dropout < 1 expected")


@dataclasses.dataclass(frozen=True)
class RenderedFrame:
    """One RGB-D frame.

    Attributes:
        name: camera name.
        rgb: ``(H, W, 3)`` uint8.
        depth: ``(H, W)`` float32 metres, 0 where invalid.
        depth_mm: ``(H, W)`` uint16 millimetres, 0 where invalid (depth scale 0.001).
        segmentation: ``(H, W)`` int32 body id per pixel, -1 for background.
        K: ``(3, 3)`` intrinsics.
        T_world_cam: ``(4, 4)`` camera-to-world pose at render time.
        sim_time: simulated time of the render, seconds.
    """

    name: str
    rgb: NDArray[np.uint8]
    depth: NDArray[np.float32]
    depth_mm: NDArray[np.uint16]
    segmentation: NDArray[np.int32]
    K: NDArray[np.float64]
    T_world_cam: NDArray[np.float64]
    sim_time: float

    depth_scale: float = 0.001


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> NDArray[np.float64]:
    """``T_world_cam`` (OpenCV frame) of a camera at ``eye`` looking at ``target``, image up toward ``up``."""
    e, t, u = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = t - e
    if np.linalg.norm(z) < 1e-9:
        raise ValueError("look_at: eye and target coincide")
    z /= np.linalg.norm(z)
    x = np.cross(z, u)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: the viewing direction is parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, e
    return T


def _projection(intr: CameraIntrinsics, near: float, far: float) -> list[float]:
    W, H = intr.width, intr.height
    u0, v0 = _PIXEL_OFFSET
    P = np.zeros((4, 4))
    P[0, 0] = 2 * intr.fx / W
    P[0, 2] = 1 - 2 * (intr.cx + u0) / W
    P[1, 1] = 2 * intr.fy / H
    P[1, 2] = 2 * (intr.cy + v0) / H - 1
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2 * far * near / (far - near)
    P[3, 2] = -1
    return P.T.ravel().tolist()


class SimCamera:
    """A camera in a :class:`SimWorld`; :meth:`render` returns a :class:`RenderedFrame`."""

    def __init__(self, world: SimWorld, spec: CameraSpec) -> None:
        self.world = world
        self.spec = spec
        self._proj = _projection(spec.intrinsics, spec.near, spec.far)

    @property
    def name(self) -> str:
        """The camera name."""
        return self.spec.name

    @property
    def K(self) -> NDArray[np.float64]:
        """``(3, 3)`` OpenCV intrinsics."""
        return self.spec.intrinsics.K

    @property
    def T_world_cam(self) -> NDArray[np.float64]:
        """``(4, 4)`` camera-to-world pose now (follows the mount link for a moving camera)."""
        m = self.spec.mount
        if m is None:
            if self.spec.T_world_cam is None:
                raise ValueError(f"camera {self.name!r} has no pose")
            return np.asarray(self.spec.T_world_cam, dtype=np.float64).copy()
        return pose_to_matrix(self.world.body_pose(m.body, m.link)) @ m.T_link_cam

    def render(self, rng: np.random.Generator | None = None) -> RenderedFrame:
        """Render RGB, depth and segmentation with the TinyRenderer (CPU).

        Args:
            rng: generator for depth noise and dropout (required when the spec enables them).
        """
        spec, intr = self.spec, self.spec.intrinsics
        T = self.T_world_cam
        view = np.linalg.inv(T @ _CV_TO_GL)
        p = self.world.p
        _, _, rgba, zbuf, seg = p.getCameraImage(
            intr.width,
            intr.height,
            viewMatrix=view.T.ravel().tolist(),
            projectionMatrix=self._proj,
            renderer=p.ER_TINY_RENDERER,
            shadow=0,
            physicsClientId=self.world.client,
        )
        H, W = intr.height, intr.width
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(H, W, 4)[:, :, :3].copy()
        d = np.asarray(zbuf, dtype=np.float64).reshape(H, W)
        n, f = spec.near, spec.far
        z = f * n / (f - (f - n) * d)
        valid = (d < 1.0 - 1e-7) & (z > n) & (z < f)
        seg64 = np.asarray(seg, dtype=np.int64).reshape(H, W)
        segm: NDArray[np.int32] = np.where(seg64 < 0, -1, seg64 & ((1 << 24) - 1)).astype(np.int32)
        if spec.depth_noise > 0 or spec.dropout > 0:
            if rng is None:
                raise ValueError(f"camera {self.name!r}: depth noise/dropout need an rng")
            if spec.depth_noise > 0:
                z = z + rng.normal(0.0, 1.0, z.shape) * spec.depth_noise * z**2
            if spec.dropout > 0:
                valid &= rng.random(z.shape) >= spec.dropout
        depth = np.where(valid, z, 0.0).astype(np.float32)
        depth_mm = np.where(valid, np.clip(np.rint(z * 1000.0), 1, 65535), 0).astype(np.uint16)
        return RenderedFrame(
            name=self.name,
            rgb=rgb,
            depth=depth,
            depth_mm=depth_mm,
            segmentation=segm,
            K=self.K,
            T_world_cam=T,
            sim_time=self.world.time,
        )

    def pixel_rays(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """World-frame ray origin ``(3,)`` and unit directions ``(H, W, 3)`` through every pixel centre."""
        intr = self.spec.intrinsics
        T = self.T_world_cam
        u, v = np.meshgrid(np.arange(intr.width, dtype=np.float64), np.arange(intr.height, dtype=np.float64))
        dirs = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], axis=-1)
        dirs = dirs @ T[:3, :3].T
        dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
        return T[:3, 3].copy(), dirs


def deproject(depth: NDArray[np.float32], K: ArrayLike, T_world_cam: ArrayLike) -> NDArray[np.float32]:
    """NumPy reference back-projection: ``(H, W)`` float32 metres → ``(H, W, 3)`` world points (NaN where 0).

    The project's fast path is :func:`metadp_deploy.pointcloud.depth_to_points` (``organized=True``).
    """
    Km = np.asarray(K, dtype=np.float64)
    T = np.asarray(T_world_cam, dtype=np.float64)
    H, W = depth.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    z = depth.astype(np.float64)
    pc = np.stack([(u - Km[0, 2]) / Km[0, 0] * z, (v - Km[1, 2]) / Km[1, 1] * z, z], axis=-1)
    pw = pc @ T[:3, :3].T + T[:3, 3]
    pw[z <= 0] = np.nan
    return pw.astype(np.float32)


def center_crop(frame: RenderedFrame, size: tuple[int, int] = (256, 256)) -> RenderedFrame:
    """The central ``(height, width)`` crop of a frame with adjusted intrinsics (the paper's 256×256)."""
    H, W = frame.depth.shape
    h, w = size
    if not (0 < h <= H and 0 < w <= W):
        raise ValueError(f"size: expected 0 < (h, w) <= {(H, W)}, got {size}")
    r0, c0 = (H - h) // 2, (W - w) // 2
    K = frame.K.copy()
    K[0, 2] -= c0
    K[1, 2] -= r0
    sl = (slice(r0, r0 + h), slice(c0, c0 + w))
    return dataclasses.replace(
        frame,
        rgb=np.ascontiguousarray(frame.rgb[sl]),
        depth=np.ascontiguousarray(frame.depth[sl]),
        depth_mm=np.ascontiguousarray(frame.depth_mm[sl]),
        segmentation=np.ascontiguousarray(frame.segmentation[sl]),
        K=K,
    )


def make_rig(
    name: str,
    world: SimWorld,
    *,
    workspace_center: Sequence[float],
    wrist: tuple[int, int] | None = None,
    robot: str = "panda",
    depth_noise: float = 0.0,
    dropout: float = 0.0,
) -> list[SimCamera]:
    """Build a camera rig.

    Args:
        name: ``"paper"`` (one static 640×480 camera, ~0.8 m from the workspace, looking down ~40°) or
            ``"rlbench"`` (front, left_shoulder, right_shoulder, wrist at 256×256).
        world: the world to render.
        workspace_center: ``(3,)`` world point the static cameras look at, metres.
        wrist: ``(body, link)`` of the hand link that carries the wrist camera (rlbench rig).
        robot: ``"ur3"`` or ``"panda"``: picks the wrist camera offset for that hand.
        depth_noise, dropout: depth noise at 1 m (m) and dropout fraction for every camera.
    """
    c = np.asarray(workspace_center, dtype=np.float64)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise ValueError(f"workspace_center: expected a finite (3,) point, got {workspace_center}")
    # cameras stand on the far side of the workspace, looking back toward the robot base
    away = c[:2] / max(float(np.linalg.norm(c[:2])), 1e-9)
    side = np.array([-away[1], away[0]])
    if name == "paper":
        eye = np.array([*(c[:2] + away * 0.55), c[2] + 0.6])
        spec = CameraSpec(
            "front", D435_640x480, T_world_cam=look_at(eye, c), depth_noise=depth_noise, dropout=dropout
        )
        return [SimCamera(world, spec)]
    if name == "rlbench":
        intr = CameraIntrinsics.from_fov(256, 256, 50.0)
        specs = [
            CameraSpec(
                "front",
                intr,
                T_world_cam=look_at([*(c[:2] + away * 0.85), c[2] + 0.55], c),
                depth_noise=depth_noise,
                dropout=dropout,
            ),
            CameraSpec(
                "left_shoulder",
                intr,
                T_world_cam=look_at([*(c[:2] - away * 0.45 + side * 0.45), c[2] + 0.65], c),
                depth_noise=depth_noise,
                dropout=dropout,
            ),
            CameraSpec(
                "right_shoulder",
                intr,
                T_world_cam=look_at([*(c[:2] - away * 0.45 - side * 0.45), c[2] + 0.65], c),
                depth_noise=depth_noise,
                dropout=dropout,
            ),
        ]
        if wrist is None:
            raise ValueError("rlbench rig: wrist=(body, link) of the hand is required for the wrist camera")
        # OpenCV camera on the hand: z along the tool axis, offset sideways and tilted toward the fingers
        tilt = math.atan2(0.05, 0.18)
        T = np.eye(4)
        cy, sy = math.cos(-tilt), math.sin(-tilt)
        T[:3, :3] = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        T[:3, 3] = [0.05, 0.0, 0.0 if robot == "panda" else 0.06]
        specs.append(
            CameraSpec(
                "wrist",
                CameraIntrinsics.from_fov(256, 256, 60.0),
                mount=CameraMount(*wrist, T),
                near=0.01,
                depth_noise=depth_noise,
                dropout=dropout,
            )
        )
        return [SimCamera(world, s) for s in specs]
    raise ValueError(f"rig: unknown rig {name!r}; expected one of {list(RIG_NAMES)}")
