"""Identity from the transport, not from the message (issue 15 items 1, 2 and 5), through the real path.

- The attack replayed: a process on this host finds the run's listening ports (as with ``ss -ltnp``), joins
  as a Zenoh peer and publishes a ``MotionTarget`` claiming ``sender="controller"``, ``seq == 1``, a newer
  stamp (the old "restarted sender" rule), TCP + 3 cm. The emulator's arm must not move.
- Inside an authenticated session (a legitimate node's session): a target signed by another role, an unsigned
  target, a forged heartbeat, a forged e-stop release: all refused and counted, the arm holds.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import psutil
import pytest

from metadp_deploy.runtime.deployment import DeploymentConfig, NodeDevices, build_nodes
from metadp_deploy.runtime.embedded import TwinRunConfig, started_twin
from metadp_deploy.runtime.messages import (
    EStop,
    Heartbeat,
    MotionTarget,
    RoleKeys,
    Sequencer,
    encode,
)
from metadp_deploy.runtime.session import SessionConfig, open_session


def _forged_target(tcp: np.ndarray, *, sender: str = "controller", seq: int = 1) -> MotionTarget:
    goal = np.asarray(tcp, dtype=np.float64).copy()
    goal[2] += 0.03
    msg = MotionTarget(target_id=1, pose=goal, gripper_open=True)
    msg.seq, msg.stamp, msg.sender = seq, time.time() + 0.01, sender
    return msg


def _listening_ports(exclude: set[int]) -> list[int]:
    ports = {
        c.laddr.port
        for c in psutil.Process().net_connections(kind="tcp")
        if c.status == psutil.CONN_LISTEN and c.laddr.ip == "127.0.0.1"
    }
    return sorted(ports - exclude)


@pytest.mark.sim
def test_a_process_joining_the_run_ports_cannot_move_the_arm() -> None:
    with started_twin(TwinRunConfig(robot="sim-ur3", policy="expert", seed=3)) as nodes:
        emu = nodes.emulator
        p = emu.ports
        ports = _listening_ports({p.realtime, p.primary, p.secondary, p.dashboard, p.robotiq, p.rtde})
        assert len(ports) >= 4, ports  # the four nodes' peer listeners (and the UR client's reverse port)
        attacker = open_session(
            SessionConfig(
                mode="peer", connect=tuple(f"tcp/127.0.0.1:{port}" for port in ports), connect_timeout_ms=1500
            )
        )
        try:
            time.sleep(1.0)
            assert list(attacker.info.peers_zid()) == []  # no node accepted the link: no per-run password
            q0 = emu.plant.joint_positions().copy()
            accepted0 = nodes.driver.targets.accepted
            tcp = nodes.core.kin.forward(q0)
            pub = attacker.declare_publisher(nodes.keys.target)
            for _ in range(5):
                pub.put(encode(_forged_target(tcp)))
                time.sleep(0.2)
            time.sleep(1.0)
            assert nodes.driver.targets.accepted == accepted0
            assert nodes.core.arm.status.label == "idle"
            assert np.max(np.abs(emu.plant.joint_positions() - q0)) < 1e-4  # the emulator's arm did not move
        finally:
            attacker.close()
        # the real controller is still obeyed (not refused as "busy")
        home = nodes.core.kin.forward(emu.plant.joint_positions())
        goal = home.copy()
        goal[2] += 0.02
        tid = nodes.controller.send_target(goal, True)
        st = nodes.controller.wait_status(tid, {"arrived"}, 30.0)
        assert st.state == "arrived", st


@pytest.fixture
def rig(front_camera: Any) -> Any:
    from metadp_deploy.runtime.driver import DriverConfig
    from metadp_deploy.runtime.safety import SafetyConfig
    from metadp_deploy.sim.robots import SimUR3

    robot = SimUR3(realtime=True)
    robot.connect()
    robot.wait_state()
    auth = RoleKeys.generate(("driver", "camera", "policy", "controller", "operator"))
    nodes = build_nodes(
        DeploymentConfig(
            roles=("driver", "camera", "controller"),
            driver=DriverConfig(safety=SafetyConfig(watched_roles=("controller",), watchdog_timeout=2.0)),
            camera_rate=2.0,
            estop_senders=("controller", "camera", "operator"),
            auth=auth,
        ),
        NodeDevices(robot=robot, sources=[front_camera]),
    )
    try:
        deadline = time.monotonic() + 10
        while nodes.core is not None and nodes.core.watchdog.expired() and time.monotonic() < deadline:
            time.sleep(0.05)
        yield nodes, auth, robot
    finally:
        nodes.close()
        robot.disconnect()


def _wait(pred: Any, timeout: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return bool(pred())


def test_inside_an_authenticated_session_a_spoofed_sender_is_refused_and_counted(rig: Any) -> None:
    nodes, auth, robot = rig
    driver, camera = nodes.driver, nodes.camera
    q0 = robot.read_state().q.copy()
    tcp = nodes.core.kin.forward(q0)
    pub = camera.session.declare_publisher(nodes.keys.target)  # the camera node's authenticated session
    before = dict(driver.targets.dropped)
    # 1. signed with the camera's key, claiming to be the controller
    pub.put(auth.sign("camera", encode(_forged_target(tcp))))
    # 2. unsigned, claiming to be the controller
    pub.put(encode(_forged_target(tcp, seq=2)))
    # 3. a tag that no key made
    pub.put(encode(_forged_target(tcp, seq=3)) + b"MAC1" + bytes(32))
    assert _wait(lambda: driver.targets.dropped["auth"] - before.get("auth", 0) == 3), driver.targets.dropped
    time.sleep(0.5)
    assert driver.targets.accepted == 0
    assert np.max(np.abs(robot.read_state().q - q0)) < 1e-6
    assert nodes.core.arm.status.label == "idle"


def test_forged_heartbeats_are_refused_and_counted(rig: Any) -> None:
    nodes, auth, _ = rig
    driver = nodes.driver
    pub = nodes.camera.session.declare_publisher(nodes.keys.heartbeat("policy"))
    forged = Heartbeat(role="policy")
    forged.seq, forged.stamp, forged.sender = 1, time.time(), "policy"
    before = driver.beats.dropped["auth"]
    pub.put(auth.sign("camera", encode(forged)))  # the camera's key, claiming sender policy
    pub.put(encode(forged))  # unsigned
    assert _wait(lambda: driver.beats.dropped["auth"] - before == 2), driver.beats.dropped
    # the camera's own, validly signed heartbeat naming another role: refused too
    named = Sequencer("camera", auth=auth).stamp(Heartbeat(role="policy"))
    before_sender = driver.beats.dropped["sender"]
    pub.put(auth.sign("camera", encode(named)))
    assert _wait(lambda: driver.beats.dropped["sender"] - before_sender == 1), driver.beats.dropped


def test_an_estop_is_released_only_by_the_role_that_engaged_it_or_the_operator(rig: Any) -> None:
    nodes, auth, robot = rig
    driver, core = nodes.driver, nodes.core
    controller = nodes.controller
    controller.estop(True, "test")
    assert _wait(lambda: core.estop.engaged)
    cam_pub = nodes.camera.session.declare_publisher(nodes.keys.estop)
    cam = Sequencer("camera", auth=auth)
    cam_pub.put(cam.encode(EStop(engage=False)))  # an e-stop role, but not the one that engaged it
    assert _wait(lambda: driver.estops.dropped["release"] == 1), driver.estops.dropped
    forged = EStop(engage=False)
    forged.seq, forged.stamp, forged.sender = 1, time.time(), "nobody"
    cam_pub.put(encode(forged))  # the "nobody": unsigned
    assert _wait(lambda: driver.estops.dropped["auth"] == 1), driver.estops.dropped
    time.sleep(0.3)
    assert core.estop.engaged
    tcp = core.kin.forward(robot.read_state().q)
    goal = tcp.copy()
    goal[2] += 0.02
    tid = controller.send_target(goal, True)
    st = controller.wait_status(tid, {"arrived"}, 5.0)
    assert st.state in ("refused", "estopped"), st  # still latched: the next target is not accepted
    op = Sequencer("operator", auth=auth)
    cam_pub.put(op.encode(EStop(engage=False)))  # the operator may always release
    assert _wait(lambda: not core.estop.engaged)
