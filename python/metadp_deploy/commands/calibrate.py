"""``metadp-deploy calibrate``: camera-to-robot (hand-eye) calibration and its re-check.

::

    metadp-deploy calibrate --robot sim-ur3 --camera front --mode eye-to-hand --poses 25 \\
        --out calibration/twin.yaml
    metadp-deploy calibrate --robot ur3 --host 192.168.1.10 --camera front --mode eye-to-hand \\
        --mount 0 0 0.15 3.1416 0 0 --out calibration/ur3-lab.yaml
    metadp-deploy calibrate --robot ur3 --host ... --camera front --manual --out ...    # freedrive poses
    metadp-deploy calibrate check calibration/twin.yaml [--poses 8] [--max-error-mm 2]

Automatic mode starts from the current pose (the board must be in view), generates poses that rotate
the board (eye-to-hand) or camera (eye-in-hand) by ±30° about every axis, visits them, detects the
board, solves with several OpenCV methods, checks that they agree and writes the result atomically.
On any error nothing is written.

``check`` re-measures a calibration on fresh views and gives a verdict: it passes when the medians of the
reprojection RMS, the board position error and the board orientation error are within ``--max-rms-px``,
``--max-error-mm`` and ``--max-error-deg``, and exits 1 (naming each failed measure) otherwise.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
from pathlib import Path
from typing import Any

from metadp_deploy.commands.options import add_force, add_json

HELP = "hand-eye calibration of a camera against the robot (auto/manual poses), or 'check FILE' to re-measure"

logger = logging.getLogger(__name__)

ROBOTS = ("sim-ur3", "ur3", "sim-panda", "panda")

#: ``calibrate check`` passes when the medians over its fresh views are within these. A good hand-eye
#: calibration re-measures at well under a pixel and a millimetre on the twin (0.3 px, 0.6 mm, 0.2° measured);
#: 2 mm keeps a camera usable for the peg task's 2.5 mm clearance.
CHECK_MAX_RMS_PX = 1.0
CHECK_MAX_ERROR_MM = 2.0
CHECK_MAX_ERROR_DEG = 0.5


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the ``calibrate`` options (``calibrate check FILE`` re-measures an existing calibration)."""
    parser.add_argument(
        "action", nargs="*", metavar="check FILE", help="'check FILE' re-measures FILE on fresh views"
    )
    parser.add_argument("--robot", choices=ROBOTS, help="robot (default for check: the one in the file)")
    parser.add_argument("--host", help="controller address of a real robot")
    parser.add_argument("--camera", help="camera name (twin: 'front' eye-to-hand, 'wrist' eye-in-hand)")
    parser.add_argument("--serial", help="RealSense serial number (real rigs; default: the first device)")
    parser.add_argument(
        "--mode",
        choices=["eye-to-hand", "eye-in-hand"],
        default="eye-to-hand",
        help="eye-to-hand: static camera, board on the hand (default); eye-in-hand: camera on the hand",
    )
    parser.add_argument("--poses", type=int, default=None, help="number of poses (default 25; check: 8)")
    parser.add_argument(
        "--spread", type=float, default=30.0, help="orientation spread ± about every axis, degrees"
    )
    parser.add_argument(
        "--board", type=Path, help="board spec TOML (default 9x7 / 40 mm; twin eye-in-hand: 7x5 / 30 mm)"
    )
    parser.add_argument(
        "--mount",
        type=float,
        nargs=6,
        metavar=("X", "Y", "Z", "RX", "RY", "RZ"),
        help=(
            "rough board (eye-to-hand) or camera (eye-in-hand) pose in the TCP frame: metres + "
            "rotation vector (rad)"
        ),
    )
    parser.add_argument(
        "--table-z", type=float, default=0.0, help="work surface height in the base frame (collision check)"
    )
    parser.add_argument("--manual", action="store_true", help="record poses set by the operator in freedrive")
    parser.add_argument("--speed", type=float, default=0.3, help="joint speed as a fraction of the limits")
    parser.add_argument(
        "--max-spread-mm", type=float, default=2.0, help="largest disagreement between methods, mm"
    )
    parser.add_argument(
        "--max-spread-deg", type=float, default=0.2, help="largest disagreement between methods, deg"
    )
    check = parser.add_argument_group("check thresholds (medians over the fresh views; a fail exits 1)")
    check.add_argument(
        "--max-rms-px",
        type=float,
        default=CHECK_MAX_RMS_PX,
        help="reprojection RMS, px (default %(default)s)",
    )
    check.add_argument(
        "--max-error-mm",
        type=float,
        default=CHECK_MAX_ERROR_MM,
        help="board position predicted vs measured, mm (default %(default)s)",
    )
    check.add_argument(
        "--max-error-deg",
        type=float,
        default=CHECK_MAX_ERROR_DEG,
        help="board orientation predicted vs measured, degrees (default %(default)s)",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="pose generator seed (twin: also the rig variant)"
    )
    parser.add_argument("--out", type=Path, help="calibration file to write (YAML)")
    add_force(parser, "--out (any existing calibration file)")
    add_json(parser, "the summary")


