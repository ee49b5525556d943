"""Driver and controller nodes over real Zenoh on loopback (scouting off), with the twin UR3.

The policy's heartbeat comes from a separate process (a real Zenoh node) that the tests kill or freeze.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator

import numpy as np
import pytest

from metadp_deploy.runtime.driver import DriverConfig, DriverCore
from metadp_deploy.runtime.embedded import kinematics_for_robot
from metadp_deploy.runtime.messages import Keys, MotionTarget, Sequencer
from metadp_deploy.runtime.nodes import ControllerNode, DriverNode
from metadp_deploy.runtime.safety import SafetyConfig
from metadp_deploy.runtime.session import SessionConfig, free_port, open_session

pytestmark = pytest.mark.sim

WATCHDOG = 0.3

POLICY_SCRIPT = textwrap.dedent(
    """
    import sys, time
    from metadp_deploy.runtime.nodes import Node
    from metadp_deploy.runtime.session import SessionConfig, open_session
    port, peers = int(sys.argv[1]), tuple(int(p) for p in sys.argv[2:])
    node = Node("policy", open_session(SessionConfig.mesh(port, peers)), heartbeat_period=0.05)
    print("ready", flush=True)
    while True:
        time.sleep(1)
    """
)


class Rig:
    def __init__(self) -> None:
        from metadp_deploy.sim.robots import SimUR3

        self.robot = SimUR3(realtime=True)
        self.robot.connect()
        self.robot.wait_state()
        cfg = DriverConfig(
            safety=SafetyConfig(watchdog_timeout=WATCHDOG, watched_roles=("controller", "policy"))
        )
        self.core = DriverCore(self.robot, kinematics_for_robot(self.robot), cfg)
        self.ports = [free_port() for _ in range(3)]
        self.keys = Keys()
        self.driver = DriverNode(open_session(SessionConfig.mesh(self.ports[0])), self.core, keys=self.keys)
        self.controller = ControllerNode(
            open_session(SessionConfig.mesh(self.ports[1], (self.ports[0],))),
            keys=self.keys,
            heartbeat_period=0.05,
        )
        self.policy = subprocess.Popen(
            [sys.executable, "-c", POLICY_SCRIPT, str(self.ports[2]), str(self.ports[0]), str(self.ports[1])],
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self.policy.stdout is not None
        assert self.policy.stdout.readline().strip() == "ready"
        deadline = time.monotonic() + 10
        while self.core.watchdog.expired() and time.monotonic() < deadline:
            time.sleep(0.02)
        assert self.core.watchdog.expired() is None, self.core.watchdog.expired()

    def goal(self, offset: tuple[float, float, float]) -> np.ndarray:
        pose = self.controller.wait_state().tcp_pose.copy()
        pose[:3] += offset
        return pose

    def close(self) -> None:
        if self.policy.poll() is None:
            os.kill(self.policy.pid, signal.SIGCONT)
            self.policy.kill()
        self.policy.wait(10)
        self.controller.close()
        self.driver.close()
        self.robot.disconnect()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    try:
        yield r
    finally:
        r.close()


def test_target_over_zenoh_is_executed(rig: Rig) -> None:
    goal = rig.goal((0.03, 0.0, 0.03))
    tid = rig.controller.send_target(goal, gripper_open=False)
    st = rig.controller.wait_status(tid, {"arrived"}, timeout=10)
    assert st.state == "arrived"
    assert st.pose_error[0] < 1e-3
    assert rig.controller.wait_state(newer_than=time.time()).gripper_open is False


@pytest.mark.parametrize("how", ["kill", "freeze"])
def test_policy_killed_or_frozen_mid_motion_holds_the_arm(rig: Rig, how: str) -> None:
    goal = rig.goal((0.0, 0.18, 0.0))
    tid = rig.controller.send_target(goal, gripper_open=True)
    rig.controller.wait_status(tid, {"moving"} | {"accepted"}, timeout=5)
    time.sleep(0.15)
    t_fail = time.monotonic()
    os.kill(rig.policy.pid, signal.SIGKILL if how == "kill" else signal.SIGSTOP)
    st = rig.controller.wait_status(tid, {"holding"}, timeout=5)
    t_hold = time.monotonic() - t_fail
    assert st.state == "holding"
    assert "policy" in st.reason
    assert t_hold < WATCHDOG + 0.25, f"held only after {t_hold:.2f} s"
    assert rig.core.wait_idle(3.0)
    time.sleep(0.2)
    pos = rig.robot.read_state().tcp_pose[:3]
    assert np.linalg.norm(pos - goal[:3]) > 0.02, "the motion went on to the goal"
    # Nothing else is executed: a new target is refused while the policy is silent.
    q_before = rig.robot.read_state().q.copy()
    tid2 = rig.controller.send_target(rig.goal((0.01, 0, 0)), gripper_open=True)
    st2 = rig.controller.wait_status(tid2, {"accepted"}, timeout=5)
    assert st2.state == "refused" and "watchdog" in st2.reason
    time.sleep(0.2)
    np.testing.assert_allclose(rig.robot.read_state().q, q_before, atol=2e-4)


def test_malformed_and_replayed_targets_are_dropped(rig: Rig) -> None:
    z = rig.controller.session
    q_before = rig.robot.read_state().q.copy()
    z.put(rig.keys.target, b"not a message")
    seq = Sequencer("controller")
    bad = seq.stamp(MotionTarget(target_id=50, pose=rig.goal((0.02, 0, 0)), gripper_open=True))
    bad.pose[0] = np.nan
    from metadp_deploy.runtime.messages import encode

    with pytest.raises(ValueError, match="NaN"):
        encode(bad)
    # Hand-crafted NaN payload (bypassing the sender-side check): dropped by the driver.
    good = seq.stamp(MotionTarget(target_id=51, pose=rig.goal((0.02, 0, 0)), gripper_open=True))
    raw = bytearray(encode(good))
    raw[-8 * 7 : -8 * 6] = np.array([np.nan]).tobytes()
    z.put(rig.keys.target, bytes(raw))
    time.sleep(0.2)
    np.testing.assert_allclose(rig.robot.read_state().q, q_before, atol=2e-4)
    # A real target from the controller and, right behind it, the same payload again (a replay, still fresh).
    payload = rig.controller.seq.encode(
        MotionTarget(target_id=60, pose=rig.goal((0.02, 0, 0)), gripper_open=True)
    )
    z.put(rig.keys.target, payload)
    z.put(rig.keys.target, payload)
    rig.controller.wait_status(60, {"arrived"}, timeout=10)
    q_after = rig.robot.read_state().q.copy()
    deadline = time.monotonic() + 2
    while rig.driver.targets.dropped["replay"] == 0 and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.2)
    assert rig.driver.targets.dropped["decode"] == 1
    assert rig.driver.targets.dropped["field"] == 1
    assert rig.driver.targets.dropped["replay"] == 1
    # The same payload much later: stale (and a replay); dropped too.
    time.sleep(rig.core.config.safety.max_target_age)
    z.put(rig.keys.target, payload)
    time.sleep(0.3)
    assert rig.driver.targets.dropped["stale"] + rig.driver.targets.dropped["replay"] == 2
    assert rig.core.stats.accepted == 1
    np.testing.assert_allclose(rig.robot.read_state().q, q_after, atol=2e-4)
    assert np.linalg.norm(q_before - q_after) > 1e-3


def test_estop_over_zenoh_stops_at_once(rig: Rig) -> None:
    goal = rig.goal((0.0, -0.18, 0.0))
    tid = rig.controller.send_target(goal, gripper_open=True)
    rig.controller.wait_status(tid, {"moving"}, timeout=5)
    time.sleep(0.15)
    t0 = time.monotonic()
    rig.controller.estop(True, "test")
    st = rig.controller.wait_status(tid, {"estopped"}, timeout=5)
    assert st.state == "estopped"
    assert time.monotonic() - t0 < 0.2
    time.sleep(0.3)
    assert np.linalg.norm(rig.robot.read_state().tcp_pose[:3] - goal[:3]) > 0.02
    tid2 = rig.controller.send_target(rig.goal((0.01, 0, 0)), gripper_open=True)
    assert rig.controller.wait_status(tid2, {"accepted"}, timeout=5).state == "refused"
