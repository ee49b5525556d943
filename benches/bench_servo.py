"""Servo-loop timing of the UR3 client against the controller emulator (a separate process).

For each rate (125 Hz CB3 / 500 Hz e-Series), CPU load (none / N busy processes beside it) and servo-thread
mode (``block``: wait on the socket; ``fifo``: the same with SCHED_FIFO 50; ``spinfifo``: sleep-then-spin
0.3 ms before the expected frame, with SCHED_FIFO 50), it streams a sine through
:class:`metadp_deploy.robots.ur.UR3` for ``--seconds`` and reports:

- lateness: setpoint send time minus the emulator's send time of the frame it answers (both CLOCK_MONOTONIC,
  the emulator stamps its send time into the frame's ``test_value``), p50 / p99 / max; split into delivery
  (emulator send → the host's servo thread awake with the frame: loopback and scheduling, which the stream
  cannot shorten) and processing (awake → setpoint sent: parse, setpoint, send, the stream's own cost);
- period jitter: |send interval − period|, p99 / max;
- missed periods: host side (frames that arrived while the thread was late, so a period got no fresh
  setpoint) and controller side (servoj cycles without a new setpoint, counted by the emulator); with
  ``--side-by-side`` also the emulator's close frames (frames it sent less than half a period after the
  previous one, after a late cycle of its own: the host then reads two frames in one wake-up however fast it
  is);
- latency from ``servo_joints()`` (a new target reaching the driver) to the first setpoint that carries it,
  for a loop that calls ``wait_state`` then ``servo_joints`` (the target rides the next frame) and for a
  planner in the servo thread (``set_servo_callback``: same frame).

The emulator (kinematic plant, so the numbers are about the client, not PyBullet) runs its control clock and
programs with SCHED_FIFO 60/59, standing in for a real-time controller on its own machine. With a real-time
mode the benchmark's own control loop (the main thread) runs with SCHED_FIFO 45 as well, because it holds the
GIL while it computes a target.

Python against native (``--side-by-side``): the same sine handed to the robot once as a sampled joint
trajectory (:meth:`UR3.servo_trajectory`), streamed by the Python servo thread (``servo_stream="python"``) or
by the Rust thread (``"native"``), interleaved case by case, idle and with policy inference running in the
same process (a torch model forward loop in a thread: ``--inference``); lateness and missed periods as above.

Usage::

    python benches/bench_servo.py                       # 60 s per case, writes benches/ur_results.json
    python benches/bench_servo.py --zero-miss           # 10 minutes at 500 Hz, idle, the goal check
    python benches/bench_servo.py --side-by-side --seconds 60 --out benches/servo_native_results.json
    python benches/bench_servo.py --side-by-side --zero-miss --streams native   # 10 min native, idle
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from metadp_deploy.fileio import atomic_write_text
from metadp_deploy.robots.base import RobotFaultError
from metadp_deploy.robots.ur import UR3, ServoLog, UR3Config
from metadp_deploy.robots.ur.dashboard import DashboardClient

MODES: dict[str, dict[str, Any]] = {
    "block": {"spin_s": 0.0, "realtime_priority": None},
    "fifo": {"spin_s": 0.0, "realtime_priority": 50},
    "spinfifo": {"spin_s": 0.0003, "realtime_priority": 50},
}


class InferenceLoop:
    """A torch model forward loop in a thread of this process, standing in for policy inference: a small
    transformer encoder over 512 tokens of width 120 (the policy's token width), batch 1, ``torch_threads``
    intra-op threads. The thread drops to normal scheduling before it builds the model (it would inherit
    the real-time class of the benchmark's main thread, and a busy SCHED_FIFO thread trips the kernel's
    real-time throttling: 50 ms stalls of every real-time thread). ``passes`` counts forward passes."""

    def __init__(self, torch_threads: int) -> None:
        self.torch_threads = torch_threads
        self.passes = 0
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="inference", daemon=True)

    def _loop(self) -> None:
        import torch

        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        torch.set_num_threads(self.torch_threads)
        torch.manual_seed(0)
        layer = torch.nn.TransformerEncoderLayer(d_model=120, nhead=8, dim_feedforward=240, batch_first=True)
        model = torch.nn.TransformerEncoder(layer, num_layers=4, enable_nested_tensor=False).eval()
        x = torch.randn(1, 512, 120)
        self._ready.set()
        with torch.inference_mode():
            while not self._stop.is_set():
                model(x)
                self.passes += 1

    def __enter__(self) -> InferenceLoop:
        self._thread.start()
        self._ready.wait(timeout=60)
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=10)


def _hog() -> None:
    while True:
        pass


def start_emulator(version: str) -> tuple[subprocess.Popen[str], dict[str, Any]]:
    cmd = [sys.executable, "-m", "metadp_deploy.cli", "-q", "emulate", "ur3", "--json", "--ports", "free"]
    cmd += ["--plant", "kinematic", "--version", version, "--realtime-priority", "60"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line:
        proc.kill()
        raise RuntimeError("emulator did not start")
    return proc, json.loads(line)


def percentiles(x: np.ndarray) -> dict[str, float]:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan"), "n": 0}
    return {
        "p50": float(np.percentile(x, 50)),
        "p99": float(np.percentile(x, 99)),
        "max": float(np.max(x)),
        "n": int(x.size),
    }


def run_case(
    version: str,
    load: int,
    mode: str,
    seconds: float,
    callback: bool,
    stream: str = "python",
    inference: int = 0,
    trajectory: bool = False,
) -> dict[str, Any]:
    rt = MODES[mode]["realtime_priority"] is not None
    if rt:
        # the control loop (this thread) holds the GIL too: keep it in the real-time class below the driver
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(45))
    try:
        return _run_case(version, load, mode, seconds, callback, stream, inference, trajectory)
    finally:
        if rt:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def _run_case(
    version: str,
    load: int,
    mode: str,
    seconds: float,
    callback: bool,
    stream: str,
    inference: int,
    trajectory: bool,
) -> dict[str, Any]:
    proc, ports = start_emulator(version)
    hogs = [mp.Process(target=_hog, daemon=True) for _ in range(load)]
    for h in hogs:
        h.start()
    try:
        cfg = UR3Config(
            realtime_port=ports["realtime"],
            primary_port=ports["primary"],
            secondary_port=ports["secondary"],
            dashboard_port=ports["dashboard"],
            gripper=False,
            read_timeout_ms=100,
            servo_stream=stream,
            servo_storm_late=0,  # measure the misses, do not hold on them
            **MODES[mode],
        )
        dash = DashboardClient("127.0.0.1", ports["dashboard"])
        dash.connect()
        loadavg = os.getloadavg()[0]
        infer = InferenceLoop(inference) if inference else contextlib.nullcontext()
        # inference starts (and loads its model) before the robot connects, as a deployment loads its policy
        with infer, UR3(cfg) as robot:
            robot.servo_log = ServoLog(int((seconds + 5.0) / robot.period))  # the whole case, no wrap-around
            q0 = robot.read_state().q.copy()
            amp = np.array([0.3, 0.15, 0.15, 0.3, 0.3, 0.3])
            k = 0

            def target(k: int) -> np.ndarray:
                out: np.ndarray = q0 + amp * np.sin(1.0 * k * robot.period)
                return out

            aborted = ""
            if trajectory:
                # the whole case as one sampled joint path (100 Hz knots, sampled at the period by the stream)
                knots = np.arange(0.0, seconds + 4.0, 0.01)
                path = q0 + np.outer(np.sin(1.0 * knots), amp)
                try:
                    robot.servo_trajectory(knots, path)
                except RobotFaultError as exc:  # the stream broke before the motion started
                    aborted = f"at the start: {exc}"
            elif callback:

                def planner(_state: object) -> np.ndarray:
                    nonlocal k
                    k += 1
                    return target(k)

                robot.set_servo_callback(planner)
            warmup_end = time.monotonic() + 2.0
            reset = False
            end = warmup_end + seconds
            t_start = time.monotonic()
            while not aborted and time.monotonic() < end:
                try:
                    if trajectory:  # the stream runs the path on its own: only watch the program
                        time.sleep(0.05)
                        if not robot.program_active:
                            raise RobotFaultError(robot.program_end_reason)
                    else:
                        robot.wait_state(timeout=1.0)
                        if not callback:
                            k += 1
                            robot.servo_joints(target(k))
                        elif not robot.program_active:
                            raise RobotFaultError(robot.program_end_reason)
                except RobotFaultError as exc:  # the stream broke (e.g. the program's read timeout)
                    aborted = f"after {time.monotonic() - t_start:.1f} s: {exc}"
                    break
                if not reset and time.monotonic() >= warmup_end:
                    robot.servo_log.clear()
                    dash.command("emulator reset stats")
                    reset = True
            if callback:
                robot.set_servo_callback(None)
            log = robot.servo_log.arrays()
            passes = infer.passes if isinstance(infer, InferenceLoop) else 0
            ctl_stats = json.loads(dash.command("emulator stats"))
        dash.close()
    finally:
        for h in hogs:
            h.terminate()
        proc.terminate()
        proc.wait(timeout=10)
    period = 0.008 if version.startswith("3") else 0.002
    send = log["send"]
    lateness = send - log["frame_time"]
    # lateness = delivery (the emulator's send → the host's wake-up with the frame: loopback, scheduling) +
    # processing (wake-up → setpoint sent: parse, setpoint, send; what the stream itself costs)
    delivery = log["recv"] - log["frame_time"]
    processing = send - log["recv"]
    intervals = np.diff(send[np.isfinite(send)])
    jitter = np.abs(intervals - period)
    host_missed = int(np.nansum(log["batch"] - 1) + np.sum(~np.isfinite(send)))
    return {
        "version": version,
        "rate_hz": 1.0 / period,
        "load_procs": load,
        "mode": mode,
        "callback": callback,
        "stream": stream,
        "drive": "trajectory" if trajectory else ("callback" if callback else "servo_joints"),
        "inference_threads": inference,
        "inference_passes_per_s": passes / seconds if inference else 0.0,
        "seconds": seconds,
        "cycles": int(send.size),
        "loadavg_1min_before": loadavg,
        "lateness_ms": {k_: v * 1e3 if k_ != "n" else v for k_, v in percentiles(lateness).items()},
        "delivery_ms": {k_: v * 1e3 if k_ != "n" else v for k_, v in percentiles(delivery).items()},
        "processing_ms": {k_: v * 1e3 if k_ != "n" else v for k_, v in percentiles(processing).items()},
        "jitter_ms": {k_: v * 1e3 if k_ != "n" else v for k_, v in percentiles(jitter).items()},
        "latency_ms": {k_: v * 1e3 if k_ != "n" else v for k_, v in percentiles(log["latency"]).items()},
        "host_missed_periods": host_missed,
        "controller_missed_servo_cycles": int(ctl_stats["missed_servo_cycles"]),
        "controller_cycles": int(ctl_stats["cycles"]),
        "controller_overruns": int(ctl_stats["overruns"]),
        "controller_close_frames": int(ctl_stats["close_frames"]),
        "aborted": aborted,
    }


def side_row(r: dict[str, Any]) -> str:
    la, de, pr = r["lateness_ms"], r["delivery_ms"], r["processing_ms"]
    infer = f"{r['inference_passes_per_s']:.1f}/s" if r["inference_threads"] else "–"
    return (
        f"| {r['stream']} | {r['mode']} | {infer} | {la['p50']:.3f} / {la['p99']:.3f} / {la['max']:.2f} | "
        f"{de['p50']:.3f} / {de['p99']:.3f} | {pr['p50']:.3f} / {pr['p99']:.3f} | "
        f"{r['jitter_ms']['p99']:.3f} | {r['host_missed_periods']} ({r['controller_close_frames']}) | "
        f"{r['controller_missed_servo_cycles']} "
        f"/ {r['controller_cycles']} | {r['loadavg_1min_before']:.1f} |"
        + (f" ABORTED {r['aborted']}" if r["aborted"] else "")
    )


SIDE_HEADER = (
    "| stream | mode | inference | lateness p50/p99/max ms | delivery p50/p99 ms | processing p50/p99 ms | "
    "jitter p99 ms | host missed (emulator close frames) | ctrl missed / cycles | loadavg |\n"
    "|---|---|---|---|---|---|---|---|---|---|"
)


def row(r: dict[str, Any]) -> str:
    la, ji, lt = r["lateness_ms"], r["jitter_ms"], r["latency_ms"]
    return (
        f"| {r['rate_hz']:.0f} Hz | {r['load_procs']} | {r['mode']}{' +cb' if r['callback'] else ''} | "
        f"{la['p50']:.3f} / {la['p99']:.3f} / {la['max']:.2f} | {ji['p99']:.3f} / {ji['max']:.2f} | "
        f"{lt['p50']:.3f} / {lt['p99']:.3f} | {r['host_missed_periods']} | "
        f"{r['controller_missed_servo_cycles']} "
        f"/ {r['controller_cycles']} | {r['loadavg_1min_before']:.1f} |"
        + (f" ABORTED {r['aborted']}" if r["aborted"] else "")
    )


HEADER = (
    "| rate | load procs | mode | lateness p50/p99/max ms | jitter p99/max ms | target→setpoint latency "
    "p50/p99 ms | host missed | ctrl missed / cycles | loadavg |\n|---|---|---|---|---|---|---|---|---|"
)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--seconds", type=float, default=60.0, help="measured seconds per case (after 2 s warm-up)"
    )
    ap.add_argument("--rates", default="125,500", help="comma list of 125 and/or 500")
    ap.add_argument("--loads", default="0,1", help="comma list of busy-process counts beside the client")
    ap.add_argument("--modes", default="block,spinfifo", help=f"comma list of {list(MODES)}")
    ap.add_argument(
        "--callback", action="store_true", help="also run each case with the planner in the servo thread"
    )
    ap.add_argument("--zero-miss", action="store_true", help="10 minutes at 500 Hz, idle, mode spinfifo")
    ap.add_argument(
        "--side-by-side",
        action="store_true",
        help="500 Hz, the sine as one trajectory, each --streams interleaved, idle and with inference",
    )
    ap.add_argument("--streams", default="python,native", help="with --side-by-side: python and/or native")
    ap.add_argument(
        "--inference", type=int, default=1, help="with --side-by-side: torch threads of the inference loop"
    )
    ap.add_argument("--rounds", type=int, default=1, help="with --side-by-side: repeat the interleaved cases")
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("ur_results.json"))
    args = ap.parse_args()
    cases: list[tuple[Any, ...]] = []
    if args.side_by_side:
        streams = [x.strip() for x in args.streams.split(",")]
        seconds = 600.0 if args.zero_miss else args.seconds
        infer_cases = [0] if args.zero_miss else [0, args.inference]
        for _ in range(args.rounds):
            for mode in args.modes.split(","):
                for inference in infer_cases:
                    for stream in streams:
                        cases.append(("5.9", 0, mode.strip(), seconds, False, stream, inference, True))
    elif args.zero_miss:
        cases = [("5.9", 0, "spinfifo", 600.0, False)]
    else:
        for rate in args.rates.split(","):
            version = {"125": "3.14", "500": "5.9"}[rate.strip()]
            for load in (int(x) for x in args.loads.split(",")):
                for mode in args.modes.split(","):
                    cases.append((version, load, mode.strip(), args.seconds, False))
                    if args.callback:
                        cases.append((version, load, mode.strip(), args.seconds, True))
    results = []
    fmt = side_row if args.side_by_side else row
    for case in tqdm(cases, desc="servo bench", unit="case"):
        results.append(run_case(*case))
        tqdm.write(fmt(results[-1]))
        machine = {"uname": " ".join(os.uname()), "cpus": os.cpu_count(), "loadavg": os.getloadavg()}
        atomic_write_text(args.out, json.dumps({"machine": machine, "results": results}, indent=1))
    header = SIDE_HEADER if args.side_by_side else HEADER
    sys.stdout.write(header + "\n" + "\n".join(fmt(r) for r in results) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
