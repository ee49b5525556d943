"""Motion planning for the runtime: straight-line Cartesian trajectories and inverse kinematics.

- :func:`plan_linear` → :class:`LinearTrajectory` (``.duration``, ``.sample(t)``): a rest-to-rest straight
  line
  with slerped orientation on one jerk-limited ruckig profile.
- :class:`URKinematics` (analytic, on a :class:`DHParameters` table: nominal or the controller's calibration)
  and :class:`PandaKinematics` (damped least squares): ``forward(q)`` and ``solve(pose, q_near)`` with
  branch keeping and singularity refusal (:class:`IKError`). The UR solver
  (:func:`~metadp_deploy.motion.ik.ur_closest_ik`) is the project's only UR IK: the twin plant and the
  controller emulator use it too. ``solve_path(poses, q_start)`` solves a whole sampled path; for the UR
  in one native call (crate ``urstream``, a port of the same solver that agrees with it to rounding).
- :class:`JointPath`: a motion's joints sampled in time (what the driver streams).
"""

from metadp_deploy.motion.ik import (
    ArmKinematics,
    DHParameters,
    IKError,
    PandaKinematics,
    URKinematics,
    kinematics_for,
)
from metadp_deploy.motion.joint_path import JointPath
from metadp_deploy.motion.linear import (
    CartesianLimits,
    LinearTrajectory,
    PlanningError,
    TrajectorySample,
    plan_linear,
)

__all__ = [
    "ArmKinematics",
    "CartesianLimits",
    "DHParameters",
    "IKError",
    "JointPath",
    "LinearTrajectory",
    "PandaKinematics",
    "PlanningError",
    "TrajectorySample",
    "URKinematics",
    "kinematics_for",
    "plan_linear",
]
