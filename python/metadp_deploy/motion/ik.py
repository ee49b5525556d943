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

``solve_path(poses, q_start)`` solves a path ``(n, 7)`` sample by sample, each from the previous solution,
and names the first failing sample (:attr:`IKError.index`). For the UR it runs in one call of the compiled
extension by default (``metadp_deploy._pointproc.ur_ik_path``: the Rust crate ``urstream``, module ``ik``),
a port of :func:`ur_closest_ik` and of :meth:`URKinematics.solve`'s checks, operation for operation: it
agrees with the Python loop to rounding (``tests/motion/test_path_ik.py`` holds them within 1e-12 rad) and
fails on the same sample with the same reason and message, about a hundred times faster. The Python code
here stays the reference (``native=False``); the Panda always runs the Python loop.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from collections.abc import Callable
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

__all__ = [
    "UR3_DH",
    "ArmKinematics",
    "DHParameters",
    "IKError",
    "PandaKinematics",
    "URKinematics",
    "kinematics_for",
    "refine_ur_ik",
    "ur_closest_ik",
    "ur_ik_candidates",
]

TWO_PI = 2.0 * math.pi


class IKError(RuntimeError):
    """No acceptable IK solution (unreachable, outside limits, branch switch, jump or singular).

    Attributes:
        reason: a short machine-readable reason: ``"unreachable"``, ``"joint_limits"``, ``"branch_switch"``,
            ``"joint_jump"`` or ``"singular"``.
        index: the failing sample of a path (:meth:`ArmKinematics.solve_path`); None for a single pose.
    """

    def __init__(self, reason: str, message: str, *, index: int | None = None) -> None:
        super().__init__(message)
        self.reason = reason
        self.index = index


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

    def solve_path(self, poses: ArrayLike, q_start: ArrayLike, *, native: bool = True) -> F64:
        """Joints ``(n, dof)`` rad for the TCP poses ``(n, 7)`` of a path, each solved from the previous
        sample's solution (``q_start`` for the first), with the checks of :meth:`solve`.

        This is the reference loop (one :meth:`solve` per sample). ``native`` selects the compiled batch
        where a subclass has one (:meth:`URKinematics.solve_path`); here it changes nothing.

        Raises:
            ValueError: malformed ``poses`` (not ``(n, 7)``, NaN or inf) or ``q_start``.
            IKError: a sample has no acceptable solution; ``.index`` is that sample, the message starts with
                ``"sample <index>: "``.
        """
        arr = _path_poses(poses)
        q = self._joints(q_start, "q_start")
        out = np.empty((arr.shape[0], self.dof))
        for i in range(arr.shape[0]):
            try:
                q = self.solve(arr[i], q)
            except IKError as exc:
                raise IKError(exc.reason, f"sample {i}: {exc}", index=i) from exc
            out[i] = q
        return out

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


def _path_poses(poses: ArrayLike) -> F64:
    """``poses`` as a C-contiguous ``(n, 7)`` float64 array (``ValueError`` for another shape or NaN)."""
    arr = np.ascontiguousarray(poses, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 7:
        raise ValueError(f"poses: expected shape (n, 7) [x, y, z, qx, qy, qz, qw] rows, got {arr.shape}")
    bad = np.nonzero(~np.all(np.isfinite(arr), axis=1))[0]
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"poses: sample {i} contains NaN or inf: {arr[i].tolist()}")
    return arr


def _orthonormal(r: F64) -> F64:
    u, _, vt = np.linalg.svd(r)
    m = u @ vt
    if np.linalg.det(m) < 0:
        u[:, -1] *= -1
        m = u @ vt
    return np.asarray(m, dtype=np.float64)


# ---- UR ---------------------------------------------------------------------------------------------------

_UR_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)


