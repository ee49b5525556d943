"""The trainer: one step changes what the meta label does, bit-exact resume, the staged schedule, learning,
the ``train``/``viz-meta`` commands end to end, and DDP with two gloo processes (slow)."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import torch

from metadp_deploy import cli
from metadp_deploy.policy.batch import prepare_batch
from metadp_deploy.policy.config import RunConfig, StageConfig
from metadp_deploy.policy.synthetic import SyntheticKeyposeDataset, collate
from metadp_deploy.policy.training import Trainer, evaluate


def _run(run: RunConfig, **train: object) -> RunConfig:
    base: dict[str, Any] = dict(
        val_every=10_000, ckpt_every=10_000, log_every=1, val_fraction=0.0, batch_size=4
    )
    base.update(train)
    return dataclasses.replace(run, train=dataclasses.replace(run.train, **base))


def test_meta_label_changes_output_after_one_step(
    tmp_path: Path, tiny_run: RunConfig, dataset: SyntheticKeyposeDataset, make_batch: Any
) -> None:
    trainer = Trainer(_run(tiny_run, steps=1), dataset, tmp_path / "run", collate=collate, progress=False)
    raw, pb = make_batch(trainer.run.model, dataset, [0, 1, 2, 3])
    model = trainer.model.eval()
    with torch.no_grad():
        ctx = model.encode(*pb.encode_args())
        t = torch.full((4,), 30)
        before = [model.head(ctx, pb.x0, model.control(t, torch.full((4,), k))) for k in (0, 2)]
    torch.testing.assert_close(before[0], before[1], atol=0, rtol=0)  # zero-initialised control module
    trainer.train_step(raw)
    model.eval()
    with torch.no_grad():
        ctx = model.encode(*pb.encode_args())
        after = [model.head(ctx, pb.x0, model.control(t, torch.full((4,), k))) for k in (0, 2)]
    assert float((after[0] - after[1]).abs().max()) > 1e-6


def test_resume_equals_uninterrupted_run(tmp_path: Path, tiny_run: RunConfig) -> None:
    ds = SyntheticKeyposeDataset(3, image_size=(32, 32))
    run = _run(tiny_run, steps=6, ckpt_every=3, ema_decay=0.9, grad_clip=1.0)
    run = dataclasses.replace(run, model=dataclasses.replace(run.model, lang_dropout=0.1))
    full = Trainer(run, ds, tmp_path / "full", collate=collate, progress=False)
    full.fit()
    part = Trainer(run, ds, tmp_path / "part", collate=collate, progress=False)
    part.fit(steps=3)
    with pytest.raises(ValueError, match="already holds a checkpoint"):
        Trainer(run, ds, tmp_path / "part", collate=collate, progress=False)
    resumed = Trainer(run, ds, tmp_path / "part", collate=collate, progress=False, resume=True)
    assert resumed.step == 3
    resumed.fit()
    assert resumed.step == full.step == 6
    for (name, a), (_, b) in zip(
        full.model.state_dict().items(), resumed.model.state_dict().items(), strict=True
    ):
        assert torch.equal(a, b), name
    assert full.ema is not None and resumed.ema is not None
    assert all(torch.equal(full.ema[k], resumed.ema[k]) for k in full.ema)
    sa, sb = full.optimizer.state_dict()["state"], resumed.optimizer.state_dict()["state"]
    assert all(torch.equal(sa[k]["exp_avg"], sb[k]["exp_avg"]) for k in sa)
    rows = (tmp_path / "part" / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("step,split,loss") and len(rows) == 1 + 6


def test_resume_applies_the_run_configs_learning_rate(
    tmp_path: Path, tiny_run: RunConfig, caplog: pytest.LogCaptureFixture
) -> None:
    ds = SyntheticKeyposeDataset(2, image_size=(32, 32))
    run = _run(tiny_run, steps=2, ckpt_every=2, lr=3e-4)
    Trainer(run, ds, tmp_path / "run", collate=collate, progress=False).fit()
    slower = dataclasses.replace(run, train=dataclasses.replace(run.train, steps=4, lr=1e-4))
    with caplog.at_level("INFO", logger="metadp_deploy.policy.training"):
        resumed = Trainer(slower, ds, tmp_path / "run", collate=collate, progress=False, resume=True)
    assert {g["lr"] for g in resumed.optimizer.param_groups} == {1e-4}
    assert "learning rate 0.0003 → 0.0001" in caplog.text
    resumed.fit()
    assert resumed.step == 4


def _packaged(run_dir: Path, dest: Path) -> Path:
    """A run's latest checkpoint without its optimizer state, as ``scripts/default_checkpoint/package.py``
    ships it."""
    from metadp_deploy.policy.checkpoint import latest_checkpoint

    src = latest_checkpoint(run_dir)
    assert src is not None
    shutil.copytree(src, dest, ignore=shutil.ignore_patterns("trainer_state.pt"))
    return dest


def test_init_from_a_packaged_checkpoint_continues_its_weights_and_step(
    tmp_path: Path, tiny_run: RunConfig
) -> None:
    from metadp_deploy.policy.checkpoint import CheckpointError, load_checkpoint

    ds = SyntheticKeyposeDataset(3, image_size=(32, 32))
    run = _run(tiny_run, steps=3, ckpt_every=3, ema_decay=0.9)
    Trainer(run, ds, tmp_path / "first", collate=collate, progress=False).fit()
    pkg = load_checkpoint(_packaged(tmp_path / "first", tmp_path / "pkg"))
    more = dataclasses.replace(run, train=dataclasses.replace(run.train, steps=5, lr=1e-4, ckpt_every=5))
    warm = Trainer(more, ds, tmp_path / "second", collate=collate, progress=False, init_from=pkg)
    # the packaged (EMA) weights, the EMA started from them, a fresh optimizer, the step count continued
    assert warm.step == 3
    assert all(torch.equal(v, pkg.weights[k]) for k, v in warm.model.state_dict().items())
    assert warm.ema is not None and all(torch.equal(v, pkg.weights[k]) for k, v in warm.ema.items())
    assert warm.optimizer.state_dict()["state"] == {}
    assert set(warm.snapshots) == set(pkg.meta_snapshots)
    warm.fit()
    assert warm.step == 5
    assert load_checkpoint(tmp_path / "second" / "checkpoints" / "step-0000005").step == 5
    assert any(not torch.equal(v, pkg.weights[k]) for k, v in warm.model.state_dict().items())
    # what cannot be continued is refused, naming why
    wider = dataclasses.replace(more, model=dataclasses.replace(more.model, width=more.model.width * 2))
    with pytest.raises(CheckpointError, match=r"differs from the run's in \['width'\]"):
        Trainer(wider, ds, tmp_path / "x", collate=collate, progress=False, init_from=pkg)
    with pytest.raises(CheckpointError, match=r"at step 3.*must be larger"):
        Trainer(run, ds, tmp_path / "y", collate=collate, progress=False, init_from=pkg)
    with pytest.raises(ValueError, match="one of the two"):
        Trainer(more, ds, tmp_path / "second", collate=collate, progress=False, resume=True, init_from=pkg)
    with pytest.raises(ValueError, match="already holds a checkpoint"):
        Trainer(more, ds, tmp_path / "second", collate=collate, progress=False, init_from=pkg)


def test_staged_schedule_trains_task_subsets_and_snapshots_meta(
    tmp_path: Path, tiny_run: RunConfig, dataset: SyntheticKeyposeDataset
) -> None:
    stages = (StageConfig(("pick_block",), 2), StageConfig(("lift_block",), 2))
    trainer = Trainer(
        _run(tiny_run, stages=stages, ckpt_every=2), dataset, tmp_path / "dt", collate=collate, progress=False
    )
    pick = {i for i in range(len(dataset)) if dataset.task_of(i) == "pick_block"}
    assert set(trainer._stage_indices[0]) == pick
    assert set(trainer._stage_indices[1]) == set(range(len(dataset)))  # cumulative
    trainer.fit()
    assert trainer.step == 4
    assert set(trainer.snapshots) == {"init", "stage-0", "stage-1"}
    assert not torch.equal(trainer.snapshots["init"], trainer.snapshots["stage-1"])
    with pytest.raises(ValueError, match=r"stages\[0\].tasks"):
        Trainer(
            _run(tiny_run, stages=(StageConfig(("push",), 1),)), dataset, tmp_path / "bad", collate=collate
        )


def test_training_reduces_the_error_quickly(tmp_path: Path, tiny_run: RunConfig) -> None:
    ds = SyntheticKeyposeDataset(1, image_size=(32, 32))
    trainer = Trainer(
        _run(tiny_run, steps=100, batch_size=4), ds, tmp_path / "fast", collate=collate, progress=False
    )
    # each keypose 4 times: the loss is then averaged over 4 noise draws per item
    pb = prepare_batch(
        collate([ds[i % len(ds)] for i in range(4 * len(ds))]), trainer.run.model, trainer.bank
    )

    def err() -> float:
        return evaluate(
            trainer.model,
            trainer.diffusion,
            [pb],
            sampler="ddim",
            steps=10,
            seed=0,
            loss_cfg=trainer.run.loss,
        ).loss

    before = err()
    trainer.fit()
    after = err()
    assert after < 0.93 * before, (before, after)  # 0.89 here; a broken training step stays near 1


@pytest.mark.slow
def test_overfit_tiny_dataset_position_error_bound(tmp_path: Path, tiny_run: RunConfig) -> None:
    """1500 steps on 2 synthetic episodes (8 keyposes): mean position error under 120 mm (workspace 1 m)."""
    ds = SyntheticKeyposeDataset(2, image_size=(32, 32))
    trainer = Trainer(
        _run(tiny_run, steps=1500, batch_size=8), ds, tmp_path / "overfit", collate=collate, progress=False
    )
    pb = prepare_batch(collate([ds[i] for i in range(len(ds))]), trainer.run.model, trainer.bank)
    trainer.fit()
    m = evaluate(
        trainer.model, trainer.diffusion, [pb], sampler="ddim", steps=10, seed=0, loss_cfg=trainer.run.loss
    )
    assert m.pos_err_mm < 120.0, m
    assert m.open_acc == 1.0, m


@pytest.mark.slow  # 15 s: with the slow tests (keeps the default selection under 10 min)
def test_train_and_viz_meta_commands_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    toml = tmp_path / "run.toml"
    toml.write_text(
        'preset = "tiny"\n[train]\nval_every = 2\nckpt_every = 2\nval_fraction = 0.34\n'
        "batch_size = 4\nval_steps = 3\nlog_every = 1\n[model]\nfps_factor = 8\n"
    )
    base = [
        "train",
        "--data",
        "synthetic:3:pick_block,lift_block",
        "--out",
        str(out),
        "--config",
        str(toml),
        "--no-progress",
        "--json",
    ]
    assert cli.main([*base, "--train-steps", "2"]) == 0
    first = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert first["step"] == 2 and set(first["val"]) >= {"pos_err_mm", "rot_err_deg", "open_acc"}
    assert cli.main([*base, "--train-steps", "4", "--resume"]) == 0
    second = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert second["step"] == 4
    cfg = json.loads((out / "checkpoints" / "step-0000004" / "config.json").read_text())
    assert cfg["model"]["fps_factor"] == 8 and cfg["step"] == 4
    assert cfg["data_source"] == "synthetic"
    metrics = (out / "metrics.csv").read_text()
    assert ",val," in metrics and metrics.count(",train,") == 4
    assert second["curves"] == str(out / "curves.png") and (out / "curves.png").stat().st_size > 1000
    assert cli.main(["plot", str(out), "--out", str(tmp_path / "c.png"), "--json"]) == 0
    plotted = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert plotted["last"]["train"]["step"] == 4 and "pos_err_mm" in plotted["last"]["val"]
    assert cli.main(["plot", str(out), "--out", str(tmp_path / "c.png")]) == 2  # exists, no --force
    png = tmp_path / "meta.png"
    assert cli.main(["viz-meta", str(out), "--out", str(png), "--json"]) == 0
    viz = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert png.stat().st_size > 1000 and viz["snapshots"][0] == "init" and len(viz["labels"]) == 4
    assert set(viz["meta_share"]) == set(viz["labels"]) and viz["label_gap"] >= 0
    assert cli.main(["viz-meta", str(out), "--out", str(png)]) == 2  # exists: --force to overwrite
    assert cli.main(["viz-meta", str(out), "--out", str(png), "--force", "--method", "tsne"]) == 0
    # a new run from the packaged weights of the first: the step count goes on from 4
    pkg = _packaged(out, tmp_path / "pkg")
    warm = [*base[:4], str(tmp_path / "warm"), *base[5:], "--init-from", str(pkg)]
    assert cli.main([*warm, "--train-steps", "6"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["step"] == 6
    assert cli.main([*warm, "--train-steps", "8", "--resume"]) == 2  # one of the two
    # bad input ends the command with an error, not a traceback
    assert cli.main(["train", "--data", "synthetic:x", "--out", str(tmp_path / "x"), "--preset", "tiny"]) == 1
    assert cli.main(["train", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "y")]) == 1


@pytest.mark.slow
def test_ddp_two_gloo_processes(tmp_path: Path) -> None:
    env = dict(os.environ, OMP_NUM_THREADS="1", CUDA_VISIBLE_DEVICES="")
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc-per-node",
        "2",
        "-m",
        "metadp_deploy.cli",
        "train",
        "--data",
        "synthetic:4",
        "--preset",
        "tiny",
        "--out",
        str(tmp_path / "ddp"),
        "--train-steps",
        "4",
        "--batch-size",
        "2",
        "--no-progress",
        "--json",
    ]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240, check=False)
    assert res.returncode == 0, res.stderr[-3000:]
    result = json.loads(res.stdout.strip().splitlines()[-1])
    assert result["step"] == 4
    assert (tmp_path / "ddp" / "checkpoints" / "step-0000004" / "model.safetensors").is_file()
