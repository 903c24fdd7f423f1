"""The system's outputs on live ROS 2 topics (`workbench run --out ros2`), for the machine's controller and its
collision avoidance, each with the input frame's stamp and in the machine's base frame:

- `POSES_TOPIC` (geometry_msgs/PoseArray): the ranked poses, best first; each pose's z axis is the strike direction.
- `SCORES_TOPIC` (sensor_msgs/PointCloud2 used as a table, one float64 point per pose in the PoseArray's order):
  fields `SCORE_FIELDS`: the position, the rank, the score, the five criteria normalised (`CRITERIA` of
  pipeline/prioritisation.py) and raw (`RAW_CRITERIA`: metres, frames, cubic metres, metres, metres), the track,
  the rock and `from_image` (1 for a pose of the image branch's rocks).
- `CLOUD_TOPIC` (sensor_msgs/PointCloud2, float32 x y z): the robot-free cloud.
- `STATUS_TOPIC` (diagnostic_msgs/DiagnosticArray), every frame and at least once a second: the pipeline's status
  (frames, rate, drops, latency, the last frame's warnings) and, with a live source, one status per input stream
  (OK, WARN while lagging, STALE once stopped).

QoS: the poses, scores and cloud are reliable and volatile with keep-last histories (10, 10, 2), which a subscriber
with rclcpp's default QoS (reliable) and a best-effort one both match, and which never block the pipeline; the
status is reliable and transient-local (keep last 1), so a monitor started later gets the last status at once.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from pipeline.frames import Frame, Result
from pipeline.prioritisation import CRITERIA, RAW_CRITERIA
from workbench.live.loop import STEADY_WARMUP
from workbench.ros import messages as m
from workbench.ros.dds import Participant, QosProfile
from workbench.sinks.bag import CLOUD_TOPIC, POSES_TOPIC, output_arrays

SCORES_TOPIC = "/workbench/pose_scores"
STATUS_TOPIC = "/workbench/status"
SCORE_FIELDS = ("x", "y", "z", "rank", "score", *CRITERIA, *RAW_CRITERIA, "track_id", "rock_id", "from_image")
POSES_QOS = QosProfile(reliable=True, depth=10)
CLOUD_QOS = QosProfile(reliable=True, depth=2)
STATUS_QOS = QosProfile(reliable=True, depth=1, transient_local=True)
STATUS_PERIOD_S = 1.0
OK, WARN, ERROR, STALE = 0, 1, 2, 3  # diagnostic_msgs/DiagnosticStatus levels


class Ros2Sink:
    """Publishes each step's outputs (see the module doc): an observer for the live loop, like `BagSink`.

    `stamp_ns(frame)` gives the input stamp; with a live `source` (one that has `arrived_s(index)`, when the
    frame's last message arrived, and `streams`, its inputs' health) the latency from a frame's arrival to the
    publication of its outputs is measured (`latency_s`) and the inputs' health is in the status.
    """

    def __init__(
        self,
        participant: Participant,
        base_frame: str,
        stamp_ns: Callable[[Frame], int],
        source: object | None = None,
    ) -> None:
        self.base_frame = base_frame
        self.stamp_ns = stamp_ns
        self.source = source
        self.factory = m.MessageFactory(ros1=False)
        self.poses = participant.writer(POSES_TOPIC, m.POSE_ARRAY, POSES_QOS)
        self.scores = participant.writer(SCORES_TOPIC, m.POINT_CLOUD2, POSES_QOS)
        self.cloud = participant.writer(CLOUD_TOPIC, m.POINT_CLOUD2, CLOUD_QOS)
        self.status = participant.writer(STATUS_TOPIC, m.DIAGNOSTIC_ARRAY, STATUS_QOS)
        self.frames = 0
        self.latency_s: list[float] = []
        self._published_at: deque[float] = deque(maxlen=11)  # for the rate over the last 10 frames
        self._last: tuple[int, list[str]] = (0, [])  # the last frame's stamp and warnings
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._publish_status_periodically, name="ros2-status", daemon=True)
        self._thread.start()

    def log_frame(self, frame: Frame, result: Result) -> None:
        stamp = int(self.stamp_ns(frame))
        f = self.factory
        poses, positions, rotations, cloud_base = output_arrays(result)
        columns = {"x": positions[:, 0], "y": positions[:, 1], "z": positions[:, 2]}
        columns |= {"rank": [p.rank for p in poses], "score": [p.score for p in poses]}
        criteria = np.array([p.criteria for p in poses], np.float64).reshape(-1, len(CRITERIA))
        raw = np.array([p.raw_criteria for p in poses], np.float64).reshape(-1, len(RAW_CRITERIA))
        columns |= {name: criteria[:, j] for j, name in enumerate(CRITERIA)}
        columns |= {name: raw[:, j] for j, name in enumerate(RAW_CRITERIA)}
        columns |= {"track_id": [p.track_id for p in poses], "rock_id": [p.pose.proto.rock_id for p in poses]}
        columns["from_image"] = [float(p.pose.proto.source == "img") for p in poses]
        self.poses.publish(f.pose_array(stamp, self.base_frame, positions, rotations))
        self.scores.publish(f.point_table(stamp, self.base_frame, columns))
        self.cloud.publish(f.point_cloud(stamp, self.base_frame, cloud_base))
        now = time.monotonic()
        with self._lock:
            if (arrived := getattr(self.source, "arrived_s", None)) is not None:
                self.latency_s.append(now - arrived(frame.index))
            self.frames += 1
            self._published_at.append(now)
            self._last = (stamp, list(result.warnings))
        self._publish_status()

    def _statuses(self) -> list[tuple[int, str, str, dict[str, str]]]:
        with self._lock:
            stamp, warnings = self._last
            times = list(self._published_at)
            latency = list(self.latency_s[-50:])
            frames = self.frames
        rate = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 and times[-1] > times[0] else 0.0
        values = {"frames": str(frames), "rate_hz": f"{rate:.2f}", "last_stamp_ns": str(stamp)}
        if latency:
            values["latency_p50_ms"] = f"{np.median(latency) * 1e3:.1f}"
        stats = getattr(self.source, "stats", None)
        if stats is not None and hasattr(stats, "dropped"):
            values["dropped"] = str(stats.dropped)
            values["skipped"] = str(sum(stats.bag.skipped.values()))
        streams = list(getattr(self.source, "streams", {}).values())
        if stopped := [h.name for h in streams if h.state == "stopped"]:
            level, message = WARN, f"inputs stopped: {', '.join(stopped)}"
        elif warnings:
            level, message = WARN, "; ".join(warnings)
        else:
            level, message = OK, "running"
        statuses = [(level, "workbench: pipeline", message, values)]
        for health in streams:
            stream_level = {"ok": OK, "lagging": WARN, "stopped": STALE}.get(health.state, WARN)
            silent = time.monotonic() - health.last_arrival_s if health.last_arrival_s is not None else float("inf")
            stream_values = {"topic": health.topic, "messages": str(health.messages), "silent_s": f"{silent:.2f}"}
            stream_values["lag_s"] = f"{health.lag_s:.3f}"
            statuses.append((stream_level, f"workbench: input {health.name}", health.state, stream_values))
        return statuses

    def _publish_status(self) -> None:
        self.status.publish(self.factory.diagnostics(time.time_ns(), self._statuses()))

    def _publish_status_periodically(self) -> None:
        while not self._stop.wait(STATUS_PERIOD_S):
            self._publish_status()

    def summary_lines(self) -> list[str]:
        out = [f"ROS 2 outputs: {self.frames} frames published on {POSES_TOPIC}, {SCORES_TOPIC}, {CLOUD_TOPIC}"]
        # Left out like the loop's steady rate leaves them out: the first steps compile the kernels.
        if len(self.latency_s) > STEADY_WARMUP:
            ms = np.asarray(self.latency_s[STEADY_WARMUP:]) * 1e3
            out.append(
                "latency from a frame's last input message to its outputs' publication, after the first "
                f"{STEADY_WARMUP} frames: median {np.median(ms):.1f} ms, p95 {np.percentile(ms, 95):.1f} ms "
                f"({len(ms)} frames)"
            )
        return out

    def close(self) -> None:
        """Stop the periodic status; publish a last one. Safe to call twice."""
        if not self._stop.is_set():
            self._stop.set()
            self._thread.join(timeout=2.0)
            self._publish_status()
