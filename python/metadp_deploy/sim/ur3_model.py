"""The UR3 (CB3) model: its DH table (nominal by default), forward kinematics and the project-built URDF.

The DH table and the kinematics come from :mod:`metadp_deploy.motion.ik`
(:data:`~metadp_deploy.motion.ik.UR3_DH`, :class:`~metadp_deploy.motion.ik.DHParameters`); this module adds
the URDF. The URDF is generated from a DH
table (the nominal one for the shipped asset, a perturbed one for an emulated "calibrated" arm) so that
PyBullet's link frames match the DH model exactly: URDF link ``i`` is DH frame ``i-1`` turned by
``Rz(q_i + theta_i)``; the joint origin of joint ``i`` is the trailing part ``Tz(d) Tx(a) Rx(alpha)`` of DH
row ``i-1`` followed by ``Rz(theta_i)``. The ``flange`` link is DH frame 6, the frame the UR
controller reports as the tool flange (zero TCP) in its ``base`` frame, which is the twin's world frame
when the robot stands at the origin.

The gripper is a Robotiq-2F-85-like parallel gripper (85 mm stroke) made of boxes: a coupling, a body and
two prismatic fingers that close along the flange y axis. Its TCP is :data:`TCP_OFFSET_Z` metres along
the flange z axis (between the finger pads).

Sources of the numbers: ``docs``-level facts in the UR DH article and the ROS2 description's UR3 config
(d1 0.1519, a2 -0.24365, a3 -0.21325, d4 0.11235, d5 0.08535, d6 0.0819; masses 2.0/3.42/1.26/0.8/0.8/0.35 kg;
velocity pi rad/s for joints 1-3 and 2 pi for 4-6; effort 56/56/28/12/12/12 Nm).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.motion.ik import UR3_DH, DHParameters

__all__ = [
    "DH_A",
    "DH_ALPHA",
    "DH_D",
    "EFFORT_LIMITS",
    "GRIPPER_STROKE",
    "JOINT_LOWER",
    "JOINT_NAMES",
    "JOINT_UPPER",
    "TCP_OFFSET_Z",
    "URDF_NAME",
    "VELOCITY_LIMITS",
    "build_urdf",
    "dh_fk",
    "dh_fk_all",
    "tcp_transform",
    "urdf_path",
]

#: Nominal standard DH parameters of the UR3 (CB3), metres / radians (theta offsets are 0); the values of
#: :data:`metadp_deploy.motion.ik.UR3_DH`.
DH_D = np.array(UR3_DH.d)
DH_A = np.array(UR3_DH.a)
DH_ALPHA = np.array(UR3_DH.alpha)

JOINT_NAMES = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
#: Joint position limits, rad (elbow +-pi as in the ROS description; others +-2 pi).
JOINT_LOWER = np.array([-2 * math.pi, -2 * math.pi, -math.pi, -2 * math.pi, -2 * math.pi, -2 * math.pi])
JOINT_UPPER = -JOINT_LOWER
#: Joint speed limits, rad/s.
VELOCITY_LIMITS = np.array([math.pi, math.pi, math.pi, 2 * math.pi, 2 * math.pi, 2 * math.pi])
#: Joint torque limits, N m.
EFFORT_LIMITS = np.array([56.0, 56.0, 28.0, 12.0, 12.0, 12.0])
LINK_MASSES = (2.0, 3.42, 1.26, 0.8, 0.8, 0.35)
BASE_MASS = 2.0

#: Gripper stroke (full opening), metres.
GRIPPER_STROKE = 0.085
#: TCP along the flange z axis, metres (centre of the finger pads).
TCP_OFFSET_Z = 0.135
#: Finger pad geometry, metres: centre along flange z, length along z, thickness along y, width along x.
FINGER_Z = 0.125
FINGER_LENGTH = 0.06
FINGER_THICKNESS = 0.01
FINGER_WIDTH = 0.022
FINGER_MASS = 0.06

URDF_NAME = "ur3_gripper.urdf"


def _check_q(q: NDArray[np.float64]) -> NDArray[np.float64]:
    arr = np.asarray(q, dtype=np.float64)
    if arr.shape != (6,):
        raise ValueError(f"q: expected shape (6,), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"q: expected finite joint angles, got {arr.tolist()}")
    return arr


def dh_fk_all(q: NDArray[np.float64], dh: DHParameters = UR3_DH) -> NDArray[np.float64]:
    """DH frames 1..6 of table ``dh`` (nominal UR3 by default) for joint angles ``q`` ``(6,)`` rad.

    Returns:
        ``(6, 4, 4)`` poses ``T_base_frame_i`` (metres).
    """
    return dh.frames(_check_q(q))


def dh_fk(q: NDArray[np.float64], dh: DHParameters = UR3_DH) -> NDArray[np.float64]:
    """The flange pose ``T_base_flange`` (4×4, metres) of table ``dh`` for ``q`` ``(6,)`` rad."""
    return dh.forward(_check_q(q))


def tcp_transform() -> NDArray[np.float64]:
    """``T_flange_tcp`` (4×4): the gripper's TCP in the flange frame (a pure offset along z)."""
    T = np.eye(4)
    T[2, 3] = TCP_OFFSET_Z
    return T