@dataclasses.dataclass(frozen=True)
class DHParameters:
    """Standard Denavit-Hartenberg table of a 6-joint UR arm, as the controller reports it.

    Row ``i`` (joint ``i + 1``) is ``Rz(q_i + theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``; the product of the six
    rows is the flange pose in the controller's ``base`` frame. A nominal table has the UR structure
    (``d2 = d3 = 0``, ``a1 = a4 = a5 = a6 = 0``, ``alpha = (π/2, 0, 0, π/2, -π/2, 0)``, ``theta = 0``); a
    factory-calibrated one (primary-interface KinematicsInfo) departs from it by millimetres and milliradians.

    Attributes:
        d: ``(6,)`` link offsets, metres.
        a: ``(6,)`` link lengths, metres.
        alpha: ``(6,)`` link twists, rad.
        theta: ``(6,)`` joint angle offsets, rad.
    """

    d: tuple[float, ...]
    a: tuple[float, ...]
    alpha: tuple[float, ...] = _UR_ALPHA
    theta: tuple[float, ...] = (0.0,) * 6

    def __post_init__(self) -> None:
        for name in ("d", "a", "alpha", "theta"):
            raw = getattr(self, name)
            try:
                values = tuple(float(v) for v in raw)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"DH {name}: expected 6 numbers, got {raw!r}") from exc
            if len(values) != 6 or not all(math.isfinite(v) for v in values):
                raise ValueError(f"DH {name}: expected 6 finite numbers, got {list(values)}")
            object.__setattr__(self, name, values)

    @classmethod
    def nominal(cls, model: str = "ur3") -> DHParameters:
        """The nominal table of ``model`` (``"ur3"``, ``"ur3e"``, ``"ur5"``, ``"ur5e"``, ``"ur10"``, ...)."""
        if model not in _UR_NOMINAL:
            raise ValueError(f"model: expected one of {sorted(_UR_NOMINAL)}, got {model!r}")
        return _UR_NOMINAL[model]

    def perturbed(
        self, *, d: ArrayLike = 0.0, a: ArrayLike = 0.0, alpha: ArrayLike = 0.0, theta: ArrayLike = 0.0
    ) -> DHParameters:
        """This table plus deltas (each a scalar or ``(6,)``; metres for ``d``/``a``, rad for the angles)."""

        def add(base: tuple[float, ...], delta: ArrayLike) -> tuple[float, ...]:
            return tuple(float(v) for v in np.asarray(base) + np.broadcast_to(np.asarray(delta, float), (6,)))

        return DHParameters(add(self.d, d), add(self.a, a), add(self.alpha, alpha), add(self.theta, theta))

    @property
    def has_nominal_structure(self) -> bool:
        """True when the closed-form IK is exact for this table (see the class docstring)."""
        zero = (self.d[1], self.d[2], self.a[0], self.a[3], self.a[4], self.a[5], *self.theta)
        return all(abs(v) < 1e-12 for v in zero) and all(
            abs(x - y) < 1e-12 for x, y in zip(self.alpha, _UR_ALPHA, strict=True)
        )

    def frames(self, q: F64) -> F64:
        """``(6, 4, 4)`` DH frames 1..6 (the last: the flange) in the base frame for joints ``q`` (6,) rad."""
        out = np.empty((6, 4, 4))
        t = np.eye(4)
        for i in range(6):
            t = t @ _dh_row(self.d[i], self.a[i], self.alpha[i], float(q[i]) + self.theta[i])
            out[i] = t
        return out

    def forward(self, q: F64) -> F64:
        """``(4, 4)`` flange pose ``T_base_flange`` (metres) for joints ``q`` ``(6,)`` rad."""
        # The chain in plain floats (six small products are cheaper than six numpy matrix products).
        r00, r01, r02, px = 1.0, 0.0, 0.0, 0.0
        r10, r11, r12, py = 0.0, 1.0, 0.0, 0.0
        r20, r21, r22, pz = 0.0, 0.0, 1.0, 0.0
        for i in range(6):
            th = float(q[i]) + self.theta[i]
            ct, st = math.cos(th), math.sin(th)
            ca, sa = math.cos(self.alpha[i]), math.sin(self.alpha[i])
            a, d = self.a[i], self.d[i]
            # row i: [[ct, -st ca, st sa, a ct], [st, ct ca, -ct sa, a st], [0, sa, ca, d]]
            b00, b01, b02, b03 = ct, -st * ca, st * sa, a * ct
            b10, b11, b12, b13 = st, ct * ca, -ct * sa, a * st
            b21, b22 = sa, ca
            r00, r01, r02, px = (
                r00 * b00 + r01 * b10,
                r00 * b01 + r01 * b11 + r02 * b21,
                r00 * b02 + r01 * b12 + r02 * b22,
                r00 * b03 + r01 * b13 + r02 * d + px,
            )
            r10, r11, r12, py = (
                r10 * b00 + r11 * b10,
                r10 * b01 + r11 * b11 + r12 * b21,
                r10 * b02 + r11 * b12 + r12 * b22,
                r10 * b03 + r11 * b13 + r12 * d + py,
            )
            r20, r21, r22, pz = (
                r20 * b00 + r21 * b10,
                r20 * b01 + r21 * b11 + r22 * b21,
                r20 * b02 + r21 * b12 + r22 * b22,
                r20 * b03 + r21 * b13 + r22 * d + pz,
            )
        return np.array([[r00, r01, r02, px], [r10, r11, r12, py], [r20, r21, r22, pz], [0.0, 0.0, 0.0, 1.0]])

    def jacobian(self, q: F64) -> F64:
        """``(6, 6)`` geometric Jacobian of the flange in the base frame (linear rows first)."""
        return _jacobian_of(self.frames(q))


