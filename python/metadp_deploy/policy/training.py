"""The training loop: AdamW, optional gradient clipping / EMA / autocast, validation by sampling keyposes,
CSV (and TensorBoard when installed) metrics, atomic checkpoints, bit-exact resume, DDP and the staged "D.T."
schedule.

One code path runs on one CPU, one GPU or many: under ``torchrun`` (``WORLD_SIZE`` > 1) it joins the process
group (NCCL on CUDA, gloo on the CPU), wraps the model in ``DistributedDataParallel`` and gives each rank its
own shard of every epoch. Rank 0 logs, validates and writes checkpoints.

Determinism: the data order is a function of ``(seed, stage, epoch)``, the diffusion noise comes from a
generator whose state is checkpointed, and so are the global torch/numpy/python RNG states (dropout, any
augmentation drawn from them). With ``num_workers = 0`` a resumed single-process run therefore equals an
uninterrupted one bit for bit. With workers, a dataset whose randomness depends only on the item index (and
the epoch, through ``set_epoch``) keeps that property. Multi-process runs save rank 0's RNG states only, so
they resume correctly but not bit for bit.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import logging
import math
import os
import random
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset

from metadp_deploy.config import to_dict
from metadp_deploy.fileio import atomic_write_text
from metadp_deploy.observation import ObservationConfig
from metadp_deploy.policy.batch import PreparedBatch, prepare_batch
from metadp_deploy.policy.checkpoint import (
    Checkpoint,
    CheckpointError,
    latest_checkpoint,
    load_checkpoint,
    load_model_state,
    save_checkpoint,
)
from metadp_deploy.policy.config import RunConfig
from metadp_deploy.policy.diffusion import Diffusion
from metadp_deploy.policy.language import InstructionBank
from metadp_deploy.policy.model import MetaDPModel
from metadp_deploy.policy.normalization import Workspace
from metadp_deploy.policy.rotation import (
    quaternion_xyzw_to_matrix,
    rotation_6d_to_matrix,
    rotation_angle_between,
)

__all__ = ["Trainer", "ValMetrics", "evaluate", "split_dataset", "split_names"]

logger = logging.getLogger(__name__)

Collate = Callable[[Sequence[dict[str, Any]]], dict[str, Any]]


@dataclasses.dataclass
class ValMetrics:
    """Validation results: diffusion loss and errors of sampled keyposes."""

    loss: float
    pos_err_mm: float
    rot_err_deg: float
    open_acc: float
    count: int


def _dist_info() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return rank, world, local


def split_names(names: list[str], fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """Split episode names into (train, validation), holding out ``fraction`` of them (at least one)."""
    if fraction <= 0 or len(names) < 2:
        return list(names), []
    order = list(names)
    np.random.default_rng(seed).shuffle(order)
    n_val = max(1, round(len(order) * fraction))
    return sorted(order[n_val:]), sorted(order[:n_val])


def split_dataset(dataset: Dataset[Any], fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Hold out ``fraction`` of the items (whole episodes when the dataset has ``episode_of(i)``)."""
    n = len(dataset)  # type: ignore[arg-type]
    if fraction <= 0 or n < 2:
        return list(range(n)), []
    episode_of = getattr(dataset, "episode_of", None)
    locate = getattr(dataset, "locate", None)  # the data layer's KeyposeDataset: (episode, stage)
    groups: dict[Any, list[int]] = {}
    for i in range(n):
        key = episode_of(i) if callable(episode_of) else (locate(i)[0] if callable(locate) else i)
        groups.setdefault(key, []).append(i)
    keys = list(groups)
    rng = np.random.default_rng(seed)
    rng.shuffle(keys)
    n_val = max(1, round(len(keys) * fraction)) if len(keys) > 1 else 0
    val = sorted(i for k in keys[:n_val] for i in groups[k])
    train = sorted(i for k in keys[n_val:] for i in groups[k])
    return train, val


def _tasks_of(dataset: Dataset[Any], indices: Sequence[int]) -> list[str]:
    task_of = getattr(dataset, "task_of", None)
    if callable(task_of):
        return [str(task_of(i)) for i in indices]
    return [str(dataset[i]["task"]) for i in indices]


