"""The main job reproduces: the same seed gives the same episode on the lock-step twin behind the UR emulator.

``metadp-deploy run --robot sim-ur3`` (twin + UR controller emulator + the project's UR client + the four
Zenoh nodes) runs each seed twice; the step logs (keyposes, statuses, arrival errors, expert distances) and
the outcomes must be identical, bit for bit. Timings (latencies, durations) and the number of control cycles
spent while the arm is idle (paced by the wall clock, the twin frozen) are allowed to differ.
"""

from __future__ import annotations

import json
import math
from typing import Any

import pytest

from metadp_deploy.runtime.embedded import TwinRunConfig, run_twin_report
from metadp_deploy.runtime.episode import StepLog

pytestmark = pytest.mark.sim


def _nan_safe(v: float) -> float | str:
    return "nan" if math.isnan(v) else v


def _step_key(s: StepLog) -> tuple[Any, ...]:
    """What must be equal: everything in a step log except its timings."""
    return (
        s.step,
        s.meta_label,
        s.status,
        s.reason,
        tuple(s.target),
        s.gripper_open,
        s.position_error,
        s.orientation_error,
        _nan_safe(s.expert_position_error),
        _nan_safe(s.expert_orientation_error),
    )


def _episode(policy: str, seed: int = 1000) -> tuple[list[tuple[Any, ...]], str, dict[str, Any]]:
    steps: list[StepLog] = []
    report = run_twin_report(TwinRunConfig(robot="sim-ur3", policy=policy, seed=seed), on_step=steps.append)  # type: ignore[arg-type]
    assert not report.stopped, report.stopped
    assert len(report.episodes) == 1
    return [_step_key(s) for s in steps], report.episodes[0].outcome, report.emulator


def _check_same(policy: str) -> None:
    a, out_a, em_a = _episode(policy)
    b, out_b, em_b = _episode(policy)
    # cycles the clock had to run without the host while the arm moved would break the lock-step: name them
    timeouts = (em_a["lockstep_timeouts"], em_b["lockstep_timeouts"])
    assert out_a == out_b, (out_a, out_b, timeouts)
    assert len(a) == len(b), (len(a), len(b), timeouts)
    for x, y in zip(a, b, strict=True):
        assert x == y, f"step {x[0]} differs (lock-step timeouts {timeouts}):\n{x}\n{y}"
    assert len(a) >= 1


@pytest.mark.slow  # 16 s: with the slow tests (keeps the default selection under 10 min)
def test_expert_episode_is_bit_identical_on_the_same_seed() -> None:
    _check_same("expert")


@pytest.mark.slow
def test_checkpoint_episode_is_bit_identical_on_the_same_seed() -> None:
    _check_same("metadp")


@pytest.mark.slow
def test_cli_run_summaries_match_on_the_same_seed(capsys: pytest.CaptureFixture[str]) -> None:
    """The same through the command line: ``run --policy expert --json`` twice (seed 1000, the default)."""
    from metadp_deploy import cli

    def once() -> dict[str, Any]:
        assert cli.main(["run", "--robot", "sim-ur3", "--policy", "expert", "--json"]) == 0
        summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        for ep in summary["episodes"]:
            ep.pop("latencies")
            ep.pop("duration")
        summary.get("emulator", {}).pop("max_implied_joint_speed", None)
        summary.get("emulator", {}).pop("max_implied_speed_ratio", None)
        return summary

    first, second = once(), once()
    assert first["episodes"][0]["seed"] == 1000
    assert first == second