def _jacobian_of(fr: F64) -> F64:
    """Geometric Jacobian from the DH frames ``(6, 4, 4)`` (joint ``i`` turns about z of frame ``i - 1``)."""
    axes = np.empty((6, 3))
    axes[0] = (0.0, 0.0, 1.0)
    axes[1:] = fr[:5, :3, 2]
    arm = fr[5, :3, 3][None, :] - np.vstack([np.zeros((1, 3)), fr[:5, :3, 3]])
    jac = np.empty((6, 6))
    jac[0] = axes[:, 1] * arm[:, 2] - axes[:, 2] * arm[:, 1]
    jac[1] = axes[:, 2] * arm[:, 0] - axes[:, 0] * arm[:, 2]
    jac[2] = axes[:, 0] * arm[:, 1] - axes[:, 1] * arm[:, 0]
    jac[3:] = axes.T
    return jac


def _dh_row(d: float, a: float, alpha: float, theta: float) -> F64:
    ct, st = math.cos(theta), math.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


#: Nominal DH tables, ``(d1, a2, a3, d4, d5, d6)`` in metres (UR's published values, as in
#: ``ur_description``'s ``default_kinematics.yaml``).
_UR_NOMINAL = {
    name: DHParameters((d1, 0.0, 0.0, d4, d5, d6), (0.0, a2, a3, 0.0, 0.0, 0.0))
    for name, (d1, a2, a3, d4, d5, d6) in {
        "ur3": (0.1519, -0.24365, -0.21325, 0.11235, 0.08535, 0.0819),
        "ur3e": (0.15185, -0.24355, -0.2132, 0.13105, 0.08535, 0.0921),
        "ur5": (0.089159, -0.425, -0.39225, 0.10915, 0.09465, 0.0823),
        "ur5e": (0.1625, -0.425, -0.3922, 0.1333, 0.0997, 0.0996),
        "ur10": (0.1273, -0.612, -0.5723, 0.163941, 0.1157, 0.0922),
        "ur10e": (0.1807, -0.6127, -0.57155, 0.17415, 0.11985, 0.11655),
    }.items()
}
#: The UR3's nominal table (the twin's arm and the emulator's default).
UR3_DH = _UR_NOMINAL["ur3"]


