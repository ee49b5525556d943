"""``runtime/deployment.py``: the one place that wires the nodes, and the typed configs the commands build."""

from __future__ import annotations

import argparse
import logging
import re
import time
from pathlib import Path
from typing import Any

import pytest

from metadp_deploy import cli
from metadp_deploy.commands import node as node_cmd
from metadp_deploy.commands import run as run_cmd
from metadp_deploy.runtime.deployment import (
    DeploymentConfig,
    NodeDevices,
    build_nodes,
    check_steps,
    load_policy_predictor,
)
from metadp_deploy.runtime.episode import EpisodeConfig
from metadp_deploy.runtime.hardware import ControllerRunConfig

PACKAGE = Path(__file__).resolve().parents[2] / "python" / "metadp_deploy"


def _parser() -> argparse.ArgumentParser:
    return cli.build_parser()


def test_no_node_or_driver_core_is_constructed_outside_the_deployment_module() -> None:
    pattern = re.compile(r"\b(DriverNode|CameraNode|PolicyNode|ControllerNode|DriverCore)\(")
    offenders = []
    for path in PACKAGE.rglob("*.py"):
        rel = path.relative_to(PACKAGE).as_posix()
        if rel in ("runtime/deployment.py", "runtime/nodes.py", "runtime/driver.py"):
            continue
        for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if pattern.search(line) and not line.lstrip().startswith(("class ", "#")):
                offenders.append(f"{rel}:{i}: {line.strip()}")
    assert offenders == []


def test_deployment_config_names_the_bad_field() -> None:
    with pytest.raises(ValueError, match="roles"):
        DeploymentConfig(roles=("driver", "gripper"))
    with pytest.raises(ValueError, match="roles"):
        DeploymentConfig(roles=("driver", "driver"))
    with pytest.raises(ValueError, match="namespace"):
        DeploymentConfig(namespace="metadp/**")
    with pytest.raises(ValueError, match="camera_rate"):
        DeploymentConfig(camera_rate=0.0)
    with pytest.raises(ValueError, match="heartbeat_period"):
        DeploymentConfig(heartbeat_period=5.0)


def test_build_nodes_refuses_a_role_without_its_device_and_a_device_without_its_role(
    front_camera: Any,
) -> None:
    with pytest.raises(ValueError, match="the driver node needs a robot"):
        build_nodes(DeploymentConfig(roles=("driver",)), NodeDevices())
    with pytest.raises(ValueError, match="the policy node needs a predictor"):
        build_nodes(DeploymentConfig(roles=("policy",)), NodeDevices())
    with pytest.raises(ValueError, match="camera is not run here"):
        build_nodes(DeploymentConfig(roles=("controller",)), NodeDevices(sources=[front_camera]))


def test_build_nodes_starts_one_role_on_a_private_loopback_session(front_camera: Any) -> None:
    nodes = build_nodes(
        DeploymentConfig(roles=("camera",), camera_rate=5.0), NodeDevices(sources=[front_camera])
    )
    try:
        assert nodes.camera is not None and nodes.driver is None and nodes.controller is None
        assert [n.role for n in nodes.nodes()] == ["camera"]
        deadline = time.monotonic() + 10.0
        while nodes.camera.frames_sent < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert nodes.camera.frames_sent >= 2 and nodes.camera.capture_errors == 0
    finally:
        nodes.close()


def test_steps_are_checked_against_the_checkpoint() -> None:
    check_steps(0, 100)
    check_steps(100, 100)
    for bad in (-1, 101):
        with pytest.raises(ValueError, match="--denoise-steps"):
            check_steps(bad, 100)
    with pytest.raises(ValueError, match=r"--denoise-steps: expected 0 .* or 1..100"):
        load_policy_predictor(None, "cpu", 5000)


def _hardware(*extra: str) -> argparse.Namespace:
    base = [
        "run",
        "--robot",
        "ur3",
        "--host",
        "127.0.0.1",
        "--camera",
        "front=1",
        "--calibration",
        "cal.yaml",
    ]
    return _parser().parse_args([*base, "--task", "peg-insertion", "--instruction", "insert the peg", *extra])


def test_hardware_run_honours_steps_seed_and_episodes() -> None:
    cfg = run_cmd.hardware_config(_hardware("--denoise-steps", "7", "--seed", "3", "--episodes", "2"))
    assert cfg.controller.episode.steps == 7
    assert cfg.controller.seed == 3 and cfg.controller.episodes == 2
    assert cfg.robot.kind == "ur3" and cfg.robot.host == "127.0.0.1"
    cam = cfg.cameras[0]
    assert (cam.name, cam.serial, cam.calibration, cam.width, cam.height) == (
        "front",
        "1",
        Path("cal.yaml"),
        None,  # the calibration's resolution
        None,
    )


