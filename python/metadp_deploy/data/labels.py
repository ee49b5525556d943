"""Meta-manipulation labels: the shared vocabulary and per-task label schedules (``meta_labels.toml``).

A stage goes from keyframe ``n`` to keyframe ``n + 1`` and its label m^n is the meta-manipulation that starts
at keyframe ``n``. A task's :class:`LabelSchedule` gives the ordered stage labels and the rule used at test
time (:meth:`LabelSchedule.label_at`); :func:`label_episode` assigns an episode's stages their labels and
refuses an episode whose keyframe count does not fit the schedule.

A task may also declare test-time recovery (:class:`Recovery`): after the keypose of a stage arrived, rules
over signals a real robot measures (gripper width, TCP height, how far the stage went down, the tracking
error) send the schedule back (or on) to another stage, up to ``max_retries`` times per episode. They are
followed by the episode runner on the twin and on a real arm, and never read twin ground truth.

A task may declare approach rules (:class:`ApproachRule`): the predicted keypose of a stage keeps some
coordinates of the TCP pose where the previous stage arrived, e.g. an insertion that goes straight down the
axis the pre-release keypose reached. They are followed with ``run/eval --approach``.

Example::

    meta = load_meta_labels()
    meta.schedule("open_drawer").label_at(3)       # "pre-grasp" (the schedule cycles)
    episode = label_episode(episode)               # labels from the episode's task
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.resources
import math
import os
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from metadp_deploy.config import ConfigError, from_dict
from metadp_deploy.data.episode import Episode

__all__ = [
    "APPROACH_KEEP",
    "SIGNALS",
    "ApproachRule",
    "LabelError",
    "LabelSchedule",
    "MetaLabels",
    "Recovery",
    "StageRule",
    "label_episode",
    "load_meta_labels",
]

Mode = Literal["once", "cycle"]
Source = Literal["twin", "real", "rlbench"]

#: The signals recovery rules may read, measured after a stage's keypose arrived (metres):
#: ``gripper_width`` (the fingers' opening), ``tcp_z`` (TCP height in the base frame), ``descent`` (TCP
#: height at the previous arrival minus now: how far this stage went down), ``z_error`` (TCP height minus
#: the target's: above the target when positive) and ``position_error`` (arrived pose to target).
SIGNALS = ("gripper_width", "tcp_z", "descent", "z_error", "position_error")


#: What an approach rule may keep from the TCP pose: a position coordinate (base frame) or the orientation.
APPROACH_KEEP = ("x", "y", "z", "orientation")


class LabelError(ValueError):
    """An unknown task or label, an invalid label file, or an episode that does not fit its schedule."""


@dataclasses.dataclass(frozen=True)
class StageRule:
    """After the keypose of stage ``after`` arrived: when ``signal`` is below ``below`` (or above ``above``),
    continue at stage ``go_to`` instead of the next one.

    Attributes:
        after: the label of the stage that just arrived.
        signal: one of :data:`SIGNALS`.
        go_to: the label to continue with (an earlier one: a retry).
        below / above: the threshold, metres (exactly one of them).
        why: what the condition means, for the log (e.g. ``"the gripper closed on nothing"``).
    """

    after: str
    signal: str
    go_to: str
    below: float = math.nan
    above: float = math.nan
    why: str = ""

    def __post_init__(self) -> None:
        if self.signal not in SIGNALS:
            raise ValueError(f"signal: unknown signal {self.signal!r}; known: {list(SIGNALS)}")
        if math.isnan(self.below) == math.isnan(self.above):
            raise ValueError("below/above: give exactly one threshold")
        for name in ("below", "above"):
            v = getattr(self, name)
            if math.isinf(v):
                raise ValueError(f"{name}: expected a finite threshold, got {v}")

    def fires(self, signals: Mapping[str, float]) -> bool:
        """Whether the condition holds (False when the signal was not measured or is NaN)."""
        v = signals.get(self.signal, math.nan)
        if math.isnan(v):
            return False
        return v < self.below if not math.isnan(self.below) else v > self.above

    def describe(self, signals: Mapping[str, float]) -> str:
        """``"grasp → pre-grasp: gripper_width 0.001 < 0.005 (the gripper closed on nothing)"``."""
        op, thr = ("<", self.below) if not math.isnan(self.below) else (">", self.above)
        why = f" ({self.why})" if self.why else ""
        v = signals.get(self.signal, math.nan)
        return f"{self.after} → {self.go_to}: {self.signal} {v:.4f} {op} {thr:g}{why}"


@dataclasses.dataclass(frozen=True)
class Recovery:
    """A task's test-time recovery rules.

    Attributes:
        rules: checked in order after every arrival; the first that fires decides.
        max_retries: most rule firings per episode (after that the schedule just advances).
    """

    rules: tuple[StageRule, ...] = ()
    max_retries: int = 2

    def __post_init__(self) -> None:
        if isinstance(self.max_retries, bool) or not 0 <= self.max_retries <= 25:
            raise ValueError(f"max_retries: expected 0..25, got {self.max_retries!r}")


@dataclasses.dataclass(frozen=True)
class ApproachRule:
    """The keypose predicted for stage ``stage`` keeps the ``keep`` parts of the TCP pose it starts from
    (where the previous stage arrived, as the robot measures it); the rest comes from the policy.

    Example: ``stage = "release"``, ``keep = ["x", "y", "orientation"]``: the release descends on the
    vertical through the arrived pre-release pose, to the height and gripper state the policy predicts.

    Attributes:
        stage: the label whose keypose is constrained.
        keep: a non-empty subset of :data:`APPROACH_KEEP`, without repeats.
        why: what the rule means, for the log.
    """

    stage: str
    keep: tuple[str, ...]
    why: str = ""

    def __post_init__(self) -> None:
        keep = tuple(self.keep)
        object.__setattr__(self, "keep", keep)
        if not keep:
            raise ValueError(f"keep: expected at least one of {list(APPROACH_KEEP)}")
        bad = [k for k in keep if k not in APPROACH_KEEP]
        if bad:
            raise ValueError(f"keep: unknown part(s) {bad}; known: {list(APPROACH_KEEP)}")
        if len(set(keep)) != len(keep):
            raise ValueError(f"keep: repeated part in {list(keep)}")

    def apply(self, predicted: ArrayLike, tcp: ArrayLike) -> NDArray[np.float64]:
        """``predicted`` ``(7,)`` ``[x, y, z, qx, qy, qz, qw]`` with the kept parts of ``tcp`` ``(7,)``.

        Raises:
            ValueError: either pose is not ``(7,)``.
        """
        out = np.array(predicted, dtype=np.float64)
        src = np.asarray(tcp, dtype=np.float64)
        if out.shape != (7,) or src.shape != (7,):
            raise ValueError(f"approach: expected (7,) poses, got {out.shape} and {src.shape}")
        for part in self.keep:
            if part == "orientation":
                out[3:7] = src[3:7]
            else:
                i = "xyz".index(part)
                out[i] = src[i]
        return out

    def describe(self) -> str:
        """``"release keeps x, y, orientation of the TCP (insert along the axis)"``."""
        why = f" ({self.why})" if self.why else ""
        return f"{self.stage} keeps {', '.join(self.keep)} of the TCP{why}"


@dataclasses.dataclass(frozen=True)
class LabelSchedule:
    """The label schedule of one task.

    Attributes:
        task: task name.
        stages: ordered labels of one pass through the task.
        mode: ``"once"`` (exactly ``len(stages)`` stages) or ``"cycle"`` (the stages repeat).
        allow_partial: with ``"cycle"``, accept an episode that ends inside a pass.
        source: ``"twin"``, ``"real"`` or ``"rlbench"``.
        robot: robot model the task is defined for.
        instruction: default language instruction when a data source has none.
        notes: how the schedule was derived.
        recovery: the test-time recovery rules (none by default).
        approach: the approach rules (none by default; at most one per stage).
    """

    task: str
    stages: tuple[str, ...]
    mode: Mode = "once"
    allow_partial: bool = False
    source: Source = "twin"
    robot: str = "panda"
    instruction: str = ""
    notes: str = ""
    recovery: Recovery = Recovery()
    approach: tuple[ApproachRule, ...] = ()

    def approach_for(self, label: str) -> ApproachRule | None:
        """The approach rule of stage ``label`` (None when it has none)."""
        return next((r for r in self.approach if r.stage == label), None)

    def stage_of(self, label: str, near: int) -> int:
        """The stage index of ``label`` in the pass that holds stage ``near`` (``"once"``: its index).

        Raises:
            LabelError: ``label`` is not one of the stages.
        """
        if label not in self.stages:
            raise LabelError(f"task {self.task!r}: {label!r} is not one of its stages {list(self.stages)}")
        idx = self.stages.index(label)
        if self.mode == "cycle":
            n = len(self.stages)
            return (max(near, 0) // n) * n + idx
        return idx

    def label_at(self, step: int) -> str:
        """The label the policy gets at test step ``step`` (0-based, one step per predicted keypose).

        ``"cycle"``: ``stages[step % len(stages)]``; ``"once"``: ``stages[step]``, then the last label.
        """
        if isinstance(step, bool) or not isinstance(step, int) or step < 0:
            raise LabelError(f"step: expected an int >= 0, got {step!r}")
        if self.mode == "cycle":
            return self.stages[step % len(self.stages)]
        return self.stages[min(step, len(self.stages) - 1)]

    def fits(self, num_stages: int) -> bool:
        """Whether an episode with ``num_stages`` stages (``keyframes - 1``) fits this schedule."""
        n = len(self.stages)
        if self.mode == "once":
            return num_stages == n
        return num_stages >= 1 and (self.allow_partial or num_stages % n == 0)

    def expected(self) -> str:
        """Human-readable description of the stage counts that fit."""
        n = len(self.stages)
        if self.mode == "once":
            return f"exactly {n} stages ({n + 1} keyframes)"
        if self.allow_partial:
            return "at least 1 stage"
        return f"a multiple of {n} stages ({n + 1}, {2 * n + 1}, ... keyframes)"

    def labels_for(self, num_stages: int, *, episode: str = "?") -> tuple[str, ...]:
        """The stage labels of an episode with ``num_stages`` stages.

        Raises:
            LabelError: the count does not fit; the message names the episode, the task and what fits.
        """
        if not self.fits(num_stages):
            raise LabelError(
                f"episode {episode!r}: field 'keyframes': task {self.task!r} expects {self.expected()} "
                f"({' → '.join(self.stages)}{' → …' if self.mode == 'cycle' else ''}), "
                f"got {num_stages} stages ({num_stages + 1} keyframes)"
            )
        return tuple(self.label_at(i) for i in range(num_stages))


@dataclasses.dataclass(frozen=True)
class _TaskEntry:
    stages: tuple[str, ...]
    mode: Mode = "once"
    allow_partial: bool = False
    source: Source = "twin"
    robot: str = "panda"
    instruction: str = ""
    notes: str = ""
    recovery: Recovery = Recovery()
    approach: tuple[ApproachRule, ...] = ()


@dataclasses.dataclass(frozen=True)
class MetaLabels:
    """The vocabulary and all task schedules.

    Attributes:
        vocabulary: label name → physical meaning, in file order.
        tasks: task name → schedule.
        path: the file they were loaded from.
    """

    vocabulary: Mapping[str, str]
    tasks: Mapping[str, LabelSchedule]
    path: Path | None = None

    @property
    def labels(self) -> tuple[str, ...]:
        """The label names in vocabulary order."""
        return tuple(self.vocabulary)

    def check_label(self, label: str) -> str:
        """``label`` if it is in the vocabulary, else :class:`LabelError` listing the known ones."""
        if label not in self.vocabulary:
            raise LabelError(f"label {label!r}: unknown; known labels: {list(self.vocabulary)}")
        return label

    def schedule(self, task: str) -> LabelSchedule:
        """The schedule of ``task`` (:class:`LabelError` listing the known tasks otherwise)."""
        try:
            return self.tasks[task]
        except KeyError:
            where = f" in {self.path}" if self.path else ""
            raise LabelError(
                f"task {task!r}: no label schedule{where}; known tasks: {sorted(self.tasks)}"
            ) from None


def _parse(raw: Mapping[str, Any], where: str) -> MetaLabels:
    known = {"version", "vocabulary", "tasks"}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise LabelError(f"{where}: unknown top-level key(s) {unknown}; known: {sorted(known)}")
    if raw.get("version") != 1:
        raise LabelError(f"{where}: field 'version': expected 1, got {raw.get('version')!r}")
    vocab = raw.get("vocabulary")
    if not isinstance(vocab, Mapping) or not vocab:
        raise LabelError(f"{where}: field 'vocabulary': expected a non-empty table of label = meaning")
    for name, meaning in vocab.items():
        if not name or name != name.strip().lower() or " " in name:
            raise LabelError(f"{where}: vocabulary.{name!r}: expected a lower-case name without spaces")
        if not isinstance(meaning, str) or not meaning.strip():
            raise LabelError(f"{where}: vocabulary.{name}: expected a description string, got {meaning!r}")
    tasks_raw = raw.get("tasks")
    if not isinstance(tasks_raw, Mapping) or not tasks_raw:
        raise LabelError(f"{where}: field 'tasks': expected a non-empty table of tasks")
    tasks: dict[str, LabelSchedule] = {}
    for task, entry in tasks_raw.items():
        if not isinstance(entry, Mapping):
            raise LabelError(f"{where}: tasks.{task}: expected a table")
        try:
            e = from_dict(_TaskEntry, entry, where=f"tasks.{task}")
        except ConfigError as exc:
            raise LabelError(f"{where}: {exc}") from exc
        if not e.stages:
            raise LabelError(f"{where}: tasks.{task}.stages: expected at least one label")
        for i, label in enumerate(e.stages):
            if label not in vocab:
                raise LabelError(
                    f"{where}: tasks.{task}.stages[{i}]: unknown label {label!r}; known labels: {list(vocab)}"
                )
        if e.allow_partial and e.mode != "cycle":
            raise LabelError(f"{where}: tasks.{task}.allow_partial: only valid with mode = 'cycle'")
        for i, rule in enumerate(e.recovery.rules):
            for field in ("after", "go_to"):
                label = getattr(rule, field)
                if label not in e.stages:
                    raise LabelError(
                        f"{where}: tasks.{task}.recovery.rules[{i}].{field}: {label!r} is not one of the "
                        f"task's stages {list(e.stages)}"
                    )
        seen: set[str] = set()
        for i, approach in enumerate(e.approach):
            if approach.stage not in e.stages:
                raise LabelError(
                    f"{where}: tasks.{task}.approach[{i}].stage: {approach.stage!r} is not one of the task's "
                    f"stages {list(e.stages)}"
                )
            if approach.stage in seen:
                raise LabelError(
                    f"{where}: tasks.{task}.approach[{i}].stage: a second rule for {approach.stage!r}"
                )
            seen.add(approach.stage)
        fields = {f.name: getattr(e, f.name) for f in dataclasses.fields(e)}
        tasks[task] = LabelSchedule(task=task, **fields)
    return MetaLabels(dict(vocab), tasks)


def default_path() -> Path:
    """The ``meta_labels.toml`` shipped with the package."""
    return Path(str(importlib.resources.files("metadp_deploy.data").joinpath("meta_labels.toml")))


@functools.lru_cache(maxsize=8)
def _load_cached(path: str, mtime: float) -> MetaLabels:
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise LabelError(f"{p}: not valid TOML: {exc}") from exc
    return dataclasses.replace(_parse(raw, str(p)), path=p)


def load_meta_labels(path: str | os.PathLike[str] | None = None) -> MetaLabels:
    """Load and validate a label file (default: the package's ``meta_labels.toml``).

    Raises:
        FileNotFoundError: the file does not exist.
        LabelError: the file is not valid TOML, has unknown keys, or a schedule names an unknown label;
            the message names the file and the field.
    """
    p = Path(path) if path is not None else default_path()
    if not p.is_file():
        raise FileNotFoundError(f"{p}: label file not found")
    return _load_cached(str(p.resolve()), p.stat().st_mtime)


def label_episode(episode: Episode, meta: MetaLabels | None = None, *, task: str | None = None) -> Episode:
    """A copy of ``episode`` whose stages carry the labels of its task's schedule.

    Args:
        episode: the episode (its existing labels, if any, are replaced).
        meta: the label set (default: :func:`load_meta_labels`).
        task: schedule to use instead of ``episode.task``.

    Raises:
        LabelError: unknown task, or a keyframe count that does not fit the schedule.
    """
    meta = meta or load_meta_labels()
    schedule = meta.schedule(task or episode.task)
    labels = schedule.labels_for(episode.num_keyframes - 1, episode=episode.name)
    return dataclasses.replace(episode, labels=labels)


def check_episode_labels(episode: Episode, meta: MetaLabels | None = None) -> None:
    """Raise :class:`LabelError` when an episode carries a label outside the vocabulary."""
    meta = meta or load_meta_labels()
    for i, label in enumerate(episode.labels):
        if label not in meta.vocabulary:
            raise LabelError(
                f"episode {episode.name!r}: field 'labels[{i}]': unknown label {label!r}; "
                f"known labels: {list(meta.vocabulary)}"
            )
