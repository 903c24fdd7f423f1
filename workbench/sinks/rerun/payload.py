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
    frame: Frame, result: Result, logged_mask_set: tuple[int, float] | None = None
) -> tuple[Frame, Result]:
    """The frame and result with only what `RerunSink.log_frame` logs, clouds already decimated and the truth masks
    already on the cloud's grid: a little over half of what a replayed 2-camera frame and its result hold
    (docs/experiments/performance.md), so that handing them to a sink in another process is cheap
    (workbench/sinks/observer_process.py). Logging the parts writes the same recording as logging the whole.

    `logged_mask_set`: the key (`rerun_image.mask_set_key`) of the image branch's mask set the sink has logged; a
    step that reuses that set comes without its arrays (`rerun_image.without_mask_set`), which the sink would not
    log again. None: no set logged yet (a step without masks has nothing to strip)."""
    truth = frame.truth
    if truth is not None:
        strides = {c.name: c.stride for c in result.cameras}
        if len(truth.cameras) == len(frame.cameras):
            pairs = zip(frame.cameras, truth.cameras, strict=True)
            cameras = tuple(_logged_truth(t, strides.get(c.name, 1)) for c, t in pairs)
        else:  # the sink warns and logs no truth
            cameras = tuple(_logged_truth(t, 1) for t in truth.cameras)
        truth = replace(truth, cameras=cameras, rocks=())
    kept_sources = {ImageSegmenter.name}
    result = replace(
        result,
        cameras=tuple(
            replace(c, depth_m=_NO_MAP, points_aux=decimated(c.points_aux, MAX_POINTS_PER_CAMERA))
            if c.points_aux.ndim == 2
            else replace(c, depth_m=_NO_MAP)
            for c in result.cameras
        ),
        T_base_links={},
        cloud_aux=_NO_POINTS,
        cloud_camera=np.zeros(0, np.int16),
        cloud_workspace_aux=decimated(result.cloud_workspace_aux, MAX_POINTS_PER_STACK),
        cloud_scene_aux=decimated(result.cloud_scene_aux, MAX_POINTS_PER_STACK),
        cloud_box_aux=decimated(result.cloud_box_aux, MAX_POINTS_PER_STACK),
        cloud_box_robot_free_aux=decimated(result.cloud_box_robot_free_aux, MAX_POINTS_PER_STACK),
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
    return replace(frame, truth=truth), result


def _reuses(details: object, logged_mask_set: tuple[int, float] | None) -> bool:
    return isinstance(details, ImageSegmentationDetails) and rerun_image.mask_set_key(details) == logged_mask_set


class SinkFeed:
    """An observer of the live loop that hands each step's `logged_parts` to `log_frame` (a sink's, e.g. through
    `ObserverProcess.method`), each mask set of the image branch with its arrays until one call has taken it: the
    steps that reuse a set while the model runs asynchronously then send less (not the two cameras' full-image masks,
    model inputs and labelled clouds, which the sink would skip; docs/experiments/performance.md). A call that raises
    leaves the set to be sent whole again."""

    def __init__(self, log_frame: Callable[[Frame, Result], object]) -> None:
        self._log_frame = log_frame
        self._logged: tuple[int, float] | None = None  # mask_set_key of the last set a call took

    def __call__(self, frame: Frame, result: Result) -> None:
        self._log_frame(*logged_parts(frame, result, self._logged))
        details = result.segmentation_details.get(ImageSegmenter.name)
        if isinstance(details, ImageSegmentationDetails):
            self._logged = rerun_image.mask_set_key(details)
