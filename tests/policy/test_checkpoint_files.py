"""Broken checkpoint files end with a clear error that names the file and the cause, never a traceback."""

from __future__ import annotations

import json
import logging
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from metadp_deploy import cli
from metadp_deploy.policy.api import MetaDPPolicy
from metadp_deploy.policy.checkpoint import CheckpointError, load_checkpoint

SHIPPED = Path(__file__).resolve().parents[2] / "python" / "metadp_deploy" / "assets" / "default_checkpoint"


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _empty(path: Path) -> None:
    path.write_bytes(b"")


def _garbage_header(path: Path) -> None:
    path.write_bytes(b"\xff" * 64)


@pytest.fixture
def checkpoint(tmp_path: Path) -> Path:
    folder = tmp_path / "ckpt"
    shutil.copytree(SHIPPED, folder)
    return folder


@pytest.mark.parametrize(
    "damage", [_truncate, _empty, _garbage_header], ids=["truncated", "empty", "garbage"]
)
@pytest.mark.parametrize(
    "name", ["model.safetensors", "instructions.safetensors", "meta_snapshots.safetensors"]
)
def test_corrupt_safetensors_name_the_file(
    checkpoint: Path, name: str, damage: Callable[[Path], None]
) -> None:
    damage(checkpoint / name)
    with pytest.raises(
        CheckpointError, match=rf"{name}: not a readable safetensors file .*truncated or corrupt"
    ):
        load_checkpoint(checkpoint)


def test_config_that_does_not_match_the_weights(checkpoint: Path) -> None:
    cfg = json.loads((checkpoint / "config.json").read_text())
    cfg["model"]["width"] = cfg["model"]["width"] * 2
    (checkpoint / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(
        CheckpointError, match=r"model.safetensors against its config.json: the weights do not"
    ):
        MetaDPPolicy.from_checkpoint(checkpoint)


@pytest.mark.parametrize("text", ["", "{", "[1, 2]", '{"format": "metadp-policy/1"}'])
def test_bad_config_json(checkpoint: Path, text: str) -> None:
    (checkpoint / "config.json").write_text(text)
    with pytest.raises(CheckpointError, match=r"config.json"):
        load_checkpoint(checkpoint)


def test_cli_reports_a_corrupt_checkpoint_in_one_line(
    checkpoint: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    _truncate(checkpoint / "model.safetensors")
    with caplog.at_level(logging.ERROR):
        code = cli.main(["viz-meta", str(checkpoint), "--out", str(tmp_path / "meta.png")])
    assert code == 1
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1
    message = errors[0].getMessage()
    assert str(checkpoint / "model.safetensors") in message
    assert "Error:" not in message  # no exception class names
    assert not errors[0].exc_info  # no traceback without -v
    assert not (tmp_path / "meta.png").exists()


def test_cpu_small_preset_is_the_shipped_checkpoints_configuration() -> None:
    """A fresh ``cpu-small`` run samples and sizes its images as the shipped checkpoint does."""
    from metadp_deploy.config import to_dict
    from metadp_deploy.policy.config import preset

    shipped = load_checkpoint(SHIPPED).model_cfg
    fresh = preset("cpu-small").model
    assert fresh.image_size == shipped.image_size == (256, 256)
    assert (fresh.diffusion.sampler, fresh.diffusion.inference_steps) == ("ddim", 10)
    assert to_dict(fresh.diffusion) == to_dict(shipped.diffusion)
    assert fresh.backbone == shipped.backbone and fresh.width == shipped.width


def test_tiny_preset_on_an_episode_store_is_a_usage_error(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    from metadp_deploy.data import EpisodeStore

    EpisodeStore(tmp_path / "store", create=True)
    code = cli.main(
        ["train", "--data", str(tmp_path / "store"), "--out", str(tmp_path / "run"), "--preset", "tiny"]
    )
    assert code == 2
    assert "synthetic data only" in caplog.text


@pytest.mark.slow  # loads and samples the shipped checkpoint for every label
def test_meta_picture_of_the_shipped_checkpoint(tmp_path: Path) -> None:
    """The control module's outputs per label differ (the labels count) and the picture is written."""
    import numpy as np

    from metadp_deploy.commands.viz_meta import control_module_outputs

    ckpt = load_checkpoint(SHIPPED)
    film, time_part, meta_part = control_module_outputs(ckpt)
    n_labels = len(ckpt.model_cfg.meta_labels)
    assert film.shape[:2] == (n_labels, ckpt.model_cfg.diffusion.num_steps)
    np.testing.assert_allclose(film[2, 7], time_part[7] + meta_part[2])
    assert np.linalg.norm(meta_part, axis=1).min() > 0.1 * np.linalg.norm(time_part, axis=1).mean()
    out = tmp_path / "meta.png"
    assert cli.main(["viz-meta", str(SHIPPED), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