@dataclasses.dataclass
class _Rig:
    robot: Any
    camera: Any
    kinematics: Any
    spec: Any
    mount: Any
    collision: Any
    truth: Any = None
    closer: Any = None
    T_flange_tcp: Any = None
    rig_info: dict[str, Any] = dataclasses.field(default_factory=dict)


def _open_rig(
    args: argparse.Namespace, robot_name: str, mode: str, camera_name: str | None, seed: int
) -> _Rig:
    import numpy as np

    from metadp_deploy.calibration.board import load_board_spec
    from metadp_deploy.calibration.geometry import make_transform, rotvec_to_matrix

    spec = load_board_spec(args.board) if args.board is not None else None
    mount = None
    if args.mount is not None:
        m = np.asarray(args.mount, dtype=np.float64)
        mount = make_transform(rotvec_to_matrix(m[3:]), m[:3])
    if robot_name.startswith("sim-"):
        from metadp_deploy.calibration.twin import build_twin_scene

        scene = build_twin_scene(robot_name, mode, spec, seed=seed)  # type: ignore[arg-type]
        if camera_name is not None and camera_name != scene.camera.name:
            scene.close()
            raise ValueError(
                f"--camera: the twin's {mode} rig has camera {scene.camera.name!r}, not {camera_name!r}"
            )
        return _Rig(
            robot=scene.robot,
            camera=scene.camera,
            kinematics=scene.kinematics,
            spec=scene.spec,
            mount=mount if mount is not None else scene.T_hand_moving_nominal,
            collision=scene.collision_check,
            truth=scene,
            closer=scene.close,
            T_flange_tcp=scene.T_flange_tcp,
            rig_info={"twin_seed": seed},
        )
    from metadp_deploy.calibration.board import BoardSpec
    from metadp_deploy.calibration.twin import table_collision_check
    from metadp_deploy.cameras.realsense import RealSenseCamera
    from metadp_deploy.robots.factory import RobotConfig, connect_robot
    from metadp_deploy.runtime.deployment import kinematics_for_robot

    if camera_name is None:
        raise ValueError("--camera: required for a real rig")
    if mount is None and not args.manual:
        raise ValueError(
            "--mount: automatic poses on a real rig need the rough board/camera mount in the TCP frame"
        )
    robot = connect_robot(RobotConfig(robot_name, host=args.host))
    camera = RealSenseCamera(camera_name, serial=args.serial, depth=False)
    try:
        camera.connect()
    except BaseException:
        robot.disconnect()
        raise
    kin = kinematics_for_robot(robot, max_joint_step=2.5)
    board = spec or BoardSpec()
    pts = np.zeros((1, 3)) if mount is None else mount[:3, 3].reshape(1, 3)
    check = table_collision_check(kin, pts, table_z=args.table_z)

    def close() -> None:
        camera.close()
        robot.disconnect()

    return _Rig(
        robot,
        camera,
        kin,
        board,
        mount,
        check,
        closer=close,
        T_flange_tcp=kin.T_flange_tcp,
        rig_info={"host": args.host},
    )


