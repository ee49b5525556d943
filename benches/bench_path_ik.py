"""The IK of a whole straight-line path (``safety.joint_path``): the Python loop against the native batch.

``joint_path(traj, kin, q0, period, native=False)`` samples the trajectory and solves ``URKinematics.solve``
sample by sample in Python (the reference); ``native=True`` samples the poses in one vectorised step and
solves the whole path in one call of the compiled extension (``_pointproc.ur_ik_path``, crate ``urstream``).
Both run on the same motions, interleaved round by round (Python, native, Python, ...) so load drifts hit
both alike: 10, 50 and 150 mm straight lines with a 0.2 rad rotation, sampled at 125 Hz (CB3) and 500 Hz
(e-Series), on the nominal UR3 table and on a calibrated one (millimetres and milliradians off, Newton
refinement on the exact model). Before timing, each motion's two paths are compared (largest joint
difference). ``native IK`` is the native solve alone on poses sampled beforehand; ``sampling`` the
vectorised pose sampling alone (ruckig's profile read once per sample).

The outside reference, on the nominal table (it has no calibrated model): ``ur_analytic_ik`` (C++ through
nanobind, the UR IK package a Python user would pick), ``ur3.inverse_kinematics_closest`` called once per
sample from the previous solution, on flange matrices computed beforehand (so its time is the IK calls alone,
and it makes none of the limit, branch, singularity or jump checks); compared with ``native IK``.

Usage::

    python benches/bench_path_ik.py [--rounds 7] [--json benches/path_ik.json]

Prints a markdown table with the machine line (CPU, cores, load average before and after).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from metadp_deploy.motion import CartesianLimits, URKinematics, plan_linear
from metadp_deploy.motion.ik import UR3_DH
from metadp_deploy.motion.joint_path import sample_times
from metadp_deploy.motion.rotations import pose_to_matrix, quat_from_rotvec, quat_multiply
from metadp_deploy.runtime.safety import joint_path

Q0 = np.array([0.0, -1.7, 1.8, -1.671, -1.5708, 0.0])
DIRECTION = np.array([0.6, -0.4, 0.3]) / np.linalg.norm([0.6, -0.4, 0.3])
ROTATION = np.array([0.1, 0.15, -0.08]) / np.linalg.norm([0.1, 0.15, -0.08]) * 0.2
CALIBRATED = UR3_DH.perturbed(
    d=[0.0004, 0.0021, -0.0013, 0.0008, -0.0006, 0.0003],
    a=[0.0011, -0.0015, 0.0009, 0.0005, -0.0004, 0.0002],
    alpha=[0.0012, -0.0008, 0.0006, 0.002, -0.0011, 0.0],
    theta=[0.0007, -0.0012, -0.003, 0.0015, 0.0009, 0.001],
)


def machine() -> str:
    """``CPU model, N logical CPUs, Python x, numpy y`` of this host."""
    model = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (
        f"{model}, {os.cpu_count()} logical CPUs, Python {platform.python_version()}, numpy {np.__version__}"
    )


def load() -> str:
    return ", ".join(f"{v:.2f}" for v in os.getloadavg())


def _outside_loop(flanges: list[np.ndarray], q0: np.ndarray) -> np.ndarray:
    """ur_analytic_ik's closest solution per flange matrix, each from the previous solution."""
    import ur_analytic_ik

    ik = ur_analytic_ik.ur3.inverse_kinematics_closest
    q = q0
    out = np.empty((len(flanges), 6))
    for i, m in enumerate(flanges):
        q = ik(m, *q)[0]
        out[i] = q
    return out


