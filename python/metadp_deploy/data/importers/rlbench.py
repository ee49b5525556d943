"""Import raw RLBench / PerAct episode folders.

Layout (RLBench's dataset generator; PerAct uses the same with ``all_variations``)::

    SRC/<task>/variation<v>/episodes/episode<k>/          (or SRC/<task>/all_variations/episodes/episode<k>/)
        low_dim_obs.pkl            a Demo: list of Observation (gripper_pose (7,) xyzw, gripper_open,
                                   joint_positions (7,), joint_velocities (7,), misc: {cam}_camera_extrinsics
                                   (4x4 camera-to-world), {cam}_camera_intrinsics (3x3),
                                   {cam}_camera_near/far)
        variation_descriptions.pkl list of instruction strings
        variation_number.pkl       int (PerAct's all_variations layout)
        <cam>_rgb/<i>.png          RGB, one per observation
        <cam>_depth/<i>.png        depth normalised to [0, 1] by near/far, × (2^24 - 1), packed in RGB
                                   (R high byte)

Depth is decoded to float32 metres (``near + d · (far - near)``); it is never resized (that would corrupt the
packing). RLBench's intrinsics have negative focal lengths; they are converted to the OpenCV form (positive
``fx, fy``) by turning the camera frame 180° about its optical axis (``T_world_cam @ diag(-1, -1, 1, 1)``),
which gives exactly the same world points. Keyposes come from
:func:`~metadp_deploy.data.keyposes.discover_keyposes`; images are stored at the keyframes
(``images="keyframes"``, default) or at every frame (``images="all"``).
"""

from __future__ import annotations

import logging
import os
import pickle
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.data.episode import CameraStream, Episode, EpisodeError
from metadp_deploy.data.importers import DataImportError, ImportReport
from metadp_deploy.data.importers._pickle import RLBenchDemo, restricted_loads
from metadp_deploy.data.keyposes import discover_keyposes
from metadp_deploy.data.labels import LabelError, MetaLabels, load_meta_labels
from metadp_deploy.data.store import EpisodeStore

__all__ = ["decode_depth_png", "episode_from_rlbench", "import_rlbench", "read_pickle"]

logger = logging.getLogger(__name__)

DEPTH_SCALE = 2**24 - 1
_EPISODE_RE = re.compile(r"^episode(?P<k>\d+)$")
_VAR_RE = re.compile(r"^variation(?P<v>\d+)$")


def read_pickle(path: Path) -> Any:
    """Restricted unpickling of one RLBench pickle (``DataImportError`` naming the file on any problem)."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DataImportError(f"{path}: cannot read ({exc})") from exc
    try:
        return restricted_loads(data, where=str(path))
    except pickle.UnpicklingError as exc:
        raise DataImportError(str(exc)) from exc


def _png(path: Path) -> NDArray[np.uint8]:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            im.load()
            return np.asarray(im.convert("RGB"), dtype=np.uint8)
    except FileNotFoundError:
        raise DataImportError(f"{path}: missing image") from None
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise DataImportError(f"{path}: truncated or corrupt PNG ({exc})") from exc


def decode_depth_png(rgb: NDArray[np.uint8], near: float, far: float) -> NDArray[np.float32]:
    """RLBench RGB-packed depth ``(H, W, 3)`` uint8 → ``(H, W)`` float32 metres."""
    v = (
        (rgb[..., 0].astype(np.uint32) << 16)
        | (rgb[..., 1].astype(np.uint32) << 8)
        | rgb[..., 2].astype(np.uint32)
    )
    d = v.astype(np.float64) / DEPTH_SCALE
    return (near + d * (far - near)).astype(np.float32)


def _opencv_camera(
    K: NDArray[np.float64], T: NDArray[np.float64], where: str
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Intrinsics with positive focal lengths and the matching camera-to-world pose(s)."""
    fx, fy = K[0, 0], K[1, 1]
    if fx > 0 and fy > 0:
        return K, T
    if fx < 0 and fy < 0:
        K2 = K.copy()
        K2[0, 0], K2[1, 1], K2[0, 1] = -fx, -fy, -K[0, 1]
        return K2, T @ np.diag([-1.0, -1.0, 1.0, 1.0])
    raise DataImportError(
        f"{where}: intrinsics with one negative focal length (a mirrored camera): {K.tolist()}"
    )


def _obs_field(
    path: Path, i: int, obs: Any, field: str, shape: tuple[int, ...] | None
) -> NDArray[np.float64]:
    value = getattr(obs, field, None)
    if value is None:
        raise DataImportError(f"{path}: observation {i}: field {field!r}: missing")
    arr = np.asarray(value, dtype=np.float64)
    if shape is not None and arr.shape != shape:
        raise DataImportError(
            f"{path}: observation {i}: field {field!r}: expected shape {shape}, got {arr.shape}"
        )
    return arr


def _cameras_in(folder: Path) -> list[str]:
    return sorted(p.name[: -len("_rgb")] for p in folder.iterdir() if p.is_dir() and p.name.endswith("_rgb"))


