"""The consensus-of-samples table and picture from what ``eval_samples.sh`` left in ``eval_samples/``.

usage: python samples_table.py [FOLDER]   (default: the eval_samples/ folder next to this script)

Reads every ``*.json`` (an ``eval_info.json`` of ``metadp-deploy eval``), prints the README's Markdown table
(success, the failure causes, the distance of the predicted pre-release from the expert's: median and p90 in
mm) and writes ``success_vs_samples.png`` into the folder: success against the number of samples, with and
without the approach rules.
"""

from __future__ import annotations

import json
import statistics
import sys
from collections import Counter
from pathlib import Path
from typing import Any


def load(folder: Path) -> list[dict[str, Any]]:
    """One row per eval file: its settings, success counts, causes and pre-release distances."""
    rows = []
    for path in sorted(folder.glob("*.json")):
        info = json.loads(path.read_text(encoding="utf-8"))
        eps = info["episodes"]
        pre = sorted(e for ep in eps for e in ep["expert_error_mm"].get("pre-release", []))
        runs = Counter(ep["run"] for ep in eps)
        ok = Counter(ep["run"] for ep in eps if ep["success"])
        rates = [ok[r] / runs[r] for r in sorted(runs)]
        rows.append(
            {
                "name": path.stem,
                "settings": info["settings"],
                "episodes": len(eps),
                "successes": sum(1 for ep in eps if ep["success"]),
                "runs": rates,
                "median": statistics.median(rates) if rates else float("nan"),
                "causes": Counter(ep["cause"] for ep in eps if not ep["success"]),
                "pre_median": statistics.median(pre) if pre else float("nan"),
                "pre_p90": pre[min(len(pre) - 1, int(0.9 * len(pre)))] if pre else float("nan"),
            }
        )
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    """The Markdown table, rows ordered by backend, rules and samples."""

    def key(r: dict[str, Any]) -> tuple[Any, ...]:
        s = r["settings"]
        rules = (s.get("recovery", False), s.get("approach", False))
        return (s["backend"], s["seed"], *rules, s.get("samples", 1))

    lines = [
        "| backend | first seed | samples | approach | recovery | success | runs | failures (cause: count) "
        "| pre-release vs expert, median / p90 mm |",
        "|---|---:|---:|:---:|:---:|---:|---|---|---|",
    ]
    for r in sorted(rows, key=key):
        s = r["settings"]
        causes = ", ".join(f"{c} {n}" for c, n in r["causes"].most_common()) or "—"
        runs = " ".join(f"{x:.2f}" for x in r["runs"])
        lines.append(
            f"| {s['backend']} | {s['seed']} | {s.get('samples', 1)} "
            f"| {'on' if s.get('approach') else 'off'} | {'on' if s.get('recovery') else 'off'} "
            f"| **{r['successes']}/{r['episodes']}** | {runs} "
            f"| {causes} | {r['pre_median']:.1f} / {r['pre_p90']:.1f} |"
        )
    return "\n".join(lines)


def picture(rows: list[dict[str, Any]], out: Path) -> None:
    """Success (%) against samples on the direct backend, one line per approach setting."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.0, 3.6), dpi=120)
    ticks: set[int] = set()
    for approach, style in ((False, "o-"), (True, "s--")):
        pts = sorted(
            (r["settings"].get("samples", 1), 100.0 * r["successes"] / r["episodes"])
            for r in rows
            if r["settings"]["backend"] == "direct"
            and not r["settings"].get("recovery")
            and bool(r["settings"].get("approach")) == approach
        )
        if pts:
            ax.plot(*zip(*pts, strict=True), style, label=f"approach rules {'on' if approach else 'off'}")
            ticks |= {k for k, _ in pts}
    ax.set_xscale("log", base=2)
    ax.set_xticks(sorted(ticks), [str(k) for k in sorted(ticks)])
    ax.set_xlabel("samples per keypose (consensus: the medoid by position)")
    ax.set_ylabel("success, % of 25 episodes")
    ax.set_title("Shipped checkpoint, twin peg-insertion, seeds 1000-1024 (direct, DDIM 10)", fontsize=9)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    tmp = out.with_name(f".{out.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(out)


def main() -> int:
    folder = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parent / "eval_samples"
    rows = load(folder)
    if not rows:
        sys.stderr.write(f"{folder}: no eval_info JSON files\n")
        return 1
    sys.stdout.write(table(rows) + "\n")
    picture(rows, folder / "success_vs_samples.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