@pytest.mark.parametrize(
    ("extra", "flag"),
    [
        (("--policy", "expert"), "--policy expert"),
        (("--realtime",), "--realtime"),
        (("--backend", "direct"), "--backend"),
        (("--gui",), "--gui"),
        (("--auto-unlock",), "--auto-unlock"),
        (("--inject-faults",), "--inject-faults"),
    ],
)
def test_hardware_run_refuses_twin_only_options(extra: tuple[str, ...], flag: str) -> None:
    with pytest.raises(ValueError, match=re.escape(flag)):
        run_cmd.hardware_config(_hardware(*extra))


def test_hardware_run_needs_task_instruction_cameras_and_calibration() -> None:
    parser = _parser()
    with pytest.raises(ValueError, match="--task and --instruction"):
        run_cmd.hardware_config(
            parser.parse_args(
                ["run", "--robot", "ur3", "--host", "h", "--camera", "a=1", "--calibration", "c"]
            )
        )
    with pytest.raises(ValueError, match="--camera"):
        run_cmd.hardware_config(
            parser.parse_args(["run", "--robot", "ur3", "--host", "h", "--task", "t", "--instruction", "i"])
        )
    with pytest.raises(ValueError, match="--max-keyposes"):
        ControllerRunConfig(task="t", instruction="i", episode=EpisodeConfig(max_keyposes=0))


def test_run_refuses_bad_steps_and_real_robot_options_on_the_twin() -> None:
    # option problems are usage errors (exit 2), found before anything loads
    assert cli.main(["-q", "run", "--denoise-steps", "-1"]) == 2
    assert cli.main(["-q", "run", "--robot", "sim-ur3", "--host", "10.0.0.2"]) == 2
    assert cli.main(["-q", "run", "--robot", "sim-ur3", "--camera", "front=1"]) == 2
    assert cli.main(["-q", "run", "--robot", "sim-ur3", "--policy", "expert", "--denoise-steps", "5"]) == 2


def test_node_refuses_options_of_another_role() -> None:
    parser = _parser()
    args = parser.parse_args(["node", "camera", "--connect", "tcp/127.0.0.1:7447", "--checkpoint", "ckpt"])
    with pytest.raises(
        ValueError, match="--checkpoint: an option of the policy node, not of the camera node"
    ):
        node_cmd.check_role_options(args)
    args = parser.parse_args(["node", "driver", "--connect", "tcp/127.0.0.1:7447", "--episodes", "3"])
    with pytest.raises(ValueError, match="--episodes"):
        node_cmd.check_role_options(args)
    node_cmd.check_role_options(parser.parse_args(["node", "policy", "--checkpoint", "c", "--device", "cpu"]))
    node_cmd.check_role_options(parser.parse_args(["node", "policy", "--robot", "sim-panda"]))


def test_each_robot_gets_its_packaged_checkpoint(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    from metadp_deploy.runtime import deployment

    assets = tmp_path / "assets"
    (assets / "default_checkpoint").mkdir(parents=True)
    monkeypatch.setattr(deployment, "_assets", lambda: assets)
    for robot in ("ur3", "sim-ur3"):
        assert deployment.default_checkpoint(robot) == assets / "default_checkpoint"
    # no Panda checkpoint installed: the UR3's, and a warning that it only exercises the pipeline
    with caplog.at_level(logging.WARNING, logger="metadp_deploy.runtime.deployment"):
        assert deployment.default_checkpoint("sim-panda") == assets / "default_checkpoint"
    assert "no Panda checkpoint is packaged" in caplog.text
    assert deployment.packaged_checkpoints() == [assets / "default_checkpoint"]
    (assets / "panda_checkpoint").mkdir()
    caplog.clear()
    for robot in ("panda", "sim-panda"):
        assert deployment.default_checkpoint(robot) == assets / "panda_checkpoint"
    assert "no Panda" not in caplog.text
    assert len(deployment.packaged_checkpoints()) == 2
    with pytest.raises(ValueError, match="sim-ur5"):
        deployment.default_checkpoint("sim-ur5")
    (assets / "default_checkpoint").rmdir()
    with pytest.raises(FileNotFoundError, match="--checkpoint"):
        deployment.default_checkpoint("ur3")
