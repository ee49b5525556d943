"""End-to-end calibration on the PyBullet twin (ground truth known)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from metadp_deploy.calibration.geometry import pose_to_matrix, transform_error
from metadp_deploy.calibration.handeye import CalibrationError, DegeneratePoseSetError, HandEyeSolution, Mode
from metadp_deploy.calibration.moves import move_joints
from metadp_deploy.calibration.poses import PoseGenConfig
from metadp_deploy.calibration.procedure import (
    CalibrateConfig,
    CapturedViews,
    build_calibration,
    check_calibration,
    collect_auto_views,
    solve_views,
)
from metadp_deploy.calibration.result import Intrinsics, load_calibration, save_calibration
from metadp_deploy.calibration.twin import TwinCalibrationScene, build_twin_scene
from metadp_deploy.cameras.twin import TwinCamera
from metadp_deploy.cli import main as cli_main

pytestmark = pytest.mark.sim


def _calibrate(
    mode: Mode, seed: int, n_poses: int = 25, spread: float = 30.0, robot: str = "sim-ur3"
) -> tuple[TwinCalibrationScene, CapturedViews, HandEyeSolution, Intrinsics]:
    scene = build_twin_scene(robot, mode, seed=seed)
    try:
        config = CalibrateConfig(
            mode=mode, poses=PoseGenConfig(n_poses=n_poses, spread_deg=spread, seed=seed)
        )
        captured = collect_auto_views(
            scene.robot,
            scene.camera,
            scene.kinematics,
            scene.spec,
            config,
            T_hand_moving=scene.T_hand_moving_nominal,
            collision_check=scene.collision_check,
        )
        intr = scene.camera.intrinsics
        assert intr is not None
        solution = solve_views(captured, intr, config)
        return scene, captured, solution, intr
    except BaseException:
        scene.close()
        raise


# both run with the slow tests (13 s each; keeps the default selection under 10 min)
@pytest.mark.slow
@pytest.mark.parametrize("mode", ["eye-to-hand", "eye-in-hand"])
def test_twin_calibration_accuracy_25_poses(mode: Mode, tmp_path: Path) -> None:
    scene, captured, solution, intr = _calibrate(mode, seed=0)
    try:
        dt, dr = transform_error(solution.T_camera, scene.T_camera_true)
        assert dt <= 1.0e-3, f"{mode}: camera position error {dt * 1e3:.3f} mm"
        assert math.degrees(dr) <= 0.1, f"{mode}: camera rotation error {math.degrees(dr):.4f} deg"
        assert len(captured.views) >= 20
        cal = build_calibration(
            solution,
            captured,
            intr,
            scene.spec,
            camera=scene.camera.name,
            robot="sim-ur3",
            T_flange_tcp=scene.T_flange_tcp,
        )
        path = save_calibration(tmp_path / "rig.yaml", cal)
        back = load_calibration(path, expected_camera=scene.camera.name)
        assert np.array_equal(back.T_camera, cal.T_camera)
        # what the runtime computes from the file matches the twin camera's true pose in the world
        T_tcp = pose_to_matrix(scene.robot.read_state().tcp_pose)
        T_world_cam = scene.camera.camera.T_world_cam
        dt, dr = transform_error(back.T_base_cam(None if mode == "eye-to-hand" else T_tcp), T_world_cam)
        assert dt <= 1.0e-3 and math.degrees(dr) <= 0.1
        if mode == "eye-in-hand":  # stored in the flange frame, not the TCP frame
            assert not np.allclose(back.T_camera, solution.T_camera)
        # re-measure on fresh views: the chain reprojects the corners to within a pixel
        report = check_calibration(
            back,
            scene.robot,
            scene.camera,
            scene.kinematics,
            n_poses=5,
            collision_check=scene.collision_check,
        )
        assert report.view_rms_px.size >= 4
        assert float(np.median(report.view_rms_px)) < 1.0
    finally:
        scene.close()


def test_degenerate_pose_set_on_twin_fails_clearly() -> None:
    with pytest.raises(DegeneratePoseSetError, match="degenerate pose set"):
        _calibrate("eye-to-hand", seed=0, n_poses=12, spread=4.0)


def test_missing_intrinsics_and_board_out_of_view() -> None:
    scene = build_twin_scene("sim-ur3", "eye-to-hand", seed=0)
    try:
        config = CalibrateConfig(poses=PoseGenConfig(n_poses=10))
        blind = TwinCamera(scene.camera.camera, with_intrinsics=False)
        with pytest.raises(CalibrationError, match="intrinsics missing for camera 'front'"):
            collect_auto_views(
                scene.robot,
                blind,
                scene.kinematics,
                scene.spec,
                config,
                T_hand_moving=scene.T_hand_moving_nominal,
            )
        # turn the board away from the camera: not visible at the start pose
        q = scene.q_start.copy()
        q[0] += 2.8
        move_joints(scene.robot, q, speed_fraction=1.0)
        with pytest.raises(CalibrationError, match="board not visible at the start pose"):
            collect_auto_views(
                scene.robot,
                scene.camera,
                scene.kinematics,
                scene.spec,
                config,
                T_hand_moving=scene.T_hand_moving_nominal,
            )
    finally:
        scene.close()


@pytest.mark.slow  # 26 s: with the slow tests (keeps the default selection under 10 min)
def test_cli_calibrate_check_and_refusals(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "twin.yaml"
    assert (
        cli_main(
            [
                "calibrate",
                "--robot",
                "sim-ur3",
                "--camera",
                "front",
                "--poses",
                "14",
                "--out",
                str(out),
                "--json",
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert '"twin_truth_error_mm"' in text
    cal = load_calibration(out, expected_camera="front")
    assert cal.views["used"] >= 12 and cal.robot == "sim-ur3" and cal.rig == {"twin_seed": 0}
    before = out.read_bytes()
    # a degenerate run fails and leaves the file as it was
    assert (
        cli_main(
            [
                "calibrate",
                "--robot",
                "sim-ur3",
                "--camera",
                "front",
                "--poses",
                "12",
                "--spread",
                "4",
                "--out",
                str(out),
                "--force",
            ]
        )
        == 1
    )
    assert out.read_bytes() == before
    # an existing file is replaced only with --force (a usage error otherwise), the same camera's included
    assert cli_main(["calibrate", "--robot", "sim-ur3", "--camera", "front", "--out", str(out)]) == 2
    assert out.read_bytes() == before
    # another camera's file is not overwritten
    other = dataclasses.replace(cal, camera="side", id="side-x")
    side = save_calibration(tmp_path / "side.yaml", other)
    side_before = side.read_bytes()
    assert (
        cli_main(
            ["calibrate", "--robot", "sim-ur3", "--camera", "front", "--poses", "12", "--out", str(side)]
        )
        == 2
    )
    assert side.read_bytes() == side_before
    # the wrong camera name for the twin rig
    assert (
        cli_main(["calibrate", "--robot", "sim-ur3", "--camera", "wrist", "--out", str(tmp_path / "w.yaml")])
        == 1
    )
    assert not (tmp_path / "w.yaml").exists()
    capsys.readouterr()
    assert cli_main(["calibrate", "check", str(out), "--poses", "4", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["verdict"] == "pass" and doc["failures"] == [] and doc["rms_px_median"] < 1.0
    assert cli_main(["calibrate", "check", str(out), "--camera", "wrist"]) == 1
    # a calibration shifted by 5 cm fails, names what failed, and exits 1
    T = cal.T_camera.copy()
    T[:3, 3] += [0.05, 0.0, 0.0]
    shifted = save_calibration(tmp_path / "shifted.yaml", dataclasses.replace(cal, T_camera=T))
    capsys.readouterr()
    assert cli_main(["calibrate", "check", str(shifted), "--poses", "4", "--json"]) == 1
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["verdict"] == "fail" and doc["translation_mm_median"] > 20
    assert any(f.startswith("translation_mm median") for f in doc["failures"])
    assert cli_main(["calibrate", "check", str(shifted), "--poses", "4"]) == 1
    assert "verdict: FAIL: " in capsys.readouterr().out
    # a loose enough threshold passes it; a non-positive one is a usage error
    assert (
        cli_main(
            [
                "calibrate",
                "check",
                str(shifted),
                "--poses",
                "4",
                "--max-error-mm",
                "500",
                "--max-rms-px",
                "500",
                "--max-error-deg",
                "90",
            ]
        )
        == 0
    )
    assert cli_main(["calibrate", "check", str(shifted), "--max-error-mm", "0"]) == 2


def test_cli_board(tmp_path: Path) -> None:
    out = tmp_path / "b.png"
    spec = Path(__file__).resolve().parents[2] / "calibration" / "boards" / "charuco-7x5-30mm.toml"
    assert cli_main(["board", "--spec", str(spec), "--out", str(out), "--dpi", "200"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert cli_main(["board", "--out", str(out)]) == 2  # exists, no --force: a usage error
    assert cli_main(["board", "--out", str(tmp_path / "b.jpg")]) == 2


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["eye-to-hand", "eye-in-hand"])
@pytest.mark.parametrize(
    ("robot", "seed"), [("sim-ur3", 1), ("sim-ur3", 2), ("sim-ur3", 3), ("sim-ur3", 4), ("sim-panda", 0)]
)
def test_twin_calibration_accuracy_more_seeds(mode: Mode, robot: str, seed: int) -> None:
    scene, _captured, solution, _ = _calibrate(mode, seed=seed, robot=robot)
    try:
        dt, dr = transform_error(solution.T_camera, scene.T_camera_true)
        assert dt <= 1.0e-3 and math.degrees(dr) <= 0.1
    finally:
        scene.close()
