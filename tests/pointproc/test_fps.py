"""Farthest point sampling against the numpy reference: identical indices, tie rule, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from metadp_deploy import pointcloud as pc

from .reference import fps_numpy, scene_cloud


@pytest.mark.parametrize("method", ["bucket", "vanilla"])
@pytest.mark.parametrize(
    ("n", "k", "start"), [(1, 1, 0), (2, 2, 1), (50, 17, 3), (2000, 2000, 0), (20000, 512, 777)]
)
def test_identical_to_reference_on_tie_free_clouds(method: str, n: int, k: int, start: int) -> None:
    pts = np.random.default_rng(n).random((n, 3), dtype=np.float32)
    got = pc.farthest_point_sampling(pts, k, start, method=method)  # type: ignore[arg-type]
    np.testing.assert_array_equal(got, fps_numpy(pts, k, start))
    assert got.dtype == np.int64
    assert got[0] == start


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bucket_equals_vanilla_on_scene_clouds(seed: int) -> None:
    pts = scene_cloud(30000, seed)
    bucket = pc.farthest_point_sampling(pts, 1024, seed * 100)
    np.testing.assert_array_equal(bucket, pc.farthest_point_sampling(pts, 1024, seed * 100, method="vanilla"))
    np.testing.assert_array_equal(bucket[:256], fps_numpy(pts, 256, seed * 100))


@pytest.mark.parametrize("method", ["bucket", "vanilla"])
def test_exact_duplicates_follow_the_documented_tie_rule(method: str) -> None:
    # An integer grid, each point present three times: ties everywhere; more samples than distinct points.
    g = np.stack(np.meshgrid(np.arange(5), np.arange(4), np.arange(3), indexing="ij"), -1).reshape(-1, 3)
    pts = np.concatenate([g, g, g]).astype(np.float32)
    k = 80  # > 60 distinct points
    got = pc.farthest_point_sampling(pts, k, 7, method=method)  # type: ignore[arg-type]
    np.testing.assert_array_equal(got, fps_numpy(pts, k, 7))
    assert len(set(got[:60].tolist())) == 60  # all distinct points before any repeat
    assert len({tuple(p) for p in pts[got[:60]]}) == 60


def test_float64_and_non_contiguous_input() -> None:
    base = np.random.default_rng(3).random((3, 4000), dtype=np.float64)
    pts = base.T  # Fortran-ordered float64 view
    got = pc.farthest_point_sampling(pts, 100, 5)
    np.testing.assert_array_equal(got, fps_numpy(pts.astype(np.float32), 100, 5))


def test_nonfinite_points_raise_or_are_skipped() -> None:
    pts = np.random.default_rng(4).random((500, 3), dtype=np.float32)
    pts[[10, 20]] = np.nan
    pts[30, 1] = np.inf
    with pytest.raises(ValueError, match="point 10 is not finite"):
        pc.farthest_point_sampling(pts, 5)
    got = pc.farthest_point_sampling(pts, 497, 0, nonfinite="skip")
    assert not {10, 20, 30} & set(got.tolist())
    finite = np.setdiff1d(np.arange(500), [10, 20, 30])
    np.testing.assert_array_equal(got, finite[fps_numpy(pts[finite], 497, 0)])
    with pytest.raises(ValueError, match="number of valid points"):
        pc.farthest_point_sampling(pts, 498, nonfinite="skip")
    with pytest.raises(ValueError, match="not finite and cannot be the first"):
        pc.farthest_point_sampling(pts, 5, 20, nonfinite="skip")


def test_batched() -> None:
    pts = np.random.default_rng(5).random((4, 3000, 3), dtype=np.float32)
    got = pc.farthest_point_sampling_batched(pts, 64, 9)
    assert got.shape == (4, 64)
    for b in range(4):
        np.testing.assert_array_equal(got[b], fps_numpy(pts[b], 64, 9))
    pts[2, 5] = np.nan
    with pytest.raises(ValueError, match="batch element 2"):
        pc.farthest_point_sampling_batched(pts, 8)


@pytest.mark.parametrize(
    ("args", "kwargs", "exc", "match"),
    [
        ((np.zeros((10, 3), np.float32), 0), {}, ValueError, "k: expected k >= 1"),
        ((np.zeros((10, 3), np.float32), 11), {}, ValueError, r"k: expected k <= number of points \(10\)"),
        ((np.zeros((10, 3), np.float32), 2, 10), {}, ValueError, "start: expected 0 <= start < 10"),
        ((np.zeros((10, 3), np.float32), 2, -1), {}, ValueError, "start"),
        ((np.zeros((10, 2), np.float32), 2), {}, ValueError, r"points: expected shape \(N, 3\)"),
        ((np.zeros(30, np.float32), 2), {}, ValueError, r"points: expected shape \(N, 3\)"),
        ((np.zeros((10, 3), np.int32), 2), {}, TypeError, "dtype float32 or float64"),
        (([[0.0, 0.0, 0.0]], 1), {}, TypeError, "numpy array"),
        ((np.zeros((10, 3), np.float32), 2.0), {}, TypeError, "k: expected an int"),
        ((np.zeros((10, 3), np.float32), 2), {"method": "fast"}, ValueError, "method"),
        ((np.zeros((10, 3), np.float32), 2), {"nonfinite": "drop"}, ValueError, "nonfinite"),
    ],
)
def test_bad_input_is_named(
    args: tuple[object, ...], kwargs: dict[str, object], exc: type, match: str
) -> None:
    with pytest.raises(exc, match=match):
        pc.farthest_point_sampling(*args, **kwargs)  # type: ignore[arg-type]


def test_empty_cloud() -> None:
    with pytest.raises(ValueError, match="k: expected k <= number of points"):
        pc.farthest_point_sampling(np.zeros((0, 3), np.float32), 1)
