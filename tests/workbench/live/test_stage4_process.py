"""Stage 4 in a process of its own (`--stage4-process`): what it is sent, what comes back, and how it fails."""

from __future__ import annotations

import dataclasses
import functools
import os
import signal

import numpy as np
import pytest
from support.results import result_without_clouds
from support.stage4 import broken_stage4, recording_stage4

from pipeline.config import PipelineParams
from pipeline.frames import SourceRocks
from pipeline.runner import RocksStep
from workbench.live.loop import run_loop
from workbench.live.stage4_process import Stage4Error, Stage4Process


def rocks_step(index: int) -> RocksStep:
    result = dataclasses.replace(
        result_without_clouds(),
        frame_index=index,
        cloud_aux=np.ones((100, 3), np.float32),
        cloud_rocks_aux=np.ones((5, 3), np.float32),
        segmentation_details={"img": "masks"},
        timings_s={"bilateral": 0.005},
    )
    return RocksStep(result, np.zeros(4), 0.0, {"img": SourceRocks((), details="masks")})


def test_stage_4_runs_in_its_process_without_the_large_intermediates_and_keeps_its_state():
    stage4 = Stage4Process(recording_stage4)
    try:
        stage4.pose_visited(np.array([1.0, 2.0, 3.0]))
        first = stage4.step_poses(rocks_step(0), PipelineParams())
        second = stage4.step_poses(rocks_step(1), PipelineParams())
        assert stage4.cpu_s() > 0
    finally:
        stage4.close()
    sent = first.pose_counts
    assert sent["pid"] != os.getpid()
    assert (sent["cameras"], sent["cloud_aux"], sent["segmentation_details"]) == (0, 0, 0)  # not sent
    assert sent["cloud_rocks_aux"] == 5  # what stage 4 reads is
    assert first.generated_poses["sources"] == {"img": (None, 0)}  # a source's rocks without its masks
    # The Result is the loop's own, with stage 4's fields from the process.
    assert len(first.cloud_aux) == 100 and first.segmentation_details == {"img": "masks"}
    assert first.timings_s == {"bilateral": 0.005, "pose_generation": 0.001}
    # The visited pose went with the first step, and the process keeps it.
    assert first.generated_poses["visited"] == second.generated_poses["visited"] == [[1.0, 2.0, 3.0]]
    assert second.frame_index == 1


def test_a_failed_step_is_raised_with_its_traceback_and_the_next_one_goes_on():
    stage4 = Stage4Process(functools.partial(recording_stage4, fail_on=1))
    try:
        stage4.step_poses(rocks_step(0), PipelineParams())
        with pytest.raises(Stage4Error, match=r"(?s)ValueError: frame 1 is bad"):
            stage4.step_poses(rocks_step(1), PipelineParams())
        assert stage4.step_poses(rocks_step(2), PipelineParams()).frame_index == 2
    finally:
        stage4.close()
    assert stage4._process.exitcode == 0  # ended by close()


def test_a_factory_that_fails_and_a_process_that_dies_are_said_on_the_next_step():
    broken = Stage4Process(broken_stage4)
    try:
        with pytest.raises(Stage4Error, match=r"(?s)could not be built.*no machine description here"):
            broken.step_poses(rocks_step(0), PipelineParams())
    finally:
        broken.close()
    stage4 = Stage4Process(recording_stage4)
    try:
        stage4.step_poses(rocks_step(0), PipelineParams())
        os.kill(stage4._process.pid, signal.SIGKILL)
        stage4._process.join(10.0)
        with pytest.raises(Stage4Error, match=r"ended \(exit code -9\)"):
            stage4.step_poses(rocks_step(1), PipelineParams())
    finally:
        stage4.close()


def test_a_stage_4_of_its_own_needs_the_overlap():
    with pytest.raises(ValueError, match="only with overlap"):
        run_loop([], None, PipelineParams, overlap=False, step_poses=lambda rocks, params: None)


@pytest.mark.slow
def test_the_processs_poses_and_tracks_are_those_of_the_pipeline_in_this_one():
    from workbench.pipelines import make_pipeline
    from workbench.sim.source import SimSource

    source = SimSource("rocks-3", n_frames=3, seed=7)
    params = PipelineParams()
    whole, rocks_only = make_pipeline(source.rig), make_pipeline(source.rig)
    stage4 = Stage4Process(functools.partial(make_pipeline, source.rig))
    try:
        for index in range(3):
            frame = source.frame(index)
            expected = whole.step(frame, params)
            got = stage4.step_poses(rocks_only.step_rocks(frame, params), params)
            assert got.poses, "three rocks on the grate give poses"
            assert [p.pose.position_base.tolist() for p in got.poses] == [
                p.pose.position_base.tolist() for p in expected.poses
            ]
            assert [p.temporal for p in got.poses] == [p.temporal for p in expected.poses]  # tracked there
            assert got.pose_counts == expected.pose_counts and set(got.timings_s) == set(expected.timings_s)
    finally:
        stage4.close()
    assert max(p.temporal for p in got.poses) == 2
