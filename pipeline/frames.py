"""Data contracts between sources, the pipeline and its observers.

Units are metres, radians and seconds. Depth is float32 metres with NaN where invalid; images are HxWx3 uint8 RGB.
Transforms `T_a_b` are 4x4 float64 arrays mapping points expressed in `b` into `a`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from pipeline.config import PipelineParams


def _check_array(owner: str, name: str, value: object, shape: tuple[int | None, ...], dtype: type | None) -> None:
    """Raise ValueError naming `owner.name` when `value` is not an array of `shape` (None = any size) and `dtype`."""
    if not isinstance(value, np.ndarray):
        raise ValueError(f"{owner}.{name}: expected a numpy array, got {type(value).__name__}")
    if value.ndim != len(shape) or any(s is not None and s != v for s, v in zip(shape, value.shape, strict=True)):
        want = "x".join("?" if s is None else str(s) for s in shape)
        raise ValueError(f"{owner}.{name}: expected shape {want}, got {'x'.join(map(str, value.shape))}")
    if dtype is not None and value.dtype != dtype:
        raise ValueError(f"{owner}.{name}: expected dtype {np.dtype(dtype).name}, got {value.dtype.name}")


def check_transform(owner: str, name: str, T: object) -> None:
    """Raise ValueError unless `T` is a finite 4x4 rigid transform (orthonormal rotation, last row 0 0 0 1)."""
    _check_array(owner, name, T, (4, 4), None)
    assert isinstance(T, np.ndarray)
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{owner}.{name}: transform has non-finite entries")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0 or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{owner}.{name}: not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")


@dataclass(frozen=True, eq=False)
class CameraFrame:
    """One RGB-D capture of one camera, depth registered to the RGB image."""

    name: str
    rgb: np.ndarray  # (H, W, 3) uint8
    depth_m: np.ndarray  # (H, W) float32, NaN invalid
    K: np.ndarray  # (3, 3) float64 pinhole intrinsics of the rectified left image
    T_aux_cam: np.ndarray  # (4, 4) camera optical frame (x right, y down, z forward) in the aux frame
    stamp: float  # capture time [s]

    def __post_init__(self) -> None:
        owner = f"CameraFrame[{self.name}]"
        _check_array(owner, "rgb", self.rgb, (None, None, 3), np.uint8)
        h, w = self.rgb.shape[:2]
        _check_array(owner, "depth_m", self.depth_m, (h, w), np.float32)
        _check_array(owner, "K", self.K, (3, 3), None)
        check_transform(owner, "T_aux_cam", self.T_aux_cam)

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth_m.shape  # type: ignore[return-value]


@dataclass(frozen=True, eq=False)
class CameraTruth:
    """What the simulator knows about one camera's capture. Only evaluation may read it."""

    robot_mask: np.ndarray  # (H, W) bool, pixels whose first surface is the robot (links or cylinders)
    rock_ids: np.ndarray  # (H, W) int32, 0 = no rock, k = rock with RockTruth.rock_id k
    # (H, W) float32 noise-free depth maps; (0, 0) where a source was asked to leave them out
    # (workbench.sources.recording.RecordingSource(truth_depth_maps=False))
    depth_ideal_m: np.ndarray  # the scene as captured (robot included)
    depth_robot_free_m: np.ndarray  # the same scene without the robot
    T_aux_cam: np.ndarray  # (4, 4) true extrinsics (the CameraFrame carries the possibly perturbed ones)


@dataclass(frozen=True, eq=False)
class RockTruth:
    rock_id: int  # >= 1, as in CameraTruth.rock_ids
    vertices_rock: np.ndarray  # (V, 3) mesh vertices in the rock's own frame
    triangles: np.ndarray  # (F, 3) int32
    T_base_rock: np.ndarray  # (4, 4) resting pose


