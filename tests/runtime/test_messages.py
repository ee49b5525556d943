"""Message schemas: round trips; malformed, replayed, stale or foreign messages are dropped and counted."""

from __future__ import annotations

import dataclasses
import json
import struct
import time

import numpy as np
import pytest

from metadp_deploy.runtime.messages import (
    SCHEMA_VERSION,
    CameraFrame,
    EStop,
    Heartbeat,
    Keys,
    Message,
    MessageError,
    MotionStatus,
    MotionTarget,
    PredictReply,
    PredictRequest,
    Receiver,
    RobotStateMsg,
    Sequencer,
    decode,
    encode,
)

POSE = np.array([0.3, 0.0, 0.2, 0.0, 0.0, 0.0, 1.0])


def _frame() -> CameraFrame:
    rng = np.random.default_rng(0)
    return CameraFrame(
        camera="front",
        rgb=rng.integers(0, 255, (4, 5, 3), dtype=np.uint8),
        depth=rng.integers(0, 2000, (4, 5), dtype=np.uint16),
        depth_scale=0.001,
        K=np.array([[100.0, 0, 2.5], [0, 100.0, 2.0], [0, 0, 1]]),
        T_world_cam=np.eye(4),
        t_capture=time.time(),
    )


SAMPLES = [
    _frame(),
    RobotStateMsg(
        robot="ur3",
        q=np.zeros(6),
        qd=np.zeros(6),
        tcp_pose=POSE,
        gripper_open=True,
        gripper_width=0.08,
        fault=False,
        mode="idle",
    ),
    MotionTarget(target_id=7, pose=POSE, gripper_open=False),
    MotionStatus(
        target_id=7, state="arrived", plan_time=0.01, motion_time=1.2, pose_error=np.array([1e-4, 1e-3])
    ),
    Heartbeat(role="policy"),
    EStop(engage=True, reason="operator"),
    PredictRequest(
        meta_label="grasp", instruction="insert the peg", ee_pose=POSE, ee_open=1.0, steps=10, seed=3
    ),
    PredictRequest(meta_label="grasp", instruction="insert", ee_pose=POSE, ee_open=1.0, samples=5),
    PredictReply(
        pose=POSE,
        gripper_open=True,
        frame_age=0.01,
        pointmap_time=0.002,
        policy_time=0.3,
        frame_seqs=np.array([4], dtype=np.int64),
    ),
]


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(msg: Message) -> None:
    seq = Sequencer("controller")
    payload = seq.encode(msg)
    back = decode(payload, type(msg))
    assert back.seq == 1
    assert back.sender == "controller"
    for f in dataclasses.fields(msg):
        a, b = getattr(msg, f.name), getattr(back, f.name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)
        else:
            assert a == b


def _target(**kw: object) -> MotionTarget:
    base: dict[str, object] = {"target_id": 1, "pose": POSE.copy(), "gripper_open": True}
    base.update(kw)
    return MotionTarget(**base)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("msg", "match"),
    [
        (_target(pose=np.array([np.nan, 0, 0, 0, 0, 0, 1.0])), "NaN"),
        (_target(pose=np.zeros(6)), "shape"),
        (_target(pose=POSE.astype(np.float32)), "dtype"),
        (_target(pose=np.array([0, 0, 0, 0, 0, 0, 2.0])), "quaternion"),
        (_target(frame="camera"), "frame"),
        (_target(max_linear_velocity=float("inf")), "finite"),
        (_target(gripper_open=1), "boolean"),
        (
            PredictRequest(meta_label="grasp", instruction="i", ee_pose=POSE, ee_open=1.0, samples=65),
            "samples",
        ),
        (
            PredictRequest(meta_label="grasp", instruction="i", ee_pose=POSE, ee_open=1.0, samples=-1),
            "samples",
        ),
    ],
)
def test_invalid_fields_are_refused_at_encode(msg: MotionTarget, match: str) -> None:
    with pytest.raises(MessageError, match=match) as err:
        Sequencer("controller").encode(msg)
    assert err.value.reason == "field"


