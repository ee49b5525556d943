"""Our MetaDP at the paper configuration, timed the way ``../shared/anchors/bench_3dda.py`` and
``bench_3dfa.py`` time 3D Diffuser Actor and 3D FlowMatch Actor (copied from ``../shared/anchors/`` and
extended with ``--ddim``: the shipped sampler).

Random weights, synthetic inputs of the same shapes (4 cameras 256x256, width 120, CLIP RN50 at random init),
batch 1. A full keypose is encode + N steps of the product's cached sampler: strided DDPM for ``--steps``,
DDIM for ``--ddim``. Median of ``--reps`` after one warm-up. The same script times the code before and after
a change: point ``PYTHONPATH`` at either tree.

Usage: ``python benches/metadp_paper_config.py --steps 100,10,5 --ddim 10 --reps 3 [--out f.json]``
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import statistics
import sys
import time
from typing import Any


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--steps", default="100,10")
    p.add_argument("--ddim", default="10", help="DDIM step counts ('' for none)")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out")
    a = p.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", str(a.threads))
    import torch

    torch.set_num_threads(a.threads)
    from metadp_deploy.policy.batch import prepare_batch
    from metadp_deploy.policy.config import BackboneConfig, preset
    from metadp_deploy.policy.diffusion import Diffusion
    from metadp_deploy.policy.language import InstructionBank
    from metadp_deploy.policy.model import MetaDPModel
    from metadp_deploy.policy.synthetic import SyntheticKeyposeDataset, collate

    run = preset("paper")
    cfg = dataclasses.replace(
        run.model,
        camera_names=("left_shoulder", "right_shoulder", "wrist", "front"),
        image_size=(256, 256),
        backbone=BackboneConfig(kind="clip_rn50", random_init=True),
    )
    torch.manual_seed(0)
    model = MetaDPModel(cfg).eval()
    with torch.no_grad():
        model.control.time_film.weight.normal_(0, 0.02)
        if model.control.meta_film is not None:
            model.control.meta_film.weight.normal_(0, 0.02)
    diff = Diffusion(cfg.diffusion)
    ds = SyntheticKeyposeDataset(1, image_size=cfg.image_size, camera_names=cfg.camera_names)
    bank = InstructionBank(dataclasses.replace(cfg.language, kind="hash"))
    pb = prepare_batch(collate([ds[0]]), cfg, bank, "cpu")
    lang = torch.randn(1, 53, cfg.language.dim)
    mask = torch.ones(1, 53, dtype=torch.bool)
    args = (pb.rgb, pb.pcd, lang, mask, pb.ee_pos)
    outs: dict[str, list[float]] = {}

    def keypose(sampler: str, steps: int) -> float:
        gen = torch.Generator().manual_seed(0)
        t0 = time.perf_counter()
        with torch.inference_mode():
            ctx = model.encode(*args)
            res = diff.sample(model, ctx, pb.meta, generator=gen, sampler=sampler, steps=steps, mode="cached")  # type: ignore[arg-type]
        dt = time.perf_counter() - t0
        out = torch.cat([res.pos, res.rot6d, res.open_logit[:, None]], 1)
        if out.shape != (1, 10) or not bool(torch.isfinite(out).all()):
            raise RuntimeError(f"bad keypose {out}")
        outs[f"{sampler}{steps}"] = out[0].tolist()
        return dt

    res: dict[str, Any] = {
        "threads": a.threads,
        "params_trainable": model.num_parameters(),
        "params_total": model.num_parameters(False),
        "tokens": len(cfg.camera_names) * cfg.tokens_per_camera,
        "load_avg_start": os.getloadavg(),
    }
    runs = [("ddpm", int(s), "keypose") for s in a.steps.split(",") if s]
    runs += [("ddim", int(s), "keypose_ddim") for s in a.ddim.split(",") if s]
    for sampler, n, key in runs:
        keypose(sampler, n)
        ts = [keypose(sampler, n) for _ in range(a.reps)]
        res[f"{key}_{n}_median_s"] = statistics.median(ts)
        res[f"{key}_{n}_min_s"] = min(ts)
        res[f"{key}_{n}_all_s"] = ts
    with torch.inference_mode():
        model.encode(*args)
        ts = []
        for _ in range(a.reps):
            t0 = time.perf_counter()
            model.encode(*args)
            ts.append(time.perf_counter() - t0)
        res["encode_median_s"] = statistics.median(ts)
        # one denoising step: the cached head alone (what one iteration of the chain adds)
        ctx = model.prepare_cache(model.encode(*args))
        film = model.control(torch.tensor([50]), pb.meta)
        x = torch.randn(1, 9, generator=torch.Generator().manual_seed(1))
        model.head(ctx, x, film)
        ts = []
        for _ in range(4 * a.reps):
            t0 = time.perf_counter()
            model.head(ctx, x, film)
            ts.append(time.perf_counter() - t0)
        res["head_step_median_ms"] = 1e3 * statistics.median(ts)
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    res["load_avg_end"] = os.getloadavg()
    res["outputs"] = outs
    sys.stdout.write(json.dumps(res) + "\n")
    if a.out:
        with open(a.out, "w", encoding="utf-8") as fh:
            json.dump(res, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
