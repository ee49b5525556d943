"""Per-cycle compute of the driver's servo loop during straight-line motions: this tree against a baseline
revision (any git revision, given with ``--baseline``).

The baseline solved IK in every cycle; this tree streams the joint path the safety check solved when it
accepted the target. Both run the same job in their own process: a UR3 controller emulator (kinematic plant,
real-time clock, loopback; a process of its own, this tree's) driven through the project's UR3 client by
:class:`DriverCore`, back-and-forth
8 cm moves; the driver's ``stats.cycle_times`` (the compute after ``wait_state`` returned, so the robot's own
pacing is not in it) is kept for the cycles of the motions only. Workers alternate (baseline, tree, baseline,
...) so load drifts hit both alike. A second table times the per-cycle call itself in this tree:
``kin.solve`` of the trajectory sample (what the baseline did) against ``JointPath.at``.

Usage::

    python benches/bench_driver_cycle.py --baseline <rev> [--rounds 3] [--moves 8]

Writes ``benches/driver_cycle.json`` and prints a markdown table (with ``uptime``'s load).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def _worker(moves: int, ports: dict[str, int]) -> dict[str, Any]:
    from metadp_deploy.robots.ur.ur3 import UR3, UR3Config
    from metadp_deploy.runtime.driver import DriverConfig, DriverCore
    from metadp_deploy.runtime.embedded import kinematics_for_robot
    from metadp_deploy.runtime.messages import MotionStatus, MotionTarget, Sequencer

    samples: list[float] = []
    config = UR3Config(
        host="127.0.0.1",
        realtime_port=ports["realtime"],
        primary_port=ports["primary"],
        secondary_port=ports["secondary"],
        dashboard_port=ports["dashboard"],
        gripper=False,
        stale_periods=60.0,
        read_timeout_ms=200,
    )
    robot = UR3(config)
    robot.connect()
    statuses: list[MotionStatus] = []
    # On a loaded host the emulator's arm can lag the setpoints by more than the default 5 cm tracking
    # limit, which would stop the benchmark.
    cfg = DriverConfig(tracking_limit=0.3)
    core = DriverCore(robot, kinematics_for_robot(robot), cfg, on_status=statuses.append)
    seq = Sequencer("controller")
    for role in core.config.safety.watched_roles:
        core.heartbeat(role)
    core.start()
    try:
        core.wait_connected(5.0)
        home = robot.read_state().tcp_pose.copy()
        for k in range(moves):
            goal = home.copy()
            goal[:3] += (0.06, -0.04, 0.03) if k % 2 == 0 else (0.0, 0.0, 0.0)
            statuses.clear()
            core.stats.cycle_times.clear()
            st = core.submit(seq.stamp(MotionTarget(target_id=k + 1, pose=goal, gripper_open=True)))
            if st.state != "accepted":
                raise RuntimeError(f"target refused: {st.reason}")
            deadline = time.monotonic() + 20.0
            while not any(s.state in ("arrived", "holding", "fault") for s in statuses):
                if time.monotonic() > deadline:
                    raise RuntimeError("motion did not finish")
                for role in core.config.safety.watched_roles:
                    core.heartbeat(role)
                time.sleep(0.02)
            samples.extend(core.stats.cycle_times)
    finally:
        core.close()
        robot.disconnect()
    arr = np.asarray(samples) * 1e6
    return {
        "cycles": int(arr.size),
        "p50_us": float(np.percentile(arr, 50)),
        "p99_us": float(np.percentile(arr, 99)),
        "max_us": float(arr.max()),
        "mean_us": float(arr.mean()),
    }


def _calls() -> dict[str, float]:
    """Per-call cost in this tree: the baseline's per-cycle IK against reading the path."""
    import timeit

    from metadp_deploy.motion import CartesianLimits, URKinematics, plan_linear
    from metadp_deploy.runtime.safety import joint_path

    kin = URKinematics("ur3")
    q0 = np.array([0.0, -1.7, 1.8, -1.671, -1.5708, 0.0])
    start = kin.forward(q0)
    goal = start.copy()
    goal[:3] += (0.06, -0.04, 0.03)
    traj = plan_linear(start, goal, CartesianLimits())
    path = joint_path(traj, kin, q0, 0.008)
    k = len(path.times) // 2
    t, q_prev = float(path.times[k]), path.qs[k - 1]
    n = 2000
    solve = timeit.timeit(lambda: kin.solve(traj.sample(t).pose, q_prev), number=n) / n
    at = timeit.timeit(lambda: path.at(t), number=n) / n
    plan = timeit.timeit(lambda: joint_path(traj, kin, q0, 0.008), number=5) / 5
    return {
        "solve_us": solve * 1e6,
        "path_at_us": at * 1e6,
        "samples": len(path.times),
        "plan_ms": plan * 1e3,
    }


