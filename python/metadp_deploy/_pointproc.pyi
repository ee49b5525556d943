"""Type stub of the native module ``metadp_deploy._pointproc`` (Rust, pyo3).

Use the typed facade :mod:`metadp_deploy.pointcloud`, which checks dtypes and layouts and documents the
conventions; these functions expect C-contiguous arrays of exactly the dtypes below and raise
``ValueError`` / ``TypeError`` otherwise.
"""

from typing import Self, final

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "UrServoStream",
    "__version__",
    "buffer_reuse",
    "crop_box",
    "depth_to_points_compact",
    "depth_to_points_organized",
    "farthest_point_sampling",
    "farthest_point_sampling_batched",
    "farthest_point_sampling_features",
    "fps_kernel",
    "get_num_threads",
    "merge_frames",
    "preprocess_frames",
    "set_buffer_reuse",
    "set_max_kernel",
    "set_num_threads",
    "ur_ik_path",
    "ur_sample_trajectory",
    "voxel_downsample",
]

__version__: str

_Box = tuple[NDArray[np.float32], NDArray[np.float32]] | None

def depth_to_points_organized(
    depth: NDArray[np.uint16] | NDArray[np.float32],
    k: NDArray[np.float64],
    t_world_cam: NDArray[np.float64],
    depth_scale: float,
    min_depth: float,
    max_depth: float,
    bbox: _Box = None,
) -> NDArray[np.float32]:
    """(H, W, 3) float32 world map, NaN where the depth is invalid or the point is outside ``bbox``."""

def depth_to_points_compact(
    depth: NDArray[np.uint16] | NDArray[np.float32],
    k: NDArray[np.float64],
    t_world_cam: NDArray[np.float64],
    depth_scale: float,
    min_depth: float,
    max_depth: float,
    bbox: _Box = None,
) -> tuple[NDArray[np.float32], NDArray[np.int64]]:
    """(N, 3) float32 kept points and their (N,) flat pixel indices ``v * W + u``."""

def merge_frames(
    depths: list[NDArray[np.uint16] | NDArray[np.float32]],
    ks: list[NDArray[np.float64]],
    ts: list[NDArray[np.float64]],
    depth_scales: list[float],
    min_depth: float,
    max_depth: float,
    bbox: _Box = None,
) -> tuple[NDArray[np.float32], NDArray[np.int64], NDArray[np.int32]]:
    """(N, 3) points of all frames, (N,) pixel indices, (N,) frame indices; frame order, then pixel order."""

