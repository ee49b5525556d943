"""The in-memory demonstration episode: metadata, per-frame robot state, camera streams, keyframes, labels.

One :class:`Episode` holds one demonstration. It is valid both as a dense trajectory (every control frame,
camera images at some of them) and as a keyframe-only episode (one frame per keypose, as captured in reverse
order on a real robot). Construction validates every field and raises :class:`EpisodeError` naming the
episode and the field; arrays are converted to their canonical dtype (and copied only when that needs a copy).

Conventions (``docs/architecture.md``): metres, radians, seconds; poses ``[x, y, z, qx, qy, qz, qw]`` in the
robot base frame; OpenCV intrinsics; ``T_world_cam`` camera-to-world; depth ``uint16`` × ``depth_scale`` or
``float32`` metres; gripper ``open`` 1.0 / closed 0.0.

Shapes: ``T`` frames, ``D`` joints (``D = 0`` when unknown), ``F`` image frames, ``K`` keyframes, ``H × W``
images.
"""

from __future__ import annotations

import dataclasses
import json
import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["CameraStream", "Episode", "EpisodeError", "validate_name"]

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+\-]{0,199}$")

#: tolerance on ``|‖q‖ - 1|`` for stored quaternions.
QUAT_NORM_TOL = 1e-3


class EpisodeError(ValueError):
    """An episode (or one of its fields) is invalid. The message names the episode and the field."""


def validate_name(name: object, what: str = "episode name") -> str:
    """Check an episode (or camera) name: 1-200 chars of ``[A-Za-z0-9_.+-]``, not starting with ``.``/``-``.

    Names become folder names in the store, so anything that could escape the folder is refused.
    """
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
        raise EpisodeError(
            f"{what}: expected 1-200 characters of [A-Za-z0-9_.+-] starting with a letter or digit, "
            f"got {name!r}"
        )
    return name


def _err(episode: str, field: str, msg: str) -> EpisodeError:
    return EpisodeError(f"episode {episode!r}: field {field!r}: {msg}")


def _array(
    episode: str, field: str, value: ArrayLike, dtype: type[np.generic], shape: tuple[int | None, ...]
) -> Any:
    """Convert to ``dtype`` (numeric input only) and check ``shape`` (None = any size on that axis)."""
    if isinstance(value, np.ndarray):
        arr = value
    else:
        try:
            arr = np.asarray(value)
        except (TypeError, ValueError) as exc:
            raise _err(episode, field, f"expected a numeric array, got {type(value).__name__}") from exc
    if arr.dtype.kind not in "biuf":
        raise _err(episode, field, f"expected a numeric array, got dtype {arr.dtype}")
    if arr.ndim != len(shape) or any(
        s is not None and s != a for s, a in zip(shape, arr.shape, strict=False)
    ):
        parts = ["*" if s is None else str(s) for s in shape]
        want = "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"
        raise _err(episode, field, f"expected shape {want}, got {arr.shape}")
    if arr.dtype != dtype:
        integral = bool(np.all(np.isfinite(arr))) and np.array_equal(arr, np.round(arr))
        if np.dtype(dtype).kind in "iu" and arr.dtype.kind == "f" and not integral:
            raise _err(episode, field, f"expected integers ({np.dtype(dtype)}), got non-integral {arr.dtype}")
        arr = arr.astype(dtype)
    return np.ascontiguousarray(arr)


