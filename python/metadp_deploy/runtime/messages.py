"""Every message the runtime's nodes exchange over Zenoh: key expressions, schemas, encoding and validation.

Encoding (one Zenoh payload per message, little-endian)::

    b"MDP1" | uint32 header length N | N bytes UTF-8 JSON header | array blobs, in header order

The JSON header always holds ``schema`` (:data:`SCHEMA_VERSION`), ``kind`` (the message type), ``seq``
(per-sender
sequence number, strictly increasing), ``stamp`` (sender's ``time.time()`` when it was sent, seconds; on
several
hosts, synchronise clocks with chrony/PTP) and ``sender`` (the sending node's name), plus the type's scalar
fields
and an ``arrays`` list of ``[name, dtype, shape]``; the raw array bytes follow in that order.

Every received payload goes through :meth:`Receiver.accept`, which decodes it and checks schema version, kind,
sender, sequence number (a replayed or reordered message is refused), age, and each field's shape, dtype and
finiteness, and frame names. A message that fails is dropped and counted per reason
(:attr:`Receiver.dropped`);
it is never handed to the node.

Key expressions (``{ns}`` is the deployment namespace, ``metadp`` by default):

============================  ===================  ======================  ====================
key                           message              publisher               subscribers
============================  ===================  ======================  ====================
``{ns}/camera/{name}/frame``  :class:`CameraFrame` camera node             policy node
``{ns}/camera/trigger``       :class:`CaptureTrigger` policy node         camera node (trigger mode)
``{ns}/robot/state``          :class:`RobotStateMsg` driver                policy, controller
``{ns}/robot/cmd/target``     :class:`MotionTarget` controller (only)      driver
``{ns}/robot/status``         :class:`MotionStatus` driver                 controller
``{ns}/estop``                :class:`EStop`       anyone (operator)       driver
``{ns}/heartbeat/{role}``     :class:`Heartbeat`   every node              driver (watchdog)
``{ns}/policy/predict``       query: :class:`PredictRequest` → reply :class:`PredictReply` (queryable: policy)
``{ns}/alive/{role}``         liveliness token (node health display; not the watchdog)
============================  ===================  ======================  ====================
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import json
import logging
import math
import re
import secrets
import struct
import threading
import time
from collections import Counter
from typing import Any, ClassVar, TypeVar

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.runtime.arm_state import ARM_STATE_LABELS

SCHEMA_VERSION = 1
MAGIC = b"MDP1"
DEFAULT_NAMESPACE = "metadp"

#: The most keyposes a :class:`PredictRequest` may ask the policy to sample (``samples``).
MAX_SAMPLES = 64

#: Frame names accepted in messages.
WORLD_FRAME = "world"
BASE_FRAME = "base"

M = TypeVar("M", bound="Message")

logger = logging.getLogger(__name__)

__all__ = [
    "BASE_FRAME",
    "DROP_REASONS",
    "MAX_ARRAYS",
    "MAX_ARRAY_BYTES",
    "MAX_ARRAY_DIM",
    "MAX_ARRAY_NDIM",
    "MAX_HEADER_BYTES",
    "MAX_HEADER_DEPTH",
    "MAX_SAMPLES",
    "SCHEMA_VERSION",
    "WORLD_FRAME",
    "CameraFrame",
    "CaptureTrigger",
    "EStop",
    "Heartbeat",
    "Keys",
    "Message",
    "MessageError",
    "MotionStatus",
    "MotionTarget",
    "PredictReply",
    "PredictRequest",
    "Receiver",
    "RobotStateMsg",
    "RoleKeys",
    "Sequencer",
    "decode",
    "encode",
]


class MessageError(ValueError):
    """A payload is malformed or fails validation.

    Attributes:
        reason: short counter key, one of :data:`DROP_REASONS` (``"decode"``, ``"limit"``, ``"schema"``,
            ``"kind"``, ``"field"``, ``"sender"``, ``"replay"``, ``"stale"``, ``"unexpected"``).
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclasses.dataclass(frozen=True)
class Keys:
    """The key expressions of one deployment namespace."""

    namespace: str = DEFAULT_NAMESPACE

    def __post_init__(self) -> None:
        ns = self.namespace
        if not ns or any(c in ns for c in "*$?#") or ns.startswith("/") or ns.endswith("/"):
            raise ValueError(f"namespace: expected a plain key prefix like 'metadp' or 'lab/ur3', got {ns!r}")

    def camera(self, name: str) -> str:
        """Frames of camera ``name``."""
        return f"{self.namespace}/camera/{name}/frame"

    @property
    def cameras(self) -> str:
        """Wildcard over all camera frames."""
        return f"{self.namespace}/camera/*/frame"

    @property
    def trigger(self) -> str:
        """Software trigger for cameras that capture on demand."""
        return f"{self.namespace}/camera/trigger"

    @property
    def robot_state(self) -> str:
        return f"{self.namespace}/robot/state"

    @property
    def target(self) -> str:
        return f"{self.namespace}/robot/cmd/target"

    @property
    def robot_cmd(self) -> str:
        """Wildcard over robot commands (the ACL lets only the controller put here)."""
        return f"{self.namespace}/robot/cmd/**"

    @property
    def status(self) -> str:
        return f"{self.namespace}/robot/status"

    @property
    def estop(self) -> str:
        return f"{self.namespace}/estop"

    def heartbeat(self, role: str) -> str:
        return f"{self.namespace}/heartbeat/{role}"

    @property
    def heartbeats(self) -> str:
        return f"{self.namespace}/heartbeat/*"

    @property
    def predict(self) -> str:
        return f"{self.namespace}/policy/predict"

    def alive(self, role: str) -> str:
        return f"{self.namespace}/alive/{role}"


