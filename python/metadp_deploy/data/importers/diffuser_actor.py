"""Import 3D Diffuser Actor's packaged RLBench episodes (``{task}+{var}/ep{N}.dat``).

Each ``.dat`` is a blosc-compressed pickle of a list (``data_preprocessing/package_rlbench.py``):

0. ``frame_ids``: ``0 … T-1`` (T = keyframes without the final one);
1. ``states``: ``(T, ncam, 2, 3, H, W)`` float: ``[:, :, 0]`` RGB in [-1, 1], ``[:, :, 1]`` world XYZ (m);
2. T tensors ``(1, 8)``: the *next* keypose ``[x, y, z, qx, qy, qz, qw, open]``;
3. T+1 dicts ``{camera: (u, v)}``: gripper pixel projections (their keys give the camera names);
4. T tensors ``(1, 8)``: the *current* gripper pose at keyframe i;
5. T tensors ``(N_i, 8)``: dense poses between keyframes (not imported).

Mapping: a keyframe-only episode with T+1 frames (keyframes ``0 … T``); poses from item 4 plus the last target
of item 2; images at frames ``0 … T-1`` with RGB converted back to uint8 and XYZ stored as ``points`` (there
is no depth and no calibration in the file, so ``K``/``T_world_cam`` are NaN); labels from the task's
schedule; instructions from ``instructions`` (task → variation → list of strings) or the schedule's default.
"""

from __future__ import annotations

import logging
import os
import pickle
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.data.episode import CameraStream, Episode, EpisodeError
from metadp_deploy.data.importers import DataImportError, ImportReport
from metadp_deploy.data.importers._pickle import restricted_loads
from metadp_deploy.data.labels import LabelError, MetaLabels, load_meta_labels
from metadp_deploy.data.store import EpisodeStore

__all__ = ["DEFAULT_CAMERAS", "episode_from_dat", "import_diffuser_actor", "read_dat"]

logger = logging.getLogger(__name__)

#: 3D Diffuser Actor's default packaging order (``--cameras``).
DEFAULT_CAMERAS = ("left_shoulder", "right_shoulder", "wrist", "front")
_DIR_RE = re.compile(r"^(?P<task>[A-Za-z0-9_\-]+)\+(?P<var>\d+)$")
_EP_RE = re.compile(r"^ep(?P<n>\d+)\.dat$")


