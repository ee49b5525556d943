"""Rerun recordings of a run: camera images, point clouds, keypose targets, planned paths, the TCP track.

The recorder is a Zenoh observer: it subscribes to the camera frames, robot state, targets and motion status
of a deployment (it never publishes), so it records an embedded run and a multi-machine run alike. Logging
happens on its own thread; the Zenoh callbacks only queue the validated messages. Open the file with
``rerun FILE.rrd``.

Entities: ``cameras/{name}/rgb`` and ``.../depth`` (images), ``world/points/{name}`` (coloured points,
subsampled), ``world/targets`` (keypose positions), ``world/plan`` (the straight segment from the TCP to
each accepted target), ``world/tcp`` (the TCP track), ``status`` (text log).
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
from pathlib import Path
from typing import Any

import numpy as np

from metadp_deploy._optional import require_package
from metadp_deploy.runtime.messages import (
    CameraFrame,
    Keys,
    Message,
    MotionStatus,
    MotionTarget,
    Receiver,
    RobotStateMsg,
)

logger = logging.getLogger(__name__)

__all__ = ["RerunRecorder"]


class RerunRecorder:
    """Writes a ``.rrd`` file (atomically: to a temporary name, renamed on :meth:`close`).

    Args:
        path: the output file.
        max_points: points per camera and frame in the recording.
    """

    def __init__(self, path: Path, *, max_points: int = 20000) -> None:
        self._rr = require_package("rerun", extra="viz", dist_name="rerun-sdk")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.tmp")
        self.rec = self._rr.RecordingStream("metadp-deploy")
        self.rec.save(str(self._tmp))
        self.max_points = max_points
        self._q: queue.SimpleQueue[Message | None] = queue.SimpleQueue()
        self._rx: dict[str, Receiver] = {
            "frame": Receiver(CameraFrame, allowed_senders={"camera"}),
            "state": Receiver(RobotStateMsg, allowed_senders={"driver"}),
            "target": Receiver(MotionTarget, allowed_senders={"controller"}),
            "status": Receiver(MotionStatus, allowed_senders={"driver"}),
        }
        self._subs: list[Any] = []
        self._tcp = np.empty((0, 3))
        self._targets: dict[int, MotionTarget] = {}
        self._last_tcp: np.ndarray | None = None
        self._thread = threading.Thread(target=self._worker, name="rerun-recorder", daemon=True)
        self._thread.start()
        self._closed = False

    def attach(self, session: Any, keys: Keys) -> None:
        """Subscribe to a deployment through ``session``."""
        for key, kind in (
            (keys.cameras, "frame"),
            (keys.robot_state, "state"),
            (keys.target, "target"),
            (keys.status, "status"),
        ):
            rx = self._rx[kind]

            def cb(sample: Any, rx: Receiver = rx) -> None:
                msg = rx.accept(sample.payload.to_bytes())
                if msg is not None:
                    self._q.put(msg)

            self._subs.append(session.declare_subscriber(key, cb))

    def _worker(self) -> None:
        while True:
            msg = self._q.get()
            if msg is None:
                return
            try:
                self._log(msg)
            except Exception:
                logger.exception("recording failed for a %s message", type(msg).__name__)

    def _log(self, msg: Message) -> None:
        rr, rec = self._rr, self.rec
        rec.set_time("wall", timestamp=msg.stamp)
        if isinstance(msg, CameraFrame):
            from metadp_deploy.pointcloud import depth_to_points

            base = f"cameras/{msg.camera}"
            rec.log(f"{base}/rgb", rr.Image(msg.rgb))
            meter = 1.0 / msg.depth_scale
            rec.log(f"{base}/depth", rr.DepthImage(msg.depth, meter=meter))
            cloud = depth_to_points(
                msg.depth, msg.K, msg.T_world_cam, msg.depth_scale, max_depth=3.0, rgb=msg.rgb
            )
            n = len(cloud)
            if n:
                step = max(1, n // self.max_points)
                colors = cloud.colors[::step] if cloud.colors is not None else None
                rec.log(
                    f"world/points/{msg.camera}",
                    rr.Points3D(cloud.points[::step], colors=colors, radii=0.002),
                )
        elif isinstance(msg, RobotStateMsg):
            p = msg.tcp_pose[:3]
            self._last_tcp = p.copy()
            self._tcp = np.vstack([self._tcp, p[None]])[-5000:]
            rec.log("world/tcp", rr.LineStrips3D([self._tcp], radii=0.001))
        elif isinstance(msg, MotionTarget):
            self._targets[msg.target_id] = msg
            rec.log(
                "world/targets",
                rr.Points3D([msg.pose[:3]], radii=0.008, labels=[f"target {msg.target_id}"]),
            )
            rec.log(
                "world/target_pose",
                rr.Transform3D(translation=msg.pose[:3], quaternion=rr.Quaternion(xyzw=msg.pose[3:])),
            )
        elif isinstance(msg, MotionStatus):
            rec.log("status", rr.TextLog(f"target {msg.target_id}: {msg.state} {msg.reason}"))
            tgt = self._targets.get(msg.target_id)
            if msg.state == "accepted" and tgt is not None and self._last_tcp is not None:
                rec.log(
                    "world/plan", rr.LineStrips3D([np.stack([self._last_tcp, tgt.pose[:3]])], radii=0.002)
                )

    def close(self) -> None:
        """Flush and move the file into place."""
        if self._closed:
            return
        self._closed = True
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        self._q.put(None)
        self._thread.join(timeout=30)
        self.rec.flush()
        with contextlib.suppress(Exception):
            self.rec.disconnect()
        if self._tmp.exists():
            self._tmp.replace(self.path)