# ---- field checks ----------------------------------------------------------------------------------------


def _array(name: str, value: Any, shape: tuple[int | None, ...], dtypes: tuple[type, ...]) -> NDArray[Any]:
    if not isinstance(value, np.ndarray):
        raise MessageError("field", f"{name}: expected a numpy array, got {type(value).__name__}")
    if value.dtype.type not in dtypes:
        want = "/".join(np.dtype(d).name for d in dtypes)
        raise MessageError("field", f"{name}: expected dtype {want}, got {value.dtype}")
    if value.ndim != len(shape) or any(
        s is not None and s != v for s, v in zip(shape, value.shape, strict=True)
    ):
        want_s = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise MessageError("field", f"{name}: expected shape {want_s}, got {value.shape}")
    if value.dtype.kind == "f" and not np.all(np.isfinite(value)):
        raise MessageError("field", f"{name}: contains NaN or inf")
    return value


def _finite(name: str, value: Any, *, lo: float = -math.inf, hi: float = math.inf) -> float:
    try:
        number = float(value) if not isinstance(value, bool) and isinstance(value, int | float) else math.nan
    except OverflowError:  # an int beyond float range
        number = math.nan
    if not math.isfinite(number):
        raise MessageError("field", f"{name}: expected a finite number, got {value!r:.80}")
    if not lo <= number <= hi:
        raise MessageError("field", f"{name}: expected a value in [{lo}, {hi}], got {value!r}")
    return number


INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1


def _int(name: str, value: Any, *, lo: int = INT64_MIN, hi: int = INT64_MAX) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise MessageError("field", f"{name}: expected an int in [{lo}, {hi}], got {value!r:.80}")
    return value


def _unit_quat(name: str, pose: NDArray[np.float64]) -> None:
    n = float(np.linalg.norm(pose[3:]))
    if abs(n - 1.0) > 1e-3:
        raise MessageError("field", f"{name}: quaternion norm must be 1, got {n:.6f}")


