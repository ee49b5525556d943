"""What ``metadp-deploy eval`` leaves on disk: per-episode records, the failure analysis and rollout GIFs.

- :func:`episode_record`: one episode as plain data (seed, outcome class, cause, reason, the twin's
  diagnosis, keyposes, latencies, keypose errors against the expert per meta label).
- :class:`EvalInfo`: ``eval_info.json`` (the run's settings and its episode records), rewritten atomically
  after every episode; a later ``eval --out`` with the same settings skips the episodes already in it.
- :func:`write_report`: ``report.json``, ``report.md`` (cause × count, phase, median figures) and two
  pictures: ``release_scatter.png`` (where the object ended relative to the target's axis, by cause, with
  the clearance circle) and ``phase_errors.png`` (per meta label, the distance of the predicted keyposes
  from the expert's).
- :func:`write_gif`: a short rollout GIF from frames captured at each keypose (PIL).

The causes come from :attr:`EpisodeResult.cause`: ``success``; ``hold or refusal`` for every ``fault:*``
outcome (the kind stays in ``outcome``); for ``failure`` the twin's diagnosis
(:data:`metadp_deploy.sim.diagnosis.CAUSES`).
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.fileio import atomic_path, atomic_write_bytes, atomic_write_text
from metadp_deploy.runtime.episode import EpisodeResult
from metadp_deploy.runtime.episode import _jsonable as jsonable

__all__ = ["EvalInfo", "cause_table", "episode_record", "jsonable", "write_gif", "write_report"]

#: The settings that must match for ``eval --out`` to resume into an existing ``eval_info.json``.
RESUME_KEYS = (
    "robot",
    "policy",
    "checkpoint",
    "backend",
    "denoise_steps",
    "realtime",
    "seed",
    "recovery",
    "approach",
    "samples",
)
#: Settings added after eval_info files were first written: a file without the key ran with this value.
RESUME_DEFAULTS: dict[str, Any] = {"approach": False, "samples": 1}


def episode_record(res: EpisodeResult, *, task: str, run: int) -> dict[str, Any]:
    """One episode as plain JSON data (errors in mm, times in s)."""
    diag = res.diagnosis or {}
    return {
        "task": task,
        "run": run,
        "seed": res.seed,
        "outcome": res.outcome,
        "success": res.success,
        "cause": res.cause,
        "phase": diag.get("phase", ""),
        "label": diag.get("label", ""),
        "detail": diag.get("detail", ""),
        "reason": res.reason,
        "measures": jsonable(dict(diag.get("measures", {}))),
        "keyposes": res.steps,
        "labels": [s.meta_label for s in res.logs],
        "duration": res.duration,
        "latencies": res.latencies(),
        "expert_error_mm": {k: [1e3 * e for e in v] for k, v in res.expert_errors().items()},
        "trace": [_trace_row(s) for s in res.logs],
    }


def _trace_row(s: Any) -> dict[str, Any]:
    """One step of the compact per-keypose trace: label, status, recovery, robot signals, twin truth."""
    keep = ("held", "axis_offset_mm", "bottom_mm", "tilt_deg", "in_hand_tilt_deg", "in_hand_offset_mm")
    truth = s.truth or {}
    row = {"label": s.meta_label, "status": s.status, "recovery": s.recovery}
    if s.approach:
        row["approach"] = s.approach
    row.update({k: round(v, 5) for k, v in s.signals.items() if math.isfinite(v)})
    row.update({k: round(truth[k], 2) for k in keep if k in truth and math.isfinite(truth[k])})
    return row


class EvalInfo:
    """``DIR/eval_info.json``: the run's settings and its episode records (resumable).

    Args:
        path: the file.
        settings: the run's settings (``RESUME_KEYS`` at least).

    Raises:
        ValueError: the file exists but is not an eval_info file, or it was written with other settings
            (the message names the first field that differs).
    """

    def __init__(self, path: Path, settings: Mapping[str, Any]) -> None:
        self.path = path
        self.settings = dict(settings)
        self.episodes: list[dict[str, Any]] = []
        if path.exists():
            try:
                raw = json.loads(path.read_text(encoding="utf-8"))
            except (OSError, json.JSONDecodeError) as exc:
                raise ValueError(f"{path}: not a readable eval_info.json ({exc})") from exc
            if not isinstance(raw, dict) or not isinstance(raw.get("episodes"), list):
                raise ValueError(f"{path}: not an eval_info.json (no 'episodes' list)")
            old = raw.get("settings", {})
            for key in RESUME_KEYS:
                default = RESUME_DEFAULTS.get(key)
                was, now = old.get(key, default), self.settings.get(key, default)
                if was != now:
                    raise ValueError(
                        f"{path}: field 'settings.{key}': written with {was!r}, this run has {now!r}; use "
                        "another --out folder to evaluate other settings"
                    )
            self.episodes = list(raw["episodes"])

    def done(self, task: str, run: int) -> set[int]:
        """Seeds of ``task``/``run`` already recorded."""
        return {int(e["seed"]) for e in self.episodes if e["task"] == task and e["run"] == run}

    def add(self, record: dict[str, Any]) -> None:
        """Append one episode record and rewrite the file atomically."""
        self.episodes.append(record)
        self.save()

    def save(self) -> None:
        body = {"settings": self.settings, "episodes": self.episodes, "summary": summary(self.episodes)}
        atomic_write_text(self.path, json.dumps(body, indent=1) + "\n")


def summary(episodes: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Per task: success per run, their median, and the count of each outcome class."""
    out: dict[str, Any] = {}
    for task in sorted({str(e["task"]) for e in episodes}):
        rows = [e for e in episodes if e["task"] == task]
        runs: dict[int, list[bool]] = {}
        for e in rows:
            runs.setdefault(int(e["run"]), []).append(bool(e["success"]))
        rates = [sum(v) / len(v) for _, v in sorted(runs.items())]
        outcomes: dict[str, int] = {}
        for e in rows:
            outcomes[e["outcome"]] = outcomes.get(e["outcome"], 0) + 1
        out[task] = {
            "episodes": len(rows),
            "successes": sum(1 for e in rows if e["success"]),
            "runs": rates,
            "median": statistics.median(rates),
            "outcomes": outcomes,
        }
    return out