def ur_ik_candidates(dh: DHParameters, T_base_flange: F64) -> F64:
    """Closed-form IK of a UR arm: ``(k, 6)`` joint solutions (``k <= 8``), rad, each joint in [-π, π).

    Exact for a table with the nominal structure; for a calibrated table the closed form runs on its nominal
    part (``d1``, ``a2``, ``a3``, ``d2 + d3 + d4``, ``d5``, ``d6``, minus the ``theta`` offsets) and the
    solutions are seeds for :func:`refine_ur_ik`. A wrist-singular solution (``sin q5 ≈ 0``) takes
    ``q6 = 0``. ``k = 0`` when the pose is out of reach.
    """
    d1, a2, a3, d5, d6 = dh.d[0], dh.a[1], dh.a[2], dh.d[4], dh.d[5]
    d4 = dh.d[1] + dh.d[2] + dh.d[3]
    t = T_base_flange
    # wrist centre (origin of frame 5) and the shoulder angle
    p5x, p5y = t[0, 3] - d6 * t[0, 2], t[1, 3] - d6 * t[1, 2]
    r = math.hypot(p5x, p5y)
    if r < abs(d4) - 1e-12 or r < 1e-12:
        return np.empty((0, 6))
    psi = math.atan2(p5y, p5x)
    phi = math.acos(max(-1.0, min(1.0, d4 / r)))
    r00, r01, r02, px = (float(v) for v in t[0])
    r10, r11, r12, py = (float(v) for v in t[1])
    r20, r21, r22, pz = (float(v) for v in t[2])
    out: list[tuple[float, ...]] = []
    for s1 in (1.0, -1.0):
        q1 = psi + s1 * phi + math.pi / 2
        c1, sn1 = math.cos(q1), math.sin(q1)
        c5 = (px * sn1 - py * c1 - d4) / d6
        if abs(c5) > 1.0 + 1e-9:
            continue
        base5 = math.acos(max(-1.0, min(1.0, c5)))
        for s5 in (1.0, -1.0):
            q5 = s5 * base5
            sin5, cos5 = math.sin(q5), math.cos(q5)
            if abs(sin5) < 1e-10:
                q6 = 0.0
            else:
                q6 = math.atan2((-r01 * sn1 + r11 * c1) / sin5, (r00 * sn1 - r10 * c1) / sin5)
            c6, sn6 = math.cos(q6), math.sin(q6)
            # joints 2-4 are parallel: a planar two-link problem for the origin of frame 3 in frame 1, and
            # the direction of frame 4's x axis there
            x04x = -sin5 * (r02 * c1 + r12 * sn1) - cos5 * (
                sn6 * (r01 * c1 + r11 * sn1) - c6 * (r00 * c1 + r10 * sn1)
            )
            x04y = cos5 * (r20 * c6 - r21 * sn6) - r22 * sin5
            p13x = (
                d5 * (sn6 * (r00 * c1 + r10 * sn1) + c6 * (r01 * c1 + r11 * sn1))
                - d6 * (r02 * c1 + r12 * sn1)
                + px * c1
                + py * sn1
            )
            p13y = pz - d1 - d6 * r22 + d5 * (r21 * c6 + r20 * sn6)
            c3 = (p13x * p13x + p13y * p13y - a2 * a2 - a3 * a3) / (2.0 * a2 * a3)
            if abs(c3) > 1.0 + 1e-9:
                continue
            base3 = math.acos(max(-1.0, min(1.0, c3)))
            for s3 in (1.0, -1.0):
                q3 = s3 * base3
                k1, k2 = a2 + a3 * math.cos(q3), a3 * math.sin(q3)
                q2 = math.atan2(k1 * p13y - k2 * p13x, k1 * p13x + k2 * p13y)
                c23, s23 = math.cos(q2 + q3), math.sin(q2 + q3)
                q4 = math.atan2(c23 * x04y - s23 * x04x, x04x * c23 + x04y * s23)
                out.append((q1, q2, q3, q4, q5, q6))
    if not out:
        return np.empty((0, 6))
    q = np.array(out) - np.asarray(dh.theta)
    return np.asarray((q + math.pi) % TWO_PI - math.pi, dtype=np.float64)


def refine_ur_ik(
    dh: DHParameters, T_base_flange: F64, q_seed: F64, *, tolerance: float = 1e-10, max_iterations: int = 20
) -> F64 | None:
    """Newton's method on the exact forward kinematics of ``dh`` from ``q_seed`` ``(6,)`` rad.

    Returns the joints whose flange pose is within ``tolerance`` (metres and rad) of ``T_base_flange``, or
    None when it does not converge (a singular Jacobian or a seed on no nearby solution).
    """
    q = np.asarray(q_seed, dtype=np.float64).copy()
    for _ in range(max_iterations):
        fr = dh.frames(q)
        cur = fr[5]
        err = np.concatenate(
            [
                T_base_flange[:3, 3] - cur[:3, 3],
                quat_to_rotvec(quat_from_matrix(T_base_flange[:3, :3] @ cur[:3, :3].T)),
            ]
        )
        if float(np.max(np.abs(err))) < tolerance:
            return q
        try:
            q = q + np.linalg.solve(_jacobian_of(fr), err)
        except np.linalg.LinAlgError:
            return None
    return None


#: When the closest closed-form solution is farther than this from ``q_near`` (largest joint difference, rad),
#: a Newton solve started at ``q_near`` is tried too: near a wrist singularity the closed form picks an
#: arbitrary ``q6`` and the solution on ``q_near``'s side of the singularity is missed.
IK_BRANCH_CHECK = 0.1


