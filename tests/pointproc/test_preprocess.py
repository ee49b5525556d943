"""Native observation preprocessing (``observation.observation_inputs`` → ``pointproc.preprocess_frames``)
against the numpy/torch path it replaced (``tests/pointproc/observation_reference.py``).

Tolerances: RGB and world XYZ are bit-identical to the old path (same arithmetic, same order); XYZ
normalised into the workspace cube is within 1e-6 of ``Workspace.normalize`` (torch), NaN in the same
places everywhere.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from numpy.typing import NDArray

from metadp_deploy.observation import CameraImages, ObservationConfig, camera_inputs, observation_inputs

from .observation_reference import camera_inputs_reference, observation_reference


def _rotation(rng: np.random.Generator) -> NDArray[np.float64]:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _frame(
    rng: np.random.Generator,
    h: int,
    w: int,
    *,
    kind: str = "u16",
    name: str = "cam",
) -> CameraImages:
    """A random RGB-D frame with holes (0 / NaN / negative) and depths beyond the valid range."""
    K = np.array(
        [
            [rng.uniform(100, 800), rng.choice([0.0, rng.uniform(-2, 2)]), rng.uniform(0, w)],
            [0.0, rng.uniform(100, 800), rng.uniform(0, h)],
            [0.0, 0.0, 1.0],
        ]
    )
    T = np.eye(4)
    T[:3, :3] = _rotation(rng)
    T[:3, 3] = rng.uniform(-1, 1, 3)
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    if kind == "points":
        pts = rng.normal(size=(h, w, 3)).astype(np.float32)
        pts[rng.random((h, w)) < 0.1] = np.nan
        return CameraImages(rgb, K, T, None, 1.0, pts, name)
    if kind == "u16":
        depth: NDArray[np.generic] = rng.integers(0, 6000, (h, w), dtype=np.uint16)
        depth[rng.random((h, w)) < 0.15] = 0
        return CameraImages(rgb, K, T, depth, float(rng.choice([0.001, 0.00025, 0.0005])), None, name)
    d = rng.uniform(-0.5, 6.0, (h, w)).astype(np.float32)
    d[rng.random((h, w)) < 0.1] = np.nan
    d[rng.random((h, w)) < 0.05] = 0.0
    d[rng.random((h, w)) < 0.02] = np.inf
    return CameraImages(rgb, K, T, d, 1.0, None, name)


def _check(
    got: tuple[NDArray[np.float32], NDArray[np.float32]],
    want: tuple[NDArray[np.float32], NDArray[np.float32]],
    *,
    normalised: bool,
) -> None:
    assert got[0].dtype == np.float32 and got[1].dtype == np.float32
    assert got[0].shape == want[0].shape and got[1].shape == want[1].shape
    assert got[0].flags.c_contiguous and got[1].flags.c_contiguous
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(np.isnan(got[1]), np.isnan(want[1]))
    if normalised:
        np.testing.assert_allclose(got[1], want[1], rtol=0, atol=1e-6, equal_nan=True)
    else:
        np.testing.assert_array_equal(got[1], want[1])


@given(
    seed=st.integers(0, 2**32 - 1),
    size=st.sampled_from([(8, 8), (16, 24), (32, 32), (24, 16)]),
    fit=st.sampled_from(["crop", "resize"]),
    kinds=st.lists(st.sampled_from(["u16", "f32", "points"]), min_size=1, max_size=4),
    normalise=st.booleans(),
    depth_range=st.sampled_from([(0.0, 10.0), (0.3, 2.5), (1.0, 1.5)]),
)
def test_equals_the_numpy_path(
    seed: int,
    size: tuple[int, int],
    fit: str,
    kinds: list[str],
    normalise: bool,
    depth_range: tuple[float, float],
) -> None:
    """Random frames of several resolutions per call (larger, equal, and — resize only — smaller than the
    model's), 1-4 cameras, uint16 / float32 depth with holes and out-of-range values, stored points."""
    rng = np.random.default_rng(seed)
    config = ObservationConfig(image_size=size, fit=fit, min_depth=depth_range[0], max_depth=depth_range[1])  # type: ignore[arg-type]
    frames = []
    for i, kind in enumerate(kinds):
        if fit == "crop":
            h, w = size[0] + int(rng.integers(0, 9)), size[1] + int(rng.integers(0, 9))
        else:
            h, w = int(rng.integers(3, 2 * size[0])), int(rng.integers(3, 2 * size[1]))
        frames.append(_frame(rng, h, w, kind=kind, name=f"cam{i}"))
    ws = None
    if normalise:
        lo = rng.uniform(-2, 0, 3)
        ws = (lo, lo + rng.uniform(0.5, 3, 3))
    _check(
        observation_inputs(frames, config, workspace=ws),
        observation_reference(frames, config, ws),
        normalised=normalise,
    )


@pytest.mark.parametrize(
    ("frame_hw", "fit"),
    [((480, 640), "crop"), ((480, 640), "resize"), ((256, 256), "crop"), ((720, 1280), "resize")],
)
def test_camera_resolutions(frame_hw: tuple[int, int], fit: str) -> None:
    """Real camera resolutions to the paper's 256×256 (crop of 640×480; resize of 640×480 and 1280×720)."""
    rng = np.random.default_rng(7)
    config = ObservationConfig(image_size=(256, 256), fit=fit, min_depth=0.1, max_depth=3.0)  # type: ignore[arg-type]
    f = _frame(rng, *frame_hw, kind="u16")
    got = camera_inputs(f.rgb, f.depth, f.K, f.T_world_cam, config, depth_scale=f.depth_scale)
    want = camera_inputs_reference(f.rgb, f.depth, f.K, f.T_world_cam, config, depth_scale=f.depth_scale)
    _check(got, want, normalised=False)
    assert np.isfinite(got[1]).any() and np.isnan(got[1]).any()


def test_non_contiguous_and_float64_inputs() -> None:
    """Views (a slice of a larger frame) and float64 stored points are accepted and copied as needed."""
    rng = np.random.default_rng(3)
    f = _frame(rng, 40, 50, kind="u16")
    config = ObservationConfig(image_size=(16, 16), fit="crop")
    big_rgb = np.zeros((40, 100, 3), np.uint8)
    big_rgb[:, ::2] = f.rgb
    view = CameraImages(big_rgb[:, ::2], f.K, f.T_world_cam, f.depth, f.depth_scale, None, "v")
    _check(observation_inputs([view], config), observation_reference([f], config), normalised=False)
    p = _frame(rng, 20, 20, kind="points")
    p64 = CameraImages(p.rgb, p.K, p.T_world_cam, None, 1.0, p.points.astype(np.float64), "p")  # type: ignore[union-attr]
    _check(observation_inputs([p64], config), observation_reference([p], config), normalised=False)


def test_errors_name_the_camera() -> None:
    rng = np.random.default_rng(0)
    config = ObservationConfig(image_size=(32, 32), fit="crop")
    small = _frame(rng, 20, 40, name="wrist")
    with pytest.raises(ValueError, match="camera 'wrist': frame 20x40 is smaller than the model's 32x32"):
        observation_inputs([_frame(rng, 40, 40), small], config)
    f = _frame(rng, 40, 40, name="front")
    with pytest.raises(ValueError, match="camera 'front': no depth and no world points"):
        observation_inputs([CameraImages(f.rgb, f.K, f.T_world_cam, camera="front")], config)
    bad_k = f.K.copy()
    bad_k[0, 0] = -1.0
    with pytest.raises(ValueError, match='camera "front": K: expected positive focal lengths'):
        observation_inputs(
            [CameraImages(f.rgb, bad_k, f.T_world_cam, f.depth, f.depth_scale, None, "front")], config
        )
    bad_t = f.T_world_cam.copy()
    bad_t[0, 0] = 3.0
    with pytest.raises(ValueError, match="T_world_cam: the rotation block is not orthonormal"):
        observation_inputs([CameraImages(f.rgb, f.K, bad_t, f.depth, f.depth_scale, None, "front")], config)
    with pytest.raises(ValueError, match="depth: expected shape"):
        observation_inputs(
            [CameraImages(f.rgb, f.K, f.T_world_cam, np.zeros((10, 40), np.uint16), 0.001, None, "front")],
            config,
        )
    depth = np.ones((40, 40), np.float32)
    with pytest.raises(ValueError, match=r"float32 depth is in metres and needs depth_scale=1\.0"):
        observation_inputs([CameraImages(f.rgb, f.K, f.T_world_cam, depth, 0.001, None, "front")], config)
    with pytest.raises(ValueError, match="rgb: expected a"):
        observation_inputs(
            [CameraImages(f.rgb[..., 0], f.K, f.T_world_cam, f.depth, 0.001, None, "x")], config
        )
    with pytest.raises(ValueError, match="workspace: expected finite 3-vectors lo < hi"):
        observation_inputs([f], config, workspace=(np.zeros(3), np.array([1.0, 0.0, 1.0])))
    with pytest.raises(ValueError, match="at least one camera"):
        observation_inputs([], config)


def _longest_pause_during(call: Callable[[], object]) -> tuple[float, float]:
    """``(longest gap between the ticks of a Python thread while call runs, the call's duration)``, s."""
    gaps: list[float] = []
    stop = threading.Event()

    def tick() -> None:
        last = time.perf_counter()
        while not stop.is_set():
            now = time.perf_counter()
            gaps.append(now - last)
            last = now

    worker = threading.Thread(target=tick)
    worker.start()
    try:
        time.sleep(0.02)
        gaps.clear()
        t0 = time.perf_counter()
        call()
        duration = time.perf_counter() - t0
    finally:
        stop.set()
        worker.join()
    return max(gaps), duration


@pytest.mark.slow
def test_releases_the_gil() -> None:
    """A Python thread keeps running while a large native call works: the longest pause between its ticks
    is under a quarter of the call (were the GIL held, it would be at least the whole native part, on every
    try; a loaded host may deschedule the ticking thread once, hence up to three tries)."""
    rng = np.random.default_rng(1)
    frames = [_frame(rng, 960, 1280, kind="u16", name=f"c{i}") for i in range(8)]
    config = ObservationConfig(image_size=(960, 1280), fit="resize")
    observation_inputs(frames, config)  # warm
    seen = []
    for _ in range(3):
        pause, call = _longest_pause_during(lambda: observation_inputs(frames, config))
        assert call > 0.02, f"the call is too short ({call * 1e3:.1f} ms) to tell"
        seen.append((round(pause * 1e3, 1), round(call * 1e3, 1)))
        if pause < 0.25 * call:
            return
    raise AssertionError(f"the GIL looks held: (longest pause, call) ms per try: {seen}")
