"""``metadp-deploy eval``: per-task success rates on the twin over several runs and their median."""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Literal

from metadp_deploy.commands import UsageError, options
from metadp_deploy.commands.options import refuse_overwrite

logger = logging.getLogger(__name__)

HELP = "evaluate a checkpoint on the twin: per-task success over --runs runs of --episodes seeded episodes"

# Besides success, each task's summary has the distance of every predicted keypose from the scripted expert's
# keypose for the same stage and scene state, per meta label: how far a policy is from succeeding.


def _say(text: str, *, flush: bool = True) -> None:
    """One line of the command's output on standard output (results, not log messages)."""
    sys.stdout.write(text + "\n")
    if flush:
        sys.stdout.flush()


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", choices=("sim-ur3", "sim-panda"), default="sim-ur3", help="twin robot")
    parser.add_argument(
        "--checkpoint", type=Path, help="MetaDP checkpoint folder (default: the one packaged for --robot)"
    )
    parser.add_argument(
        "--task", action="append", help="task (repeat for several; default: the robot's default task)"
    )
    parser.add_argument("--episodes", type=int, default=25, help="episodes per run and task (default 25)")
    parser.add_argument(
        "--runs", type=int, default=5, help="runs (default 5); run r uses seeds seed+r*100000+i"
    )
    options.add_seed(parser, options.EVAL_SEED, "base seed, apart from the demonstrations' seeds")
    parser.add_argument(
        "--policy", choices=("metadp", "expert"), default="metadp", help="policy (default metadp)"
    )
    options.add_denoise_steps(parser)
    options.add_samples(parser)
    options.add_device(parser)
    parser.add_argument(
        "--backend",
        choices=("emulator", "direct"),
        default="emulator",
        help="sim-ur3: emulator (UR emulator + UR client, as run; default) or direct (the twin robot object)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        help="write eval_info.json (per episode: seed, outcome, reason, keyposes, latencies), the failure "
        "report and rollout GIFs here; a later run with the same settings resumes (skips recorded episodes)",
    )
    parser.add_argument(
        "--report",
        type=Path,
        help="write the twin failure analysis (report.json, report.md, release_scatter.png, "
        "phase_errors.png) here (default with --out: the --out folder)",
    )
    parser.add_argument(
        "--videos",
        choices=("all", "failures", "none"),
        default="failures",
        help="with --out: a rollout GIF per episode, per failed episode (default) or none",
    )
    options.add_force(parser, "an existing --report folder")
    options.add_recovery(parser)
    options.add_approach(parser)
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="pace the twin by the wall clock (default: lock-step, the same seed gives the same episode)",
    )
    options.add_json(parser, "the per-task summary")


def expert_error_table(errors: dict[str, list[float]]) -> dict[str, dict[str, float]]:
    """Per meta label: median and 90th percentile of the keypose position errors (mm) and their count."""
    import numpy as np

    return {
        label: {
            "median": float(np.median(v)) * 1e3,
            "p90": float(np.percentile(v, 90)) * 1e3,
            "count": float(len(v)),
        }
        for label, v in errors.items()
        if v
    }