def _frame(name: str, value: Any, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise MessageError("field", f"{name}: expected frame {' or '.join(allowed)}, got {value!r}")


def _str(name: str, value: Any, *, max_len: int = 256) -> str:
    if not isinstance(value, str) or len(value) > max_len:
        raise MessageError(
            "field", f"{name}: expected a string of at most {max_len} characters, got {value!r:.80}"
        )
    return value


# ---- message types ---------------------------------------------------------------------------------------


@dataclasses.dataclass
class Message:
    """Envelope fields shared by every message (filled in by :class:`Sequencer` when sending).

    Attributes:
        seq: per-sender sequence number (strictly increasing).
        stamp: sender's ``time.time()`` at sending, seconds.
        sender: the sending node's name (e.g. ``"controller"``).
    """

    KIND: ClassVar[str] = ""
    seq: int = dataclasses.field(default=0, kw_only=True)
    stamp: float = dataclasses.field(default=0.0, kw_only=True)
    sender: str = dataclasses.field(default="", kw_only=True)

    def validate(self) -> None:
        """Raise :class:`MessageError` if a field is wrong (override: call super first)."""
        _int("seq", self.seq, lo=0)
        _finite("stamp", self.stamp, lo=0.0)
        _str("sender", self.sender, max_len=64)

    @property
    def age(self) -> float:
        """Seconds since the message was stamped (sender clock vs. this host's)."""
        return time.time() - self.stamp


@dataclasses.dataclass
class CameraFrame(Message):
    """One RGB-D frame with its calibration.

    Attributes:
        camera: camera name.
        rgb: ``(H, W, 3)`` uint8.
        depth: ``(H, W)`` uint16 sensor units or float32 metres.
        depth_scale: metres per depth unit (1.0 for float32).
        K: ``(3, 3)`` float64 intrinsics (OpenCV).
        T_world_cam: ``(4, 4)`` float64 camera-to-world pose (from the calibration file).
        t_capture: capture time, sender's ``time.time()`` seconds.
        frame: the frame ``T_world_cam`` is expressed in (``"world"``).
    """

    KIND: ClassVar[str] = "camera_frame"
    camera: str
    rgb: NDArray[np.uint8]
    depth: NDArray[Any]
    depth_scale: float
    K: NDArray[np.float64]
    T_world_cam: NDArray[np.float64]
    t_capture: float
    frame: str = WORLD_FRAME

    def validate(self) -> None:
        super().validate()
        _str("camera", self.camera, max_len=64)
        rgb = _array("rgb", self.rgb, (None, None, 3), (np.uint8,))
        depth = _array("depth", self.depth, (None, None), (np.uint16, np.float32))
        if depth.shape != rgb.shape[:2]:
            raise MessageError("field", f"depth: shape {depth.shape} does not match rgb {rgb.shape[:2]}")
        if depth.shape[0] == 0 or depth.shape[1] == 0:
            raise MessageError("field", "depth: empty image")
        _finite("depth_scale", self.depth_scale, lo=1e-9)
        if depth.dtype == np.float32 and self.depth_scale != 1.0:
            raise MessageError("field", f"depth_scale: float32 depth needs 1.0, got {self.depth_scale}")
        _array("K", self.K, (3, 3), (np.float64,))
        t = _array("T_world_cam", self.T_world_cam, (4, 4), (np.float64,))
        if not np.allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-5) or not np.allclose(
            t[3], [0, 0, 0, 1]
        ):
            raise MessageError("field", "T_world_cam: not a rigid transform")
        _finite("t_capture", self.t_capture, lo=0.0)
        _frame("frame", self.frame, (WORLD_FRAME,))


@dataclasses.dataclass
class RobotStateMsg(Message):
    """The robot's state as the driver last read it.

    Attributes:
        robot: robot model name.
        q: ``(dof,)`` float64 joints, rad.
        qd: ``(dof,)`` float64 joint velocities, rad/s.
        tcp_pose: ``(7,)`` float64 TCP pose in the base frame.
        gripper_open: last gripper command (True = open).
        gripper_width: metres.
        fault: protective or emergency stop active.
        mode: driver mode (``"estopped"`` while the e-stop latch is engaged, else ``arm_state``).
        frame: ``"base"``.
        arm_state: the driver's arm state (:data:`~metadp_deploy.runtime.arm_state.ARM_STATE_LABELS`:
            ``"idle"``, ``"moving"``, ``"holding"``, ``"fault:protective_stop"``, …); ``""`` from a sender
            that predates the field (schema-compatible addition).
        arm_cause: the cause of the last arm state transition (``""`` when not reported).
    """

    KIND: ClassVar[str] = "robot_state"
    robot: str
    q: NDArray[np.float64]
    qd: NDArray[np.float64]
    tcp_pose: NDArray[np.float64]
    gripper_open: bool
    gripper_width: float
    fault: bool
    mode: str
    frame: str = BASE_FRAME
    arm_state: str = ""
    arm_cause: str = ""

    def validate(self) -> None:
        super().validate()
        q = _array("q", self.q, (None,), (np.float64,))
        if not 1 <= q.shape[0] <= 12:
            raise MessageError("field", f"q: expected 1..12 joints, got {q.shape[0]}")
        _array("qd", self.qd, q.shape, (np.float64,))
        pose = _array("tcp_pose", self.tcp_pose, (7,), (np.float64,))
        _unit_quat("tcp_pose", pose)
        if not isinstance(self.gripper_open, bool) or not isinstance(self.fault, bool):
            raise MessageError("field", "gripper_open/fault: expected booleans")
        _finite("gripper_width", self.gripper_width, lo=0.0, hi=1.0)
        _str("mode", self.mode, max_len=32)
        _frame("frame", self.frame, (BASE_FRAME,))
        if self.arm_state != "" and self.arm_state not in ARM_STATE_LABELS:
            raise MessageError(
                "field", f"arm_state: expected one of {list(ARM_STATE_LABELS)}, got {self.arm_state!r:.40}"
            )
        _str("arm_cause", self.arm_cause, max_len=512)


