"""The ablation's table from what ``recipe.sh`` left in WORK_DIR.

usage: python table.py WORK_DIR

Reads, per variant, ``WORK_DIR/<variant>/eval/eval_info.json`` (the evaluation: success per run of 25 seeded
episodes) and ``WORK_DIR/<variant>/run/metrics.csv`` (training: steps, throughput, validation error), writes
``WORK_DIR/ablation.json`` and prints the README's Markdown table. A variant that has not finished yet is
listed as such rather than left out.
"""

from __future__ import annotations

import csv
import json
import statistics
import sys
from pathlib import Path
from typing import Any

VARIANTS = (
    ("metadp", "(a) MetaDP", True, True),
    ("no-meta", "(b) without the meta vector", False, True),
    ("no-ee", "(c) without the current EE token", True, False),
    ("neither", "(d) neither (3D Diffuser Actor's equivalent)", False, False),
)
TASK = "peg-insertion"


def training(run: Path) -> dict[str, Any] | None:
    """Steps, estimated training time (s) and the final validation errors of a run folder."""
    path = run / "metrics.csv"
    if not path.is_file():
        return None
    rows = list(csv.DictReader(path.open(encoding="utf-8")))
    train = [r for r in rows if r.get("split") == "train" and r.get("steps_per_s")]
    val = [r for r in rows if r.get("split") == "val" and r.get("pos_err_mm")]
    seconds, last = 0.0, 0
    for r in train:
        step, rate = int(r["step"]), float(r["steps_per_s"])
        if step > last and rate > 0:
            seconds += (step - last) / rate
        last = max(last, step)
    tail = val[-5:]  # each validation sees 2 batches: average the last five

    def mean(key: str, digits: int) -> float | None:
        return round(statistics.fmean(float(r[key]) for r in tail), digits) if tail else None

    return {
        "steps": last,
        "train_seconds": round(seconds, 1),
        "val_pos_err_mm": mean("pos_err_mm", 2),
        "val_rot_err_deg": mean("rot_err_deg", 2),
        "val_open_acc": mean("open_acc", 3),
    }


def evaluation(folder: Path) -> dict[str, Any] | None:
    """Success per run, its median and spread, from an ``eval --out`` folder."""
    path = folder / "eval_info.json"
    if not path.is_file():
        return None
    doc = json.loads(path.read_text(encoding="utf-8"))
    summary = doc.get("summary", {}).get(TASK)
    if not summary:
        return None
    runs = [float(x) for x in summary["runs"]]
    settings = dict(doc.get("settings", {}))
    if "checkpoint" in settings:  # the committed JSON names the run inside WORK_DIR, not this machine's path
        checkpoint = Path(str(settings["checkpoint"]))
        try:
            settings["checkpoint"] = (
                checkpoint.resolve().relative_to(folder.parent.parent.resolve()).as_posix()
            )
        except ValueError:
            settings["checkpoint"] = checkpoint.name
    return {
        "settings": settings,
        "runs": runs,
        "median": statistics.median(runs),
        "min": min(runs),
        "max": max(runs),
        "episodes": summary.get("episodes"),  # all runs together
        "episodes_per_run": int(summary["episodes"]) // len(runs) if summary.get("episodes") else None,
        "outcomes": summary.get("outcomes", {}),
    }


def main(work: str) -> int:
    root = Path(work)
    rows: list[dict[str, Any]] = []
    for key, name, meta, ee in VARIANTS:
        rows.append(
            {
                "variant": key,
                "name": name,
                "use_meta": meta,
                "use_ee_token": ee,
                "training": training(root / key / "run"),
                "eval": evaluation(root / key / "eval"),
            }
        )
    out = root / "ablation.json"
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps({"task": TASK, "variants": rows}, indent=1) + "\n", encoding="utf-8")
    tmp.replace(out)
    lines = [
        "| variant | meta vector | current EE token | success, median of runs (min–max) | runs | "
        "val. position error, mm | training steps (time) |",
        "|---|:-:|:-:|---:|---|---:|---:|",
    ]
    for r in rows:
        ev, tr = r["eval"], r["training"]
        success = (
            "not evaluated yet" if ev is None else f"**{ev['median']:.0%}** ({ev['min']:.0%}–{ev['max']:.0%})"
        )
        runs = "" if ev is None else " / ".join(f"{x:.0%}" for x in ev["runs"])
        val = "" if tr is None or tr["val_pos_err_mm"] is None else f"{tr['val_pos_err_mm']:.1f}"
        steps = "" if tr is None else f"{tr['steps']} ({tr['train_seconds'] / 3600:.1f} h)"
        lines.append(
            f"| {r['name']} | {'yes' if r['use_meta'] else 'no'} | {'yes' if r['use_ee_token'] else 'no'} | "
            f"{success} | {runs} | {val} | {steps} |"
        )
    sys.stdout.write("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.stderr.write(__doc__ or "")
        raise SystemExit(2)
    raise SystemExit(main(sys.argv[1]))