def episode_from_rlbench(
    folder: str | os.PathLike[str],
    *,
    task: str,
    variation: int | None,
    name: str,
    cameras: Sequence[str] | None = None,
    images: Literal["keyframes", "all"] = "keyframes",
    meta: MetaLabels | None = None,
    velocity_threshold: float = 0.1,
) -> Episode:
    """Convert one raw RLBench episode folder to a labelled dense :class:`Episode`.

    Args:
        folder: ``.../episodes/episode<k>``.
        task: RLBench task name (selects the label schedule).
        variation: variation index (None: read ``variation_number.pkl``).
        name: episode name.
        cameras: cameras to import (default: every ``<cam>_rgb`` folder).
        images: store images at the keyframes only, or at every frame.
        meta: label schedules.
        velocity_threshold: keypose stop threshold (rad/s).

    Raises:
        DataImportError: missing/corrupt file, missing camera, mismatched frame counts, unexpected
            pickle class.
        LabelError: unknown task, or a keyframe count that does not fit its schedule.
    """
    d = Path(folder)
    meta = meta or load_meta_labels()
    schedule = meta.schedule(task)
    low = d / "low_dim_obs.pkl"
    demo = read_pickle(low)
    if isinstance(demo, RLBenchDemo):
        try:
            obs_list = demo.observations()
        except pickle.UnpicklingError as exc:
            raise DataImportError(f"{low}: {exc}") from exc
    elif isinstance(demo, list):
        obs_list = demo
    else:
        raise DataImportError(f"{low}: expected a Demo or a list of observations, got {type(demo).__name__}")
    n = len(obs_list)
    if n == 0:
        raise DataImportError(f"{low}: no observations")
    if variation is None:
        vn = d / "variation_number.pkl"
        v = read_pickle(vn) if vn.exists() else getattr(demo, "variation_number", None)
        if isinstance(v, bool) or not isinstance(v, int | np.integer):
            raise DataImportError(f"{vn}: field 'variation_number': expected an int, got {v!r}")
        variation = int(v)
    poses = np.stack([_obs_field(low, i, o, "gripper_pose", (7,)) for i, o in enumerate(obs_list)])
    opens = np.array([float(_obs_field(low, i, o, "gripper_open", ())) for i, o in enumerate(obs_list)])
    qd = np.stack(
        [_obs_field(low, i, o, "joint_velocities", None).reshape(-1) for i, o in enumerate(obs_list)]
    )
    qp_list = [getattr(o, "joint_positions", None) for o in obs_list]
    qp = (
        np.stack([np.asarray(q, np.float64).reshape(-1) for q in qp_list])
        if all(q is not None for q in qp_list)
        else np.zeros((n, 0))
    )
    if qp.shape[1] and qp.shape != qd.shape:
        raise DataImportError(
            f"{low}: field 'joint_positions': shape {qp.shape} differs from joint_velocities {qd.shape}"
        )
    keyframes = discover_keyposes(opens, qd, velocity_threshold=velocity_threshold)
    labels = schedule.labels_for(len(keyframes) - 1, episode=name)

    available = _cameras_in(d)
    cams = list(cameras) if cameras else available
    if not cams:
        raise DataImportError(f"{d}: episode {name!r}: field 'cameras': no '<cam>_rgb' folders")
    image_frames = np.asarray(keyframes if images == "keyframes" else range(n), np.int64)
    streams = []
    for cam in cams:
        rgb_dir, depth_dir = d / f"{cam}_rgb", d / f"{cam}_depth"
        for sub in (rgb_dir, depth_dir):
            if not sub.is_dir():
                raise DataImportError(
                    f"{sub}: episode {name!r}: field 'cameras.{cam}': missing folder (have {available})"
                )
        for sub in (rgb_dir, depth_dir):
            count = sum(1 for p in sub.iterdir() if p.suffix == ".png")
            if count != n:
                raise DataImportError(
                    f"{sub}: episode {name!r}: field 'cameras.{cam}': {count} images for {n} observations"
                )
        Ks, Ts, rgbs, depths = [], [], [], []
        for i in image_frames.tolist():
            misc = getattr(obs_list[i], "misc", None)
            if not isinstance(misc, dict):
                raise DataImportError(f"{low}: observation {i}: field 'misc': missing")
            try:
                K = np.asarray(misc[f"{cam}_camera_intrinsics"], np.float64).reshape(3, 3)
                T = np.asarray(misc[f"{cam}_camera_extrinsics"], np.float64).reshape(4, 4)
                near, far = float(misc[f"{cam}_camera_near"]), float(misc[f"{cam}_camera_far"])
            except KeyError as exc:
                raise DataImportError(
                    f"{low}: observation {i}: field 'misc[{exc.args[0]}]': missing"
                ) from None
            except ValueError as exc:
                raise DataImportError(
                    f"{low}: observation {i}: camera {cam!r} calibration ill-shaped ({exc})"
                ) from exc
            K, T = _opencv_camera(K, T, f"{low}: observation {i}: camera {cam!r}")
            rgb = _png(rgb_dir / f"{i}.png")
            dpng = _png(depth_dir / f"{i}.png")
            if dpng.shape != rgb.shape:
                raise DataImportError(
                    f"{depth_dir / f'{i}.png'}: size {dpng.shape[:2]} differs from RGB {rgb.shape[:2]}"
                )
            Ks.append(K)
            Ts.append(T)
            rgbs.append(rgb)
            depths.append(decode_depth_png(dpng, near, far))
        if Ks and not all(np.allclose(k, Ks[0]) for k in Ks):
            raise DataImportError(f"{low}: camera {cam!r}: intrinsics change between frames")
        K0 = Ks[0] if Ks else np.eye(3)
        T_all = np.stack(Ts) if Ts else np.zeros((0, 4, 4))
        static = len(Ts) > 0 and all(np.allclose(t, Ts[0], atol=1e-6) for t in Ts)
        hw = rgbs[0].shape[:2] if rgbs else (1, 1)
        streams.append(
            CameraStream(
                cam,
                K0,
                T_all[0] if static else (T_all if len(Ts) else np.eye(4)),
                np.stack(rgbs) if rgbs else np.zeros((0, *hw, 3), np.uint8),
                np.stack(depths) if depths else np.zeros((0, *hw), np.float32),
                1.0,
            )
        )
    desc_file = d / "variation_descriptions.pkl"
    instructions: tuple[str, ...] = ()
    if desc_file.exists():
        desc = read_pickle(desc_file)
        if not isinstance(desc, list | tuple) or not all(isinstance(x, str) for x in desc):
            raise DataImportError(f"{desc_file}: expected a list of strings, got {type(desc).__name__}")
        instructions = tuple(x for x in desc if x.strip())
    if not instructions:
        instructions = (schedule.instruction or task.replace("_", " "),)
    try:
        return Episode(
            name=name,
            task=task,
            variation=variation,
            instructions=instructions,
            robot=schedule.robot,
            timestamps=np.full(n, np.nan),
            ee_pose=poses,
            gripper_open=opens,
            gripper_width=np.full(n, np.nan),
            joint_positions=qp,
            joint_velocities=qd,
            keyframes=np.asarray(keyframes),
            image_frames=image_frames,
            cameras=tuple(streams),
            labels=labels,
            metadata={"source": "rlbench", "folder": d.name},
        )
    except EpisodeError as exc:
        raise DataImportError(f"{d}: {exc}") from exc