def cause_table(episodes: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Rows of cause × count with the phase, the outcomes and median figures (mm, degrees, keyposes)."""
    rows: list[dict[str, Any]] = []
    for cause in _ordered_causes(episodes):
        sel = [e for e in episodes if e["cause"] == cause]
        phases = sorted({e["phase"] for e in sel if e["phase"]})
        labels = sorted({e.get("label", "") for e in sel if e.get("label", "")})
        outcomes = sorted({e["outcome"] for e in sel})

        def med(key: str, sel: list[Mapping[str, Any]] = sel) -> float:
            vals = [e["measures"].get(key) for e in sel]
            nums = [float(v) for v in vals if isinstance(v, (int, float)) and math.isfinite(v)]
            return float(np.median(nums)) if nums else math.nan

        rows.append(
            {
                "cause": cause,
                "count": len(sel),
                "share": len(sel) / len(episodes),
                "phase": "/".join(phases),
                "label": "/".join(labels),
                "outcomes": outcomes,
                "axis_offset_mm": med("axis_offset_mm"),
                "bottom_above_entry_mm": med("bottom_mm") - med("entry_mm"),
                "tilt_deg": med("tilt_deg"),
                "in_hand_tilt_deg": med("in_hand_tilt_deg"),
                "keyposes": float(np.median([e["keyposes"] for e in sel])),
                "seeds": [int(e["seed"]) for e in sel],
            }
        )
    return rows


def _ordered_causes(episodes: Sequence[Mapping[str, Any]]) -> list[str]:
    from metadp_deploy.sim.diagnosis import CAUSES

    order = [*CAUSES, "hold or refusal"]
    seen = {str(e["cause"]) for e in episodes}
    return [c for c in order if c in seen] + sorted(seen - set(order))


def phase_error_table(episodes: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    """Per meta label: median / 90th percentile / count of the predicted keyposes' distance from the
    expert's (mm)."""
    errs: dict[str, list[float]] = {}
    for e in episodes:
        for label, vals in e["expert_error_mm"].items():
            errs.setdefault(label, []).extend(vals)
    return {
        k: {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)), "count": float(len(v))}
        for k, v in errs.items()
        if v
    }


