"""A fake instance model and a tiny two-camera frame for the image branch's tests (pipeline and live scheduler)."""

from __future__ import annotations

import threading

import numpy as np

from pipeline.config import ImageSegmentationParams, PipelineParams
from pipeline.frames import CameraFrame, CameraResult, Frame
from pipeline.image_segmentation import Instances


class SquareModel:
    """A fake InstanceModel: one square instance in the input's centre; optionally blocks after its first call."""

    input_size = 64
    fixed_input_size = True
    confidence_threshold = 0.75
    uses_depth = False
    runs_on = "a test's fake model"

    def __init__(self, block_after_first: bool = False) -> None:
        self.calls = 0
        self.release = threading.Event()
        self.block = block_after_first

    def predict(self, inputs: np.ndarray, confidence_threshold: float, mask_threshold: float) -> list[Instances]:
        self.calls += 1
        if self.block and self.calls > 1:
            self.release.wait(10.0)
        labels = np.zeros((64, 64), np.int32)
        labels[24:40, 24:40] = 1
        return [Instances(labels, np.array([0.9], np.float32)) for _ in inputs]


def frame_and_cameras(index: int, hole: tuple[slice, slice] | None = None) -> tuple[Frame, tuple[CameraResult, ...]]:
    """Frame `index` (stamp 0.1 s apart) of two 80x60 cameras 0.1 m apart over a flat floor 2 m away, and their
    stage-2 results on the stride-2 grid; the depth is NaN in `hole` (rows, columns of the image) when given."""
    h, w, stride = 60, 80, 2
    K = np.array([[80.0, 0.0, 39.5], [0.0, 80.0, 29.5], [0.0, 0.0, 1.0]])
    cams, results = [], []
    for name, x in (("left", -0.05), ("right", 0.05)):
        T = np.eye(4)
        T[0, 3] = x
        depth = np.full((h, w), 2.0, np.float32)
        if hole is not None:
            depth[hole] = np.nan
        cams.append(CameraFrame(name, np.zeros((h, w, 3), np.uint8), depth, K, T, index * 0.1))
        grid = depth[::stride, ::stride].copy()
        K_grid = np.diag([0.5, 0.5, 1.0]) @ K
        z = np.zeros(grid.shape, bool)
        results.append(CameraResult(name, stride, K_grid, grid, z, grid, grid, z.astype(np.int32), 0.0, grid, grid))
    return Frame(index, index * 0.1, tuple(cams), np.zeros(4)), tuple(results)


def branch_params(asynchronous: bool = False, min_interval_s: float = 0.0) -> PipelineParams:
    """Parameters under which the fake model's square is one rock: no ROIs, no erosion, any mask area."""
    inference = "async" if asynchronous else "sync"
    seg = ImageSegmentationParams(
        rois=(), min_mask_area_px=1, inference=inference, mask_erosion_px=0, min_interval_s=min_interval_s
    )
    return PipelineParams(image_segmentation=seg)
