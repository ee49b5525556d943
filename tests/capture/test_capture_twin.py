"""Reverse and forward capture on the twin with the scripted virtual operator."""

from __future__ import annotations

import dataclasses
import io
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("pybullet")

from metadp_deploy.calibration.geometry import pose_to_matrix, transform_error
from metadp_deploy.cameras import RGBDFrame
from metadp_deploy.cameras.twin import TwinCamera
from metadp_deploy.capture.scripted import ScriptedOperator
from metadp_deploy.capture.session import CaptureConfig, CaptureSession
from metadp_deploy.capture.tasks import capture_task
from metadp_deploy.capture.terminal import TerminalOperator
from metadp_deploy.cli import main as cli_main
from metadp_deploy.data import EpisodeStore

pytestmark = pytest.mark.sim

FORWARD = ["initial", "pre-grasp", "grasp", "raise", "pre-release", "release"]
LABELS = ("pre-grasp", "grasp", "raise", "pre-release", "release")


@dataclasses.dataclass
class Twin:
    world: Any
    robot: Any
    task: Any
    cameras: list[TwinCamera]


@pytest.fixture
def twin() -> Iterator[Twin]:
    from metadp_deploy.sim.cameras import make_rig
    from metadp_deploy.sim.robots import SimUR3
    from metadp_deploy.sim.tasks.registry import make_task
    from metadp_deploy.sim.world import SimConfig, SimWorld

    world = SimWorld(SimConfig())
    world.add_table()
    robot = SimUR3(world)
    task = make_task("peg-insertion", world, robot.plant)
    cams = [TwinCamera(c) for c in make_rig("paper", world, workspace_center=task.workspace_center)]
    robot.connect()
    yield Twin(world, robot, task, cams)
    robot.disconnect()
    world.close()


def _session(
    tw: Twin, store: EpisodeStore, op: Any, reverse: bool, cameras: list[Any] | None = None
) -> CaptureSession:
    return CaptureSession(
        tw.robot,
        cameras or tw.cameras,
        capture_task("peg-insertion"),
        store,
        op,
        CaptureConfig(reverse=reverse),
        metadata={"calibration_ids": {"front": "twin-truth"}},
    )