# ---- URDF generation --------------------------------------------------------------------------------


def _fmt(v: float) -> str:
    return f"{v:.10g}"


def _origin(xyz: tuple[float, float, float], rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> str:
    return f'<origin xyz="{" ".join(_fmt(x) for x in xyz)}" rpy="{" ".join(_fmt(r) for r in rpy)}"/>'


def _box_inertia(m: float, sx: float, sy: float, sz: float) -> tuple[float, float, float]:
    return (m * (sy**2 + sz**2) / 12, m * (sx**2 + sz**2) / 12, m * (sx**2 + sy**2) / 12)


def _cyl_inertia(m: float, r: float, h: float) -> tuple[float, float, float]:
    side = m * (3 * r**2 + h**2) / 12
    return (side, side, m * r**2 / 2)


def _inertial(m: float, com: tuple[float, float, float], inertia: tuple[float, float, float]) -> str:
    ixx, iyy, izz = (max(v, 1e-6) for v in inertia)
    return (
        f'<inertial>{_origin(com)}<mass value="{_fmt(m)}"/>'
        f'<inertia ixx="{_fmt(ixx)}" ixy="0" ixz="0" iyy="{_fmt(iyy)}" iyz="0" izz="{_fmt(izz)}"/></inertial>'
    )


def _shape(
    kind: str, geom: str, xyz: tuple[float, float, float], rpy: tuple[float, float, float], mat: str
) -> str:
    material = f'<material name="{mat}"/>' if kind == "visual" else ""
    return f"<{kind}>{_origin(xyz, rpy)}<geometry>{geom}</geometry>{material}</{kind}>"


def _cylinder_along(axis: str, r: float, length: float, centre: tuple[float, float, float], mat: str) -> str:
    rpy = {"x": (0.0, math.pi / 2, 0.0), "y": (math.pi / 2, 0.0, 0.0), "z": (0.0, 0.0, 0.0)}[axis]
    geom = f'<cylinder radius="{_fmt(r)}" length="{_fmt(abs(length))}"/>'
    return _shape("visual", geom, centre, rpy, mat) + _shape("collision", geom, centre, rpy, mat)


def _box(size: tuple[float, float, float], centre: tuple[float, float, float], mat: str) -> str:
    geom = f'<box size="{" ".join(_fmt(s) for s in size)}"/>'
    return _shape("visual", geom, centre, (0.0, 0.0, 0.0), mat) + _shape(
        "collision", geom, centre, (0.0, 0.0, 0.0), mat
    )


def _joint_rpy(alpha: float, theta: float) -> tuple[float, float, float]:
    """URDF ``rpy`` (``R = Rz(yaw) Ry(pitch) Rx(roll)``) of ``Rx(alpha) Rz(theta)``."""
    if theta == 0.0:
        return (alpha, 0.0, 0.0)
    ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
    r = np.array([[ct, -st, 0.0], [ca * st, ca * ct, -sa], [sa * st, sa * ct, ca]])
    return (
        math.atan2(r[2, 1], r[2, 2]),
        math.asin(max(-1.0, min(1.0, -r[2, 0]))),
        math.atan2(r[1, 0], r[0, 0]),
    )


def build_urdf(dh: DHParameters = UR3_DH) -> str:
    """The UR3 + gripper URDF text for DH table ``dh`` (deterministic; :func:`urdf_path` is the text of the
    nominal table written to the assets)."""
    d, a, alpha, theta = np.array(dh.d), np.array(dh.a), np.array(dh.alpha), dh.theta
    parts: list[str] = ['<?xml version="1.0"?>', '<robot name="ur3_gripper">']
    parts.append('<material name="ur_grey"><color rgba="0.7 0.7 0.72 1"/></material>')
    parts.append('<material name="ur_blue"><color rgba="0.35 0.55 0.8 1"/></material>')
    parts.append('<material name="dark"><color rgba="0.15 0.15 0.17 1"/></material>')
    parts.append('<material name="pad"><color rgba="0.3 0.3 0.3 1"/></material>')
    # base_link = the controller's base frame (DH frame 0)
    parts.append(
        '<link name="base_link">'
        + _inertial(BASE_MASS, (0, 0, 0.03), _cyl_inertia(BASE_MASS, 0.064, 0.06))
        + _cylinder_along("z", 0.064, 0.06, (0, 0, 0.03), "ur_grey")
        + "</link>"
    )
    # link geometry in URDF link frames (= DH frame i-1 turned by q_i)
    geoms = [
        _cylinder_along("z", 0.045, d[0] - 0.06, (0, 0, 0.06 + (d[0] - 0.06) / 2), "ur_blue"),
        _cylinder_along("x", 0.04, abs(a[1]), (a[1] / 2, 0, 0), "ur_grey")
        + _cylinder_along("z", 0.045, 0.1, (0, 0, 0), "ur_blue"),
        _cylinder_along("x", 0.032, abs(a[2]), (a[2] / 2, 0, 0), "ur_grey")
        + _cylinder_along("z", 0.04, 0.08, (0, 0, 0), "ur_blue"),
        _cylinder_along("z", 0.032, d[3], (0, 0, d[3] / 2), "ur_blue"),
        _cylinder_along("z", 0.032, d[4], (0, 0, d[4] / 2), "ur_blue"),
        _cylinder_along("z", 0.032, d[5], (0, 0, d[5] / 2), "ur_grey"),
    ]
    coms: list[tuple[float, float, float]] = [
        (0, 0, d[0] / 2),
        (a[1] / 2, 0, 0),
        (a[2] / 2, 0, 0),
        (0, 0, d[3] / 2),
        (0, 0, d[4] / 2),
        (0, 0, d[5] / 2),
    ]
    sizes = [d[0], abs(a[1]), abs(a[2]), d[3], d[4], d[5]]
    names = [
        "shoulder_link",
        "upper_arm_link",
        "forearm_link",
        "wrist_1_link",
        "wrist_2_link",
        "wrist_3_link",
    ]
    parent = "base_link"
    for i in range(6):
        if i == 0:
            xyz, rpy = (0.0, 0.0, 0.0), (0.0, 0.0, float(theta[0]))
        else:
            # trailing part of DH row i-1: Tz(d) Tx(a) Rx(alpha) == translation (a, 0, d) then roll alpha;
            # then joint i's angle offset about the new z
            xyz, rpy = (float(a[i - 1]), 0.0, float(d[i - 1])), _joint_rpy(float(alpha[i - 1]), theta[i])
        m = LINK_MASSES[i]
        inertia = _cyl_inertia(m, 0.04, float(sizes[i]))
        if i in (1, 2):  # the long links lie along x
            inertia = (inertia[2], inertia[0], inertia[0])
        parts.append(f'<link name="{names[i]}">' + _inertial(m, coms[i], inertia) + geoms[i] + "</link>")
        parts.append(
            f'<joint name="{JOINT_NAMES[i]}" type="revolute">'
            f'<parent link="{parent}"/><child link="{names[i]}"/>'
            f'{_origin(xyz, rpy)}<axis xyz="0 0 1"/>'
            f'<limit lower="{_fmt(JOINT_LOWER[i])}" upper="{_fmt(JOINT_UPPER[i])}" '
            f'effort="{_fmt(EFFORT_LIMITS[i])}" velocity="{_fmt(VELOCITY_LIMITS[i])}"/>'
            '<dynamics damping="0.0" friction="0.0"/></joint>'
        )
        parent = names[i]
    # flange = DH frame 6
    parts.append('<link name="flange">' + _inertial(0.01, (0, 0, 0), (1e-6, 1e-6, 1e-6)) + "</link>")
    parts.append(
        f'<joint name="flange_joint" type="fixed"><parent link="wrist_3_link"/><child link="flange"/>'
        f"{_origin((float(a[5]), 0.0, float(d[5])), (float(alpha[5]), 0.0, 0.0))}</joint>"
    )
    # gripper: coupling + body, fixed to the flange
    body = _cylinder_along("z", 0.0375, 0.015, (0, 0, 0.0075), "dark") + _box(
        (0.05, 0.11, 0.08), (0, 0, 0.055), "dark"
    )
    parts.append(
        '<link name="gripper_body">'
        + _inertial(0.6, (0, 0, 0.05), _box_inertia(0.6, 0.05, 0.11, 0.1))
        + body
        + "</link>"
    )
    parts.append(
        '<joint name="gripper_mount" type="fixed"><parent link="flange"/><child link="gripper_body"/>'
        f"{_origin((0.0, 0.0, 0.0))}</joint>"
    )
    half_open = GRIPPER_STROKE / 2 + FINGER_THICKNESS / 2
    for side, sign in (("left", 1.0), ("right", -1.0)):
        name = f"{side}_finger"
        geom = _box((FINGER_WIDTH, FINGER_THICKNESS, FINGER_LENGTH), (0, 0, 0), "pad")
        parts.append(
            f'<link name="{name}">'
            + _inertial(
                FINGER_MASS,
                (0, 0, 0),
                _box_inertia(FINGER_MASS, FINGER_WIDTH, FINGER_THICKNESS, FINGER_LENGTH),
            )
            + geom
            + "</link>"
        )
        parts.append(
            f'<joint name="{name}_joint" type="prismatic"><parent link="gripper_body"/><child link="{name}"/>'
            f"{_origin((0.0, sign * half_open, FINGER_Z))}"
            f'<axis xyz="0 {_fmt(-sign)} 0"/>'
            f'<limit lower="0" upper="{_fmt(GRIPPER_STROKE / 2)}" effort="235" velocity="0.15"/></joint>'
        )
    parts.append('<link name="tcp">' + _inertial(0.001, (0, 0, 0), (1e-7, 1e-7, 1e-7)) + "</link>")
    parts.append(
        '<joint name="tcp_joint" type="fixed"><parent link="flange"/><child link="tcp"/>'
        f"{_origin((0.0, 0.0, TCP_OFFSET_Z))}</joint>"
    )
    parts.append("</robot>")
    return "\n".join(parts) + "\n"


def urdf_path() -> Path:
    """Path of the shipped UR3 + gripper URDF (``sim/assets/ur3_gripper.urdf``, package-relative)."""
    return Path(__file__).resolve().parent / "assets" / URDF_NAME