@dataclass(frozen=True, eq=False)
class FrameTruth:
    """Exact ground truth of a simulated frame. No pipeline stage may read it."""

    cameras: tuple[CameraTruth, ...]  # same order as Frame.cameras
    q_true: np.ndarray  # (4,) the configuration at which the nominal model matches the real machine
    dq_true: np.ndarray  # (4,) true zero offsets: Frame.q = q_true - dq_true + encoder noise
    T_base_aux: np.ndarray  # (4, 4) true pose of the aux frame in the robot base frame
    T_base_grizzly: np.ndarray  # (4, 4) grate top-centre in the base frame
    rocks: tuple[RockTruth, ...] = ()


@dataclass(frozen=True, eq=False)
class Frame:
    """Everything a source delivers at one time step."""

    index: int
    stamp: float  # [s]
    cameras: tuple[CameraFrame, ...]  # the paper's left and right, in that order
    q: np.ndarray  # (4,) measured joint angles: swing, boom, arm, hammer [rad]
    truth: FrameTruth | None = None

    def __post_init__(self) -> None:
        if not self.cameras:
            raise ValueError(f"Frame[{self.index}].cameras: at least one camera is required")
        _check_array(f"Frame[{self.index}]", "q", self.q, (None,), None)
        if not np.all(np.isfinite(self.q)):
            raise ValueError(f"Frame[{self.index}].q: joint angles must be finite, got {self.q}")
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"Frame[{self.index}].cameras: camera names must be unique, got {names}")


@dataclass(frozen=True, eq=False)
class CameraResult:
    """Per-camera intermediates of one pipeline step.

    The 2D maps live on the cloud's pixel grid (every `stride`-th row and column of the camera image, intrinsics
    `K_grid`), because the point cloud is the only consumer of the depth downstream.
    """

    name: str
    stride: int
    K_grid: np.ndarray  # (3, 3) intrinsics of the stride grid
    depth_m: np.ndarray  # (h, w) float32 depth after the range check and the bilateral filter
    robot_mask: np.ndarray  # (h, w) bool M(t), the depth self-filter's mask
    depth_self_filtered_m: np.ndarray  # (h, w) float32 depth with the robot's pixels set to NaN
    background_m: np.ndarray  # (h, w) float32 background model B(t), NaN = never observed
    dynamic: np.ndarray  # (h, w) int32 dynamic matrix D(t)
    changed_fraction: float  # share of comparable pixels that changed since t - k
    filled_m: np.ndarray  # (h, w) float32 I_filled: the depth outside the mask, the background inside
    points_aux: np.ndarray  # (N, 3) float32 the filled depth unprojected into the aux frame


