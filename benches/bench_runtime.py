"""Runtime benchmarks in one run: Zenoh transport (SHM on/off), servo-loop jitter, per-stage keypose latency.

usage: python benches/bench_runtime.py [--checkpoint CKPT] [--out results.json]

Prints a Markdown table (the one in ``benches/runtime.md``) and writes the raw numbers as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

from metadp_deploy.runtime import bench


def _row(name: str, r: dict[str, float]) -> str:
    return f"| {name} | {r['p50']:.3f} | {r['p99']:.3f} | {r['max']:.3f} | {r['n']} |"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", type=Path)
    ap.add_argument("--out", type=Path, default=Path("benches/runtime_results.json"))
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--servo-seconds", type=float, default=20.0)
    args = ap.parse_args()
    load0 = os.getloadavg()
    res: dict[str, object] = {"machine": platform.platform(), "cpus": os.cpu_count(), "load_before": load0}
    res["transport_shm"] = bench.bench_transport(300, shared_memory=True)
    res["transport_noshm"] = bench.bench_transport(300, shared_memory=False)
    res["servo_emulator"] = bench.bench_servo(args.servo_seconds, backend="emulator")
    res["servo_direct"] = bench.bench_servo(args.servo_seconds, backend="direct")
    res["e2e"] = bench.bench_e2e(args.steps, checkpoint=args.checkpoint)
    res["load_after"] = os.getloadavg()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1))
    print("| measurement | p50 ms | p99 ms | max ms | n |\n|---|---|---|---|---|")
    for key in ("transport_shm", "transport_noshm"):
        for name, r in res[key].items():  # type: ignore[attr-defined]
            print(_row(f"{key} {name}", r))
    for key in ("servo_emulator", "servo_direct"):
        s = res[key]
        print(_row(f"{key} frame lateness", s["lateness_ms"]))  # type: ignore[index]
        print(_row(f"{key} cycle compute", s["compute_ms"]))  # type: ignore[index]
    for name, r in res["e2e"].items():  # type: ignore[attr-defined]
        if isinstance(r, dict):
            print(_row(f"e2e {name}", r))
    print(f"load average before/after: {load0} / {res['load_after']}")


if __name__ == "__main__":
    main()
