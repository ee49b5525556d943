"""The episode runner: meta-label schedule, keypose loop, stop on success or after ``max_keyposes``.

Each step: read the robot state, ask the policy node for the next keypose with the stage's meta label, send
it to the driver, wait until it arrived (or was refused / the arm holds), log the timings, then ask the
success oracle (the twin's; a real robot has none and runs to ``max_keyposes`` or a stop).

Every episode ends with an outcome class (:attr:`EpisodeResult.outcome`): ``success`` (the oracle says so),
``failure`` (``max_keyposes`` reached without success), or ``fault:<kind>`` when a step failed:

- ``fault:<arm fault>`` (``tracking``, ``protective_stop``, ``program_ended``, ``link_lost``, ``estop``,
  ``emergency_stop``, ``driver_error``): the driver reports the arm in ``FAULT``;
- ``fault:watchdog``, ``fault:gripper``: the arm holds (``HOLDING``);
- ``fault:policy_timeout``, ``fault:policy_dead``, ``fault:stall``, ``fault:no_frames``,
  ``fault:policy_error``: no keypose came (slow policy, dead or frozen policy node, this process stalled,
  stale camera frames);
- ``fault:driver_timeout``, ``fault:driver_dead``: no state or status from the driver;
- ``fault:runtime_error``: anything else (the exception text is in ``error``).

A target refused by the checks on the target itself (workspace, IK, speeds, age) is counted as a step and the
same meta label is asked again; a refusal because of the arm's state ends the episode with that state.

On the twin the runner can also compare each predicted keypose with the scripted expert's for the same
stage from the same scene state (``reference``): the keypose error that says how far a policy is from
succeeding when its success rate is still zero. It also records the twin's ground truth after every keypose
(``ground_truth``, twin-only: never an input of the policy or the driver) and, at the episode's end, the
task's diagnosis of that trace (``diagnose``): the failure analysis of ``eval --report``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.data.labels import LabelSchedule
from metadp_deploy.runtime.driver import pose_error
from metadp_deploy.runtime.messages import PredictRequest
from metadp_deploy.runtime.nodes import ControllerNode, PredictionError

logger = logging.getLogger(__name__)

__all__ = ["EpisodeConfig", "EpisodeResult", "EpisodeRunner", "StepLog", "outcome_of"]

#: Refusal reasons that are about the target (the policy may do better on the next try).
TARGET_REFUSALS = frozenset(
    {"workspace", "speed", "plan", "duration", "ik", "joint_speed", "joint_acceleration", "stale", "sender"}
)


def outcome_of(state: str, reason: str) -> str:
    """The episode outcome for a step that ended in driver status ``state`` with ``reason``.

    Reasons from the driver start with the arm label (``"fault:tracking: …"``, ``"holding:watchdog: …"``); a
    refusal's with its code (``"state: fault:protective_stop: …"``, ``"estop: …"``, ``"watchdog: …"``).
    """
    text = reason
    if state == "refused":
        code, _, text = reason.partition(": ")
        if code == "estop":
            return "fault:estop"
        if code != "state":
            return f"fault:{code}" if code else "fault:refused"
    if state == "estopped":
        return "fault:estop"
    head = text.split(": ", 1)[0]
    if head.startswith("fault:"):
        return head
    if head.startswith("holding:"):
        return "fault:" + head.split(":", 1)[1]
    if head == "moving":
        return "fault:busy"
    return f"fault:{state}"


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """Episode settings.

    Attributes:
        max_keyposes: stop after this many keyposes (the paper's evaluation uses 25).
        steps: denoising steps (0: the checkpoint's default).
        samples: keyposes the policy samples per step, of which it returns the consensus (0: the policy
            node's default, ``runtime.predictor.DEFAULT_SAMPLES``; 1: a single sample).
        predict_timeout: longest wait for the policy, s.
        motion_timeout: longest wait for a motion (including the gripper), s.
        max_frame_age: frames older than this are not used by the policy, s.
    """

    max_keyposes: int = 25
    steps: int = 0
    samples: int = 0
    predict_timeout: float = 120.0
    motion_timeout: float = 60.0
    max_frame_age: float = 2.0


@dataclasses.dataclass
class StepLog:
    """One keypose step. Times in seconds, errors in metres / radians.

    ``position_error``/``orientation_error`` are the arm's final error against the target;
    ``expert_position_error``/``expert_orientation_error`` the target's distance from the expert's keypose
    for the same stage (NaN without a reference). ``truth``: the twin's ground truth after the step (twin
    only, for the failure analysis). ``signals``: what the robot measured after the keypose arrived
    (:data:`metadp_deploy.data.labels.SIGNALS`, read at the next step); ``recovery``: the recovery rule
    that fired on them (``""``: none). ``approach``: the approach rule that shaped the target (``""``:
    none); then ``target`` is what was sent and ``predicted`` the policy's keypose (the expert errors are
    the policy's: measured on ``predicted``).
    """

    step: int
    meta_label: str
    status: str
    reason: str = ""
    frame_age: float = 0.0
    pointmap_time: float = 0.0
    policy_time: float = 0.0
    predict_rtt: float = 0.0
    plan_time: float = 0.0
    motion_time: float = 0.0
    position_error: float = 0.0
    orientation_error: float = 0.0
    target: list[float] = dataclasses.field(default_factory=list)
    gripper_open: bool = True
    expert_position_error: float = math.nan
    expert_orientation_error: float = math.nan
    truth: dict[str, float] | None = None
    signals: dict[str, float] = dataclasses.field(default_factory=dict)
    recovery: str = ""
    approach: str = ""
    predicted: list[float] | None = None


@dataclasses.dataclass
class EpisodeResult:
    """What an episode did."""

    seed: int
    success: bool
    steps: int
    logs: list[StepLog]
    error: str | None = None
    duration: float = 0.0
    outcome: str = ""
    diagnosis: dict[str, Any] | None = None
    frames: list[NDArray[np.uint8]] = dataclasses.field(default_factory=list, repr=False)

    @property
    def cause(self) -> str:
        """Why the episode ended: ``success``; ``hold or refusal`` for a ``fault:*`` outcome (its kind is in
        :attr:`outcome`); for ``failure`` the twin's diagnosis (``sim.diagnosis.CAUSES``) or, without one,
        ``ran out of keyposes``."""
        if self.outcome == "success":
            return "success"
        if self.outcome.startswith("fault:"):
            return "hold or refusal"
        if self.diagnosis is not None:
            return str(self.diagnosis["cause"])
        return "ran out of keyposes"

    @property
    def reason(self) -> str:
        """One line saying why a failed episode failed (``""`` for a success)."""
        if self.outcome == "success":
            return ""
        if self.outcome.startswith("fault:"):
            return f"{self.outcome}: {self.error}" if self.error else self.outcome
        detail = self.diagnosis.get("detail", "") if self.diagnosis is not None else ""
        text = f"{self.cause} after {self.steps} keyposes"
        return f"{text} ({detail})" if detail else text

    def latencies(self) -> dict[str, float]:
        """Median per-stage latencies over the steps, seconds."""
        out: dict[str, float] = {}
        for key in ("frame_age", "pointmap_time", "policy_time", "predict_rtt", "plan_time", "motion_time"):
            vals = [getattr(s, key) for s in self.logs if s.status == "arrived" or key != "motion_time"]
            out[key] = float(np.median(vals)) if vals else 0.0
        return out

    def expert_errors(self) -> dict[str, list[float]]:
        """Per meta label, the position errors (m) of the predicted keyposes against the expert's."""
        out: dict[str, list[float]] = {}
        for s in self.logs:
            if not math.isnan(s.expert_position_error):
                out.setdefault(s.meta_label, []).append(s.expert_position_error)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "outcome": self.outcome,
            "success": self.success,
            "steps": self.steps,
            "error": self.error,
            "duration": self.duration,
            "cause": self.cause,
            "reason": self.reason,
            "diagnosis": None if self.diagnosis is None else _jsonable(self.diagnosis),
            "latencies": self.latencies(),
            "log": [_jsonable(dataclasses.asdict(s)) for s in self.logs],
        }


def _signals(log: StepLog, state: Any, z_before: float) -> dict[str, float]:
    """The recovery signals after ``log``'s keypose arrived, from the robot's state (metres)."""
    z = float(state.tcp_pose[2])
    return {
        "gripper_width": float(state.gripper_width),
        "tcp_z": z,
        "descent": z_before - z,
        "z_error": z - float(log.target[2]) if log.target else math.nan,
        "position_error": log.position_error,
    }


def _jsonable(row: dict[str, Any]) -> dict[str, Any]:
    """NaN → None (JSON has no NaN), also inside nested tables."""
    return {k: _plain(v) for k, v in row.items()}


def _plain(v: Any) -> Any:
    if isinstance(v, float) and math.isnan(v):
        return None
    if isinstance(v, dict):
        return _jsonable(v)
    return v


class EpisodeRunner:
    """Runs episodes through a :class:`ControllerNode`.

    Args:
        controller: the controller node (talks to the policy and driver nodes).
        label_at: meta label of stage ``n`` (the task's schedule; cyclic schedules repeat).
        instruction: the language goal.
        success: the success oracle (None: no oracle, run to ``max_keyposes``).
        config: episode settings.
        on_step: called after each step (e.g. to record it).
        reference: the expert's ``(7,)`` keypose for stage ``n`` from the current scene (None when it has
            none); each prediction's distance from it is logged.
        ground_truth: twin only: the task's ground truth (``Task.ground_truth``), read after every keypose
            into :attr:`StepLog.truth`; never given to the policy or the driver.
        diagnose: twin only: ``diagnose(trace, success)`` (``Task.diagnose``) at the episode's end, over the
            non-empty ground-truth trace; its ``to_dict()`` becomes :attr:`EpisodeResult.diagnosis`.
        recovery: the task's schedule whose :class:`~metadp_deploy.data.labels.Recovery` rules are followed
            after every arrival, on signals the robot measures (None: the schedule only advances). Its
            stages must be those ``label_at`` gives.
        approach: the task's schedule whose :class:`~metadp_deploy.data.labels.ApproachRule` rules shape the
            targets (a stage's keypose keeps parts of the TCP pose it starts from, as the robot measures it;
            None: the policy's keypose is sent as it is).
    """

    def __init__(
        self,
        controller: ControllerNode,
        label_at: Callable[[int], str],
        instruction: str,
        *,
        success: Callable[[], bool] | None = None,
        config: EpisodeConfig | None = None,
        on_step: Callable[[StepLog], None] | None = None,
        reference: Callable[[int], NDArray[np.float64] | None] | None = None,
        ground_truth: Callable[[], dict[str, float] | None] | None = None,
        diagnose: Callable[[list[dict[str, float]], bool], Any] | None = None,
        recovery: LabelSchedule | None = None,
        approach: LabelSchedule | None = None,
    ) -> None:
        self.recovery = recovery
        self.approach = approach
        self.reference = reference
        self.ground_truth = ground_truth
        self.diagnose = diagnose
        self.controller = controller
        self.label_at = label_at
        self.instruction = instruction
        self.success = success
        self.config = config or EpisodeConfig()
        self.on_step = on_step

    def _follow_rules(self, seed: int, log: StepLog, stage: int, retries: int) -> tuple[int, int]:
        """The stage after ``log``'s arrival (``stage`` is the next one) and the retries used so far."""
        sched = self.recovery
        if sched is None:
            return stage, retries
        for rule in sched.recovery.rules:
            if rule.after != log.meta_label or not rule.fires(log.signals):
                continue
            text = rule.describe(log.signals)
            if retries >= sched.recovery.max_retries:
                logger.info("episode %d: %s — not followed: %d retries used", seed, text, retries)
                log.recovery = f"not followed (cap {sched.recovery.max_retries}): {text}"
                return stage, retries
            logger.info("episode %d: recovery %s", seed, text)
            log.recovery = text
            return sched.stage_of(rule.go_to, stage - 1), retries + 1
        return stage, retries

    def run(self, seed: int) -> EpisodeResult:
        """One episode (the scene must have been reset). Never raises: every failure is an outcome."""
        t_start = time.monotonic()
        try:
            return self._run(seed)
        except Exception as exc:  # a bug or an unexpected error still ends the episode cleanly
            logger.exception("episode %d: runtime error", seed)
            return EpisodeResult(
                seed=seed,
                success=False,
                steps=0,
                logs=[],
                error=f"{type(exc).__name__}: {exc}",
                duration=time.monotonic() - t_start,
                outcome="fault:runtime_error",
            )

    def _run(self, seed: int) -> EpisodeResult:
        cfg = self.config
        ctl = self.controller
        ctl.drain_statuses()
        logs: list[StepLog] = []
        t_start = time.monotonic()
        error: str | None = None
        outcome = ""
        success = False
        t_arrived = time.time()
        stage = 0  # advances when a keypose is reached (a refused one is retried with the same label)
        arrived: StepLog | None = None  # the last step whose keypose arrived, until its signals are read
        z_before = math.nan  # TCP height at the arrival before that one (or the episode's start)
        retries = 0
        for step in range(cfg.max_keyposes):
            label = self.label_at(stage)
            try:
                state = ctl.wait_state(newer_than=t_arrived, timeout=5.0)
                if math.isnan(z_before):
                    z_before = float(state.tcp_pose[2])
                if arrived is not None:  # what the robot measures after the last arrival; recovery rules
                    arrived.signals = _signals(arrived, state, z_before)
                    z_before = float(state.tcp_pose[2])
                    stage, retries = self._follow_rules(seed, arrived, stage, retries)
                    arrived = None
                    label = self.label_at(stage)
                req = PredictRequest(
                    meta_label=label,
                    instruction=self.instruction,
                    ee_pose=state.tcp_pose.copy(),
                    ee_open=1.0 if state.gripper_open else 0.0,
                    steps=cfg.steps,
                    seed=seed * 1000 + step,
                    max_frame_age=cfg.max_frame_age,
                    samples=cfg.samples,
                )
                t0 = time.perf_counter()
                reply = ctl.predict(req, timeout=cfg.predict_timeout)
                rtt = time.perf_counter() - t0
            except PredictionError as exc:
                error = f"step {step}: {exc}"
                outcome = f"fault:{exc.kind}"
                logger.warning("episode %d: %s", seed, error)
                logs.append(StepLog(step=step, meta_label=label, status="no_keypose", reason=str(exc)))
                break
            except TimeoutError as exc:
                error = f"step {step}: {exc}"
                last = ctl.last_state
                if last is not None and last.arm_state.startswith("fault:"):
                    outcome = last.arm_state
                else:
                    kind, _ = ctl._why_no_answer("driver", time.monotonic() - 5.0)
                    outcome = f"fault:{kind}"
                logger.warning("episode %d: %s", seed, error)
                logs.append(StepLog(step=step, meta_label=label, status="no_state", reason=str(exc)))
                break
            if state.arm_state not in ("", "idle"):
                error = f"step {step}: the arm is {state.arm_state}: {state.arm_cause}"
                outcome = (
                    state.arm_state if state.arm_state.startswith("fault:") else f"fault:{state.arm_state}"
                )
                logs.append(StepLog(step=step, meta_label=label, status="not_ready", reason=error))
                break
            ref = self.reference(stage) if self.reference is not None else None
            rule = self.approach.approach_for(label) if self.approach is not None else None
            pose = reply.pose
            if rule is not None:  # from the TCP pose the robot measures where the previous stage arrived
                pose = rule.apply(reply.pose, state.tcp_pose)
                logger.debug("episode %d step %d: approach: %s", seed, step, rule.describe())
            tid = ctl.send_target(pose, reply.gripper_open)
            log = StepLog(
                step=step,
                meta_label=label,
                status="sent",
                frame_age=reply.frame_age,
                pointmap_time=reply.pointmap_time,
                policy_time=reply.policy_time,
                predict_rtt=rtt,
                target=pose.tolist(),
                gripper_open=reply.gripper_open,
                approach=rule.describe() if rule is not None else "",
                predicted=reply.pose.tolist() if rule is not None else None,
            )
            if ref is not None:
                log.expert_position_error, log.expert_orientation_error = pose_error(reply.pose, ref)
            try:
                st = ctl.wait_status(tid, {"arrived"}, timeout=cfg.motion_timeout)
            except TimeoutError as exc:
                log.status, log.reason = "timeout", str(exc)
                logs.append(log)
                error = f"step {step}: {exc}"
                outcome = "fault:motion_timeout"
                break
            log.status = st.state
            log.reason = st.reason
            log.plan_time = st.plan_time
            log.motion_time = st.motion_time
            log.position_error = float(st.pose_error[0])
            log.orientation_error = float(st.pose_error[1])
            t_arrived = time.time()
            if st.state == "arrived":
                stage += 1
                arrived = log
            if self.ground_truth is not None:
                log.truth = self.ground_truth()
            logs.append(log)
            if self.on_step is not None:
                self.on_step(log)
            if st.state == "arrived":
                logger.info(
                    "episode %d step %d [%s]: arrived (policy %.0f ms, plan %.1f ms, motion %.2f s, final "
                    "position error %.1f mm)",
                    seed,
                    step,
                    label,
                    1e3 * reply.policy_time,
                    1e3 * st.plan_time,
                    st.motion_time,
                    1e3 * log.position_error,
                )
            else:  # a refusal or a hold: its reason, once (the driver logs it at debug level only)
                logger.warning("episode %d step %d [%s]: %s: %s", seed, step, label, st.state, st.reason)
            if st.state in ("holding", "fault", "estopped"):
                error = f"step {step}: arm {st.state}: {st.reason}"
                outcome = outcome_of(st.state, st.reason)
                break
            if st.state == "refused" and st.reason.partition(": ")[0] not in TARGET_REFUSALS:
                error = f"step {step}: refused: {st.reason}"
                outcome = outcome_of(st.state, st.reason)
                break
            if self.success is not None and self.success():
                success = True
                break
        if not outcome:
            outcome = "success" if success else "failure"
        diagnosis = None
        measured = [s for s in logs if s.truth is not None]
        if self.diagnose is not None and measured:
            found = self.diagnose([s.truth for s in measured if s.truth is not None], success)
            diagnosis = None if found is None else found.to_dict()
            if diagnosis is not None and 0 <= diagnosis.get("at", -1) < len(measured):
                diagnosis["label"] = measured[diagnosis["at"]].meta_label  # the stage it went wrong in
        return EpisodeResult(
            seed=seed,
            success=success,
            steps=len(logs),
            logs=logs,
            error=error,
            duration=time.monotonic() - t_start,
            outcome=outcome,
            diagnosis=diagnosis,
        )