def main(args: argparse.Namespace) -> int:
    from metadp_deploy.runtime import evaluation as ev
    from metadp_deploy.runtime.embedded import DEFAULT_TASK, TwinRunConfig, run_twin
    from metadp_deploy.runtime.episode import EpisodeConfig, EpisodeResult

    if args.episodes < 1 or args.runs < 1:
        raise UsageError(f"--episodes/--runs: expected >= 1, got {args.episodes}/{args.runs}")
    if (problem := options.denoise_steps_problem(args.denoise_steps)) is not None:
        raise UsageError(problem)
    if (problem := options.samples_problem(args.samples)) is not None:
        raise UsageError(problem)
    if args.policy == "expert" and (args.samples or args.denoise_steps):
        raise UsageError(
            "--samples/--denoise-steps: the scripted expert draws no samples (use --policy metadp)"
        )
    device = options.resolve_device(args.device)
    out_dir: Path | None = args.out
    report_dir: Path | None = args.report if args.report is not None else out_dir
    if args.report is not None and args.report != out_dir:
        refuse_overwrite(
            args.report if (args.report / "report.json").exists() else None, args.force, "--report"
        )
    if out_dir is not None and out_dir.exists() and not out_dir.is_dir():
        raise UsageError(f"--out: {out_dir} exists and is not a folder")
    tasks = args.task or [DEFAULT_TASK[args.robot]]
    backend: Literal["direct", "emulator"] = args.backend if args.robot == "sim-ur3" else "direct"
    info = None
    if out_dir is not None:
        settings = ev.settings_of(args, backend=backend, samples=options.effective_samples(args.samples))
        info = ev.EvalInfo(out_dir / "eval_info.json", settings)
    records: list[dict[str, Any]] = []
    todo: dict[tuple[str, int], tuple[int, ...]] = {}
    for task in tasks:
        for r in range(args.runs):
            seeds = tuple(args.seed + r * 100000 + i for i in range(args.episodes))
            done = info.done(task, r) if info is not None else set()
            records += [
                e
                for e in (info.episodes if info is not None else [])
                if e["task"] == task and e["run"] == r and e["seed"] in seeds
            ]
            todo[(task, r)] = tuple(s for s in seeds if s not in done)
    progress = ev.Progress(total=sum(len(v) for v in todo.values()))
    if info is not None and records:
        logger.info(
            "%s: resuming, %d episode(s) already recorded, %d to run", info.path, len(records), progress.total
        )
    out: dict[str, dict[str, object]] = {}
    t_eval = time.monotonic()
    for task in tasks:
        rates: list[float] = []
        errors: dict[str, list[float]] = {}
        for r in range(args.runs):
            seeds = todo[(task, r)]
            if seeds:

                def on_episode(res: EpisodeResult, task: str = task, r: int = r) -> None:
                    rec = ev.episode_record(res, task=task, run=r)
                    records.append(rec)
                    progress.done += 1
                    progress.seconds = time.monotonic() - t_eval
                    if info is not None:
                        _write_gif(out_dir, rec, res, args.videos)
                        info.add(rec)
                    eta = progress.eta()
                    logger.info(
                        "eval %d/%d: %s run %d seed %d: %s%s (%.0f s; ETA %s)",
                        progress.done,
                        progress.total,
                        task,
                        r,
                        res.seed,
                        res.outcome,
                        f" — {res.reason}" if res.reason else "",
                        res.duration,
                        "–" if eta != eta else f"{eta / 60:.1f} min",
                    )

                cfg = TwinRunConfig(
                    robot=args.robot,
                    task=task,
                    episodes=len(seeds),
                    seed=seeds[0],
                    seeds=seeds,
                    policy=args.policy,
                    checkpoint=args.checkpoint,
                    device=device,
                    episode=EpisodeConfig(steps=args.denoise_steps, samples=args.samples),
                    backend=backend,
                    recovery=args.recovery,
                    approach=args.approach,
                    realtime=args.realtime,
                    frames=info is not None and args.videos != "none",
                )
                run_twin(cfg, on_episode=on_episode)
            rows = [e for e in records if e["task"] == task and e["run"] == r]
            for rec in rows:
                for label, errs in rec["expert_error_mm"].items():
                    errors.setdefault(label, []).extend(e / 1e3 for e in errs)
            n_ok = sum(1 for x in rows if x["success"])
            rate = n_ok / len(rows) if rows else 0.0
            rates.append(rate)
            _say(f"{task} run {r}: {rate:.2f} ({n_ok}/{len(rows)})", flush=True)
        out[task] = {
            "runs": rates,
            "median": statistics.median(rates),
            "episodes": args.episodes,
            "expert_error_mm": expert_error_table(errors),
        }
    _say(f"{'task':<16} {'median':>7}  runs")
    for task, row in out.items():
        runs = " ".join(f"{v:.2f}" for v in row["runs"])  # type: ignore[attr-defined]
        _say(f"{task:<16} {row['median']:>7.2f}  {runs}")
    for task, row in out.items():
        table: dict[str, dict[str, float]] = row["expert_error_mm"]  # type: ignore[assignment]
        if table:
            _say(f"{task}: predicted keypose vs the expert's for the same stage and scene (position, mm)")
            for label, st in table.items():
                _say(
                    f"  {label:<16} median {st['median']:7.1f}   p90 {st['p90']:7.1f}"
                    f"   ({st['count']:.0f} steps)"
                )
    failed = [e for e in records if not e["success"]]
    for rec in failed:
        _say(f"failed: {rec['task']} run {rec['run']} seed {rec['seed']}: {rec['reason']}")
    if report_dir is not None:
        title = f"{args.robot} {'/'.join(tasks)}, {args.policy}, {backend} backend, seeds from {args.seed}"
        ev.write_report(report_dir, records, title=title)
        _say(f"failure analysis: {report_dir / 'report.md'}")
        for row in ev.cause_table(records):
            _say(f"  {row['cause']:<22} {row['count']:>4}  {row['phase'] or '-'}")
    if out_dir is not None:
        _say(ev.results_table(records))
        _say(f"eval artefacts: {out_dir}")
    if args.json:
        body = {"robot": args.robot, "policy": args.policy, "tasks": out}
        if report_dir is not None:
            body["causes"] = [ev.jsonable(row) for row in ev.cause_table(records)]
        sys.stdout.write(json.dumps(body) + "\n")
    return 0


def _write_gif(out_dir: Path | None, rec: dict[str, Any], res: Any, videos: str) -> None:
    """The episode's rollout GIF under ``out_dir/videos`` (``--videos``); its name goes into the record."""
    from metadp_deploy.runtime.evaluation import gif_name, write_gif

    if out_dir is None or videos == "none" or (videos == "failures" and res.success) or not res.frames:
        return
    name = gif_name(rec)
    steps = [
        f"step {s.step} [{s.meta_label}] {s.status}{' - recovery' if s.recovery else ''}" for s in res.logs
    ]
    write_gif(out_dir / "videos" / name, res.frames, caption=f"seed {res.seed} {res.outcome}", steps=steps)
    rec["video"] = f"videos/{name}"
