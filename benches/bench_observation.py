"""Observation preprocessing: the native one-call path against the numpy/torch path it replaced.

Run:  python benches/bench_observation.py [--rounds 5] [--reps 20] [--threads 2] [--out FILE.md]

Per camera count (1 and 4) and fit (the paper's centre crop of 640×480 to 256×256, and a nearest resize of
640×480 to 256×256), RealSense-like uint16 depth with holes, timed interleaved round by round on the same
frames:

- ``numpy (old)``: ``tests/pointproc/observation_reference.py``: the pre-native ``camera_inputs`` per camera
  (numpy crop copy / gather, pointproc's organized depth map, transposes, RGB × 1/255), then ``np.stack``;
- ``native``: ``observation.observation_inputs`` (one ``pointproc.preprocess_frames`` call): what the
  dataset and the predictor run;
- ``numpy (old) + torch normalise``: the old path, then the policy's ``Workspace.normalize`` (torch), as
  ``MetaDPPolicy.predict`` does to the point maps;
- ``native, normalisation fused``: ``observation_inputs(..., workspace=(lo, hi))``: the same result in the
  one native pass.

Each row is checked against the reference before it is timed. Reported: the median of the per-round
medians (ms per call) and the same-round ratio to the old path of the same output.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import torch

from metadp_deploy import pointcloud
from metadp_deploy.observation import CameraImages, ObservationConfig, observation_inputs
from metadp_deploy.policy.normalization import Workspace


def _load_reference() -> ModuleType:
    path = Path(__file__).resolve().parents[1] / "tests" / "pointproc" / "observation_reference.py"
    spec = importlib.util.spec_from_file_location("observation_reference", path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {path}")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


ref = _load_reference()

LO = np.array([-0.3, -0.5, -0.05])
HI = np.array([0.6, 0.5, 0.8])


def _frames(n: int, rng: np.random.Generator) -> list[CameraImages]:
    out = []
    for i in range(n):
        depth = rng.integers(300, 2500, (480, 640), dtype=np.uint16)
        depth[rng.random((480, 640)) < 0.05] = 0
        K = np.array([[610.0, 0.0, 321.3], [0.0, 610.0, 238.7], [0.0, 0.0, 1.0]])
        T = np.eye(4)
        a = 0.4 + 0.3 * i
        T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        T[:3, 3] = [0.1 * i, -0.2, 0.9]
        rgb = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
        out.append(CameraImages(rgb, K, T, depth, 0.001, None, f"cam{i}"))
    return out


def _median_ms(fn: Callable[[], Any], reps: int) -> float:
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2, help="pointproc pool and torch threads")
    ap.add_argument("--out", type=Path, help="also write the markdown table here")
    args = ap.parse_args()
    pointcloud.set_num_threads(args.threads)
    torch.set_num_threads(args.threads)
    ws = Workspace(LO.tolist(), HI.tolist())
    rng = np.random.default_rng(0)
    load0 = os.getloadavg()
    cases: list[tuple[str, int, ObservationConfig, list[CameraImages]]] = []
    for fit in ("crop", "resize"):
        for n in (1, 4):
            cfg = ObservationConfig(image_size=(256, 256), fit=fit, min_depth=0.1, max_depth=3.0)  # type: ignore[arg-type]
            cases.append((fit, n, cfg, _frames(n, rng)))

    def runners(cfg: ObservationConfig, frames: list[CameraImages]) -> dict[str, Callable[[], Any]]:
        def old() -> Any:
            return ref.observation_reference(frames, cfg)

        def native() -> Any:
            return observation_inputs(frames, cfg)

        def old_normalised() -> Any:
            rgb, xyz = ref.observation_reference(frames, cfg)
            return rgb, ws.normalize(torch.from_numpy(xyz), dim=-3).numpy()

        def fused() -> Any:
            return observation_inputs(frames, cfg, workspace=(LO, HI))

        return {
            "numpy (old)": old,
            "native": native,
            "numpy (old) + torch normalise": old_normalised,
            "native, normalisation fused": fused,
        }

    baseline = {
        "numpy (old)": "numpy (old)",
        "native": "numpy (old)",
        "numpy (old) + torch normalise": "numpy (old) + torch normalise",
        "native, normalisation fused": "numpy (old) + torch normalise",
    }

    # Check every path against the reference first.
    for _fit, _n, cfg, frames in cases:
        paths = runners(cfg, frames)
        for name, fn in paths.items():
            got, want = fn(), paths[baseline[name]]()
            np.testing.assert_array_equal(got[0], want[0], err_msg=name)
            np.testing.assert_allclose(got[1], want[1], rtol=0, atol=1e-6, equal_nan=True, err_msg=name)
    times: dict[tuple[str, int, str], list[float]] = {}
    ratios: dict[tuple[str, int, str], list[float]] = {}
    for _ in range(args.rounds):
        for fit, n, cfg, frames in cases:
            row = {name: _median_ms(fn, args.reps) for name, fn in runners(cfg, frames).items()}
            for name, ms in row.items():
                times.setdefault((fit, n, name), []).append(ms)
                ratios.setdefault((fit, n, name), []).append(row[baseline[name]] / ms)
    load1 = os.getloadavg()
    lines = [
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}, torch {torch.__version__}, pointproc pool {args.threads} "
        f"threads, torch {args.threads} threads; load average {load0[0]:.1f} before, {load1[0]:.1f} after; "
        f"{args.rounds} rounds × {args.reps} calls (median of round medians).",
        "",
        "| fit (640×480 → 256²) | cameras | path | ms per call | same-round speed-up vs the old row above |",
        "|---|---|---|---|---|",
    ]
    for (fit, n, name), ms in times.items():
        r = ratios[(fit, n, name)]
        lines.append(
            f"| {fit} | {n} | {name} | {statistics.median(ms):.2f} | "
            f"{statistics.median(r):.2f}× ({min(r):.2f}–{max(r):.2f}) |"
        )
    text = "\n".join(lines)
    sys.stdout.write(text + "\n")
    if args.out:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
