"""Box crop and voxel downsampling against numpy references; thread pool; property tests (no crash)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from metadp_deploy import _pointproc
from metadp_deploy import pointcloud as pc

from .reference import voxel_reference


def test_crop_mask_matches_numpy(rng: np.random.Generator) -> None:
    pts = rng.uniform(-1, 1, (100_000, 3)).astype(np.float32)
    pts[::97] = np.nan
    lo, hi = np.array([-0.5, -0.2, 0.0]), np.array([0.5, 0.7, 0.9])
    want = np.all((pts >= lo.astype(np.float32)) & (pts <= hi.astype(np.float32)), axis=1)
    np.testing.assert_array_equal(pc.crop_box(pts, lo, hi), want)
    with pytest.raises(ValueError, match="box: empty on axis 2"):
        pc.crop_box(pts, lo, [1, 1, 0])
    with pytest.raises(ValueError, match=r"lo: expected shape \(3,\)"):
        pc.crop_box(pts, [0, 0], hi)


@pytest.mark.parametrize("voxel", [0.005, 0.01, 0.1])
def test_voxel_counts_and_centroids_match_reference(rng: np.random.Generator, voxel: float) -> None:
    pts = rng.uniform(0, 0.5, (20_000, 3)).astype(np.float32)
    origin = np.array([-0.0025, 0.001, 0.0], np.float32)
    got = pc.voxel_downsample(pts, voxel, origin=origin)
    want = voxel_reference(pts, voxel, origin.astype(np.float64))
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, atol=1e-6)
    # Default origin: the per-axis minimum of the points.
    np.testing.assert_allclose(
        pc.voxel_downsample(pts, voxel), voxel_reference(pts, voxel, pts.min(0).astype(np.float64)), atol=1e-6
    )


def test_voxel_bad_input_and_nonfinite(rng: np.random.Generator) -> None:
    pts = rng.random((100, 3), dtype=np.float32)
    pts[0] = np.nan
    assert pc.voxel_downsample(pts, 10.0).shape == (1, 3)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="voxel_size"):
            pc.voxel_downsample(pts, bad)
    with pytest.raises(ValueError, match="origin"):
        pc.voxel_downsample(pts, 0.1, origin=[np.nan, 0, 0])
    assert pc.voxel_downsample(np.zeros((0, 3), np.float32), 0.1).shape == (0, 3)


def test_thread_pool_size_does_not_change_results(rng: np.random.Generator) -> None:
    depth = rng.integers(0, 2000, (120, 160)).astype(np.uint16)
    k = np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])
    results = []
    try:
        for n in (1, 2, 3):
            pc.set_num_threads(n)
            assert pc.get_num_threads() == n
            results.append(pc.depth_to_points(depth, k, np.eye(4)).points)
    finally:
        pc.set_num_threads(None)
    for r in results[1:]:
        np.testing.assert_array_equal(r, results[0])
    with pytest.raises(ValueError, match="non-negative"):
        pc.set_num_threads(-1)


def test_buffer_reuse_parks_large_blocks_and_never_changes_results(rng: np.random.Generator) -> None:
    pts = rng.uniform(-1, 1, (60_000, 3)).astype(np.float32)  # ~3 MB of FPS tree buffers
    want = pc.farthest_point_sampling(pts, 300, method="vanilla")
    try:
        pc.set_buffer_reuse(True)
        first = pc.farthest_point_sampling(pts, 300)
        on, parked = _pointproc.buffer_reuse()
        assert on and parked >= 4 * 256 * 1024  # the tree's arrays were parked after the call
        again = pc.farthest_point_sampling(pts, 300)  # served from the parked blocks
        pc.set_buffer_reuse(False)
        assert _pointproc.buffer_reuse() == (False, 0)  # parked blocks handed back at once
        off = pc.farthest_point_sampling(pts, 300)
        assert _pointproc.buffer_reuse() == (False, 0)
    finally:
        pc.set_buffer_reuse(True)
    for r in (first, again, off):
        np.testing.assert_array_equal(r, want)
    with pytest.raises(TypeError, match="on: expected a bool"):
        pc.set_buffer_reuse(1)  # type: ignore[arg-type]


def test_native_module_rejects_bad_layouts_without_crashing() -> None:
    # Called directly (bypassing the facade), the binding still validates instead of panicking.
    k = np.eye(3)
    with pytest.raises(ValueError, match="C-contiguous"):
        _pointproc.depth_to_points_organized(
            np.zeros((4, 4), np.uint16).T[::2], k, np.eye(4), 0.001, 0.0, 1.0
        )
    with pytest.raises(ValueError, match=r"expected shape \(N, 3\)"):
        _pointproc.crop_box(np.zeros((4, 2), np.float32), np.zeros(3, np.float32), np.ones(3, np.float32))
    with pytest.raises(ValueError, match="expected 3 values"):
        _pointproc.crop_box(np.zeros((4, 3), np.float32), np.zeros(2, np.float32), np.ones(3, np.float32))
    with pytest.raises(TypeError):
        _pointproc.farthest_point_sampling(np.zeros((4, 3), np.float64), 1, 0, True, False)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="frames"):
        _pointproc.merge_frames([], [], [], [], 0.0, 1.0)


finite = st.floats(-1e3, 1e3, width=32)
any_float = st.floats(width=32, allow_nan=True, allow_infinity=True)


@given(
    pts=hnp.arrays(np.float32, st.tuples(st.integers(0, 60), st.just(3)), elements=any_float),
    k=st.integers(-2, 70),
    start=st.integers(-2, 70),
    skip=st.booleans(),
    bucket=st.booleans(),
)
def test_fps_never_crashes(pts: np.ndarray, k: int, start: int, skip: bool, bucket: bool) -> None:
    try:
        idx = pc.farthest_point_sampling(
            pts, k, start, method="bucket" if bucket else "vanilla", nonfinite="skip" if skip else "raise"
        )
    except ValueError:
        return
    assert idx.shape == (k,) and idx[0] == start
    assert np.all(np.isfinite(pts[idx]))


@given(
    pts=hnp.arrays(np.float32, st.tuples(st.integers(1, 300), st.just(3)), elements=finite),
    k=st.integers(1, 300),
)
def test_fps_bucket_equals_vanilla_property(pts: np.ndarray, k: int) -> None:
    k = min(k, pts.shape[0])
    np.testing.assert_array_equal(
        pc.farthest_point_sampling(pts, k), pc.farthest_point_sampling(pts, k, method="vanilla")
    )


@given(
    depth=hnp.arrays(np.uint16, st.tuples(st.integers(1, 12), st.integers(1, 12))),
    kvals=hnp.arrays(np.float64, (3, 3), elements=st.floats(allow_nan=True, allow_infinity=True, width=64)),
    tvals=hnp.arrays(np.float64, (4, 4), elements=st.floats(-10, 10)),
    lo=hnp.arrays(np.float32, (3,), elements=any_float),
    organized=st.booleans(),
)
def test_depth_never_crashes(
    depth: np.ndarray, kvals: np.ndarray, tvals: np.ndarray, lo: np.ndarray, organized: bool
) -> None:
    try:
        pc.depth_to_points(depth, kvals, tvals, box=(lo, lo + 1), organized=organized)  # type: ignore[call-overload]
    except ValueError:
        return


@given(
    pts=hnp.arrays(np.float32, st.tuples(st.integers(0, 50), st.just(3)), elements=any_float),
    voxel=st.floats(allow_nan=True, allow_infinity=True),
)
def test_voxel_never_crashes(pts: np.ndarray, voxel: float) -> None:
    try:
        out = pc.voxel_downsample(pts, voxel)
    except ValueError:
        return
    assert out.ndim == 2 and out.shape[1] == 3


def test_every_kernel_level_gives_identical_results(rng: np.random.Generator) -> None:
    pts = rng.random((30_000, 3), dtype=np.float32)
    depth = rng.integers(0, 3000, (96, 128)).astype(np.uint16)
    k = np.array([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])
    box = (np.array([-1.0, -1.0, 0.5]), np.array([1.0, 0.5, 2.5]))
    results = []
    try:
        for level in ("baseline", "avx2", "avx512"):
            _pointproc.set_max_kernel(level)
            results.append(
                (
                    pc.farthest_point_sampling(pts, 500),
                    pc.depth_to_points(depth, k, np.eye(4), box=box).points,
                    pc.depth_to_points(depth, k, np.eye(4), box=box, organized=True),
                )
            )
    finally:
        _pointproc.set_max_kernel("avx512")
    for fps_i, compact, organized in results[1:]:
        np.testing.assert_array_equal(fps_i, results[0][0])
        np.testing.assert_array_equal(compact, results[0][1])
        np.testing.assert_array_equal(organized, results[0][2])
    with pytest.raises(ValueError, match="kernel"):
        _pointproc.set_max_kernel("sse9")


def test_thread_pool_works_in_a_forked_child(rng: np.random.Generator) -> None:
    # A DataLoader worker is a fork of a process that already used the pool: it must not hang.
    import multiprocessing as mp

    pts = rng.random((5000, 3), dtype=np.float32)
    want = pc.farthest_point_sampling_batched(pts[None].repeat(2, 0), 32)  # uses the parent's pool
    ctx = mp.get_context("fork")
    with ctx.Pool(1) as pool:
        job = pool.apply_async(pc.farthest_point_sampling_batched, (pts[None].repeat(2, 0), 32))
        got = job.get(timeout=60)
    np.testing.assert_array_equal(got, want)