@dataclasses.dataclass
class MotionTarget(Message):
    """A keypose target for the driver: move there in a straight line, then set the gripper.

    Attributes:
        target_id: id chosen by the controller, echoed in :class:`MotionStatus`.
        pose: ``(7,)`` float64 TCP pose in the base frame.
        gripper_open: gripper state to set once the arm has arrived.
        max_linear_velocity: requested speed cap, m/s (0: the driver's limit); above the limit → refused.
        max_angular_velocity: requested speed cap, rad/s (0: the driver's limit); above the limit → refused.
        frame: ``"base"``.
    """

    KIND: ClassVar[str] = "motion_target"
    target_id: int
    pose: NDArray[np.float64]
    gripper_open: bool
    max_linear_velocity: float = 0.0
    max_angular_velocity: float = 0.0
    frame: str = BASE_FRAME

    def validate(self) -> None:
        super().validate()
        _int("target_id", self.target_id)
        pose = _array("pose", self.pose, (7,), (np.float64,))
        _unit_quat("pose", pose)
        if not isinstance(self.gripper_open, bool):
            raise MessageError("field", "gripper_open: expected a boolean")
        _finite("max_linear_velocity", self.max_linear_velocity, lo=0.0)
        _finite("max_angular_velocity", self.max_angular_velocity, lo=0.0)
        _frame("frame", self.frame, (BASE_FRAME,))


#: States a :class:`MotionStatus` reports.
MOTION_STATES = ("accepted", "refused", "moving", "arrived", "holding", "fault", "estopped", "released")


@dataclasses.dataclass
class MotionStatus(Message):
    """What the driver did with a target.

    Attributes:
        target_id: the target's id (-1 for events not tied to a target, e.g. a watchdog hold).
        state: one of :data:`MOTION_STATES`.
        reason: why a target was refused or the arm holds ("" otherwise).
        plan_time: seconds spent planning and checking the motion.
        motion_time: seconds from the first setpoint to arrival.
        pose_error: ``(2,)`` final position error (m) and orientation error (rad) measured on the robot.
    """

    KIND: ClassVar[str] = "motion_status"
    target_id: int
    state: str
    reason: str = ""
    plan_time: float = 0.0
    motion_time: float = 0.0
    pose_error: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros(2))

    def validate(self) -> None:
        super().validate()
        _int("target_id", self.target_id)
        if self.state not in MOTION_STATES:
            raise MessageError("field", f"state: expected one of {list(MOTION_STATES)}, got {self.state!r}")
        _str("reason", self.reason, max_len=512)
        _finite("plan_time", self.plan_time, lo=0.0)
        _finite("motion_time", self.motion_time, lo=0.0)
        _array("pose_error", self.pose_error, (2,), (np.float64,))


@dataclasses.dataclass
class Heartbeat(Message):
    """A node is alive and making progress.

    Attributes:
        role: the node's role (``"camera"``, ``"policy"``, ``"controller"``, ``"driver"``).
    """

    KIND: ClassVar[str] = "heartbeat"
    role: str

    def validate(self) -> None:
        super().validate()
        _str("role", self.role, max_len=32)


@dataclasses.dataclass
class CaptureTrigger(Message):
    """Ask cameras in software-trigger mode for a frame now (the twin's cameras; real cameras stream)."""

    KIND: ClassVar[str] = "capture_trigger"


@dataclasses.dataclass
class EStop(Message):
    """Emergency stop: ``engage=True`` stops the arm at once and latches; ``engage=False`` releases it."""

    KIND: ClassVar[str] = "estop"
    engage: bool = True
    reason: str = ""

    def validate(self) -> None:
        super().validate()
        if not isinstance(self.engage, bool):
            raise MessageError("field", "engage: expected a boolean")
        _str("reason", self.reason, max_len=512)


@dataclasses.dataclass
class PredictRequest(Message):
    """The controller asks the policy for the next keypose.

    Attributes:
        meta_label: current meta-manipulation label.
        instruction: language instruction.
        steps: denoising steps (0: the checkpoint's default).
        seed: sampling seed (-1: none).
        samples: keyposes to sample, of which the policy returns the consensus (0: the policy node's
            default; see ``MetaDPPolicy.predict``); at most :data:`MAX_SAMPLES`.
        ee_pose: ``(7,)`` current TCP pose in the base frame.
        ee_open: current gripper openness (1 open, 0 closed).
        max_frame_age: frames older than this (s) are refused by the policy node.
    """

    KIND: ClassVar[str] = "predict_request"
    meta_label: str
    instruction: str
    ee_pose: NDArray[np.float64]
    ee_open: float
    steps: int = 0
    seed: int = -1
    max_frame_age: float = 1.0
    samples: int = 0

    def validate(self) -> None:
        super().validate()
        _str("meta_label", self.meta_label, max_len=64)
        _str("instruction", self.instruction, max_len=1024)
        pose = _array("ee_pose", self.ee_pose, (7,), (np.float64,))
        _unit_quat("ee_pose", pose)
        _finite("ee_open", self.ee_open, lo=0.0, hi=1.0)
        _int("steps", self.steps, lo=0, hi=1000)
        _int("seed", self.seed)
        _finite("max_frame_age", self.max_frame_age, lo=0.0)
        _int("samples", self.samples, lo=0, hi=MAX_SAMPLES)


