"""Why a twin episode failed, from the twin's ground truth (failure analysis for ``eval --report``).

Twin-only: a real robot has no such oracle (the runtime's recovery rules use only what a real robot
measures). Insertion-like tasks (``peg-insertion``: a peg into a hole; ``square-peg``: a ring onto a peg)
report after every keypose what the twin knows about the manipulated object (:func:`insertion_truth`,
through ``Task.ground_truth()``); :func:`diagnose_insertion` reads that trace at the end of an episode and
names the first thing that went wrong:

- ``success``: the oracle says so.
- ``grasp missed`` (grasp): the object was never held and is not at the target (later keyposes may have
  pushed it away).
- ``tilted in hand`` (raise): held, but tilted more than 10° from the gripper's axis.
- ``slipped in hand`` (raise): held, but more than 8 mm off the grasp centre (object axis to the TCP).
- ``dropped`` (raise): it was held, is no longer, and lies away from the target (let go away from it).
- ``off the axis`` (release): resting on or above the target's entry, its axis farther than the clearance.
- ``jammed on insertion`` (release): partly inserted, below the entry and above the seat, near the axis.

  Both are judged first right after the object was let go (the first keypose at which it is no longer held,
  within 30 mm of the axis), since later keyposes may knock it away; their ``measures`` are then that
  measurement (where the release went), otherwise the last one. An object let go within 30 mm of the axis
  but more than 30 mm away right after (the release's descent hit the rim and the twin threw it off, at times
  through the table) is judged where it was let go: ``off the axis`` when that was farther than the
  clearance, else ``dropped`` (release); ``measures`` are then the last held measurement.
- ``not released`` (release): still held at the end.
- ``ran out of keyposes``: none of the above; the object sits near its start or the target, unfinished.

The in-hand classes report the measurement of the keypose that decided (``at``), the others the last one.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["CAUSES", "Diagnosis", "diagnose_insertion", "insertion_truth"]

CAUSES = (
    "success",
    "grasp missed",
    "tilted in hand",
    "slipped in hand",
    "dropped",
    "off the axis",
    "jammed on insertion",
    "not released",
    "ran out of keyposes",
)

#: Thresholds of the classification (see the module docstring).
MOVED_MM = 10.0
TILT_DEG = 10.0
SLIP_MM = 8.0


@dataclasses.dataclass(frozen=True)
class Diagnosis:
    """The failure class of one episode.

    Attributes:
        cause: one of :data:`CAUSES`.
        phase: the phase it went wrong in (``grasp``, ``raise``, ``release``) or ``""``.
        detail: one sentence with the figures, e.g. ``"peg 4.1 mm off the hole's axis on the fixture"``.
        measures: the last measurement (see :func:`insertion_truth`).
        at: the index in the trace of the measurement that decided (-1: the last one); the runner names
            the meta label of that keypose.
    """

    cause: str
    phase: str
    detail: str
    measures: dict[str, float]
    at: int = -1

    def to_dict(self) -> dict[str, Any]:
        """Plain data for JSON."""
        return {
            "cause": self.cause,
            "phase": self.phase,
            "detail": self.detail,
            "measures": self.measures,
            "at": self.at,
        }


def _tilt_deg(R: NDArray[np.float64], axis: NDArray[np.float64]) -> float:
    """Angle between the body's z axis and ``axis``, degrees (0..90: an axis and its opposite agree)."""
    c = abs(float(R[:, 2] @ axis))
    return math.degrees(math.acos(min(1.0, c)))


