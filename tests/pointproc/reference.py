"""Plain numpy references for the pointproc kernels (used by the tests and by benches/bench_pointproc.py).

They follow the documented definitions step by step and are written for clarity, not speed, except
``fps_numpy`` (the structure-of-arrays, in-place baseline the benchmark compares against) and
``DepthRays`` (the tuned depth baseline with cached per-pixel world rays).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def fps_numpy(points: NDArray[np.float32], k: int, start: int = 0) -> NDArray[np.int64]:
    """Textbook FPS in float32: SoA arrays, in-place min-distance update, first-max ``np.argmax`` ties.

    The squared distance is ``(dx*dx + dy*dy) + dz*dz`` in float32, as pointproc documents.
    """
    p = np.asarray(points, np.float32)
    x, y, z = (np.ascontiguousarray(p[:, i]) for i in range(3))
    n = p.shape[0]
    dist = np.full(n, np.inf, np.float32)
    acc = np.empty(n, np.float32)
    tmp = np.empty(n, np.float32)
    out = np.empty(k, np.int64)
    cur = start
    for i in range(k):
        out[i] = cur
        np.subtract(x, x[cur], out=acc)
        np.multiply(acc, acc, out=acc)
        np.subtract(y, y[cur], out=tmp)
        np.multiply(tmp, tmp, out=tmp)
        np.add(acc, tmp, out=acc)
        np.subtract(z, z[cur], out=tmp)
        np.multiply(tmp, tmp, out=tmp)
        np.add(acc, tmp, out=acc)
        np.minimum(dist, acc, out=dist)
        cur = int(np.argmax(dist))
    return out


def depth_to_points_reference(
    depth: NDArray[np.uint16] | NDArray[np.float32],
    K: NDArray[np.float64],
    T: NDArray[np.float64],
    depth_scale: float,
    min_depth: float,
    max_depth: float,
    box: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
) -> NDArray[np.float64]:
    """Organized (H, W, 3) world map in float64, NaN where invalid or outside ``box`` (plain numpy)."""
    h, w = depth.shape
    z = depth.astype(np.float64) * depth_scale
    valid = np.isfinite(z) & (z > 0) & (z >= min_depth) & (z <= max_depth)
    if depth.dtype == np.uint16:
        valid &= depth != 0
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    yn = (v - cy) / fy
    xn = (u - cx - s * yn) / fx
    cam = np.stack([xn * z, yn * z, z], axis=-1)
    world = cam @ T[:3, :3].T + T[:3, 3]
    if box is not None:
        lo, hi = box
        valid &= np.all((world >= lo) & (world <= hi), axis=-1)
    world[~valid] = np.nan
    return world


class DepthRays:
    """Tuned numpy depth → world → crop baseline: per-pixel world rays cached once per camera.

    ``world = ray * z + t`` with ``ray = R @ [xn, yn, 1]``, then one boolean gather.
    """

    def __init__(self, K: NDArray[np.float64], T: NDArray[np.float64], h: int, w: int) -> None:
        v, u = np.mgrid[0:h, 0:w]
        xn = ((u - K[0, 2]) / K[0, 0]).ravel()
        yn = ((v - K[1, 2]) / K[1, 1]).ravel()
        rays = np.stack([xn, yn, np.ones_like(xn)], axis=0)
        r = (T[:3, :3] @ rays).astype(np.float32)
        self.rx, self.ry, self.rz = (np.ascontiguousarray(r[i]) for i in range(3))
        self.t = T[:3, 3].astype(np.float32)

    def compact(
        self, depth: NDArray[np.uint16], scale: float, lo: NDArray[np.float32], hi: NDArray[np.float32]
    ) -> NDArray[np.float32]:
        z = depth.ravel().astype(np.float32) * np.float32(scale)
        x = self.rx * z + self.t[0]
        y = self.ry * z + self.t[1]
        zz = self.rz * z + self.t[2]
        keep = (
            (z > 0)
            & (x >= lo[0])
            & (x <= hi[0])
            & (y >= lo[1])
            & (y <= hi[1])
            & (zz >= lo[2])
            & (zz <= hi[2])
        )
        return np.stack([x[keep], y[keep], zz[keep]], axis=1)


def voxel_reference(
    points: NDArray[np.float32], voxel: float, origin: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Centroids per voxel ``floor((p - origin) / voxel)``, ordered by voxel index (x, y, z)."""
    p = points.astype(np.float64)
    keys = np.floor((p - origin) / voxel).astype(np.int64)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    sums = np.zeros((uniq.shape[0], 3))
    np.add.at(sums, inverse.ravel(), p)
    counts = np.bincount(inverse.ravel(), minlength=uniq.shape[0])
    return sums / counts[:, None]


def scene_cloud(n: int, seed: int = 0) -> NDArray[np.float32]:
    """A tabletop-like cloud in a 1 × 1 × 0.6 m box: a plane, 6 boxes, 4 spheres, 1 mm noise, shuffled."""
    rng = np.random.default_rng(seed)
    parts = []
    n_plane = n // 2
    parts.append(np.column_stack([rng.uniform(0, 1, n_plane), rng.uniform(0, 1, n_plane), np.zeros(n_plane)]))
    n_box = (n - n_plane) // 2 // 6
    for _ in range(6):
        c = rng.uniform([0.1, 0.1, 0.05], [0.9, 0.9, 0.3])
        half = rng.uniform(0.02, 0.1, 3)
        pts = rng.uniform(-1, 1, (n_box, 3))
        axis = rng.integers(0, 3, n_box)
        pts[np.arange(n_box), axis] = np.sign(pts[np.arange(n_box), axis])
        parts.append(c + pts * half)
    n_sph = (n - n_plane - 6 * n_box) // 4
    for i in range(4):
        m = n_sph if i < 3 else n - n_plane - 6 * n_box - 3 * n_sph
        c = rng.uniform([0.1, 0.1, 0.1], [0.9, 0.9, 0.5])
        d = rng.normal(size=(m, 3))
        parts.append(c + 0.05 * d / np.linalg.norm(d, axis=1, keepdims=True))
    cloud = np.concatenate(parts) + rng.normal(0, 0.001, (n, 3))
    rng.shuffle(cloud)
    return cloud.astype(np.float32)