def ur_closest_ik(
    dh: DHParameters,
    T_base_flange: ArrayLike,
    q_near: ArrayLike,
    lower: ArrayLike,
    upper: ArrayLike,
) -> F64 | None:
    """The UR arm's joints ``(6,)`` rad reaching ``T_base_flange`` ``(4, 4)`` that lie closest to ``q_near``.

    This is the project's one UR IK (the runtime's :class:`URKinematics`, the twin plant and the controller
    emulator call it). Each closed-form solution (:func:`ur_ik_candidates`) is shifted by multiples of 2π to
    the equivalent nearest ``q_near`` and dropped when outside ``[lower, upper]`` ``(6,)``; the one with the
    smallest largest-joint difference wins. For a calibrated table it is then refined on the exact model
    (:func:`refine_ur_ik`); if it is farther than :data:`IK_BRANCH_CHECK`, a Newton solve from ``q_near`` is
    kept instead when it is closer. None when nothing reaches the pose within the limits.
    """
    t = np.asarray(T_base_flange, dtype=np.float64)
    near = np.asarray(q_near, dtype=np.float64)
    lo = np.asarray(lower, dtype=np.float64)
    hi = np.asarray(upper, dtype=np.float64)
    exact = dh.has_nominal_structure

    def inside(q: F64) -> NDArray[np.bool_]:
        return np.asarray(np.all((q >= lo - 1e-9) & (q <= hi + 1e-9), axis=-1))

    cands = ur_ik_candidates(dh, t)
    # each candidate's 2π-equivalent nearest q_near, within the limits
    cands = near + (cands - near + math.pi) % TWO_PI - math.pi
    cands = cands[inside(cands)]
    best: F64 | None = None
    best_d = math.inf
    if len(cands):
        dists = np.max(np.abs(cands - near), axis=1)
        i = int(np.argmin(dists))
        best, best_d = cands[i], float(dists[i])
    if best is not None and not exact:
        refined = refine_ur_ik(dh, t, best)
        if refined is not None:
            refined = near + (refined - near + math.pi) % TWO_PI - math.pi
        best = refined if refined is not None and inside(refined) else None
        best_d = math.inf if best is None else float(np.max(np.abs(best - near)))
    if best is None or best_d > IK_BRANCH_CHECK:
        local = refine_ur_ik(dh, t, near)
        if local is not None and inside(local) and float(np.max(np.abs(local - near))) < best_d:
            best = local
    return best


