"""Depth → world points against the numpy reference; several frames; image crop; bad input."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from metadp_deploy import pointcloud as pc

from .reference import depth_to_points_reference


def _pose(rng: np.random.Generator) -> NDArray[np.float64]:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    t = np.eye(4)
    t[:3, :3] = q
    t[:3, 3] = rng.uniform(-1, 1, 3)
    return t


K = np.array([[525.0, 0.0, 319.5], [0.0, 520.0, 239.5], [0.0, 0.0, 1.0]])


def _depth_u16(rng: np.random.Generator, h: int = 48, w: int = 64) -> NDArray[np.uint16]:
    d = rng.integers(300, 3000, (h, w)).astype(np.uint16)
    d[rng.random((h, w)) < 0.1] = 0
    return d


def test_organized_matches_reference_uint16(rng: np.random.Generator) -> None:
    depth = _depth_u16(rng)
    k = K.copy()
    k[0, 2], k[1, 2] = 31.5, 23.5
    t = _pose(rng)
    got = pc.depth_to_points(depth, k, t, 0.001, min_depth=0.4, max_depth=2.5, organized=True)
    want = depth_to_points_reference(depth, k, t, 0.001, 0.4, 2.5)
    assert got.shape == (48, 64, 3) and got.dtype == np.float32
    np.testing.assert_array_equal(np.isnan(got[..., 0]), np.isnan(want[..., 0]))
    ok = ~np.isnan(want[..., 0])
    np.testing.assert_allclose(got[ok], want[ok], atol=1e-6, rtol=0)


def test_float32_depth_and_skew(rng: np.random.Generator) -> None:
    depth = rng.uniform(0.2, 2.0, (30, 40)).astype(np.float32)
    depth[0, :5] = np.nan
    depth[1, :5] = 0.0
    depth[2, :5] = -1.0
    k = np.array([[400.0, 2.5, 20.0], [0.0, 410.0, 15.0], [0.0, 0.0, 1.0]])
    t = _pose(rng)
    got = pc.depth_to_points(depth, k, t, 1.0, organized=True)
    want = depth_to_points_reference(depth, k, t, 1.0, 0.0, 10.0)
    np.testing.assert_array_equal(np.isnan(got[..., 0]), np.isnan(want[..., 0]))
    ok = ~np.isnan(want[..., 0])
    np.testing.assert_allclose(got[ok], want[ok], atol=1e-6, rtol=0)
    assert np.isnan(got[:3, :5]).all()


def test_compact_with_box_and_rgb(rng: np.random.Generator) -> None:
    depth = _depth_u16(rng)
    t = _pose(rng)
    rgb = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    want = depth_to_points_reference(depth, K, t, 0.001, 0.0, 10.0)
    ok = ~np.isnan(want[..., 0])
    centre = np.median(want[ok], axis=0)
    lo, hi = centre - 0.3, centre + 0.3
    cloud = pc.depth_to_points(depth, K, t, box=(lo, hi), rgb=rgb)
    flat = want.reshape(-1, 3)
    inside = ok.ravel() & np.all((flat >= lo) & (flat <= hi), axis=1)
    # Points within 1 µm of a face may flip with the order of operations: compare away from the faces.
    margin = np.min(np.abs(np.concatenate([flat - lo, flat - hi], axis=1)), axis=1) > 1e-6
    got_set = set(cloud.pixel_indices.tolist())
    for i in np.nonzero(margin & ok.ravel())[0]:
        assert (i in got_set) == bool(inside[i])
    np.testing.assert_allclose(cloud.points, flat[cloud.pixel_indices], atol=1e-6)
    assert cloud.colors is not None
    np.testing.assert_array_equal(cloud.colors, rgb.reshape(-1, 3)[cloud.pixel_indices])
    assert np.all(np.diff(cloud.pixel_indices) > 0)
    # The organized form marks the same pixels.
    org = pc.depth_to_points(depth, K, t, box=(lo, hi), organized=True)
    np.testing.assert_array_equal(np.nonzero(~np.isnan(org[..., 0]).ravel())[0], cloud.pixel_indices)


def test_merge_frames_equals_concatenation(rng: np.random.Generator) -> None:
    frames = []
    for i in range(4):
        d = _depth_u16(rng, 32 + i, 40)
        k = K.copy()
        k[0, 2], k[1, 2] = 19.5, 15.5
        frames.append(
            pc.CameraFrame(d, k, _pose(rng), 0.001, rng.integers(0, 255, (*d.shape, 3), dtype=np.uint8))
        )
    box = (np.full(3, -1.5), np.full(3, 1.5))
    merged = pc.merge_frames(frames, box=box)
    singles = [
        pc.depth_to_points(f.depth, f.K, f.T_world_cam, f.depth_scale, box=box, rgb=f.rgb) for f in frames
    ]
    np.testing.assert_array_equal(merged.points, np.concatenate([s.points for s in singles]))
    np.testing.assert_array_equal(merged.pixel_indices, np.concatenate([s.pixel_indices for s in singles]))
    np.testing.assert_array_equal(merged.camera_indices, np.repeat(np.arange(4), [len(s) for s in singles]))
    assert merged.colors is not None
    np.testing.assert_array_equal(
        merged.colors, np.concatenate([s.colors for s in singles if s.colors is not None])
    )


def test_crop_frame_adjusts_intrinsics(rng: np.random.Generator) -> None:
    rgb = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    depth = _depth_u16(rng, 480, 640)
    rgb_c, depth_c, k2 = pc.crop_frame(rgb, depth, K, (256, 256))
    assert rgb_c is not None and depth_c is not None
    assert rgb_c.shape == (256, 256, 3) and depth_c.shape == (256, 256)
    np.testing.assert_array_equal(depth_c, depth[112:368, 192:448])
    assert k2[0, 2] == pytest.approx(319.5 - 192) and k2[1, 2] == pytest.approx(239.5 - 112)
    # The same pixel back-projects to the same world point through either K.
    t = _pose(rng)
    full = pc.depth_to_points(depth, K, t, organized=True)
    crop = pc.depth_to_points(depth_c, k2, t, organized=True)
    np.testing.assert_allclose(crop, full[112:368, 192:448], atol=1e-6)
    _, _, k3 = pc.crop_frame(None, depth, K, (100, 200), top_left=(10, 20))
    assert (k3[0, 2], k3[1, 2]) == (319.5 - 20, 239.5 - 10)
    with pytest.raises(ValueError, match="does not fit"):
        pc.crop_frame(rgb, depth, K, (256, 256), top_left=(300, 0))
    with pytest.raises(ValueError, match="size"):
        pc.crop_frame(rgb, depth, K, (500, 256))


def _bad_pose() -> NDArray[np.float64]:
    t = np.eye(4)
    t[0, 0] = 1.1
    return t


@pytest.mark.parametrize(
    ("depth", "k", "t", "kwargs", "exc", "match"),
    [
        (np.zeros((4, 4), np.int32), K, np.eye(4), {}, TypeError, "uint16 .* or float32"),
        (np.zeros((4, 4, 1), np.uint16), K, np.eye(4), {}, ValueError, r"depth: expected shape \(H, W\)"),
        (np.zeros((0, 4), np.uint16), K, np.eye(4), {}, ValueError, "non-empty"),
        (np.zeros((4, 4), np.uint16), K[:2], np.eye(4), {}, ValueError, r"K: expected shape \(3, 3\)"),
        (
            np.zeros((4, 4), np.uint16),
            np.full((3, 3), np.nan),
            np.eye(4),
            {},
            ValueError,
            "K: expected finite",
        ),
        (np.zeros((4, 4), np.uint16), -K, np.eye(4), {}, ValueError, "positive focal"),
        (np.zeros((4, 4), np.uint16), K, np.eye(3), {}, ValueError, r"T_world_cam: expected shape \(4, 4\)"),
        (np.zeros((4, 4), np.uint16), K, _bad_pose(), {}, ValueError, "not orthonormal"),
        (
            np.zeros((4, 4), np.uint16),
            K,
            np.full((4, 4), np.inf),
            {},
            ValueError,
            "T_world_cam: expected finite",
        ),
        (
            np.zeros((4, 4), np.float32),
            K,
            np.eye(4),
            {"depth_scale": 0.001},
            ValueError,
            "needs depth_scale=1.0",
        ),
        (np.zeros((4, 4), np.uint16), K, np.eye(4), {"depth_scale": -1.0}, ValueError, "depth_scale"),
        (
            np.zeros((4, 4), np.uint16),
            K,
            np.eye(4),
            {"min_depth": 2.0, "max_depth": 1.0},
            ValueError,
            "min_depth",
        ),
        (
            np.zeros((4, 4), np.uint16),
            K,
            np.eye(4),
            {"box": ([0, 0, 0], [1, 0, 1])},
            ValueError,
            "box: empty",
        ),
        (np.zeros((4, 4), np.uint16), K, np.eye(4), {"box": ([0, 0], [1, 1])}, ValueError, "box lo"),
        (np.zeros((4, 4), np.uint16), np.diag([1e-38, 500.0, 1.0]), np.eye(4), {}, ValueError, "too oblique"),
        (np.zeros((4, 4), np.uint16), K, np.eye(4), {"max_depth": 1e13}, ValueError, "max_depth"),
        (
            np.zeros((4, 4), np.uint16),
            K,
            np.array([[1.0, 0, 0, 2e12], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
            {},
            ValueError,
            "translation",
        ),
        (
            np.zeros((4, 4), np.uint16),
            K,
            np.eye(4),
            {"rgb": np.zeros((4, 4, 3), np.float32)},
            TypeError,
            "uint8",
        ),
        (
            np.zeros((4, 4), np.uint16),
            K,
            np.eye(4),
            {"rgb": np.zeros((4, 5, 3), np.uint8)},
            ValueError,
            "match",
        ),
    ],
)
def test_bad_input_is_named(
    depth: NDArray[np.generic],
    k: NDArray[np.float64],
    t: NDArray[np.float64],
    kwargs: dict[str, object],
    exc: type,
    match: str,
) -> None:
    with pytest.raises(exc, match=match):
        pc.depth_to_points(depth, k, t, **kwargs)  # type: ignore[arg-type, call-overload]


def test_merge_frames_bad_input(rng: np.random.Generator) -> None:
    with pytest.raises(ValueError, match="non-empty sequence"):
        pc.merge_frames([])
    good = pc.CameraFrame(_depth_u16(rng), K, np.eye(4))
    bad = pc.CameraFrame(_depth_u16(rng), K, _bad_pose())
    with pytest.raises(ValueError, match=r"frames\[1\]\.T_world_cam"):
        pc.merge_frames([good, bad])
    with pytest.raises(TypeError, match=r"frames\[0\]"):
        pc.merge_frames(["depth"])  # type: ignore[list-item]
