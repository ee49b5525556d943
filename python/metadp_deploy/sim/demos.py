"""Demonstration generation: expert rollouts of a twin task written to an episode store.

Deterministic and resumable:

- Episode ``i`` is named ``<task>-s<seed>-<i:06d>`` and depends only on ``(seed, i)``: it runs in a fresh
  world with scene seed ``seed * 1_000_003 + i`` and variation ``i % num_variations`` (or the fixed one).
- A rerun skips complete episodes (the store lists only fully written ones) and known failures (kept in
  ``DIR/.sim-demos.json``), and continues with new indices until ``episodes`` successes are stored.
- Failed expert episodes are dropped and counted; at most ``ceil(episodes * max_attempts_factor)``
  indices are tried.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import logging
import math
import multiprocessing
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from metadp_deploy.fileio import atomic_write_text

logger = logging.getLogger(__name__)

__all__ = ["DemoConfig", "DemoReport", "episode_name", "generate_demos", "run_one"]

MANIFEST = ".sim-demos.json"


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """What to generate.

    Attributes:
        task: task name.
        robot: twin robot (``"sim-ur3"``/``"sim-panda"``; None: the task's robot).
        episodes: number of successful episodes wanted in the store.
        out: store folder.
        workers: worker processes (1: in this process).
        seed: base seed.
        rig: camera rig (None: the robot's default).
        variation: fixed variation (None: cycle through all).
        image_every: also render every N control frames (0: keyframes only).
        depth: ``"uint16"`` (mm) or ``"float32"`` (m).
        max_attempts_factor: give up after ``ceil(episodes * factor)`` indices.
        grasp_jitter: the expert grasps up to this far off the object's centre, metres (uniform in a disc,
            seeded per episode; :meth:`metadp_deploy.sim.tasks.base.Task.grasp_offset`), so that the
            demonstrations show off-centre grasps and the placement that corrects them. 0: centred grasps.
            Such an episode's metadata holds the offset (``grasp_offset_m``) and, as ``perturbed_labels``,
            the stages whose targets it moved (:attr:`~metadp_deploy.sim.tasks.base.Task.grasp_labels`),
            which training leaves out by default (``DatasetConfig.perturbed``).
    """

    task: str
    out: Path
    episodes: int
    robot: str | None = None
    workers: int = 1
    seed: int = 0
    rig: str | None = None
    variation: int | None = None
    image_every: int = 0
    depth: str = "uint16"
    max_attempts_factor: float = 2.0
    grasp_jitter: float = 0.0

    def __post_init__(self) -> None:
        from metadp_deploy.sim.tasks.registry import TASK_ROBOTS

        if self.task not in TASK_ROBOTS:
            raise ValueError(f"task: unknown task {self.task!r}; expected one of {list(TASK_ROBOTS)}")
        if self.robot is not None and self.robot != TASK_ROBOTS[self.task]:
            raise ValueError(
                f"robot: task {self.task!r} is defined for {TASK_ROBOTS[self.task]!r}, got {self.robot!r}"
            )
        if self.episodes < 1:
            raise ValueError(f"episodes: expected >= 1, got {self.episodes}")
        if self.workers < 1:
            raise ValueError(f"workers: expected >= 1, got {self.workers}")
        if self.seed < 0:
            raise ValueError(f"seed: expected >= 0, got {self.seed}")
        if self.image_every < 0:
            raise ValueError(f"image_every: expected >= 0, got {self.image_every}")
        if self.depth not in ("uint16", "float32"):
            raise ValueError(f"depth: expected 'uint16' or 'float32', got {self.depth!r}")
        if not (math.isfinite(self.grasp_jitter) and 0.0 <= self.grasp_jitter <= 0.02):
            raise ValueError(f"grasp_jitter: expected 0 to 0.02 m, got {self.grasp_jitter!r}")
        if not self.max_attempts_factor >= 1.0:
            raise ValueError(f"max_attempts_factor: expected >= 1, got {self.max_attempts_factor}")


@dataclasses.dataclass
class DemoReport:
    """Outcome of :func:`generate_demos`.

    Attributes:
        written: episodes written by this run.
        skipped: episodes already in the store.
        failed: expert failures of this run (dropped).
        failed_before: failures recorded by earlier runs (skipped).
        seconds: wall time.
    """

    written: int = 0
    skipped: int = 0
    failed: int = 0
    failed_before: int = 0
    seconds: float = 0.0

    @property
    def episodes_per_minute(self) -> float:
        """Throughput of this run (written episodes per wall-clock minute)."""
        return 60.0 * self.written / self.seconds if self.seconds > 0 else 0.0


def episode_name(task: str, seed: int, index: int) -> str:
    """The store name of episode ``index``."""
    return f"{task}-s{seed}-{index:06d}"


def run_one(cfg: DemoConfig, index: int) -> tuple[int, bool, str | None]:
    """Roll out and store episode ``index`` in a fresh world. Returns ``(index, success, error)``."""
    from metadp_deploy.data import EpisodeStore
    from metadp_deploy.sim.env import TwinEnv

    with TwinEnv(cfg.task, robot=cfg.robot, rig=cfg.rig) as env:
        nvar = env.task.num_variations
        variation = cfg.variation if cfg.variation is not None else index % nvar
        env.task.grasp_jitter = cfg.grasp_jitter
        env.reset(cfg.seed * 1_000_003 + index, variation)
        result = env.run_expert(images=True, image_every=cfg.image_every)
        if not result.success:
            return index, False, result.error or "the success check failed at the end of the expert"
        episode = result.to_episode(episode_name(cfg.task, cfg.seed, index), depth=cfg.depth)
        if cfg.grasp_jitter > 0.0 and env.task.grasp_labels:
            # the stages whose target the offset moves: the data layer leaves them out of training
            offset = [round(float(v), 6) for v in env.task.grasp_offset()]
            metadata = {
                **episode.metadata,
                "grasp_offset_m": offset,
                "perturbed_labels": list(env.task.grasp_labels),
            }
            episode = dataclasses.replace(episode, metadata=metadata)
    EpisodeStore(cfg.out).write(episode, overwrite=False)
    return index, True, None


def _load_manifest(path: Path) -> dict[str, Any]:
    if not path.is_file():
        return {"failed": {}}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: unreadable demo manifest ({exc}); remove it to start over") from exc
    if not isinstance(data, dict) or not isinstance(data.get("failed"), dict):
        raise ValueError(f"{path}: not a demo manifest (no 'failed' table)")
    return data


def generate_demos(cfg: DemoConfig, *, progress: bool = True) -> DemoReport:
    """Generate episodes until ``cfg.episodes`` successful ones are in ``cfg.out`` (see the module doc)."""
    from tqdm import tqdm

    from metadp_deploy.data import EpisodeStore

    t0 = time.perf_counter()
    store = EpisodeStore(cfg.out, create=True)
    store.clean_partial()
    manifest_path = Path(cfg.out) / MANIFEST
    manifest = _load_manifest(manifest_path)
    failed: dict[str, str] = manifest["failed"]
    have = set(store.names())
    report = DemoReport(failed_before=sum(1 for n in failed if n.startswith(f"{cfg.task}-s{cfg.seed}-")))
    max_index = math.ceil(cfg.episodes * cfg.max_attempts_factor)
    mine = [n for n in have if n.startswith(f"{cfg.task}-s{cfg.seed}-")]
    report.skipped = len(mine)
    need = cfg.episodes - len(mine)
    if need <= 0:
        report.seconds = time.perf_counter() - t0
        return report

    def todo() -> Iterator[int]:
        for i in range(max_index):
            name = episode_name(cfg.task, cfg.seed, i)
            if name not in have and name not in failed:
                yield i

    def record(index: int, ok: bool, error: str | None) -> None:
        if ok:
            report.written += 1
        else:
            report.failed += 1
            failed[episode_name(cfg.task, cfg.seed, index)] = error or "failed"
            manifest["config"] = {
                "task": cfg.task,
                "seed": cfg.seed,
                "variation": cfg.variation,
                "rig": cfg.rig,
                "grasp_jitter": cfg.grasp_jitter,
            }
            atomic_write_text(manifest_path, json.dumps(manifest, indent=1, sort_keys=True))
            logger.info("episode %d failed (dropped): %s", index, error)

    bar = tqdm(total=need, desc=f"sim-demos {cfg.task}", unit="ep", disable=not progress)
    indices = todo()
    try:
        if cfg.workers == 1:
            for i in indices:
                if report.written >= need:
                    break
                _, ok, err = run_one(cfg, i)
                record(i, ok, err)
                bar.update(int(ok))
        else:
            ctx = multiprocessing.get_context("spawn")
            with concurrent.futures.ProcessPoolExecutor(cfg.workers, mp_context=ctx) as pool:
                running: set[concurrent.futures.Future[tuple[int, bool, str | None]]] = set()
                exhausted = False
                while True:
                    while (
                        not exhausted and len(running) < cfg.workers and report.written + len(running) < need
                    ):
                        nxt = next(indices, None)
                        if nxt is None:
                            exhausted = True
                            break
                        running.add(pool.submit(run_one, cfg, nxt))
                    if not running:
                        break
                    done, running = concurrent.futures.wait(
                        running, return_when=concurrent.futures.FIRST_COMPLETED
                    )
                    for fut in done:
                        i, ok, err = fut.result()
                        record(i, ok, err)
                        bar.update(int(ok))
    finally:
        bar.close()
    if report.written < need:
        logger.warning(
            "%s: only %d of %d episodes succeeded within %d indices", cfg.out, report.written, need, max_index
        )
    report.seconds = time.perf_counter() - t0
    return report