class URKinematics(ArmKinematics):
    """Analytic IK of a UR arm from its DH table (:func:`ur_closest_ik`), in the controller's ``base`` frame.

    Args:
        model: ``"ur3"`` (default), ``"ur3e"``, ``"ur5"``, ... (names the nominal table).
        dh: the DH table to use (the controller's calibrated one on a real arm); the model's nominal table
            by default.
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
        dh: DHParameters | None = None,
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
        if model not in _UR_NOMINAL:
            raise ValueError(f"model: expected one of {sorted(_UR_NOMINAL)}, got {model!r}")
        if dh is not None and not isinstance(dh, DHParameters):
            raise TypeError(f"dh: expected DHParameters, got {type(dh).__name__}")
        self.model = model
        self.dh = DHParameters.nominal(model) if dh is None else dh
        default_hi = np.array([TWO_PI, TWO_PI, math.pi, TWO_PI, TWO_PI, TWO_PI])
        self.upper = default_hi if upper is None else self._joints(upper, "upper")
        self.lower = -default_hi if lower is None else self._joints(lower, "lower")
        self.wrist_singularity = float(wrist_singularity)
        self.elbow_singularity = float(elbow_singularity)
        self.shoulder_singularity = float(shoulder_singularity)

    def _copy_with(self, *, T_flange_tcp: F64) -> URKinematics:
        return URKinematics(
            self.model,
            dh=self.dh,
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
        return self.dh.forward(q)

    def branch(self, q: F64) -> tuple[int, int, int]:
        """Configuration signs ``(shoulder, elbow, wrist)`` of joints ``q``; 0 where the sign is undefined."""
        wc = self._wrist_centre(q)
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

    def _wrist_centre(self, q: F64) -> F64:
        # Flange → wrist centre along the flange z axis (d6 of the DH table).
        t = self.flange(q)
        return np.asarray(t[:3, 3] - self.dh.d[5] * t[:3, 2], dtype=np.float64)

    def _solve_flange(self, T_base_flange: F64, q_near: F64) -> F64:
        best = ur_closest_ik(self.dh, T_base_flange, q_near, self.lower, self.upper)
        if best is None:
            if not len(ur_ik_candidates(self.dh, T_base_flange)):
                raise IKError("unreachable", "pose is out of the arm's reach (no analytic IK solution)")
            raise IKError("joint_limits", "every IK solution lies outside the joint limits")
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

    def solve_path(self, poses: ArrayLike, q_start: ArrayLike, *, native: bool = True) -> F64:
        """Joints ``(n, 6)`` rad for the TCP poses ``(n, 7)`` of a path, each from the previous solution.

        ``native=True`` (default) solves the whole path in one call of the compiled extension
        (``metadp_deploy._pointproc.ur_ik_path``, crate ``urstream``, module ``ik``): the same closed form,
        refinement and checks as :meth:`solve`, operation for operation, so it agrees with the Python loop
        (``native=False``, :meth:`ArmKinematics.solve_path`) to rounding and fails on the same sample with
        the same reason and message.

        Raises:
            ValueError: malformed ``poses`` or ``q_start``.
            IKError: a sample has no acceptable solution (``.index``, ``.reason``; the message starts with
                ``"sample <index>: "``).
            RuntimeError: ``native=True`` and the compiled extension lacks the function (an old build:
                rebuild it, or pass ``native=False``).
        """
        if not native:
            return super().solve_path(poses, q_start)
        ur_ik_path = _native_ur_ik_path()
        arr = _path_poses(poses)
        q0 = self._joints(q_start, "q_start")
        dh = np.array([self.dh.d, self.dh.a, self.dh.alpha, self.dh.theta], dtype=np.float64)
        qs, failure = ur_ik_path(
            arr,
            q0,
            dh=dh,
            lower=np.ascontiguousarray(self.lower, dtype=np.float64),
            upper=np.ascontiguousarray(self.upper, dtype=np.float64),
            max_joint_step=self.max_joint_step,
            wrist_singularity=self.wrist_singularity,
            elbow_singularity=self.elbow_singularity,
            shoulder_singularity=self.shoulder_singularity,
            t_base_world=np.ascontiguousarray(self._T_base_world, dtype=np.float64),
            t_tcp_flange=np.ascontiguousarray(self._T_tcp_flange, dtype=np.float64),
        )
        if failure is not None:
            index, reason, message = failure
            raise IKError(reason, f"sample {index}: {message}", index=index)
        return np.asarray(qs, dtype=np.float64)

    def _check_singular(self, q: F64) -> None:
        if abs(math.sin(q[4])) < self.wrist_singularity:
            raise IKError("singular", f"wrist singularity: |sin(q5)| = {abs(math.sin(q[4])):.4f}")
        if abs(math.sin(q[2])) < self.elbow_singularity:
            raise IKError("singular", f"elbow singularity: |sin(q3)| = {abs(math.sin(q[2])):.4f}")
        wc = self._wrist_centre(q)
        r = float(np.linalg.norm(wc[:2]))
        if r < self.shoulder_singularity:
            raise IKError(
                "singular", f"shoulder singularity: wrist centre {r * 1000:.1f} mm from the base axis"
            )


def _native_ur_ik_path() -> Callable[..., tuple[F64, tuple[int, str, str] | None]]:
    """The compiled path IK (``_pointproc.ur_ik_path``); RuntimeError when the extension lacks it."""
    hint = "rebuild the extension (pip install -e .) or pass native=False for the Python IK loop"
    try:
        from metadp_deploy import _pointproc
    except ImportError as exc:
        raise RuntimeError(
            f"the native UR path IK needs metadp_deploy._pointproc, which fails to import: {exc}; {hint}"
        ) from exc
    fn = getattr(_pointproc, "ur_ik_path", None)
    if fn is None:
        raise RuntimeError(
            "metadp_deploy._pointproc has no ur_ik_path (the compiled extension is older than this code); "
            + hint
        )
    return fn  # type: ignore[no-any-return]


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
