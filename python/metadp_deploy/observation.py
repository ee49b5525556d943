"""Camera frames → the model's inputs: the one preprocessing function of training and serving.

``KeyposeDataset`` (training) and ``MetaDPPredictor`` (the policy node) both call
:func:`camera_inputs`, with the :class:`ObservationConfig` that the checkpoint stores, so a model is served
with exactly the preprocessing it was trained with (a model trained on resized frames is not served crops).

Per camera: fit the frame to the model's square input (centre crop with the intrinsics adjusted, or a
nearest resize), back-project the depth to organized world points (or take stored world points), optionally
map them into the workspace cube [-1, 1]³, and turn RGB into float CHW in [0, 1]. All cameras go through
one native call (``pointproc``'s ``preprocess_frames``: Rust, cameras and rows in parallel on pointproc's
pool, the GIL released for calls of 2**20 output pixels or more; a shorter call, such as 4 cameras of
256×256 in well under a millisecond, keeps it, since getting the GIL back from a busy Python thread costs
up to the interpreter's 5 ms switch interval); this module checks the arguments and names the camera in
every error.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from metadp_deploy import _pointproc

__all__ = ["CameraImages", "ObservationConfig", "camera_inputs", "nearest_index", "observation_inputs"]

F32 = NDArray[np.float32]


@dataclasses.dataclass(frozen=True)
class ObservationConfig:
    """How frames become model inputs (saved in every checkpoint as ``observation``).

    Attributes:
        image_size: ``(H, W)`` of the model's input, pixels.
        fit: frames larger than ``image_size``: ``"crop"`` (centred, the paper's 256×256 of 640×480) or
            ``"resize"`` (nearest neighbour, RGB and points alike).
        min_depth: nearest valid depth, metres (nearer pixels become NaN points).
        max_depth: farthest valid depth, metres.
    """

    image_size: tuple[int, int] = (256, 256)
    fit: Literal["crop", "resize"] = "crop"
    min_depth: float = 0.0
    max_depth: float = 10.0

    def __post_init__(self) -> None:
        h, w = self.image_size
        if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (h, w)):
            raise ValueError(f"observation.image_size: expected two positive ints, got {self.image_size}")
        if self.fit not in ("crop", "resize"):
            raise ValueError(f"observation.fit: expected 'crop' or 'resize', got {self.fit!r}")
        if not (math.isfinite(self.max_depth) and 0 <= self.min_depth < self.max_depth):
            raise ValueError(
                f"observation.min_depth/max_depth: expected 0 <= min < max, got {self.min_depth}, "
                f"{self.max_depth}"
            )

    def to_dict(self) -> dict[str, Any]:
        """Plain data for ``config.json``."""
        return {
            "image_size": list(self.image_size),
            "fit": self.fit,
            "min_depth": self.min_depth,
            "max_depth": self.max_depth,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ObservationConfig:
        """The inverse of :meth:`to_dict` (``ValueError`` naming a bad field)."""
        unknown = sorted(set(data) - {"image_size", "fit", "min_depth", "max_depth"})
        if unknown:
            raise ValueError(f"observation: unknown field(s) {unknown}")
        size = data.get("image_size", (256, 256))
        if not isinstance(size, list | tuple) or len(size) != 2:
            raise ValueError(f"observation.image_size: expected [H, W], got {size!r}")
        return cls(
            image_size=(int(size[0]), int(size[1])),
            fit=data.get("fit", "crop"),
            min_depth=float(data.get("min_depth", 0.0)),
            max_depth=float(data.get("max_depth", 10.0)),
        )


def nearest_index(size_in: int, size_out: int) -> NDArray[np.int64]:
    """Source index of each output pixel for a nearest resize (torch's ``mode="nearest"`` rule)."""
    idx: NDArray[np.int64] = np.floor(np.arange(size_out) * (size_in / size_out)).astype(np.int64)
    return np.minimum(idx, size_in - 1)


@dataclasses.dataclass(frozen=True)
class CameraImages:
    """One camera's frame for :func:`observation_inputs`.

    Attributes:
        rgb: ``(h, w, 3)`` uint8.
        K: ``(3, 3)`` intrinsics of the full frame, pixels.
        T_world_cam: ``(4, 4)`` camera-to-world pose, metres.
        depth: ``(h, w)`` uint16 sensor units or float32 metres, or None when ``points`` are given.
        depth_scale: metres per depth unit (1.0 for float32 depth).
        points: ``(h, w, 3)`` stored world points, metres, used when ``depth`` is None.
        camera: the camera's name, for error messages.
    """

    rgb: NDArray[np.uint8]
    K: NDArray[np.float64]
    T_world_cam: NDArray[np.float64]
    depth: NDArray[Any] | None = None
    depth_scale: float = 1.0
    points: NDArray[Any] | None = None
    camera: str = "camera"


def _matrix(camera: str, name: str, value: ArrayLike, shape: tuple[int, int]) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"camera {camera!r}: {name}: expected shape {shape}, got {arr.shape}")
    return np.ascontiguousarray(arr)


def _checked(
    f: CameraImages, config: ObservationConfig
) -> tuple[NDArray[np.uint8], NDArray[Any] | None, NDArray[np.float32] | None, float]:
    """``(rgb, depth, points, depth_scale)`` of one camera, C-contiguous, with the dtype and shape checks."""
    cam = f.camera
    rgb = f.rgb
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(
            f"camera {cam!r}: rgb: expected a (h, w, 3) uint8 array, got "
            f"{getattr(rgb, 'dtype', type(rgb).__name__)} {getattr(rgb, 'shape', '')}"
        )
    h, w = rgb.shape[:2]
    size_h, size_w = config.image_size
    if config.fit == "crop" and (h < size_h or w < size_w):
        raise ValueError(f"camera {cam!r}: frame {h}x{w} is smaller than the model's {size_h}x{size_w}")
    depth, points = f.depth, None
    scale = float(f.depth_scale)
    if depth is not None:
        if not isinstance(depth, np.ndarray) or depth.dtype not in (np.uint16, np.float32):
            raise ValueError(
                f"camera {cam!r}: depth: expected uint16 (sensor units) or float32 (metres), got "
                f"{getattr(depth, 'dtype', type(depth).__name__)}"
            )
        if depth.shape != (h, w):
            raise ValueError(
                f"camera {cam!r}: depth: expected shape {(h, w)} as the RGB image, got {depth.shape}"
            )
        depth = np.ascontiguousarray(depth)
    elif f.points is not None:
        points = np.ascontiguousarray(f.points, dtype=np.float32)
        if points.shape != (h, w, 3):
            raise ValueError(
                f"camera {cam!r}: points: expected shape {(h, w, 3)} as the RGB image, got {points.shape}"
            )
    else:
        raise ValueError(f"camera {cam!r}: no depth and no world points")
    return np.ascontiguousarray(rgb), depth, points, scale


def observation_inputs(
    frames: Sequence[CameraImages],
    config: ObservationConfig,
    *,
    workspace: tuple[ArrayLike, ArrayLike] | None = None,
) -> tuple[F32, F32]:
    """Several cameras' frames → ``(rgb, xyz)``, each ``(N, 3, H, W)`` float32, in one native call.

    RGB is in [0, 1]; XYZ is in world metres, NaN where the depth is missing or outside
    ``[config.min_depth, config.max_depth]``. With ``workspace=(lo, hi)`` (metres, each ``(3,)``) XYZ is
    mapped to ``(xyz - lo) / (hi - lo) * 2 - 1`` (the policy's workspace normalisation) in the same pass.

    Raises:
        ValueError: no frames; a camera with no depth and no points, a frame smaller than the model's input
            with ``fit="crop"``, a malformed array, K or pose (the message names the camera).
    """
    if not frames:
        raise ValueError("frames: expected at least one camera")
    checked = [_checked(f, config) for f in frames]
    ks = [_matrix(f.camera, "K", f.K, (3, 3)) for f in frames]
    ts = [_matrix(f.camera, "T_world_cam", f.T_world_cam, (4, 4)) for f in frames]
    ws = None
    if workspace is not None:
        lo, hi = workspace
        ws = (
            np.ascontiguousarray(np.asarray(lo, dtype=np.float32).reshape(-1)),
            np.ascontiguousarray(np.asarray(hi, dtype=np.float32).reshape(-1)),
        )
    size_h, size_w = config.image_size
    return _pointproc.preprocess_frames(
        [f.camera for f in frames],
        [c[0] for c in checked],
        [c[1] for c in checked],
        [c[2] for c in checked],
        ks,
        ts,
        [c[3] for c in checked],
        size_h,
        size_w,
        config.fit,
        float(config.min_depth),
        float(config.max_depth),
        ws,
    )


def camera_inputs(
    rgb: NDArray[np.uint8],
    depth: NDArray[Any] | None,
    K: NDArray[np.float64],
    T_world_cam: NDArray[np.float64],
    config: ObservationConfig,
    *,
    depth_scale: float = 1.0,
    points: NDArray[np.float32] | None = None,
    camera: str = "camera",
) -> tuple[F32, F32]:
    """One camera's frame → ``(rgb (3, H, W), xyz (3, H, W))`` float32 (RGB in [0, 1], world metres, NaN
    where the depth is invalid): :func:`observation_inputs` of one camera.

    Args:
        rgb: ``(h, w, 3)`` uint8.
        depth: ``(h, w)`` uint16 sensor units or float32 metres, or None when ``points`` are given.
        K: ``(3, 3)`` intrinsics of the full frame.
        T_world_cam: ``(4, 4)`` camera-to-world pose.
        config: the model's preprocessing.
        depth_scale: metres per depth unit.
        points: ``(h, w, 3)`` stored world points, used when ``depth`` is None.
        camera: the camera's name, for error messages.

    Raises:
        ValueError: no depth and no points, or a frame smaller than the model's input with ``fit="crop"``.
    """
    frame = CameraImages(rgb, K, T_world_cam, depth, depth_scale, points, camera)
    rgb_out, xyz_out = observation_inputs([frame], config)
    return rgb_out[0], xyz_out[0]