@dataclasses.dataclass
class PredictReply(Message):
    """The policy's keypose with its timing.

    Attributes:
        pose: ``(7,)`` keypose in the base frame.
        gripper_open: gripper openness target.
        frame_age: age of the newest frame used when the request arrived, s.
        pointmap_time: seconds spent building point maps.
        policy_time: seconds spent in ``MetaDPPolicy.predict``.
        frame_seqs: ``(ncam,)`` int64 sequence numbers of the frames used.
    """

    KIND: ClassVar[str] = "predict_reply"
    pose: NDArray[np.float64]
    gripper_open: bool
    frame_age: float
    pointmap_time: float
    policy_time: float
    frame_seqs: NDArray[np.int64]

    def validate(self) -> None:
        super().validate()
        pose = _array("pose", self.pose, (7,), (np.float64,))
        _unit_quat("pose", pose)
        if not isinstance(self.gripper_open, bool):
            raise MessageError("field", "gripper_open: expected a boolean")
        _finite("frame_age", self.frame_age, lo=0.0)
        _finite("pointmap_time", self.pointmap_time, lo=0.0)
        _finite("policy_time", self.policy_time, lo=0.0)
        _array("frame_seqs", self.frame_seqs, (None,), (np.int64,))


KINDS: dict[str, type[Message]] = {
    cls.KIND: cls
    for cls in (
        CameraFrame,
        RobotStateMsg,
        MotionTarget,
        MotionStatus,
        Heartbeat,
        CaptureTrigger,
        EStop,
        PredictRequest,
        PredictReply,
    )
}


# ---- encoding --------------------------------------------------------------------------------------------

_DTYPES = {"uint8", "uint16", "int32", "int64", "float32", "float64"}


def encode(msg: Message) -> bytes:
    """Serialise ``msg`` (validated first; raises :class:`MessageError` for a bad field)."""
    msg.validate()
    header: dict[str, Any] = {"schema": SCHEMA_VERSION, "kind": msg.KIND}
    arrays: list[list[Any]] = []
    blobs: list[bytes] = []
    for f in dataclasses.fields(msg):
        v = getattr(msg, f.name)
        if isinstance(v, np.ndarray):
            a = np.ascontiguousarray(v)
            arrays.append([f.name, a.dtype.name, list(a.shape)])
            blobs.append(a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes())
        elif isinstance(v, np.generic):
            header[f.name] = v.item()
        else:
            header[f.name] = v
    header["arrays"] = arrays
    head = json.dumps(header, separators=(",", ":"), allow_nan=False).encode("utf-8")
    return b"".join([MAGIC, struct.pack("<I", len(head)), head, *blobs])


#: Largest JSON header accepted, bytes (checked before parsing; real headers are a few hundred bytes).
MAX_HEADER_BYTES = 64 * 1024
#: Deepest nesting of ``[``/``{`` accepted in the header (real headers nest 4 deep: object, arrays, entry,
#: shape); checked before parsing, so a deeply nested header cannot exhaust the parser's recursion.
MAX_HEADER_DEPTH = 8
#: Most arrays one message may carry.
MAX_ARRAYS = 16
#: Most dimensions of one array.
MAX_ARRAY_NDIM = 4
#: Largest extent of one array dimension.
MAX_ARRAY_DIM = 1 << 20
#: Largest array, bytes (a 4K RGB image is 25 MB).
MAX_ARRAY_BYTES = 1 << 28

#: Every reason a payload is dropped, as counted in :attr:`Receiver.dropped`.
DROP_REASONS: dict[str, str] = {
    "decode": "not our format: no magic, bad JSON, bad array layout, unknown or duplicate fields",
    "limit": "over a size cap: header bytes or nesting depth, number of arrays, array rank, extent or bytes",
    "schema": "another schema version",
    "kind": "another message kind",
    "field": "a field fails validation (type, shape, dtype, finiteness, range, frame)",
    "sender": "a sender the receiver does not accept",
    "auth": "no valid MAC of the role it claims (no tag, no role's key made it, or signed by another role)",
    "replay": "a sequence number not after the sender's last one",
    "stale": "stamped too long ago or in the future",
    "release": "an e-stop release from a role that neither engaged the latch nor is the operator (driver)",
    "unexpected": "decoding failed in a way the checks above do not name (a bug; logged)",
}

_JSON_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.DOTALL)
_NOT_BRACKETS = bytes(sorted(set(range(256)) - set(b"[]{}")))