def _check_episode(ep: Any, planned: Any, reverse: bool) -> None:
    assert ep.metadata["keyposes"] == FORWARD
    assert ep.metadata["capture_order"] == ("reverse" if reverse else "forward")
    # forward keyposes, in forward order, exactly where the operator put the arm
    for n, name in enumerate(FORWARD):
        dt, dr = transform_error(pose_to_matrix(ep.ee_pose[n]), planned.targets[name])
        assert dt < 2e-4 and math.degrees(dr) < 0.05, f"{name}: {dt * 1e3:.3f} mm, {math.degrees(dr):.3f} deg"
    # the forward gripper commands, not what was seen during reverse capture
    assert ep.gripper_open.tolist() == [1.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    seen = [True, True, False, False, False, not reverse]
    assert ep.metadata["gripper_seen_at_capture"] == seen
    assert ep.metadata["object_detected_at_capture"][2:5] == [True, True, True]
    assert ep.labels == LABELS == tuple(planned.expert_labels)
    assert ep.keyframes.tolist() == ep.image_frames.tolist() == list(range(6))
    cam = ep.camera("front")
    assert cam.rgb.shape == (6, 480, 640, 3) and cam.depth.dtype == np.uint16
    # observation n shows the scene at keypose n: the peg is lifted at "raise" and in the hole at "release"
    assert not np.array_equal(cam.rgb[2], cam.rgb[3])
    assert ep.metadata["calibration_ids"] == {"front": "twin-truth"}
    assert ep.instructions == ("insert the peg into the hole",)


@pytest.mark.parametrize("reverse", [True, False])
def test_scripted_capture_gives_exact_forward_episode(twin: Twin, tmp_path: Path, reverse: bool) -> None:
    store = EpisodeStore(tmp_path / "demos", create=True)
    op = ScriptedOperator(twin.robot, twin.task, seed=3)
    summary = _session(twin, store, op, reverse).run(1)
    assert summary.written == ["peg-insertion-0000"] and not summary.interrupted
    planned = op.episodes[0]
    assert planned.requests == (list(reversed(FORWARD)) if reverse else FORWARD)
    assert planned.warnings == []
    _check_episode(store.read("peg-insertion-0000"), planned, reverse)


@pytest.mark.slow  # 20 s: with the slow tests (keeps the default selection under 10 min)
def test_interrupted_capture_leaves_nothing_and_resumes(twin: Twin, tmp_path: Path) -> None:
    store = EpisodeStore(tmp_path / "demos", create=True)
    # episode 0 finishes; the operator quits at the third keypose of episode 1
    op = ScriptedOperator(twin.robot, twin.task, seed=0, script={1: ["record", "record", "quit"]})
    summary = _session(twin, store, op, True).run(3)
    assert summary.interrupted and summary.written == ["peg-insertion-0000"]
    assert store.names() == ["peg-insertion-0000"] and store.partial() == []
    # Ctrl-C in the middle of the next attempt: still nothing written for episode 1
    op2 = ScriptedOperator(twin.robot, twin.task, seed=0, script={1: ["record", "interrupt"]})
    assert _session(twin, store, op2, True).run(1).interrupted
    assert store.names() == ["peg-insertion-0000"] and store.partial() == []
    # a new session continues at episode 1
    op3 = ScriptedOperator(twin.robot, twin.task, seed=0)
    assert _session(twin, store, op3, True).run(1).written == ["peg-insertion-0001"]
    assert op3.episodes[1].seed == 1
    _check_episode(store.read("peg-insertion-0001"), op3.episodes[1], True)


def test_redo_discard_and_moving_warning(twin: Twin, tmp_path: Path) -> None:
    store = EpisodeStore(tmp_path / "demos", create=True)
    # attempt 1 of episode 0: discarded at the second keypose (nothing written, the number is reused);
    # attempt 2: "redo" at raise drops pre-release (re-captured), then the key is pressed while the arm
    # still moves to grasp: warning -> redo
    script = {0: ["record", "discard", "record", "record", "redo", "record", "record", "moving"]}
    op = ScriptedOperator(twin.robot, twin.task, seed=5, script=script)
    summary = _session(twin, store, op, True).run(1)
    assert summary.discarded == 1 and summary.written == ["peg-insertion-0000"]
    planned = op.episodes[0]
    assert planned.requests == [
        "release",
        "pre-release",
        "raise",
        "pre-release",
        "raise",
        "grasp",
        "grasp",
        "pre-grasp",
        "initial",
    ]
    assert len(planned.warnings) == 1 and "still moving" in planned.warnings[0][0]
    _check_episode(store.read("peg-insertion-0000"), planned, True)


class _StaleCamera(TwinCamera):
    """A camera whose frames are stamped before the robot pose."""

    def read(self) -> RGBDFrame:
        return dataclasses.replace(super().read(), timestamp=0.0)


def test_empty_gripper_and_stale_frame_warn(twin: Twin, tmp_path: Path) -> None:
    store = EpisodeStore(tmp_path / "demos", create=True)

    class NoPeg(ScriptedOperator):
        def begin_episode(self, episode: int, task: Any, reverse: bool) -> Any:
            act = super().begin_episode(episode, task, reverse)
            self.task.world.set_body_pose(self.task.bodies["peg"], [0.3, 0.3, 0.04, 0, 0, 0, 1])  # peg gone
            return act

    op = NoPeg(twin.robot, twin.task, seed=2, keep_warnings=True)
    _session(twin, store, op, True, cameras=[_StaleCamera(twin.cameras[0].camera)]).run(1)
    warnings = op.episodes[0].warnings
    assert len(warnings) == 6  # every keypose: stale frame; release..grasp also: empty gripper
    assert all(any("older than the robot pose" in w for w in ws) for ws in warnings)
    assert sum(any("did not close on the object" in w for w in ws) for ws in warnings) == 4
    kept = store.read("peg-insertion-0000").metadata["warnings_kept"]
    assert set(kept) == set(FORWARD)


def test_terminal_ui_keys(twin: Twin, tmp_path: Path) -> None:
    """The terminal operator driven by typed lines (nobody moves the arm: the gripper closes on nothing)."""
    store = EpisodeStore(tmp_path / "demos", create=True)
    twin.task.reset(seed=0)
    keys = [
        "",  # start: the gripper closes
        "",
        "k",  # release (warning: empty gripper -> keep)
        "r",  # redo release
        "",
        "k",
        "x",  # unknown key: help, asked again
        "",
        "k",  # pre-release
        "d",
        "n",  # discard? no
        "",
        "k",  # raise
        "",
        "k",  # grasp
        "",  # pre-grasp (gripper open: no warning)
        "",  # initial
    ]
    out = io.StringIO()
    op = TerminalOperator(stdin=io.StringIO("\n".join(keys) + "\n"), stdout=out)
    summary = _session(twin, store, op, True).run(1)
    text = out.getvalue()
    assert summary.written == ["peg-insertion-0000"], text
    assert "next keypose: RELEASE" in text and "next keypose: PRE-GRASP" in text
    assert "WARNING (release): the gripper did not close on the object" in text
    assert "unknown key 'x'" in text and "discard this episode?" in text
    assert text.count("next keypose: RELEASE") == 2
    ep = store.read("peg-insertion-0000")
    assert (
        ep.gripper_open.tolist() == [1.0, 1.0, 0.0, 0.0, 0.0, 1.0] and ep.metadata["operator"] == "terminal"
    )
    # end of input = quit: nothing written
    op2 = TerminalOperator(stdin=io.StringIO("\n\n"), stdout=io.StringIO())
    assert _session(twin, store, op2, True).run(1).interrupted
    assert store.names() == ["peg-insertion-0000"]


def test_cli_capture(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demos"
    args = [
        "capture",
        "--robot",
        "sim-ur3",
        "--task",
        "peg-insertion",
        "--forward",
        "--episodes",
        "1",
        "--out",
        str(out),
        "--operator",
        "scripted",
        "--json",
    ]
    assert cli_main(args) == 0
    assert '"written": ["peg-insertion-0000"]' in capsys.readouterr().out
    ep = EpisodeStore(out).read("peg-insertion-0000")
    assert ep.labels == LABELS and ep.metadata["capture_order"] == "forward"
    assert (
        cli_main(
            [
                "capture",
                "--robot",
                "ur3",
                "--host",
                "127.0.0.1",
                "--task",
                "peg-insertion",
                "--episodes",
                "1",
                "--out",
                str(out),
                "--operator",
                "scripted",
            ]
        )
        == 1
    )
    assert (
        cli_main(
            [
                "capture",
                "--robot",
                "sim-ur3",
                "--task",
                "open-drawer",
                "--episodes",
                "1",
                "--out",
                str(out),
                "--operator",
                "scripted",
            ]
        )
        == 1
    )
    assert EpisodeStore(out).names() == ["peg-insertion-0000"]


@pytest.mark.slow
def test_captured_reverse_episodes_train(tmp_path: Path) -> None:
    """Reverse-captured twin episodes go through ``metadp-deploy train`` (2 optimizer steps)."""
    demos = tmp_path / "demos"
    assert (
        cli_main(
            [
                "capture",
                "--robot",
                "sim-ur3",
                "--task",
                "peg-insertion",
                "--reverse",
                "--episodes",
                "2",
                "--out",
                str(demos),
                "--operator",
                "scripted",
            ]
        )
        == 0
    )
    run = tmp_path / "run"
    assert (
        cli_main(
            [
                "train",
                "--data",
                str(demos),
                "--out",
                str(run),
                "--preset",
                "cpu-small",
                "--train-steps",
                "2",
                "--batch-size",
                "2",
                "--auto-workspace",
                "--no-progress",
                "--device",
                "cpu",
            ]
        )
        == 0
    )
    assert any((run / "checkpoints").iterdir())
