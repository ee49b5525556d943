"""Meta-manipulation label file: vocabulary, schedules, test-time rules, labelling and validation."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from metadp_deploy.data import LabelError, label_episode, load_meta_labels
from metadp_deploy.data.labels import check_episode_labels

PAPER_TASKS = (
    "insert_onto_square_peg",
    "light_bulb_in",
    "place_shape_in_shape_sorter",
    "stack_cups",
    "close_jar",
    "open_drawer",
    "put_groceries_in_cupboard",
    "stack_blocks",
)


def test_shipped_file_has_every_task() -> None:
    meta = load_meta_labels()
    for task in (*PAPER_TASKS, "peg-insertion", "open-drawer", "stack-blocks", "square-peg"):
        assert task in meta.tasks, task
    assert meta.schedule("peg-insertion").stages == ("pre-grasp", "grasp", "raise", "pre-release", "release")
    assert meta.schedule("peg-insertion").robot == "ur3"
    assert {"pre-grasp", "grasp", "raise", "pre-release", "release", "pull", "push", "rotate"} <= set(
        meta.labels
    )
    assert all(s.source == "rlbench" for t, s in meta.tasks.items() if t in PAPER_TASKS)


def test_test_time_rules() -> None:
    meta = load_meta_labels()
    drawer = meta.schedule("open_drawer")
    assert [drawer.label_at(s) for s in range(7)] == [
        "pre-grasp",
        "grasp",
        "pull",
        "pre-grasp",
        "grasp",
        "pull",
        "pre-grasp",
    ]
    peg = meta.schedule("peg-insertion")
    assert [peg.label_at(s) for s in (0, 4, 5, 24)] == ["pre-grasp", "release", "release", "release"]
    with pytest.raises(LabelError, match="step"):
        peg.label_at(-1)


def test_fits_and_labels_for() -> None:
    meta = load_meta_labels()
    cups = meta.schedule("stack_cups")  # cycle of 5, no partial passes
    assert cups.fits(10) and not cups.fits(7) and not cups.fits(0)
    assert cups.labels_for(10)[5:] == cups.stages
    drawer = meta.schedule("open_drawer")  # cycle with partial passes
    assert drawer.labels_for(4) == ("pre-grasp", "grasp", "pull", "pre-grasp")
    with pytest.raises(
        LabelError, match=r"episode 'e7'.*'stack_cups' expects a multiple of 5 stages.*got 7 stages"
    ):
        cups.labels_for(7, episode="e7")


def test_label_episode(episode_factory) -> None:
    ep = episode_factory("x", labelled=False)
    assert ep.labels == ()
    out = label_episode(ep)
    assert out.labels == ("pre-grasp", "grasp", "raise", "pre-release", "release")
    short = episode_factory("short", keyframes=(0, 10, 29), labelled=False)
    with pytest.raises(
        LabelError, match=r"episode 'short': field 'keyframes': task 'peg-insertion' expects exactly 5 stages"
    ):
        label_episode(short)
    with pytest.raises(LabelError, match="task 'nope': no label schedule"):
        label_episode(ep, task="nope")
    bad = dataclasses.replace(out, labels=("pre-grasp", "grasp", "lift", "pre-release", "release"))
    with pytest.raises(LabelError, match=r"field 'labels\[2\]': unknown label 'lift'"):
        check_episode_labels(bad)
    with pytest.raises(LabelError, match="label 'lift': unknown"):
        load_meta_labels().check_label("lift")


GOOD = """
version = 1
[vocabulary]
grasp = "close on it"
pull = "pull it"
[tasks.t]
stages = ["grasp", "pull"]
mode = "cycle"
"""

RULE = """
[[tasks.t.recovery.rules]]
after = "pull"
{}
below = 0.004
{}
go_to = 'grasp'
"""


APPROACH = """
[[tasks.t.approach]]
{}
keep = {}
"""


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (GOOD.replace('"pull"]', '"yank"]'), r"tasks.t.stages\[1\]: unknown label 'yank'"),
        (GOOD.replace("version = 1", "version = 2"), "field 'version': expected 1, got 2"),
        (
            GOOD.replace('mode = "cycle"', 'mode = "sometimes"'),
            r"tasks.t.mode: expected one of \['once', 'cycle'\]",
        ),
        (GOOD + "colour = 'red'\n", r"tasks.t: unknown key\(s\) \['colour'\]"),
        (GOOD.replace('mode = "cycle"', 'mode = "once"\nallow_partial = true'), "allow_partial: only valid"),
        (GOOD.replace("[vocabulary]", "[vocabulary]\n'Pre Grasp' = 'x'"), "expected a lower-case name"),
        (GOOD + "[[oops\n", "not valid TOML"),
        (GOOD.replace('stages = ["grasp", "pull"]', "stages = []"), "expected at least one label"),
        (GOOD + RULE.format("signal = 'force'", ""), r"recovery.rules\[0\]: signal: unknown signal 'force'"),
        (GOOD + RULE.format("signal = 'tcp_z'", "above = 0.3"), "below/above: give exactly one threshold"),
        (
            GOOD + RULE.format("signal = 'tcp_z'", "").replace("0.004", "inf"),
            "below: expected a finite threshold",
        ),
        (
            GOOD + RULE.format("signal = 'tcp_z'", "").replace("go_to = 'grasp'", "go_to = 'raise'"),
            r"recovery.rules\[0\].go_to: 'raise' is not one of the task's stages",
        ),
        (
            GOOD + RULE.format("signal = 'tcp_z'", "") + "colour = 1\n",
            r"rules\[0\]: unknown key\(s\) \['colour'\]",
        ),
        (
            GOOD + RULE.format("signal = 'tcp_z'", "").replace('after = "pull"', ""),
            "after: required key is missing",
        ),
        (GOOD + "[tasks.t.recovery]\nmax_retries = 99\n", "max_retries: expected 0..25, got 99"),
        (GOOD + APPROACH.format("stage = 'lift'", "['x']"), r"approach\[0\].stage: 'lift' is not one of"),
        (GOOD + APPROACH.format("stage = 'pull'", "[]"), r"approach\[0\]: keep: expected at least one"),
        (GOOD + APPROACH.format("stage = 'pull'", "['w']"), r"keep: unknown part\(s\) \['w'\]"),
        (GOOD + APPROACH.format("stage = 'pull'", "['x', 'x']"), "keep: repeated part"),
        (GOOD + APPROACH.format("", "['x']"), "stage: required key is missing"),
        (
            GOOD + APPROACH.format("stage = 'pull'", "['x']") + APPROACH.format("stage = 'pull'", "['y']"),
            r"approach\[1\].stage: a second rule for 'pull'",
        ),
    ],
)
def test_invalid_label_files(tmp_path: Path, text: str, match: str) -> None:
    f = tmp_path / "labels.toml"
    f.write_text(text)
    with pytest.raises(LabelError, match=match) as info:
        load_meta_labels(f)
    assert str(f) in str(info.value)


def test_custom_file_loads(tmp_path: Path) -> None:
    f = tmp_path / "labels.toml"
    f.write_text(GOOD)
    meta = load_meta_labels(f)
    assert meta.labels == ("grasp", "pull") and meta.schedule("t").label_at(3) == "pull"
    with pytest.raises(FileNotFoundError):
        load_meta_labels(tmp_path / "missing.toml")


def test_recovery_rules_load_and_fire(tmp_path: Path) -> None:
    f = tmp_path / "labels.toml"
    f.write_text(
        GOOD.replace('mode = "cycle"', 'mode = "once"')
        + RULE.format("signal = 'gripper_width'", "why = 'empty'")
        + "[tasks.t.recovery]\nmax_retries = 3\n"
    )
    sched = load_meta_labels(f).schedule("t")
    (rule,) = sched.recovery.rules
    assert sched.recovery.max_retries == 3
    assert rule.fires({"gripper_width": 0.001}) and not rule.fires({"gripper_width": 0.03})
    assert not rule.fires({}) and not rule.fires({"gripper_width": float("nan")})
    assert rule.describe({"gripper_width": 0.001}) == "pull → grasp: gripper_width 0.0010 < 0.004 (empty)"
    assert sched.stage_of("grasp", near=7) == 0
    cyc = load_meta_labels().schedule("open_drawer")
    assert cyc.stage_of("pre-grasp", near=4) == 3 and cyc.stage_of("pull", near=1) == 2
    with pytest.raises(LabelError, match="not one of its stages"):
        sched.stage_of("release", near=0)


def test_shipped_recovery_rules_use_only_robot_signals() -> None:
    from metadp_deploy.data.labels import SIGNALS

    meta = load_meta_labels()
    rules = meta.schedule("peg-insertion").recovery.rules
    assert rules, "peg-insertion declares its recovery rules"
    assert all(r.signal in SIGNALS for t in meta.tasks.values() for r in t.recovery.rules)


def test_approach_rules_load() -> None:
    sched = load_meta_labels().schedule("peg-insertion")
    rule = sched.approach_for("release")
    assert rule is not None and rule.keep == ("x", "y", "orientation")
    assert sched.approach_for("grasp") is None
    assert load_meta_labels().schedule("open_drawer").approach == ()