def _param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    decay: list[torch.nn.Parameter] = []
    no_decay: list[torch.nn.Parameter] = []
    norm_types = (torch.nn.LayerNorm, torch.nn.GroupNorm, torch.nn.BatchNorm2d)
    for module in model.modules():
        for name, p in module.named_parameters(recurse=False):
            if not p.requires_grad:
                continue
            (no_decay if isinstance(module, norm_types) or name == "bias" else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def _differing_fields(a: Any, b: Any) -> list[str]:
    """The top-level fields in which two configs (dataclasses) differ, sorted."""
    da, db = to_dict(a), to_dict(b)
    return sorted(k for k in da if da[k] != db.get(k))


def _rng_state() -> dict[str, Any]:
    np_state: tuple[Any, ...] = np.random.get_state(legacy=True)  # type: ignore[assignment] # noqa: NPY002 (the legacy global RNG is what datasets may use)
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": (
            np_state[0],
            torch.from_numpy(np_state[1].astype(np.int64)),
            int(np_state[2]),
            int(np_state[3]),
            float(np_state[4]),
        ),
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))  # noqa: NPY002
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


@torch.no_grad()
def evaluate(
    model: MetaDPModel,
    diffusion: Diffusion,
    batches: Sequence[PreparedBatch],
    *,
    sampler: str,
    steps: int,
    seed: int,
    loss_cfg: Any,
) -> ValMetrics:
    """Diffusion loss and sampled-keypose errors (position mm, rotation degrees, openness accuracy)."""
    was_training = model.training
    model.eval()
    gen = torch.Generator(device="cpu").manual_seed(seed)
    ws = Workspace(model.cfg.workspace_min, model.cfg.workspace_max)
    losses, pos_err, rot_err, acc = [], [], [], []
    for pb in batches:
        x_t, eps, t = diffusion.noisy_inputs(pb.x0, gen)
        out = model(*pb.encode_args(), x_t, t, pb.meta)
        losses.append(float(Diffusion.loss(out, eps, pb.target_open, loss_cfg).total) * len(pb.meta))
        ctx = model.encode(*pb.encode_args())
        res = diffusion.sample(model, ctx, pb.meta, generator=gen, sampler=sampler, steps=steps)  # type: ignore[arg-type]
        pos = ws.denormalize(res.pos.float())
        pos_err += ((pos - pb.target_pose[:, :3]).norm(dim=-1) * 1000).tolist()
        r_pred = rotation_6d_to_matrix(res.rot6d.float())
        r_gt = quaternion_xyzw_to_matrix(pb.target_pose[:, 3:])
        rot_err += torch.rad2deg(rotation_angle_between(r_pred, r_gt)).tolist()
        acc += ((res.open_logit > 0).float() == pb.target_open).float().tolist()
    model.train(was_training)
    n = len(pos_err)
    if n == 0:
        return ValMetrics(math.nan, math.nan, math.nan, math.nan, 0)
    return ValMetrics(
        sum(losses) / n, float(np.mean(pos_err)), float(np.mean(rot_err)), float(np.mean(acc)), n
    )


class _Metrics:
    """Append-only CSV (rank 0), plus TensorBoard scalars when ``tensorboard`` is installed."""

    FIELDS = (
        "step",
        "split",
        "loss",
        "loss_pos",
        "loss_rot",
        "loss_open",
        "lr",
        "steps_per_s",
        "pos_err_mm",
        "rot_err_deg",
        "open_acc",
        "stage",
    )

    def __init__(self, path: Path) -> None:
        self.path = path
        new = not path.exists()
        self._fh = open(path, "a", newline="", encoding="utf-8")  # noqa: SIM115
        self._csv = csv.DictWriter(self._fh, fieldnames=self.FIELDS)
        if new:
            self._csv.writeheader()
        self._tb: Any = None
        try:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(path.parent / "tensorboard"))
        except ImportError:
            logger.debug("tensorboard is not installed; metrics go to %s only", path)

    def write(self, row: dict[str, Any]) -> None:
        self._csv.writerow({k: row.get(k, "") for k in self.FIELDS})
        self._fh.flush()
        if self._tb is not None:
            for k, v in row.items():
                if isinstance(v, float | int) and k not in ("step", "stage"):
                    self._tb.add_scalar(f"{row['split']}/{k}", v, row["step"])

    def close(self) -> None:
        self._fh.close()
        if self._tb is not None:
            self._tb.close()


