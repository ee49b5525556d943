"""Benchmark pointproc against numpy baselines and fpsample, side by side in one run.

Run:  python benches/bench_pointproc.py [--quick] [--threads N] [--out FILE.md]

Prints a markdown table of medians (ms) and ratios; every FPS row is checked for identical indices against
the numpy reference (the textbook definition) before it is timed.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import resource
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from metadp_deploy import _pointproc
from metadp_deploy import pointcloud as pc


def _load_reference() -> ModuleType:
    path = Path(__file__).resolve().parents[1] / "tests" / "pointproc" / "reference.py"
    spec = importlib.util.spec_from_file_location("pointproc_reference", path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {path}")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


ref = _load_reference()


def median_ms(fn: Callable[[], Any], repeat: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def scene_depth(h: int, w: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A tabletop seen from 45° above: a plane at z=0 with boxes on it, as uint16 mm, plus K and T."""
    rng = np.random.default_rng(seed)
    f = 0.9 * w
    k = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    # Camera at (0, -0.8, 0.8) looking at the origin.
    eye, target = np.array([0.0, -0.8, 0.8]), np.zeros(3)
    zc = (target - eye) / np.linalg.norm(target - eye)
    xc = np.cross(zc, [0, 0, 1.0])
    xc /= np.linalg.norm(xc)
    yc = np.cross(zc, xc)
    t = np.eye(4)
    t[:3, :3] = np.column_stack([xc, yc, zc])
    t[:3, 3] = eye
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u - k[0, 2]) / f, (v - k[1, 2]) / f, np.ones_like(u)], -1) @ t[:3, :3].T
    depth = np.full((h, w), np.inf)
    # Ground plane z = 0 (depth along the optical axis = ray parameter, since ray z_cam = 1).
    s = -eye[2] / rays[..., 2]
    depth = np.where(s > 0, s, np.inf)
    for _ in range(6):  # box tops as horizontal patches
        c = rng.uniform(-0.3, 0.3, 2)
        half = rng.uniform(0.03, 0.08)
        top = rng.uniform(0.05, 0.2)
        s = (top - eye[2]) / rays[..., 2]
        p = eye + s[..., None] * rays
        hit = (s > 0) & (np.abs(p[..., 0] - c[0]) < half) & (np.abs(p[..., 1] - c[1]) < half) & (s < depth)
        depth = np.where(hit, s, depth)
    depth_mm = np.where(
        np.isfinite(depth), np.clip(depth * 1000 + rng.normal(0, 1, depth.shape), 0, 65535), 0
    )
    out = depth_mm.astype(np.uint16)
    out[rng.random((h, w)) < 0.02] = 0  # dropout
    return out, k, t


def bench_fps(rows: list[list[str]], quick: bool) -> None:
    import fpsample  # type: ignore[import-untyped]

    cases = [(20_000, 1024), (100_000, 4096), (300_000, 4096)]
    for n, k in cases:
        pts = ref.scene_cloud(n, seed=1)
        want = ref.fps_numpy(pts, k, 0)
        for method in ("bucket", "vanilla"):
            got = pc.farthest_point_sampling(pts, k, 0, method=method)
            if not np.array_equal(got, want):
                raise SystemExit(f"pointproc {method} differs from the reference at n={n}, k={k}")
        rep = 3 if quick else (9 if n <= 20_000 else 5)
        t_np = median_ms(lambda pts=pts, k=k: ref.fps_numpy(pts, k, 0), 1 if quick or n > 20_000 else 3)
        t_b = median_ms(lambda pts=pts, k=k: pc.farthest_point_sampling(pts, k, 0), rep)
        t_v = median_ms(lambda pts=pts, k=k: pc.farthest_point_sampling(pts, k, 0, method="vanilla"), rep)
        fs = {
            h: median_ms(lambda h=h, p=pts, k=k: fpsample.bucket_fps_kdline_sampling(p, k, h), rep)
            for h in (5, 7, 9)
        }
        h_best = min(fs, key=lambda h: fs[h])
        rows.append(
            [
                f"FPS {n // 1000}k → {k}",
                f"{t_b:.2f}",
                f"{t_v:.1f}",
                f"{t_np:.0f}",
                f"{fs[h_best]:.1f} (h={h_best})",
                f"{t_np / t_b:.1f}×",
                f"{fs[h_best] / t_b:.2f}×",
            ]
        )