@dataclass(frozen=True, eq=False)
class Result:
    """Every intermediate of one `Pipeline.step` a user may want to see. Grows with each stage."""

    frame_index: int
    stamp: float
    cameras: tuple[CameraResult, ...]
    T_base_links: dict[str, np.ndarray]  # link name -> (4, 4) pose in the base frame at q + dq
    T_base_aux: np.ndarray  # (4, 4) calibrated aux frame used for this step
    cloud_aux: np.ndarray  # (N, 3) float32 the cameras' filled clouds fused: the input of both filter stacks
    cloud_camera: np.ndarray  # (N,) int16 index into `cameras` of the camera each point came from
    # The 3D-scene stack s(w(cloud)): the robot-free cloud of the workspace, one of the system's two outputs.
    cloud_workspace_aux: np.ndarray  # (Nw, 3) float32 after the workspace filter w
    cloud_scene_aux: np.ndarray  # (Ns, 3) float32 after the 3D self-filter s (= w's output when s is off)
    # The rocks stack g(s(b(cloud))).
    cloud_box_aux: np.ndarray  # (Nb, 3) float32 after the box filter b
    cloud_box_robot_free_aux: np.ndarray  # (Nbs, 3) float32 after the 3D self-filter s
    cloud_rocks_aux: np.ndarray  # (Nr, 3) float32 after the grizzly filter g (empty without a grizzly model)
    rocks: tuple  # tuple[RockSegment, ...] segmented from cloud_rocks_aux (pipeline.rock_segmentation)
    rock_labels: np.ndarray  # (Nr,) int rock_id of each point of cloud_rocks_aux, 0 = none
    # Stage 4. Types from pipeline.breaking_poses and pipeline.prioritisation (frames.py stays import-free).
    rock_clouds: dict = field(default_factory=dict)  # source -> tuple[RockCloud, ...]: the rocks stage 4 used
    segmentation_details: dict = field(default_factory=dict)  # plug-in source -> its SourceRocks.details
    generated_poses: dict = field(default_factory=dict)  # source -> GeneratedPoses: normal clusters, proto, candidates
    poses: tuple = ()  # tuple[ScoredPose, ...]: the output, reachable, best first
    last_visited_base: np.ndarray | None = None  # (3,) the last pose a controller reported visited, None before
    pose_counts: dict[str, int] = field(
        default_factory=dict
    )  # proto, soft/hard_rejected, redundant, unreachable, output
    timings_s: dict[str, float] = field(default_factory=dict)  # stage name -> wall time [s]
    # Output name ("cloud": cloud_scene_aux, "poses": the ranked poses) -> time from the step's start until it was
    # ready [s]: the in-process latency, the paper's critical-path sum of its nodes' processing times.
    output_latency_s: dict[str, float] = field(default_factory=dict)
    # What the pipeline's guards found at this step (pipeline/guards.py): a site that leaves an output empty, an
    # output empty for several frames. Said once, at the step where it arose.
    warnings: tuple[str, ...] = ()
    # The entry guards' findings of the cameras left out of this step (pipeline.plausibility.Finding).
    guards: tuple = ()
    site: Any = None  # pipeline.site.SiteNumbers of this step: occupancy, oversize rocks, since clear, poses
    # (source, rock id, reason) of the rocks that offer no strike (pipeline.reposition), and the pushes suggested for
    # those the machine can reach (tuple[pipeline.reposition.Push, ...]).
    needing_push: tuple = ()
    pushes: tuple = ()


@dataclass(frozen=True, eq=False)
class SourceRocks:
    """What a segmentation source gives stage 4: its rocks, and its own intermediates for inspection.

    A scheduler that runs the source off the pipeline's thread (workbench/live) may hand over the rocks' stage-4
    poses with them: `poses` (a `pipeline.breaking_poses.GeneratedPoses`), generated under `poses_params` (the
    `PoseGenerationParams` then in force); stage 4 uses them where those are the step's own parameters. `warnings`
    land in the step's `Result.warnings` (e.g. the scheduler's: rocks too old to use)."""

    rocks: tuple  # tuple[RockCloud, ...] (pipeline.breaking_poses), base frame
    details: Any = None  # e.g. the image branch's masks and their age; lands in Result.segmentation_details
    poses: Any = None
    poses_params: Any = None
    warnings: tuple[str, ...] = ()


@runtime_checkable
class RockSegmenter(Protocol):
    """A segmentation source besides the point-cloud branch (e.g. the image branch): its rocks feed stage 4.

    `segment` runs on the frame it is given and returns what it found there. `keep_rock_points` ((N, 3) aux points
    -> (N,) bool, callable from any thread) is the rocks stack's box and grizzly filters under this step's
    parameters, for a source to clean its rock clouds as the point-cloud branch's are. `reused(rocks, frame)` is its
    output of an earlier frame as used on `frame` (e.g. with the age of its masks), for a scheduler that reuses it."""

    name: str  # the source's name in `PoseGenerationParams.sources` and in `Result.rock_clouds`

    def segment(
        self,
        frame: Frame,
        cameras: tuple[CameraResult, ...],
        T_base_aux: np.ndarray,
        params: PipelineParams,
        keep_rock_points: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> SourceRocks: ...

    def reused(self, rocks: SourceRocks, frame: Frame) -> SourceRocks: ...
