"""What the app drives, without viser: the live parameter store, the tunable parameters, and the keypoint session.

Every change builds new objects (`dataclasses.replace`, `from_dict`); nothing a running pipeline holds is mutated.
Callbacks run on viser's thread pool, so each object guards its state with a lock.
"""

from __future__ import annotations

import queue
import threading
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import yaml

from pipeline.calibration import (
    CameraCalibration,
    Keypoint,
    KeypointModel,
    Requirement,
    Solve,
    calibrate_joint_offsets,
    calibrate_p_aux,
    keypoint_arrays,
    keypoints_from_csv,
    keypoints_to_csv,
    refine_jointly,
    reprojection_errors,
    rms,
    robot_silhouette,
    step_requirements,
)
from pipeline.config import (
    ConfigError,
    PipelineParams,
    RobotCalibration,
    to_dict,
    with_value,
)
from pipeline.robot import Robot


class ParamStore:
    """The parameters the running pipeline reads each frame (`get`, the `params` callable of the live loop).

    `set_value` validates a change at once as a parameters file would (`from_dict`: types, the stages' own checks)
    and against the tunable's range; a refused change leaves the parameters as they are and returns the message.
    Accepted changes wait for the next frame boundary, the next `get()`: a slider dragged through many values
    between two frames applies only the value it ended at. `on_change(params)` callbacks run after each applied
    change, on a thread of their own (logging a change must not hold the frame that applies it)."""

    def __init__(self, params: PipelineParams | None = None) -> None:
        self._lock = threading.Lock()
        self._params = params or PipelineParams()
        self._next: PipelineParams | None = None  # accepted, applied at the next get()
        self.on_change: list[Callable[[PipelineParams], None]] = []
        self._changes: queue.Queue[PipelineParams] = queue.Queue()
        threading.Thread(target=self._notify, name="param-changes", daemon=True).start()

    def get(self) -> PipelineParams:
        with self._lock:
            if self._next is not None:
                self._params, self._next = self._next, None
                self._changes.put(self._params)
            return self._params

    __call__ = get

    def _notify(self) -> None:
        while True:
            params = self._changes.get()
            for callback in self.on_change:
                callback(params)
            self._changes.task_done()

    def settle(self) -> None:
        """Wait until every applied change's callbacks have run."""
        self._changes.join()

    def replace(self, params: PipelineParams) -> None:
        """Use `params` from the next frame boundary on (a loaded file, the defaults)."""
        with self._lock:
            self._next = params

    def latest(self) -> PipelineParams:
        """The parameters as they will be from the next frame boundary on (what the app shows and edits)."""
        with self._lock:
            return self._next if self._next is not None else self._params

    def with_value(self, path: str, value) -> PipelineParams:
        """A new PipelineParams with `path` set to `value`; raises ConfigError with the reason when invalid."""
        return with_value(self.latest(), path, value)

    def set_value(self, path: str, value) -> str | None:
        """Accept a change for the next frame boundary; None when accepted, else the reason it was refused."""
        try:
            params = self.with_value(path, value)
        except ConfigError as e:
            return str(e)
        self.replace(params)
        return None

    def to_yaml(self) -> bytes:
        """The parameters as they will be from the next frame on (those shown), as a file `--params` reads."""
        return yaml.safe_dump(to_dict(self.latest()), sort_keys=False).encode()


@dataclass(frozen=True, eq=False)
class Capture:
    """A stored capture to click keypoints on: synchronised images and the measured joint angles."""

    q: np.ndarray  # (4,)
    images: dict[str, np.ndarray]  # camera name -> (H, W, 3) uint8