#: Causes whose object pose at the end is not a placement (it was never held, fell, or the arm stopped).
_NO_PLACEMENT = frozenset({"grasp missed", "dropped", "hold or refusal"})


def _fmt(v: float, digits: int = 1) -> str:
    return "–" if not math.isfinite(v) else f"{v:.{digits}f}"


def report_markdown(episodes: Sequence[Mapping[str, Any]], title: str) -> str:
    """``report.md``: success, the cause table, the per-phase keypose errors and the failed episodes.

    The figures are the medians of the measurement that decided each episode's cause: right after the
    release for ``off the axis``/``jammed on insertion``, at the keypose it tilted for ``tilted in hand``, the
    last one otherwise (``dropped``: wherever the object fell)."""
    n = len(episodes)
    ok = sum(1 for e in episodes if e["success"])
    lines = [f"# {title}", "", f"{ok}/{n} episodes successful ({100 * ok / max(n, 1):.0f} %).", ""]
    lines += [
        "| cause | count | share | phase | at the keypose of | outcomes | median axis offset (mm) "
        "| median bottom above entry (mm) | median tilt (°) | median in-hand tilt (°) | median keyposes |",
        "|---|---:|---:|---|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in cause_table(episodes):
        if r["cause"] in _NO_PLACEMENT:  # where the object lies says nothing about these causes
            r = {**r, "axis_offset_mm": math.nan, "bottom_above_entry_mm": math.nan, "tilt_deg": math.nan}
        lines.append(
            f"| {r['cause']} | {r['count']} | {100 * r['share']:.0f} % | {r['phase'] or '–'} | "
            f"{r['label'] or '–'} | "
            f"{', '.join(r['outcomes'])} | {_fmt(r['axis_offset_mm'])} | "
            f"{_fmt(r['bottom_above_entry_mm'])} | "
            f"{_fmt(r['tilt_deg'])} | {_fmt(r['in_hand_tilt_deg'])} | {r['keyposes']:.0f} |"
        )
    table = phase_error_table(episodes)
    if table:
        lines += [
            "",
            "Predicted keyposes against the expert's for the same stage and scene state (position, mm):",
            "",
            "| meta label | median | p90 | keyposes |",
            "|---|---:|---:|---:|",
        ]
        lines += [
            f"| {k} | {v['median']:.1f} | {v['p90']:.1f} | {v['count']:.0f} |" for k, v in table.items()
        ]
    failed = [e for e in episodes if not e["success"]]
    if failed:
        lines += ["", "Failed episodes:", ""]
        lines += [f"- seed {e['seed']} (run {e['run']}): {e['reason']}" for e in failed]
    return "\n".join(lines) + "\n"


def write_report(
    out: Path, episodes: Sequence[Mapping[str, Any]], *, title: str = "Failure analysis"
) -> None:
    """Write ``report.json``, ``report.md``, ``release_scatter.png`` and ``phase_errors.png`` into ``out``
    (each atomically)."""
    out.mkdir(parents=True, exist_ok=True)
    body = {
        "episodes": len(episodes),
        "successes": sum(1 for e in episodes if e["success"]),
        "causes": [jsonable(r) for r in cause_table(episodes)],
        "phase_error_mm": phase_error_table(episodes),
        "per_episode": [
            {
                k: e[k]
                for k in (
                    "task",
                    "run",
                    "seed",
                    "outcome",
                    "cause",
                    "phase",
                    "detail",
                    "measures",
                    "keyposes",
                )
            }
            for e in episodes
        ],
    }
    atomic_write_text(out / "report.json", json.dumps(body, indent=1) + "\n")
    atomic_write_text(out / "report.md", report_markdown(episodes, title))
    _plot_scatter(out / "release_scatter.png", episodes, title)
    _plot_phase_errors(out / "phase_errors.png", episodes, title)


_COLOURS = {
    "success": "tab:green",
    "grasp missed": "tab:gray",
    "tilted in hand": "tab:purple",
    "slipped in hand": "tab:pink",
    "dropped": "tab:brown",
    "off the axis": "tab:red",
    "jammed on insertion": "tab:orange",
    "not released": "tab:olive",
    "ran out of keyposes": "tab:cyan",
    "hold or refusal": "black",
}


def _plot_scatter(path: Path, episodes: Sequence[Mapping[str, Any]], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    fig, ax = plt.subplots(figsize=(8.0, 6.0))
    clearance = [e["measures"].get("clearance_mm") for e in episodes]
    clear = next((float(c) for c in clearance if isinstance(c, (int, float))), math.nan)
    if math.isfinite(clear):
        ax.add_patch(Circle((0, 0), clear, fill=False, ls="--", color="tab:green"))
        ax.annotate(
            f"clearance {clear:.1f} mm", (0, clear), textcoords="offset points", xytext=(4, 4), fontsize=8
        )
    pts: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]] = {}
    for cause in _ordered_causes(episodes):
        sel = [e for e in episodes if e["cause"] == cause and e["measures"].get("dx_mm") is not None]
        if sel:
            pts[cause] = (
                np.array([float(e["measures"]["dx_mm"]) for e in sel]),
                np.array([float(e["measures"]["dy_mm"]) for e in sel]),
            )
    radii = [float(np.max(np.abs(np.concatenate(xy)))) for xy in pts.values()]
    lim = float(np.clip(1.1 * max(radii, default=0.0), 10.0, 50.0))
    beyond = 0
    for cause, (x, y) in pts.items():
        far = np.maximum(np.abs(x), np.abs(y)) > lim
        beyond += int(far.sum())
        colour = _COLOURS.get(cause, "tab:blue")
        ax.scatter(x[~far], y[~far], s=36, color=colour, label=f"{cause} ({len(x)})", alpha=0.8)
        if far.any():  # off the plot: drawn hollow on its border, in their direction
            scale = lim / np.maximum(np.abs(x[far]), np.abs(y[far]))
            ax.scatter(
                x[far] * scale, y[far] * scale, s=44, facecolors="none", edgecolors=colour, linewidths=1.5
            )
    if beyond:
        ax.text(
            0.01,
            0.01,
            f"hollow: {beyond} beyond ±{lim:.0f} mm, drawn on the border",
            transform=ax.transAxes,
            fontsize=8,
        )
    ax.axhline(0, color="0.8", lw=0.8)
    ax.axvline(0, color="0.8", lw=0.8)
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("dx, mm (world x, object axis − target axis)")
    ax.set_ylabel("dy, mm")
    ax.set_title(f"{title}\nwhere the object ended, top-down, relative to the target's axis", fontsize=10)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    ax.grid(alpha=0.3)
    _save(fig, path)