def insertion_truth(
    *,
    obj_pose: NDArray[np.float64],
    obj_start: NDArray[np.float64],
    target_pose: NDArray[np.float64],
    T_tcp: NDArray[np.float64],
    gripper_closed: bool,
    half_height: float,
    entry_z: float,
    seat_z: float,
    clearance: float,
) -> dict[str, float]:
    """What the twin knows about a manipulated object, as plain numbers (mm and degrees).

    Args:
        obj_pose / obj_start: ``(7,)`` the object's pose now and at the episode's start (world, xyzw).
        target_pose: ``(7,)`` the hole's (or target peg's) pose.
        T_tcp: ``(4, 4)`` the TCP pose.
        gripper_closed: the gripper is commanded closed.
        half_height: half the object's height, m (its bottom is the centre minus this along z).
        entry_z / seat_z: heights (world z, m) of the target's entry (fixture or peg top) and of a fully
            inserted object's bottom.
        clearance: radial clearance of the fit, m.

    Returns:
        ``axis_offset_mm`` (object axis to target axis, horizontal), ``dx_mm``/``dy_mm`` (that offset in the
        world frame), ``bottom_mm`` (object bottom above the table), ``entry_mm``/``seat_mm`` (the target's),
        ``clearance_mm``, ``tilt_deg`` (from vertical), ``moved_mm`` (from the start), ``held`` (0/1),
        ``in_hand_offset_mm`` and ``in_hand_tilt_deg`` (object relative to the TCP; NaN when not held).
    """
    from metadp_deploy.sim.world import pose_to_matrix

    T_obj = pose_to_matrix(obj_pose)
    d = obj_pose[:2] - target_pose[:2]
    bottom = float(obj_pose[2]) - half_height
    rel = np.linalg.inv(T_tcp) @ T_obj
    near_tcp = float(np.linalg.norm(rel[:3, 3])) < 2.5 * half_height + 0.02
    held = gripper_closed and near_tcp and bottom > 0.003
    return {
        "axis_offset_mm": float(np.linalg.norm(d)) * 1e3,
        "dx_mm": float(d[0]) * 1e3,
        "dy_mm": float(d[1]) * 1e3,
        "bottom_mm": bottom * 1e3,
        "entry_mm": entry_z * 1e3,
        "seat_mm": seat_z * 1e3,
        "clearance_mm": clearance * 1e3,
        "tilt_deg": _tilt_deg(T_obj[:3, :3], np.array([0.0, 0.0, 1.0])),
        "moved_mm": float(np.linalg.norm(obj_pose[:3] - obj_start[:3])) * 1e3,
        "held": 1.0 if held else 0.0,
        "in_hand_offset_mm": float(np.linalg.norm(rel[:2, 3])) * 1e3 if held else math.nan,
        "in_hand_tilt_deg": _tilt_deg(rel[:3, :3], np.array([0.0, 0.0, 1.0])) if held else math.nan,
    }


def _first_release(trace: Sequence[dict[str, float]]) -> tuple[int, dict[str, float]] | None:
    """``(keypose, measurement)`` just after the object was first let go (held, then not held), or None."""
    for k in range(1, len(trace)):
        if trace[k - 1]["held"] > 0 and not trace[k]["held"] > 0:
            return k, dict(trace[k])
    return None


