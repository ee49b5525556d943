"""Shared fixtures of the policy tests: tiny configs, synthetic batches."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest
import torch

from metadp_deploy.policy.batch import PreparedBatch, prepare_batch
from metadp_deploy.policy.config import ModelConfig, RunConfig, preset
from metadp_deploy.policy.language import InstructionBank
from metadp_deploy.policy.synthetic import SyntheticKeyposeDataset, collate


@pytest.fixture
def tiny_run() -> RunConfig:
    return preset("tiny")


@pytest.fixture
def tiny_cfg(tiny_run: RunConfig) -> ModelConfig:
    return tiny_run.model


@pytest.fixture
def dataset() -> SyntheticKeyposeDataset:
    return SyntheticKeyposeDataset(
        3, image_size=(32, 32), camera_names=("front", "wrist"), tasks=("pick_block", "lift_block")
    )


MakeBatch = Callable[[ModelConfig, SyntheticKeyposeDataset, list[int]], tuple[dict[str, Any], PreparedBatch]]


def _make_batch(
    cfg: ModelConfig, ds: SyntheticKeyposeDataset, idx: list[int]
) -> tuple[dict[str, Any], PreparedBatch]:
    raw = collate([ds[i] for i in idx])
    return raw, prepare_batch(raw, cfg, InstructionBank(cfg.language))


@pytest.fixture
def make_batch() -> MakeBatch:
    """``make_batch(cfg, dataset, indices) -> (collated batch, PreparedBatch)``."""
    return _make_batch


@pytest.fixture
def batch(tiny_cfg: ModelConfig, dataset: SyntheticKeyposeDataset) -> PreparedBatch:
    torch.manual_seed(0)
    return _make_batch(tiny_cfg, dataset, [0, 1, 4, 6])[1]


@pytest.fixture(autouse=True)
def _one_torch_thread() -> Iterator[None]:
    """Tiny models run far faster on one thread, above all on a shared, oversubscribed CPU."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
