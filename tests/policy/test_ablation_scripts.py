"""``scripts/ablation/``: the ablation's table and JSON (``table.py``) and the fusion check's windows."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import ModuleType

import pytest

SCRIPTS = Path(__file__).resolve().parents[2] / "scripts" / "ablation"


def _script(name: str) -> ModuleType:
    """Load ``scripts/ablation/<name>`` as a module."""
    path = SCRIPTS / name
    spec = importlib.util.spec_from_file_location(path.stem, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _variant(work: Path, name: str, runs: list[float]) -> None:
    run = work / name / "run"
    run.mkdir(parents=True)
    lines = ["step,split,loss,steps_per_s,pos_err_mm,rot_err_deg,open_acc"]
    lines += [f"{s},train,1.0,2.0,,," for s in (100, 200)]
    lines += [f"{s},val,1.0,,{e},1.0,1.0" for s, e in ((100, 30.0), (200, 10.0))]
    (run / "metrics.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")
    ev = work / name / "eval"
    ev.mkdir()
    info = {
        "settings": {"robot": "sim-ur3", "checkpoint": str(run), "backend": "emulator", "samples": 16},
        "episodes": [],
        "summary": {"peg-insertion": {"episodes": 25 * len(runs), "runs": runs, "outcomes": {}}},
    }
    (ev / "eval_info.json").write_text(json.dumps(info), encoding="utf-8")


def test_table_reads_finished_variants_and_lists_the_rest(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _variant(tmp_path, "metadp", [0.8, 0.96, 0.88, 0.92, 0.84])
    _variant(tmp_path, "neither", [0.4, 0.5, 0.6, 0.5, 0.3])
    assert _script("table.py").main(str(tmp_path)) == 0
    doc = json.loads((tmp_path / "ablation.json").read_text(encoding="utf-8"))
    rows = {r["variant"]: r for r in doc["variants"]}
    assert list(rows) == ["metadp", "no-meta", "no-ee", "neither"]
    metadp = rows["metadp"]
    assert metadp["eval"]["median"] == pytest.approx(0.88)
    assert (metadp["eval"]["min"], metadp["eval"]["max"]) == (0.8, 0.96)
    assert (metadp["eval"]["episodes"], metadp["eval"]["episodes_per_run"]) == (125, 25)
    # the checkpoint is recorded relative to WORK_DIR: no machine path in the committed JSON
    assert metadp["eval"]["settings"]["checkpoint"] == "metadp/run"
    assert metadp["training"]["steps"] == 200
    assert metadp["training"]["train_seconds"] == pytest.approx(100.0)
    assert metadp["training"]["val_pos_err_mm"] == pytest.approx(20.0)
    assert rows["no-meta"]["eval"] is None and rows["no-meta"]["training"] is None
    out = capsys.readouterr().out
    assert "**88%** (80%–96%)" in out
    assert "**50%** (30%–60%)" in out
    assert out.count("not evaluated yet") == 2


def test_committed_records_rebuild_the_table(tmp_path: Path) -> None:
    """``results/`` holds each finished variant in WORK_DIR's layout; table.py reads it as it is."""
    results = Path(__file__).resolve().parents[2] / "scripts" / "ablation" / "results"
    work = tmp_path / "results"
    for variant in ("metadp", "no-meta", "no-ee", "neither"):
        for part in ("run/metrics.csv", "eval/eval_info.json"):
            src = results / variant / part
            if src.is_file():
                (work / variant / part).parent.mkdir(parents=True, exist_ok=True)
                (work / variant / part).write_bytes(src.read_bytes())
    assert _script("table.py").main(str(work)) == 0
    rebuilt = json.loads((work / "ablation.json").read_text(encoding="utf-8"))
    committed = json.loads((results / "ablation.json").read_text(encoding="utf-8"))
    assert rebuilt == committed
    metadp = {r["variant"]: r for r in rebuilt["variants"]}["metadp"]
    assert metadp["eval"]["episodes"] == 125 and metadp["training"]["steps"] == 8000


def test_fusion_check_averages_each_100_steps(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    run.mkdir()
    lines = ["step,split,loss,loss_pos,loss_rot,steps_per_s"]
    lines += [f"{s},train,1.0,0.5,{0.8 if s <= 100 else 0.2},1.0" for s in range(10, 210, 10)]
    lines += ["100,val,1.0,,,"]
    (run / "metrics.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")
    out = tmp_path / "out"
    assert _script("fusion_check.py").main([str(out), "300", f"a run={run}"]) == 0
    doc = json.loads((out / "fusion_check.json").read_text(encoding="utf-8"))
    assert doc["window_ends"] == [100, 200, 300]
    assert doc["runs"]["a run"]["loss_rot"] == [0.8, 0.2, None]  # the run has not reached step 300
    assert doc["runs"]["a run"]["loss_pos"] == [0.5, 0.5, None]
    assert (out / "fusion_check.png").stat().st_size > 0
    assert "| a run | 0.80 / 0.20 / " in capsys.readouterr().out
    assert _script("fusion_check.py").main([str(out), "300", "no-equals-sign"]) == 2
