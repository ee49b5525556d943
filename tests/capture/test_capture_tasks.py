"""Capture task rules: keypose order, forward gripper commands, capture-time gripper states."""

from __future__ import annotations

import pytest

from metadp_deploy.capture.session import next_episode_index
from metadp_deploy.capture.tasks import INITIAL, CaptureTaskError, capture_task


def test_peg_insertion_forward_rules() -> None:
    t = capture_task("peg-insertion")
    assert [k.name for k in t.keyposes] == [INITIAL, "pre-grasp", "grasp", "raise", "pre-release", "release"]
    assert [k.gripper_open for k in t.keyposes] == [True, True, False, False, False, True]
    assert [k.holds_object for k in t.keyposes] == [False, False, True, True, True, False]
    assert t.labels == ("pre-grasp", "grasp", "raise", "pre-release", "release")
    assert t.instruction == "insert the peg into the hole"


def test_reverse_capture_states_differ_from_forward_commands_only_at_the_end() -> None:
    t = capture_task("peg-insertion")
    order = [k.name for k in t.order(reverse=True)]
    assert order == ["release", "pre-release", "raise", "grasp", "pre-grasp", INITIAL]
    seen_reverse = [t.capture_gripper_open(i, reverse=True) for i in range(6)]
    seen_forward = [t.capture_gripper_open(i, reverse=False) for i in range(6)]
    # release is captured with the object still held (closed) although its forward command is "open"
    assert seen_reverse == [True, True, False, False, False, False]
    assert seen_forward == [True, True, False, False, False, True]
    assert [t.capture_holds_object(i, reverse=True) for i in range(6)] == [
        False,
        False,
        True,
        True,
        True,
        True,
    ]


def test_unknown_and_cyclic_tasks_are_refused() -> None:
    with pytest.raises(CaptureTaskError, match="task 'peg-hole': no label schedule"):
        capture_task("peg-hole")
    with pytest.raises(CaptureTaskError, match="its schedule repeats"):
        capture_task("open-drawer")


def test_next_episode_index_resumes_after_the_last_one() -> None:
    assert next_episode_index([], "peg-insertion") == 0
    names = ["peg-insertion-0000", "peg-insertion-0003", "other-0009", "peg-insertion-extra"]
    assert next_episode_index(names, "peg-insertion") == 4
