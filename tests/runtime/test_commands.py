"""The run/eval/node commands end to end (in-process CLI), short and seeded."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from metadp_deploy import cli
from metadp_deploy.commands import node as node_cmd


@pytest.mark.sim
def test_run_json_summary_and_recording(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    rrd = tmp_path / "run.rrd"
    argv = ["-q", "run", "--robot", "sim-ur3", "--backend", "direct", "--policy", "expert"]
    code = cli.main([*argv, "--episodes", "2", "--record", str(rrd), "--json"])
    assert code == 0
    assert rrd.stat().st_size > 50_000  # images, point clouds, targets, plans, TCP track
    assert not list(tmp_path.glob(".run.rrd*")), "temporary recording file left behind"
    out = capsys.readouterr().out.strip().splitlines()
    summary = json.loads(out[-1])
    assert summary["success_rate"] == 1.0, summary
    assert [e["seed"] for e in summary["episodes"]] == [1000, 1001]  # run's default seed (docs/cli.md)
    for e in summary["episodes"]:
        assert e["success"] is True
        assert 1 <= e["steps"] <= 25
        assert set(e["latencies"]) >= {"policy_time", "plan_time", "motion_time", "frame_age"}
        assert e["expert_error_mm"]["grasp"] < 1.0  # the expert against itself
    assert any(line.startswith("summary: 2/2") for line in out)
    assert any("median keypose distance from the expert's" in line for line in out)


@pytest.mark.sim
@pytest.mark.slow  # 3 runs of episodes; eval's artefacts and resume stay in the default selection
def test_eval_reports_runs_median_and_the_distance_from_the_expert(
    capsys: pytest.CaptureFixture[str],
) -> None:
    argv = ["-q", "eval", "--robot", "sim-ur3", "--policy", "expert", "--episodes", "1", "--runs", "2"]
    assert cli.main([*argv, "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    row = json.loads(out[-1])["tasks"]["peg-insertion"]
    assert row["runs"] == [1.0, 1.0] and row["median"] == 1.0 and row["episodes"] == 1
    table = row["expert_error_mm"]
    assert set(table) == {"pre-grasp", "grasp", "raise", "pre-release", "release"}
    assert all(v["median"] < 1.0 and v["count"] == 2 for v in table.values()), table
    assert any("predicted keypose vs the expert's" in line for line in out)
    assert cli.main(["-q", "eval", "--runs", "0"]) == 2  # a usage error (docs/cli.md)


def test_run_rejects_bad_arguments() -> None:
    # usage errors exit 2 (docs/cli.md)
    assert cli.main(["-q", "run", "--episodes", "0"]) == 2
    assert cli.main(["-q", "run", "--max-keyposes", "30"]) == 2
    assert cli.main(["-q", "run", "--samples", "65"]) == 2
    assert cli.main(["-q", "run", "--policy", "expert", "--samples", "3"]) == 2
    assert cli.main(["-q", "eval", "--samples", "-1"]) == 2
    assert cli.main(["-q", "bench", "e2e", "--samples", "100"]) == 2
    # auto-unlock and fault injection are for the twin only: refused with an error for a real arm
    assert cli.main(["-q", "run", "--robot", "ur3", "--host", "127.0.0.1", "--auto-unlock"]) == 2
    assert cli.main(["-q", "run", "--robot", "panda", "--host", "127.0.0.1", "--inject-faults"]) == 2


@pytest.mark.parametrize(
    ("argv", "why"),
    [
        (["--robot", "sim-panda", "--realtime"], "sim-panda has none"),
        (["--robot", "panda", "--host", "127.0.0.1"], "a panda has none"),
        (["--backend", "direct", "--realtime"], "direct backend"),
        ([], "needs --realtime"),
    ],
)
def test_run_refuses_the_native_servo_stream_where_it_cannot_run(
    argv: list[str], why: str, caplog: pytest.LogCaptureFixture
) -> None:
    """``--servo-stream native`` is the UR client's: refused (exit 2, the reason named) for a Panda, the
    direct backend and the lock-step emulator clock, before anything is loaded."""
    assert cli.main(["run", "--servo-stream", "native", *argv]) == 2
    assert why in caplog.text, caplog.text


def test_servo_stream_reaches_the_ur3_and_the_twin_run(tmp_path: Path) -> None:
    """The flag and the deployment file's robot.servo_stream reach the UR3 client's settings."""
    from metadp_deploy.commands import run as run_cmd

    real = ["run", "--robot", "ur3", "--host", "10.0.0.2", "--camera", "front=1", "--calibration", "c.yaml"]
    real += ["--task", "peg-insertion", "--instruction", "insert the peg into the hole"]
    args = cli.build_parser().parse_args([*real, "--servo-stream", "native"])
    assert run_cmd.hardware_config(args).robot.ur3 == {"servo_stream": "native"}
    cfg = tmp_path / "twin.toml"
    cfg.write_text('[robot]\nkind = "sim-ur3"\nservo_stream = "native"\n')
    args = cli.build_parser().parse_args(["run", "--config", str(cfg)])
    run_cmd.apply_config(args)
    assert args.servo_stream == "native" and run_cmd.servo_stream_problem(args) is not None
    args.realtime = True
    assert run_cmd.servo_stream_problem(args) is None


def test_node_session_config_from_arguments(tmp_path: Path) -> None:
    parser = cli.build_parser()
    pw = tmp_path / "pw"
    pw.write_text("s3cret\n")
    args = parser.parse_args(
        [
            "node",
            "policy",
            "--connect",
            "tls/10.0.0.2:7447",
            "--tls-ca",
            "ca.pem",
            "--user",
            "policy",
            "--password-file",
            str(pw),
        ]
    )
    cfg = node_cmd.session_config(args)
    assert cfg.mode == "client"
    assert cfg.password == "s3cret"
    assert cfg.to_json5()["transport/link/tls/root_ca_certificate"] == "ca.pem"
    router = node_cmd.session_config(
        parser.parse_args(
            ["node", "router", "--listen", "tcp/127.0.0.1:7447", "--acl", "--credentials", "users.txt"]
        )
    )
    assert router.mode == "router"
    assert router.access_control is not None and router.access_control["enabled"] is True
    with pytest.raises(ValueError, match="--connect"):
        node_cmd.session_config(parser.parse_args(["node", "camera"]))