class KeypointSession:
    """The clicked keypoints (one per camera, capture and fixed frame), the calibration they give, and the steps.

    The steps take the cameras from ICP, as `calibrate keypoints` does; a session started without them (`cameras_
    missing` says what to run) draws with the extrinsics the frames report and refuses to run a step."""

    def __init__(
        self,
        robot: Robot,
        model: KeypointModel,
        cameras: CameraCalibration,
        calibration: RobotCalibration,
        captures: Sequence[Capture],
        keypoints: Sequence[Keypoint] = (),
        lam: float = 0.2,
        cameras_missing: str | None = None,
    ) -> None:
        self.robot, self.model, self.cameras, self.captures, self.lam = robot, model, cameras, list(captures), lam
        self.cameras_missing = cameras_missing
        self._lock = threading.RLock()
        self.calibration = calibration
        self.initial_calibration = calibration
        self._keypoints: dict[tuple[str, int, str], Keypoint] = {}
        self.last_solve: dict[str, Solve] = {}
        self.set_keypoints(keypoints)

    # -- editing
    def keypoints(self) -> list[Keypoint]:
        with self._lock:
            return sorted(self._keypoints.values(), key=lambda k: (k.sample, k.camera, self.model.names.index(k.frame)))

    def set_keypoints(self, keypoints: Sequence[Keypoint]) -> None:
        for k in keypoints:
            if k.frame not in self.model.names:
                raise ConfigError(f"keypoint frame {k.frame!r} is not one of {self.model.names}")
        with self._lock:
            self._keypoints = {(k.camera, k.sample, k.frame): k for k in keypoints}

    def get(self, camera: str, sample: int, frame: str) -> Keypoint | None:
        with self._lock:
            return self._keypoints.get((camera, sample, frame))

    def place(self, camera: str, sample: int, frame: str, u: float, v: float) -> Keypoint:
        """Place (or move) the keypoint of `frame` on capture `sample` of `camera` at pixel (u, v)."""
        if frame not in self.model.names:
            raise ValueError(f"unknown frame {frame!r}")
        if camera not in self.cameras.T_aux_cams:
            raise ValueError(f"unknown camera {camera!r}")
        capture = self.captures[sample]
        j = self.model.names.index(frame)
        with self._lock:
            T_base_cam = self.calibration.T_base_aux @ self.cameras.T_aux_cams[camera]
            side = self.model.facing_side(
                self.robot, j, capture.q, np.asarray(self.calibration.joint_offsets), T_base_cam[:3, 3]
            )
            q = tuple(float(x) for x in capture.q)
            k = Keypoint(camera, sample, frame, side, float(u), float(v), q)  # type: ignore[arg-type]
            self._keypoints[(camera, sample, frame)] = k
        return k

    def delete(self, camera: str, sample: int, frame: str) -> bool:
        with self._lock:
            return self._keypoints.pop((camera, sample, frame), None) is not None

    # -- the model's view
    def projections(self, camera: str, sample: int) -> dict[str, tuple[float, float]]:
        """Every fixed frame's model pixel on a capture under the current calibration (side facing the camera)."""
        capture = self.captures[sample]
        with self._lock:
            calibration = self.calibration
            dq = np.asarray(calibration.joint_offsets)
            T_base_cam = calibration.T_base_aux @ self.cameras.T_aux_cams[camera]
            rows = [
                Keypoint(
                    camera,
                    sample,
                    name,
                    self.model.facing_side(self.robot, j, capture.q, dq, T_base_cam[:3, 3]),
                    0,
                    0,
                    tuple(capture.q),  # type: ignore[arg-type]
                )
                for j, name in enumerate(self.model.names)
            ]
        uv, _ = reprojection_errors(self.robot, keypoint_arrays(rows, self.model, self.cameras), calibration)
        return {r.frame: (float(p[0]), float(p[1])) for r, p in zip(rows, uv, strict=True)}

    def residuals(self) -> tuple[list[Keypoint], np.ndarray, np.ndarray]:
        """(keypoints, (N, 2) model pixels, (N,) residuals [px]) under the current calibration."""
        keypoints = self.keypoints()
        with self._lock:
            calibration = self.calibration
        uv, err = reprojection_errors(self.robot, keypoint_arrays(keypoints, self.model, self.cameras), calibration)
        return keypoints, uv, err

    def rms_px(self) -> float:
        return rms(self.residuals()[2])

    def set_cameras(self, cameras: CameraCalibration) -> None:
        """Use the cameras from ICP (a file just written or loaded) for the steps from now on."""
        with self._lock:
            self.cameras, self.cameras_missing = cameras, None

    # -- the paper's two steps and the joint refinement
    def requirements(self, step: int) -> list[Requirement]:
        """What step 1, 2 or 3 needs of the keypoints clicked so far (counts had and needed)."""
        return step_requirements(
            step, self.robot, self.model, keypoint_arrays(self.keypoints(), self.model, self.cameras)
        )

    def clicked_per_capture(self) -> dict[int, int]:
        """Capture index -> keypoints clicked on it (both cameras)."""
        return dict(Counter(k.sample for k in self.keypoints()))

    def run_step(self, step: int, on_iteration: Callable[[int, float], None] | None = None) -> Solve:
        """Run step 1, 2 or 3 from the current calibration; raises ValueError (Underdetermined) with what is
        missing when it cannot run."""
        if self.cameras_missing:
            raise ConfigError(self.cameras_missing)
        data = keypoint_arrays(self.keypoints(), self.model, self.cameras)
        with self._lock:
            start = self.calibration
        if step == 1:
            calibration, solve = calibrate_p_aux(self.robot, self.model, data, start, on_iteration)
        elif step == 2:
            calibration, solve = calibrate_joint_offsets(self.robot, self.model, data, start, self.lam, on_iteration)
        else:
            calibration, solve = refine_jointly(self.robot, self.model, data, start, on_iteration)
        with self._lock:
            self.calibration = calibration
            self.last_solve[f"step{step}"] = solve
        return solve

    def robot_overlay(self, camera: str, sample: int) -> np.ndarray:
        """(H, W) bool: the robot model under the current calibration as the camera sees it on a capture."""
        capture = self.captures[sample]
        with self._lock:
            calibration = self.calibration
        shape = capture.images[camera].shape[:2]
        K, T = self.cameras.K[camera], self.cameras.T_aux_cams[camera]
        return robot_silhouette(self.robot, calibration, capture.q, K, T, shape)

    # -- files (text; the caller writes it)
    def dataset_text(self) -> str:
        return keypoints_to_csv(self.keypoints())

    def load_dataset_text(self, text: str, where: str = "keypoints") -> int:
        keypoints = keypoints_from_csv(text, where)
        bad = [k for k in keypoints if k.sample >= len(self.captures) or k.camera not in self.cameras.T_aux_cams]
        if bad:
            raise ConfigError(f"{where}: {len(bad)} keypoint(s) name a capture or camera this session does not have")
        self.set_keypoints(keypoints)
        return len(keypoints)

    def results_yaml(self) -> bytes:
        with self._lock:
            return yaml.safe_dump(to_dict(self.calibration), sort_keys=False).encode()

    def load_results(self, calibration: RobotCalibration) -> None:
        with self._lock:
            self.calibration = calibration
