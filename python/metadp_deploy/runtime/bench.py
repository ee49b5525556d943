"""Runtime benchmarks: per-stage latency of a keypose step, Zenoh transport latency, servo-loop jitter.

Used by ``metadp-deploy bench e2e|transport|servo`` and ``benches/bench_runtime.py``. All numbers are
wall-clock
measurements on this host; report them with the machine and its load.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["bench_e2e", "bench_servo", "bench_transport", "percentiles"]


def percentiles(samples: list[float] | np.ndarray, scale: float = 1e3) -> dict[str, float]:
    """``{p50, p99, max, n}`` of ``samples`` × ``scale`` (default: seconds → milliseconds)."""
    arr = np.asarray(samples, dtype=np.float64) * scale
    if arr.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan"), "n": 0}
    return {
        "p50": float(np.percentile(arr, 50)),
        "p99": float(np.percentile(arr, 99)),
        "max": float(arr.max()),
        "n": int(arr.size),
    }


def bench_transport(n: int = 300, *, shared_memory: bool = True) -> dict[str, dict[str, float]]:
    """One-way latency (ms) between two Zenoh sessions on loopback: a 640×480 RGB-D frame and a target.

    Sender and receiver are in one process (one clock), in two sessions linked over TCP on 127.0.0.1; each
    message is encoded, sent, received, decoded and validated. Paced at 30 Hz (frames) and 200 Hz (targets).
    """
    from metadp_deploy.runtime.messages import CameraFrame, MotionTarget, Receiver, Sequencer
    from metadp_deploy.runtime.session import SessionConfig, free_port, open_session

    p0, p1 = free_port(), free_port()
    a = open_session(SessionConfig(listen=(f"tcp/127.0.0.1:{p0}",), shared_memory=shared_memory))
    b = open_session(
        SessionConfig(
            listen=(f"tcp/127.0.0.1:{p1}",), connect=(f"tcp/127.0.0.1:{p0}",), shared_memory=shared_memory
        )
    )
    rng = np.random.default_rng(0)
    frame = CameraFrame(
        camera="front",
        rgb=rng.integers(0, 255, (480, 640, 3), dtype=np.uint8),
        depth=rng.integers(300, 2000, (480, 640), dtype=np.uint16),
        depth_scale=0.001,
        K=np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]]),
        T_world_cam=np.eye(4),
        t_capture=0.0,
    )
    target = MotionTarget(target_id=1, pose=np.array([0.3, 0, 0.2, 0, 0, 0, 1.0]), gripper_open=True)
    out: dict[str, dict[str, float]] = {}
    try:
        for name, msg, kind, rate in (
            ("frame_1.2MB", frame, CameraFrame, 30.0),
            ("keypose", target, MotionTarget, 200.0),
        ):
            rx = Receiver(kind)
            lat: list[float] = []
            got = threading.Event()
            t_sent = [0.0]

            def cb(
                sample: Any,
                rx: Receiver = rx,
                lat: list[float] = lat,
                got: threading.Event = got,
                t_sent: list[float] = t_sent,
            ) -> None:
                if rx.accept(sample.payload.to_bytes()) is not None:
                    lat.append(time.perf_counter() - t_sent[0])
                    got.set()

            key = f"bench/{name}"
            sub = b.declare_subscriber(key, cb)
            pub = a.declare_publisher(key)
            time.sleep(0.3)
            seq = Sequencer("bench")
            for _ in range(n):
                got.clear()
                if isinstance(msg, CameraFrame):
                    msg.t_capture = time.time()
                t_sent[0] = time.perf_counter()
                pub.put(seq.encode(msg))
                got.wait(1.0)
                time.sleep(1.0 / rate)
            sub.undeclare()
            pub.undeclare()
            out[name] = percentiles(lat)
    finally:
        b.close()
        a.close()
    return out


def bench_servo(seconds: float = 10.0, *, backend: str = "emulator") -> dict[str, Any]:
    """Servo-loop jitter (ms) of :class:`~metadp_deploy.runtime.driver.DriverCore` on the twin UR3, 125 Hz.

    ``backend="emulator"``: the twin behind the UR emulator, through the UR socket client (frames clocked by
    the emulator); ``"direct"``: the twin robot paced by the wall clock. The arm runs back-and-forth keypose
    motions meanwhile. Reports the frame-interval lateness (interval − period) and the loop's compute time per
    cycle, plus the number of late frames.
    """
    from metadp_deploy.runtime.deployment import build_driver_core
    from metadp_deploy.runtime.driver import DriverConfig
    from metadp_deploy.runtime.messages import MotionTarget, Sequencer
    from metadp_deploy.runtime.safety import SafetyConfig

    closers: list[Callable[[], None]] = []
    try:
        robot: Any
        if backend == "emulator":
            from metadp_deploy.robots.ur import UR3
            from metadp_deploy.sim.ur_emulator.emulator import EmulatorConfig, EmulatorPorts, UREmulator

            emu = UREmulator(EmulatorConfig(ports=EmulatorPorts.free()))
            emu.start()
            closers.append(emu.close)
            robot = UR3(emu.client_config())
        else:
            from metadp_deploy.sim.robots import SimUR3

            robot = SimUR3(realtime=True)
        robot.connect()
        closers.append(robot.disconnect)
        robot.wait_state()
        core = build_driver_core(robot, DriverConfig(safety=SafetyConfig(watched_roles=())))
        core.start()
        closers.append(core.close)
        time.sleep(0.2)
        core.stats.lateness.clear()
        core.stats.cycle_times.clear()
        seq = Sequencer("controller")
        home = core.kin.forward(robot.read_state().q)
        t_end = time.monotonic() + seconds
        sign = 1.0
        moves = 0
        while time.monotonic() < t_end:
            goal = home.copy()
            goal[1] += sign * 0.08
            sign = -sign
            st = core.submit(seq.stamp(MotionTarget(target_id=moves, pose=goal, gripper_open=True)))
            if st.state != "accepted":
                break
            core.wait_idle(max(0.0, t_end - time.monotonic()) + 5.0)
            moves += 1
        lat = np.asarray(core.stats.lateness)
        period = core.period
        return {
            "backend": backend,
            "rate_hz": 1.0 / period,
            "cycles": len(lat),
            "moves": moves,
            "lateness_ms": percentiles(lat),
            "compute_ms": percentiles(core.stats.cycle_times),
            "late_frames": int(np.sum(lat > period)),
        }
    finally:
        for close in reversed(closers):
            close()


E2E_STAGES = ("camera", "preprocessing", "policy", "plan", "ik", "submit", "first_setpoint")


def bench_e2e(
    steps: int = 20,
    *,
    checkpoint: Path | None = None,
    denoise_steps: int = 0,
    threads: int = 0,
    samples: int = 0,
) -> dict[str, Any]:
    """Frame → first setpoint on the twin UR3 (peg-insertion) with a checkpoint: p50/p99 (ms) per stage
    over ``steps`` keyposes, and the total from a frame in hand to the first setpoint.

    Stages:

    - ``camera``: render one twin RGB-D frame per camera and wrap it as a ``CameraFrame`` message. Not in
      the total (a real camera delivers frames at its own rate); it runs while the arm is at rest, after
      the previous motion settled, so it is never on the critical path of a step;
    - ``preprocessing``: ``MetaDPPredictor.observe`` (the checkpoint's crop/resize, world point maps, RGB
      CHW: ``observation.observation_inputs``, one native call for all cameras);
    - ``policy``: ``MetaDPPredictor.infer`` (``MetaDPPolicy.predict`` on this host's device: input checks,
      workspace normalisation, scene encoding, the denoising chain);
    - ``plan`` / ``ik``: the driver's straight-line ruckig plan and the IK of its whole path at the servo
      rate (``safety.joint_path``), timed apart on the same target just before it is submitted;
    - ``submit``: ``DriverCore.submit`` as it runs in the step (every safety check, the plan, the IK of
      the path, the joint speed/acceleration checks);
    - ``first_setpoint``: target accepted → the servo loop's first setpoint of the motion (its ``moving``
      status);
    - ``total``: frame in hand (after ``camera``) → first setpoint, measured end to end (preprocessing +
      policy + target + submit + first setpoint).

    ``threads``: torch's intra-op threads for the policy (0: torch's default, one per core). On a loaded
    2-core host one thread is much faster than two (the threads wait for each other at every op).

    The target is a reachable 5 cm move from the current pose (the checkpoint's keypose is computed and
    timed, but on the twin it may lie out of reach of a straight line), so every step runs the full plan.
    """
    import torch

    from metadp_deploy.cameras.base import to_message
    from metadp_deploy.cameras.twin import TwinCamera
    from metadp_deploy.motion import plan_linear
    from metadp_deploy.policy.api import MetaDPPolicy
    from metadp_deploy.runtime.deployment import build_driver_core, default_checkpoint
    from metadp_deploy.runtime.driver import DriverConfig
    from metadp_deploy.runtime.messages import MotionStatus, MotionTarget, PredictRequest, Sequencer
    from metadp_deploy.runtime.predictor import MetaDPPredictor
    from metadp_deploy.runtime.safety import SafetyConfig, joint_path
    from metadp_deploy.sim.env import TwinEnv

    if threads < 0:
        raise ValueError(f"threads: expected >= 0 (0: torch's default), got {threads}")
    if threads:
        torch.set_num_threads(threads)
    policy = MetaDPPolicy.from_checkpoint(checkpoint or default_checkpoint())
    pred = MetaDPPredictor(policy)
    env = TwinEnv("peg-insertion", robot="sim-ur3")
    lock = threading.RLock()
    rows: dict[str, list[float]] = {k: [] for k in (*E2E_STAGES, "total")}
    safety = SafetyConfig(watched_roles=())
    try:
        instructions = env.reset(0)
        env.robot.wait_state()
        cams = [TwinCamera(c, lock=lock, rng=np.random.default_rng(0)) for c in env.cameras]
        moving = threading.Event()
        t_moving = [0.0]

        def on_status(s: MotionStatus) -> None:
            if s.state == "moving" and not moving.is_set():
                t_moving[0] = time.perf_counter()
                moving.set()

        core = build_driver_core(env.robot, DriverConfig(safety=safety), robot_lock=lock)
        core.on_status = on_status
        core.start()
        seq = Sequencer("controller")
        labels = [env.task.stage_label(i) for i in range(3)]
        for i in range(-1, steps):  # step -1 warms up (first-call allocations), not recorded
            t0 = time.perf_counter()
            frames = {}
            for c in cams:
                f = to_message(c.read())
                f.seq = i + 1
                frames[c.name] = f
            state = env.robot.read_state()
            t1 = time.perf_counter()  # the frame is in hand
            obs = pred.observe(frames)
            t2 = time.perf_counter()
            req = PredictRequest(
                meta_label=labels[i % 3],
                instruction=instructions[0],
                ee_pose=state.tcp_pose,
                ee_open=1.0,
                steps=denoise_steps,
                seed=i,
                samples=samples,
            )
            pred.infer(obs, req)
            t3 = time.perf_counter()
            goal = state.tcp_pose.copy()
            goal[2] += 0.05 if i % 2 == 0 else -0.05
            # The plan and the IK apart, on the same target (not part of the step's critical path).
            q_now = state.q
            traj = plan_linear(core.kin.forward(q_now), goal, safety.limits)
            t_plan = time.perf_counter()
            joint_path(traj, core.kin, q_now, core.period)
            t_ik = time.perf_counter()
            moving.clear()
            t4 = time.perf_counter()
            st = core.submit(seq.stamp(MotionTarget(target_id=i, pose=goal, gripper_open=True)))
            t5 = time.perf_counter()
            if st.state != "accepted":
                raise RuntimeError(f"bench target refused: {st.reason}")
            if not moving.wait(5.0):
                raise RuntimeError("the servo loop did not start the motion within 5 s")
            t6 = t_moving[0]
            core.wait_idle(20.0)
            if i < 0:
                continue
            rows["camera"].append(t1 - t0)
            rows["preprocessing"].append(t2 - t1)
            rows["policy"].append(t3 - t2)
            rows["plan"].append(t_plan - t3)
            rows["ik"].append(t_ik - t_plan)
            rows["submit"].append(t5 - t4)
            rows["first_setpoint"].append(t6 - t5)
            rows["total"].append((t6 - t1) - (t4 - t3))  # without the apart timing of plan and IK
        core.close()
    finally:
        env.close()
    out: dict[str, Any] = {k: percentiles(v) for k, v in rows.items()}
    out["policy_device"] = str(policy.device)
    out["image_size"] = list(pred.image_size)
    out["cameras"] = list(pred.camera_names)
    out["denoise_steps"] = denoise_steps or "checkpoint"
    out["samples"] = samples or pred.samples
    out["torch_threads"] = torch.get_num_threads()
    return out
