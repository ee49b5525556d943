"""The deployment file (``run --config``): examples, every field class validated by name, flag overrides,
the twin-trained checkpoint refused on a real arm, and ``--config configs/twin-ur3.toml`` behaving as
``--robot sim-ur3``."""

from __future__ import annotations

import json
import logging
import shutil
import tomllib
from pathlib import Path
from typing import Any

import pytest

from metadp_deploy import cli
from metadp_deploy.commands import run as run_cmd
from metadp_deploy.config import ConfigError
from metadp_deploy.runtime.deployment import default_checkpoint
from metadp_deploy.runtime.deployment_file import (
    TwinCheckpointError,
    check_checkpoint_origin,
    checkpoint_data_source,
    deployment_from_dict,
    load_deployment,
)

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def _real() -> dict[str, Any]:
    return tomllib.loads((CONFIGS / "real-ur3-d435i.toml").read_text(encoding="utf-8"))


@pytest.mark.parametrize("name", ["twin-ur3", "real-ur3-d435i", "real-panda"])
def test_the_examples_load(name: str) -> None:
    cfg = load_deployment(CONFIGS / f"{name}.toml")
    assert cfg.robot.robot_config().kind == cfg.robot.kind


def test_every_field_of_the_real_ur3_example_reaches_the_run() -> None:
    cfg = load_deployment(CONFIGS / "real-ur3-d435i.toml")
    robot = cfg.robot.robot_config()
    assert robot.host == "192.168.1.10"
    assert robot.ur3 == {
        "read_timeout_ms": 50,
        "realtime_priority": 80,
        "servo_stream": "python",
        "gripper": True,
        "gripper_speed": 255,
        "gripper_force": 153,
    }
    driver = cfg.driver_config()
    assert driver is not None
    s = driver.safety
    assert s.workspace_lo == (-0.45, -0.45, 0.02) and s.workspace_hi == (0.45, 0.45, 0.5)
    assert s.joint_velocity_fraction == 0.5 and s.max_joint_acceleration == 8.0
    assert s.watchdog_timeout == 0.5 and s.watched_roles == ("controller", "policy")
    assert s.max_motion_duration == 15.0 and s.max_target_age == 0.5
    assert driver.stale_limit == 0.2 and driver.tracking_limit == 0.02
    assert s.limits.linear_velocity == pytest.approx(0.15 * 0.5)  # speed_scaling 0.5
    assert s.limits.linear_acceleration == pytest.approx(0.5 * 0.25)
    assert cfg.cameras[0].serial == "123456789012" and (cfg.cameras[0].width, cfg.cameras[0].height) == (
        640,
        480,
    )
    assert cfg.cameras[0].calibration == Path("calibration/front.yaml")
    assert cfg.policy.accept_twin_checkpoint is False and cfg.run.task == "peg-insertion"
    args = cli.build_parser().parse_args(["run", "--config", str(CONFIGS / "real-ur3-d435i.toml")])
    hw = run_cmd.hardware_config(args, run_cmd.apply_config(args))
    assert hw.robot == robot and hw.cameras[0].fps == 15 and hw.deployment.driver == driver
    assert hw.deployment.estop_senders == ("controller", "operator")
    assert hw.controller.instruction == "insert the peg into the hole"