def diagnose_insertion(
    trace: Sequence[dict[str, float]], success: bool, *, noun: str = "object"
) -> Diagnosis:
    """Classify an episode from its per-keypose :func:`insertion_truth` trace (the last entry: its end).

    Raises:
        ValueError: an empty trace.
    """
    if not trace:
        raise ValueError("diagnose_insertion: the trace is empty (no keypose was measured)")
    last = dict(trace[-1])
    if success:
        return Diagnosis("success", "", f"{noun} inserted", last)
    ever_held = any(m["held"] > 0 for m in trace)
    for k, m in enumerate(trace):  # the first keypose at which a held object was badly placed in the hand
        if m["held"] > 0 and m["in_hand_tilt_deg"] > TILT_DEG:
            return Diagnosis(
                "tilted in hand",
                "raise",
                f"{noun} tilted {m['in_hand_tilt_deg']:.1f}° in the gripper",
                dict(m),
                at=k,
            )
        if m["held"] > 0 and m["in_hand_offset_mm"] > SLIP_MM:
            return Diagnosis(
                "slipped in hand",
                "raise",
                f"{noun} {m['in_hand_offset_mm']:.1f} mm off the grasp centre in the gripper",
                dict(m),
                at=k,
            )
    if not ever_held and not last["axis_offset_mm"] < 30.0:  # also when later keyposes pushed it away
        return Diagnosis("grasp missed", "grasp", f"{noun} never held, moved {last['moved_mm']:.0f} mm", last)
    released = _first_release(trace)
    if released is not None and not last["held"] > 0:
        # judge the placement right after the first release: later keyposes may knock the object away
        k, m = released
        before = trace[k - 1]
        if not m["axis_offset_mm"] < 30.0 and before["axis_offset_mm"] < 30.0:
            # let go above the target, then gone by the next measurement: the release's descent hit the
            # entry's rim and the twin threw the object off (or through the table); judge where it was let go
            gone = f"then ended {m['axis_offset_mm']:.0f} mm away" + (
                ", below the table (the twin's contact gave way)" if m["bottom_mm"] < -20.0 else ""
            )
            if before["axis_offset_mm"] > before["clearance_mm"]:
                return Diagnosis(
                    "off the axis",
                    "release",
                    f"released at keypose {k} from {before['axis_offset_mm']:.1f} mm off the axis (clearance "
                    f"{before['clearance_mm']:.1f} mm), {gone}",
                    dict(before),
                    at=k,
                )
            return Diagnosis(
                "dropped",
                "release",
                f"released at keypose {k} on the axis ({before['axis_offset_mm']:.1f} mm), {gone}",
                dict(before),
                at=k,
            )
        if m["axis_offset_mm"] < 30.0 and m["axis_offset_mm"] > m["clearance_mm"]:
            if m["bottom_mm"] >= m["entry_mm"] - 2.0:
                return Diagnosis(
                    "off the axis",
                    "release",
                    f"released at keypose {k} {m['axis_offset_mm']:.1f} mm off the axis (clearance "
                    f"{m['clearance_mm']:.1f} mm), {m['bottom_mm'] - m['entry_mm']:.1f} mm above the entry, "
                    f"tilted {m['tilt_deg']:.0f}°",
                    m,
                    at=k,
                )
            if m["bottom_mm"] > m["seat_mm"] + 2.0:
                return Diagnosis(
                    "jammed on insertion",
                    "release",
                    f"released at keypose {k} {m['bottom_mm'] - m['seat_mm']:.1f} mm above the seat, "
                    f"{m['axis_offset_mm']:.1f} mm off the axis",
                    m,
                    at=k,
                )
    if last["held"] > 0:
        return Diagnosis(
            "not released",
            "release",
            f"{noun} still held, {last['axis_offset_mm']:.1f} mm from the axis",
            last,
        )
    near_target = last["axis_offset_mm"] < 30.0
    if near_target and last["tilt_deg"] < TILT_DEG:
        if last["axis_offset_mm"] > last["clearance_mm"] and last["bottom_mm"] >= last["entry_mm"] - 2.0:
            return Diagnosis(
                "off the axis",
                "release",
                f"{noun} {last['axis_offset_mm']:.1f} mm off the axis (clearance "
                f"{last['clearance_mm']:.1f} mm), resting "
                f"{last['bottom_mm'] - last['entry_mm']:.1f} mm above the entry",
                last,
            )
        if last["bottom_mm"] < last["entry_mm"] - 2.0:
            return Diagnosis(
                "jammed on insertion",
                "release",
                f"{noun} stuck {last['bottom_mm'] - last['seat_mm']:.1f} mm above the seat, "
                f"{last['axis_offset_mm']:.1f} mm off the axis",
                last,
            )
        return Diagnosis(
            "ran out of keyposes", "", f"{noun} upright {last['axis_offset_mm']:.1f} mm from the axis", last
        )
    if ever_held:
        where = "near the target" if near_target else f"{last['axis_offset_mm']:.0f} mm from the target"
        return Diagnosis("dropped", "raise", f"{noun} dropped {where}, tilted {last['tilt_deg']:.0f}°", last)
    return Diagnosis(
        "ran out of keyposes", "", f"{noun} {last['axis_offset_mm']:.1f} mm from the target", last
    )
