"""Benchmarks of the PyBullet twin (a script, not a test).

Usage::

    python benches/bench_sim.py speed                 # physics steps/s, render ms per rig, demo throughput
    python benches/bench_sim.py success [--episodes 100] [--tasks peg-insertion ...] [--out results.json]

``speed`` runs everything side by side in one process and prints a Markdown table. ``success`` runs the
scripted expert on seeded episodes (seed = index, variation = index % num_variations, no images) and reports
the success rate per task; it takes tens of minutes on a shared 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

logger = logging.getLogger("bench_sim")


def _physics(robot: str, dt: float, n: int = 2000) -> float:
    """Physics steps per second of an arm on a table (position servo active), one ``dt`` step at a time."""
    from metadp_deploy.sim.plant import PandaPlant, UR3Plant
    from metadp_deploy.sim.world import SimWorld

    with SimWorld() as world:
        world.add_table()
        arm = UR3Plant(world) if robot == "ur3" else PandaPlant(world)
        q = arm.joint_positions()
        for _ in range(50):
            arm.set_joint_position_target(q)
            arm.step(dt)
        t0 = time.perf_counter()
        for _ in range(n):
            arm.set_joint_position_target(q)
            arm.step(dt)
        return n / (time.perf_counter() - t0)


def _render(task: str, rig: str, repeats: int = 10) -> dict[str, float]:
    """Median render time per camera of a task scene, milliseconds."""
    from metadp_deploy.sim.env import TwinEnv

    with TwinEnv(task, rig=rig) as env:
        env.reset(seed=0)
        env.render()
        out = {}
        for cam in env.cameras:
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                cam.render()
                times.append(time.perf_counter() - t0)
            out[f"{cam.name} {cam.spec.intrinsics.width}x{cam.spec.intrinsics.height}"] = (
                1e3 * statistics.median(times)
            )
        return out


def speed(args: argparse.Namespace) -> int:
    """Print the speed table."""
    from metadp_deploy.sim.demos import DemoConfig, generate_demos

    rows = []
    for robot in ("ur3", "panda"):
        for dt in (0.002, 0.008):
            sps = _physics(robot, dt)
            rows.append(
                (
                    f"physics {robot}, step({dt * 1e3:.0f} ms) calls/s",
                    f"{sps:,.0f}",
                    f"{sps * dt:.1f}x real time",
                )
            )
    for task, rig in (("peg-insertion", "paper"), ("square-peg", "rlbench")):
        for cam, ms in _render(task, rig).items():
            rows.append((f"render {rig} rig: {cam}", f"{ms:.1f} ms", ""))
    for task in args.demo_tasks:
        with tempfile.TemporaryDirectory() as tmp:
            rep = generate_demos(
                DemoConfig(task=task, out=Path(tmp) / "d", episodes=args.demo_episodes, workers=args.workers),
                progress=False,
            )
        rows.append(
            (
                f"sim-demos {task} ({args.demo_episodes} ep, {args.workers} worker(s), images at keyframes)",
                f"{rep.episodes_per_minute:.1f} ep/min",
                f"{rep.failed} failed",
            )
        )
    sys.stdout.write(
        f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}\n\n"
    )
    sys.stdout.write("| measurement | value | note |\n|---|---|---|\n")
    for r in rows:
        sys.stdout.write(f"| {r[0]} | {r[1]} | {r[2]} |\n")
    return 0


def success(args: argparse.Namespace) -> int:
    """Run the expert on seeded episodes and print the success rate per task."""
    from metadp_deploy.sim.env import TwinEnv

    results: dict[str, dict[str, object]] = {}
    for task in args.tasks:
        ok = 0
        failures: list[tuple[int, str]] = []
        durations = []
        t_task = time.perf_counter()
        for i in range(args.episodes):
            t0 = time.perf_counter()
            with TwinEnv(task) as env:
                env.reset(seed=i, variation=i % env.task.num_variations)
                res = env.run_expert(images=False)
            durations.append(time.perf_counter() - t0)
            if res.success:
                ok += 1
            else:
                failures.append((i, res.error or "oracle"))
            logger.info("%s %d: %s (%.1f s)", task, i, res.success, durations[-1])
        results[task] = {
            "episodes": args.episodes,
            "success": ok,
            "rate": ok / args.episodes,
            "failures": failures,
            "mean_s": float(np.mean(durations)),
            "total_s": time.perf_counter() - t_task,
        }
        sys.stdout.write(
            f"{task}: {ok}/{args.episodes} ({100 * ok / args.episodes:.0f} %), failures {failures}\n"
        )
        sys.stdout.flush()
        if args.out:
            args.out.write_text(json.dumps(results, indent=1))
    return 0


def main() -> int:
    """Command line."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="mode", required=True)
    sp = sub.add_parser("speed")
    sp.add_argument("--demo-tasks", nargs="*", default=["peg-insertion", "square-peg"])
    sp.add_argument("--demo-episodes", type=int, default=3)
    sp.add_argument("--workers", type=int, default=1)
    sc = sub.add_parser("success")
    sc.add_argument("--episodes", type=int, default=100)
    sc.add_argument(
        "--tasks", nargs="*", default=["peg-insertion", "square-peg", "open-drawer", "stack-blocks"]
    )
    sc.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    return speed(args) if args.mode == "speed" else success(args)


if __name__ == "__main__":
    sys.exit(main())