def _header_depth(head: bytes) -> int:
    """Deepest ``[``/``{`` nesting in a JSON text, brackets inside strings not counted (linear time)."""
    if head.count(b"[") + head.count(b"{") <= MAX_HEADER_DEPTH:
        return 0
    brackets = _JSON_STRING.sub(b"", head).translate(None, _NOT_BRACKETS)
    depth = deepest = 0
    for c in brackets:
        depth = depth + 1 if c in b"[{" else depth - 1
        deepest = max(deepest, depth)
    return deepest


def _reject_constant(name: str) -> Any:
    raise MessageError("decode", f"header holds the non-JSON constant {name}")


def _array_layout(
    entry: Any, fields: set[str], seen: set[str]
) -> tuple[str, np.dtype[Any], tuple[int, ...], int]:
    """Check one ``[name, dtype, shape]`` descriptor with Python ints (no allocation yet).

    Returns:
        name, little-endian dtype, shape, size in bytes.
    """
    if not (isinstance(entry, list) and len(entry) == 3):
        raise MessageError("decode", f"bad array descriptor {entry!r:.80}")
    name, dtype, shape = entry
    if not isinstance(name, str) or name not in fields or name in seen:
        raise MessageError("decode", f"unexpected or repeated array {name!r:.80}")
    if not isinstance(dtype, str) or dtype not in _DTYPES:
        raise MessageError("decode", f"array {name!r}: unexpected dtype {dtype!r:.80}")
    if not isinstance(shape, list) or any(type(s) is not int for s in shape):
        raise MessageError("decode", f"array {name!r}: shape must be a list of ints, got {shape!r:.80}")
    if len(shape) > MAX_ARRAY_NDIM:
        raise MessageError("limit", f"array {name!r}: {len(shape)} dimensions, at most {MAX_ARRAY_NDIM}")
    if any(not 0 <= s <= MAX_ARRAY_DIM for s in shape):
        raise MessageError(
            "limit", f"array {name!r}: shape {shape!r:.80} outside 0..{MAX_ARRAY_DIM} per dimension"
        )
    dt = np.dtype(dtype).newbyteorder("<")
    size = math.prod(shape) * dt.itemsize
    if size > MAX_ARRAY_BYTES:
        raise MessageError("limit", f"array {name!r}: {size} bytes, at most {MAX_ARRAY_BYTES}")
    return name, dt, tuple(shape), size


def decode(payload: bytes | bytearray | memoryview, expect: type[M]) -> M:
    """Parse and validate a payload of message type ``expect``.

    Every size is checked with Python ints before anything is allocated or parsed: the header's length
    (:data:`MAX_HEADER_BYTES`) and nesting depth (:data:`MAX_HEADER_DEPTH`), then each array's rank,
    extents and bytes (:data:`MAX_ARRAY_NDIM`, :data:`MAX_ARRAY_DIM`, :data:`MAX_ARRAY_BYTES`) against the
    bytes present.

    Raises:
        MessageError: the only exception this raises, whatever the payload; its ``reason`` is one of
            :data:`DROP_REASONS` (``"decode"``, ``"limit"``, ``"schema"``, ``"kind"``, ``"field"``, and
            ``"unexpected"`` for a failure no check names, logged as a bug).
    """
    try:
        return _decode(payload, expect)
    except MessageError:
        raise
    except Exception as exc:  # the drop contract: nothing else escapes to a subscriber callback
        logger.error("decode of a %s payload failed unexpectedly", expect.KIND, exc_info=True)
        raise MessageError("unexpected", f"{type(exc).__name__}: {exc!s:.200}") from None