def _export(rev: str, dest: Path) -> Path:
    """The ``python/`` tree of git revision ``rev`` under ``dest`` (with this tree's native extension)."""
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", rev, "python"], check=True, capture_output=True
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    for so in (ROOT / "python" / "metadp_deploy").glob("_pointproc*.so"):
        shutil.copy2(so, dest / "python" / "metadp_deploy" / so.name)
    return dest / "python"


def _run(src: Path, moves: int, attempts: int = 3) -> dict[str, Any]:
    """One worker on the package at ``src`` against a fresh emulator; a run that a stall of the loaded host
    ended (the control program's 200 ms read timeout) is run again, up to ``attempts`` times in all."""
    errors: list[str] = []
    for _ in range(attempts):
        try:
            result = _run_once(src, moves)
        except RuntimeError as exc:
            errors.append(str(exc).splitlines()[-1])
            continue
        result["failed_attempts"] = errors
        return result
    raise RuntimeError(f"worker on {src} failed {attempts} times: {errors}")


def _run_once(src: Path, moves: int) -> dict[str, Any]:
    """One worker on the package at ``src``, against a fresh emulator process (this tree's)."""
    emu_cmd = [sys.executable, "-m", "metadp_deploy.cli", "-q", "emulate", "ur3", "--json", "--ports", "free"]
    emu_cmd += ["--plant", "kinematic"]
    tree_env = {**os.environ, "PYTHONPATH": str(ROOT / "python")}
    emu = subprocess.Popen(emu_cmd, stdout=subprocess.PIPE, text=True, env=tree_env)
    try:
        if emu.stdout is None or not (line := emu.stdout.readline()):
            raise RuntimeError("emulator did not start")
        ports = json.loads(line)
        proc = subprocess.run(
            [sys.executable, __file__, "--worker", "--moves", str(moves), "--ports", json.dumps(ports)],
            env={**os.environ, "PYTHONPATH": str(src)},
            capture_output=True,
            text=True,
            cwd=tempfile.gettempdir(),
        )
    finally:
        emu.terminate()
        emu.wait(10)
    if proc.returncode != 0:
        raise RuntimeError(f"worker on {src} failed:\n{proc.stderr[-3000:]}")
    result: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", help="git revision to compare against (its python/ tree)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--moves", type=int, default=8)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--ports", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(_worker(args.moves, json.loads(args.ports))))
        return
    if not args.baseline:
        ap.error("--baseline REV is required")
    load_before = os.getloadavg()
    rows: dict[str, list[dict[str, Any]]] = {"baseline": [], "tree": []}
    with tempfile.TemporaryDirectory() as tmp:
        base_src = _export(args.baseline, Path(tmp))
        for _ in range(args.rounds):
            rows["baseline"].append(_run(base_src, args.moves))
            rows["tree"].append(_run(ROOT / "python", args.moves))
    calls = _calls()
    load_after = os.getloadavg()
    result = {
        "baseline": args.baseline,
        "rows": rows,
        "calls": calls,
        "loadavg_before": load_before,
        "loadavg_after": load_after,
        "uptime": subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip(),
    }
    (ROOT / "benches" / "driver_cycle.json").write_text(json.dumps(result, indent=2) + "\n")

    def med(name: str, key: str) -> float:
        return float(np.median([r[key] for r in rows[name]]))

    print(f"load average {load_before[0]:.2f} before, {load_after[0]:.2f} after ({result['uptime']})\n")
    print("| driver cycle compute during motions | p50 µs | p99 µs | max µs | mean µs | cycles | reruns |")
    print("|---|---|---|---|---|---|---|")
    labels = (("baseline", f"IK every cycle ({args.baseline})"), ("tree", "precomputed path (this tree)"))
    for name, label in labels:
        cycles = sum(r["cycles"] for r in rows[name])
        retried = sum(len(r["failed_attempts"]) for r in rows[name])
        print(
            f"| {label} | {med(name, 'p50_us'):.0f} | {med(name, 'p99_us'):.0f} | "
            f"{med(name, 'max_us'):.0f} | {med(name, 'mean_us'):.0f} | {cycles} | {retried} |"
        )
    ratio = med("baseline", "p50_us") / med("tree", "p50_us")
    print(f"| ratio baseline / tree (p50) | {ratio:.1f}× | | | | | |")
    print(
        f"\nper call: kin.solve {calls['solve_us']:.0f} µs, JointPath.at {calls['path_at_us']:.1f} µs; "
        f"joint_path of a {calls['samples']}-sample motion {calls['plan_ms']:.1f} ms (once, at submit)"
    )


if __name__ == "__main__":
    main()
