"""Benchmark of the MetaDP policy: inference latency per keypose, the speed-up of the cached head over
straightforward implementations at identical outputs, peak memory and training steps/s.

Three implementations of the same network and chain are timed side by side on the same observation, seed
and weights:

- ``cached`` (ours): the scene is encoded once; per step only the head runs, with the scene/language keys and
  values, rotary codes, first self-attention keys/values and the meta FiLM part precomputed, and the last
  branch layers computed for the keypose token only.
- ``uncached``: the scene is encoded once (as 3D Diffuser Actor does), but the head recomputes everything.
- ``naive``: no caching across steps at all: every step runs the full network (encoder and head).

Usage::

    python benches/bench_policy.py                      # paper + cpu-small, CPU
    python benches/bench_policy.py --configs cpu-small --steps 100 --naive-steps 100
    python benches/bench_policy.py --device cuda --json results.json

Each configuration runs in its own process, so peak memory (max RSS on the CPU, ``max_memory_allocated`` on
CUDA) is per configuration.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import subprocess
import sys
import time
from typing import Any

CONFIGS: dict[str, dict[str, Any]] = {
    # the paper: width 120, 4 cameras at 256x256, frozen CLIP RN50 (random weights: no file needed for timing)
    "paper": {
        "preset": "paper",
        "cameras": ("left_shoulder", "right_shoulder", "wrist", "front"),
        "size": 256,
        "train_batch": 2,
    },
    # the shipped CPU configuration
    "cpu-small": {"preset": "cpu-small", "cameras": ("front",), "size": 128, "train_batch": 8},
}


def _inputs(cfg: Any, device: str) -> tuple[Any, ...]:
    import torch

    from metadp_deploy.policy.batch import prepare_batch
    from metadp_deploy.policy.language import InstructionBank
    from metadp_deploy.policy.synthetic import SyntheticKeyposeDataset, collate

    ds = SyntheticKeyposeDataset(1, image_size=cfg.image_size, camera_names=cfg.camera_names)
    bank = InstructionBank(dataclasses.replace(cfg.language, kind="hash"))
    pb = prepare_batch(collate([ds[1]]), cfg, bank, device)
    lang = torch.randn(1, 12, cfg.language.dim, device=device)  # stands for the cached instruction embedding
    mask = torch.ones(1, 12, dtype=torch.bool, device=device)
    return pb.rgb, pb.pcd, lang, mask, pb.ee_pos, pb.meta


def _sync(device: str) -> None:
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _chain_once(
    model: Any, diffusion: Any, args: tuple[Any, ...], mode: str, sampler: str, steps: int, device: str
) -> tuple[float, Any]:
    import torch

    gen = torch.Generator().manual_seed(0)
    _sync(device)
    t0 = time.perf_counter()
    with torch.inference_mode():
        ctx = None if mode == "naive" else model.encode(*args[:5])
        res = diffusion.sample(
            model, ctx, args[5], generator=gen, sampler=sampler, steps=steps, mode=mode, encode_args=args[:5]
        )
    _sync(device)
    return time.perf_counter() - t0, torch.cat([res.pos, res.rot6d, res.open_logit[:, None]], dim=1)


def _compare(
    model: Any,
    diffusion: Any,
    args: tuple[Any, ...],
    modes: tuple[str, ...],
    sampler: str,
    steps: int,
    device: str,
    repeat: int,
) -> dict[str, tuple[float, Any]]:
    """Best-of-``repeat`` time per mode, the modes interleaved (a shared machine's load hits them alike)."""
    best: dict[str, tuple[float, Any]] = {}
    for _ in range(repeat):
        for mode in modes:
            dt, out = _chain_once(model, diffusion, args, mode, sampler, steps, device)
            if mode not in best or dt < best[mode][0]:
                best[mode] = (dt, out)
    return best


def _build(name: str, device: str) -> tuple[Any, Any, dict[str, Any], Any, Any, tuple[Any, ...]]:
    """(model config, run config, spec, model in eval mode, diffusion, inputs) of configuration ``name``."""
    import torch

    from metadp_deploy.policy.config import BackboneConfig, preset
    from metadp_deploy.policy.diffusion import Diffusion
    from metadp_deploy.policy.model import MetaDPModel

    spec = CONFIGS[name]
    run = preset(spec["preset"])
    model_cfg = dataclasses.replace(
        run.model, camera_names=spec["cameras"], image_size=(spec["size"], spec["size"])
    )
    if model_cfg.backbone.kind == "clip_rn50":
        model_cfg = dataclasses.replace(
            model_cfg, backbone=BackboneConfig(kind="clip_rn50", random_init=True)
        )
    torch.manual_seed(0)
    model = MetaDPModel(model_cfg).to(device).eval()
    with torch.no_grad():  # non-zero control weights so every FiLM path does real work
        model.control.time_film.weight.normal_(0, 0.02)
        if model.control.meta_film is not None:
            model.control.meta_film.weight.normal_(0, 0.02)
    diffusion = Diffusion(model_cfg.diffusion)
    return model_cfg, run, spec, model, diffusion, _inputs(model_cfg, device)


def run_fps_ab(name: str, opts: argparse.Namespace) -> dict[str, Any]:
    """Scene encoding and one DDIM-10 keypose with pointproc's FPS and with the torch loop, alternating
    round by round in one process on the same weights and inputs; medians, and the largest output
    difference (0 when both pick the same tokens)."""
    import statistics

    import torch

    from metadp_deploy.policy import fps as fps_module
    from metadp_deploy.policy import model as model_module

    device = opts.device
    _, _, _, model, diffusion, args = _build(name, device)
    impls = {"native": fps_module.farthest_point_sample, "torch": fps_module.farthest_point_sample_torch}
    times: dict[str, dict[str, list[float]]] = {k: {"encode": [], "keypose10": [], "fps": []} for k in impls}
    outs: dict[str, Any] = {}
    with torch.inference_mode():
        feats = model.encode(*args[:5]).feats  # warm-up; the tokens FPS samples (feature space)
        k = max(feats.shape[1] // model.cfg.fps_factor, 1)
        for _ in range(opts.repeat):
            for impl, fn in impls.items():
                model_module.farthest_point_sample = fn  # type: ignore[attr-defined]
                _sync(device)
                t0 = time.perf_counter()
                fn(feats, k, None)
                _sync(device)
                times[impl]["fps"].append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                model.encode(*args[:5])
                _sync(device)
                times[impl]["encode"].append(time.perf_counter() - t0)
                dt, out = _chain_once(model, diffusion, args, "cached", "ddim", 10, device)
                times[impl]["keypose10"].append(dt)
                outs[impl] = out
    model_module.farthest_point_sample = impls["native"]  # type: ignore[attr-defined]
    result: dict[str, Any] = {"config": name, "device": device, "rounds": opts.repeat}
    for impl, t in times.items():
        for key, v in t.items():
            result[f"{key}_{impl}_s"] = statistics.median(v)
            result[f"{key}_{impl}_all_s"] = v
    result["maxdiff_native_vs_torch"] = float((outs["native"] - outs["torch"]).abs().max())
    return result


def _stage_modules(model: Any) -> list[tuple[str, Any, tuple[str, ...]]]:
    """(stage name, module, methods to time) for the per-stage breakdown. Head layers time their ``forward``
    and their key/value projection (``project_kv``, called outside ``forward`` for cached and self-attention
    keys)."""
    stages: list[tuple[str, Any, tuple[str, ...]]] = [
        ("backbone", model.scene.backbone, ("forward",)),
        ("fpn", model.scene.fpn, ("forward",)),
        ("language.proj", model.lang_proj, ("forward",)),
    ]
    stages += [(f"language.vl{i}", m, ("forward",)) for i, m in enumerate(model.vl_layers)]
    stages += [(f"ee.attn{i}", m, ("forward",)) for i, m in enumerate(model.ee_attn)]
    stages += [(f"ee.ffn{i}", m, ("forward",)) for i, m in enumerate(model.ee_ffn)]
    stages += [("rope", model.rope, ("forward",))]
    stages += [("head.traj_encoder", model.traj_encoder, ("forward",))]
    stages += [("head.traj_lang", model.traj_lang, ("forward",))]
    if model.fuse is not None:
        stages += [("head.fuse", model.fuse, ("forward",))]
    for group in ("cross", "self_attn", "rot_branch", "pos_branch"):
        stages += [
            (f"head.{group}{i}", m, ("forward", "project_kv")) for i, m in enumerate(getattr(model, group))
        ]
    stages += [(f"head.{n}", getattr(model, n), ("forward",)) for n in ("rot_head", "pos_head", "open_head")]
    return stages


def run_stages(name: str, opts: argparse.Namespace) -> dict[str, Any]:
    """Per-stage time of one keypose (encode + DDIM/DDPM chain) at configuration ``name``: each stage's
    summed wall time per keypose (median over ``--repeat`` keyposes, after one warm-up), FPS separately;
    ``other`` is the rest of the keypose (glue, sampler, control module)."""
    import functools
    import statistics

    from metadp_deploy.policy import model as model_module

    device = opts.device
    _, _, _, model, diffusion, args = _build(name, device)
    acc: dict[str, float] = {}
    depth = [0]

    def timed(key: str, fn: Any) -> Any:
        @functools.wraps(fn)
        def wrapper(*a: Any, **k: Any) -> Any:
            if depth[0]:
                return fn(*a, **k)
            depth[0] += 1
            _sync(device)
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                _sync(device)
                acc[key] = acc.get(key, 0.0) + time.perf_counter() - t0
                depth[0] -= 1

        return wrapper

    for key, module, methods in _stage_modules(model):
        for meth in methods:
            label = key if meth == "forward" else f"{key}.{meth}"
            setattr(module, meth, timed(label, getattr(module, meth)))
    fps_fn = model_module.farthest_point_sample
    model_module.farthest_point_sample = timed("fps", fps_fn)  # type: ignore[attr-defined]
    per: dict[str, list[float]] = {}
    totals: list[float] = []
    try:
        for rep in range(opts.repeat + 1):
            acc.clear()
            dt, _ = _chain_once(
                model, diffusion, args, "cached", opts.stage_sampler, opts.stage_steps, device
            )
            if rep == 0:
                continue
            totals.append(dt)
            acc["other"] = dt - sum(acc.values())
            for key, v in acc.items():
                per.setdefault(key, []).append(v)
    finally:
        model_module.farthest_point_sample = fps_fn  # type: ignore[attr-defined]
    return {
        "config": name,
        "sampler": opts.stage_sampler,
        "steps": opts.stage_steps,
        "keypose_s": statistics.median(totals),
        "stages_ms": {k: 1e3 * statistics.median(v) for k, v in per.items()},
    }


def run_one(name: str, opts: argparse.Namespace) -> dict[str, Any]:
    import torch

    model_cfg, run, spec, model, diffusion, args = _build(name, opts.device)
    device = opts.device
    result: dict[str, Any] = {
        "config": name,
        "device": device,
        "width": model_cfg.width,
        "cameras": len(model_cfg.camera_names),
        "image": spec["size"],
        "tokens": len(model_cfg.camera_names) * model_cfg.tokens_per_camera,
        "params_trainable": model.num_parameters(),
        "params_total": model.num_parameters(False),
    }
    with torch.inference_mode():
        model.encode(*args[:5])  # warm-up
        _sync(device)
        t0 = time.perf_counter()
        for _ in range(opts.repeat):
            model.encode(*args[:5])
        _sync(device)
        result["encode_s"] = (time.perf_counter() - t0) / opts.repeat
    for sampler, steps in (("ddpm", opts.steps), ("ddim", 10)):
        best = _compare(model, diffusion, args, ("cached", "uncached"), sampler, steps, device, opts.repeat)
        key = f"{sampler}{steps}"
        result[f"{key}_cached_s"] = best["cached"][0]
        result[f"{key}_uncached_s"] = best["uncached"][0]
        result[f"{key}_maxdiff_uncached"] = float((best["cached"][1] - best["uncached"][1]).abs().max())
    result.update(_head_step(model, args, opts.head_calls))
    # the naive chain re-encodes every step; time all three at --naive-steps DDPM steps for a fair ratio
    n = opts.naive_steps
    best = _compare(
        model, diffusion, args, ("cached", "uncached", "naive"), "ddpm", n, device, max(1, opts.repeat // 2)
    )
    result.update(
        {
            "naive_steps": n,
            "naive_s": best["naive"][0],
            "naive_cached_s": best["cached"][0],
            "naive_uncached_s": best["uncached"][0],
            "naive_maxdiff": float((best["cached"][1] - best["naive"][1]).abs().max()),
        }
    )
    # training steps/s (one process)
    result.update(_train_speed(model_cfg, run, spec["train_batch"], device, opts.train_steps))
    if device.startswith("cuda"):
        result["peak_mem_mb"] = torch.cuda.max_memory_allocated() / 2**20
    else:
        result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return result


def _head_step(model: Any, args: tuple[Any, ...], calls: int) -> dict[str, Any]:
    """One denoising step (the head alone), cached vs uncached, alternating call by call; medians."""
    import copy

    import torch

    with torch.inference_mode():
        ctx = model.encode(*args[:5])
        cached = model.prepare_cache(copy.copy(ctx))
        film = model.control(torch.tensor([50]), args[5])
        x = torch.randn(1, 9, generator=torch.Generator().manual_seed(1))
        for _ in range(2):
            model.head(cached, x, film)
            model.head(ctx, x, film, naive=True)
        tc, tu = [], []
        for _ in range(calls):
            t0 = time.perf_counter()
            model.head(cached, x, film)
            tc.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            model.head(ctx, x, film, naive=True)
            tu.append(time.perf_counter() - t0)
    tc.sort()
    tu.sort()
    return {
        "head_calls": calls,
        "head_cached_ms": 1e3 * tc[calls // 2],
        "head_uncached_ms": 1e3 * tu[calls // 2],
    }


def _train_speed(model_cfg: Any, run: Any, batch: int, device: str, steps: int) -> dict[str, Any]:
    import tempfile

    import torch

    from metadp_deploy.policy.synthetic import SyntheticKeyposeDataset, collate
    from metadp_deploy.policy.training import Trainer

    ds = SyntheticKeyposeDataset(
        max(2, batch), image_size=model_cfg.image_size, camera_names=model_cfg.camera_names
    )
    cfg = dataclasses.replace(
        model_cfg,
        language=dataclasses.replace(model_cfg.language, kind="hash", dim=16)
        if model_cfg.language.kind != "hash"
        else model_cfg.language,
    )
    tr_cfg = dataclasses.replace(run.train, batch_size=batch, val_fraction=0.0, steps=steps + 1)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(
            dataclasses.replace(run, model=cfg, train=tr_cfg),
            ds,
            tmp,
            collate=collate,
            device=device,
            progress=False,
        )
        batches = [collate([ds[i % len(ds)] for i in range(batch)])]
        trainer.train_step(batches[0])  # warm-up
        _sync(device)
        t0 = time.perf_counter()
        for _ in range(steps):
            trainer.train_step(batches[0])
        _sync(device)
        dt = time.perf_counter() - t0
    del torch
    return {"train_batch": batch, "train_steps_per_s": steps / dt}


def _machine() -> dict[str, Any]:
    import torch

    info: dict[str, Any] = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "threads": torch.get_num_threads(),
        "load_avg": os.getloadavg(),
    }
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--configs", default="paper,cpu-small", help="comma list of " + ",".join(CONFIGS))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--steps", type=int, default=100, help="DDPM steps of the full chain")
    parser.add_argument(
        "--naive-steps", type=int, default=10, help="steps of the naive (re-encoding) comparison"
    )
    parser.add_argument("--repeat", type=int, default=2, help="repetitions (best time is kept)")
    parser.add_argument("--train-steps", type=int, default=5)
    parser.add_argument(
        "--head-calls", type=int, default=20, help="alternating head calls for the per-step ratio"
    )
    parser.add_argument("--json", help="write the results here")
    parser.add_argument(
        "--fps-ab",
        action="store_true",
        help="only time encoding and a DDIM-10 keypose with pointproc's FPS vs the torch loop, alternating "
        "--repeat rounds in one process, on the first of --configs",
    )
    parser.add_argument(
        "--stages",
        action="store_true",
        help="only the per-stage breakdown of one keypose (backbone, FPN, FPS, language, each head layer) on "
        "the first of --configs, medians of --repeat keyposes",
    )
    parser.add_argument("--stage-sampler", default="ddim", choices=("ddim", "ddpm"))
    parser.add_argument("--stage-steps", type=int, default=10)
    parser.add_argument("--one", help=argparse.SUPPRESS)
    opts = parser.parse_args()
    if opts.fps_ab:
        import torch

        torch.set_num_threads(int(os.environ.get("BENCH_THREADS", torch.get_num_threads())))
        ab = run_fps_ab(opts.configs.split(",")[0], opts)
        ab["machine"] = _machine()
        ab["machine"]["load_avg_end"] = os.getloadavg()
        sys.stdout.write(json.dumps(ab, indent=1) + "\n")
        if opts.json:
            with open(opts.json, "w", encoding="utf-8") as fh:
                json.dump(ab, fh, indent=1)
        return 0
    if opts.stages:
        import torch

        torch.set_num_threads(int(os.environ.get("BENCH_THREADS", torch.get_num_threads())))
        st = run_stages(opts.configs.split(",")[0], opts)
        st["machine"] = _machine()
        st["machine"]["load_avg_end"] = os.getloadavg()
        sys.stdout.write(json.dumps(st, indent=1) + "\n")
        if opts.json:
            with open(opts.json, "w", encoding="utf-8") as fh:
                json.dump(st, fh, indent=1)
        return 0
    if opts.one:
        sys.stdout.write(json.dumps(run_one(opts.one, opts)) + "\n")
        return 0
    results: dict[str, Any] = {"machine": _machine(), "runs": []}
    for name in opts.configs.split(","):
        if name not in CONFIGS:
            parser.error(f"--configs: unknown {name!r}")
        cmd = [
            sys.executable,
            __file__,
            "--one",
            name,
            "--device",
            opts.device,
            "--steps",
            str(opts.steps),
            "--naive-steps",
            str(opts.naive_steps),
            "--repeat",
            str(opts.repeat),
            "--train-steps",
            str(opts.train_steps),
            "--head-calls",
            str(opts.head_calls),
        ]
        res = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if res.returncode != 0:
            sys.stderr.write(res.stderr)
            return res.returncode
        row = json.loads(res.stdout.strip().splitlines()[-1])
        results["runs"].append(row)
        sys.stdout.write(json.dumps(row, indent=1) + "\n")
        sys.stdout.flush()
    results["machine"]["load_avg_end"] = os.getloadavg()
    if opts.json:
        with open(opts.json, "w", encoding="utf-8") as fh:
            json.dump(results, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