def _refuse_overwrite(out: Path, camera: str, force: bool) -> None:
    """An existing ``--out`` is replaced only with ``--force`` (a calibration is an afternoon's work)."""
    from metadp_deploy.calibration.result import CalibrationFileError, load_calibration
    from metadp_deploy.commands import UsageError

    if not out.exists() or force:
        return
    try:
        existing = load_calibration(out)
    except CalibrationFileError as exc:
        raise UsageError(f"--out: {out} exists and is not a calibration file ({exc}); pass --force") from exc
    whose = (
        "this camera's" if existing.camera == camera else f"camera {existing.camera!r}'s, not {camera!r}'s"
    )
    raise UsageError(
        f"--out: {out} exists and holds {whose} calibration {existing.id!r}; pass --force to replace it"
    )


def _summary_lines(summary: dict[str, Any]) -> str:
    return "".join(f"  {k}: {v}\n" for k, v in summary.items())


def _run(args: argparse.Namespace) -> int:
    import numpy as np

    from metadp_deploy.calibration.geometry import transform_error
    from metadp_deploy.calibration.poses import PoseGenConfig
    from metadp_deploy.calibration.procedure import (
        CalibrateConfig,
        build_calibration,
        collect_auto_views,
        collect_manual_views,
        require_intrinsics,
        solve_views,
    )
    from metadp_deploy.calibration.result import save_calibration

    if args.robot is None:
        raise ValueError("--robot: required (one of " + ", ".join(ROBOTS) + ")")
    if args.out is None:
        raise ValueError("--out: required (the calibration file to write)")
    n = 25 if args.poses is None else args.poses
    config = CalibrateConfig(
        mode=args.mode,
        poses=PoseGenConfig(n_poses=n, spread_deg=args.spread, seed=args.seed),
        max_spread_mm=args.max_spread_mm,
        max_spread_deg=args.max_spread_deg,
        speed_fraction=args.speed,
    )
    rig = _open_rig(args, args.robot, args.mode, args.camera, args.seed)
    try:
        _refuse_overwrite(args.out, rig.camera.name, args.force)
        intr = require_intrinsics(rig.camera)
        if args.manual:
            if rig.truth is not None:
                raise ValueError("--manual: the twin has no operator to move it; use automatic poses")
            from metadp_deploy.calibration.hardware import freedrive

            def next_pose(i: int, accepted: int) -> bool:
                freedrive(rig.robot, True)
                reply = input(
                    f"[{accepted} views] move the arm to pose {i + 1}, then Enter (q + Enter to finish): "
                )
                freedrive(rig.robot, False)
                return reply.strip().lower() != "q"

            captured = collect_manual_views(rig.robot, rig.camera, rig.spec, config, next_pose=next_pose)
        else:
            from tqdm import tqdm

            with tqdm(total=n, desc="calibration poses", unit="pose", disable=None) as bar:

                def progress(i: int, total: int, status: str) -> None:
                    bar.update(1)
                    bar.set_postfix_str(status[:40])

                captured = collect_auto_views(
                    rig.robot,
                    rig.camera,
                    rig.kinematics,
                    rig.spec,
                    config,
                    T_hand_moving=rig.mount,
                    collision_check=rig.collision,
                    progress=progress,
                )
        for i, reason in captured.dropped:
            logger.warning("view %d dropped: %s", i + 1, reason)
        solution = solve_views(captured, intr, config)
        cal = build_calibration(
            solution,
            captured,
            intr,
            rig.spec,
            camera=rig.camera.name,
            robot=args.robot,
            rig=rig.rig_info,
            T_flange_tcp=rig.T_flange_tcp,
        )
        save_calibration(args.out, cal)
        summary: dict[str, Any] = {
            "file": str(args.out),
            "id": cal.id,
            "method": cal.method,
            "views_used": len(captured.views),
            "views_dropped": len(captured.dropped),
            "rms_px": cal.residuals["rms_px"],
            "method_spread_mm": cal.residuals["spread_translation_mm"],
            "method_spread_deg": cal.residuals["spread_rotation_deg"],
            "rotation_range_deg": cal.residuals["rotation_range_deg"],
            cal.camera_key: np.round(cal.T_camera, 5).tolist(),
        }
        if rig.truth is not None:
            dt, dr = transform_error(cal.T_hand_camera, rig.truth.T_camera_true)
            summary["twin_truth_error_mm"] = round(dt * 1e3, 4)
            summary["twin_truth_error_deg"] = round(math.degrees(dr), 5)
        if args.json:
            sys.stdout.write(json.dumps(summary) + "\n")
        else:
            sys.stdout.write(f"calibration written\n{_summary_lines(summary)}")
        return 0
    finally:
        rig.closer()