class Trainer:
    """Train a :class:`MetaDPModel` (see the module docstring).

    Args:
        run: the run configuration.
        dataset: the training data (items in the batch contract); ``val_dataset`` a separate validation set,
            else ``train.val_fraction`` of ``dataset`` is held out.
        out_dir: the run folder (``metrics.csv``, ``checkpoints/``, ``latest``, ``run_config.json``).
        collate: batch collation (the data layer's or :func:`metadp_deploy.policy.synthetic.collate`).
        resume: continue from ``out_dir``'s latest checkpoint.
        device: torch device (default: the local CUDA device under torchrun, else CUDA if present, else CPU).
        progress: show a tqdm progress bar (rank 0).
        observation: the data's preprocessing (``KeyposeDataset.observation``), stored in every checkpoint so
            that serving applies the same (None for data that are model inputs already, e.g. synthetic).
        data_source: where the data came from (``"twin"``, ``"real"``, ``"synthetic"``, ``"unknown"``),
            stored as ``data_source`` in every checkpoint's ``config.json``; a real-robot run refuses a
            checkpoint not trained on ``"real"`` data unless its deployment file accepts it.
        init_from: start a new run from this checkpoint's weights (a packaged one has no optimizer state):
            its model config must equal ``run.model`` (after the data's camera order and image size), the
            EMA starts from the same weights, the optimizer starts fresh and the step count continues from
            the checkpoint's, so that ``train.steps`` stays the total of the chain. The data order restarts
            at epoch 0. Not with ``resume``.
    """

    def __init__(
        self,
        run: RunConfig,
        dataset: Dataset[Any],
        out_dir: str | os.PathLike[str],
        *,
        collate: Collate,
        val_dataset: Dataset[Any] | None = None,
        resume: bool = False,
        device: str | torch.device | None = None,
        progress: bool = True,
        observation: ObservationConfig | None = None,
        data_source: str = "unknown",
        init_from: Checkpoint | None = None,
    ) -> None:
        self.rank, self.world, local = _dist_info()
        if resume and init_from is not None:
            raise ValueError("init_from: a resumed run continues its own checkpoint; pass one of the two")
        if data_source not in ("twin", "real", "synthetic", "unknown"):
            raise ValueError(f"data_source: expected twin, real, synthetic or unknown, got {data_source!r}")
        #: where the training data came from, stored in every checkpoint (a real arm refuses twin data)
        self.data_source = data_source
        #: the data's preprocessing, stored in every checkpoint so serving applies the same
        self.observation = observation
        if self.world > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
        if device is None:
            device = f"cuda:{local}" if torch.cuda.is_available() else "cpu"
        self.device = torch.device(device)
        if self.device.type == "cuda":
            torch.cuda.set_device(self.device)
        self.out = Path(out_dir)
        self.dataset, self.collate, self.progress = dataset, collate, progress and self.rank == 0
        if len(dataset) == 0:  # type: ignore[arg-type]
            raise ValueError("dataset: no training items")
        self.run = self._adapt(run, dataset)
        tc = self.run.train
        if val_dataset is not None:
            self.train_idx, self.val_idx, self.val_dataset = list(range(len(dataset))), None, val_dataset  # type: ignore[arg-type]
        else:
            self.train_idx, val = split_dataset(dataset, tc.val_fraction, tc.seed)
            self.val_idx, self.val_dataset = val, dataset
        torch.manual_seed(tc.seed)
        self.model = MetaDPModel(self.run.model).to(self.device)
        self.bank = InstructionBank(self.run.model.language)
        self.diffusion = Diffusion(self.run.model.diffusion)
        self.optimizer = torch.optim.AdamW(_param_groups(self.model, tc.weight_decay), lr=tc.lr, foreach=True)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.device.type == "cuda" and tc.amp == "fp16")
        self.ema: dict[str, torch.Tensor] | None = None
        if tc.ema_decay is not None:
            self.ema = {n: p.detach().clone() for n, p in self.model.named_parameters() if p.requires_grad}
        self.noise_gen = torch.Generator(device="cpu").manual_seed(tc.seed * 1_000_003 + self.rank + 1)
        self.step = 0
        self.epoch = 0
        self.batch_in_epoch = 0
        self.stage = 0
        self.snapshots: dict[str, torch.Tensor] = {}
        self._stage_indices = self._build_stages()
        if resume:
            self._resume()
        else:
            if self.out.exists() and latest_checkpoint(self.out) is not None:
                raise CheckpointError(
                    f"{self.out}: already holds a checkpoint; pass --resume or another --out"
                )
            if init_from is not None:
                self._init_from(init_from)
            else:
                self._snapshot("init")
        torch.manual_seed(tc.seed + 7919 * self.rank + self.step)
        if resume:
            _set_rng_state(self._resume_rng)
        self.ddp: torch.nn.Module = self.model
        if self.world > 1:
            self.ddp = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None
            )

    # ---- set-up -----------------------------------------------------------------------------------

    def _adapt(self, run: RunConfig, dataset: Dataset[Any]) -> RunConfig:
        """Take camera order and image size from the data; compute workspace bounds when asked to."""
        first = dataset[0]
        model = run.model
        cams = tuple(first["camera_names"])
        size = (int(first["rgb"].shape[-2]), int(first["rgb"].shape[-1]))
        changes: dict[str, Any] = {}
        if cams != model.camera_names:
            changes["camera_names"] = cams
        if size != model.image_size:
            changes["image_size"] = size
        if changes:
            logger.info("model config follows the data: %s", changes)
            model = dataclasses.replace(model, **changes)
        return dataclasses.replace(run, model=model)

    def _build_stages(self) -> list[list[int]]:
        tc = self.run.train
        if not tc.stages:
            return [self.train_idx]
        tasks = _tasks_of(self.dataset, self.train_idx)
        known = set(tasks)
        out: list[list[int]] = []
        active: set[str] = set()
        for k, stage in enumerate(tc.stages):
            unknown = sorted(set(stage.tasks) - known)
            if unknown:
                raise ValueError(
                    f"train.stages[{k}].tasks: {unknown} not in the data (tasks: {sorted(known)})"
                )
            active = active | set(stage.tasks) if tc.cumulative_stages else set(stage.tasks)
            out.append([i for i, t in zip(self.train_idx, tasks, strict=True) if t in active])
        return out

    def _stage_at(self, step: int) -> int:
        tc = self.run.train
        if not tc.stages:
            return 0
        acc = 0
        for k, s in enumerate(tc.stages):
            acc += s.steps
            if step < acc:
                return k
        return len(tc.stages) - 1

    def _snapshot(self, name: str) -> None:
        emb = self.model.control.meta_embedding
        if emb is not None:
            self.snapshots[name] = emb.weight.detach().float().cpu().clone()

    # ---- data -------------------------------------------------------------------------------------

    def _epoch_batches(self, stage: int, epoch: int) -> list[list[int]]:
        idx = self._stage_indices[stage]
        g = torch.Generator().manual_seed(self.run.train.seed * 7_919 + stage * 104_729 + epoch)
        perm = [idx[i] for i in torch.randperm(len(idx), generator=g).tolist()]
        per_rank = len(perm) // self.world if len(perm) >= self.world else len(perm)
        shard = perm[self.rank :: self.world][:per_rank] if self.world > 1 else perm
        bs = self.run.train.batch_size
        batches = [shard[i : i + bs] for i in range(0, len(shard), bs)]
        if len(batches) > 1 and len(batches[-1]) < bs:
            batches.pop()
        return batches

    def _loader(self, batches: list[list[int]]) -> Iterator[dict[str, Any]]:
        set_epoch = getattr(self.dataset, "set_epoch", None)
        if callable(set_epoch):
            set_epoch(self.epoch)
        # A private generator: creating the iterator must not draw from the global RNG (resume would drift).
        gen = torch.Generator().manual_seed(self.run.train.seed * 31 + self.stage * 1_009 + self.epoch)
        loader = DataLoader(
            self.dataset,
            batch_sampler=batches,
            collate_fn=self.collate,
            num_workers=self.run.train.num_workers,
            generator=gen,
        )
        return iter(loader)

    def _batches(self) -> Iterator[dict[str, Any]]:
        while True:
            stage = self._stage_at(self.step)
            if stage != self.stage:
                self.stage, self.epoch, self.batch_in_epoch = stage, 0, 0
            batches = self._epoch_batches(self.stage, self.epoch)
            for batch in self._loader(batches[self.batch_in_epoch :]):
                self.batch_in_epoch += 1
                yield batch
                if self._stage_at(self.step) != self.stage:
                    break
            else:
                self.epoch += 1
                self.batch_in_epoch = 0

    # ---- checkpoints ------------------------------------------------------------------------------

    def _inference_weights(self) -> dict[str, torch.Tensor]:
        state = {k: v.detach().cpu().clone() for k, v in self.model.state_dict().items()}
        if self.ema is not None:
            for k, v in self.ema.items():
                state[k] = v.detach().cpu().clone()
        return state

    def _config_dict(self) -> dict[str, Any]:
        out = {
            "step": self.step,
            "ema": self.ema is not None,
            "model": to_dict(self.run.model),
            "loss": to_dict(self.run.loss),
            "train": to_dict(self.run.train),
            "data_source": self.data_source,
        }
        if self.observation is not None:
            out["observation"] = self.observation.to_dict()
        return out

    def save(self) -> Path:
        """Write a checkpoint for the current step (rank 0) and prune old ones."""
        state = {
            "step": self.step,
            "epoch": self.epoch,
            "batch_in_epoch": self.batch_in_epoch,
            "stage": self.stage,
            "model": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            "ema": None if self.ema is None else {k: v.cpu() for k, v in self.ema.items()},
            "optimizer": self.optimizer.state_dict(),
            "scaler": self.scaler.state_dict(),
            "noise_gen": self.noise_gen.get_state(),
            "rng": _rng_state(),
            "world": self.world,
        }
        folder = self.out / "checkpoints" / f"step-{self.step:07d}"
        path = save_checkpoint(
            folder,
            self._config_dict(),
            self._inference_weights(),
            dict(self.bank.cache),
            meta_snapshots=self.snapshots,
            trainer_state=state,
            latest_file=self.out / "latest",
        )
        keep = self.run.train.keep_checkpoints
        old = sorted(p for p in (self.out / "checkpoints").glob("step-*") if p.is_dir())
        for p in old[:-keep]:
            shutil.rmtree(p, ignore_errors=True)
        logger.info("checkpoint %s", path)
        return path

    def _resume(self) -> None:
        folder = latest_checkpoint(self.out)
        if folder is None:
            raise CheckpointError(f"--resume: {self.out} has no checkpoint to resume from")
        ckpt = load_checkpoint(folder)
        if ckpt.model_cfg != self.run.model:
            diff = _differing_fields(ckpt.model_cfg, self.run.model)
            raise CheckpointError(f"--resume: the model config differs from the checkpoint's in {diff}")
        state = ckpt.trainer_state()
        if int(state.get("world", 1)) != self.world:
            logger.warning(
                "resuming a %s-process run with %s processes: the data order changes",
                state.get("world"),
                self.world,
            )
        self.model.load_state_dict(state["model"])
        if self.ema is not None:
            if state["ema"] is None:
                raise CheckpointError("--resume: EMA is on but the checkpoint has no EMA weights")
            self.ema = {k: v.to(self.device) for k, v in state["ema"].items()}
        self.optimizer.load_state_dict(state["optimizer"])
        # The run config's learning rate applies from here on (the optimizer state would restore the old one
        # silently); an unchanged rate keeps the resumed run bit-identical to an uninterrupted one.
        lr = self.run.train.lr
        old = sorted({float(g["lr"]) for g in self.optimizer.param_groups})
        if old != [lr]:
            logger.info("--resume: learning rate %s → %s (train.lr)", ", ".join(f"{v:g}" for v in old), lr)
        for g in self.optimizer.param_groups:
            g["lr"] = lr
        self.scaler.load_state_dict(state["scaler"])
        self.noise_gen.set_state(state["noise_gen"])
        self.step, self.epoch = int(state["step"]), int(state["epoch"])
        self.batch_in_epoch, self.stage = int(state["batch_in_epoch"]), int(state["stage"])
        self.bank.cache.update(ckpt.instructions)
        self.snapshots = dict(ckpt.meta_snapshots)
        self._resume_rng = state["rng"]
        logger.info("resumed from %s at step %d", folder, self.step)

    def _init_from(self, ckpt: Checkpoint) -> None:
        """Warm start from ``ckpt``'s (inference) weights: see ``init_from`` in the class docstring."""
        where = f"--init-from {ckpt.path}"
        if ckpt.model_cfg != self.run.model:
            diff = _differing_fields(ckpt.model_cfg, self.run.model)
            raise CheckpointError(f"{where}: the model config differs from the run's in {diff}")
        if self.observation is not None and ckpt.observation != self.observation:
            raise CheckpointError(
                f"{where}: trained with preprocessing {ckpt.observation.to_dict()}, the data give "
                f"{self.observation.to_dict()}"
            )
        load_model_state(self.model, ckpt.weights, where)
        if self.ema is not None:
            self.ema = {n: p.detach().clone() for n, p in self.model.named_parameters() if p.requires_grad}
        self.step = ckpt.step
        if self.step >= self.run.train.steps:
            raise CheckpointError(
                f"{where}: the checkpoint is at step {self.step}; train.steps (--train-steps) "
                f"{self.run.train.steps} is the total of the chain, so it must be larger"
            )
        self.bank.cache.update(ckpt.instructions)
        self.snapshots = dict(ckpt.meta_snapshots) or self.snapshots
        if not self.snapshots:
            self._snapshot("init")
        logger.info("initialised from %s at step %d (weights only: a fresh optimizer)", ckpt.path, self.step)

    # ---- the loop ---------------------------------------------------------------------------------

    def _ema_update(self) -> None:
        if self.ema is None or self.run.train.ema_decay is None:
            return
        d = self.run.train.ema_decay
        with torch.no_grad():
            for n, p in self.model.named_parameters():
                if n in self.ema:
                    self.ema[n].mul_(d).add_(p.detach(), alpha=1 - d)

    def _autocast(self) -> contextlib.AbstractContextManager[Any]:
        amp = self.run.train.amp
        if self.device.type != "cuda" or amp == "none":
            return contextlib.nullcontext()
        return torch.autocast("cuda", dtype=torch.bfloat16 if amp == "bf16" else torch.float16)

    def train_step(self, batch: dict[str, Any]) -> dict[str, float]:
        """One optimizer step on a collated batch; returns the loss parts."""
        pb = prepare_batch(batch, self.run.model, self.bank, self.device)
        x_t, eps, t = self.diffusion.noisy_inputs(pb.x0, self.noise_gen)
        self.model.train()
        with self._autocast():
            out = self.ddp(*pb.encode_args(), x_t, t, pb.meta)
        terms = Diffusion.loss(out, eps, pb.target_open, self.run.loss)
        if not bool(torch.isfinite(terms.total)):
            raise FloatingPointError(f"step {self.step}: the loss is not finite ({terms})")
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(terms.total).backward()  # type: ignore[no-untyped-call]
        if self.run.train.grad_clip is not None:
            self.scaler.unscale_(self.optimizer)
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.run.train.grad_clip)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self._ema_update()
        self.step += 1
        return {
            "loss": float(terms.total.detach()),
            "loss_pos": terms.pos,
            "loss_rot": terms.rot,
            "loss_open": terms.open,
        }

    def _val_batches(self) -> list[PreparedBatch]:
        idx = list(range(len(self.val_dataset))) if self.val_idx is None else self.val_idx  # type: ignore[arg-type]
        if self.run.train.stages:
            stage_tasks: set[str] = set()
            for k in range(self.stage + 1):
                stage_tasks |= set(self.run.train.stages[k].tasks)
            idx = [i for i, t in zip(idx, _tasks_of(self.val_dataset, idx), strict=True) if t in stage_tasks]
        bs = self.run.train.batch_size
        chunks = [idx[i : i + bs] for i in range(0, len(idx), bs)][: self.run.train.val_batches]
        return [
            prepare_batch(
                self.collate([self.val_dataset[i] for i in c]), self.run.model, self.bank, self.device
            )
            for c in chunks
        ]

    def validate(self) -> ValMetrics | None:
        """Validation on the held-out items with the inference (EMA) weights; None without held-out data."""
        batches = self._val_batches()
        if not batches:
            return None
        model = self.model
        if self.ema is not None:
            model = MetaDPModel(self.run.model, load_backbone_weights=False).to(self.device)
            model.load_state_dict(self._inference_weights())
        tc = self.run.train
        return evaluate(
            model,
            self.diffusion,
            batches,
            sampler=tc.val_sampler,
            steps=tc.val_steps,
            seed=tc.seed + 17,
            loss_cfg=self.run.loss,
        )

    def fit(self, steps: int | None = None) -> ValMetrics | None:
        """Train until ``steps`` (default: the config's total); returns the last validation metrics."""
        tc = self.run.train
        total = steps if steps is not None else tc.total_steps
        if self.rank == 0:
            self.out.mkdir(parents=True, exist_ok=True)
            import json

            atomic_write_text(self.out / "run_config.json", json.dumps(to_dict(self.run), indent=2) + "\n")
        metrics = _Metrics(self.out / "metrics.csv") if self.rank == 0 else None
        from tqdm import tqdm

        bar = tqdm(
            total=total,
            initial=self.step,
            disable=not self.progress,
            desc="train",
            unit="step",
            dynamic_ncols=True,
        )
        last_val: ValMetrics | None = None
        t_last, s_last = time.perf_counter(), self.step
        try:
            batches = self._batches()
            while self.step < total:
                stage_before = self._stage_at(self.step)
                parts = self.train_step(next(batches))
                bar.update(1)
                if self._stage_at(self.step) != stage_before or self.step == total:
                    self._snapshot(f"stage-{stage_before}" if tc.stages else "final")
                if self.step % tc.log_every == 0 or self.step == total:
                    now = time.perf_counter()
                    rate = (self.step - s_last) / max(now - t_last, 1e-9)
                    t_last, s_last = now, self.step
                    bar.set_postfix(loss=f"{parts['loss']:.4f}", sps=f"{rate:.2f}")
                    if metrics is not None:
                        metrics.write(
                            {
                                "step": self.step,
                                "split": "train",
                                "lr": tc.lr,
                                "steps_per_s": rate,
                                "stage": self.stage,
                                **parts,
                            }
                        )
                if self.rank == 0 and (self.step % tc.val_every == 0 or self.step == total):
                    val = self.validate()
                    if val is not None:
                        last_val = val
                        logger.info(
                            "step %d val: loss %.4f, pos %.1f mm, rot %.1f deg, open %.2f (%d items)",
                            self.step,
                            val.loss,
                            val.pos_err_mm,
                            val.rot_err_deg,
                            val.open_acc,
                            val.count,
                        )
                        if metrics is not None:
                            metrics.write(
                                {
                                    "step": self.step,
                                    "split": "val",
                                    "loss": val.loss,
                                    "pos_err_mm": val.pos_err_mm,
                                    "rot_err_deg": val.rot_err_deg,
                                    "open_acc": val.open_acc,
                                    "stage": self.stage,
                                }
                            )
                if self.rank == 0 and (self.step % tc.ckpt_every == 0 or self.step == total):
                    self.save()
                if self.world > 1 and self.step % tc.ckpt_every == 0:
                    dist.barrier()
        finally:
            bar.close()
            if metrics is not None:
                metrics.close()
        return last_val

    def close(self) -> None:
        """Leave the process group (when this trainer joined one)."""
        if self.world > 1 and dist.is_initialized():
            dist.barrier()
            dist.destroy_process_group()