# (table path, key, bad value, the field the error must name)
BAD = [
    (("robot",), "kind", "ur5", "robot.kind"),
    (("robot",), "host", "", "robot.host"),
    (("robot",), "version", "cb2", "robot.version"),
    (("robot",), "servo_rate_hz", 250.0, "robot.servo_rate_hz"),
    (("robot",), "realtime_priority", 120, "robot.realtime_priority"),
    (("robot",), "servo_stream", "rust", "robot.servo_stream"),
    (("robot",), "read_timeout_ms", 500, "robot.read_timeout_ms"),
    (("robot",), "speed_scaling", 1.5, "robot.speed_scaling"),
    (("robot",), "speed_scaling", "fast", "robot.speed_scaling"),
    (("robot", "gripper"), "force", 2.0, "robot.gripper.force"),
    (("robot", "gripper"), "enabled", "yes", "robot.gripper.enabled"),
    (("safety",), "workspace_lo", [0.0, 0.0], "safety.workspace_lo"),
    (("safety",), "workspace_hi", [-1.0, -1.0, -1.0], "workspace_lo/hi"),
    (("safety",), "joint_velocity_fraction", 1.5, "joint_velocity_fraction"),
    (("safety",), "watchdog_timeout", -1.0, "watchdog_timeout"),
    (("safety",), "stale_frame_limit", 0.0, "safety.stale_frame_limit"),
    (("safety",), "tracking_limit", -0.1, "safety.tracking_limit"),
    (("safety", "cartesian"), "linear_velocity", 0.0, "linear_velocity"),
    (("safety", "cartesian"), "angular_jerk", "x", "safety.cartesian.angular_jerk"),
    (("cameras", 0), "width", 1000, "cameras.width/height"),
    (("cameras", 0), "fps", 25, "cameras.fps"),
    (("cameras", 0), "serial", " ", "cameras.serial"),
    (("cameras", 0), "name", "front camera", "cameras.name"),
    (("policy",), "steps", -3, "policy.steps"),
    (("policy",), "samples", 65, "policy.samples"),
    (("policy",), "kind", "expert", "policy.kind"),
    (("policy",), "accept_twin_checkpoint", 1, "policy.accept_twin_checkpoint"),
    (("run",), "episodes", 0, "run.episodes"),
    (("run",), "max_keyposes", 40, "run.max_keyposes"),
    (("run",), "task", None, "run.task"),
]


@pytest.mark.parametrize(("path", "key", "value", "field"), BAD, ids=[f"{b[0][0]}.{b[1]}" for b in BAD])
def test_a_bad_value_names_its_field(path: tuple[Any, ...], key: str, value: Any, field: str) -> None:
    data = _real()
    table: Any = data
    for p in path:
        table = table[p]
    if value is None:
        del table[key]
    else:
        table[key] = value
    with pytest.raises(ConfigError, match=field.replace(".", r"\.").replace("/", "/")):
        deployment_from_dict(data)


def test_zenoh_table_is_validated() -> None:
    base = {"robot": {"kind": "sim-ur3"}}
    with pytest.raises(ConfigError, match=r"zenoh.acl"):
        deployment_from_dict({**base, "zenoh": {"connect": ["tcp/10.0.0.2:7447"], "acl": True}})
    with pytest.raises(ConfigError, match=r"zenoh.connect"):
        deployment_from_dict({**base, "zenoh": {"mode": "client"}})
    with pytest.raises(ConfigError, match=r"zenoh.connect/listen"):
        deployment_from_dict({**base, "zenoh": {"connect": ["10.0.0.2:7447"]}})
    with pytest.raises(ConfigError, match=r"zenoh.user/password_file"):
        deployment_from_dict({**base, "zenoh": {"connect": ["tcp/h:1"], "user": "driver"}})


def test_unknown_keys_and_tables_and_bad_toml_are_named(tmp_path: Path) -> None:
    data = _real()
    data["robot"]["speed"] = 1.0
    with pytest.raises(ConfigError, match=r"robot: unknown key\(s\) \['speed'\]"):
        deployment_from_dict(data)
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['cams'\]"):
        deployment_from_dict({"cams": []})
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot\nkind = 1\n")
    assert cli.main(["-q", "run", "--config", str(bad)]) == 1
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_deployment(bad)
    with pytest.raises(ConfigError, match="cameras: the twin"):
        deployment_from_dict({"cameras": _real()["cameras"]})


def test_flags_override_the_file(tmp_path: Path) -> None:
    parser = cli.build_parser()
    file = str(CONFIGS / "real-ur3-d435i.toml")
    args = parser.parse_args(
        ["run", "--config", file, "--episodes", "3", "--host", "10.0.0.9", "--denoise-steps", "5"]
    )
    merged = run_cmd.apply_config(args)
    assert merged.run.episodes == 3 and args.episodes == 3
    assert merged.robot.host == "10.0.0.9" and args.host == "10.0.0.9"
    assert merged.policy.steps == 5 and merged.run.seed == 0  # a flag left at its default keeps the file's
    args = parser.parse_args(["run", "--config", file, "--max-keyposes", "40"])
    with pytest.raises(ConfigError, match=r"with --max-keyposes: .*run.max_keyposes: expected 1..25, got 40"):
        run_cmd.apply_config(args)
    with_zenoh = Path(file).read_text() + '\n[zenoh]\nconnect = ["tcp/10.0.0.2:7447"]\n'
    zfile = tmp_path / "z.toml"
    zfile.write_text(with_zenoh)
    with pytest.raises(
        ConfigError, match="zenoh: `run` keeps every node in this process on private sessions"
    ):
        run_cmd.apply_config(parser.parse_args(["run", "--config", str(zfile)]))
    args = parser.parse_args(["run", "--config", file, "--camera", "side=1"])
    with pytest.raises(ConfigError, match="--camera/--calibration"):
        run_cmd.apply_config(args)


