"""Keypose discovery: the heuristic of PerAct, ARM and 3D Diffuser Actor, plus the MetaDP paper's wording.

``rule="peract"`` (default) follows the code those projects share, step by step:

1. ``prev_open = gripper_open[0]``, ``buffer = 0``; loop over the frames ``i = 0 … n-1``.
2. Frame ``i`` is *stopped* when all of:
   (a) ``buffer <= 0``;
   (b) every joint velocity satisfies ``|v| <= velocity_threshold`` (``np.allclose(v, 0, atol=…)``);
   (c) ``i != n - 2`` (the frame before the last is never a stop);
   (d) ``i < n - 2`` and the gripper state is the same at ``i + 1``, ``i``, ``i - 1`` and ``i - 2``.
   For (d), indices below 0 are clamped to 0 as in 3D Diffuser Actor; ``wrap_indices=True`` reproduces
   PerAct/ARM, whose raw ``i - 1``/``i - 2`` wrap around to the last frames when ``i < 2``.
3. ``buffer = refractory`` (4) after a stop, else ``buffer - 1``: a refractory period, so that the
   ``refractory`` frames after a stop cannot be stops themselves.
4. Frame ``i != 0`` is a keypose when the gripper state differs from frame ``i - 1``, or ``i`` is the last
   frame, or it is stopped.
5. Finally, when the last two keyposes are adjacent frames, the second-to-last is dropped.

The first frame is keypose k^0 and is returned first (3D Diffuser Actor packs ``[0] + keypoint_discovery``).

The MetaDP paper words the stop test as "joint velocity zero for four consecutive frames"; that is *not*
what the code above does (there a single slow frame is a stop, and four frames of refractory period follow
it). ``rule="consecutive"`` implements the paper's wording: frame ``i`` is a stop when frames
``i - stop_frames + 1 … i`` all have ``|v| <= velocity_threshold`` and frame ``i`` completes the first such
window of a slow run (one stop per run of slow frames), the gripper being steady as in (d); steps 4 and 5
are the same.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["discover_keyposes"]


def discover_keyposes(
    gripper_open: ArrayLike,
    joint_velocities: ArrayLike,
    *,
    velocity_threshold: float = 0.1,
    refractory: int = 4,
    rule: Literal["peract", "consecutive"] = "peract",
    stop_frames: int = 4,
    wrap_indices: bool = False,
    include_first: bool = True,
) -> list[int]:
    """Keypose frame indices of a dense demonstration.

    Args:
        gripper_open: ``(T,)`` gripper state per frame (1 open, 0 closed; compared for equality).
        joint_velocities: ``(T, D)`` joint velocities, rad/s.
        velocity_threshold: a frame is slow when every ``|v| <= velocity_threshold`` (PerAct: 0.1).
        refractory: frames after a stop that cannot be stops (``rule="peract"``; PerAct: 4).
        rule: ``"peract"`` (the code of PerAct/ARM/3D Diffuser Actor) or ``"consecutive"`` (the paper's
            "zero velocity for ``stop_frames`` consecutive frames").
        stop_frames: window length for ``rule="consecutive"``.
        wrap_indices: PerAct/ARM's negative-index wrap in the gripper-steady test (default: 3DDA's clamp).
        include_first: put frame 0 (k^0) first.

    Returns:
        Strictly increasing frame indices.

    Raises:
        ValueError: shapes disagree, values are not finite, or an option is out of range.
    """
    go = np.asarray(gripper_open, dtype=np.float64)
    qv = np.asarray(joint_velocities, dtype=np.float64)
    if go.ndim != 1:
        raise ValueError(f"gripper_open: expected shape (T,), got {go.shape}")
    if qv.ndim != 2 or qv.shape[0] != go.shape[0]:
        raise ValueError(
            f"joint_velocities: expected shape ({go.shape[0]}, D) to match gripper_open, got {qv.shape}"
        )
    if not (np.all(np.isfinite(go)) and np.all(np.isfinite(qv))):
        raise ValueError("gripper_open/joint_velocities: expected finite values")
    if not np.isfinite(velocity_threshold) or velocity_threshold < 0:
        raise ValueError(f"velocity_threshold: expected a finite number >= 0, got {velocity_threshold}")
    if isinstance(refractory, bool) or not isinstance(refractory, int) or refractory < 0:
        raise ValueError(f"refractory: expected an int >= 0, got {refractory!r}")
    if isinstance(stop_frames, bool) or not isinstance(stop_frames, int) or stop_frames < 1:
        raise ValueError(f"stop_frames: expected an int >= 1, got {stop_frames!r}")
    if rule not in ("peract", "consecutive"):
        raise ValueError(f"rule: expected 'peract' or 'consecutive', got {rule!r}")
    n = int(go.shape[0])
    if n == 0:
        return []
    slow = np.all(np.abs(qv) <= velocity_threshold, axis=1) if qv.shape[1] else np.ones(n, bool)

    def at(j: int) -> float:
        # Index i-1 / i-2 of the gripper-steady test: clamp (3DDA) or wrap (PerAct/ARM: negative index).
        return float(go[j]) if j >= 0 or wrap_indices else float(go[0])

    def steady(i: int) -> bool:
        return i < n - 2 and go[i] == go[i + 1] and go[i] == at(i - 1) and at(i - 2) == at(i - 1)

    keys: list[int] = []
    prev_open = float(go[0])
    buffer = 0
    run = 0  # length of the current run of slow frames (rule="consecutive")
    for i in range(n):
        if rule == "peract":
            stopped = buffer <= 0 and bool(slow[i]) and i != n - 2 and steady(i)
            buffer = refractory if stopped else buffer - 1
        else:
            run = run + 1 if slow[i] else 0
            stopped = run == stop_frames and i != n - 2 and steady(i)
        last = i == n - 1
        if i != 0 and (float(go[i]) != prev_open or last or stopped):
            keys.append(i)
        prev_open = float(go[i])
    if len(keys) > 1 and keys[-1] - 1 == keys[-2]:
        keys.pop(-2)
    if include_first:
        keys.insert(0, 0)
    return keys