def _episode_folders(root: Path) -> list[tuple[Path, str, int | None, int]]:
    """``(folder, task, variation or None, k)`` for every episode under ``root`` (dataset or task folder)."""
    out: list[tuple[Path, str, int | None, int]] = []
    task_dirs = (
        [root]
        if any(_VAR_RE.match(p.name) or p.name == "all_variations" for p in root.iterdir())
        else sorted(p for p in root.iterdir() if p.is_dir())
    )
    for td in task_dirs:
        if not td.is_dir():
            continue
        for vd in sorted(td.iterdir()):
            m = _VAR_RE.match(vd.name)
            if not (m or vd.name == "all_variations"):
                continue
            eps = vd / "episodes"
            if not eps.is_dir():
                continue
            for ed in sorted(eps.iterdir()):
                em = _EPISODE_RE.match(ed.name)
                if em and ed.is_dir():
                    out.append((ed, td.name, int(m["v"]) if m else None, int(em["k"])))
    return out


def import_rlbench(
    src: str | os.PathLike[str],
    store: EpisodeStore,
    *,
    cameras: Sequence[str] | None = None,
    tasks: Sequence[str] = (),
    images: Literal["keyframes", "all"] = "keyframes",
    strict: bool = False,
    meta: MetaLabels | None = None,
    progress: bool = True,
) -> ImportReport:
    """Import every episode folder under ``src`` (a dataset folder of tasks, or one task folder).

    Episodes are named ``{task}+{var}-ep{k}`` (``{task}-ep{k}`` for ``all_variations``, the variation is read
    from ``variation_number.pkl``); those already stored are skipped (resume).
    """
    from tqdm import tqdm

    root = Path(src)
    if not root.is_dir():
        raise DataImportError(f"{root}: not a folder")
    meta = meta or load_meta_labels()
    jobs = [j for j in _episode_folders(root) if not tasks or j[1] in tasks]
    if not jobs:
        raise DataImportError(f"{root}: no '<task>/variation<v>/episodes/episode<k>' folders found")
    report = ImportReport()
    for folder, task, var, k in tqdm(jobs, desc="import rlbench", unit="ep", disable=not progress):
        name = f"{task}+{var}-ep{k}" if var is not None else f"{task}-ep{k}"
        if store.exists(name):
            report.skipped_existing.append(name)
            continue
        try:
            ep = episode_from_rlbench(
                folder, task=task, variation=var, name=name, cameras=cameras, images=images, meta=meta
            )
        except (DataImportError, LabelError) as exc:
            if strict:
                raise
            logger.warning("refused %s: %s", folder, exc)
            report.refused.append((str(folder), str(exc)))
            continue
        store.write(ep)
        report.written.append(name)
    logger.info("%s → %s: %s", root, store, report.summary())
    return report