def _check(args: argparse.Namespace, path: Path) -> int:
    from metadp_deploy.calibration.procedure import check_calibration
    from metadp_deploy.calibration.result import load_calibration

    cal = load_calibration(path, expected_camera=args.camera)
    robot_name = args.robot or cal.robot
    if robot_name not in ROBOTS:
        raise ValueError(f"--robot: the file names robot {cal.robot!r}; pass one of {list(ROBOTS)}")
    seed = int(cal.rig.get("twin_seed", args.seed)) if robot_name.startswith("sim-") else args.seed
    rig = _open_rig(args, robot_name, cal.mode, cal.camera, seed)
    try:
        report = check_calibration(
            cal,
            rig.robot,
            rig.camera,
            rig.kinematics,
            n_poses=8 if args.poses is None else args.poses,
            seed=1000 + args.seed,
            collision_check=rig.collision,
            speed_fraction=args.speed,
        )
    finally:
        rig.closer()
    summary: dict[str, Any] = {
        "file": str(path),
        "id": cal.id,
        **{k: round(v, 4) for k, v in report.summary().items()},
    }
    summary["dropped"] = [f"{i + 1}: {r}" for i, r in report.dropped]
    failures = check_verdict(report.summary(), args.max_rms_px, args.max_error_mm, args.max_error_deg)
    summary["thresholds"] = {
        "rms_px": args.max_rms_px,
        "translation_mm": args.max_error_mm,
        "rotation_deg": args.max_error_deg,
    }
    summary["verdict"] = "fail" if failures else "pass"
    summary["failures"] = failures
    if args.json:
        sys.stdout.write(json.dumps(summary) + "\n")
    else:
        text = _summary_lines({k: v for k, v in summary.items() if k not in ("verdict", "failures")})
        verdict = "FAIL: " + "; ".join(failures) if failures else "PASS (every median within its threshold)"
        sys.stdout.write(f"calibration check on fresh views\n{text}verdict: {verdict}\n")
    return 1 if failures else 0


def check_verdict(summary: dict[str, float], max_rms_px: float, max_mm: float, max_deg: float) -> list[str]:
    """What fails the thresholds (empty when it passes); ``summary`` is ``CheckReport.summary()``."""
    if summary["views"] == 0:
        return ["no fresh view could be evaluated"]
    out = []
    for key, limit, unit in (
        ("rms_px", max_rms_px, "px"),
        ("translation_mm", max_mm, "mm"),
        ("rotation_deg", max_deg, "deg"),
    ):
        value = summary[f"{key}_median"]
        if not value <= limit:
            out.append(f"{key} median {value:.3g} {unit} > {limit:g} {unit}")
    return out


def main(args: argparse.Namespace) -> int:
    """Run a calibration, or ``check FILE``."""
    from metadp_deploy.commands import UsageError

    for name in ("max_rms_px", "max_error_mm", "max_error_deg", "max_spread_mm", "max_spread_deg"):
        value = getattr(args, name)
        if not (value > 0 and value < float("inf")):
            raise UsageError(f"--{name.replace('_', '-')}: expected a positive finite number, got {value}")
    action = list(args.action)
    if not action:
        return _run(args)
    if action[0] == "check" and len(action) == 2:
        return _check(args, Path(action[1]))
    raise ValueError(f"calibrate: expected no positional argument or 'check FILE', got {' '.join(action)!r}")
