"""The live loop's asynchronous plug-in sources: the image branch on a worker thread, its latest output reused."""

from __future__ import annotations

import dataclasses
import os
import sys

import numpy as np
import pytest
from support.image_branch import SquareModel, branch_params, frame_and_cameras

from pipeline.config import ConfigError, ImageSegmentationParams
from pipeline.image_segmentation import ImageSegmenter
from workbench.live.segmenters import AsyncSegmenter, run_segmenters_asynchronously


def test_asynchronous_reuses_latest_masks_and_records_their_age() -> None:
    model = SquareModel(block_after_first=True)
    segmenter = AsyncSegmenter(ImageSegmenter(model))
    params = branch_params(asynchronous=True)
    try:
        out0 = segmenter.segment(*frame_and_cameras(0), np.eye(4), params)
        assert out0.details.mask_age_frames == 0 and len(out0.rocks) == 1  # the first step waits
        out1 = segmenter.segment(*frame_and_cameras(1), np.eye(4), params)  # submits frame 1, which blocks
        assert out1.details.mask_age_frames == 1 and len(out1.rocks) == 1
        out2 = segmenter.segment(*frame_and_cameras(2), np.eye(4), params)  # worker busy: nothing new submitted
        assert out2.details.mask_age_frames == 2 and out2.details.masks.frame_index == 0
        model.release.set()
        segmenter._future.result(10.0)
        out3 = segmenter.segment(*frame_and_cameras(3), np.eye(4), params)  # frame 1's masks, frame 3 submitted
        assert out3.details.masks.frame_index == 1 and out3.details.mask_age_frames == 2
        assert out3.details.mask_age_s == pytest.approx(0.2)
    finally:
        model.release.set()
        segmenter.close()


def test_asynchronous_takes_a_frame_once_its_interval_has_passed() -> None:
    segmenter = AsyncSegmenter(ImageSegmenter(SquareModel()))
    params = branch_params(asynchronous=True, min_interval_s=0.3)
    used = []  # the frame whose masks each step used, the worker left free before every step
    try:
        for index in range(8):  # stamps 0.0, 0.1, ..., 0.7 s
            used.append(segmenter.segment(*frame_and_cameras(index), np.eye(4), params).details.masks.frame_index)
            if segmenter._future is not None:
                segmenter._future.result(10.0)
        # Frames 0, 3 and 6 went to the worker (each 0.3 s after the last); a step uses the latest that finished.
        assert used == [0, 0, 0, 0, 3, 3, 3, 6]
        restarted = segmenter.segment(*frame_and_cameras(1), np.eye(4), params)  # a stamp before the last one
        segmenter._future.result(10.0)
        assert restarted.details.masks.frame_index == 6
        assert segmenter.segment(*frame_and_cameras(2), np.eye(4), params).details.masks.frame_index == 1
        frame, cameras = frame_and_cameras(1)  # stamped as frame 1, the last one taken
        for index in (3, 4):  # a clock that stands still: each frame goes, rather than none ever again
            segmenter.segment(dataclasses.replace(frame, index=index), cameras, np.eye(4), params)
            assert segmenter._future is not None
            segmenter._future.result(10.0)
        assert segmenter.segment(*frame_and_cameras(5), np.eye(4), params).details.masks.frame_index == 4
    finally:
        segmenter.close()
    with pytest.raises(ConfigError, match="min_interval_s"):
        ImageSegmentationParams(min_interval_s=-0.1)


def test_asynchronous_rocks_older_than_max_age_are_not_used_and_it_is_said_once() -> None:
    model = SquareModel(block_after_first=True)
    segmenter = AsyncSegmenter(ImageSegmenter(model), lambda source, rocks, params: ("poses of", len(rocks)))
    params = branch_params(asynchronous=True)
    params = dataclasses.replace(
        params, image_segmentation=dataclasses.replace(params.image_segmentation, max_age_s=0.35)
    )
    try:
        steps = [segmenter.segment(*frame_and_cameras(i), np.eye(4), params) for i in range(6)]  # frame 1 blocks
        assert [len(out.rocks) for out in steps] == [1, 1, 1, 1, 0, 0]  # frame 0's rocks, 0.4 s old at frame 4
        assert [out.poses for out in steps[3:]] == [("poses of", 1), None, None]
        assert all(out.details.masks.frame_index == 0 for out in steps)  # still there to inspect
        assert [len(out.warnings) for out in steps] == [0, 0, 0, 0, 1, 0]
        assert "0.4 s old, over image_segmentation.max_age_s (0.35 s)" in steps[4].warnings[0]
        model.release.set()
        segmenter._future.result(10.0)
        late = segmenter.segment(*frame_and_cameras(6), np.eye(4), params)  # frame 1's: 0.5 s old; takes frame 6
        assert late.rocks == () and late.warnings == () and late.details.masks.frame_index == 1
        segmenter._future.result(10.0)
        fresh = segmenter.segment(*frame_and_cameras(7), np.eye(4), params)
        assert len(fresh.rocks) == 1 and fresh.details.masks.frame_index == 6 and fresh.poses == ("poses of", 1)
        assert len(fresh.warnings) == 1 and "0.1 s old again" in fresh.warnings[0]
        assert segmenter.segment(*frame_and_cameras(8), np.eye(4), params).warnings == ()
    finally:
        model.release.set()
        segmenter.close()
    with pytest.raises(ConfigError, match="max_age_s"):
        ImageSegmentationParams(max_age_s=0.0)


