"""How fast runs learn the rotation: windowed training losses of several runs, as a table, JSON and a plot.

usage: python fusion_check.py OUT_DIR STEPS LABEL=RUN_DIR [LABEL=RUN_DIR ...]

Reads each run's ``metrics.csv`` (``metadp_deploy.policy.curves.read_metrics``: the row written last for a
step wins), averages the training rows' ``loss_rot`` and ``loss_pos`` (L1 on ε; 0.8 is what predicting
zero gives) over windows of 100 steps up to STEPS, prints the README's Markdown table and writes
``OUT_DIR/fusion_check.json`` and ``OUT_DIR/fusion_check.png``. A run that has not reached STEPS yet is
shown up to where it is.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from metadp_deploy.policy.curves import read_metrics

WINDOW = 100


def windows(run: Path, steps: int) -> dict[str, list[float | None]]:
    """Mean of ``loss_rot`` / ``loss_pos`` over (0, 100], (100, 200], ... up to ``steps``; None if empty."""
    train = read_metrics(run / "metrics.csv")["train"]
    out: dict[str, list[float | None]] = {}
    for key in ("loss_rot", "loss_pos"):
        step, value = train.column(key)
        means: list[float | None] = []
        for hi in range(WINDOW, steps + 1, WINDOW):
            sel = value[(step > hi - WINDOW) & (step <= hi)]
            means.append(round(float(np.mean(sel)), 3) if sel.size else None)
        out[key] = means
    return out


def main(argv: list[str]) -> int:
    if len(argv) < 3 or any("=" not in a for a in argv[2:]):
        sys.stderr.write(__doc__ or "")
        return 2
    out_dir, steps = Path(argv[0]), int(argv[1])
    runs = dict(a.split("=", 1) for a in argv[2:])
    rows = {label: windows(Path(path), steps) for label, path in runs.items()}
    ends = list(range(WINDOW, steps + 1, WINDOW))
    out_dir.mkdir(parents=True, exist_ok=True)
    doc = {"window_steps": WINDOW, "window_ends": ends, "runs": rows}
    tmp = out_dir / "fusion_check.json.tmp"
    tmp.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    tmp.replace(out_dir / "fusion_check.json")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.4), sharex=True)
    for ax, key, name in zip(axes, ("loss_rot", "loss_pos"), ("rotation", "position"), strict=True):
        for label, row in rows.items():
            pts = [(e, v) for e, v in zip(ends, row[key], strict=True) if v is not None]
            if pts:
                ax.plot(*zip(*pts, strict=True), marker="o", ms=3, label=label)
        ax.axhline(0.8, color="grey", lw=0.8, ls="--")
        ax.set_title(f"training loss, {name} (L1 on ε, mean of {WINDOW} steps)", fontsize=9)
        ax.set_xlabel("step")
        ax.set_ylim(0, 1.0)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.tight_layout(rect=(0, 0.2, 1, 1))
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=8, frameon=False)
    tmp_png = out_dir / "fusion_check.tmp.png"
    fig.savefig(tmp_png, dpi=110)
    plt.close(fig)
    tmp_png.replace(out_dir / "fusion_check.png")

    def cell(v: float | None) -> str:
        return "" if v is None else f"{v:.2f}"

    shown = [i for i, e in enumerate(ends) if e in (100, 200, 400, 600, 800) or e == ends[-1]]
    head = " / ".join(f"{ends[i]}" for i in shown)
    lines = [f"| run | rotation loss at steps {head} | position loss at the same steps |", "|---|---|---|"]
    for label, row in rows.items():
        rot = " / ".join(cell(row["loss_rot"][i]) for i in shown)
        pos = " / ".join(cell(row["loss_pos"][i]) for i in shown)
        lines.append(f"| {label} | {rot} | {pos} |")
    sys.stdout.write("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