def preprocess_frames(
    names: list[str],
    rgbs: list[NDArray[np.uint8]],
    depths: list[NDArray[np.uint16] | NDArray[np.float32] | None],
    points: list[NDArray[np.float32] | None],
    ks: list[NDArray[np.float64]],
    ts: list[NDArray[np.float64]],
    depth_scales: list[float],
    height: int,
    width: int,
    fit: str,
    min_depth: float,
    max_depth: float,
    workspace: _Box = None,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Camera frames → ((N, 3, H, W) RGB in [0, 1], (N, 3, H, W) world XYZ, or XYZ in [-1, 1] with a
    ``workspace``; NaN where the depth is invalid). ``fit`` is ``"crop"`` or ``"resize"``. The GIL is
    released for calls of 2**20 output pixels or more (shorter ones are faster holding it)."""

def crop_box(
    points: NDArray[np.float32], lo: NDArray[np.float32], hi: NDArray[np.float32]
) -> NDArray[np.bool_]:
    """(N,) mask of the (N, 3) points inside ``lo <= p <= hi``."""

def farthest_point_sampling(
    points: NDArray[np.float32], k: int, start: int, bucket: bool, skip_nonfinite: bool
) -> NDArray[np.int64]:
    """(k,) exact FPS indices from ``start`` (bucket or vanilla method; identical results)."""

def farthest_point_sampling_batched(
    points: NDArray[np.float32], k: int, start: int, bucket: bool
) -> NDArray[np.int64]:
    """(B, k) exact FPS indices of each (N, 3) cloud of the (B, N, 3) batch."""

def farthest_point_sampling_features(
    features: NDArray[np.float32], k: int, valid: NDArray[np.bool_] | None, lanes: int
) -> NDArray[np.int64]:
    """(B, k) exact feature-space FPS indices of the (B, N, D) tokens (first valid token first; invalid
    tokens never picked while a valid one is left; distances in torch's CPU summation order for ``lanes``)."""

def voxel_downsample(
    points: NDArray[np.float32], voxel_size: float, origin: NDArray[np.float32] | None = None
) -> NDArray[np.float32]:
    """(M, 3) centroids of the occupied voxels, ordered by voxel index."""

def set_num_threads(n: int) -> None:
    """Resize the private thread pool (0: one thread per core)."""

def get_num_threads() -> int:
    """Size of the private thread pool."""

def set_buffer_reuse(on: bool) -> None:
    """Keep large freed buffers for reuse (default) or return them to the system at once."""

def buffer_reuse() -> tuple[bool, int]:
    """(reuse on, bytes parked for reuse now)."""

def fps_kernel() -> str:
    """The kernel level in use: ``"avx512"``, ``"avx2"`` or ``"baseline"``."""

def set_max_kernel(name: str) -> None:
    """Cap the kernel level (``"baseline"``, ``"avx2"``, ``"avx512"``) for benchmarks and tests."""

def ur_sample_trajectory(
    times: NDArray[np.float64],
    q: NDArray[np.float64],
    period: float,
    lower: NDArray[np.float64],
    upper: NDArray[np.float64],
    max_step: NDArray[np.float64],
) -> NDArray[np.float64]: ...
def ur_ik_path(
    poses: NDArray[np.float64],
    q_start: NDArray[np.float64],
    *,
    dh: NDArray[np.float64],
    lower: NDArray[np.float64],
    upper: NDArray[np.float64],
    max_joint_step: float,
    wrist_singularity: float,
    elbow_singularity: float,
    shoulder_singularity: float,
    t_base_world: NDArray[np.float64],
    t_tcp_flange: NDArray[np.float64],
) -> tuple[NDArray[np.float64], tuple[int, str, str] | None]:
    """The UR IK along a path of TCP poses ``(n, 7)`` from ``q_start`` ``(6,)`` (crate ``urstream``,
    module ``ik``; ``dh`` ``(4, 6)``: rows d, a, alpha, theta; ``t_base_world`` and ``t_tcp_flange`` the
    inverses of the base and tool transforms): the solutions ``(k, 6)`` before the first failing sample and
    ``(index, reason, message)`` of that failure, or None. Typed facade:
    :meth:`metadp_deploy.motion.ik.URKinematics.solve_path`."""

@final
class UrServoStream:
    """The UR servo stream of the ``urstream`` crate on its own OS thread; typed facade:
    :class:`metadp_deploy.robots.ur.native_stream.NativeServoStream`. Value errors raise ``ValueError``,
    commands the stream cannot take now (a fault hold, freedrive, no frame yet) ``RuntimeError``."""

    def __new__(
        cls,
        rt_fd: int,
        period: float,
        read_timeout_ms: int,
        poll_timeout_ms: int,
        lower: NDArray[np.float64],
        upper: NDArray[np.float64],
        max_step: NDArray[np.float64],
        realtime_priority: int | None,
        timer_slack_ns: int | None,
        spin_s: float,
        storm_late: int,
        storm_window: int,
        log_capacity: int,
        accepted_lengths: list[int],
    ) -> Self: ...
    def reset(self, q_now: NDArray[np.float64]) -> None: ...
    def servoj(self, q: NDArray[np.float64], t_call: float) -> None: ...
    def trajectory(self, times: NDArray[np.float64], q: NDArray[np.float64], t_call: float) -> int: ...
    def speedj(self, qd: NDArray[np.float64], t_call: float, deadline: float) -> None: ...
    def hold(self) -> None: ...
    def freedrive(self, on: bool) -> None: ...
    def end_freedrive(self) -> bool: ...
    def stop_program(self) -> None: ...
    def idle(self) -> None: ...
    def attach_reverse(self, fd: int) -> None: ...
    def detach_reverse(self) -> None: ...
    def stop(self) -> None: ...
    def join(self, timeout: float) -> bool: ...
    def mode(self) -> int: ...
    def sent_target(self) -> NDArray[np.float64] | None: ...
    def trajectory_progress(self) -> tuple[int, int] | None: ...
    def fault(self) -> str | None: ...
    def stats(self) -> dict[str, int]: ...
    def log_rows(self) -> NDArray[np.float64]: ...
    def clear_log(self, capacity: int | None = None) -> None: ...
    def log_capacity(self) -> int: ...
    def wait(
        self, after: int, timeout: float
    ) -> tuple[tuple[int, int, float, bytes] | None, list[tuple[str, str]], bool]: ...
