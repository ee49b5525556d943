"""Failure analysis from the twin's ground truth: every failure class, on real twin scenes."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator

import numpy as np
import pytest

from metadp_deploy.sim.diagnosis import CAUSES, diagnose_insertion
from metadp_deploy.sim.env import TwinEnv
from metadp_deploy.sim.expert import execute_keypose, hold
from metadp_deploy.sim.tasks.peg_insertion import FIXTURE_HEIGHT, PEG_LENGTH

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def env() -> Iterator[TwinEnv]:
    with TwinEnv("peg-insertion") as e:
        yield e


def _run(env: TwinEnv, seed: int, keyposes: int, change: object = None) -> list[dict[str, float]]:
    """Reset, then run the expert's first ``keyposes`` keyposes, measuring after each one."""
    env.reset(seed)
    trace = [env.task.ground_truth()]
    for n, kp in enumerate(env.task.expert()):
        if n >= keyposes:
            break
        if callable(change):
            kp = change(n, kp)
        execute_keypose(env.robot, kp, lambda _s: None)
        trace.append(env.task.ground_truth())
    return trace


def _place_peg(env: TwinEnv, dx: float, z_bottom: float, tilt_deg: float = 0.0) -> None:
    hole = env.world.body_pose(env.task.bodies["fixture"])
    half = math.radians(tilt_deg) / 2
    q = (math.sin(half), 0.0, 0.0, math.cos(half))
    env.world.set_body_pose(env.task.bodies["peg"], (hole[0] + dx, hole[1], z_bottom + PEG_LENGTH / 2, *q))


def test_the_expert_succeeds_and_holds_the_peg_centred(env: TwinEnv) -> None:
    trace = _run(env, 3, 99)
    hold(env.robot, 0.3, lambda _s: None)
    trace.append(env.task.ground_truth())
    assert diagnose_insertion(trace, env.task.success()).cause == "success"
    held = [m for m in trace if m["held"] > 0]
    assert held and all(m["in_hand_offset_mm"] < 3.0 and m["in_hand_tilt_deg"] < 3.0 for m in held)
    assert trace[-1]["axis_offset_mm"] < 4.0


def test_grasp_missed(env: TwinEnv) -> None:
    def beside(n: int, kp: object) -> object:  # close the fingers 5 cm beside the peg
        if n != 1:
            return kp
        T = kp.T_base_tcp.copy()  # type: ignore[attr-defined]
        T[0, 3] += 0.05
        return dataclasses.replace(kp, T_base_tcp=T)  # type: ignore[type-var]

    d = env.task.diagnose(_run(env, 4, 3, beside), env.task.success())
    assert (d.cause, d.phase) == ("grasp missed", "grasp")


def test_not_released_and_tilted_in_hand(env: TwinEnv) -> None:
    trace = _run(env, 5, 4)  # up to the pre-release: the peg is still held above the hole
    assert env.task.diagnose(trace, False).cause == "not released"
    tcp = env.robot.plant.fk(env.robot.plant.joint_positions())
    half = math.radians(25.0) / 2
    env.world.set_body_pose(env.task.bodies["peg"], (*tcp[:3, 3], math.sin(half), 0, 0, math.cos(half)))
    d = env.task.diagnose([*trace, env.task.ground_truth()], False)
    assert d.cause == "tilted in hand" and "25" in d.detail


def test_off_the_axis_jammed_and_dropped(env: TwinEnv) -> None:
    trace = _run(env, 6, 0)
    env.robot.set_gripper(True)
    _place_peg(env, 0.020, FIXTURE_HEIGHT)  # standing on the fixture's wall, 20 mm off the axis
    off = env.task.diagnose([*trace, env.task.ground_truth()], False)
    assert off.cause == "off the axis" and off.measures["axis_offset_mm"] == pytest.approx(20.0, abs=0.5)
    _place_peg(env, 0.001, FIXTURE_HEIGHT - 0.02)  # half way down the hole
    assert env.task.diagnose([*trace, env.task.ground_truth()], False).cause == "jammed on insertion"
    held = dict(trace[-1], held=1.0, in_hand_offset_mm=0.5, in_hand_tilt_deg=0.5)
    far = env.world.body_pose(env.task.bodies["fixture"])[:2] + np.array([0.1, 0.0])
    env.world.set_body_pose(env.task.bodies["peg"], (*far, 0.015, 0.7071, 0, 0, 0.7071))  # lying
    d = env.task.diagnose([*trace, held, env.task.ground_truth()], False)
    assert d.cause == "dropped" and d.phase == "raise"