def _raw(header: dict[str, object], blobs: bytes = b"") -> bytes:
    head = json.dumps(header).encode()
    return b"MDP1" + struct.pack("<I", len(head)) + head + blobs


def _good_header() -> dict[str, object]:
    return {
        "schema": SCHEMA_VERSION,
        "kind": "motion_target",
        "seq": 1,
        "stamp": time.time(),
        "sender": "controller",
        "target_id": 1,
        "gripper_open": True,
        "max_linear_velocity": 0.0,
        "max_angular_velocity": 0.0,
        "frame": "base",
        "arrays": [["pose", "float64", [7]]],
    }


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"garbage", "decode"),
        (b"MDP1" + struct.pack("<I", 1000) + b"{}", "decode"),
        (_raw({**_good_header(), "schema": 99}, POSE.tobytes()), "schema"),
        (_raw({**_good_header(), "kind": "heartbeat"}, POSE.tobytes()), "kind"),
        (_raw(_good_header(), POSE.tobytes()[:-8]), "decode"),
        (_raw(_good_header(), POSE.tobytes() + b"x"), "decode"),
        (_raw({**_good_header(), "evil": 1}, POSE.tobytes()), "decode"),
        (_raw(_good_header(), np.array([0, 0, 0, 0, 0, 0, np.inf]).tobytes()), "field"),
        (_raw({**_good_header(), "arrays": [["pose", "object", [7]]]}, POSE.tobytes()), "decode"),
    ],
)
def test_malformed_payload_is_dropped_and_counted(payload: bytes, reason: str) -> None:
    rx = Receiver(MotionTarget)
    assert rx.accept(payload) is None
    assert rx.dropped[reason] == 1
    assert rx.accepted == 0


def test_replayed_message_is_dropped() -> None:
    seq = Sequencer("controller")
    rx = Receiver(MotionTarget, allowed_senders={"controller"})
    first = seq.encode(_target())
    second = seq.encode(_target(target_id=2))
    assert rx.accept(first) is not None
    assert rx.accept(second) is not None
    assert rx.accept(first) is None  # replay of an old message
    assert rx.accept(second) is None  # duplicate
    assert rx.dropped["replay"] == 2
    assert rx.accepted == 2


def test_restarted_sender_is_accepted_again() -> None:
    rx = Receiver(Heartbeat)
    old = Sequencer("policy")
    for _ in range(3):
        assert rx.accept(old.encode(Heartbeat(role="policy"))) is not None
    time.sleep(0.001)
    new = Sequencer("policy")  # a restarted node counts from 1 again, with a newer stamp
    assert rx.accept(new.encode(Heartbeat(role="policy"))) is not None


def test_stale_and_future_messages_are_dropped() -> None:
    rx = Receiver(MotionTarget, max_age=0.2)
    seq = Sequencer("controller")
    msg = seq.stamp(_target())
    msg.stamp -= 1.0
    assert rx.accept(encode(msg)) is None
    msg2 = seq.stamp(_target())
    msg2.stamp += 10.0
    assert rx.accept(encode(msg2)) is None
    assert rx.dropped["stale"] == 2


def test_unexpected_sender_is_dropped() -> None:
    rx = Receiver(MotionTarget, allowed_senders={"controller"})
    assert rx.accept(Sequencer("policy").encode(_target())) is None
    assert rx.dropped["sender"] == 1


def test_frame_checks() -> None:
    f = _frame()
    f.depth = np.zeros((3, 5), np.uint16)
    with pytest.raises(MessageError, match="does not match"):
        Sequencer("camera").encode(f)
    g = _frame()
    g.T_world_cam = np.ones((4, 4))
    with pytest.raises(MessageError, match="rigid"):
        Sequencer("camera").encode(g)


def test_keys() -> None:
    k = Keys("lab/ur3")
    assert k.target == "lab/ur3/robot/cmd/target"
    assert k.camera("front") == "lab/ur3/camera/front/frame"
    with pytest.raises(ValueError, match="namespace"):
        Keys("bad/*")
