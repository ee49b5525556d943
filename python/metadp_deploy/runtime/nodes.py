"""The runtime's Zenoh nodes: camera, policy, driver and controller (the episode runner's side).

Each node owns one Zenoh session (see :mod:`metadp_deploy.runtime.session`), publishes a :class:`Heartbeat`
every ``heartbeat_period`` seconds and declares a liveliness token ``{ns}/alive/{role}``. The camera, policy
and driver nodes send their heartbeats from the worker loop that does their work (the capture loop, the
predict worker, the servo loop), so a hung worker stops beating; the controller (whose work runs in the
caller's thread) and a bare :class:`Node` beat from a thread of their own. Subscribers use
callbacks that only validate (:class:`~metadp_deploy.runtime.messages.Receiver`) and hand off to a queue;
every Zenoh call (``put``, ``reply``, ``get``) happens on the node's own threads, never inside a callback.

The servo loop never crosses Zenoh: the driver node receives keypose targets and runs
:class:`~metadp_deploy.runtime.driver.DriverCore` next to the robot.
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.cameras.base import Camera, to_message
from metadp_deploy.robots.base import RobotState
from metadp_deploy.runtime import acl
from metadp_deploy.runtime.arm_state import ArmState
from metadp_deploy.runtime.driver import DriverCore
from metadp_deploy.runtime.messages import (
    CameraFrame,
    CaptureTrigger,
    EStop,
    Heartbeat,
    Keys,
    MessageError,
    MotionStatus,
    MotionTarget,
    PredictReply,
    PredictRequest,
    Receiver,
    RobotStateMsg,
    RoleKeys,
    Sequencer,
)

logger = logging.getLogger(__name__)

__all__ = [
    "CameraNode",
    "ControllerNode",
    "DriverNode",
    "Node",
    "PolicyNode",
    "PredictionError",
    "Predictor",
    "stale_frames",
]


#: The role that may always release an e-stop (a person at the robot).
OPERATOR_ROLE = acl.ROLES[-1]


class PredictionError(RuntimeError):
    """The policy node could not answer (no fresh frames, the model failed, timeout).

    Attributes:
        kind: ``"policy_timeout"`` (the policy is alive but slow), ``"policy_dead"`` (no heartbeat: killed or
            frozen), ``"stall"`` (this process itself stalled during the wait), ``"no_frames"`` (the cameras
            gave no fresh frames), or ``"policy_error"`` (an error reply).
    """

    def __init__(self, message: str, kind: str = "policy_error") -> None:
        super().__init__(message)
        self.kind = kind


def stale_frames(
    names: Sequence[str], latest: dict[str, CameraFrame], not_before: float, now: float, max_age: float
) -> list[str]:
    """What keeps each camera's latest frame from being used, as ``"name: reason"``; empty when all are fresh.

    Args:
        names: the cameras the policy needs.
        latest: the newest frame received per camera.
        not_before: frames captured before this (s, epoch) predate the request.
        now: the current time (s, epoch).
        max_age: the oldest a frame may be (s).
    """
    out = []
    for name in names:
        frame = latest.get(name)
        if frame is None:
            out.append(f"{name}: no frame received")
        elif frame.t_capture < not_before:
            out.append(f"{name}: captured {not_before - frame.t_capture:.2f} s before the request")
        elif now - frame.t_capture > max_age:
            out.append(f"{name}: {now - frame.t_capture:.2f} s old (limit {max_age} s)")
    return out


class StallMonitor:
    """Notices when this whole process stops running (SIGSTOP, swapping, a VM pause): a thread that ticks
    every ``tick`` seconds and records every gap longer than ``min_gap``.

    One per process (:meth:`shared`); :meth:`largest_gap` says how long the process stood still in a window.
    """

    _shared: StallMonitor | None = None
    _shared_lock = threading.Lock()

    def __init__(self, tick: float = 0.02, min_gap: float = 0.25) -> None:
        self.tick = tick
        self.min_gap = min_gap
        self._gaps: list[tuple[float, float]] = []  # (end time, gap), monotonic s
        self._lock = threading.Lock()
        threading.Thread(target=self._run, name="stall-monitor", daemon=True).start()

    @classmethod
    def shared(cls) -> StallMonitor:
        with cls._shared_lock:
            if cls._shared is None:
                cls._shared = StallMonitor()
            return cls._shared

    def _run(self) -> None:
        last = time.monotonic()
        while True:
            time.sleep(self.tick)
            now = time.monotonic()
            gap = now - last - self.tick
            if gap > self.min_gap:
                with self._lock:
                    self._gaps.append((now, gap))
                    del self._gaps[:-64]
            last = now

    def largest_gap(self, since: float) -> float:
        """The longest stall (s) that ended after monotonic time ``since`` (0.0 if none)."""
        with self._lock:
            return max((g for (t, g) in self._gaps if t >= since), default=0.0)


class Node:
    """Common part of every node: session, sequencer, heartbeat thread and liveliness token.

    Args:
        role: ``"camera"``, ``"policy"``, ``"driver"`` or ``"controller"`` (the heartbeat key and sender
        name).
        session: an open Zenoh session (the node closes it in :meth:`close` when ``owns_session``).
        keys: key expressions of the deployment.
        heartbeat_period: seconds between heartbeats.
        beat_from_worker: the node's worker loop sends the heartbeats (:meth:`beat`); no heartbeat thread.
        auth: the roles' keys: the node signs what it sends with its role's key and accepts only messages
            signed by the role they name (:class:`~metadp_deploy.runtime.messages.RoleKeys`). None: unsigned
            (identity from the transport, e.g. a router's per-user ACL).
    """

    def __init__(
        self,
        role: str,
        session: Any,
        keys: Keys | None = None,
        *,
        heartbeat_period: float = 0.1,
        owns_session: bool = True,
        beat_from_worker: bool = False,
        auth: RoleKeys | None = None,
    ) -> None:
        import zenoh

        self._zenoh = zenoh
        self.role = role
        self.session = session
        self.keys = keys or Keys()
        self.auth = auth
        self.seq = Sequencer(role, auth=auth)
        self.heartbeat_period = heartbeat_period
        self._owns_session = owns_session
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._hb_pub = session.declare_publisher(
            self.keys.heartbeat(role), priority=zenoh.Priority.INTERACTIVE_HIGH, express=True
        )
        self._token = session.liveliness().declare_token(self.keys.alive(role))
        self.heartbeats_enabled = True
        self._last_beat = 0.0
        self.beat_from_worker = beat_from_worker
        if not beat_from_worker:
            self._spawn(self._heartbeat_loop, f"{role}-heartbeat")

    def _spawn(self, fn: Callable[[], None], name: str) -> None:
        t = threading.Thread(target=fn, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def _heartbeat_loop(self) -> None:
        while not self._stop.wait(self.heartbeat_period):
            self.beat(force=True)

    def beat(self, *, force: bool = False) -> None:
        """Send a heartbeat if one is due (``heartbeat_period`` since the last; ``force``: now)."""
        now = time.monotonic()
        if not self.heartbeats_enabled or (not force and now - self._last_beat < self.heartbeat_period):
            return
        self._last_beat = now
        with contextlib.suppress(Exception):
            self._hb_pub.put(self.seq.encode(Heartbeat(role=self.role)))

    def close(self) -> None:
        """Stop the node's threads and (if it owns it) close the session."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5.0)
        self._threads.clear()
        if self._owns_session:
            with contextlib.suppress(Exception):
                self.session.close()

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---- camera ----------------------------------------------------------------------------------------------


class CameraNode(Node):
    """Publishes frames of its sources at ``rate_hz`` on ``{ns}/camera/{name}/frame``.

    Args:
        sources: the cameras (connected; :class:`metadp_deploy.cameras.Camera`: a RealSense, a twin camera).
        rate_hz: frames per second per camera.
        trigger: also capture at once when a :class:`CaptureTrigger` arrives (from the policy node).
    """

    def __init__(
        self,
        session: Any,
        sources: Sequence[Camera],
        rate_hz: float = 10.0,
        *,
        trigger: bool = False,
        **kw: Any,
    ) -> None:
        super().__init__("camera", session, beat_from_worker=True, **kw)
        if not sources:
            raise ValueError("sources: a camera node needs at least one camera")
        self.sources = list(sources)
        self.rate_hz = rate_hz
        z = self._zenoh
        self._pubs = {
            s.name: session.declare_publisher(
                self.keys.camera(s.name),
                congestion_control=z.CongestionControl.DROP,
                priority=z.Priority.DATA,
            )
            for s in self.sources
        }
        self.frames_sent = 0
        self.capture_errors = 0
        self._trigger = threading.Event()
        self.triggers = Receiver(
            CaptureTrigger, allowed_senders=acl.senders("capture trigger"), max_age=1.0, auth=self.auth
        )
        self._trigger_sub = (
            session.declare_subscriber(self.keys.trigger, self._on_trigger) if trigger else None
        )
        self._spawn(self._loop, "camera-capture")

    def _on_trigger(self, sample: Any) -> None:
        if self.triggers.accept(sample.payload.to_bytes()) is not None:
            self._trigger.set()

    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            self.beat()  # from the capture loop itself: a hung capture stops the heartbeats
            now = time.monotonic()
            triggered = self._trigger.is_set()
            if not triggered and now < next_t:
                self._trigger.wait(min(self.heartbeat_period, next_t - now))
                continue
            self._trigger.clear()
            for src in self.sources:
                try:
                    frame = to_message(src.read())
                    self._pubs[src.name].put(self.seq.encode(frame))
                    self.frames_sent += 1
                except Exception:
                    self.capture_errors += 1
                    logger.exception("camera %s: capture failed", src.name)
            next_t = time.monotonic() + period if triggered else max(next_t + period, time.monotonic())


# ---- policy ----------------------------------------------------------------------------------------------


class Predictor(Protocol):
    """What the policy node calls: frames by camera name + the request → keypose and timings."""

    camera_names: tuple[str, ...]

    def __call__(
        self, frames: dict[str, CameraFrame], request: PredictRequest
    ) -> tuple[NDArray[np.float64], bool, float, float]:
        """Returns ``(pose (7,), gripper_open, pointmap_time_s, policy_time_s)``."""
        ...


class PolicyNode(Node):
    """Keeps the latest frame of each camera and answers ``{ns}/policy/predict`` queries.

    A request is answered with frames captured at or after its ``stamp`` minus ``frame_slack`` (so the policy
    sees the scene after the arm arrived); the node waits up to ``frame_timeout`` for them. Frames older than
    the request's ``max_frame_age`` are never used.

    Args:
        predictor: the model adapter (e.g. :class:`~metadp_deploy.runtime.predictor.MetaDPPredictor`).
        frame_timeout: longest wait for fresh frames, s.
        frame_slack: a frame captured this long before the request still counts as fresh, s.
    """

    def __init__(
        self,
        session: Any,
        predictor: Predictor,
        *,
        frame_timeout: float = 3.0,
        frame_slack: float = 0.0,
        **kw: Any,
    ) -> None:
        super().__init__("policy", session, beat_from_worker=True, **kw)
        self.predictor = predictor
        self.frame_timeout = frame_timeout
        self.frame_slack = frame_slack
        self.frames = Receiver(
            CameraFrame, allowed_senders=acl.senders("camera frames"), max_age=5.0, auth=self.auth
        )
        self.requests = Receiver(
            PredictRequest, allowed_senders=acl.senders("predict query"), max_age=2.0, auth=self.auth
        )
        self._latest: dict[str, CameraFrame] = {}
        self._cond = threading.Condition()
        self._queries: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self.latencies: list[dict[str, float]] = []
        z = self._zenoh
        self._sub = session.declare_subscriber(self.keys.cameras, self._on_frame)
        self._qbl = session.declare_queryable(self.keys.predict, self._on_query)
        self._trigger_pub = session.declare_publisher(self.keys.trigger, priority=z.Priority.INTERACTIVE_HIGH)
        self._spawn(self._worker, "policy-worker")

    def _on_frame(self, sample: Any) -> None:
        msg = self.frames.accept(sample.payload.to_bytes())
        if msg is None:
            return
        with self._cond:
            prev = self._latest.get(msg.camera)
            if prev is None or msg.t_capture >= prev.t_capture:
                self._latest[msg.camera] = msg
            self._cond.notify_all()

    def _on_query(self, query: Any) -> None:
        self._queries.put(query)

    def _fresh_frames(self, not_before: float, max_age: float, deadline: float) -> dict[str, CameraFrame]:
        names = self.predictor.camera_names
        with self._cond:
            while True:
                stale = stale_frames(names, self._latest, not_before, time.time(), max_age)
                if not stale:
                    return {n: self._latest[n] for n in names}
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise PredictionError(
                        f"no fresh frames within {self.frame_timeout} s: {'; '.join(stale)}", "no_frames"
                    )
                self._cond.wait(min(remaining, 0.05))
                self.beat()  # a bounded wait inside the worker: still making progress

    def _worker(self) -> None:
        while not self._stop.is_set():
            self.beat()  # from the worker: a hung predictor stops the heartbeats
            try:
                query = self._queries.get(timeout=self.heartbeat_period)
            except queue.Empty:
                continue
            try:
                payload = query.payload
                if payload is None:
                    raise MessageError("decode", "empty predict request")
                req = self.requests.check(payload.to_bytes())
                self._trigger_pub.put(self.seq.encode(CaptureTrigger()))
                t0 = time.time()
                frames = self._fresh_frames(
                    req.stamp - self.frame_slack, req.max_frame_age, time.monotonic() + self.frame_timeout
                )
                frame_age = time.time() - max(f.t_capture for f in frames.values())
                pose, grip, t_pm, t_pol = self.predictor(frames, req)
                reply = PredictReply(
                    pose=np.asarray(pose, dtype=np.float64),
                    gripper_open=bool(grip),
                    frame_age=max(0.0, frame_age),
                    pointmap_time=t_pm,
                    policy_time=t_pol,
                    frame_seqs=np.array([frames[n].seq for n in self.predictor.camera_names], dtype=np.int64),
                )
                self.latencies.append(
                    {
                        "wait": time.time() - t0 - t_pm - t_pol,
                        "pointmap": t_pm,
                        "policy": t_pol,
                        "frame_age": frame_age,
                    }
                )
                self.beat(force=True)  # the heartbeat goes out before the reply (the target follows it)
                query.reply(self.keys.predict, self.seq.encode(reply))
            except Exception as exc:
                logger.warning("predict request failed: %s", exc)
                kind = exc.kind if isinstance(exc, PredictionError) else "policy_error"
                with contextlib.suppress(Exception):
                    query.reply_err(f"{kind}|{type(exc).__name__}: {exc}".encode())
            finally:
                del query


# ---- driver ----------------------------------------------------------------------------------------------


class DriverNode(Node):
    """Receives targets, heartbeats and e-stops; runs the servo loop; publishes state and motion status.

    Args:
        core: the driver core (owns the robot).
        estop_senders: names allowed to send e-stops (None: anyone who can reach the key).

    An e-stop is released only by the role that engaged it or by ``operator``; any other release is dropped
    and counted (``estops.dropped["release"]``). A latch engaged in this process (not by a message) is
    released only by ``operator``.
    """

    def __init__(
        self, session: Any, core: DriverCore, *, estop_senders: set[str] | None = None, **kw: Any
    ) -> None:
        super().__init__("driver", session, beat_from_worker=True, **kw)
        self.core = core
        safety = core.config.safety
        z = self._zenoh
        self.targets = Receiver(
            MotionTarget,
            allowed_senders=set(safety.allowed_senders),
            max_age=safety.max_target_age,
            auth=self.auth,
        )
        self.estops = Receiver(EStop, allowed_senders=estop_senders, max_age=5.0, auth=self.auth)
        self.estop_owner: str | None = None  # the role whose e-stop engaged the latch
        self.beats = Receiver(Heartbeat, max_age=safety.watchdog_timeout, auth=self.auth)
        self._state_pub = session.declare_publisher(
            self.keys.robot_state, congestion_control=z.CongestionControl.DROP
        )
        self._status_pub = session.declare_publisher(
            self.keys.status,
            priority=z.Priority.INTERACTIVE_HIGH,
            congestion_control=z.CongestionControl.BLOCK,
        )
        self._status_q: queue.SimpleQueue[MotionStatus] = queue.SimpleQueue()
        self._target_q: queue.SimpleQueue[MotionTarget] = queue.SimpleQueue()
        core.on_status = self._status_q.put
        core.on_state = self._publish_state
        self.state_errors = 0
        self._subs = [
            session.declare_subscriber(self.keys.target, self._on_target),
            session.declare_subscriber(self.keys.estop, self._on_estop),
            session.declare_subscriber(self.keys.heartbeats, self._on_heartbeat),
        ]
        self._spawn(self._target_worker, "driver-targets")
        self._spawn(self._status_worker, "driver-status")
        core.start()

    def _on_target(self, sample: Any) -> None:
        try:
            msg = self.targets.check(sample.payload.to_bytes())
        except MessageError as exc:
            logger.warning("dropped target message (%s): %s", exc.reason, exc)
            return
        self._target_q.put(msg)

    def _on_estop(self, sample: Any) -> None:
        msg = self.estops.accept(sample.payload.to_bytes())
        if msg is None:
            return
        if msg.engage:
            if not self.core.estop.engaged:
                self.estop_owner = msg.sender
            self.core.engage_estop(msg.reason or f"e-stop from {msg.sender}")
            return
        if not self.core.estop.engaged:
            return
        owner = self.estop_owner if self.estop_owner is not None else "this process"
        if msg.sender not in (self.estop_owner, OPERATOR_ROLE):
            self.estops.count_drop("release")
            logger.warning(
                "e-stop release from %r refused: only %s or %r may release it",
                msg.sender,
                owner,
                OPERATOR_ROLE,
            )
            return
        self.estop_owner = None
        self.core.release_estop()

    def _on_heartbeat(self, sample: Any) -> None:
        msg = self.beats.accept(sample.payload.to_bytes())
        if msg is None:
            return
        if msg.role != msg.sender:  # a heartbeat counts only for the role that (provably) sent it
            self.beats.count_drop("sender")
            return
        self.core.heartbeat(msg.role)

    def _target_worker(self) -> None:
        while not self._stop.is_set():
            try:
                target = self._target_q.get(timeout=0.1)
            except queue.Empty:
                continue
            self.core.submit(target)

    def _status_worker(self) -> None:
        while not self._stop.is_set():
            try:
                status = self._status_q.get(timeout=0.1)
            except queue.Empty:
                continue
            with contextlib.suppress(Exception):
                self._status_pub.put(self.seq.encode(status))

    def _publish_state(self, state: RobotState, mode: str) -> None:
        """Called by the servo loop: the state with the arm state, and the driver's heartbeat."""
        self.beat()
        arm = self.core.arm.status
        width = float(state.gripper.width)
        msg = RobotStateMsg(
            robot=self.core.robot.name,
            q=np.asarray(state.q, dtype=np.float64),
            qd=np.asarray(state.qd, dtype=np.float64),
            tcp_pose=np.asarray(state.tcp_pose, dtype=np.float64),
            gripper_open=bool(state.gripper.is_open),
            gripper_width=min(max(width, 0.0), 1.0) if math.isfinite(width) else 0.0,
            fault=bool(state.is_fault) or arm.state is ArmState.FAULT,
            mode=mode,
            arm_state=arm.label,
            arm_cause=arm.cause[:512],
        )
        try:
            self._state_pub.put(self.seq.encode(msg))
        except Exception as exc:
            self.state_errors += 1
            logger.debug("robot state not published: %s", exc)

    def close(self) -> None:
        self.core.close()
        super().close()


# ---- controller ------------------------------------------------------------------------------------------


class ControllerNode(Node):
    """The only node that sends robot commands: asks the policy for keyposes and sends them to the driver."""

    def __init__(self, session: Any, **kw: Any) -> None:
        super().__init__("controller", session, **kw)
        z = self._zenoh
        self._target_pub = session.declare_publisher(
            self.keys.target,
            priority=z.Priority.INTERACTIVE_HIGH,
            congestion_control=z.CongestionControl.BLOCK,
        )
        self._estop_pub = session.declare_publisher(self.keys.estop, priority=z.Priority.REAL_TIME)
        self.statuses = Receiver(
            MotionStatus, allowed_senders=acl.senders("motion status"), max_age=5.0, auth=self.auth
        )
        self.states = Receiver(
            RobotStateMsg, allowed_senders=acl.senders("robot state"), max_age=1.0, auth=self.auth
        )
        self.beats = Receiver(Heartbeat, max_age=5.0, auth=self.auth)
        self.replies = Receiver(PredictReply, allowed_senders=acl.senders("predict reply"), auth=self.auth)
        self.last_beat: dict[str, float] = {}  # role → monotonic time of its last valid heartbeat
        self.stalls = StallMonitor.shared()
        self._status_q: queue.SimpleQueue[MotionStatus] = queue.SimpleQueue()
        self._state: RobotStateMsg | None = None
        self._state_cond = threading.Condition()
        self._next_target = 0
        self._subs = [
            session.declare_subscriber(self.keys.status, self._on_status),
            session.declare_subscriber(self.keys.robot_state, self._on_state),
            session.declare_subscriber(self.keys.heartbeats, self._on_heartbeat),
        ]

    def _on_heartbeat(self, sample: Any) -> None:
        msg = self.beats.accept(sample.payload.to_bytes())
        if msg is None:
            return
        if msg.role != msg.sender:
            self.beats.count_drop("sender")
            return
        self.last_beat[msg.role] = time.monotonic()

    @property
    def last_state(self) -> RobotStateMsg | None:
        """The latest robot state message (None before the first)."""
        with self._state_cond:
            return self._state

    def silence(self, role: str) -> float:
        """Seconds since the last heartbeat of ``role`` (inf if none was ever received)."""
        t = self.last_beat.get(role)
        return math.inf if t is None else time.monotonic() - t

    def _why_no_answer(self, role: str, t0: float) -> tuple[str, str]:
        """``(kind, cause)`` for a wait on ``role`` that began at monotonic ``t0`` and got nothing."""
        stall = self.stalls.largest_gap(t0)
        quiet = self.silence(role)
        if stall > 0.5:
            return "stall", f"this process stood still for {stall:.1f} s during the wait (stopped or starved)"
        if quiet > 1.0:
            dead = "never" if math.isinf(quiet) else f"{quiet:.1f} s ago"
            return f"{role}_dead", f"the {role} node is silent (last heartbeat {dead}): dead or frozen"
        return f"{role}_timeout", f"the {role} node is alive (heartbeat {quiet:.2f} s ago) but did not answer"

    def _on_status(self, sample: Any) -> None:
        msg = self.statuses.accept(sample.payload.to_bytes())
        if msg is not None:
            self._status_q.put(msg)

    def _on_state(self, sample: Any) -> None:
        msg = self.states.accept(sample.payload.to_bytes())
        if msg is not None:
            with self._state_cond:
                self._state = msg
                self._state_cond.notify_all()

    def wait_state(self, *, newer_than: float = 0.0, timeout: float = 3.0) -> RobotStateMsg:
        """The latest robot state stamped after ``newer_than`` (``time.time()``); raises TimeoutError."""
        t0 = time.monotonic()
        deadline = t0 + timeout
        with self._state_cond:
            while self._state is None or self._state.stamp <= newer_than:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    _, cause = self._why_no_answer("driver", t0)
                    raise TimeoutError(
                        f"no robot state from the driver after {time.monotonic() - t0:.1f} s "
                        f"(timeout {timeout} s): {cause}"
                    )
                self._state_cond.wait(min(remaining, 0.1))
            return self._state

    def predict(self, request: PredictRequest, timeout: float = 30.0) -> PredictReply:
        """Ask the policy node; raises PredictionError on an error reply or no reply within ``timeout``."""
        payload = self.seq.encode(request)
        t0 = time.monotonic()
        replies = self.session.get(self.keys.predict, payload=payload, timeout=timeout)
        errors = []
        kind = "policy_error"
        for r in replies:
            if r.ok is not None:
                try:
                    msg: PredictReply = self.replies.check(r.ok.payload.to_bytes())
                except MessageError as exc:
                    errors.append(f"invalid reply ({exc.reason}): {exc}")
                    continue
                return msg
            text = r.err.payload.to_bytes().decode("utf-8", "replace")
            head, sep, rest = text.partition("|")
            if sep and head.isidentifier():
                kind, text = head, rest
            errors.append(text)
        if errors:
            raise PredictionError("; ".join(errors), kind)
        kind, cause = self._why_no_answer("policy", t0)
        raise PredictionError(
            f"no reply from the policy after {time.monotonic() - t0:.1f} s (timeout {timeout} s): {cause}",
            kind,
        )

    def send_target(
        self, pose: NDArray[np.float64], gripper_open: bool, *, max_linear_velocity: float = 0.0
    ) -> int:
        """Publish a keypose target; returns its id."""
        self._next_target += 1
        msg = MotionTarget(
            target_id=self._next_target,
            pose=np.asarray(pose, dtype=np.float64),
            gripper_open=bool(gripper_open),
            max_linear_velocity=max_linear_velocity,
        )
        self._target_pub.put(self.seq.encode(msg))
        return self._next_target

    def wait_status(self, target_id: int, states: set[str], timeout: float) -> MotionStatus:
        """First status of ``target_id`` in ``states`` (or ``refused``/``holding``/``fault``/``estopped``)."""
        t0 = time.monotonic()
        deadline = t0 + timeout
        terminal = states | {"refused", "holding", "fault", "estopped"}
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                _, cause = self._why_no_answer("driver", t0)
                raise TimeoutError(
                    f"target {target_id}: no status in {sorted(states)} after {time.monotonic() - t0:.1f} s "
                    f"(timeout {timeout} s): {cause}"
                )
            try:
                st = self._status_q.get(timeout=min(remaining, 0.1))
            except queue.Empty:
                continue
            if st.target_id in (target_id, -1) and st.state in terminal:
                return st

    def estop(self, engage: bool = True, reason: str = "") -> None:
        """Publish an e-stop (or its release)."""
        self._estop_pub.put(self.seq.encode(EStop(engage=engage, reason=reason)))

    def drain_statuses(self) -> None:
        """Forget queued statuses (before a new episode)."""
        with contextlib.suppress(queue.Empty):
            while True:
                self._status_q.get_nowait()
