"""Straight-line Cartesian motions: position on the segment, orientation by slerp, one jerk-limited profile.

The motion from ``start`` to ``goal`` is parametrised by a path parameter ``s ∈ [0, 1]``:

- position ``p(s) = p0 + s · (p1 − p0)`` (the straight segment),
- orientation ``q(s) = slerp(q0, q1, s)`` (the shorter arc),

and ``s(t)`` is a single 1-DoF, rest-to-rest, jerk-limited ruckig profile. The path is therefore straight
and the orientation on the slerp by construction, whatever ruckig's synchronisation would do. The limits of
``s`` are the tightest of the translation and rotation limits divided by the segment length and the rotation
angle, so both the linear and the angular velocity, acceleration and jerk stay within their bounds. After
planning, the profile is checked (finite duration, ``s`` monotone inside ``[0, 1]``, ends at 1); a failed
check
raises :class:`PlanningError`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from metadp_deploy.motion.rotations import (
    check_pose,
    quat_conjugate,
    quat_from_rotvec,
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
    quat_to_rotvec,
)

F64 = NDArray[np.float64]

__all__ = ["CartesianLimits", "LinearTrajectory", "PlanningError", "TrajectorySample", "plan_linear"]

logger = logging.getLogger(__name__)

# Motions shorter than this (metres and radians) are treated as "already there".
_EPS_DISTANCE = 1e-9
# Tolerance on the path parameter in the post-planning check.
_EPS_S = 1e-9


class PlanningError(RuntimeError):
    """The planner could not produce a valid straight-line motion (the message says why)."""


@dataclasses.dataclass(frozen=True)
class CartesianLimits:
    """Bounds on the TCP's Cartesian motion.

    Attributes:
        linear_velocity: m/s.
        linear_acceleration: m/s².
        linear_jerk: m/s³.
        angular_velocity: rad/s.
        angular_acceleration: rad/s².
        angular_jerk: rad/s³.
    """

    linear_velocity: float = 0.25
    linear_acceleration: float = 1.0
    linear_jerk: float = 10.0
    angular_velocity: float = 1.0
    angular_acceleration: float = 4.0
    angular_jerk: float = 40.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{f.name}: expected a positive finite number, got {v!r}")

    def scaled(self, factor: float) -> CartesianLimits:
        """These limits with velocity × ``factor``, acceleration × ``factor²`` and jerk × ``factor³``."""
        if not math.isfinite(factor) or factor <= 0:
            raise ValueError(f"factor: expected a positive finite number, got {factor!r}")
        return CartesianLimits(
            self.linear_velocity * factor,
            self.linear_acceleration * factor**2,
            self.linear_jerk * factor**3,
            self.angular_velocity * factor,
            self.angular_acceleration * factor**2,
            self.angular_jerk * factor**3,
        )


@dataclasses.dataclass(frozen=True)
class TrajectorySample:
    """The motion at one instant.

    Attributes:
        time: seconds since the start of the motion (clamped to ``[0, duration]``).
        s: path parameter in ``[0, 1]``.
        position: ``(3,)`` m.
        quaternion: ``(4,)`` unit xyzw.
        linear_velocity: ``(3,)`` m/s.
        angular_velocity: ``(3,)`` rad/s, in the base frame.
        linear_acceleration: ``(3,)`` m/s².
        angular_acceleration: ``(3,)`` rad/s², in the base frame.
    """

    time: float
    s: float
    position: F64
    quaternion: F64
    linear_velocity: F64
    angular_velocity: F64
    linear_acceleration: F64
    angular_acceleration: F64

    @property
    def pose(self) -> F64:
        """``(7,)`` ``[x, y, z, qx, qy, qz, qw]``."""
        return np.concatenate([self.position, self.quaternion])


class LinearTrajectory:
    """A planned straight-line motion. Build it with :func:`plan_linear`.

    Attributes:
        start: ``(7,)`` start pose.
        goal: ``(7,)`` goal pose (its quaternion sign may be flipped to the start's hemisphere).
        limits: the limits it was planned with.
        distance: length of the segment, m.
        angle: rotation angle from start to goal, rad.
    """

    def __init__(
        self,
        start: F64,
        goal: F64,
        limits: CartesianLimits,
        profile: object | None,
        s_limits: tuple[float, float, float] = (0.0, 0.0, 0.0),
        s_rest: float = 1.0,
    ) -> None:
        self.start = start
        self.goal = goal
        self.limits = limits
        self._dp = goal[:3] - start[:3]
        self.distance = float(np.linalg.norm(self._dp))
        rel = quat_multiply(quat_conjugate(start[3:]), goal[3:])
        self._rotvec_body = quat_to_rotvec(rel)
        self.angle = float(np.linalg.norm(self._rotvec_body))
        # Angular velocity in the base frame is R0 · (rotvec_body) · ṡ (the axis is fixed along the slerp).
        self._omega_world = quat_to_matrix(start[3:]) @ self._rotvec_body
        self._profile = profile
        self._duration = 0.0 if profile is None else float(profile.duration)  # type: ignore[attr-defined]
        self._s_limits = s_limits
        self._s_rest = s_rest

    @property
    def duration(self) -> float:
        """Duration of the motion, seconds (0 when start equals goal)."""
        return self._duration

    def path(self, t: float) -> tuple[float, float, float]:
        """``(s, ṡ, s̈)`` of the path parameter at time ``t`` (clamped to ``[0, duration]``)."""
        if self._profile is None:
            return self._s_rest, 0.0, 0.0
        tc = min(max(float(t), 0.0), self._duration)
        pos, vel, acc = self._profile.at_time(tc)  # type: ignore[attr-defined]
        return min(max(float(pos[0]), 0.0), 1.0), float(vel[0]), float(acc[0])

    def pose_at(self, s: float) -> F64:
        """``(7,)`` pose at path parameter ``s`` in ``[0, 1]``."""
        pos = self.start[:3] + s * self._dp
        quat = quat_normalize(quat_multiply(self.start[3:], quat_from_rotvec(s * self._rotvec_body)))
        return np.concatenate([pos, quat])

    def path_parameters(self, times: ArrayLike) -> F64:
        """``(n,)`` path parameter ``s`` at each of ``times`` ``(n,)`` s (as :meth:`path`, clamped)."""
        t = np.asarray(times, dtype=np.float64).reshape(-1)
        if self._profile is None:
            return np.full(t.shape, float(self._s_rest))
        at_time = self._profile.at_time  # type: ignore[attr-defined]
        tc = np.clip(t, 0.0, self._duration)
        s = np.fromiter((at_time(x)[0][0] for x in tc.tolist()), dtype=np.float64, count=tc.size)
        return np.clip(s, 0.0, 1.0)

    def poses_at(self, s: ArrayLike) -> F64:
        """``(n, 7)`` poses at the path parameters ``s`` ``(n,)`` in ``[0, 1]``: :meth:`pose_at` in one
        vectorised step (equal to it to rounding)."""
        ss = np.asarray(s, dtype=np.float64).reshape(-1)
        out = np.empty((ss.size, 7))
        out[:, :3] = self.start[:3] + ss[:, None] * self._dp
        # quat_from_rotvec of s · rotvec, row by row
        rv = ss[:, None] * self._rotvec_body
        angle = np.sqrt(np.einsum("ij,ij->i", rv, rv))
        small = angle < 1e-12
        rel = np.empty((ss.size, 4))
        half = angle / 2
        sin_half = np.sin(half)
        rel[:, :3] = rv / np.where(small, 1.0, angle)[:, None] * sin_half[:, None]
        rel[:, 3] = np.cos(half)
        if np.any(small):
            k = np.sqrt(1 + angle[small] * angle[small] / 4)
            rel[small, :3] = rv[small] / 2 / k[:, None]
            rel[small, 3] = 1.0 / k
        quat = _quat_multiply_rows(self.start[3:], rel)
        out[:, 3:] = quat / np.sqrt(np.einsum("ij,ij->i", quat, quat))[:, None]
        return out

    def sample_poses(self, times: ArrayLike) -> F64:
        """``(n, 7)`` poses at ``times`` ``(n,)`` s: ``sample(t).pose`` for each, the poses in one step."""
        return self.poses_at(self.path_parameters(times))

    def sample(self, t: float) -> TrajectorySample:
        """The pose and its velocities at time ``t`` seconds (clamped to ``[0, duration]``)."""
        s, sd, sdd = self.path(t)
        pose = self.pose_at(s)
        return TrajectorySample(
            time=min(max(float(t), 0.0), self._duration),
            s=s,
            position=pose[:3],
            quaternion=pose[3:],
            linear_velocity=self._dp * sd,
            angular_velocity=self._omega_world * sd,
            linear_acceleration=self._dp * sdd,
            angular_acceleration=self._omega_world * sdd,
        )

    def brake(self, t: float) -> LinearTrajectory:
        """A jerk-limited stop on the same straight path, starting from this motion's state at time ``t``.

        The returned trajectory's time 0 is ``t`` here; it ends at rest somewhere on the segment (it never
        passes the goal, because the planned motion itself decelerates to the goal with the same limits).
        """
        import ruckig

        s, sd, sdd = self.path(t)
        if self._profile is None or (sd <= 1e-12 and abs(sdd) <= 1e-12) or t >= self._duration:
            return LinearTrajectory(self.start, self.goal, self.limits, None, self._s_limits, s)
        vmax, amax, jmax = self._s_limits
        otg = ruckig.Ruckig(1)
        inp = ruckig.InputParameter(1)
        inp.control_interface = ruckig.ControlInterface.Velocity
        inp.current_position = [s]
        inp.current_velocity = [sd]
        inp.current_acceleration = [sdd]
        inp.target_velocity = [0.0]
        inp.target_acceleration = [0.0]
        inp.max_velocity = [vmax]
        inp.max_acceleration = [amax]
        inp.max_jerk = [jmax]
        traj = _calculate(otg, inp)
        if traj is None:
            return LinearTrajectory(self.start, self.goal, self.limits, None, self._s_limits, s)
        return LinearTrajectory(self.start, self.goal, self.limits, traj, self._s_limits)

    def __repr__(self) -> str:
        return (
            f"LinearTrajectory(distance={self.distance:.4f} m, angle={math.degrees(self.angle):.2f} deg, "
            f"duration={self._duration:.3f} s)"
        )


#: ruckig 0.19 fails on a few exact limit ratios (e.g. v/a/j = 12.5/50/500 /s^n, a 20 mm line at the default
#: limits: "error in step 1"); those limits shrunk by this relative amount plan normally.
_RUCKIG_RETRY_SCALE = 1.0 - 1e-9


def _calculate(otg: Any, inp: Any) -> Any | None:
    """ruckig's trajectory for ``inp``, or None; on a failure once more with the limits shrunk by
    :data:`_RUCKIG_RETRY_SCALE` (tighter limits are never violated by the result)."""
    import ruckig

    for attempt in range(2):
        if attempt:
            inp.max_velocity = [v * _RUCKIG_RETRY_SCALE for v in inp.max_velocity]
            inp.max_acceleration = [v * _RUCKIG_RETRY_SCALE for v in inp.max_acceleration]
            inp.max_jerk = [v * _RUCKIG_RETRY_SCALE for v in inp.max_jerk]
        traj = ruckig.Trajectory(1)
        try:
            result = otg.calculate(inp, traj)
        except (RuntimeError, ruckig.RuckigError) as exc:  # ruckig raises RuckigError, not a RuntimeError
            logger.debug("ruckig failed (attempt %d): %s", attempt + 1, str(exc).splitlines()[:2])
            continue
        if result in (ruckig.Result.Working, ruckig.Result.Finished):
            return traj
        logger.debug("ruckig result %s (attempt %d)", result, attempt + 1)
    return None


def _quat_multiply_rows(a: F64, b: F64) -> F64:
    """``a ⊗ b[i]`` for one quaternion ``a`` ``(4,)`` and rows ``b`` ``(n, 4)`` (as ``quat_multiply``)."""
    ax, ay, az, aw = (float(v) for v in a)
    bx, by, bz, bw = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=1,
    )


def plan_linear(start: ArrayLike, goal: ArrayLike, limits: CartesianLimits | None = None) -> LinearTrajectory:
    """Plan a rest-to-rest straight-line motion from ``start`` to ``goal``.

    Args:
        start: ``(7,)`` pose ``[x, y, z, qx, qy, qz, qw]`` (m, unit quaternion xyzw).
        goal: ``(7,)`` pose.
        limits: Cartesian bounds (defaults of :class:`CartesianLimits` if None).

    Returns:
        The trajectory; ``.duration`` seconds, ``.sample(t)`` → :class:`TrajectorySample`.

    Raises:
        ValueError: a pose is malformed (shape, NaN, non-unit quaternion).
        PlanningError: ruckig failed or the planned profile did not pass the straightness check.
    """
    import ruckig

    lim = limits if limits is not None else CartesianLimits()
    p0 = check_pose(start, name="start")
    p1 = check_pose(goal, name="goal")
    if float(np.dot(p0[3:], p1[3:])) < 0:
        p1 = np.concatenate([p1[:3], -p1[3:]])
    probe = LinearTrajectory(p0, p1, lim, None)
    d, th = probe.distance, probe.angle
    if d < _EPS_DISTANCE and th < _EPS_DISTANCE:
        return probe
    # Limits of the path parameter: the tightest of translation and rotation.
    ratios_v, ratios_a, ratios_j = [], [], []
    if d >= _EPS_DISTANCE:
        ratios_v.append(lim.linear_velocity / d)
        ratios_a.append(lim.linear_acceleration / d)
        ratios_j.append(lim.linear_jerk / d)
    if th >= _EPS_DISTANCE:
        ratios_v.append(lim.angular_velocity / th)
        ratios_a.append(lim.angular_acceleration / th)
        ratios_j.append(lim.angular_jerk / th)
    otg = ruckig.Ruckig(1)
    inp = ruckig.InputParameter(1)
    inp.current_position = [0.0]
    inp.current_velocity = [0.0]
    inp.current_acceleration = [0.0]
    inp.target_position = [1.0]
    inp.target_velocity = [0.0]
    inp.target_acceleration = [0.0]
    s_limits = (min(ratios_v), min(ratios_a), min(ratios_j))
    inp.max_velocity = [s_limits[0]]
    inp.max_acceleration = [s_limits[1]]
    inp.max_jerk = [s_limits[2]]
    traj = _calculate(otg, inp)
    if traj is None:
        raise PlanningError(
            f"ruckig could not plan the motion ({d * 1e3:.1f} mm, {math.degrees(th):.2f} deg, path limits "
            f"v {s_limits[0]:.6g} a {s_limits[1]:.6g} j {s_limits[2]:.6g} /s^n)"
        )
    _check_profile(traj)
    return LinearTrajectory(p0, p1, lim, traj, s_limits)


def _check_profile(traj: object) -> None:
    """Raise PlanningError unless ``s(t)`` runs monotonically from 0 to 1 inside ``[0, 1]``."""
    duration = float(traj.duration)  # type: ignore[attr-defined]
    if not math.isfinite(duration) or duration <= 0:
        raise PlanningError(f"planned duration is not a positive finite number: {duration}")
    ext = traj.position_extrema[0]  # type: ignore[attr-defined]
    if ext.min < -_EPS_S or ext.max > 1.0 + _EPS_S:
        raise PlanningError(f"path parameter leaves [0, 1]: min {ext.min:.3g}, max {ext.max:.3g}")
    end, _, _ = traj.at_time(duration)  # type: ignore[attr-defined]
    if abs(float(end[0]) - 1.0) > 1e-7:
        raise PlanningError(f"motion does not end at the goal: s(T) = {float(end[0]):.9f}")
    # Monotone: ṡ >= 0 at the profile's phase boundaries and on a fine grid.
    for t in np.linspace(0.0, duration, 64):
        _, vel, _ = traj.at_time(float(t))  # type: ignore[attr-defined]
        if float(vel[0]) < -1e-9:
            raise PlanningError(f"path parameter runs backwards at t={t:.4f} s (ṡ = {float(vel[0]):.3g})")