def bench_depth(rows: list[list[str]], quick: bool) -> None:
    depth, k, t = scene_depth(480, 640)
    world = ref.depth_to_points_reference(depth, k, t, 0.001, 0.0, 10.0)
    ok = ~np.isnan(world[..., 0])
    lo = np.array([-0.6, -0.6, -0.01], np.float32)
    hi = np.array([0.6, np.quantile(world[ok][:, 1], 0.5), 0.3], np.float32)  # about half the points kept
    rays = ref.DepthRays(k, t, 480, 640)
    kept = len(pc.depth_to_points(depth, k, t, box=(lo, hi)))
    if kept != len(rays.compact(depth, 0.001, lo, hi)):
        raise SystemExit("depth baselines disagree on the kept count")
    rep = 15 if quick else 101
    t_pp = median_ms(lambda: pc.depth_to_points(depth, k, t, box=(lo, hi)), rep)
    t_org = median_ms(lambda: pc.depth_to_points(depth, k, t, box=(lo, hi), organized=True), rep)
    t_np = median_ms(lambda: rays.compact(depth, 0.001, lo, hi), rep)
    t_naive = median_ms(lambda: ref.depth_to_points_reference(depth, k, t, 0.001, 0.0, 10.0, (lo, hi)), 5)
    rows.append(
        [
            f"depth 640×480 → world + crop ({kept / ok.sum():.0%} of {ok.sum()} kept)",
            f"{t_pp:.3f}",
            f"organized {t_org:.3f}",
            f"{t_np:.2f} (naive {t_naive:.1f})",
            "–",
            f"{t_np / t_pp:.1f}×",
            "–",
        ]
    )


def bench_pipeline(rows: list[list[str]], quick: bool) -> None:
    """Four 256² cameras → merged crop → FPS 4096, by stage, with pointproc's buffer reuse on and off."""
    frames = []
    for seed in range(4):
        depth, k, t = scene_depth(256, 256, seed)
        frames.append(pc.CameraFrame(depth, k, t, 0.001))
    box = (np.array([-0.6, -0.6, -0.01]), np.array([0.6, 0.6, 0.4]))
    cloud = pc.merge_frames(frames, box=box)
    n = len(cloud)

    def run() -> np.ndarray:
        merged = pc.merge_frames(frames, box=box)
        return pc.farthest_point_sampling(merged.points, 4096)

    rep = 15 if quick else 51
    times: dict[bool, tuple[float, float, float, float]] = {}
    for reuse in (False, True):
        pc.set_buffer_reuse(reuse)
        t_merge = median_ms(lambda: pc.merge_frames(frames, box=box), rep)
        t_fps = median_ms(lambda: pc.farthest_point_sampling(cloud.points, 4096), rep)
        faults0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        t_all = median_ms(run, rep)
        faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults0) / (rep + 1)
        times[reuse] = (t_merge, t_fps, t_all, faults)
    pc.set_buffer_reuse(True)
    (m_on, f_on, p_on, pf_on), (m_off, f_off, p_off, pf_off) = times[True], times[False]
    rows.append(
        [
            f"4 × 256² cameras → merged crop ({n} pts) → FPS 4096: total (merge + FPS), page faults/call",
            f"{p_on:.2f} ({m_on:.2f} + {f_on:.2f}), {pf_on:.0f}",
            f"no buffer reuse {p_off:.2f} ({m_off:.2f} + {f_off:.2f}), {pf_off:.0f}",
            "–",
            "–",
            "–",
            "–",
        ]
    )


def bench_isa(rows: list[list[str]], quick: bool) -> None:
    """The same kernels capped at each instruction-set level (what a CPU without AVX-512 would run)."""
    pts = ref.scene_cloud(100_000, seed=1)
    depth, k, t = scene_depth(480, 640)
    box = (np.array([-0.6, -0.6, -0.01]), np.array([0.6, 0.0, 0.3]))
    rep = 3 if quick else 7
    try:
        for level in ("baseline", "avx2", "avx512"):
            _pointproc.set_max_kernel(level)
            if _pointproc.fps_kernel() != level:
                continue  # not supported on this CPU
            t_b = median_ms(lambda: pc.farthest_point_sampling(pts, 4096), rep)
            t_v = median_ms(lambda: pc.farthest_point_sampling(pts, 4096, method="vanilla"), rep)
            t_d = median_ms(lambda: pc.depth_to_points(depth, k, t, box=box), 5 * rep)
            rows.append(
                [
                    f"kernel {level}: FPS 100k → 4096 / depth VGA crop",
                    f"{t_b:.2f}",
                    f"{t_v:.1f}",
                    "–",
                    "–",
                    f"depth {t_d:.3f} ms",
                    "–",
                ]
            )
    finally:
        _pointproc.set_max_kernel("avx512")


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (
        f"{cpu}, {os.cpu_count()} logical CPUs, Python {platform.python_version()}, numpy {np.__version__}, "
        f"pointproc {_pointproc.__version__} (FPS kernel {_pointproc.fps_kernel()}, "
        f"{pc.get_num_threads()} threads), load average {load:.2f} at start"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--threads", type=int, default=0, help="pointproc threads (0: all cores)")
    ap.add_argument("--out", type=Path, help="also write the table to this markdown file")
    args = ap.parse_args(argv)
    pc.set_num_threads(args.threads)
    header = machine()
    rows: list[list[str]] = []
    bench_fps(rows, args.quick)
    bench_depth(rows, args.quick)
    bench_pipeline(rows, args.quick)
    bench_isa(rows, args.quick)
    cols = ["case", "pointproc", "pointproc (alt)", "numpy", "fpsample kdline", "× numpy", "× fpsample"]
    lines = [f"Machine: {header}", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    text = "\n".join(lines)
    sys.stdout.write(text + "\n")
    if args.out:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
