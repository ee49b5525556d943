"""``metadp-deploy bench``: runtime benchmarks (``e2e`` step latency, ``transport``, ``servo`` jitter)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from metadp_deploy.commands.options import (
    add_denoise_steps,
    add_json,
    add_samples,
    denoise_steps_problem,
    samples_problem,
)

HELP = "benchmark the runtime: e2e (per-stage keypose latency), transport (Zenoh), servo (loop jitter)"


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("what", choices=("e2e", "transport", "servo"), help="which benchmark")
    parser.add_argument("--keyposes", type=int, default=20, help="e2e: keyposes to time (default 20)")
    parser.add_argument("--checkpoint", type=Path, help="e2e: checkpoint (default: the packaged one)")
    add_denoise_steps(parser, "e2e: denoising steps per keypose")
    add_samples(parser)
    parser.add_argument(
        "--threads", type=int, default=0, help="e2e: torch threads for the policy (default 0: torch's)"
    )
    parser.add_argument(
        "--messages", type=int, default=300, help="transport: messages per kind (default 300)"
    )
    parser.add_argument("--no-shm", action="store_true", help="transport: shared memory off")
    parser.add_argument("--seconds", type=float, default=10.0, help="servo: duration (default 10 s)")
    parser.add_argument(
        "--backend", choices=("emulator", "direct"), default="emulator", help="servo: robot backend"
    )
    add_json(parser, "the result")


def _table(result: dict[str, object]) -> str:
    lines = [f"{'stage':<16} {'p50 ms':>9} {'p99 ms':>9} {'max ms':>9} {'n':>5}"]
    for key, val in result.items():
        if isinstance(val, dict) and "p50" in val:
            lines.append(f"{key:<16} {val['p50']:>9.3f} {val['p99']:>9.3f} {val['max']:>9.3f} {val['n']:>5}")
        else:
            lines.append(f"{key:<16} {val}")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    from metadp_deploy.commands import UsageError
    from metadp_deploy.runtime import bench

    problems = [
        f"--{name.replace('_', '-')}: expected a positive number, got {getattr(args, name)}"
        for name in ("keyposes", "messages", "seconds")
        if not getattr(args, name) > 0
    ]
    if (problem := denoise_steps_problem(args.denoise_steps)) is not None:
        problems.append(problem)
    if (problem := samples_problem(args.samples)) is not None:
        problems.append(problem)
    if args.threads < 0:
        problems.append(f"--threads: expected >= 0 (0: torch's default), got {args.threads}")
    if problems:
        raise UsageError("; ".join(problems))
    result: dict[str, object]
    if args.what == "e2e":
        result = bench.bench_e2e(
            args.keyposes,
            checkpoint=args.checkpoint,
            denoise_steps=args.denoise_steps,
            threads=args.threads,
            samples=args.samples,
        )
    elif args.what == "transport":
        result = dict(bench.bench_transport(args.messages, shared_memory=not args.no_shm))
    else:
        result = bench.bench_servo(args.seconds, backend=args.backend)
    sys.stdout.write(_table(result) + "\n")
    if args.json:
        sys.stdout.write(json.dumps(result) + "\n")
    return 0
