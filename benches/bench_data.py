"""Data-layer benchmark: store write/read and KeyposeDataset samples/s with several DataLoader workers.

Run: ``python benches/bench_data.py [--episodes 8] [--workers 0 1 2 4] [--out benches/data_results.json]``.

Everything is measured side by side in one run on synthetic episodes of the paper's shape (4 cameras at
256×256, 6 keyframes, uint16 depth) and of the real-robot shape (1 camera at 640×480, centre-cropped to 256):

1. store: write and full-read throughput, size on disk, for our codec (Blosc zstd + bit-shuffle) vs no
   compression (the ratio is the price of compression);
2. dataset, in the main process: CPU time per sample (robust to other load on the machine), with the direct
   chunk reader vs plain zarr reads, with and without augmentation;
3. dataset through a DataLoader: wall-clock samples/s for ``num_workers`` in the given list.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def synthetic_episode(name: str, cams: list[tuple[str, int, int]], seed: int) -> Any:
    """A dense 60-frame episode with images at its 6 keyframes (smooth RGB and depth, like a real scene)."""
    from metadp_deploy.data import CameraStream, Episode

    rng = np.random.default_rng(seed)
    n = 60
    kf = np.array([0, 12, 24, 36, 48, 59])
    pos = np.stack([np.linspace(0.2, 0.5, n), np.linspace(-0.1, 0.1, n), np.linspace(0.1, 0.3, n)], 1)
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    streams = []
    for c, (cam, h, w) in enumerate(cams):
        yy, xx = np.mgrid[0:h, 0:w]
        base = ((xx + yy * 0.5 + 40 * c) % 256).astype(np.uint8)
        rgb = np.stack([base, base[::-1], np.full_like(base, 90)], -1)
        rgb = np.repeat(rgb[None], kf.size, 0) + rng.integers(0, 8, (kf.size, h, w, 3), dtype=np.uint8)
        depth = (800 + 200 * np.sin(xx / 40.0) * np.cos(yy / 30.0)).astype(np.uint16)
        depth = np.repeat(depth[None], kf.size, 0) + rng.integers(0, 3, (kf.size, h, w), dtype=np.uint16)
        K = np.array([[0.9 * w, 0, (w - 1) / 2], [0, 0.9 * w, (h - 1) / 2], [0, 0, 1.0]])
        T = np.eye(4)
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = [0.4 + 0.1 * c, 0.0, 1.0]
        streams.append(CameraStream(cam, K, T, rgb.astype(np.uint8), depth, 0.001))
    opens = np.ones(n, np.float32)
    opens[30:] = 0
    return Episode(
        name=name,
        task="peg-insertion",
        variation=0,
        instructions=("insert the peg",),
        robot="ur3",
        timestamps=np.arange(n) * 0.05,
        ee_pose=np.concatenate([pos, quat], 1),
        gripper_open=opens,
        gripper_width=np.full(n, 0.05, np.float32),
        joint_positions=np.zeros((n, 6)),
        joint_velocities=np.zeros((n, 6)),
        keyframes=kf,
        image_frames=kf,
        cameras=tuple(streams),
        labels=("pre-grasp", "grasp", "raise", "pre-release", "release"),
    )


def bench_store(root: Path, episodes: list[Any], compressed: bool) -> dict[str, float]:
    import metadp_deploy.data.store as store_mod
    from metadp_deploy.data import EpisodeStore

    real = store_mod._compressor
    if not compressed:
        store_mod._compressor = lambda: None
    try:
        store = EpisodeStore(root, create=True)
        t0 = time.perf_counter()
        for ep in episodes:
            store.write(ep)
        t_write = time.perf_counter() - t0
    finally:
        store_mod._compressor = real
    t0 = time.perf_counter()
    for name in store.names():
        store.read(name)
    t_read = time.perf_counter() - t0
    raw = sum(
        sum(c.rgb.nbytes + (c.depth.nbytes if c.depth is not None else 0) for c in e.cameras)
        for e in episodes
    )
    return {
        "write_ep_per_s": len(episodes) / t_write,
        "read_ep_per_s": len(episodes) / t_read,
        "write_MB_per_s": raw / t_write / 1e6,
        "size_MB": store.size_on_disk() / 1e6,
        "raw_MB": raw / 1e6,
    }


def bench_dataset(
    root: Path, workers: int, augment: bool, seconds: float, image_size: int
) -> dict[str, float]:
    import torch
    from torch.utils.data import DataLoader

    from metadp_deploy.data.dataset import DatasetConfig, KeyposeDataset, collate

    ds = KeyposeDataset(root, DatasetConfig(image_size=image_size, augment=augment))
    loader = DataLoader(
        ds,
        batch_size=8,
        shuffle=True,
        num_workers=workers,
        collate_fn=collate,
        persistent_workers=workers > 0,
        generator=torch.Generator().manual_seed(0),
    )
    n = 0
    it = iter(loader)
    next(it)  # warm-up: worker start, first reads
    t0 = time.perf_counter()
    rates = []
    while time.perf_counter() - t0 < seconds:
        t1 = time.perf_counter()
        try:
            b = next(it)
        except StopIteration:
            it = iter(loader)
            continue
        n += len(b["meta_label"])
        rates.append(len(b["meta_label"]) / (time.perf_counter() - t1))
    dt = time.perf_counter() - t0
    del it, loader
    return {"samples_per_s": n / dt, "median_batch_rate": statistics.median(rates) if rates else 0.0}


def bench_cpu(root: Path, augment: bool, fast: bool, samples: int) -> dict[str, float]:
    """CPU milliseconds per sample in this process (``time.process_time``), single-threaded torch."""
    import torch

    import metadp_deploy.data.store as store_mod
    from metadp_deploy.data.dataset import DatasetConfig, KeyposeDataset
    from metadp_deploy.pointcloud import set_num_threads

    torch.set_num_threads(1)
    set_num_threads(1)
    real = store_mod._ChunkFile.probe
    if not fast:
        store_mod._ChunkFile.probe = classmethod(lambda cls, folder: None)  # type: ignore[method-assign,assignment]
    try:
        ds = KeyposeDataset(root, DatasetConfig(image_size=256, augment=augment))
        ds[0]
        c0, t0 = time.process_time(), time.perf_counter()
        for i in range(samples):
            ds[i % len(ds)]
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    finally:
        store_mod._ChunkFile.probe = real  # type: ignore[method-assign]
        set_num_threads(None)
    return {"cpu_ms_per_sample": 1000 * cpu / samples, "wall_ms_per_sample": 1000 * wall / samples}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2, 4])
    ap.add_argument("--seconds", type=float, default=6.0, help="measuring time per dataset configuration")
    ap.add_argument("--cpu-samples", type=int, default=40, help="samples for the CPU-time measurement")
    ap.add_argument("--out", type=Path, help="write the results as JSON")
    args = ap.parse_args(argv)

    setups = {
        "paper 4x256²": [
            ("front", 256, 256),
            ("left_shoulder", 256, 256),
            ("right_shoulder", 256, 256),
            ("wrist", 256, 256),
        ],
        "real 1x640x480→256": [("front", 480, 640)],
    }
    results: dict[str, Any] = {
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, {platform.python_version()}",
        "load_avg_start": os.getloadavg(),
    }
    tmp = Path(tempfile.mkdtemp(prefix="bench-data-"))
    try:
        for label, cams in setups.items():
            eps = [synthetic_episode(f"ep{i:03d}", cams, i) for i in range(args.episodes)]
            r: dict[str, Any] = {}
            for compressed in (True, False):
                key = "blosc-zstd" if compressed else "uncompressed"
                r[f"store {key}"] = bench_store(tmp / f"{label}-{key}".replace(" ", "_"), eps, compressed)
                print(label, key, r[f"store {key}"], flush=True)
            root = tmp / f"{label}-blosc-zstd".replace(" ", "_")
            for augment in (False, True):
                for fast in (True, False):
                    k = f"cpu augment={augment} reader={'direct' if fast else 'zarr'}"
                    r[k] = bench_cpu(root, augment, fast, args.cpu_samples)
                    print(label, k, r[k], flush=True)
            for augment in (False, True):
                for w in args.workers:
                    k = f"dataset workers={w} augment={augment}"
                    r[k] = bench_dataset(root, w, augment, args.seconds, 256)
                    print(label, k, r[k], flush=True)
            results[label] = r
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    results["load_avg_end"] = os.getloadavg()
    if args.out:
        args.out.write_text(json.dumps(results, indent=2) + "\n")
    json.dump(results, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