def _plot_phase_errors(path: Path, episodes: Sequence[Mapping[str, Any]], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    errs: dict[str, list[float]] = {}
    for e in episodes:
        for label, vals in e["expert_error_mm"].items():
            errs.setdefault(label, []).extend(vals)
    labels = [k for k, v in errs.items() if v]
    fig, ax = plt.subplots(figsize=(7.0, 4.2))
    if labels:
        ax.boxplot([np.maximum(np.asarray(errs[k]), 0.05) for k in labels], showfliers=False)
        ax.set_xticks(range(1, len(labels) + 1), [f"{k}\n({len(errs[k])})" for k in labels])
        rng = np.random.default_rng(0)
        for i, k in enumerate(labels, 1):
            vals = np.maximum(np.asarray(errs[k]), 0.05)  # the log axis: an exact match shows at 0.05 mm
            ax.scatter(i + rng.uniform(-0.15, 0.15, len(vals)), vals, s=8, alpha=0.5, color="tab:blue")
    else:
        ax.text(
            0.5, 0.5, "no expert reference (expert policy or no keypose)", ha="center", transform=ax.transAxes
        )
    ax.set_yscale("log")
    ax.set_ylabel("predicted keypose − expert's, position, mm (log)")
    ax.set_title(f"{title}\nper-phase keypose error against the expert (same stage, same scene)", fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    _save(fig, path)


def _save(fig: Any, path: Path) -> None:
    import matplotlib.pyplot as plt

    try:
        fig.tight_layout()
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=110)
    finally:
        plt.close(fig)


def write_gif(
    path: Path,
    frames: Sequence[NDArray[np.uint8]],
    *,
    caption: str = "",
    steps: Sequence[str] = (),
    ms: int = 500,
) -> None:
    """A looping GIF of ``frames`` (``(H, W, 3)`` uint8: the start, then one per keypose step), each shown
    ``ms`` milliseconds with ``caption`` and its step written on top (``steps[k]`` describes the step after
    which frame ``k + 1`` was taken, e.g. ``"step 3 [pre-release] arrived"``); the last frame is held three
    times as long.

    Raises:
        ValueError: no frames.
    """
    from PIL import Image, ImageDraw

    if not frames:
        raise ValueError(f"{path}: no frames to write")
    images = []
    for i, f in enumerate(frames):
        img = Image.fromarray(np.asarray(f, np.uint8)).convert("RGB")
        if img.width != 320:  # small files: 320 px wide (a 640x480 camera frame at half size)
            scale = 320 / img.width
            resample = Image.Resampling.NEAREST if scale > 1 else Image.Resampling.LANCZOS
            img = img.resize((320, round(img.height * scale)), resample)
        draw = ImageDraw.Draw(img)
        what = "start" if i == 0 else (steps[i - 1] if i - 1 < len(steps) else f"step {i - 1}")
        text = f"{caption}  {what}".strip()
        draw.rectangle((0, 0, img.width, 14), fill=(0, 0, 0))
        draw.text((3, 2), text, fill=(255, 255, 255))
        images.append(img.quantize(colors=255))
    durations = [ms] * len(images)
    durations[-1] = 3 * ms
    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=durations, loop=0)
    atomic_write_bytes(path, buf.getvalue())


