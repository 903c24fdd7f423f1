"""What crosses from the live loop to the sink's process: each step trimmed to what the sink logs, and the feed
that sends an image-branch mask set's arrays only once."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from pipeline.frames import CameraTruth, Frame, Result
from pipeline.image_segmentation import ImageSegmentationDetails, ImageSegmenter
from workbench.sinks.rerun import image_branch as rerun_image

MAX_POINTS_PER_CAMERA = 30_000  # 360 kB of positions a cloud: a frame logs six such clouds
MAX_POINTS_PER_STACK = 30_000
# Each filter stack's cloud the sink logs (world/aux/stacks/<name>) -> its `Result` field.
STACK_CLOUDS = {
    "workspace": "cloud_workspace_aux",
    "scene": "cloud_scene_aux",
    "box": "cloud_box_aux",
    "box_robot_free": "cloud_box_robot_free_aux",
}


def decimated(points: np.ndarray, max_points: int) -> np.ndarray:
    """(N, 3) -> every k-th point, k the smallest step that leaves at most `max_points`; contiguous."""
    step = -(-len(points) // max_points) or 1
    return np.ascontiguousarray(points[::step])


_NO_POINTS = np.zeros((0, 3), np.float32)
_NO_MAP = np.zeros((0, 0), np.float32)


def _logged_truth(truth: CameraTruth, stride: int) -> CameraTruth:
    """What the sink logs of a camera's truth: its masks on the cloud's grid, no depth maps."""
    return replace(
        truth,
        robot_mask=np.ascontiguousarray(truth.robot_mask[::stride, ::stride]),
        rock_ids=np.ascontiguousarray(truth.rock_ids[::stride, ::stride]),
        depth_ideal_m=_NO_MAP,
        depth_robot_free_m=_NO_MAP,
    )


def logged_parts(
    frame: Frame, result: Result, logged_mask_set: tuple[int, float] | None = None, bulk: bool = True
) -> tuple[Frame, Result]:
    """The frame and result with only what `RerunSink.log_frame` logs, clouds already decimated and the truth masks
    already on the cloud's grid: a little over half of what a replayed 2-camera frame and its result hold
    (docs/experiments/performance.md), so that handing them to a sink in another process is cheap
    (workbench/sinks/observer_process.py). Logging the parts writes the same recording as logging the whole.

    `logged_mask_set`: the key (`rerun_image.mask_set_key`) of the image branch's mask set the sink has logged; a
    step that reuses that set comes without its arrays (`rerun_image.without_mask_set`), which the sink would not
    log again. None: no set logged yet (a step without masks has nothing to strip).

    Without `bulk`, what `log_frame(..., bulk=False)` logs: no images, stage-2 maps, truth or clouds."""
    kept_sources = {ImageSegmenter.name}
    result = replace(
        result,
        T_base_links={},
        cloud_aux=_NO_POINTS,
        cloud_camera=np.zeros(0, np.int16),
        rock_clouds={k: v for k, v in result.rock_clouds.items() if k in kept_sources},
        # The sink logs the clusters' points and labels, not their normals.
        generated_poses={
            k: replace(g, clusters=replace(g.clusters, normals_base=_NO_POINTS))
            for k, g in result.generated_poses.items()
        },
        segmentation_details={
            k: rerun_image.without_mask_set(v) if _reuses(v, logged_mask_set) else v
            for k, v in result.segmentation_details.items()
            if k in kept_sources
        },
    )
    return (_bulk_frame(frame, result), _bulk_result(result)) if bulk else _without_bulk(frame, result)


def _bulk_frame(frame: Frame, result: Result) -> Frame:
    """The frame with its truth masks on the cloud's grid and no truth depth maps or rocks."""
    truth = frame.truth
    if truth is None:
        return frame
    strides = {c.name: c.stride for c in result.cameras}
    if len(truth.cameras) == len(frame.cameras):
        pairs = zip(frame.cameras, truth.cameras, strict=True)
        cameras = tuple(_logged_truth(t, strides.get(c.name, 1)) for c, t in pairs)
    else:  # the sink warns and logs no truth
        cameras = tuple(_logged_truth(t, 1) for t in truth.cameras)
    return replace(frame, truth=replace(truth, cameras=cameras, rocks=()))


