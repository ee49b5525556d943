"""A joint path sampled in time: what the driver streams for one motion.

The safety check solves IK along a planned Cartesian trajectory once, at the servo period
(:func:`metadp_deploy.runtime.safety.joint_path`); the driver then only reads the samples back
(:meth:`JointPath.at`), with no IK in the servo loop, and a watchdog stop re-times the same joints
(:func:`brake_along`). The arrays ``times`` and ``qs`` are the whole motion, ready to be handed to a stream
that takes a path at once.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.motion.linear import LinearTrajectory

F64 = NDArray[np.float64]

__all__ = ["JointPath", "brake_along", "sample_times"]


def sample_times(duration: float, period: float) -> F64:
    """``(n,)`` servo sample times of a motion of ``duration`` s: ``period, 2 period, ...``, the last one
    ``duration`` itself (one period for a motion of no length)."""
    if not (math.isfinite(period) and period > 0 and math.isfinite(duration) and duration >= 0):
        raise ValueError(f"sample_times: expected period > 0 and duration >= 0, got {period}, {duration}")
    n = max(1, math.ceil(duration / period - 1e-9))
    times = np.arange(1, n + 1, dtype=np.float64) * period
    times[-1] = duration if duration > 0 else period
    return times


@dataclasses.dataclass(frozen=True, eq=False)
class JointPath:
    """Joint positions at increasing times from the start of a motion.

    Attributes:
        times: ``(n,)`` seconds from the start, strictly increasing, all > 0; the last is the duration.
        qs: ``(n, dof)`` joint positions at ``times``, rad; the last row is the goal.
        q_start: ``(dof,)`` joint positions at time 0 (where the motion starts), rad.
    """

    times: F64
    qs: F64
    q_start: F64

    def __post_init__(self) -> None:
        times = np.asarray(self.times, dtype=np.float64)
        qs = np.asarray(self.qs, dtype=np.float64)
        q0 = np.asarray(self.q_start, dtype=np.float64)
        if times.ndim != 1 or times.size == 0:
            raise ValueError(f"times: expected a non-empty (n,) array, got shape {times.shape}")
        if qs.ndim != 2 or qs.shape[0] != times.size:
            raise ValueError(f"qs: expected shape ({times.size}, dof), got {qs.shape}")
        if q0.shape != (qs.shape[1],):
            raise ValueError(f"q_start: expected shape ({qs.shape[1]},), got {q0.shape}")
        if not (np.all(np.isfinite(times)) and np.all(np.isfinite(qs)) and np.all(np.isfinite(q0))):
            raise ValueError("joint path: contains NaN or inf")
        if times[0] <= 0 or np.any(np.diff(times) <= 0):
            raise ValueError("times: expected strictly increasing values > 0")
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "qs", qs)
        object.__setattr__(self, "q_start", q0)

    @property
    def duration(self) -> float:
        """Time of the last sample, s."""
        return float(self.times[-1])

    @property
    def goal(self) -> F64:
        """``(dof,)`` the last joint positions, rad."""
        return np.asarray(self.qs[-1], dtype=np.float64)

    def at(self, t: float) -> F64:
        """``(dof,)`` joints at ``t`` s: a sample where ``t`` is a sample time (the servo period the path was
        planned at), else linear interpolation between the neighbouring samples (from ``q_start`` at 0);
        ``q_start`` for ``t <= 0`` and the goal from the end on."""
        if not math.isfinite(t):
            raise ValueError(f"t: expected a finite time, got {t}")
        times = self.times
        if t >= times[-1]:
            return np.array(self.qs[-1], dtype=np.float64)
        if t <= 0.0:
            return np.array(self.q_start, dtype=np.float64)
        i = int(np.searchsorted(times, t))  # times[i - 1] < t <= times[i]
        t1, q1 = float(times[i]), self.qs[i]
        if t1 - t < 1e-12:
            return np.array(q1, dtype=np.float64)
        t0, q0 = (0.0, self.q_start) if i == 0 else (float(times[i - 1]), self.qs[i - 1])
        w = (t - t0) / (t1 - t0)
        return np.asarray(q0 + w * (q1 - q0), dtype=np.float64)


def brake_along(
    path: JointPath, traj: LinearTrajectory, t: float, period: float
) -> tuple[LinearTrajectory, JointPath]:
    """A jerk-limited stop from time ``t`` of a straight-line motion, on the joints already solved for it.

    ``traj.brake(t)`` stops on the same line; each of its samples lies at a path parameter ``s`` that the
    planned motion passes too, so its joints are read off ``path`` (interpolated in ``s`` between the
    samples, which are one servo period apart): no IK.

    Returns:
        ``(braking trajectory, its joint path)``; time 0 of both is ``t`` of the motion.
    """
    brake = traj.brake(t)
    s_path = np.array([0.0] + [traj.path(float(tk))[0] for tk in path.times])
    q_path = np.vstack([path.q_start[None], path.qs])
    # rest-to-rest profiles are flat at the ends: keep strictly increasing knots for the interpolation
    keep = np.concatenate([[True], np.diff(s_path) > 1e-15])
    s_path, q_path = s_path[keep], q_path[keep]
    times = sample_times(brake.duration, period)
    s_new = np.array([brake.path(float(tb))[0] for tb in times])
    q_new = np.column_stack([np.interp(s_new, s_path, q_path[:, j]) for j in range(q_path.shape[1])])
    return brake, JointPath(times, q_new, path.at(t))