def _decode(payload: bytes | bytearray | memoryview, expect: type[M]) -> M:
    buf = memoryview(payload).cast("B")
    if len(buf) < 8 or bytes(buf[:4]) != MAGIC:
        raise MessageError("decode", "payload does not start with the MDP1 magic")
    (n,) = struct.unpack("<I", buf[4:8])
    if n > MAX_HEADER_BYTES:
        raise MessageError("limit", f"header length {n} over the {MAX_HEADER_BYTES}-byte limit")
    if 8 + n > len(buf):
        raise MessageError("decode", f"header length {n} exceeds the payload ({len(buf)} bytes)")
    head = bytes(buf[8 : 8 + n])
    depth = _header_depth(head)
    if depth > MAX_HEADER_DEPTH:
        raise MessageError("limit", f"header nests {depth} deep, at most {MAX_HEADER_DEPTH}")
    try:
        header = json.loads(head.decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError) as exc:  # JSONDecodeError, and ints over Python's digit limit
        if isinstance(exc, MessageError):
            raise
        raise MessageError("decode", f"header is not valid JSON: {exc!s:.200}") from None
    if not isinstance(header, dict):
        raise MessageError("decode", "header is not a JSON object")
    schema = header.get("schema")
    if type(schema) is not int or schema != SCHEMA_VERSION:
        raise MessageError("schema", f"schema version {schema!r:.40}, expected {SCHEMA_VERSION}")
    if header.get("kind") != expect.KIND:
        raise MessageError("kind", f"message kind {header.get('kind')!r:.40}, expected {expect.KIND!r}")
    fields = {f.name for f in dataclasses.fields(expect)}
    kwargs: dict[str, Any] = {}
    offset = 8 + n
    arrays = header.pop("arrays", [])
    if not isinstance(arrays, list):
        raise MessageError("decode", "header 'arrays' is not a list")
    if len(arrays) > MAX_ARRAYS:
        raise MessageError("limit", f"{len(arrays)} arrays, at most {MAX_ARRAYS}")
    for entry in arrays:
        name, dt, shape, size = _array_layout(entry, fields, set(kwargs))
        if name in header:
            raise MessageError("decode", f"field {name!r} is both a scalar and an array")
        if size > len(buf) - offset:
            raise MessageError("decode", f"array {name!r} runs past the end of the payload")
        arr = np.frombuffer(buf[offset : offset + size], dtype=dt).reshape(shape).astype(dt.newbyteorder("="))
        kwargs[name] = arr
        offset += size
    if offset != len(buf):
        raise MessageError("decode", f"{len(buf) - offset} trailing bytes after the arrays")
    for key in ("schema", "kind"):
        header.pop(key)
    unknown = set(header) - fields
    if unknown:
        raise MessageError("decode", f"unknown field(s) {sorted(unknown)!r:.200} for {expect.KIND}")
    kwargs.update(header)
    try:
        msg = expect(**kwargs)
    except TypeError as exc:
        raise MessageError("field", f"{expect.KIND}: {exc}") from None
    with np.errstate(all="ignore"):  # huge finite values overflow to inf in the checks, which refuse them
        msg.validate()
    return msg


# ---- sending and receiving -------------------------------------------------------------------------------


#: Marks the MAC trailer of a signed payload: ``encoded message | b"MAC1" | 32-byte HMAC-SHA256``.
MAC_MAGIC = b"MAC1"
MAC_BYTES = 32


class RoleKeys:
    """One secret key per role: a sender proves its role with an HMAC-SHA256 over the encoded message.

    Identity comes from the key, not from the message: a receiver finds the role whose key made the tag and
    requires the message's ``sender`` to be that role (:meth:`Receiver.check`). The embedded run draws fresh
    keys per run (:meth:`generate`); the keys never leave the process.

    Args:
        keys: role → key (at least 16 bytes).
    """

    def __init__(self, keys: dict[str, bytes]) -> None:
        for role, key in keys.items():
            if not role or len(key) < 16:
                raise ValueError(f"keys: role {role!r} needs a key of at least 16 bytes")
        self._keys = dict(keys)

    @staticmethod
    def generate(roles: tuple[str, ...] | list[str]) -> RoleKeys:
        """Fresh random 32-byte keys for ``roles``."""
        return RoleKeys({r: secrets.token_bytes(32) for r in roles})

    @property
    def roles(self) -> tuple[str, ...]:
        return tuple(self._keys)

    def only(self, role: str) -> RoleKeys:
        """The key of ``role`` alone (what a node that sends as ``role`` holds to sign)."""
        return RoleKeys({role: self._keys[role]})

    def sign(self, role: str, body: bytes) -> bytes:
        """``body`` with its MAC trailer made with ``role``'s key."""
        key = self._keys.get(role)
        if key is None:
            raise KeyError(f"no key for role {role!r}")
        return body + MAC_MAGIC + hmac.new(key, body, hashlib.sha256).digest()

    def verify(
        self, payload: bytes | bytearray | memoryview, prefer: frozenset[str] | None = None
    ) -> tuple[str, bytes]:
        """``(role, body)`` of a signed payload: the role whose key made the tag (the ``prefer`` roles are
        tried first). Raises :class:`MessageError` ``"auth"``."""
        buf = bytes(payload)
        if len(buf) < MAC_BYTES + len(MAC_MAGIC) or buf[-MAC_BYTES - 4 : -MAC_BYTES] != MAC_MAGIC:
            raise MessageError("auth", "no MAC: the payload is not signed")
        body, tag = buf[: -MAC_BYTES - 4], buf[-MAC_BYTES:]
        order = sorted(self._keys.items(), key=lambda kv: prefer is not None and kv[0] not in prefer)
        for role, key in order:
            if hmac.compare_digest(hmac.new(key, body, hashlib.sha256).digest(), tag):
                return role, body
        raise MessageError("auth", "bad MAC: no role's key made this tag")


