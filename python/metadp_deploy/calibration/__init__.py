"""Camera-to-robot (hand-eye) calibration: ChArUco boards, detection, pose generation, solve, result files.

The runtime reads results with :func:`load_calibration`; the procedure is in ``calibration/README.md``.
Importing this package does not import OpenCV or the simulator.
"""

from metadp_deploy.calibration.board import BoardSpec, load_board_spec
from metadp_deploy.calibration.handeye import (
    CalibrationError,
    DegeneratePoseSetError,
    MethodDisagreementError,
)
from metadp_deploy.calibration.result import (
    CalibrationFileError,
    CameraCalibration,
    Intrinsics,
    load_calibration,
    save_calibration,
)

__all__ = [
    "BoardSpec",
    "CalibrationError",
    "CalibrationFileError",
    "CameraCalibration",
    "DegeneratePoseSetError",
    "Intrinsics",
    "MethodDisagreementError",
    "load_board_spec",
    "load_calibration",
    "save_calibration",
]