def test_a_real_run_refuses_a_twin_trained_checkpoint(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    assert checkpoint_data_source(default_checkpoint()) == "twin"  # the packaged default
    with pytest.raises(TwinCheckpointError, match=r"policy.accept_twin_checkpoint"):
        check_checkpoint_origin(None, accept_twin=False)
    check_checkpoint_origin(None, accept_twin=True)
    # a checkpoint whose config.json does not record its data is refused too
    copy = tmp_path / "ckpt"
    shutil.copytree(default_checkpoint(), copy)
    cfg = json.loads((copy / "config.json").read_text())
    cfg.pop("data_source", None)
    (copy / "config.json").write_text(json.dumps(cfg))
    assert checkpoint_data_source(copy) == "unknown"
    with pytest.raises(TwinCheckpointError, match="unknown"):
        check_checkpoint_origin(copy, accept_twin=False)
    (copy / "config.json").write_text(json.dumps({**cfg, "data_source": "real"}))
    check_checkpoint_origin(copy, accept_twin=False)
    # through the command: refused before any robot or camera is touched
    data = (CONFIGS / "real-ur3-d435i.toml").read_text().replace('"runs/ur3-real/latest"', f'"{copy}"')
    real = tmp_path / "real.toml"
    real.write_text(data)
    (copy / "config.json").write_text(json.dumps({**cfg, "data_source": "twin"}))
    with caplog.at_level(logging.ERROR):
        assert cli.main(["-q", "run", "--config", str(real)]) == 1
    assert "was trained on twin data" in caplog.text


def test_the_ur3_version_is_checked_against_the_controller() -> None:
    from metadp_deploy.robots.factory import RobotConfig, connect_robot
    from metadp_deploy.sim.ur_emulator.emulator import EmulatorConfig, EmulatorPorts, UREmulator

    emulator = UREmulator(EmulatorConfig(ports=EmulatorPorts.free()))
    emulator.start()
    try:
        p = emulator.ports
        ports = {
            "realtime_port": p.realtime,
            "primary_port": p.primary,
            "secondary_port": p.secondary,
            "dashboard_port": p.dashboard,
            "gripper_port": p.robotiq,
        }
        data = _real()
        data["robot"]["host"] = "127.0.0.1"
        robot = connect_robot(RobotConfig("ur3", host="127.0.0.1", ur3=ports))
        try:
            rate = robot.control_rate_hz  # type: ignore[attr-defined]
            other = "cb3" if rate == 500.0 else "e-series"
            data["robot"]["version"] = other
            with pytest.raises(ValueError, match=r"robot.version: configured"):
                deployment_from_dict(data).robot.check_connected(robot)
            data["robot"]["version"] = "auto"
            deployment_from_dict(data).robot.check_connected(robot)
        finally:
            robot.disconnect()
    finally:
        emulator.close()


@pytest.mark.sim
def test_run_with_the_twin_example_is_run_robot_sim_ur3(capsys: pytest.CaptureFixture[str]) -> None:
    common = ["--policy", "expert", "--backend", "direct", "--episodes", "1", "--json"]
    assert cli.main(["-q", "run", "--robot", "sim-ur3", *common]) == 0
    plain = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert cli.main(["-q", "run", "--config", str(CONFIGS / "twin-ur3.toml"), *common]) == 0
    from_file = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("success_rate", "outcomes", "completed"):
        assert from_file[key] == plain[key]
    assert [(e["seed"], e["outcome"], e["steps"]) for e in from_file["episodes"]] == [
        (e["seed"], e["outcome"], e["steps"]) for e in plain["episodes"]
    ]
