"""Malformed payloads published over real Zenoh on loopback are counted drops at the subscriber.

Another peer (no credentials, as in issue 15's probe) publishes payloads that used to raise
ValueError/OverflowError/RecursionError inside the controller node's subscriber callbacks, where Zenoh logged
them as ``zenoh.handlers: callback error`` tracebacks and nothing counted them.
"""

from __future__ import annotations

import json
import logging
import struct
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
import zenoh

from metadp_deploy.runtime.messages import SCHEMA_VERSION, Keys, MotionStatus, Sequencer
from metadp_deploy.runtime.nodes import ControllerNode
from metadp_deploy.runtime.session import SessionConfig, free_port, open_session


def _status(**over: Any) -> bytes:
    header: dict[str, Any] = {
        "schema": SCHEMA_VERSION,
        "kind": "motion_status",
        "seq": 1,
        "stamp": time.time(),
        "sender": "driver",
        "target_id": 3,
        "state": "arrived",
        "reason": "",
        "plan_time": 0.0,
        "motion_time": 0.0,
        "arrays": [["pose_error", "float64", [2]]],
    }
    header.update(over)
    head = json.dumps(header).encode()
    return b"MDP1" + struct.pack("<I", len(head)) + head + np.zeros(2).tobytes()


def _framed(head: bytes) -> bytes:
    return b"MDP1" + struct.pack("<I", len(head)) + head


MALFORMED: list[tuple[bytes, str]] = [
    (_status(arrays=[["pose_error", "float64", [2**32, 2**32]]]), "limit"),
    (_status(arrays=[["pose_error", "float64", [1e30]]]), "decode"),
    (_status(arrays=[["pose_error", "float64", [-2]]]), "limit"),
    (_status(arrays=[["pose_error", "float64", [True, 2]]]), "decode"),
    (_framed(b"[" * 100001), "limit"),
    (_framed(b"[" * 5000 + b"]" * 5000), "limit"),
    (_framed(b'{"schema": 1, "seq": 1' + b"0" * 5000 + b"}"), "decode"),
    (_status(stamp=10**400), "field"),
    (_status(target_id=[1]), "field"),
]


def wait_for(cond: Callable[[], bool], timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


@pytest.fixture
def pair() -> Iterator[tuple[ControllerNode, Any]]:
    ports = [free_port(), free_port()]
    node = ControllerNode(open_session(SessionConfig.mesh(ports[0])), keys=Keys())
    intruder = open_session(SessionConfig.mesh(ports[1], (ports[0],)))
    try:
        yield node, intruder
    finally:
        intruder.close()
        node.close()


def test_malformed_payloads_over_zenoh_are_counted_not_tracebacks(
    pair: tuple[ControllerNode, Any], caplog: pytest.LogCaptureFixture
) -> None:
    node, intruder = pair
    keys = node.keys
    driver = Sequencer("driver")  # the intruder can claim any sender; only the bytes matter here
    # a valid status first, until the route is up
    assert wait_for(
        lambda: (
            intruder.put(keys.status, driver.encode(MotionStatus(target_id=1, state="accepted")))
            or node.statuses.accepted > 0
        ),
        timeout=15,
    ), "no route between the two peers"
    accepted_before = node.statuses.accepted
    dropped_before = node.statuses.total_dropped
    caplog.clear()
    with caplog.at_level(logging.DEBUG):
        # BLOCK: a put under the default congestion control (DROP) may be dropped in transit on a loaded
        # host (the 100 kB payloads), and then it is never received, so never counted (CI saw 6 of 9)
        block = zenoh.CongestionControl.BLOCK
        for payload, _ in MALFORMED:
            intruder.put(keys.status, payload, congestion_control=block)
            intruder.put(keys.robot_state, payload, congestion_control=block)
        # a valid status behind them (same publisher, same key: delivered in order) marks the end
        intruder.put(
            keys.status, driver.encode(MotionStatus(target_id=2, state="arrived")), congestion_control=block
        )
        assert wait_for(lambda: node.statuses.accepted > accepted_before)
        assert wait_for(lambda: node.states.total_dropped >= len(MALFORMED))
    assert node.statuses.total_dropped - dropped_before == len(MALFORMED)
    want: dict[str, int] = {}
    for _, reason in MALFORMED:
        want[reason] = want.get(reason, 0) + 1
    for reason, n in want.items():
        assert node.statuses.dropped[reason] == n, (reason, dict(node.statuses.dropped))
    # robot_state receives the same bytes: dropped as another kind (or as over a cap before the kind is read)
    assert node.states.total_dropped == len(MALFORMED)
    assert node.states.accepted == 0
    tracebacks = [r for r in caplog.records if r.name.startswith("zenoh") or r.exc_info is not None]
    assert tracebacks == [], [r.getMessage() for r in tracebacks]
