"""``metadp-deploy run``: run MetaDP episodes on the twin (all nodes in one process) or on a real arm.

Exit status: 0 when the run completed, failed episodes included (each episode's outcome is in the summary);
3 when the run ended early on a fault it could not recover from (the summary and the ``--json`` line are still
printed, with ``"stopped"`` saying why); 1 for set-up errors (bad arguments, no checkpoint, nothing to
connect to: the CLI's error message, no summary; 2 for arguments argparse refuses).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import statistics
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from metadp_deploy.commands import UsageError, options

HELP = "run MetaDP episodes: camera → policy → straight-line motions, on the twin or a real robot"

logger = logging.getLogger(__name__)

ROBOTS = ("sim-ur3", "sim-panda", "ur3", "panda")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        type=Path,
        metavar="DEPLOY.toml",
        help="deployment file (robot, safety, cameras, policy, run; configs/*.toml); flags override it",
    )
    parser.add_argument(
        "--robot", choices=ROBOTS, default="sim-ur3", help="robot (default: sim-ur3, the twin)"
    )
    parser.add_argument("--host", help="robot controller IP (ur3, panda)")
    parser.add_argument(
        "--camera",
        action="append",
        default=[],
        metavar="NAME=SERIAL",
        help="real robot: a RealSense camera (repeatable)",
    )
    parser.add_argument("--calibration", type=Path, help="real robot: hand-eye calibration file or folder")
    parser.add_argument(
        "--task", help="twin task (default: peg-insertion for sim-ur3, square-peg for sim-panda)"
    )
    parser.add_argument("--instruction", help="language instruction (default: the task's first)")
    parser.add_argument("--episodes", type=int, default=1, help="number of episodes (default 1)")
    options.add_seed(parser, options.EVAL_SEED, "first scene seed; episode i uses seed + i")
    parser.add_argument(
        "--checkpoint", type=Path, help="MetaDP checkpoint folder (default: the one packaged for --robot)"
    )
    parser.add_argument(
        "--policy",
        choices=("metadp", "expert"),
        default="metadp",
        help="metadp (the checkpoint) or expert (the twin's scripted expert, a reference run)",
    )
    options.add_denoise_steps(parser)
    options.add_samples(parser)
    parser.add_argument(
        "--max-keyposes", type=int, default=25, help="keyposes per episode at most (default 25)"
    )
    options.add_device(parser)
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="twin: pace it by the wall clock (default: lock-step, the same seed gives the same episode)",
    )
    options.add_recovery(parser)
    options.add_approach(parser)
    parser.add_argument(
        "--servo-stream",
        choices=("python", "native"),
        default="python",
        help="ur3, and sim-ur3 behind the emulator with --realtime: the UR client's servo stream, python or "
        "native (a Rust thread that never takes the GIL; default python)",
    )
    parser.add_argument(
        "--backend",
        choices=("emulator", "direct"),
        help="sim-ur3: emulator (UR emulator + UR client; default) or direct (the twin robot object)",
    )
    parser.add_argument("--gui", action="store_true", help="show the PyBullet window (twin)")
    parser.add_argument("--record", type=Path, metavar="FILE.rrd", help="twin: save a rerun recording")
    options.add_force(parser, "--record")
    options.add_json(parser, "the run's summary")
    parser.add_argument(
        "--auto-unlock",
        action="store_true",
        help="twin only: let the recovery between episodes unlock a protective stop (after the controller's "
        "5 s); refused for real robots, whose protective stops the operator inspects and unlocks",
    )
    parser.add_argument(
        "--on-estop",
        choices=("wait", "end"),
        default="wait",
        help="after an episode ended by the software e-stop: wait for its release, or end the run "
        "(default wait)",
    )
    parser.add_argument(
        "--inject-faults",
        action="store_true",
        help="twin only: inject one fault per episode from the fault list (runtime/faults.py), in a seeded "
        "order; implies --auto-unlock (one of the faults is a protective stop of the twin's controller) and "
        "--realtime (the faults are timed by the wall clock)",
    )
    parser.set_defaults(run_defaults={a.dest: a.default for a in parser._actions if a.dest != "help"})


def summarize(
    results: Sequence[Any],
    *,
    stopped: str = "",
    emulator: dict[str, Any] | None = None,
    driver_faults: dict[str, int] | None = None,
    injected: Sequence[str] = (),
) -> dict[str, Any]:
    """The ``--json`` summary: ``episodes`` (outcome, success, steps, latencies each, and on the twin the
    median distance of the predicted keyposes from the expert's per meta label, mm), ``success_rate``,
    ``outcomes`` (count per outcome class), ``completed`` / ``stopped``, and behind the UR emulator its
    counters (``protective_stops``, ``protective_stops_by_setpoints``, ``max_implied_joint_speed`` rad/s,
    ``max_implied_speed_ratio`` of the joint's limit)."""
    eps = [r.to_dict() for r in results]
    expert = [{label: statistics.median(v) * 1e3 for label, v in r.expert_errors().items()} for r in results]
    rate = sum(1 for e in eps if e["success"]) / len(eps) if eps else 0.0
    outcomes: dict[str, int] = {}
    for e in eps:
        outcomes[e["outcome"]] = outcomes.get(e["outcome"], 0) + 1
    out: dict[str, Any] = {
        "episodes": [
            {
                "seed": e["seed"],
                "outcome": e["outcome"],
                "success": e["success"],
                "steps": e["steps"],
                "latencies": e["latencies"],
                "error": e["error"],
                "duration": e["duration"],
                "expert_error_mm": x,
            }
            for e, x in zip(eps, expert, strict=True)
        ],
        "success_rate": rate,
        "outcomes": dict(sorted(outcomes.items())),
        "completed": not stopped,
        "stopped": stopped,
    }
    if driver_faults is not None:
        out["driver_faults"] = driver_faults
    if injected:
        out["injected"] = list(injected)
    if emulator:
        out["emulator"] = {
            k: emulator[k]
            for k in (
                "protective_stops",
                "protective_stops_by_setpoints",
                "protective_stop_reasons",
                "max_implied_joint_speed",
                "max_implied_speed_ratio",
                "programs_started",
                "missed_servo_cycles",
            )
            if k in emulator
        }
        if "protective_stop_reasons" in out["emulator"]:
            out["emulator"]["protective_stop_reasons"] = list(out["emulator"]["protective_stop_reasons"])
    return out


def _recorder(args: argparse.Namespace) -> Any:
    """The rerun recorder of ``--record`` (None without it)."""
    if args.record is None:
        return None
    from metadp_deploy.runtime.recording import RerunRecorder

    return RerunRecorder(args.record)


#: Deployment-file fields → the flags that override them (a flag overrides when it differs from its default).
FILE_FLAGS = {
    ("robot", "kind"): "robot",
    ("robot", "host"): "host",
    ("robot", "servo_stream"): "servo_stream",
    ("policy", "kind"): "policy",
    ("policy", "checkpoint"): "checkpoint",
    ("policy", "device"): "device",
    ("policy", "steps"): "denoise_steps",
    ("policy", "samples"): "samples",
    ("run", "task"): "task",
    ("run", "instruction"): "instruction",
    ("run", "episodes"): "episodes",
    ("run", "seed"): "seed",
    ("run", "max_keyposes"): "max_keyposes",
}


def apply_config(args: argparse.Namespace) -> Any:
    """Load ``--config`` (None without it) and merge the flags into it: a flag given with a value other than
    its default overrides the file's field, and ``args`` is updated to the merged values (so the rest of the
    command reads one set of settings).

    Raises:
        ConfigError: the file is invalid, or invalid with the overrides (the field is named).
    """
    if args.config is None:
        return None
    from metadp_deploy.config import ConfigError, to_dict
    from metadp_deploy.runtime.deployment_file import deployment_from_dict, load_deployment

    loaded = load_deployment(args.config)
    defaults: dict[str, Any] = getattr(args, "run_defaults", {})
    data = to_dict(loaded)
    overridden = []
    for (table, key), flag in FILE_FLAGS.items():
        value = getattr(args, flag)
        if flag in defaults and value != defaults[flag]:
            data[table][key] = str(value) if isinstance(value, Path) else value
            overridden.append(f"--{flag.replace('_', '-')}")
    if args.camera or args.calibration is not None:
        raise ConfigError(
            "--camera/--calibration: with --config the cameras are the file's [[cameras]] tables"
        )
    if data["robot"]["kind"] != loaded.robot.kind and data["robot"]["kind"] not in ("ur3", "panda"):
        data["robot"]["host"] = None  # --robot sim-* over a real-robot file: the twin has no host
    try:
        merged = deployment_from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"{args.config} with {' '.join(overridden) or 'no overrides'}: {exc}") from exc
    if merged.zenoh is not None:
        raise ConfigError(
            f"{args.config}: zenoh: `run` keeps every node in this process on private sessions; the [zenoh] "
            "table is for nodes started on their own (`metadp-deploy node ROLE`)"
        )
    for (table, key), flag in FILE_FLAGS.items():
        setattr(args, flag, getattr(getattr(merged, table), key))
    return merged


def hardware_config(args: argparse.Namespace, file: Any = None) -> Any:
    """The typed :class:`~metadp_deploy.runtime.hardware.HardwareRunConfig` of a real-robot run.

    Options a real arm cannot honour are refused, never dropped: the twin's (``--policy expert``,
    ``--realtime``, ``--backend``, ``--gui``, ``--auto-unlock``, ``--inject-faults``).
    """
    from metadp_deploy.robots.factory import RobotConfig
    from metadp_deploy.runtime.deployment import DeploymentConfig
    from metadp_deploy.runtime.episode import EpisodeConfig
    from metadp_deploy.runtime.hardware import (
        CameraSpec,
        ControllerRunConfig,
        HardwareRunConfig,
        camera_specs,
    )

    refused = (
        ("--auto-unlock", args.auto_unlock, "a protective stop is inspected and unlocked by the operator"),
        ("--inject-faults", args.inject_faults, "faults are not injected into a real arm"),
        ("--policy expert", args.policy == "expert", "the scripted expert needs the twin's scene state"),
        ("--realtime", args.realtime, "a real arm always runs in real time"),
        ("--backend", args.backend is not None, "a real arm has no simulation backend"),
        ("--gui", args.gui, "there is no twin window"),
    )
    for flag, given, why in refused:
        if given:
            raise UsageError(f"{flag}: twin only (sim-ur3, sim-panda); on a real {args.robot} {why}")
    extra: dict[str, Any] = {}
    if file is None:
        ur3 = {"servo_stream": args.servo_stream} if args.robot == "ur3" else {}
        robot = RobotConfig(args.robot, host=args.host, ur3=ur3)
        cameras = camera_specs(list(args.camera), args.calibration)
    else:
        robot = file.robot.robot_config()
        cameras = tuple(
            CameraSpec(c.name, c.serial, c.calibration, c.width, c.height, c.fps) for c in file.cameras
        )
        driver = file.driver_config()
        roles = file.safety.estop_roles if file.safety is not None else ("controller", "operator")
        extra = {
            "deployment": DeploymentConfig(
                camera_rate=float(min(c.fps for c in file.cameras)),
                camera_trigger=False,
                estop_senders=roles,
                **({} if driver is None else {"driver": driver}),
            ),
            "accept_twin_checkpoint": file.policy.accept_twin_checkpoint,
            "check_robot": file.robot.check_connected,
        }
    return HardwareRunConfig(
        robot=robot,
        cameras=cameras,
        checkpoint=args.checkpoint,
        device=args.device,
        **extra,
        controller=ControllerRunConfig(
            task=args.task or "",
            instruction=args.instruction or "",
            episodes=args.episodes,
            seed=args.seed,
            episode=EpisodeConfig(
                max_keyposes=args.max_keyposes, steps=args.denoise_steps, samples=args.samples
            ),
            on_estop=args.on_estop,
            recovery=args.recovery,
            approach=args.approach,
        ),
    )


def preflight(args: argparse.Namespace) -> list[str]:
    """Every problem with the options, before anything is loaded or connected (empty: none).

    For a real robot (``ur3``, ``panda``) it also checks what the hardware run needs (``--host``, at least
    one ``--camera NAME=SERIAL``, ``--calibration``, ``--task``, ``--instruction``) and refuses the twin-only
    options instead of dropping them.
    """
    problems: list[str] = []
    if args.episodes < 1:
        problems.append(f"--episodes: expected >= 1, got {args.episodes}")
    if not 1 <= args.max_keyposes <= 25:
        problems.append(f"--max-keyposes: expected 1..25, got {args.max_keyposes}")
    if (problem := options.denoise_steps_problem(args.denoise_steps)) is not None:
        problems.append(problem)
    if (problem := options.samples_problem(args.samples)) is not None:
        problems.append(problem)
    if args.checkpoint is not None and not args.checkpoint.is_dir():
        problems.append(f"--checkpoint: {args.checkpoint} is not a folder")
    if args.record is not None and args.record.exists() and not args.force:
        problems.append(f"--record: {args.record} exists (pass --force to replace it)")
    if args.robot not in ("ur3", "panda"):
        for flag, given in (
            ("--host", args.host is not None),
            ("--camera", bool(args.camera)),
            ("--calibration", args.calibration is not None),
        ):
            if given:
                problems.append(
                    f"{flag}: real robots only (ur3, panda); the twin has its own cameras and arm"
                )
        if args.policy == "expert" and args.denoise_steps:
            problems.append(
                "--denoise-steps: the scripted expert has no denoising steps (use --policy metadp)"
            )
        if args.policy == "expert" and args.samples:
            problems.append("--samples: the scripted expert draws no samples (use --policy metadp)")
        return problems
    if args.servo_stream != "python" and args.robot != "ur3":
        problems.append(f"--servo-stream: the UR3's servo stream; a {args.robot} has none")
    twin_only = {
        "--auto-unlock": args.auto_unlock,
        "--inject-faults": args.inject_faults,
        "--gui": args.gui,
        "--realtime": args.realtime,
        "--backend": args.backend is not None,
        "--policy expert": args.policy == "expert",
    }
    for flag, on in twin_only.items():
        if on:
            problems.append(
                f"{flag}: twin only (sim-ur3, sim-panda); a real {args.robot} run does not use it "
                "(a protective stop there is inspected and unlocked by the operator, faults are not injected)"
            )
    if args.config is not None:
        return problems  # the deployment file gives the host, cameras and task; apply_config checks them
    if not args.host:
        problems.append(f"--host: a real {args.robot} needs its controller's address")
    if not args.camera:
        problems.append("--camera: a real robot run needs at least one RealSense camera (NAME=SERIAL)")
    for item in args.camera:
        name, sep, serial = item.partition("=")
        if not sep or not name or not serial:
            problems.append(f"--camera: expected NAME=SERIAL, got {item!r}")
    if args.calibration is None:
        problems.append("--calibration: a real robot run needs the hand-eye calibration file or folder")
    elif not args.calibration.exists():
        problems.append(f"--calibration: {args.calibration} does not exist")
    if not args.task:
        problems.append("--task: a real robot run needs the task (its meta-label schedule)")
    if not args.instruction:
        problems.append("--instruction: a real robot run needs the language instruction")
    return problems


def servo_stream_problem(args: argparse.Namespace) -> str | None:
    """Why ``--servo-stream`` (or the deployment file's ``robot.servo_stream``) cannot be used on the twin, or
    None. A twin run has the UR client only behind the emulator, and the native stream needs its real-time
    clock (``--realtime``, which ``--inject-faults`` implies)."""
    if args.servo_stream == "python" or args.robot in ("ur3", "panda"):
        return None
    if args.robot != "sim-ur3":
        return f"--servo-stream: the UR3's servo stream; {args.robot} has none"
    if args.backend == "direct":
        return "--servo-stream native: the direct backend drives the twin robot object, without the UR client"
    if not (args.realtime or args.inject_faults):
        return (
            "--servo-stream native: needs --realtime on the twin (the emulator's lock-step clock runs a "
            "cycle when the Python servo loop has answered the last frame, which the native stream does not "
            "report)"
        )
    return None


def main(args: argparse.Namespace) -> int:
    from metadp_deploy.runtime.episode import EpisodeConfig, EpisodeResult

    problems = preflight(args)
    if problems:
        raise UsageError("; ".join(problems))
    file = apply_config(args)
    if (problem := servo_stream_problem(args)) is not None:
        raise UsageError(problem)
    device = options.resolve_device(args.device)
    stopped = ""
    emulator: dict[str, Any] | None = None
    driver_faults: dict[str, int] | None = None
    injected: list[str] = []
    if args.robot in ("ur3", "panda"):
        args.device = device
        from metadp_deploy.runtime.hardware import run_hardware

        results = run_hardware(hardware_config(args, file), recorder=_recorder(args))
    else:
        from metadp_deploy.runtime.embedded import TwinRunConfig, run_twin_report

        cfg = TwinRunConfig(
            robot=args.robot,
            task=args.task,
            episodes=args.episodes,
            seed=args.seed,
            policy=args.policy,
            checkpoint=args.checkpoint,
            device=device,
            episode=EpisodeConfig(
                max_keyposes=args.max_keyposes, steps=args.denoise_steps, samples=args.samples
            ),
            realtime=args.realtime,
            recovery=args.recovery,
            approach=args.approach,
            backend=args.backend,
            gui=args.gui,
            auto_unlock=args.auto_unlock,
            on_estop=args.on_estop,
            servo_stream=args.servo_stream,
        )
        backend = cfg.backend or ("emulator" if cfg.robot == "sim-ur3" else "direct")
        pace_idle = backend == "direct" and not cfg.realtime
        twin_driver = None if file is None else file.driver_config(pace_idle=pace_idle)
        if twin_driver is not None:
            import dataclasses

            cfg = dataclasses.replace(cfg, driver=twin_driver)
        if args.inject_faults:
            import dataclasses

            from metadp_deploy.runtime.faults import FaultInjector

            injector: Any = FaultInjector(seed=args.seed)
            # the faults are timed by the wall clock: they run on the real-time clock
            cfg = dataclasses.replace(cfg, inject=injector, auto_unlock=True, realtime=True)
        else:
            injector = None
        recorder = _recorder(args)

        def report(res: EpisodeResult) -> None:
            lat = res.latencies()
            errs = [e for v in res.expert_errors().values() for e in v]
            vs_expert = (
                f"; median keypose distance from the expert's {statistics.median(errs) * 1e3:.0f} mm"
                if errs
                else ""
            )
            sys.stdout.write(
                f"episode seed={res.seed}: {res.outcome} in {res.steps} keyposes "
                f"({res.duration:.1f} s; policy {lat['policy_time'] * 1e3:.0f} ms, "
                f"plan {lat['plan_time'] * 1e3:.1f} ms, "
                f"motion {lat['motion_time']:.2f} s{vs_expert})"
                f"{' — ' + res.reason if res.reason else ''}\n"
            )
            sys.stdout.flush()

        try:
            run = run_twin_report(cfg, on_episode=report, recorder=recorder)
        finally:
            if recorder is not None:
                recorder.close()
        results, stopped, emulator = run.episodes, run.stopped, run.emulator
        driver_faults = run.driver_faults
        if injector is not None:
            # the fault armed for each episode ("(not fired)": its moment, e.g. a second motion, never came)
            injected = [
                f"{i.fault.name} (not fired)" if math.isnan(i.fired) else i.fault.name
                for i in injector.injections
            ]
    summary = summarize(
        results, stopped=stopped, emulator=emulator, driver_faults=driver_faults, injected=injected
    )
    n_ok = sum(1 for e in summary["episodes"] if e["success"])
    outcomes = ", ".join(f"{k} {v}" for k, v in summary["outcomes"].items())
    lines = [
        f"summary: {n_ok}/{len(results)} successful (success rate {summary['success_rate']:.2f}); "
        f"outcomes: {outcomes or 'none'}"
    ]
    if emulator:
        em = summary["emulator"]
        lines.append(
            f"emulator: {em['protective_stops']} protective stop(s), {em['protective_stops_by_setpoints']} "
            f"caused by setpoints; largest implied joint speed {em['max_implied_joint_speed']:.2f} rad/s "
            f"({100 * em['max_implied_speed_ratio']:.0f}% of the limit)"
        )
    if stopped:
        lines.append(f"run stopped early: {stopped}")
    sys.stdout.write("\n".join(lines) + "\n")
    if args.json:
        sys.stdout.write(json.dumps(summary) + "\n")
    return 3 if stopped else 0