def read_dat(path: str | os.PathLike[str]) -> list[Any]:
    """Decompress and (restrictedly) unpickle one ``.dat`` file.

    Raises:
        DataImportError: unreadable, not blosc, truncated or corrupt pickle, unexpected class, not a list.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise DataImportError(f"{p}: cannot read ({exc})") from exc
    # c-blosc reads past the end of a truncated buffer (a segfault, not an error): check the 16-byte header's
    # compressed size (bytes 12..16, little-endian) against the file before decompressing.
    declared = int.from_bytes(raw[12:16], "little") if len(raw) >= 16 else -1
    if declared != len(raw):
        raise DataImportError(
            f"{p}: not a blosc-compressed file or truncated (header declares {declared} bytes, "
            f"file has {len(raw)})"
        )
    try:
        from numcodecs import blosc

        data = blosc.decompress(raw)
    except Exception as exc:  # numcodecs raises RuntimeError/ValueError on a bad header
        raise DataImportError(
            f"{p}: not a blosc-compressed file or truncated ({type(exc).__name__}: {exc})"
        ) from exc
    try:
        obj = restricted_loads(bytes(data), where=str(p), torch_tensors=True)
    except pickle.UnpicklingError as exc:
        raise DataImportError(str(exc)) from exc
    if not isinstance(obj, list | tuple) or len(obj) < 5:
        raise DataImportError(
            f"{p}: expected a list of at least 5 items (3D Diffuser Actor layout), got {type(obj).__name__}"
        )
    return list(obj)


def _rows(path: Path, field: str, items: Any, count: int) -> NDArray[np.float64]:
    """Stack ``count`` tensors/arrays of shape (1, 8) or (8,) into ``(count, 8)``."""
    if not isinstance(items, list | tuple) or len(items) != count:
        got = len(items) if isinstance(items, list | tuple) else type(items).__name__
        raise DataImportError(f"{path}: field {field!r}: expected {count} poses, got {got}")
    out = np.empty((count, 8), np.float64)
    for i, item in enumerate(items):
        arr = np.asarray(item.numpy() if hasattr(item, "numpy") else item, dtype=np.float64)
        if arr.size < 8:
            raise DataImportError(
                f"{path}: field {field}[{i}]: expected 8 values (pose + open), got shape {arr.shape}"
            )
        out[i] = arr.reshape(-1, arr.shape[-1])[0, :8] if arr.ndim > 1 else arr[:8]
    return out


def episode_from_dat(
    path: str | os.PathLike[str],
    *,
    task: str,
    variation: int,
    name: str,
    cameras: Sequence[str] | None = None,
    instructions: Sequence[str] = (),
    meta: MetaLabels | None = None,
) -> Episode:
    """Convert one ``.dat`` file to a labelled keyframe-only :class:`Episode`.

    Args:
        path: the file.
        task: RLBench task name (selects the label schedule).
        variation: variation index.
        name: episode name.
        cameras: camera names in packaging order (default: the keys of item 3, else :data:`DEFAULT_CAMERAS`).
        instructions: language instructions (default: the schedule's instruction).
        meta: label schedules.

    Raises:
        DataImportError: ill-formed content (names the file and the field).
        LabelError: unknown task, or a keyframe count that does not fit its schedule.
    """
    p = Path(path)
    meta = meta or load_meta_labels()
    schedule = meta.schedule(task)
    item = read_dat(p)
    states = np.asarray(item[1])
    if states.ndim != 6 or states.shape[2] != 2 or states.shape[3] != 3:
        raise DataImportError(
            f"{p}: field 'states' (item 1): expected shape (T, ncam, 2, 3, H, W), got {states.shape}"
        )
    t, ncam, _, _, h, w = states.shape
    if t == 0:
        raise DataImportError(f"{p}: field 'states' (item 1): no keyframes")
    frame_ids = list(np.asarray(item[0]).reshape(-1).tolist()) if item[0] is not None else []
    if len(frame_ids) != t:
        raise DataImportError(
            f"{p}: field 'frame_ids' (item 0): expected {t} entries to match states, got {len(frame_ids)}"
        )
    targets = _rows(p, "next keyposes (item 2)", item[2], t)
    current = _rows(p, "current poses (item 4)", item[4], t)
    if cameras is None:
        proj = item[3] if len(item) > 3 else None
        keys = (
            list(proj[0].keys())
            if isinstance(proj, list | tuple) and proj and isinstance(proj[0], Mapping)
            else []
        )
        if len(keys) == ncam:
            cameras = [str(k) for k in keys]
        elif ncam == len(DEFAULT_CAMERAS):
            cameras = list(DEFAULT_CAMERAS)
        else:
            raise DataImportError(
                f"{p}: {ncam} cameras and no names in the file; pass cameras=[...] in packaging order"
            )
    if len(cameras) != ncam:
        raise DataImportError(
            f"{p}: field 'states': {ncam} cameras, but {len(cameras)} names given ({list(cameras)})"
        )
    poses = np.concatenate([current, targets[-1:]], axis=0)  # (T+1, 8)
    if not np.allclose(current[1:, :3], targets[:-1, :3], atol=1e-4):
        logger.warning("%s: current poses (item 4) and next keyposes (item 2) disagree; using item 4", p)
    opens = poses[:, 7]
    if not np.all((opens == 0.0) | (opens == 1.0)):
        opens = np.round(opens)
        if not np.all((opens == 0.0) | (opens == 1.0)):
            raise DataImportError(
                f"{p}: field 'open' (column 7): expected 0/1 gripper states, got {poses[:, 7].tolist()}"
            )
    rgb_f = states[:, :, 0]  # (T, ncam, 3, H, W) in [-1, 1]
    if rgb_f.size and (np.nanmin(rgb_f) < -1.01 or np.nanmax(rgb_f) > 1.01):
        raise DataImportError(
            f"{p}: field 'states' (RGB): expected values in [-1, 1], got [{rgb_f.min()}, {rgb_f.max()}]"
        )
    rgb = np.clip(np.rint((rgb_f + 1.0) * 127.5), 0, 255).astype(np.uint8).transpose(0, 1, 3, 4, 2)
    xyz = states[:, :, 1].astype(np.float32).transpose(0, 1, 3, 4, 2)  # (T, ncam, H, W, 3)
    nan33 = np.full((3, 3), np.nan)
    nan44 = np.full((4, 4), np.nan)
    streams = tuple(
        CameraStream(str(cam), nan33, nan44, rgb[:, c], None, 1.0, np.ascontiguousarray(xyz[:, c]))
        for c, cam in enumerate(cameras)
    )
    instr = tuple(instructions) or (
        (schedule.instruction,) if schedule.instruction else (task.replace("_", " "),)
    )
    try:
        ep = Episode(
            name=name,
            task=task,
            variation=variation,
            instructions=instr,
            robot=schedule.robot,
            timestamps=np.full(t + 1, np.nan),
            ee_pose=poses[:, :7],
            gripper_open=opens,
            gripper_width=np.full(t + 1, np.nan),
            joint_positions=np.zeros((t + 1, 0)),
            joint_velocities=np.zeros((t + 1, 0)),
            keyframes=np.arange(t + 1),
            image_frames=np.arange(t),
            cameras=streams,
            labels=schedule.labels_for(t, episode=name),
            metadata={
                "source": "3d_diffuser_actor",
                "file": p.name,
                "frame_ids": frame_ids,
                "image_size": [h, w],
            },
        )
    except EpisodeError as exc:
        raise DataImportError(f"{p}: {exc}") from exc
    return ep


def _instructions_for(instructions: Mapping[str, Any] | None, task: str, var: int) -> tuple[str, ...]:
    if not instructions or task not in instructions:
        return ()
    per_task = instructions[task]
    got = per_task.get(str(var), per_task.get(var)) if isinstance(per_task, Mapping) else per_task
    if got is None:
        return ()
    if isinstance(got, str):
        return (got,)
    return tuple(str(x) for x in got)


def import_diffuser_actor(
    src: str | os.PathLike[str],
    store: EpisodeStore,
    *,
    cameras: Sequence[str] | None = None,
    instructions: Mapping[str, Any] | None = None,
    tasks: Sequence[str] = (),
    strict: bool = False,
    meta: MetaLabels | None = None,
    progress: bool = True,
) -> ImportReport:
    """Import every ``{task}+{var}/ep{N}.dat`` under ``src`` (or in ``src`` itself when it is such a folder).

    Episodes are named ``{task}+{var}-ep{N}``; those already stored are skipped (resume).

    Args:
        src: packaged folder (e.g. ``Peract_packaged/train``).
        store: destination store.
        cameras: camera names in packaging order (default: from the file).
        instructions: task → variation → instruction strings (e.g. from RLBench's variation descriptions).
        tasks: import only these tasks (empty: all).
        strict: raise on the first refused episode instead of recording it in the report.
        meta: label schedules.
        progress: show a progress bar.
    """
    from tqdm import tqdm

    root = Path(src)
    if not root.is_dir():
        raise DataImportError(f"{root}: not a folder")
    meta = meta or load_meta_labels()
    folders = (
        [root]
        if _DIR_RE.match(root.name)
        else sorted(d for d in root.iterdir() if d.is_dir() and _DIR_RE.match(d.name))
    )
    jobs: list[tuple[Path, str, int, int]] = []
    for d in folders:
        m = _DIR_RE.match(d.name)
        if m is None:
            continue
        task, var = m["task"], int(m["var"])
        if tasks and task not in tasks:
            continue
        for f in sorted(d.iterdir()):
            em = _EP_RE.match(f.name)
            if em:
                jobs.append((f, task, var, int(em["n"])))
    if not jobs:
        raise DataImportError(f"{root}: no '{{task}}+{{var}}/ep{{N}}.dat' files found")
    report = ImportReport()
    for f, task, var, n in tqdm(jobs, desc="import .dat", unit="ep", disable=not progress):
        name = f"{task}+{var}-ep{n}"
        if store.exists(name):
            report.skipped_existing.append(name)
            continue
        try:
            ep = episode_from_dat(
                f,
                task=task,
                variation=var,
                name=name,
                cameras=cameras,
                instructions=_instructions_for(instructions, task, var),
                meta=meta,
            )
        except (DataImportError, LabelError) as exc:
            if strict:
                raise
            logger.warning("refused %s: %s", f, exc)
            report.refused.append((str(f), str(exc)))
            continue
        store.write(ep)
        report.written.append(name)
    logger.info("%s → %s: %s", root, store, report.summary())
    return report