def test_a_never_held_object_is_a_missed_grasp_unless_it_sits_at_the_target() -> None:
    base = {
        "axis_offset_mm": 80.0, "dx_mm": 80.0, "dy_mm": 0.0, "bottom_mm": 0.0, "entry_mm": 40.0,
        "seat_mm": 5.0, "clearance_mm": 2.5, "tilt_deg": 0.0, "moved_mm": 0.0, "held": 0.0,
        "in_hand_offset_mm": math.nan, "in_hand_tilt_deg": math.nan,
    }  # fmt: skip
    assert diagnose_insertion([base], False).cause == "grasp missed"
    assert diagnose_insertion([dict(base, moved_mm=900.0)], False).cause == "grasp missed"  # knocked away
    upright = dict(base, axis_offset_mm=1.0, bottom_mm=45.0, moved_mm=100.0)
    assert diagnose_insertion([upright], False).cause == "ran out of keyposes"
    with pytest.raises(ValueError, match="empty"):
        diagnose_insertion([], False)
    assert set(CAUSES) >= {"success", "grasp missed", "off the axis", "jammed on insertion"}


def test_square_peg_reports_the_ring() -> None:
    with TwinEnv("square-peg") as e:
        e.reset(0, 1)
        m = e.task.ground_truth()
        assert m["held"] == 0.0 and m["moved_mm"] < 1.0 and m["clearance_mm"] == pytest.approx(4.0)
        assert e.task.diagnose([m], False).cause == "grasp missed"


def test_a_release_off_the_axis_is_judged_where_it_went_not_after_later_keyposes() -> None:
    base = {
        "entry_mm": 40.0,
        "seat_mm": 5.0,
        "clearance_mm": 2.5,
        "moved_mm": 150.0,
        "in_hand_offset_mm": 1.0,
        "in_hand_tilt_deg": 1.0,
        "dx_mm": 0.0,
        "dy_mm": 0.0,
    }
    held = {**base, "held": 1.0, "axis_offset_mm": 6.0, "bottom_mm": 45.0, "tilt_deg": 1.0}
    let_go = {**held, "held": 0.0, "axis_offset_mm": 7.0, "dx_mm": 7.0, "bottom_mm": 41.0, "tilt_deg": 20.0}
    knocked = {**let_go, "axis_offset_mm": 900.0, "bottom_mm": -5000.0, "tilt_deg": 60.0}
    d = diagnose_insertion([held, held, let_go, knocked, knocked], False, noun="peg")
    assert d.cause == "off the axis" and d.phase == "release"
    assert d.measures["dx_mm"] == 7.0 and "keypose 2" in d.detail
    # let go above the hole 6 mm off the axis, then thrown off through the table by the next measurement
    thrown = diagnose_insertion([held, knocked], False, noun="peg")
    assert (thrown.cause, thrown.phase, thrown.at) == ("off the axis", "release", 1)
    assert thrown.measures["axis_offset_mm"] == 6.0 and "below the table" in thrown.detail
    aligned = {**held, "axis_offset_mm": 1.0}
    lost = diagnose_insertion([aligned, knocked], False)
    assert (lost.cause, lost.phase) == ("dropped", "release")
    away = {**held, "axis_offset_mm": 200.0}  # let go far from the target
    far_off = diagnose_insertion([away, knocked], False)
    assert (far_off.cause, far_off.phase) == ("dropped", "raise")