def test_synchronous_inference_runs_the_source_on_the_steps_own_frame() -> None:
    model = SquareModel(block_after_first=False)
    segmenter = AsyncSegmenter(ImageSegmenter(model), lambda *args: pytest.fail("stage 4 generates sync poses"))
    for index in range(3):
        out = segmenter.segment(*frame_and_cameras(index), np.eye(4), branch_params(asynchronous=False))
        assert out.details.masks.frame_index == index and out.poses is None
    assert model.calls == 3 and segmenter._executor is None  # no worker was started


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread niceness is Linux's")
def test_asynchronous_model_runs_at_its_niceness() -> None:
    class NiceModel(SquareModel):
        def predict(self, inputs, confidence_threshold, mask_threshold):
            self.nice = os.getpriority(os.PRIO_PROCESS, 0)
            return super().predict(inputs, confidence_threshold, mask_threshold)

    caller_nice = os.getpriority(os.PRIO_PROCESS, 0)
    if caller_nice >= 19:
        pytest.skip("the tests already run at the lowest priority")
    synchronous, asynchronous = NiceModel(), NiceModel()
    ImageSegmenter(synchronous).segment(*frame_and_cameras(0), np.eye(4), branch_params())
    segmenter = AsyncSegmenter(ImageSegmenter(asynchronous))
    params = branch_params(asynchronous=True)
    params = dataclasses.replace(
        params, image_segmentation=dataclasses.replace(params.image_segmentation, worker_nice=19)
    )
    try:
        segmenter.segment(*frame_and_cameras(0), np.eye(4), params)
    finally:
        segmenter.close()
    assert asynchronous.nice == 19
    assert synchronous.nice == caller_nice == os.getpriority(os.PRIO_PROCESS, 0)  # the caller's thread: as it was


def test_asynchronous_worker_generates_the_rocks_poses_under_the_steps_parameters() -> None:
    made = []

    def generate_poses(source, rocks, params):
        made.append((source, rocks))
        return ("poses of", len(rocks))

    frame, cameras = frame_and_cameras(0)
    params = branch_params(asynchronous=True)
    segmenter = AsyncSegmenter(ImageSegmenter(SquareModel()), generate_poses)
    try:
        out = segmenter.segment(frame, cameras, np.eye(4), params)
    finally:
        segmenter.close()
    assert out.poses == ("poses of", 1) and out.poses_params == params.pose_generation
    assert made == [("img", out.rocks)]  # the worker's rocks, the ones the step reports
    assert out.details.masks.frame_index == 0 and out.details.rock_ids == (1,)
    # A source stage 4 does not take ("img" not among the pose sources) gets no poses made.
    only_pcl = dataclasses.replace(
        params, pose_generation=dataclasses.replace(params.pose_generation, sources=("pcl",))
    )
    segmenter = AsyncSegmenter(ImageSegmenter(SquareModel()), generate_poses)
    try:
        assert segmenter.segment(frame, cameras, np.eye(4), only_pcl).poses is None and len(made) == 1
    finally:
        segmenter.close()


def test_asynchronous_failure_surfaces_on_a_later_step_and_the_worker_goes_on() -> None:
    calls = []

    def generate_poses(source, rocks, params):
        calls.append(len(rocks))
        if len(calls) == 2:
            raise RuntimeError("bad frame")
        return ("poses of", len(rocks))

    segmenter = AsyncSegmenter(ImageSegmenter(SquareModel()), generate_poses)
    params = branch_params(asynchronous=True)
    try:
        assert segmenter.segment(*frame_and_cameras(0), np.eye(4), params).poses == ("poses of", 1)
        segmenter.segment(*frame_and_cameras(1), np.eye(4), params)  # frame 1 fails on the worker
        assert isinstance(segmenter._future.exception(10.0), RuntimeError)
        with pytest.raises(RuntimeError, match="bad frame"):  # reported by the step that collects it
            segmenter.segment(*frame_and_cameras(2), np.eye(4), params)
        out = segmenter.segment(*frame_and_cameras(3), np.eye(4), params)
        assert out.details.masks.frame_index == 0  # the last good output, while frame 3 runs
        segmenter._future.result(10.0)
        out = segmenter.segment(*frame_and_cameras(4), np.eye(4), params)
        assert out.details.masks.frame_index == 3 and out.poses == ("poses of", 1)
    finally:
        segmenter.close()


def test_without_waiting_for_the_first_output_a_step_has_no_rocks_until_one_finished() -> None:
    model = SquareModel(block_after_first=True)
    model.calls = 1  # block from the first call on
    segmenter = AsyncSegmenter(ImageSegmenter(model), wait_first=False)
    params = branch_params(asynchronous=True)
    try:
        out = segmenter.segment(*frame_and_cameras(0), np.eye(4), params)
        assert out.rocks == () and out.details is None
        model.release.set()
        segmenter._future.result(10.0)
        assert len(segmenter.segment(*frame_and_cameras(1), np.eye(4), params).rocks) == 1
    finally:
        model.release.set()
        segmenter.close()


def test_run_segmenters_asynchronously_wraps_each_source_with_the_pipelines_pose_generator() -> None:
    class FakePipeline:
        segmenters = (ImageSegmenter(SquareModel()),)

        def generate_poses(self, source, rocks, params):
            return ("poses of", source)

    pipeline = FakePipeline()
    inner = pipeline.segmenters[0]
    stop = run_segmenters_asynchronously(pipeline)
    try:
        (wrapped,) = pipeline.segmenters
        assert isinstance(wrapped, AsyncSegmenter) and wrapped.source is inner and wrapped.name == "img"
        out = wrapped.segment(*frame_and_cameras(0), np.eye(4), branch_params(asynchronous=True))
        assert out.poses == ("poses of", "img")
    finally:
        stop()
    assert wrapped._executor is None
