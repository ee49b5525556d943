"""The run/eval/node commands end to end (in-process CLI), short and seeded."""

from __future__ import annotations

import json

import pytest

from metadp_deploy import cli
from metadp_deploy.commands import node as node_cmd


@pytest.mark.sim
def test_run_json_summary(capsys: pytest.CaptureFixture[str]) -> None:
    code = cli.main(
        [
            "-q",
            "run",
            "--robot",
            "sim-ur3",
            "--backend",
            "direct",
            "--policy",
            "expert",
            "--episodes",
            "2",
            "--json",
        ]
    )
    assert code == 0
    out = capsys.readouterr().out.strip().splitlines()
    summary = json.loads(out[-1])
    assert summary["success_rate"] == 1.0
    assert [e["seed"] for e in summary["episodes"]] == [0, 1]
    for e in summary["episodes"]:
        assert e["success"] is True
        assert 1 <= e["steps"] <= 25
        assert set(e["latencies"]) >= {"policy_time", "plan_time", "motion_time", "frame_age"}
    assert any(line.startswith("summary: 2/2") for line in out)


def test_run_rejects_bad_arguments() -> None:
    assert cli.main(["-q", "run", "--episodes", "0"]) == 1
    assert cli.main(["-q", "run", "--max-keyposes", "30"]) == 1


def test_node_session_config_from_arguments(tmp_path: pytest.TempPathFactory) -> None:
    parser = cli.build_parser()
    pw = tmp_path / "pw"  # type: ignore[operator]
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
        parser.parse_args(["node", "router", "--listen", "tcp/127.0.0.1:7447", "--acl"])
    )
    assert router.mode == "router"
    assert router.access_control is not None and router.access_control["enabled"] is True
    with pytest.raises(ValueError, match="--connect"):
        node_cmd.session_config(parser.parse_args(["node", "camera"]))
