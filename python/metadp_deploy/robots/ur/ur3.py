"""The UR3 over plain TCP: realtime state, the project's control program, dashboard and Robotiq gripper.

::

    from metadp_deploy.robots.ur import UR3, UR3Config

    with UR3(UR3Config(host="192.168.1.10")) as robot:   # connects, uploads the control program
        state = robot.wait_state()                        # clocked by the controller's frames
        robot.servo_joints(state.q + 0.001)               # streamed at the controller's rate
        robot.set_gripper(False)                          # close

The servo stream runs in one thread, woken by every realtime frame (125 Hz on a CB3, 500 Hz on an e-Series):
it parses the frame, publishes the state, and immediately sends the current setpoint to the control program
over the reverse interface (see :mod:`.script`). :meth:`UR3.servo_joints` only validates and stores the
target,
so a control loop never blocks on the network. Timing practice (see the runtime notes): optionally
sleep-then-spin before the expected frame (``spin_s``), optional ``SCHED_FIFO`` priority and 1 ns timer slack
for
that thread, and no other busy thread in the driver. :meth:`UR3.set_servo_callback` lets a planner run inside
that thread, so a new setpoint is computed from the frame it answers.

Safety: the controller stops the arm if setpoints stop for ``read_timeout_ms`` (the program's read timeout);
a protective stop is reported and never unlocked automatically (:meth:`UR3.unlock_protective_stop` and
:meth:`UR3.recover` with ``unlock=True`` are for an explicit operator command); invalid targets raise
:class:`RobotCommandError` and nothing is sent.

No automatic re-arming: the control program is started only by an explicit call (:meth:`UR3.start_program`,
:meth:`UR3.recover`, or ``connect()`` with ``autostart_program``). That call first reads the arm's measured
joints and resets every stored setpoint and hold target to them, so a freshly started program never
receives a setpoint further than one period at the joint speed limit from where the arm is (checked
against both the measured joints and the controller's own target joints). After :meth:`UR3.stop`, a
program that ended, or a protective stop, every command raises :class:`RobotFaultError` until then.

``speed_joints`` (speedj) carries a deadline: when no new command comes within ``duration`` the servo
thread commands zero speed, and the arm is at rest within ``duration + max|qd| / speedj_acceleration``.
The gripper poller retries and reconnects; while it cannot read the gripper the state's
``GripperState.stale`` is set (the width and object flag are the last ones read, marked stale).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import socket
import sys
import threading
import time

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.motion.ik import DHParameters
from metadp_deploy.robots.base import (
    DeviceAlreadyConnectedError,
    DeviceNotConnectedError,
    GripperState,
    Robot,
    RobotCommandError,
    RobotFaultError,
    RobotState,
    StaleStateError,
)
from metadp_deploy.robots.ur._geometry import pose6_to_pose7
from metadp_deploy.robots.ur.constants import (
    CB3_PERIOD,
    DASHBOARD_PORT,
    E_SERIES_PERIOD,
    EMERGENCY_SAFETY_MODES,
    PRIMARY_PORT,
    PROTECTIVE_SAFETY_MODES,
    REALTIME_PORT,
    ROBOTIQ_PORT,
    SECONDARY_PORT,
    SERVOJ_GAIN_RANGE,
    SERVOJ_LOOKAHEAD_RANGE,
    UR3_JOINT_LOWER,
    UR3_JOINT_UPPER,
    UR3_VELOCITY_LIMITS,
    ControlMode,
    ProgramState,
    RobotMode,
)
from metadp_deploy.robots.ur.dashboard import DashboardClient
from metadp_deploy.robots.ur.native_stream import NativeServoStream
from metadp_deploy.robots.ur.primary import PrimaryClient, PrimaryProtocolError
from metadp_deploy.robots.ur.realtime import (
    FRAME_LENGTHS,
    FrameSplitter,
    RealtimeState,
    expected_frame_length,
)
from metadp_deploy.robots.ur.reverse import ReverseInterfaceError, ReverseInterfaceServer
from metadp_deploy.robots.ur.robotiq import RobotiqGripper
from metadp_deploy.robots.ur.script import ControlProgramConfig, render_control_program
from metadp_deploy.robots.ur.servo_stream import ServoCallback, ServoLimits, ServoLog, ServoStream

logger = logging.getLogger(__name__)

__all__ = ["SERVO_STREAMS", "UR3", "ServoLog", "UR3Config"]

#: The servo streams a UR3 can run (``UR3Config.servo_stream``).
SERVO_STREAMS = ("python", "native")


@dataclasses.dataclass(frozen=True)
class UR3Config:
    """Connection and servo settings (loadable from TOML with :func:`metadp_deploy.config.from_dict`).

    Attributes:
        host: controller address.
        realtime_port, primary_port, secondary_port, dashboard_port, gripper_port: controller ports.
        reverse_host: the host's address as the robot sees it (default: the local address of the realtime
            connection, which is right whenever the robot can reach the host on that interface).
        reverse_port: host port the control program connects back to (0: a free port).
        servoj_gain: servoj gain, 100 … 2000 (URCL's default 2000).
        servoj_lookahead: servoj lookahead time, 0.03 … 0.2 s (URCL's default 0.03).
        read_timeout_ms: the program stops the arm when no setpoint arrives for this long; clamped to
            [one period, 200 ms]. Above URCL's 20 ms because the host is a Python process on a non-RT kernel.
        stale_periods: a state older than this many control periods is stale (and ``wait_state`` times out).
        power_on: on connect, power the arm on and release the brakes through the dashboard if it is not
            running yet (off by default: powering a robot is the operator's decision).
        power_on_timeout: seconds to wait for the arm to reach RUNNING after ``power_on``.
        autostart_program: upload the control program at the end of ``connect()`` (the only automatic
            start; after a stop, a fault or an ended program, :meth:`UR3.start_program` or
            :meth:`UR3.recover` must be called explicitly).
        program_connect_timeout: seconds to wait for the program to connect back.
        check_speed: refuse (``RobotCommandError``) a target that implies a joint speed over the limit within
            one period of the previous target, instead of letting the controller protective-stop.
        gripper: connect the Robotiq 2F-85 (URCap socket) and activate it.
        gripper_poll_hz: how often the gripper position is read for the state.
        gripper_speed, gripper_force: Robotiq SPE/FOR registers (0 … 255) used when none is given.
        speedj_acceleration, stop_acceleration: rad/s² for speedj and for the program's stopj.
        speedj_duration: default deadline of a :meth:`UR3.speed_joints` command, s (then zero speed).
        unlock_timeout: seconds :meth:`UR3.recover` with ``unlock`` keeps retrying the dashboard's
            ``unlock protective stop`` (the controller refuses it for 5 s after the stop).
        gripper_retry_s: the gripper poller's wait before reconnecting after an error, s.
        spin_s: sleep until this long before the expected frame, then poll the socket without sleeping
            (0: plain blocking wait; costs CPU, lowers wake-up latency).
        realtime_priority: SCHED_FIFO priority of the servo thread; the driver's reader threads get one less
            and the GIL switch interval is cut to 0.2 ms, so no thread holding the GIL is preempted by
            ordinary processes (None: normal scheduling; needs CAP_SYS_NICE).
        timer_slack_ns: timer slack of the servo thread (Linux prctl), ns; None leaves it.
        connect_timeout: seconds for each connection and the first state frame.
        servo_stream: ``"python"`` (the default: :class:`~.servo_stream.ServoStream`, a Python thread) or
            ``"native"`` (:class:`~.native_stream.NativeServoStream`: a Rust thread that never takes the GIL;
            no servo callback; ``check_speed`` must stay on: it checks every step).
        servo_storm_late, servo_storm_window: the native stream holds and reports a missed-deadline storm
            when ``servo_storm_late`` of the last ``servo_storm_window`` cycles were late (0: no check).
    """

    host: str = "127.0.0.1"
    realtime_port: int = REALTIME_PORT
    primary_port: int = PRIMARY_PORT
    secondary_port: int = SECONDARY_PORT
    dashboard_port: int = DASHBOARD_PORT
    gripper_port: int = ROBOTIQ_PORT
    reverse_host: str | None = None
    reverse_port: int = 0
    servoj_gain: float = 2000.0
    servoj_lookahead: float = 0.03
    read_timeout_ms: int = 50
    stale_periods: float = 12.0
    power_on: bool = False
    power_on_timeout: float = 30.0
    autostart_program: bool = True
    program_connect_timeout: float = 3.0
    check_speed: bool = True
    gripper: bool = True
    gripper_poll_hz: float = 20.0
    gripper_speed: int = 255
    gripper_force: int = 150
    speedj_acceleration: float = 4.0
    stop_acceleration: float = 4.0
    speedj_duration: float = 0.1
    unlock_timeout: float = 10.0
    gripper_retry_s: float = 0.5
    spin_s: float = 0.0
    realtime_priority: int | None = None
    timer_slack_ns: int | None = 1
    connect_timeout: float = 2.0
    servo_stream: str = "python"
    servo_storm_late: int = 25
    servo_storm_window: int = 250

    def __post_init__(self) -> None:
        for name in ("realtime_port", "primary_port", "secondary_port", "dashboard_port", "gripper_port"):
            v = getattr(self, name)
            if not 0 < v < 65536:
                raise ValueError(f"{name}: expected 1..65535, got {v}")
        if not 0 <= self.reverse_port < 65536:
            raise ValueError(f"reverse_port: expected 0..65535, got {self.reverse_port}")
        glo, ghi = SERVOJ_GAIN_RANGE
        if not glo <= self.servoj_gain <= ghi:
            raise ValueError(f"servoj_gain: expected {glo:g}..{ghi:g}, got {self.servoj_gain}")
        llo, lhi = SERVOJ_LOOKAHEAD_RANGE
        if not llo <= self.servoj_lookahead <= lhi:
            raise ValueError(f"servoj_lookahead: expected {llo}..{lhi} s, got {self.servoj_lookahead}")
        if not 1 <= self.read_timeout_ms <= 200:
            raise ValueError(f"read_timeout_ms: expected 1..200 ms, got {self.read_timeout_ms}")
        if not self.stale_periods >= 2:
            raise ValueError(f"stale_periods: expected >= 2, got {self.stale_periods}")
        for name in ("gripper_speed", "gripper_force"):
            v = getattr(self, name)
            if not 0 <= v <= 255:
                raise ValueError(f"{name}: expected 0..255, got {v}")
        if not 0 < self.gripper_poll_hz <= 100:
            raise ValueError(f"gripper_poll_hz: expected 0 < hz <= 100, got {self.gripper_poll_hz}")
        if not 0 <= self.spin_s <= 0.002:
            raise ValueError(f"spin_s: expected 0..0.002 s, got {self.spin_s}")
        if self.realtime_priority is not None and not 1 <= self.realtime_priority <= 99:
            raise ValueError(f"realtime_priority: expected 1..99 or None, got {self.realtime_priority}")
        if not 0 < self.speedj_duration <= 1.0:
            raise ValueError(f"speedj_duration: expected 0 < s <= 1, got {self.speedj_duration}")
        if not self.unlock_timeout > 0 or not self.gripper_retry_s > 0:
            raise ValueError("unlock_timeout and gripper_retry_s must be > 0 s")
        if not self.connect_timeout > 0 or not self.program_connect_timeout > 0:
            raise ValueError("connect_timeout and program_connect_timeout must be > 0 s")
        if self.servo_stream not in SERVO_STREAMS:
            raise ValueError(f"servo_stream: expected one of {SERVO_STREAMS}, got {self.servo_stream!r}")
        if self.servo_stream == "native" and not self.check_speed:
            raise ValueError("check_speed: the native servo stream always checks the step; it cannot be off")
        if not 0 <= self.servo_storm_late <= self.servo_storm_window:
            raise ValueError(
                "servo_storm_late, servo_storm_window: expected 0 <= late <= window, got "
                f"{self.servo_storm_late} and {self.servo_storm_window}"
            )


#: Marker: the program ended on its own; the reason is read from the controller's messages when asked for.
_ENDED_BY_ITSELF = "\x00ended"


class UR3(Robot):
    """A UR3 (CB3 or e-Series software) driven through its TCP interfaces; see the module docstring.

    Args:
        config: connection and servo settings.
    """

    name = "ur3"
    dof = 6

    def __init__(self, config: UR3Config | None = None) -> None:
        self.config = config or UR3Config()
        self.control_rate_hz = 125.0
        self.period = CB3_PERIOD
        self.version: tuple[int, int] | None = None
        self.primary: PrimaryClient | None = None
        self.secondary: PrimaryClient | None = None
        self.dashboard: DashboardClient | None = None
        self.gripper: RobotiqGripper | None = None
        self._reverse: ReverseInterfaceServer | None = None
        self._rt: socket.socket | None = None
        self._cond = threading.Condition()
        self._state: RobotState | None = None
        self._rt_state: RealtimeState | None = None
        self._frames = 0
        self._link_error: str | None = None
        self._running = False
        self._gripper_thread: threading.Thread | None = None
        self._gripper_state = GripperState(width=float("nan"), is_open=True)
        self._gripper_open_cmd = True
        self.gripper_errors = 0
        # the setpoint slot and the thread that streams it (the slot is guarded by _cond)
        self._stream: ServoStream | NativeServoStream = self._make_stream()
        self._program_active = False
        self._program_end_reason = ""
        self._stopped_by_user = False
        self._texts_at_start = 0
        self._dh: DHParameters | None = None

    @property
    def calibrated_dh(self) -> DHParameters | None:
        """The controller's calibrated DH table (primary-interface KinematicsInfo, read at :meth:`connect`);
        None when the controller sent none (the nominal UR3 table then applies)."""
        return self._dh

    def _make_stream(self) -> ServoStream | NativeServoStream:
        cfg = self.config
        if cfg.servo_stream == "native":
            return NativeServoStream(
                self,
                self._cond,
                limits=self.servo_limits,
                read_timeout_ms=cfg.read_timeout_ms,
                realtime_priority=cfg.realtime_priority,
                timer_slack_ns=cfg.timer_slack_ns,
                spin_s=cfg.spin_s,
                storm_late=cfg.servo_storm_late,
                storm_window=cfg.servo_storm_window,
            )
        return ServoStream(
            self,
            self._cond,
            read_timeout_ms=cfg.read_timeout_ms,
            spin_s=cfg.spin_s,
            realtime_priority=cfg.realtime_priority,
            timer_slack_ns=cfg.timer_slack_ns,
        )

    @property
    def servo_stream(self) -> ServoStream | NativeServoStream:
        """The servo stream (``UR3Config.servo_stream``)."""
        return self._stream

    @property
    def servo_limits(self) -> ServoLimits:
        """What trajectories (either stream) and every setpoint the native stream sends are checked against:
        the joint limits, and one period at the joint speed limits as the largest step."""
        return ServoLimits(UR3_JOINT_LOWER.copy(), UR3_JOINT_UPPER.copy(), UR3_VELOCITY_LIMITS * self.period)

    @property
    def servo_log(self) -> ServoLog:
        """The servo stream's per-cycle timing log (assign a new one to resize it)."""
        return self._stream.log

    @servo_log.setter
    def servo_log(self, log: ServoLog) -> None:
        self._stream.log = log

    @property
    def reverse(self) -> ReverseInterfaceServer | None:
        """The reverse-interface server the control program connects back to (None when not connected)."""
        return self._reverse

    @reverse.setter
    def reverse(self, server: ReverseInterfaceServer | None) -> None:
        self._reverse = server

    # ---- limits ---------------------------------------------------------------------------------------
    @property
    def joint_limits(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return UR3_JOINT_LOWER.copy(), UR3_JOINT_UPPER.copy()

    @property
    def joint_velocity_limits(self) -> NDArray[np.float64]:
        return UR3_VELOCITY_LIMITS.copy()

    def __str__(self) -> str:
        return f"UR3({self.config.host})"

    def __enter__(self) -> UR3:
        self.connect()
        return self

    # ---- lifecycle ------------------------------------------------------------------------------------
    def connect(self) -> None:
        """Connect every interface, wait for the first state frame, read the controller's calibrated DH table
        (:attr:`calibrated_dh`) and (by default) start the control program.

        Raises:
            DeviceAlreadyConnectedError: already connected.
            ConnectionError: an interface is unreachable, no frame arrives, or the program does not connect
            back.
        """
        if self._running:
            raise DeviceAlreadyConnectedError(f"{self}: already connected")
        cfg = self.config
        self._link_error = None
        self._program_active = False
        self._program_end_reason = ""
        self._stopped_by_user = False
        self._frames = 0
        self._state = None
        try:
            helper_prio = None if cfg.realtime_priority is None else max(1, cfg.realtime_priority - 1)
            if cfg.realtime_priority is not None:
                # A short GIL switch interval lets the FIFO servo thread take the GIL quickly from others.
                sys.setswitchinterval(min(sys.getswitchinterval(), 2e-4))
            self.secondary = PrimaryClient(
                cfg.host,
                cfg.secondary_port,
                timeout=cfg.connect_timeout,
                thread_priority=helper_prio,
                name="secondary",
            )
            version = self.secondary.connect()
            self.version = version.version
            if version.major >= 5:
                self.period, self.control_rate_hz = E_SERIES_PERIOD, 500.0
            else:
                self.period, self.control_rate_hz = CB3_PERIOD, 125.0
            expected = expected_frame_length(version.version)
            self.primary = PrimaryClient(
                cfg.host, cfg.primary_port, timeout=cfg.connect_timeout, thread_priority=helper_prio
            )
            self.primary.connect()
            rt = socket.create_connection((cfg.host, cfg.realtime_port), timeout=cfg.connect_timeout)
            rt.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            rt.settimeout(None)
            self._rt = rt
            self.dashboard = DashboardClient(cfg.host, cfg.dashboard_port, timeout=cfg.connect_timeout)
            self.dashboard.connect()
            if cfg.gripper:
                self.gripper = RobotiqGripper(cfg.host, cfg.gripper_port, timeout=cfg.connect_timeout)
                self.gripper.connect()
                self.gripper.activate()
            reverse_host = cfg.reverse_host or rt.getsockname()[0]
            self.reverse = ReverseInterfaceServer(reverse_host, cfg.reverse_port)
            self._running = True
            if isinstance(self._stream, NativeServoStream):
                self._stream.limits = self.servo_limits  # the step limit depends on the period
            self._stream.start(rt, FrameSplitter(frozenset(FRAME_LENGTHS)))
            first = self.wait_state(timeout=cfg.connect_timeout)
            self._dh = self._read_calibration(self.primary, cfg.connect_timeout)
            rt_state = self._rt_state
            if rt_state is not None and rt_state.length != expected:
                logger.warning(
                    "%s: software %d.%d should send %d-byte realtime frames, got %d; parsing by prefix",
                    self,
                    *version.version,
                    expected,
                    rt_state.length,
                )
            logger.info(
                "%s: connected, URControl %d.%d.%d, %g Hz, q=%s",
                self,
                version.major,
                version.minor,
                version.bugfix,
                self.control_rate_hz,
                np.round(first.q, 4).tolist(),
            )
            if cfg.gripper:
                self._gripper_thread = threading.Thread(
                    target=self._gripper_loop, name="ur3-gripper", daemon=True
                )
                self._gripper_thread.start()
            if cfg.power_on:
                self.power_on(cfg.power_on_timeout)
            if cfg.autostart_program:
                self.start_program()
        except BaseException:
            self._teardown()
            raise

    def _read_calibration(self, primary: PrimaryClient, timeout: float) -> DHParameters | None:
        """The calibrated DH table from the primary interface's KinematicsInfo (None, with a warning, when
        none arrives within ``timeout`` s).

        Raises:
            ConnectionError: the reported table is not finite (never move on it).
        """
        info = primary.wait_kinematics(timeout)
        if info is None:
            logger.warning("%s: no KinematicsInfo from the controller; using the nominal UR3 DH table", self)
            return None
        try:
            dh = info.dh_parameters()
        except PrimaryProtocolError as exc:
            raise ConnectionError(f"{self}: the controller's calibrated kinematics are bad: {exc}") from exc
        logger.info("%s: calibrated DH table (status %d) from the controller", self, info.calibration_status)
        return dh

    def disconnect(self) -> None:
        """Stop the control program (the arm brakes), stop the threads and close every connection."""
        if self._program_active and self.reverse is not None and self.reverse.connected:
            self._stream.stop_program()
            time.sleep(3 * self.period)  # let the servo thread deliver the STOPPED message
        self._teardown()

    def _teardown(self) -> None:
        self._running = False
        self._stream.stop()
        with self._cond:
            self._cond.notify_all()
        rt, self._rt = self._rt, None
        if rt is not None:
            with contextlib.suppress(OSError):
                rt.shutdown(socket.SHUT_RDWR)
            rt.close()
        self._stream.join(timeout=2.0)
        t = self._gripper_thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=2.0)
        self._gripper_thread = None
        for closer in (self.reverse, self.gripper, self.dashboard, self.primary, self.secondary):
            if closer is not None:
                closer.close()
        self.reverse = self.gripper = self.dashboard = self.primary = self.secondary = None
        self._program_active = False

    @property
    def is_connected(self) -> bool:
        return self._running and self._link_error is None

    def _check_link(self) -> None:
        if not self._running:
            raise DeviceNotConnectedError(f"{self}: not connected (call connect())")
        if self._link_error is not None:
            raise DeviceNotConnectedError(f"{self}: link lost: {self._link_error}; reconnect to continue")

    # ---- control program ------------------------------------------------------------------------------
    def power_on(self, timeout: float = 30.0) -> None:
        """Power on and release the brakes through the dashboard, then wait until the robot mode is RUNNING.

        Raises:
            RobotFaultError: the arm did not reach RUNNING within ``timeout`` s.
        """
        self._check_link()
        if self.dashboard is None:
            raise DeviceNotConnectedError(f"{self}: dashboard not connected")
        deadline = time.monotonic() + timeout
        rt = self._rt_state
        if rt is not None and rt.robot_mode == RobotMode.RUNNING:
            return
        logger.info("%s: powering on and releasing the brakes", self)
        self.dashboard.power_on()
        while self.dashboard.robot_mode() not in (RobotMode.IDLE, RobotMode.RUNNING):
            if time.monotonic() > deadline:
                raise RobotFaultError(f"{self}: the arm did not power on within {timeout:.0f} s")
            time.sleep(0.1)
        self.dashboard.brake_release()
        while self.dashboard.robot_mode() != RobotMode.RUNNING:
            if time.monotonic() > deadline:
                raise RobotFaultError(f"{self}: the brakes did not release within {timeout:.0f} s")
            time.sleep(0.1)
        # wait until the frames say so too
        with self._cond:
            self._cond.wait_for(
                lambda: self._rt_state is not None and self._rt_state.robot_mode == RobotMode.RUNNING,
                max(0.1, deadline - time.monotonic()),
            )

    def start_program(self) -> None:
        """Upload the control program over the secondary interface and wait for it to connect back.

        Raises:
            RobotFaultError: the arm is in a protective/emergency stop (unlock it first, explicitly).
            ConnectionError: the program did not connect back (the controller's messages are included).
        """
        self._check_link()
        state = self._wait_settled(self.config.program_connect_timeout)
        if state.is_fault:
            raise RobotFaultError(
                f"{self}: cannot start the control program during a protective or emergency stop; "
                "inspect the cause, then unlock explicitly (UR3.unlock_protective_stop())"
            )
        q_now = state.q.copy()
        if self.reverse is None or self.secondary is None or self.primary is None:
            raise DeviceNotConnectedError(f"{self}: not connected")
        cfg = self.config
        program = render_control_program(
            ControlProgramConfig(
                host=self.reverse.host,
                port=self.reverse.port,
                step_time=self.period,
                lookahead_time=cfg.servoj_lookahead,
                gain=cfg.servoj_gain,
                speedj_acceleration=cfg.speedj_acceleration,
                stop_acceleration=cfg.stop_acceleration,
            )
        )
        with self._cond:
            # Every stored setpoint and hold target restarts from the measured joints.
            self._program_active = False
            self._stream.reset(q_now)
        logger.info("%s: starting the control program from q=%s", self, np.round(q_now, 4).tolist())
        self._texts_at_start = self.primary.text_count
        self.secondary.send_script(program)
        try:
            self.reverse.accept(cfg.program_connect_timeout)
        except ReverseInterfaceError as exc:
            texts = self.primary.texts_since(self._texts_at_start)
            raise ConnectionError(f"{self}: {exc}; controller messages: {texts or 'none'}") from exc
        self._stream.attach_reverse(self.reverse)
        with self._cond:
            self._program_active = True
            self._program_end_reason = ""
            self._stopped_by_user = False
            # the program is connected; wait until a frame also reports it running (frames sent before it
            # started
            # still say stopped)
            self._cond.wait_for(
                lambda: (
                    (self._state is not None and self._state.program_running) or self._link_error is not None
                ),
                cfg.program_connect_timeout,
            )
        logger.info(
            "%s: control program running (reverse interface %s:%d)",
            self,
            self.reverse.host,
            self.reverse.port,
        )

    def _wait_settled(self, timeout: float) -> RobotState:
        """A fresh frame in which the arm is at rest and the controller's target joints are within one period
        at the speed limit of the measured ones (a new program's first setpoint is compared with both).

        Raises:
            RobotFaultError: the arm did not settle within ``timeout`` s (the gap is in the message).
        """
        allowed = UR3_VELOCITY_LIMITS * self.period
        deadline = time.monotonic() + timeout
        while True:
            state = self.wait_state()
            rt = self._rt_state
            if state.is_fault or rt is None:
                return state
            gap = np.abs(np.asarray(rt.q_target, dtype=np.float64) - state.q)
            if np.all(gap <= allowed) and float(np.max(np.abs(state.qd))) < 0.01:
                return state
            if time.monotonic() > deadline:
                j = int(np.argmax(gap / allowed))
                raise RobotFaultError(
                    f"{self}: the arm did not settle within {timeout:.1f} s: the controller's target "
                    f"joint {j} is {gap[j]:.4f} rad from the measured one (a new program must start within "
                    f"{allowed[j]:.4f} rad, one period at the speed limit), |qd| up to "
                    f"{float(np.max(np.abs(state.qd))):.3f} rad/s"
                )

    @property
    def program_active(self) -> bool:
        """The control program is connected and streaming."""
        return self._program_active

    @property
    def program_end_reason(self) -> str:
        """Why the control program last ended, '' while it runs.

        For a program that ended on its own this is the controller's messages since it started (its own
        ``metadp:`` messages, protective stops, runtime errors); they may arrive on the primary interface a
        little after the program closed its connection, so the text is built when asked for.
        """
        if self._program_end_reason != _ENDED_BY_ITSELF:
            return self._program_end_reason
        texts = self.primary.texts_since(self._texts_at_start) if self.primary is not None else []
        ours = [
            t
            for t in texts
            if t.startswith(("metadp:", "C1", "Runtime", "Protective", "Syntax"))
            and t not in ("metadp: control program started", "metadp: control program ended")
        ]
        return "; ".join(ours[-3:]) if ours else "the control program closed the reverse interface"

    # ---- state ----------------------------------------------------------------------------------------
    @property
    def stale_timeout(self) -> float:
        """Seconds after which a state is stale."""
        return self.config.stale_periods * self.period

    def read_state(self) -> RobotState:
        self._check_link()
        st = self._state
        if st is None:
            raise StaleStateError(f"{self}: no state frame received yet")
        age = time.monotonic() - st.timestamp
        if age > self.stale_timeout:
            raise StaleStateError(
                f"{self}: last state frame is {age * 1000:.1f} ms old "
                f"(limit {self.stale_timeout * 1000:.1f} ms)"
            )
        return st

    def wait_state(self, timeout: float | None = None) -> RobotState:
        limit = self.stale_timeout if timeout is None else timeout
        with self._cond:
            start = self._frames
            if not self._cond.wait_for(
                lambda: self._frames != start or not self._running or self._link_error is not None, limit
            ):
                raise StaleStateError(f"{self}: no state frame within {limit * 1000:.1f} ms")
        self._check_link()
        st = self._state
        if st is None:  # pragma: no cover - set before _frames moves
            raise StaleStateError(f"{self}: no state frame")
        return st

    @property
    def sent_target(self) -> NDArray[np.float64] | None:
        """``(6,)`` rad: the last servoj target sent to the controller (None before the first, or after a
        stop or speedj, when the controller's next servoj starts from the measured joints)."""
        return self._stream.sent_target

    @property
    def realtime_state(self) -> RealtimeState | None:
        """The last parsed realtime frame (all controller fields)."""
        return self._rt_state

    def make_state(self, rt: RealtimeState, t: float) -> RobotState:
        """The robot state of a parsed frame received at monotonic time ``t``."""
        safety = rt.safety_mode
        return RobotState(
            timestamp=t,
            q=rt.q_actual,
            qd=rt.qd_actual,
            tcp_pose=pose6_to_pose7(rt.tool_vector_actual),
            gripper=self._gripper_state,
            controller_time=rt.time,
            protective_stop=safety in PROTECTIVE_SAFETY_MODES,
            emergency_stop=safety in EMERGENCY_SAFETY_MODES,
            program_running=rt.program_state == ProgramState.PLAYING
            if rt.program_state is not None
            else True,
            speed_scaling=float(rt.speed_scaling),
        )

    # ---- servo stream host (called from the servo thread) ----------------------------------------------
    def publish(self, state: RobotState, rt_state: RealtimeState, frames: int) -> None:
        """Make a received frame visible to read_state()/wait_state() (call holding ``self._cond``)."""
        self._rt_state = rt_state
        self._state = state
        self._frames += frames
        self._cond.notify_all()

    def link_lost(self, reason: str) -> None:
        """The realtime connection failed: commands raise DeviceNotConnectedError, nothing further is sent."""
        logger.error("%s: link lost: %s", self, reason)
        with self._cond:
            self._link_error = reason
            self._program_active = False
            self._cond.notify_all()
        if self.reverse is not None:
            self.reverse.drop()  # send nothing further

    def program_stopped_by_host(self) -> None:
        """The STOPPED message went out: the program brakes and ends."""
        with self._cond:
            self._program_active = False
            self._program_end_reason = "stopped by the host"

    def program_ended(self) -> None:
        """The control program closed the reverse interface (or its connection broke)."""
        with self._cond:
            was_active = self._program_active
            self._program_active = False
            self._program_end_reason = _ENDED_BY_ITSELF
        if was_active:
            logger.warning("%s: the control program ended (see UR3.program_end_reason)", self)
        if self.reverse is not None:
            self.reverse.drop()

    # ---- gripper thread -----------------------------------------------------------------------------------
    def _gripper_loop(self) -> None:
        period = 1.0 / self.config.gripper_poll_hz
        if self.config.realtime_priority is not None:
            try:
                os.sched_setscheduler(
                    0, os.SCHED_FIFO, os.sched_param(max(1, self.config.realtime_priority - 1))
                )
            except (OSError, AttributeError) as exc:
                logger.debug("%s: gripper thread SCHED_FIFO refused (%s)", self, exc)
        stale_since: float | None = None
        while self._running:
            g = self.gripper
            if g is None:
                return
            try:
                if not g.connected:
                    g.connect()
                pos = g.get("POS")
                obj = g.get("OBJ")
            except (ConnectionError, RuntimeError, OSError) as exc:
                if not self._running:
                    return
                self._gripper_state = dataclasses.replace(self._gripper_state, stale=True)
                self.gripper_errors += 1
                if stale_since is None:
                    stale_since = time.monotonic()
                    logger.error("%s: gripper read failed (%s); state marked stale, reconnecting", self, exc)
                with contextlib.suppress(Exception):
                    g.close()
                time.sleep(self.config.gripper_retry_s)
                continue
            if stale_since is not None:
                logger.warning(
                    "%s: gripper readable again after %.1f s", self, time.monotonic() - stale_since
                )
                stale_since = None
            self._gripper_state = GripperState(
                width=RobotiqGripper.position_to_width(pos),
                is_open=self._gripper_open_cmd,
                object_detected=obj in (1, 2),
            )
            time.sleep(period)

    # ---- commands -----------------------------------------------------------------------------------------
    def _check_can_command(self) -> None:
        self._check_link()
        st = self._state
        if st is not None and st.is_fault:
            raise RobotFaultError(
                f"{self}: the arm is in a {'protective' if st.protective_stop else 'emergency'} stop; "
                "nothing sent. Inspect the cause; unlock only by an explicit operator command "
                "(UR3.unlock_protective_stop())"
            )
        if not self._program_active:
            # Never restarted here: re-arming after a stop or a fault is an explicit decision.
            reason = self.program_end_reason or "not started"
            raise RobotFaultError(
                f"{self}: control program not running ({reason}); nothing sent. Call start_program() or "
                "recover() explicitly"
            )

    def store_target(self, q: NDArray[np.float64], t_call: float) -> None:
        """Validate ``q`` ``(6,)`` rad and store it as the servoj target (RobotCommandError: refused)."""
        target = self.check_joint_target(q)
        if self.config.check_speed:
            # Compare with what the controller will compare with: the last target it was sent (targets stored
            # but overtaken before a frame never reach it), or the arm's position before the first one.
            # Before the first one (a fresh program) both the measured joints and the controller's target
            # joints count: the target must be within one period at the speed limit of each.
            refs: list[NDArray[np.float64]] = []
            sent = self._stream.sent_target
            if sent is not None:
                refs.append(sent)
            else:
                if self._state is not None:
                    refs.append(self._state.q)
                if self._rt_state is not None:
                    refs.append(np.asarray(self._rt_state.q_target, dtype=np.float64))
            vmax = UR3_VELOCITY_LIMITS
            for ref in refs:
                implied = np.abs(target - ref) / self.period
                if np.any(implied > vmax):
                    j = int(np.argmax(implied / vmax))
                    raise RobotCommandError(
                        f"{self}: target implies joint {j} speed {implied[j]:.3f} rad/s over its limit "
                        f"{vmax[j]:.3f} within one {self.period * 1000:.0f} ms period; nothing sent"
                    )
        self._stream.servoj(target, t_call, str(self))

    def servo_joints(self, q: NDArray[np.float64]) -> None:
        """Set the joint setpoint ``(6,)`` rad that the servo thread streams from the next frame on.

        Raises:
            RobotCommandError: wrong shape, NaN, outside limits, or (``check_speed``) too fast; nothing sent.
            RobotFaultError: protective/emergency stop, or the control program is not running.
            DeviceNotConnectedError: not connected or the link was lost.
        """
        t_call = time.monotonic()
        self._check_can_command()
        self.store_target(np.asarray(q, dtype=np.float64), t_call)

    def servo_trajectory(self, times: NDArray[np.float64], q: NDArray[np.float64]) -> int:
        """Stream a planned joint path: ``times`` ``(n,)`` s from its start (0, strictly increasing), ``q``
        ``(n, 6)`` rad. The servo stream samples it at the control period (one setpoint per frame, see
        :func:`~.servo_stream.sample_trajectory`), then holds its last point; a late cycle delays the rest
        of the path by one period, no setpoint is skipped. Progress: :attr:`trajectory_progress`.

        Returns:
            The number of setpoints (the motion takes that many periods when no cycle is late).

        Raises:
            RobotCommandError: wrong shapes, NaN, a point outside the joint limits, a step between
                setpoints over the limit (:attr:`servo_limits`), or a start more than one step from the
                arm's setpoint; nothing sent.
            RobotFaultError / DeviceNotConnectedError: as for :meth:`servo_joints`.
        """
        t_call = time.monotonic()
        self._check_can_command()
        st = self.read_state()
        return self._stream.trajectory(times, q, t_call, self.servo_limits, st.q, str(self))

    @property
    def trajectory_progress(self) -> tuple[int, int] | None:
        """``(setpoints sent, setpoints)`` of the trajectory being streamed; None without one (another
        command replaces it)."""
        return self._stream.trajectory_progress

    def speed_joints(self, qd: NDArray[np.float64], *, duration: float | None = None) -> None:
        """Stream joint speeds ``(6,)`` rad/s (speedj, ramped at ``speedj_acceleration``) for ``duration``
        seconds (default ``speedj_duration``), then zero speed: a caller that stops calling leaves the arm at
        rest within ``duration + max|qd| / speedj_acceleration``.

        Raises:
            RobotCommandError: wrong shape, NaN, over the speed limits, or a duration outside (0, 1] s;
                nothing sent.
        """
        dur = self.config.speedj_duration if duration is None else float(duration)
        if not 0 < dur <= 1.0:
            raise RobotCommandError(f"{self}: speedj duration must be in (0, 1] s, got {dur}")
        arr = np.asarray(qd, dtype=np.float64)
        if arr.shape != (6,) or not np.all(np.isfinite(arr)):
            raise RobotCommandError(f"{self}: joint speeds must be 6 finite values, got {arr.tolist()}")
        bad = np.nonzero(np.abs(arr) > UR3_VELOCITY_LIMITS)[0]
        if bad.size:
            j = int(bad[0])
            raise RobotCommandError(
                f"{self}: joint {j} speed {arr[j]:.3f} rad/s over its limit {UR3_VELOCITY_LIMITS[j]:.3f}"
            )
        self._check_can_command()
        self._stream.speedj(arr, time.monotonic(), dur, str(self))

    def hold(self) -> None:
        """Stop streaming new targets: the program holds the last setpoint (keepalive continues)."""
        self._check_link()
        self._stream.hold()

    def freedrive(self, on: bool) -> None:
        """Enter/leave freedrive through the control program (the operator can move the arm by hand).

        Raises:
            RobotFaultError / DeviceNotConnectedError: as for :meth:`servo_joints`.
        """
        self._check_can_command()
        self._stream.freedrive(on)
        if not on:
            # deliver the STOP action, then idle
            deadline = time.monotonic() + 20 * self.period
            while time.monotonic() < deadline:
                if self._stream.end_freedrive():
                    break
                time.sleep(self.period / 2)

    @property
    def in_freedrive(self) -> bool:
        """Freedrive was requested and not ended."""
        return self._stream.mode == ControlMode.FREEDRIVE

    def set_servo_callback(self, callback: ServoCallback | None) -> None:
        """Run ``callback(state) -> q or None`` in the servo thread on every frame (None removes it).

        The returned target is validated like :meth:`servo_joints` and sent in the same cycle, so a planner
        that runs here answers each frame with zero added latency. It must return within a fraction of a
        period;
        an exception removes the callback and the arm holds the last target.
        """
        if callback is not None and not callable(callback):
            raise TypeError(f"servo callback must be callable, got {type(callback).__name__}")
        self._stream.set_callback(callback)

    def set_gripper(self, open_: bool, *, width: float | None = None, force: float | None = None) -> None:
        """Open/close the Robotiq (non-blocking). ``width`` in metres (0 … 0.085), ``force`` in newtons (20 …
        235).

        Raises:
            ValueError: width or force out of range (nothing sent).
            DeviceNotConnectedError: no gripper connected.
        """
        self._check_link()
        if self.gripper is None:
            raise DeviceNotConnectedError(f"{self}: no gripper connected (UR3Config.gripper is False)")
        pos = RobotiqGripper.width_to_position(width) if width is not None else (0 if open_ else 255)
        force_reg = (
            RobotiqGripper.force_to_register(force) if force is not None else self.config.gripper_force
        )
        self.gripper.move(pos, self.config.gripper_speed, force_reg)
        self._gripper_open_cmd = bool(open_)
        self._gripper_state = dataclasses.replace(self._gripper_state, is_open=bool(open_))

    def stop(self) -> None:
        """Brake the arm (stopj) and end the control program. Every later command raises
        :class:`RobotFaultError` until :meth:`start_program` or :meth:`recover` is called explicitly.

        If the control program is not running, a one-line ``stopj`` program is sent instead, which also stops
        whatever other program runs on the controller.
        """
        self._check_link()
        if not self._program_active:
            if self.secondary is not None:
                a = self.config.stop_acceleration
                self.secondary.send_script(f"def metadp_stop():\n  stopj({a:.3f})\nend\n")
            return
        self._stream.stop_program()
        deadline = time.monotonic() + 1.0
        while self._program_active and time.monotonic() < deadline:
            time.sleep(self.period)
        with self._cond:
            self._stopped_by_user = True
            self._stream.idle()

    def recover(self, *, unlock: bool = False) -> None:
        """Make the arm commandable again (an explicit call only): with ``unlock``, clear a protective stop
        through the dashboard (retried while the controller refuses it, up to ``unlock_timeout``: a UR
        accepts it 5 s after the stop), then start the control program from the measured joints if it is not
        running.

        Raises:
            RobotFaultError: an emergency stop, a protective stop without ``unlock``, the unlock refused
                until the timeout, or the program could not start (the cause in the message).
        """
        self._check_link()
        st = self.wait_state()
        if st.emergency_stop:
            raise RobotFaultError(f"{self}: emergency stop active; release it on the robot, then recover")
        if st.protective_stop:
            if not unlock:
                raise RobotFaultError(
                    f"{self}: protective stop; inspect the cause, then unlock explicitly "
                    "(UR3.unlock_protective_stop(), or recover(unlock=True) on the operator's decision)"
                )
            from metadp_deploy.robots.ur.dashboard import DashboardError

            deadline = time.monotonic() + self.config.unlock_timeout
            while True:
                try:
                    self.unlock_protective_stop()
                    break
                except DashboardError as exc:
                    if time.monotonic() > deadline:
                        raise RobotFaultError(f"{self}: unlock refused: {exc}") from exc
                    time.sleep(0.25)
            with self._cond:
                ok = self._cond.wait_for(
                    lambda: (
                        (self._state is not None and not self._state.protective_stop)
                        or self._link_error is not None
                    ),
                    max(0.5, deadline - time.monotonic()),
                )
            if not ok:
                raise RobotFaultError(f"{self}: the protective stop did not clear after the unlock")
            self._check_link()
        if not self._program_active:
            self.start_program()

    def unlock_protective_stop(self) -> None:
        """Unlock a protective stop through the dashboard. For an explicit operator command only.

        Raises:
            DashboardError: the controller refused (e.g. too soon after the stop).
        """
        self._check_link()
        if self.dashboard is None:
            raise DeviceNotConnectedError(f"{self}: dashboard not connected")
        logger.warning("%s: unlocking a protective stop on operator request", self)
        self.dashboard.unlock_protective_stop()
