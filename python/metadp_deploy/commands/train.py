"""``metadp-deploy train``: train a MetaDP policy (one process, or many under ``torchrun``)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path
from typing import Any

from metadp_deploy.commands.options import add_device, add_json, resolve_device

HELP = "train a MetaDP policy on a keypose dataset (works under torchrun for multi-GPU / multi-node)"

logger = logging.getLogger(__name__)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--data",
        required=True,
        metavar="DIR|synthetic:N[:TASKS]",
        help="dataset folder (metadp_deploy.data), or 'synthetic:N' for N synthetic episodes "
        "(smoke tests; TASKS is a comma list of pick_block,lift_block)",
    )
    parser.add_argument(
        "--val-data",
        metavar="DIR|synthetic:N",
        help="separate validation dataset, of the same kind as --data (default: hold out a share of --data's "
        "episodes, see train.val_fraction)",
    )
    parser.add_argument(
        "--data-source",
        choices=("twin", "real"),
        help="where an episode store's demonstrations come from, stored in the checkpoint (a real-robot run "
        "refuses twin-trained checkpoints unless its deployment file accepts them); default twin for a "
        "store, synthetic for synthetic:N",
    )
    parser.add_argument("--out", required=True, type=Path, metavar="RUN_DIR", help="run folder")
    parser.add_argument(
        "--config", type=Path, metavar="FILE.toml", help="run config ([model], [loss], [train], [data])"
    )
    parser.add_argument(
        "--preset",
        help="base preset: paper, cpu-small (the shipped checkpoint's: 256 px, DDIM-10), tiny (synthetic "
        "data only) (default: the config's, else paper)",
    )
    parser.add_argument(
        "--train-steps",
        type=int,
        metavar="N",
        help="total optimizer steps of the run (overrides train.steps)",
    )
    parser.add_argument("--batch-size", type=int, help="per-process batch size (overrides train.batch_size)")
    parser.add_argument("--resume", action="store_true", help="continue from RUN_DIR's latest checkpoint")
    parser.add_argument(
        "--init-from",
        type=Path,
        metavar="CHECKPOINT",
        help="start a new run from this checkpoint's weights (a packaged one, without optimizer state): "
        "its model config, a fresh optimizer, the step count continuing from the checkpoint's (so "
        "--train-steps is the total); not with --resume",
    )
    add_device(parser)
    parser.add_argument(
        "--auto-workspace",
        action="store_true",
        help="synthetic data: set the workspace bounds from its end-effector positions ± 0.04 m (an episode "
        "store always gives its own bounds unless train.workspace_from_data = false)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_json(parser, "the run's result (step, checkpoint, validation)")


def _synthetic(spec: str, image_size: tuple[int, int], cameras: tuple[str, ...], seed: int) -> Any:
    from metadp_deploy.policy.synthetic import SYNTHETIC_TASKS, SyntheticKeyposeDataset

    parts = spec.split(":")
    try:
        n = int(parts[1])
    except (IndexError, ValueError):
        raise ValueError(f"--data: expected 'synthetic:N' with an integer N, got {spec!r}") from None
    tasks = tuple(parts[2].split(",")) if len(parts) > 2 and parts[2] else tuple(SYNTHETIC_TASKS)[:1]
    return SyntheticKeyposeDataset(n, image_size=image_size, camera_names=cameras, tasks=tasks, seed=seed)


def _store_datasets(args: argparse.Namespace, run: Any) -> tuple[Any, Any, Any, Any]:
    """(train set, validation set or None, collate, run) for an episode store folder (the data layer)."""
    from metadp_deploy.config import from_dict
    from metadp_deploy.policy.training import split_names

    try:
        from metadp_deploy.data.dataset import DatasetConfig, KeyposeDataset, collate
        from metadp_deploy.data.labels import load_meta_labels
    except ImportError as exc:
        raise ImportError(f"--data {args.data}: the data layer is unavailable: {exc}") from exc
    from metadp_deploy.commands import UsageError

    model = run.model
    if model.image_size[0] != model.image_size[1] or model.image_size[0] not in (128, 256):
        raise UsageError(
            f"model.image_size {model.image_size[0]}x{model.image_size[1]}: an episode store serves "
            "square 128 or 256 px images; the 'tiny' preset (32 px) is for synthetic data only "
            "(--data synthetic:N), or set [model] image_size = [128, 128] in --config"
        )
    base = from_dict(DatasetConfig, {"image_size": model.image_size[0], **run.data}, where="data")
    full = KeyposeDataset(args.data, dataclasses.replace(base, augment=False))
    changes: dict[str, Any] = {}
    vocab = [lab for lab in load_meta_labels().vocabulary if lab not in model.meta_labels]
    keep_model = args.resume or args.init_from is not None  # the checkpoint's labels and workspace
    if vocab and not keep_model:
        changes["meta_labels"] = (*model.meta_labels, *vocab)
    if run.train.workspace_from_data and not keep_model:
        changes.update(workspace_min=tuple(full.bounds.lo), workspace_max=tuple(full.bounds.hi))
    if changes:
        logger.info("model config from the data: %s", changes)
        run = dataclasses.replace(run, model=dataclasses.replace(model, **changes))
    if args.val_data:
        given = KeyposeDataset(args.val_data, dataclasses.replace(base, augment=False), bounds=full.bounds)
        train = KeyposeDataset(args.data, base, bounds=full.bounds) if base.augment else full
        return train, given, collate, run
    train_names, val_names = split_names(list(full.episode_names), run.train.val_fraction, run.train.seed)
    train = KeyposeDataset(
        args.data, dataclasses.replace(base, episodes=tuple(train_names)), bounds=full.bounds
    )
    val: Any = None
    if val_names:
        val = KeyposeDataset(
            args.data, dataclasses.replace(base, episodes=tuple(val_names), augment=False), bounds=full.bounds
        )
    logger.info("%d training / %d validation episodes", len(train_names), len(val_names))
    return train, val, collate, run


def _workspace_from(dataset: Any) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    import numpy as np
    from tqdm import tqdm

    from metadp_deploy.policy.normalization import bounds_from_positions

    pts = []
    for i in tqdm(range(len(dataset)), desc="workspace bounds", unit="item"):
        item = dataset[i]
        pts += [np.asarray(item["ee_pose"])[:3], np.asarray(item["target_pose"])[:3]]
    return bounds_from_positions(np.stack(pts), 0.04)


def main(args: argparse.Namespace) -> int:
    from metadp_deploy.commands import UsageError
    from metadp_deploy.policy.config import load_run_config
    from metadp_deploy.policy.training import Trainer

    run = load_run_config(args.config, base=args.preset)
    if args.preset and args.config:
        logger.info("config %s on top of preset %s", args.config, args.preset)
    train = run.train
    if args.train_steps is not None:
        if args.train_steps < 1:
            raise UsageError(f"--train-steps: expected >= 1, got {args.train_steps}")
        train = dataclasses.replace(train, steps=args.train_steps, stages=())
        if run.train.stages:
            logger.warning("--train-steps overrides the staged schedule of the config")
    if args.batch_size is not None:
        if args.batch_size < 1:
            raise UsageError(f"--batch-size: expected >= 1, got {args.batch_size}")
        train = dataclasses.replace(train, batch_size=args.batch_size)
    run = dataclasses.replace(run, train=train)
    if args.resume:
        from metadp_deploy.policy.checkpoint import latest_checkpoint, load_checkpoint

        found = latest_checkpoint(args.out)
        if found is None:
            raise FileNotFoundError(f"--resume: {args.out} has no checkpoint ('latest' is missing)")
        ckpt = load_checkpoint(found)
        run = dataclasses.replace(run, model=ckpt.model_cfg)  # the model is the checkpoint's
        logger.info("resuming %s (step %d)", found, ckpt.step)
    init_from = None
    if args.init_from is not None:
        from metadp_deploy.policy.checkpoint import load_checkpoint, resolve_checkpoint

        if args.resume:
            raise UsageError("--init-from: a resumed run continues its own checkpoint; pass one of the two")
        init_from = load_checkpoint(resolve_checkpoint(args.init_from))
        run = dataclasses.replace(run, model=init_from.model_cfg)  # the model is the checkpoint's
        logger.info("starting from %s (step %d)", init_from.path, init_from.step)
    if args.data.startswith("synthetic:"):
        if args.data_source is not None:
            raise UsageError(f"--data-source: synthetic data ({args.data}) are neither twin nor real")
        data_source = "synthetic"
    else:
        data_source = args.data_source or "twin"
    if args.data.startswith("synthetic:"):
        from metadp_deploy.policy.synthetic import collate

        dataset = _synthetic(args.data, run.model.image_size, run.model.camera_names, train.seed)
        val = (
            _synthetic(args.val_data, run.model.image_size, run.model.camera_names, train.seed + 1)
            if args.val_data
            else None
        )
        if args.auto_workspace and not args.resume and args.init_from is None:
            lo, hi = _workspace_from(dataset)
            logger.info("workspace bounds from the data: min %s, max %s", lo, hi)
            run = dataclasses.replace(
                run, model=dataclasses.replace(run.model, workspace_min=lo, workspace_max=hi)
            )
    else:
        if not Path(args.data).exists():
            raise FileNotFoundError(
                f"--data: {args.data!r} does not exist (an episode store folder or synthetic:N)"
            )
        dataset, val, collate, run = _store_datasets(args, run)
    trainer = Trainer(
        run,
        dataset,
        args.out,
        collate=collate,
        val_dataset=val,
        resume=args.resume,
        device=None if args.device == "auto" else resolve_device(args.device),
        progress=not args.no_progress,
        observation=getattr(dataset, "observation", None),  # an episode store's preprocessing
        data_source=data_source,
        init_from=init_from,
    )
    try:
        metrics = trainer.fit()
    finally:
        trainer.close()
    if trainer.rank == 0:
        from metadp_deploy.policy.curves import plot_curves, read_metrics

        result: dict[str, Any] = {
            "run_dir": str(args.out),
            "step": trainer.step,
            "checkpoint": str(args.out / "checkpoints" / f"step-{trainer.step:07d}"),
        }
        try:
            plot_curves(
                read_metrics(args.out), args.out / "curves.png", title=f"training curves of {args.out}"
            )
            result["curves"] = str(args.out / "curves.png")
        except (OSError, ValueError) as exc:  # a picture must never fail a finished training run
            logger.warning("training curves not drawn: %s", exc)
        if metrics is not None:
            result["val"] = dataclasses.asdict(metrics)
        if args.json:
            sys.stdout.write(json.dumps(result) + "\n")
        else:
            val = (
                f"; validation {metrics.pos_err_mm:.1f} mm / {metrics.rot_err_deg:.1f} deg, gripper "
                f"{metrics.open_acc:.2f}"
                if metrics is not None
                else ""
            )
            sys.stdout.write(f"{args.out}: step {trainer.step}, checkpoint {result['checkpoint']}{val}\n")
    return 0