class Sequencer:
    """Stamps outgoing messages of one sender with ``seq`` (from 1, increasing) and ``stamp``; thread-safe.

    With ``auth`` every encoded message carries the MAC of the sender's key (:class:`RoleKeys`).
    """

    def __init__(self, sender: str, *, auth: RoleKeys | None = None) -> None:
        self.sender = sender
        self._seq = 0
        self._lock = threading.Lock()
        self._auth = auth
        if auth is not None and sender not in auth.roles:
            raise ValueError(f"auth: no key for sender {sender!r}")

    def stamp(self, msg: M) -> M:
        """Fill ``msg``'s envelope in place and return it."""
        with self._lock:
            self._seq += 1
            msg.seq = self._seq
        msg.stamp = time.time()
        msg.sender = self.sender
        return msg

    def encode(self, msg: Message) -> bytes:
        """Stamp and serialise (and sign, with ``auth``)."""
        body = encode(self.stamp(msg))
        return body if self._auth is None else self._auth.sign(self.sender, body)


class Receiver:
    """Validating receiver for one message type: decode, check sender/replay/age, count what is dropped.

    Args:
        kind: the message class expected.
        allowed_senders: accepted ``sender`` names (None: any).
        max_age: messages stamped longer ago than this (s) are dropped as stale (None: no age check).
        max_future: tolerated clock skew into the future, s.
        auth: the senders' keys: a message is accepted only with a valid MAC of an accepted role, and only
            when its ``sender`` is that role (so the sender, the sequence numbers and the restarted-sender
            rule are all proven, not declared). None: no MAC (identity from the transport, e.g. a router's
            per-user ACL).

    Thread-safe: Zenoh callbacks may call :meth:`accept` from several threads.
    """

    def __init__(
        self,
        kind: type[M],
        *,
        allowed_senders: set[str] | frozenset[str] | None = None,
        max_age: float | None = None,
        max_future: float = 0.05,
        auth: RoleKeys | None = None,
    ) -> None:
        self.kind = kind
        self.auth = auth
        self.allowed_senders = None if allowed_senders is None else frozenset(allowed_senders)
        self.max_age = max_age
        self.max_future = max_future
        self.dropped: Counter[str] = Counter()
        self.accepted = 0
        self._last_seq: dict[str, int] = {}
        self._last_stamp: dict[str, float] = {}
        self._lock = threading.Lock()

    def check(self, payload: bytes | bytearray | memoryview) -> Any:
        """Decode and validate; raise :class:`MessageError` (and count it) on any failure."""
        try:
            role = None
            if self.auth is not None:
                role, payload = self.auth.verify(payload, self.allowed_senders)
            msg = decode(payload, self.kind)
            if role is not None and msg.sender != role:
                raise MessageError("auth", f"sender {msg.sender!r} signed with the key of {role!r}")
            if self.allowed_senders is not None and msg.sender not in self.allowed_senders:
                raise MessageError("sender", f"unexpected sender {msg.sender!r} for {self.kind.KIND}")
            now = time.time()
            if msg.stamp > now + self.max_future:
                raise MessageError("stale", f"stamp is {msg.stamp - now:.3f} s in the future")
            if self.max_age is not None and now - msg.stamp > self.max_age:
                raise MessageError("stale", f"message is {now - msg.stamp:.3f} s old (max {self.max_age} s)")
            with self._lock:
                last = self._last_seq.get(msg.sender)
                # A restarted sender starts at seq 1 again; accept that only with a newer stamp.
                restarted = msg.seq == 1 and msg.stamp > self._last_stamp.get(msg.sender, 0.0)
                if last is not None and msg.seq <= last and not restarted:
                    raise MessageError("replay", f"seq {msg.seq} from {msg.sender!r} is not after {last}")
                self._last_seq[msg.sender] = msg.seq
                self._last_stamp[msg.sender] = msg.stamp
                self.accepted += 1
            return msg
        except MessageError as exc:
            with self._lock:
                self.dropped[exc.reason] += 1
            raise

    def count_drop(self, reason: str) -> None:
        """Count a message the node refused after it passed the checks here (e.g. ``"release"``)."""
        with self._lock:
            self.accepted -= 1
            self.dropped[reason] += 1

    def accept(self, payload: bytes | bytearray | memoryview) -> Any:
        """Like :meth:`check` but returns None (counted in :attr:`dropped`) instead of raising."""
        try:
            return self.check(payload)
        except MessageError:
            return None

    @property
    def total_dropped(self) -> int:
        with self._lock:
            return sum(self.dropped.values())