@dataclasses.dataclass(frozen=True, eq=False)
class CameraStream:
    """The images of one camera over an episode, at the episode's ``image_frames``.

    Attributes:
        name: camera name, e.g. ``"front"``, ``"wrist"``.
        K: ``(3, 3)`` float64 OpenCV intrinsics of the stored images (positive focal lengths). All NaN when
            unknown, which is allowed only for a camera that stores ``points`` instead of ``depth``.
        T_world_cam: ``(4, 4)`` float64 camera-to-world pose of a static camera, or ``(F, 4, 4)`` for a
            moving one (e.g. a wrist camera). All NaN when unknown (only with ``points``).
        rgb: ``(F, H, W, 3)`` uint8.
        depth: ``(F, H, W)`` uint16 sensor units (metres = value × ``depth_scale``) or float32 metres
            (``depth_scale`` = 1.0); 0 or NaN marks an invalid pixel. None when ``points`` are given.
        depth_scale: metres per depth unit.
        points: optional ``(F, H, W, 3)`` float32 organized world XYZ (metres, NaN invalid), for sources that
            ship point maps without depth (3D Diffuser Actor's packaged episodes).
    """

    name: str
    K: NDArray[Any]
    T_world_cam: NDArray[Any]
    rgb: NDArray[Any]
    depth: NDArray[Any] | None = None
    depth_scale: float = 0.001
    points: NDArray[Any] | None = None

    @property
    def num_images(self) -> int:
        """F, the number of stored images."""
        return int(self.rgb.shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        """``(H, W)`` of the stored images."""
        return int(self.rgb.shape[1]), int(self.rgb.shape[2])

    @property
    def moving(self) -> bool:
        """True when the extrinsics are given per image frame."""
        return self.T_world_cam.ndim == 3

    def pose_at(self, j: int) -> NDArray[np.float64]:
        """``(4, 4)`` camera-to-world pose for image frame ``j``."""
        return self.T_world_cam[j] if self.moving else self.T_world_cam

    def checked(self, episode: str, num_images: int) -> CameraStream:
        """A validated, dtype-normalised copy (:class:`EpisodeError` names ``episode``, camera, field)."""
        cam = validate_name(self.name, f"episode {episode!r}: camera name")
        f = f"cameras.{cam}"
        rgb = _array(episode, f"{f}.rgb", self.rgb, np.uint8, (num_images, None, None, 3))
        h, w = rgb.shape[1:3]
        if num_images and (h == 0 or w == 0):
            raise _err(episode, f"{f}.rgb", f"expected non-empty images, got {rgb.shape}")
        depth: Any = None
        if self.depth is not None:
            if not isinstance(self.depth, np.ndarray) or self.depth.dtype not in (np.uint16, np.float32):
                got = self.depth.dtype if isinstance(self.depth, np.ndarray) else type(self.depth).__name__
                raise _err(
                    episode,
                    f"{f}.depth",
                    f"expected dtype uint16 (sensor units) or float32 (metres), got {got}",
                )
            depth = _array(episode, f"{f}.depth", self.depth, self.depth.dtype.type, (num_images, h, w))
        points: Any = None
        if self.points is not None:
            points = _array(episode, f"{f}.points", self.points, np.float32, (num_images, h, w, 3))
        if depth is None and points is None:
            raise _err(episode, f"{f}.depth", "missing: a camera needs depth or points")
        scale = self.depth_scale
        if (
            isinstance(scale, bool)
            or not isinstance(scale, int | float)
            or not np.isfinite(scale)
            or scale <= 0
        ):
            raise _err(episode, f"{f}.depth_scale", f"expected a positive number, got {scale!r}")
        if depth is not None and depth.dtype == np.float32 and scale != 1.0:
            raise _err(episode, f"{f}.depth_scale", f"float32 depth is in metres and needs 1.0, got {scale}")
        k = _array(episode, f"{f}.K", self.K, np.float64, (3, 3))
        t_arr = np.asarray(self.T_world_cam)
        if t_arr.ndim == 3:
            t = _array(episode, f"{f}.T_world_cam", t_arr, np.float64, (num_images, 4, 4))
        else:
            t = _array(episode, f"{f}.T_world_cam", t_arr, np.float64, (4, 4))
        unknown_k = bool(np.all(np.isnan(k)))
        unknown_t = bool(np.all(np.isnan(t)))
        if depth is not None and (unknown_k or unknown_t):
            raise _err(
                episode, f"{f}.K" if unknown_k else f"{f}.T_world_cam", "unknown (NaN), but depth needs it"
            )
        if not unknown_k:
            if not np.all(np.isfinite(k)):
                raise _err(episode, f"{f}.K", "contains NaN/inf")
            if k[0, 0] <= 0 or k[1, 1] <= 0 or not np.allclose(k[2], [0.0, 0.0, 1.0]) or k[1, 0] != 0:
                raise _err(
                    episode,
                    f"{f}.K",
                    f"expected OpenCV intrinsics [[fx,s,cx],[0,fy,cy],[0,0,1]], fx,fy>0, got {k.tolist()}",
                )
        if not unknown_t:
            mats = t.reshape(-1, 4, 4)
            if not np.all(np.isfinite(mats)):
                raise _err(episode, f"{f}.T_world_cam", "contains NaN/inf")
            rot = mats[:, :3, :3]
            ortho = np.abs(np.einsum("nij,nkj->nik", rot, rot) - np.eye(3)).max(initial=0.0)
            det = np.linalg.det(rot) if len(rot) else np.ones(0)
            if ortho > 1e-4 or np.any(det < 0) or not np.allclose(mats[:, 3], [0.0, 0.0, 0.0, 1.0]):
                raise _err(
                    episode,
                    f"{f}.T_world_cam",
                    "expected rigid transforms (orthonormal rotation, last row 0 0 0 1)",
                )
        return CameraStream(cam, k, t, rgb, depth, float(scale), points)


@dataclasses.dataclass(frozen=True, eq=False)
class Episode:
    """One demonstration (see the module docstring for conventions and shapes).

    Attributes:
        name: unique name inside a store (folder-safe, see :func:`validate_name`).
        task: task name, e.g. ``"peg-insertion"`` or ``"open_drawer"``.
        variation: task variation index (0 when the task has one).
        instructions: language instruction(s) g; the dataset picks one per sample.
        robot: robot model, e.g. ``"ur3"``, ``"panda"``.
        timestamps: ``(T,)`` float64 seconds, non-decreasing; NaN where unknown.
        ee_pose: ``(T, 7)`` float64 end-effector pose ``[x, y, z, qx, qy, qz, qw]``, base frame,
            unit quaternion.
        gripper_open: ``(T,)`` float32, 1.0 open / 0.0 closed.
        gripper_width: ``(T,)`` float32 finger opening, metres; NaN where unknown.
        joint_positions: ``(T, D)`` float64 radians (``D = 0`` when not recorded).
        joint_velocities: ``(T, D)`` float64 rad/s.
        keyframes: ``(K,)`` int64 strictly increasing frame indices of the keyposes k^0 … k^{K-1}.
        labels: meta-manipulation labels, one per stage: ``labels[n]`` is m^n, the label of the stage that
            starts at keyframe ``n`` and ends at keyframe ``n + 1`` (so ``len(labels) == K - 1``); empty when
            the episode is not labelled yet (see :func:`metadp_deploy.data.labels.label_episode`).
        image_frames: ``(F,)`` int64 strictly increasing frame indices that have camera images.
        cameras: the camera streams (unique names), each with ``F`` images.
        metadata: free-form JSON-serialisable extras (operator, calibration id, capture order,
            source file, …).
    """

    name: str
    task: str
    variation: int
    instructions: tuple[str, ...]
    robot: str
    timestamps: NDArray[Any]
    ee_pose: NDArray[Any]
    gripper_open: NDArray[Any]
    gripper_width: NDArray[Any]
    joint_positions: NDArray[Any]
    joint_velocities: NDArray[Any]
    keyframes: NDArray[Any]
    image_frames: NDArray[Any]
    cameras: tuple[CameraStream, ...]
    labels: tuple[str, ...] = ()
    metadata: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        name = validate_name(self.name)
        s = object.__setattr__
        if not isinstance(self.task, str) or not self.task.strip():
            raise _err(name, "task", f"expected a non-empty string, got {self.task!r}")
        if (
            isinstance(self.variation, bool)
            or not isinstance(self.variation, int | np.integer)
            or self.variation < 0
        ):
            raise _err(name, "variation", f"expected an int >= 0, got {self.variation!r}")
        s(self, "variation", int(self.variation))
        if isinstance(self.instructions, str) or not isinstance(self.instructions, Sequence):
            raise _err(
                name,
                "instructions",
                f"expected a sequence of strings, got {type(self.instructions).__name__}",
            )
        if not all(isinstance(x, str) and x.strip() for x in self.instructions):
            raise _err(name, "instructions", f"expected non-empty strings, got {list(self.instructions)!r}")
        s(self, "instructions", tuple(self.instructions))
        if not isinstance(self.robot, str) or not self.robot.strip():
            raise _err(name, "robot", f"expected a non-empty string, got {self.robot!r}")

        ee = _array(name, "ee_pose", self.ee_pose, np.float64, (None, 7))
        n = ee.shape[0]
        if n == 0:
            raise _err(name, "ee_pose", "expected at least one frame, got 0")
        if not np.all(np.isfinite(ee)):
            bad = int(np.nonzero(~np.isfinite(ee).all(axis=1))[0][0])
            raise _err(name, "ee_pose", f"frame {bad} contains NaN/inf")
        norms = np.linalg.norm(ee[:, 3:], axis=1)
        off = np.abs(norms - 1.0)
        if np.any(off > QUAT_NORM_TOL):
            bad = int(np.argmax(off))
            raise _err(name, "ee_pose", f"frame {bad}: quaternion is not unit length (norm {norms[bad]:.6f})")
        s(self, "ee_pose", ee)
        ts = _array(name, "timestamps", self.timestamps, np.float64, (n,))
        finite = ts[np.isfinite(ts)]
        if np.any(np.isinf(ts)) or np.any(np.diff(finite) < 0):
            raise _err(name, "timestamps", "expected non-decreasing seconds (NaN = unknown)")
        s(self, "timestamps", ts)
        go = _array(name, "gripper_open", self.gripper_open, np.float32, (n,))
        if not np.all((go == 0.0) | (go == 1.0)):
            bad = int(np.nonzero((go != 0.0) & (go != 1.0))[0][0])
            raise _err(name, "gripper_open", f"expected 0.0 or 1.0, got {go[bad]} at frame {bad}")
        s(self, "gripper_open", go)
        gw = _array(name, "gripper_width", self.gripper_width, np.float32, (n,))
        if np.any(np.isinf(gw)) or np.any(gw < 0):
            raise _err(name, "gripper_width", "expected metres >= 0 (NaN = unknown)")
        s(self, "gripper_width", gw)
        qp = _array(name, "joint_positions", self.joint_positions, np.float64, (n, None))
        qv = _array(name, "joint_velocities", self.joint_velocities, np.float64, (n, qp.shape[1]))
        s(self, "joint_positions", qp)
        s(self, "joint_velocities", qv)

        kf = _indices(name, "keyframes", self.keyframes, n)
        if kf.size == 0:
            raise _err(name, "keyframes", "expected at least one keyframe, got none")
        s(self, "keyframes", kf)
        imf = _indices(name, "image_frames", self.image_frames, n)
        s(self, "image_frames", imf)

        if isinstance(self.cameras, CameraStream) or not isinstance(self.cameras, Sequence):
            raise _err(name, "cameras", "expected a sequence of CameraStream")
        cams = []
        for c in self.cameras:
            if not isinstance(c, CameraStream):
                raise _err(name, "cameras", f"expected CameraStream items, got {type(c).__name__}")
            cams.append(c.checked(name, imf.size))
        names = [c.name for c in cams]
        if len(set(names)) != len(names):
            raise _err(name, "cameras", f"duplicate camera names {names}")
        if imf.size and not cams:
            raise _err(name, "cameras", f"image_frames lists {imf.size} frames but there is no camera")
        s(self, "cameras", tuple(cams))

        if isinstance(self.labels, str) or not isinstance(self.labels, Sequence):
            raise _err(name, "labels", f"expected a sequence of strings, got {type(self.labels).__name__}")
        labels = tuple(self.labels)
        if labels and len(labels) != kf.size - 1:
            raise _err(
                name,
                "labels",
                f"expected one label per stage ({kf.size - 1} for {kf.size} keyframes), got {len(labels)}",
            )
        if not all(isinstance(x, str) and x for x in labels):
            raise _err(name, "labels", f"expected non-empty strings, got {list(labels)!r}")
        s(self, "labels", labels)
        if not isinstance(self.metadata, Mapping):
            raise _err(name, "metadata", f"expected a mapping, got {type(self.metadata).__name__}")
        try:
            meta = json.loads(json.dumps(dict(self.metadata), allow_nan=True))
        except (TypeError, ValueError) as exc:
            raise _err(name, "metadata", f"not JSON-serialisable: {exc}") from exc
        s(self, "metadata", meta)

    # ---- convenience -------------------------------------------------------------------------------

    @property
    def num_frames(self) -> int:
        """T."""
        return int(self.ee_pose.shape[0])

    @property
    def num_keyframes(self) -> int:
        """K."""
        return int(self.keyframes.size)

    @property
    def camera_names(self) -> tuple[str, ...]:
        """Camera names in stored order."""
        return tuple(c.name for c in self.cameras)

    @property
    def is_keyframe_only(self) -> bool:
        """True when every frame is a keyframe (e.g. a reverse-order real-robot capture)."""
        return self.num_keyframes == self.num_frames

    def camera(self, name: str) -> CameraStream:
        """The camera called ``name`` (``KeyError`` listing the available ones otherwise)."""
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"episode {self.name!r}: no camera {name!r}; available: {list(self.camera_names)}")

    def image_index(self, frame: int) -> int:
        """Index j into the camera arrays of frame ``frame`` (``KeyError`` when it has no images)."""
        j = int(np.searchsorted(self.image_frames, frame))
        if j >= self.image_frames.size or self.image_frames[j] != frame:
            raise KeyError(f"episode {self.name!r}: frame {frame} has no camera images")
        return j


def _indices(episode: str, field: str, value: ArrayLike, n: int) -> NDArray[np.int64]:
    arr = _array(episode, field, value, np.int64, (None,))
    if arr.size and (arr.min() < 0 or arr.max() >= n):
        raise _err(
            episode, field, f"expected frame indices in [0, {n}), got range [{arr.min()}, {arr.max()}]"
        )
    if np.any(np.diff(arr) <= 0):
        raise _err(episode, field, "expected strictly increasing frame indices")
    return np.asarray(arr, dtype=np.int64)
