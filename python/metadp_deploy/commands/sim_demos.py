"""``metadp-deploy sim-demos``: generate expert demonstrations in the PyBullet twin."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

from metadp_deploy.commands import UsageError
from metadp_deploy.commands.options import add_json

HELP = "generate scripted expert demonstrations of a twin task into an episode store (needs the sim extra)"

TASKS = ("peg-insertion", "square-peg", "open-drawer", "stack-blocks")
ROBOTS = ("sim-ur3", "sim-panda")


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``sim-demos``."""
    parser.add_argument("--task", required=True, choices=TASKS, help="task name")
    parser.add_argument(
        "--robot", choices=ROBOTS, default=None, help="twin robot (default: the task's robot)"
    )
    parser.add_argument("--episodes", type=int, required=True, help="successful episodes wanted in the store")
    parser.add_argument("--out", type=Path, required=True, help="episode store folder (created if missing)")
    parser.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    parser.add_argument(
        "--rig", choices=("paper", "rlbench"), default=None, help="camera rig (default per robot)"
    )
    parser.add_argument(
        "--variation", type=int, default=None, help="fixed variation (default: cycle through all)"
    )
    parser.add_argument(
        "--image-every", type=int, default=0, help="also render every N control frames (0: keyframes)"
    )
    parser.add_argument("--depth", choices=("uint16", "float32"), default="uint16", help="stored depth type")
    parser.add_argument(
        "--max-attempts-factor", type=float, default=2.0, help="give up after episodes x this many indices"
    )
    parser.add_argument(
        "--grasp-jitter",
        type=float,
        default=0.0,
        metavar="MM",
        help="the expert grasps up to MM millimetres off the object's centre (seeded per episode), so the "
        "demonstrations show off-centre grasps and the placement correcting them (0 to 20; default 0)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_json(parser, "the report")


def main(args: argparse.Namespace) -> int:
    """Run the generator; prints a one-line summary. Exit code 1 when fewer episodes than asked exist."""
    from metadp_deploy.sim.world import pybullet_module

    pybullet_module()
    from metadp_deploy.sim.demos import DemoConfig, generate_demos
    from metadp_deploy.sim.tasks.registry import task_class

    if args.variation is not None:
        nvar = task_class(args.task).num_variations
        if not 0 <= args.variation < nvar:
            raise ValueError(
                f"--variation: task {args.task!r} has variations 0..{nvar - 1}, got {args.variation}"
            )
    if not (math.isfinite(args.grasp_jitter) and 0.0 <= args.grasp_jitter <= 20.0):
        raise UsageError(f"--grasp-jitter: expected 0 to 20 millimetres, got {args.grasp_jitter}")
    cfg = DemoConfig(
        task=args.task,
        robot=args.robot,
        episodes=args.episodes,
        out=args.out,
        workers=args.workers,
        seed=args.seed,
        rig=args.rig,
        variation=args.variation,
        image_every=args.image_every,
        depth=args.depth,
        max_attempts_factor=args.max_attempts_factor,
        grasp_jitter=args.grasp_jitter / 1000.0,
    )
    report = generate_demos(cfg, progress=not args.no_progress)
    total = report.written + report.skipped
    if args.json:
        doc = {"out": str(args.out), "episodes": total, "wanted": args.episodes, **dataclasses.asdict(report)}
        sys.stdout.write(json.dumps(doc) + "\n")
    else:
        sys.stdout.write(
            f"{args.out}: {total}/{args.episodes} episodes "
            f"({report.written} written, {report.skipped} already there), "
            f"{report.failed} expert failures dropped ({report.failed_before} earlier), "
            f"{report.seconds:.1f} s, {report.episodes_per_minute:.1f} episodes/min\n"
        )
    return 0 if total >= args.episodes else 1