def _bulk_result(result: Result) -> Result:
    """The result's clouds decimated as the sink logs them, and no filtered depth (the sink logs the frame's)."""
    return replace(
        result,
        cameras=tuple(
            replace(c, depth_m=_NO_MAP, points_aux=decimated(c.points_aux, MAX_POINTS_PER_CAMERA))
            if c.points_aux.ndim == 2
            else replace(c, depth_m=_NO_MAP)
            for c in result.cameras
        ),
        **{f: decimated(getattr(result, f), MAX_POINTS_PER_STACK) for f in STACK_CLOUDS.values()},
    )


def _without_bulk(frame: Frame, result: Result) -> tuple[Frame, Result]:
    """The frame and result with empty images, maps and clouds, and no truth."""
    no_image, no_mask = np.zeros((0, 0, 3), np.uint8), np.zeros((0, 0), bool)
    frame = replace(frame, cameras=tuple(replace(c, rgb=no_image, depth_m=_NO_MAP) for c in frame.cameras), truth=None)
    no_maps = dict(depth_m=_NO_MAP, depth_self_filtered_m=_NO_MAP, background_m=_NO_MAP, filled_m=_NO_MAP)
    cameras = tuple(
        replace(c, **no_maps, robot_mask=no_mask, dynamic=np.zeros((0, 0), np.int32), points_aux=_NO_POINTS)
        for c in result.cameras
    )
    return frame, replace(
        result,
        cameras=cameras,
        **dict.fromkeys(STACK_CLOUDS.values(), _NO_POINTS),
        cloud_rocks_aux=_NO_POINTS,
        rock_labels=np.zeros(0, np.int64),
    )


def _reuses(details: object, logged_mask_set: tuple[int, float] | None) -> bool:
    return isinstance(details, ImageSegmentationDetails) and rerun_image.mask_set_key(details) == logged_mask_set


class SinkFeed:
    """An observer of the live loop that hands each step's `logged_parts` to `log_frame(frame, result, bulk=...)` (a
    sink's, e.g. through `ObserverProcess.method`), each mask set of the image branch with its arrays until one call
    has taken it: the steps that reuse a set while the model runs asynchronously then send less (not the two cameras'
    full-image masks, model inputs and labelled clouds, which the sink would skip; docs/experiments/performance.md).
    A call that raises leaves the set, and the bulk, to be sent again.

    `bulk_min_interval_s` > 0 sends a step's images, maps and clouds only with the first step and then with each one
    stamped that long or more after the last that had them (or stamped before it: a replay begun again); the others
    go with `bulk` False. They are most of what a recording's frame costs to send, log and store."""

    def __init__(self, log_frame: Callable[..., object], bulk_min_interval_s: float = 0.0) -> None:
        if not bulk_min_interval_s >= 0:
            raise ValueError(f"SinkFeed: bulk_min_interval_s must be >= 0, got {bulk_min_interval_s}")
        self._log_frame = log_frame
        self._bulk_min_interval_s = bulk_min_interval_s
        self._logged: tuple[int, float] | None = None  # mask_set_key of the last set a call took
        self._bulk_stamp: float | None = None  # the stamp of the last step a call took with its bulk

    def __call__(self, frame: Frame, result: Result) -> None:
        last = self._bulk_stamp
        # The tolerance keeps a 10 Hz source's steps at a 5 Hz bound every other one despite the stamps' rounding.
        bulk = last is None or frame.stamp < last or frame.stamp - last >= self._bulk_min_interval_s - 1e-6
        self._log_frame(*logged_parts(frame, result, self._logged, bulk), bulk=bulk)
        if bulk:
            self._bulk_stamp = frame.stamp
        details = result.segmentation_details.get(ImageSegmenter.name)
        if isinstance(details, ImageSegmentationDetails):
            self._logged = rerun_image.mask_set_key(details)
