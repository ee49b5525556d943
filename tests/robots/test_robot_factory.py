"""The one robot factory, and the Panda path (calibrate, capture, the driver) against the franky stand-in."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from metadp_deploy import cli
from metadp_deploy.robots.base import RobotCommandError, RobotFaultError
from metadp_deploy.robots.factory import RobotConfig, connect_robot, make_robot
from metadp_deploy.robots.panda import FrankaPanda
from metadp_deploy.robots.ur import UR3


def test_configs_are_validated() -> None:
    with pytest.raises(ValueError, match="expected one of"):
        RobotConfig("ur5")
    with pytest.raises(ValueError, match=r"--host: the ur3 needs"):
        RobotConfig("ur3")
    with pytest.raises(ValueError, match=r"robot\.host, not robot\.ur3\.host"):
        RobotConfig("ur3", host="h", ur3={"host": "x"})
    with pytest.raises(ValueError, match=r"robot\.ur3: unknown setting\(s\) \['speed'\]"):
        make_robot(RobotConfig("ur3", host="10.0.0.1", ur3={"speed": 1}))
    with pytest.raises(ValueError, match=r"robot\.panda: control_rate_hz"):
        make_robot(RobotConfig("panda", host="10.0.0.1", panda={"control_rate_hz": 5000.0}))
    assert isinstance(make_robot(RobotConfig("ur3", host="10.0.0.1", ur3={"read_timeout_ms": 50})), UR3)
    assert isinstance(make_robot(RobotConfig("panda", host="10.0.0.1")), FrankaPanda)


def test_panda_driver_against_the_stand_in(franky_stand_in: Any) -> None:
    robot = connect_robot(RobotConfig("panda", host="127.0.0.2", panda={"control_rate_hz": 200.0}))
    try:
        state = robot.read_state()
        np.testing.assert_allclose(state.q, franky_stand_in.HOME)
        assert state.tcp_pose.shape == (7,) and not state.protective_stop
        target = state.q + 0.001
        robot.servo_joints(target)
        for _ in range(40):
            state = robot.wait_state()
        np.testing.assert_allclose(state.q, target, atol=1e-9)
        with pytest.raises(RobotCommandError, match="jumps"):
            robot.servo_joints(state.q + 0.5)
        robot.set_gripper(False, width=0.03)
        assert robot.wait_state().gripper.width == pytest.approx(0.03)
        robot._robot.reflex()  # type: ignore[attr-defined]
        assert robot.wait_state().protective_stop
        with pytest.raises(RobotFaultError, match="recover"):
            robot.servo_joints(state.q)
        robot.recover()
        assert not robot.wait_state().protective_stop
    finally:
        robot.disconnect()


def test_unreachable_panda(franky_stand_in: Any) -> None:
    with pytest.raises(ConnectionError, match="Connection to FCI refused"):
        connect_robot(RobotConfig("panda", host="10.9.9.9"))


def test_calibrate_panda_gets_past_robot_creation(
    franky_stand_in: Any, caplog: pytest.LogCaptureFixture, tmp_path: Path
) -> None:
    """``calibrate --robot panda`` connects the arm through the factory and the camera (the pyrealsense2
    stand-in, which sees no board); the run then stops with an error (the board is not in view, or the
    kinematic stand-in's state is late on a loaded machine) and writes nothing."""
    out = tmp_path / "panda.yaml"
    args = ["calibrate", "--robot", "panda", "--host", "127.0.0.2", "--camera", "front", "--out", str(out)]
    with caplog.at_level(logging.INFO):
        code = cli.main([*args, "--mount", "0", "0", "0.1", "3.1416", "0", "0"])
    assert code == 1
    assert "FrankaPanda(127.0.0.2): connected" in caplog.text  # the robot was created and connected
    assert "RealSense (first device) streaming 640x480@30" in caplog.text  # the camera was connected
    assert not out.exists()


def test_capture_panda_gets_past_robot_creation(
    franky_stand_in: Any,
    caplog: pytest.LogCaptureFixture,
    capsys: pytest.CaptureFixture[str],
    tmp_path: Path,
    make_calibration: Any,
) -> None:
    """``capture --robot panda`` connects the arm and the camera (the pyrealsense2 stand-in) and reaches the
    operator's first prompt (no terminal here: the run ends with an error before anything is recorded)."""
    from metadp_deploy.calibration.result import save_calibration

    cal_file = tmp_path / "front.yaml"
    save_calibration(cal_file, make_calibration(robot="panda", position=(1.0, 0.0, 0.8)))
    args = ["capture", "--robot", "panda", "--host", "127.0.0.2", "--task", "square-peg", "--episodes", "1"]
    with caplog.at_level(logging.INFO):
        code = cli.main([*args, "--calibration", str(cal_file), "--out", str(tmp_path / "demos")])
    assert code == 1
    assert "FrankaPanda(127.0.0.2): connected" in caplog.text
    assert "camera front: RealSense (first device) streaming 640x480@30 + aligned depth" in caplog.text
    assert "=== episode 0 of 'square-peg'" in capsys.readouterr().out