def _timed(fn: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def run(rounds: int) -> dict[str, Any]:
    cases = []
    for table, dh in (("nominal", UR3_DH), ("calibrated", CALIBRATED)):
        kin = URKinematics("ur3", dh=dh)
        start = kin.forward(Q0)
        for mm in (10, 50, 150):
            goal = start.copy()
            goal[:3] += DIRECTION * mm / 1000
            goal[3:] = quat_multiply(start[3:], quat_from_rotvec(ROTATION))
            traj = plan_linear(start, goal, CartesianLimits())
            for hz in (125, 500):
                period = 1.0 / hz
                ref = joint_path(traj, kin, Q0, period, native=False)
                nat = joint_path(traj, kin, Q0, period, native=True)
                times = sample_times(traj.duration, period)
                poses = traj.sample_poses(times)
                to_base, to_flange = kin._T_base_world, kin._T_tcp_flange
                flanges = [np.ascontiguousarray(to_base @ pose_to_matrix(p) @ to_flange) for p in poses]
                outside = table == "nominal" and _has_outside()
                dq_outside = float("nan")
                if outside:
                    d = _outside_loop(flanges, Q0) - nat.qs
                    dq_outside = float(np.max(np.abs((d + np.pi) % (2 * np.pi) - np.pi)))
                cases.append(
                    {
                        "table": table,
                        "mm": mm,
                        "hz": hz,
                        "samples": int(times.size),
                        "max_dq": float(np.max(np.abs(ref.qs - nat.qs))),
                        "max_dq_outside": dq_outside,
                        "run": {
                            "python": lambda t=traj, k=kin, p=period: joint_path(t, k, Q0, p, native=False),
                            "native": lambda t=traj, k=kin, p=period: joint_path(t, k, Q0, p, native=True),
                            "native_ik": lambda k=kin, x=poses: k.solve_path(x, Q0),
                            "sampling": lambda t=traj, x=times: t.sample_poses(x),
                            **({"outside": lambda f=flanges: _outside_loop(f, Q0)} if outside else {}),
                        },
                        "times": {
                            "python": [],
                            "native": [],
                            "native_ik": [],
                            "sampling": [],
                            **({"outside": []} if outside else {}),
                        },
                    }
                )
    for _ in range(rounds):
        for case in cases:
            for name in case["times"]:
                reps = 1 if name == "python" else 5
                case["times"][name].extend(_timed(case["run"][name]) for _ in range(reps))
    out = []
    for case in cases:
        row = {k: v for k, v in case.items() if k not in ("run", "times")}
        for name, ts in case["times"].items():
            arr = np.asarray(ts) * 1e3
            row[f"{name}_median_ms"] = float(np.median(arr))
            row[f"{name}_min_ms"] = float(arr.min())
        row["ratio_median"] = row["python_median_ms"] / row["native_median_ms"]
        row["ratio_min"] = row["python_min_ms"] / row["native_min_ms"]
        out.append(row)
    return {"rows": out}


def _has_outside() -> bool:
    try:
        import ur_analytic_ik  # noqa: F401
    except ImportError:
        return False
    return True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=7, help="interleaved rounds (default 7)")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args()
    before = load()
    result = run(args.rounds)
    after = load()
    result.update(machine=machine(), load_before=before, load_after=after, rounds=args.rounds)
    print(f"Machine: {result['machine']}; load average {before} before, {after} after.")
    print(f"{args.rounds} interleaved rounds (Python loop once a round, the others 5 times).\n")
    print(
        "| table | line | rate | samples | Python loop ms (median / min) | native ms (median / min) "
        "| ratio (median / min) | native IK alone ms | sampling ms | max \\|Δq\\| rad |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in result["rows"]:
        print(
            f"| {r['table']} | {r['mm']} mm + 0.2 rad | {r['hz']} Hz | {r['samples']} "
            f"| {r['python_median_ms']:.1f} / {r['python_min_ms']:.1f} "
            f"| {r['native_median_ms']:.2f} / {r['native_min_ms']:.2f} "
            f"| {r['ratio_median']:.0f}× / {r['ratio_min']:.0f}× "
            f"| {r['native_ik_median_ms']:.2f} | {r['sampling_median_ms']:.2f} | {r['max_dq']:.1e} |"
        )
    rows = [r for r in result["rows"] if "outside_median_ms" in r]
    if rows:
        print("\nAgainst ur_analytic_ik (nominal table, IK calls alone; medians):\n")
        print(
            "| line | rate | samples | ur_analytic_ik loop ms | native IK ms | ratio "
            "| max \\|Δq\\| rad (mod 2π) |"
        )
        print("|---|---|---|---|---|---|---|")
        for r in rows:
            ratio = r["outside_median_ms"] / r["native_ik_median_ms"]
            print(
                f"| {r['mm']} mm + 0.2 rad | {r['hz']} Hz | {r['samples']} | {r['outside_median_ms']:.2f} "
                f"| {r['native_ik_median_ms']:.2f} | {ratio:.2f}× | {r['max_dq_outside']:.1e} |"
            )
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
