"""Motion planning for the runtime: straight-line Cartesian trajectories and inverse kinematics.

- :func:`plan_linear` → :class:`LinearTrajectory` (``.duration``, ``.sample(t)``): a rest-to-rest straight
  line
  with slerped orientation on one jerk-limited ruckig profile.
- :class:`URKinematics` (analytic, ``ur-analytic-ik``) and :class:`PandaKinematics` (damped least squares):
  ``forward(q)`` and ``solve(pose, q_near)`` with branch keeping and singularity refusal (:class:`IKError`).
"""

from metadp_deploy.motion.ik import ArmKinematics, IKError, PandaKinematics, URKinematics, kinematics_for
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
    "IKError",
    "LinearTrajectory",
    "PandaKinematics",
    "PlanningError",
    "TrajectorySample",
    "URKinematics",
    "kinematics_for",
    "plan_linear",
]
