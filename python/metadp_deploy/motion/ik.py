"""Inverse kinematics for the runtime: analytic for the UR3, damped least squares for the Panda.

Both solvers follow the same contract (:class:`ArmKinematics`): ``forward(q) -> (7,) pose`` and
``solve(pose, q_near) -> q``. ``solve`` keeps the solution closest to ``q_near`` (the current joints) and
raises :class:`IKError` instead of returning a solution that

- does not exist (the pose is out of reach),
- lies outside the joint limits,
- changes the arm's configuration branch (shoulder, elbow or wrist flip) with respect to ``q_near``,
- jumps more than ``max_joint_step`` from ``q_near`` on some joint, or
- is at or near a singularity (wrist, elbow or shoulder for the UR; smallest singular value of the
  Jacobian for the Panda).

Poses are ``(7,)`` ``[x, y, z, qx, qy, qz, qw]`` of the TCP in the robot base frame (the world frame of the
twin). Each solver has a base transform ``T_world_base`` (where the kinematic base sits in that frame) and a
tool transform ``T_flange_tcp`` (flange → TCP), both ``(4, 4)``.
"""

from __future__ import annotations

import abc
import math
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from metadp_deploy.motion.rotations import (
    check_pose,
    matrix_to_pose,
    pose_to_matrix,
    quat_from_matrix,
    quat_to_rotvec,
)

F64 = NDArray[np.float64]

__all__ = ["ArmKinematics", "IKError", "PandaKinematics", "URKinematics", "kinematics_for"]

TWO_PI = 2.0 * math.pi


