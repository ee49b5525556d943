"""``metadp-deploy bench e2e``: frame → first setpoint on the twin with the shipped checkpoint, per stage."""

from __future__ import annotations

import json

import pytest

from metadp_deploy import cli
from metadp_deploy.runtime.bench import E2E_STAGES


@pytest.mark.sim
@pytest.mark.slow
def test_bench_e2e_reports_every_stage_and_the_total(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["-q", "bench", "e2e", "--keyposes", "2", "--threads", "1", "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    res = json.loads(out[-1])
    for stage in (*E2E_STAGES, "total"):
        assert res[stage]["n"] == 2, stage
        assert res[stage]["p50"] > 0 and res[stage]["p99"] >= res[stage]["p50"], (stage, res[stage])
    # The total is measured end to end from the frame in hand: it holds preprocessing, policy, submit and
    # the first setpoint, and not the twin's render.
    inner = sum(res[s]["p50"] for s in ("preprocessing", "policy", "submit", "first_setpoint"))
    assert 0.5 * inner <= res["total"]["p50"] <= 2.0 * inner + 50.0, res
    assert res["torch_threads"] == 1 and res["cameras"] == ["front"]
    assert any(line.startswith("total") for line in out)


def test_bench_rejects_bad_arguments() -> None:
    assert cli.main(["-q", "bench", "e2e", "--threads", "-1"]) == 2
    assert cli.main(["-q", "bench", "e2e", "--keyposes", "0"]) == 2
