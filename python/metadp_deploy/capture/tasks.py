"""Which keyposes a task has, in which order they are captured, and the forward gripper rules.

A task's keyposes are the stage labels of its schedule in ``meta_labels.toml`` (the label m^n of the
stage from keyframe n to n + 1 names the keypose reached at keyframe n + 1), preceded by the initial
pose k^0. The forward gripper state after each keypose follows from its meta-manipulation:

============  =============  ==========================================
label          gripper after  object in the gripper after the keypose
============  =============  ==========================================
pre-grasp      open           no
grasp          closed         yes
raise          closed         yes
pre-release    closed         yes
release        open           no
pull           closed         yes
push           closed         no
rotate         closed         yes
retreat        open           no
============  =============  ==========================================

Reverse capture (the paper's method) visits the keyposes backwards, starting with the object held at its
final pose. Arriving at keypose k from k + 1, the gripper is in the state it has *after* keypose k in the
forward execution, so the image matches the forward observation o^k; only the last keypose (e.g.
release) is seen with the gripper still closed, although its forward command is "open". After capturing
keypose k the recorder switches the gripper to the forward state of keypose k - 1 (e.g. it opens after
the grasp, before the operator moves up to pre-grasp).
"""

from __future__ import annotations

import dataclasses

#: label → (gripper open after the keypose, object held after the keypose)
GRIPPER_RULES: dict[str, tuple[bool, bool]] = {
    "pre-grasp": (True, False),
    "grasp": (False, True),
    "raise": (False, True),
    "pre-release": (False, True),
    "release": (True, False),
    "pull": (False, True),
    "push": (False, False),
    "rotate": (False, True),
    "retreat": (True, False),
}

INITIAL = "initial"

_PROMPTS = {
    INITIAL: "move the arm to its start pose (out of the camera's view of the objects)",
    "pre-grasp": "move the gripper just above/in front of the object, gripper open",
    "grasp": "put the gripper around the object at its start position",
    "raise": "lift the object clear of its support",
    "pre-release": "hold the object just above/in front of its goal",
    "release": "hold the object at its final (inserted/placed) pose",
    "pull": "pull the grasped handle/object",
    "push": "push with the closed gripper",
    "rotate": "rotate the grasped object",
    "retreat": "move the gripper away from the scene",
}


class CaptureTaskError(ValueError):
    """A task cannot be captured (unknown, or a label without a gripper rule)."""


@dataclasses.dataclass(frozen=True)
class KeyposeSpec:
    """One keypose of a capture task.

    Attributes:
        name: the keypose name (its meta-manipulation label, or ``"initial"`` for k^0).
        gripper_open: forward gripper state after the keypose (the forward command).
        holds_object: the object is in the gripper after the keypose (checked when capturing).
        prompt: what the operator should do to reach it.
    """

    name: str
    gripper_open: bool
    holds_object: bool
    prompt: str


@dataclasses.dataclass(frozen=True)
class CaptureTask:
    """A task's keyposes in forward order, ``keyposes[0]`` being the initial pose k^0.

    Attributes:
        name: task name (as in ``meta_labels.toml``).
        keyposes: forward order, initial pose first.
        labels: stage labels, ``len(keyposes) - 1`` of them.
        instruction: the default language instruction.
    """

    name: str
    keyposes: tuple[KeyposeSpec, ...]
    labels: tuple[str, ...]
    instruction: str

    def order(self, reverse: bool) -> tuple[KeyposeSpec, ...]:
        """Capture order: forward (initial first) or reverse (last keypose first, initial last)."""
        return tuple(reversed(self.keyposes)) if reverse else self.keyposes

    def capture_gripper_open(self, index: int, reverse: bool) -> bool:
        """Gripper state at which keypose ``index`` (forward index) is captured.

        Forward capture and reverse capture of every keypose but the last: the forward state after the
        keypose. Reverse capture of the last keypose: the state before it (the object is still held).
        """
        if reverse and index == len(self.keyposes) - 1 and index > 0:
            return self.keyposes[index - 1].gripper_open
        return self.keyposes[index].gripper_open

    def capture_holds_object(self, index: int, reverse: bool) -> bool:
        """Whether the object must be in the gripper when keypose ``index`` is captured."""
        if reverse and index == len(self.keyposes) - 1 and index > 0:
            return self.keyposes[index - 1].holds_object
        return self.keyposes[index].holds_object


def capture_task(name: str) -> CaptureTask:
    """The capture task ``name`` from its label schedule (a ``"once"`` schedule).

    Raises:
        CaptureTaskError: unknown task, a cyclic schedule, or a label without a gripper rule.
    """
    from metadp_deploy.data.labels import LabelError, load_meta_labels

    try:
        schedule = load_meta_labels().schedule(name)
    except LabelError as exc:
        raise CaptureTaskError(str(exc)) from exc
    if schedule.mode != "once":
        raise CaptureTaskError(
            f"task {name!r}: its schedule repeats ({schedule.mode}); capture needs a fixed keypose sequence"
        )
    specs = [KeyposeSpec(INITIAL, True, False, _PROMPTS[INITIAL])]
    for label in schedule.stages:
        if label not in GRIPPER_RULES:
            raise CaptureTaskError(
                f"task {name!r}: label {label!r} has no gripper rule; known: {sorted(GRIPPER_RULES)}"
            )
        open_, holds = GRIPPER_RULES[label]
        specs.append(KeyposeSpec(label, open_, holds, _PROMPTS.get(label, label)))
    return CaptureTask(
        name=name,
        keyposes=tuple(specs),
        labels=schedule.labels_for(len(schedule.stages), episode=f"{name} capture"),
        instruction=schedule.instruction or name.replace("-", " "),
    )