def gif_name(record: Mapping[str, Any]) -> str:
    """``<task>_run<r>_seed<s>_<outcome>.gif`` (``:`` of fault outcomes written as ``-``)."""
    outcome = str(record["outcome"]).replace(":", "-")
    return f"{record['task']}_run{record['run']}_seed{record['seed']}_{outcome}.gif"


def settings_of(args: Any, **extra: Any) -> dict[str, Any]:
    """The run settings stored in ``eval_info.json`` (plain values)."""
    raw = {k: getattr(args, k, None) for k in RESUME_KEYS}
    raw.update(extra)
    return {k: (os.fspath(v) if isinstance(v, Path) else v) for k, v in raw.items()}


def results_table(episodes: Sequence[Mapping[str, Any]]) -> str:
    """The summary table printed by ``eval --out`` (success and outcome classes per task)."""
    lines = [f"{'task':<16} {'episodes':>8} {'success':>8} {'median':>7}  outcomes"]
    for task, row in summary(episodes).items():
        outcomes = ", ".join(f"{k} {v}" for k, v in sorted(row["outcomes"].items()))
        lines.append(
            f"{task:<16} {row['episodes']:>8} {row['successes']:>8} {row['median']:>7.2f}  {outcomes}"
        )
    return "\n".join(lines)


@dataclasses.dataclass
class Progress:
    """Episodes done and the time they took, for the ETA of the progress line."""

    total: int
    done: int = 0
    seconds: float = 0.0

    def eta(self) -> float:
        """Seconds left at the mean pace so far (NaN before the first episode)."""
        return math.nan if not self.done else (self.total - self.done) * self.seconds / self.done