class IKError(RuntimeError):
    """No acceptable IK solution (unreachable, outside limits, branch switch, jump or singular).

    Attributes:
        reason: a short machine-readable reason: ``"unreachable"``, ``"joint_limits"``, ``"branch_switch"``,
            ``"joint_jump"`` or ``"singular"``.
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


def _invert(t: F64) -> F64:
    out = np.eye(4)
    r = t[:3, :3]
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t[:3, 3]
    return out


def _transform(name: str, value: ArrayLike | None) -> F64:
    if value is None:
        return np.eye(4)
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (4, 4) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected a finite (4, 4) transform, got shape {arr.shape}")
    if not np.allclose(arr[:3, :3] @ arr[:3, :3].T, np.eye(3), atol=1e-6) or not np.allclose(
        arr[3], [0, 0, 0, 1]
    ):
        raise ValueError(f"{name}: the rotation part is not orthonormal or the last row is not [0, 0, 0, 1]")
    return arr


class ArmKinematics(abc.ABC):
    """Forward and inverse kinematics of one arm with its base and tool transforms.

    Attributes:
        dof: number of joints.
        lower: ``(dof,)`` joint lower limits, rad.
        upper: ``(dof,)`` joint upper limits, rad.
        max_joint_step: largest accepted change of any joint between ``q_near`` and the solution, rad.
    """

    dof: int
    lower: F64
    upper: F64

    def __init__(
        self,
        *,
        T_world_base: ArrayLike | None = None,
        T_flange_tcp: ArrayLike | None = None,
        max_joint_step: float = 0.5,
    ) -> None:
        self.T_world_base = _transform("T_world_base", T_world_base)
        self.T_flange_tcp = _transform("T_flange_tcp", T_flange_tcp)
        self._T_base_world = _invert(self.T_world_base)
        self._T_tcp_flange = _invert(self.T_flange_tcp)
        if not math.isfinite(max_joint_step) or max_joint_step <= 0:
            raise ValueError(f"max_joint_step: expected a positive number, got {max_joint_step}")
        self.max_joint_step = float(max_joint_step)

    @abc.abstractmethod
    def flange(self, q: F64) -> F64:
        """``(4, 4)`` flange pose in the kinematic base frame for joints ``q`` ``(dof,)``."""

    @abc.abstractmethod
    def _solve_flange(self, T_base_flange: F64, q_near: F64) -> F64:
        """Joint solution for a flange pose in the base frame (raises IKError)."""

    def forward_matrix(self, q: ArrayLike) -> F64:
        """``(4, 4)`` TCP pose in the world frame."""
        qq = self._joints(q, "q")
        return self.T_world_base @ self.flange(qq) @ self.T_flange_tcp

    def forward(self, q: ArrayLike) -> F64:
        """``(7,)`` TCP pose ``[x, y, z, qx, qy, qz, qw]`` in the world frame for joints ``q`` (rad)."""
        return matrix_to_pose(self.forward_matrix(q))

    def solve(self, pose: ArrayLike, q_near: ArrayLike) -> F64:
        """Joints ``(dof,)`` rad reaching the TCP ``pose`` ``(7,)``, on ``q_near``'s branch and close to it.

        Raises:
            ValueError: malformed ``pose`` or ``q_near``.
            IKError: no acceptable solution (see the module docstring); ``.reason`` says which check failed.
        """
        t = pose_to_matrix(check_pose(pose, name="pose"))
        qn = self._joints(q_near, "q_near")
        q = self._solve_flange(self._T_base_world @ t @ self._T_tcp_flange, qn)
        step = np.abs(q - qn)
        j = int(np.argmax(step))
        if step[j] > self.max_joint_step:
            raise IKError(
                "joint_jump",
                f"IK solution moves joint {j} by {step[j]:.3f} rad from the current joints "
                f"(limit {self.max_joint_step:.3f} rad)",
            )
        return q

    def with_tcp_from_state(self, q: ArrayLike, tcp_pose: ArrayLike) -> ArmKinematics:
        """A copy whose tool transform makes ``forward(q)`` equal the reported ``tcp_pose`` (base kept).

        Use it once at connect time when the robot reports its TCP pose but not its tool offset.
        """
        qq = self._joints(q, "q")
        t_world_tcp = pose_to_matrix(check_pose(tcp_pose, name="tcp_pose"))
        t_flange_tcp = _invert(self.T_world_base @ self.flange(qq)) @ t_world_tcp
        # Re-orthonormalise (the reported pose is rounded).
        t_flange_tcp[:3, :3] = _orthonormal(t_flange_tcp[:3, :3])
        return self._copy_with(T_flange_tcp=t_flange_tcp)

    @abc.abstractmethod
    def _copy_with(self, *, T_flange_tcp: F64) -> ArmKinematics:
        """Same kinematics with another tool transform."""

    def _joints(self, q: ArrayLike, name: str) -> F64:
        arr = np.asarray(q, dtype=np.float64)
        if arr.shape != (self.dof,):
            raise ValueError(f"{name}: expected shape ({self.dof},), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name}: contains NaN or inf: {arr.tolist()}")
        return arr

    def _check_limits(self, q: F64) -> None:
        bad = np.nonzero((q < self.lower - 1e-9) | (q > self.upper + 1e-9))[0]
        if bad.size:
            j = int(bad[0])
            raise IKError(
                "joint_limits",
                f"IK solution puts joint {j} at {q[j]:.4f} rad, "
                f"outside [{self.lower[j]:.4f}, {self.upper[j]:.4f}]",
            )


def _orthonormal(r: F64) -> F64:
    u, _, vt = np.linalg.svd(r)
    m = u @ vt
    if np.linalg.det(m) < 0:
        u[:, -1] *= -1
        m = u @ vt
    return np.asarray(m, dtype=np.float64)


# ---- UR ---------------------------------------------------------------------------------------------------

_UR_MODELS = ("ur3", "ur3e", "ur5", "ur5e", "ur10", "ur10e")


class URKinematics(ArmKinematics):
    """Analytic IK of a UR arm (``ur-analytic-ik``), nominal DH, base frame ``base`` of the controller.

    Args:
        model: ``"ur3"`` (default), ``"ur3e"``, ``"ur5"``, ...
        T_world_base: ``(4, 4)`` pose of the UR ``base`` frame in the world frame (identity by default).
        T_flange_tcp: ``(4, 4)`` flange → TCP (identity by default).
        max_joint_step: largest accepted joint change from ``q_near``, rad.
        wrist_singularity: minimum ``|sin(q5)|`` (wrist singularity when the axes of joints 4 and 6 align).
        elbow_singularity: minimum ``|sin(q3)|`` (elbow stretched out or folded).
        shoulder_singularity: minimum distance of the wrist centre from the base's z axis, metres.
        lower, upper: joint limits, rad (default ±2π, elbow ±π as in UR's description package).
    """

    dof = 6

    def __init__(
        self,
        model: str = "ur3",
        *,
        T_world_base: ArrayLike | None = None,
        T_flange_tcp: ArrayLike | None = None,
        max_joint_step: float = 0.5,
        wrist_singularity: float = 0.05,
        elbow_singularity: float = 0.05,
        shoulder_singularity: float = 0.03,
        lower: ArrayLike | None = None,
        upper: ArrayLike | None = None,
    ) -> None:
        super().__init__(T_world_base=T_world_base, T_flange_tcp=T_flange_tcp, max_joint_step=max_joint_step)
        if model not in _UR_MODELS:
            raise ValueError(f"model: expected one of {list(_UR_MODELS)}, got {model!r}")
        import ur_analytic_ik

        self.model = model
        self._mod = getattr(ur_analytic_ik, model)
        default_hi = np.array([TWO_PI, TWO_PI, math.pi, TWO_PI, TWO_PI, TWO_PI])
        self.upper = default_hi if upper is None else self._joints(upper, "upper")
        self.lower = -default_hi if lower is None else self._joints(lower, "lower")
        self.wrist_singularity = float(wrist_singularity)
        self.elbow_singularity = float(elbow_singularity)
        self.shoulder_singularity = float(shoulder_singularity)

    def _copy_with(self, *, T_flange_tcp: F64) -> URKinematics:
        return URKinematics(
            self.model,
            T_world_base=self.T_world_base,
            T_flange_tcp=T_flange_tcp,
            max_joint_step=self.max_joint_step,
            wrist_singularity=self.wrist_singularity,
            elbow_singularity=self.elbow_singularity,
            shoulder_singularity=self.shoulder_singularity,
            lower=self.lower,
            upper=self.upper,
        )

    def flange(self, q: F64) -> F64:
        return np.asarray(self._mod.forward_kinematics(*[float(v) for v in q]), dtype=np.float64)

    def branch(self, q: F64) -> tuple[int, int, int]:
        """Configuration signs ``(shoulder, elbow, wrist)`` of joints ``q``; 0 where the sign is undefined."""
        t = self.flange(q)
        d6 = self._d6()
        wc = t[:3, 3] - d6 * t[:3, 2]
        # Shoulder: which side of the base the wrist centre is on, seen along the shoulder joint's direction.
        shoulder_axis = np.array([math.sin(q[0]), -math.cos(q[0])])
        side = float(np.dot(wc[:2], shoulder_axis))
        elbow = math.sin(q[2])
        wrist = math.sin(q[4])

        def sgn(v: float, eps: float) -> int:
            return 0 if abs(v) < eps else (1 if v > 0 else -1)

        return (
            sgn(side, self.shoulder_singularity),
            sgn(elbow, self.elbow_singularity),
            sgn(wrist, self.wrist_singularity),
        )

    def _d6(self) -> float:
        # Distance flange → wrist centre along the flange z axis (d6 of the DH table).
        return _UR_D6[self.model]

    def _solve_flange(self, T_base_flange: F64, q_near: F64) -> F64:
        sols = self._mod.inverse_kinematics(np.ascontiguousarray(T_base_flange))
        if not sols:
            raise IKError("unreachable", "pose is out of the arm's reach (no analytic IK solution)")
        best: F64 | None = None
        best_dist = math.inf
        for sol in sols:
            q = np.asarray(sol, dtype=np.float64)
            if not np.all(np.isfinite(q)):
                continue
            # Unwrap each joint to the 2π-equivalent nearest to q_near.
            q = q + TWO_PI * np.round((q_near - q) / TWO_PI)
            if np.any(q < self.lower - 1e-9) or np.any(q > self.upper + 1e-9):
                continue
            dist = float(np.sum((q - q_near) ** 2))
            if dist < best_dist:
                best, best_dist = q, dist
        if best is None:
            raise IKError("joint_limits", f"all {len(sols)} IK solutions lie outside the joint limits")
        self._check_singular(best)
        want = self.branch(q_near)
        got = self.branch(best)
        for name, w, g in zip(("shoulder", "elbow", "wrist"), want, got, strict=True):
            if w != 0 and g != w:
                raise IKError(
                    "branch_switch",
                    f"the closest IK solution flips the {name} configuration ({w:+d} → {g:+d})",
                )
        return best

    def _check_singular(self, q: F64) -> None:
        if abs(math.sin(q[4])) < self.wrist_singularity:
            raise IKError("singular", f"wrist singularity: |sin(q5)| = {abs(math.sin(q[4])):.4f}")
        if abs(math.sin(q[2])) < self.elbow_singularity:
            raise IKError("singular", f"elbow singularity: |sin(q3)| = {abs(math.sin(q[2])):.4f}")
        t = self.flange(q)
        wc = t[:3, 3] - self._d6() * t[:3, 2]
        r = float(np.linalg.norm(wc[:2]))
        if r < self.shoulder_singularity:
            raise IKError(
                "singular", f"shoulder singularity: wrist centre {r * 1000:.1f} mm from the base axis"
            )


_UR_D6 = {"ur3": 0.0819, "ur3e": 0.0921, "ur5": 0.0823, "ur5e": 0.0996, "ur10": 0.0922, "ur10e": 0.1165}


# ---- Panda ------------------------------------------------------------------------------------------------

# Modified DH (Craig) of the Franka Emika Panda: per joint (a_{i-1}, d_i, alpha_{i-1}); then the flange.
_PANDA_DH = np.array(
    [
        [0.0, 0.333, 0.0],
        [0.0, 0.0, -math.pi / 2],
        [0.0, 0.316, math.pi / 2],
        [0.0825, 0.0, math.pi / 2],
        [-0.0825, 0.384, -math.pi / 2],
        [0.0, 0.0, math.pi / 2],
        [0.088, 0.0, math.pi / 2],
    ]
)
_PANDA_FLANGE_D = 0.107
_PANDA_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
_PANDA_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])


def _mdh(a: float, d: float, alpha: float, theta: float) -> F64:
    ca, sa = round(math.cos(alpha), 15), round(math.sin(alpha), 15)
    ct, st = math.cos(theta), math.sin(theta)
    return np.array(
        [
            [ct, -st, 0.0, a],
            [st * ca, ct * ca, -sa, -sa * d],
            [st * sa, ct * sa, ca, ca * d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


class PandaKinematics(ArmKinematics):
    """Numeric IK of the Franka Emika Panda (damped least squares with a pull towards ``q_near``).

    The redundant seventh degree of freedom is resolved by starting at ``q_near`` and projecting a pull
    towards it into the Jacobian's null space, so consecutive solutions along a path stay on one branch.

    Args:
        T_world_base: ``(4, 4)`` pose of the Panda's ``link0`` in the world frame.
        T_flange_tcp: ``(4, 4)`` flange (``link8``) → TCP; the Franka Hand's centre is about 0.1034 m along z,
            rotated −π/4 about z.
        max_joint_step: largest accepted joint change from ``q_near``, rad.
        min_singular_value: smallest accepted singular value of the 6×7 Jacobian at the solution.
        tolerance: position tolerance, metres (the orientation tolerance is ``tolerance`` radians × 10).
        max_iterations: iterations of the solver per call.
        lower, upper: joint limits (Franka's datasheet by default).
    """

    dof = 7

    def __init__(
        self,
        *,
        T_world_base: ArrayLike | None = None,
        T_flange_tcp: ArrayLike | None = None,
        max_joint_step: float = 0.5,
        min_singular_value: float = 0.02,
        tolerance: float = 1e-6,
        max_iterations: int = 100,
        lower: ArrayLike | None = None,
        upper: ArrayLike | None = None,
    ) -> None:
        super().__init__(T_world_base=T_world_base, T_flange_tcp=T_flange_tcp, max_joint_step=max_joint_step)
        self.lower = _PANDA_LOWER.copy() if lower is None else self._joints(lower, "lower")
        self.upper = _PANDA_UPPER.copy() if upper is None else self._joints(upper, "upper")
        self.min_singular_value = float(min_singular_value)
        self.tolerance = float(tolerance)
        self.max_iterations = int(max_iterations)

    def _copy_with(self, *, T_flange_tcp: F64) -> PandaKinematics:
        return PandaKinematics(
            T_world_base=self.T_world_base,
            T_flange_tcp=T_flange_tcp,
            max_joint_step=self.max_joint_step,
            min_singular_value=self.min_singular_value,
            tolerance=self.tolerance,
            max_iterations=self.max_iterations,
            lower=self.lower,
            upper=self.upper,
        )

    def _chain(self, q: F64) -> list[F64]:
        """Frames of joints 1..7 and the flange in the base frame (8 transforms)."""
        frames = []
        t = np.eye(4)
        for i in range(7):
            a, d, alpha = _PANDA_DH[i]
            t = t @ _mdh(a, d, alpha, float(q[i]))
            frames.append(t)
        flange = t.copy()
        flange[:3, 3] = t[:3, 3] + _PANDA_FLANGE_D * t[:3, 2]
        frames.append(flange)
        return frames

    def flange(self, q: F64) -> F64:
        return self._chain(q)[-1]

    def jacobian(self, q: ArrayLike) -> F64:
        """``(6, 7)`` geometric Jacobian of the TCP (linear rows first) in the world frame."""
        qq = self._joints(q, "q")
        return self._jacobian(qq)

    def _jacobian(self, q: F64) -> F64:
        return self._tcp_and_jacobian(q)[1]

    def _tcp_and_jacobian(self, q: F64) -> tuple[F64, F64]:
        """TCP pose in the base frame and the ``(6, 7)`` Jacobian in the world frame, from one chain pass."""
        frames = self._chain(q)
        tcp_t = frames[-1] @ self.T_flange_tcp
        tcp = tcp_t[:3, 3]
        zs = np.array([f[:3, 2] for f in frames[:7]])  # (7, 3) joint axes
        arm = tcp[None, :] - np.array([f[:3, 3] for f in frames[:7]])  # (7, 3) axis → TCP
        jac = np.empty((6, 7))
        jac[0] = zs[:, 1] * arm[:, 2] - zs[:, 2] * arm[:, 1]
        jac[1] = zs[:, 2] * arm[:, 0] - zs[:, 0] * arm[:, 2]
        jac[2] = zs[:, 0] * arm[:, 1] - zs[:, 1] * arm[:, 0]
        jac[3:] = zs.T
        r = self.T_world_base[:3, :3]
        jac[:3] = r @ jac[:3]
        jac[3:] = r @ jac[3:]
        return tcp_t, jac

    def _solve_flange(self, T_base_flange: F64, q_near: F64) -> F64:
        target = T_base_flange @ self.T_flange_tcp  # TCP in the base frame
        q = np.clip(q_near, self.lower, self.upper)
        damping = 1e-6
        r = self.T_world_base[:3, :3]
        eye6 = np.eye(6)
        jac_b = np.zeros((6, 7))
        converged = False
        for _ in range(self.max_iterations):
            cur, jac = self._tcp_and_jacobian(q)
            jac_b = np.vstack([r.T @ jac[:3], r.T @ jac[3:]])  # back to the base frame
            e_pos = target[:3, 3] - cur[:3, 3]
            e_rot = quat_to_rotvec(quat_from_matrix(target[:3, :3] @ cur[:3, :3].T))
            if np.linalg.norm(e_pos) < self.tolerance and np.linalg.norm(e_rot) < self.tolerance * 10:
                converged = True
                break
            err = np.concatenate([e_pos, e_rot])
            jjt = jac_b @ jac_b.T
            dq = jac_b.T @ np.linalg.solve(jjt + damping * eye6, err)
            # Null-space pull towards q_near keeps the redundant DoF on its branch (exact projector, so the
            # pull does not leak into the task error).
            pull = 0.5 * (q_near - q)
            dq += pull - jac_b.T @ np.linalg.solve(jjt + 1e-12 * eye6, jac_b @ pull)
            q = np.clip(q + dq, self.lower, self.upper)
        if not converged:
            raise IKError("unreachable", f"numeric IK did not converge in {self.max_iterations} iterations")
        self._check_limits(q)
        # Smallest singular value of J from the eigenvalues of J Jᵀ (6×6; cheaper than an SVD).
        smin = math.sqrt(max(float(np.linalg.eigvalsh(jac_b @ jac_b.T)[0]), 0.0))
        if smin < self.min_singular_value:
            raise IKError("singular", f"near a singularity: smallest Jacobian singular value {smin:.4f}")
        return np.asarray(q, dtype=np.float64)


def kinematics_for(robot: Literal["ur3", "ur3e", "panda"], **kwargs: object) -> ArmKinematics:
    """Kinematics of a model by name (``"ur3"``, ``"ur3e"`` or ``"panda"``); kwargs go to the class."""
    if robot in ("ur3", "ur3e"):
        return URKinematics(robot, **kwargs)  # type: ignore[arg-type]
    if robot == "panda":
        return PandaKinematics(**kwargs)  # type: ignore[arg-type]
    raise ValueError(f"robot: expected 'ur3', 'ur3e' or 'panda', got {robot!r}")
