"""eval's artefacts: eval_info.json (resumable), the failure report and its pictures, rollout GIFs."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from metadp_deploy import cli
from metadp_deploy.runtime import evaluation as ev
from metadp_deploy.runtime.episode import EpisodeResult, StepLog


def _record(seed: int, outcome: str, cause: str, dx: float, phase: str = "release") -> dict[str, Any]:
    return {
        "task": "peg-insertion",
        "run": 0,
        "seed": seed,
        "outcome": outcome,
        "success": outcome == "success",
        "cause": cause,
        "phase": phase,
        "detail": f"{dx:.1f} mm off",
        "reason": "" if outcome == "success" else f"{cause} after 25 keyposes",
        "measures": {
            "dx_mm": dx,
            "dy_mm": -dx / 2,
            "axis_offset_mm": abs(dx),
            "bottom_mm": 40.0,
            "entry_mm": 40.0,
            "clearance_mm": 2.5,
            "tilt_deg": 1.0,
            "in_hand_offset_mm": None,
        },
        "keyposes": 5 if outcome == "success" else 25,
        "labels": [],
        "duration": 1.0,
        "latencies": {},
        "expert_error_mm": {"grasp": [3.0 + seed % 3], "release": [10.0]},
    }


def test_cause_table_report_files_and_pictures(tmp_path: Path) -> None:
    eps = [
        _record(1, "success", "success", 0.5, phase=""),
        _record(2, "failure", "off the axis", 6.0),
        _record(3, "failure", "off the axis", -8.0),
        _record(4, "fault:tracking", "hold or refusal", 30.0, phase=""),
    ]
    rows = {r["cause"]: r for r in ev.cause_table(eps)}
    assert list(rows) == ["success", "off the axis", "hold or refusal"]
    assert rows["off the axis"]["count"] == 2 and rows["off the axis"]["axis_offset_mm"] == 7.0
    assert rows["off the axis"]["seeds"] == [2, 3]
    assert rows["hold or refusal"]["outcomes"] == ["fault:tracking"]
    ev.write_report(tmp_path, eps, title="t")
    body = json.loads((tmp_path / "report.json").read_text())
    assert body["episodes"] == 4 and body["successes"] == 1
    assert body["phase_error_mm"]["release"]["median"] == 10.0
    assert [e["cause"] for e in body["per_episode"]] == [e["cause"] for e in eps]
    md = (tmp_path / "report.md").read_text()
    assert "| off the axis | 2 | 50 % | release | – | failure | 7.0 | 0.0 | 1.0 | – | 25 |" in md
    assert "seed 4 (run 0): hold or refusal" in md
    for name in ("release_scatter.png", "phase_errors.png"):
        with Image.open(tmp_path / name) as im:
            assert im.format == "PNG" and im.width > 400
    assert not list(tmp_path.glob(".*tmp*")), "temporary files left behind"


def test_eval_info_resumes_only_with_the_same_settings(tmp_path: Path) -> None:
    path = tmp_path / "eval_info.json"
    settings = {"robot": "sim-ur3", "policy": "expert", "backend": "direct", "steps": 0, "seed": 1000}
    info = ev.EvalInfo(path, settings)
    info.add(_record(1000, "success", "success", 0.1))
    info.add(_record(1001, "failure", "dropped", 40.0))
    again = ev.EvalInfo(path, settings)
    assert again.done("peg-insertion", 0) == {1000, 1001} and again.done("peg-insertion", 1) == set()
    saved = json.loads(path.read_text())
    assert saved["summary"]["peg-insertion"]["outcomes"] == {"success": 1, "failure": 1}
    with pytest.raises(ValueError, match=r"settings\.policy.*'expert'.*'metadp'"):
        ev.EvalInfo(path, {**settings, "policy": "metadp"})
    # a file written before the approach setting existed ran without approach rules
    assert ev.EvalInfo(path, {**settings, "approach": False}).done("peg-insertion", 0) == {1000, 1001}
    with pytest.raises(ValueError, match=r"settings\.approach.*False.*True"):
        ev.EvalInfo(path, {**settings, "approach": True})
    # ... and with one sample per keypose (before the consensus of samples)
    assert ev.EvalInfo(path, {**settings, "samples": 1}).done("peg-insertion", 0) == {1000, 1001}
    with pytest.raises(ValueError, match=r"settings\.samples.*1.*16"):
        ev.EvalInfo(path, {**settings, "samples": 16})
    path.write_text("{not json")
    with pytest.raises(ValueError, match=r"not a readable eval_info\.json"):
        ev.EvalInfo(path, settings)


def test_gif_has_one_frame_per_keypose(tmp_path: Path) -> None:
    frames = [np.full((60, 80, 3), 40 * i, np.uint8) for i in range(4)]
    ev.write_gif(tmp_path / "a.gif", frames, caption="seed 3 failure")
    with Image.open(tmp_path / "a.gif") as im:
        assert im.n_frames == 4 and im.width == 320
    with pytest.raises(ValueError, match="no frames"):
        ev.write_gif(tmp_path / "b.gif", [])


def test_episode_cause_and_reason() -> None:
    diag = {"cause": "off the axis", "phase": "release", "detail": "peg 6.0 mm off", "measures": {}}
    res = EpisodeResult(seed=1, success=False, steps=25, logs=[], outcome="failure", diagnosis=diag)
    assert res.cause == "off the axis"
    assert res.reason == "off the axis after 25 keyposes (peg 6.0 mm off)"
    fault = EpisodeResult(
        seed=2, success=False, steps=3, logs=[], outcome="fault:ik", error="step 2: arm holding"
    )
    assert fault.cause == "hold or refusal" and fault.reason == "fault:ik: step 2: arm holding"
    plain = EpisodeResult(seed=3, success=False, steps=25, logs=[], outcome="failure")
    assert plain.cause == "ran out of keyposes"
    log = StepLog(step=0, meta_label="grasp", status="arrived", truth={"held": 0.0, "x": math.nan})
    row = EpisodeResult(seed=4, success=False, steps=1, logs=[log], outcome="failure").to_dict()
    assert row["log"][0]["truth"] == {"held": 0.0, "x": None}


@pytest.mark.sim
def test_eval_out_writes_artefacts_and_resumes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ev"
    argv = ["-q", "eval", "--policy", "expert", "--runs", "1", "--out", str(out), "--videos", "all"]
    assert cli.main([*argv, "--episodes", "1"]) == 0
    first = json.loads((out / "eval_info.json").read_text())
    assert [e["seed"] for e in first["episodes"]] == [1000]
    ep = first["episodes"][0]
    assert ep["outcome"] == "success" and ep["cause"] == "success" and 1 <= ep["keyposes"] <= 25
    assert ep["measures"]["axis_offset_mm"] < 4.0
    assert set(ep["latencies"]) >= {"policy_time", "plan_time", "motion_time"}
    with Image.open(out / ep["video"]) as im:
        assert im.n_frames == ep["keyposes"] + 1  # the start and one frame per keypose
    capsys.readouterr()
    assert cli.main([*argv, "--episodes", "2", "--json"]) == 0  # resumes: runs only seed 1001
    second = json.loads((out / "eval_info.json").read_text())
    assert [e["seed"] for e in second["episodes"]] == [1000, 1001]
    assert second["episodes"][0] == first["episodes"][0]
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["tasks"]["peg-insertion"]["runs"] == [1.0]
    assert summary["causes"][0]["cause"] == "success" and summary["causes"][0]["count"] == 2
    assert {p.name for p in out.iterdir()} >= {
        "eval_info.json",
        "report.json",
        "report.md",
        "release_scatter.png",
        "phase_errors.png",
        "videos",
    }
    # other settings into the same folder: refused, the file is kept
    assert cli.main(["-q", "eval", "--policy", "metadp", "--episodes", "1", "--out", str(out)]) == 1
    assert json.loads((out / "eval_info.json").read_text())["episodes"] == second["episodes"]
