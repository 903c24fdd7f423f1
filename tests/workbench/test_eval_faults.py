"""`eval faults` in small: a joint jump and a halved depth, with the guards and without, on the same frames."""

from __future__ import annotations

import dataclasses

import pytest

from pipeline.config import PipelineParams, PlausibilityParams
from workbench.eval.faults import FAULTS, evaluate, fault_table
from workbench.pipelines import make_pipeline
from workbench.sim.source import SimSource


@pytest.mark.slow
def test_the_guards_catch_the_faults_that_poisoned_the_state_and_leave_no_ghosts(rig):
    source = SimSource("sweep-2", n_frames=12, seed=5)
    frames = [source.frame(i) for i in range(12)]
    chosen = [f for f in FAULTS if f.name in ("joint_jump", "depth_half")]
    on = make_pipeline(rig).effective_params(PipelineParams())
    off = dataclasses.replace(on, plausibility=PlausibilityParams(enabled=False))
    guarded = evaluate(frames, lambda: make_pipeline(rig), on, chosen, at=5, log=lambda line: None)
    unguarded = evaluate(frames, lambda: make_pipeline(rig), off, chosen, at=5, log=lambda line: None)
    jump, half = guarded["joint_jump"], guarded["depth_half"]
    assert jump["detected"] and jump["guard"] == ["joint_speed"] and jump["frames_failed"] == 1
    assert jump["frames_to_detect"] == 0 and jump["ghost_points_once_detected"] == 0
    assert half["detected"] and half["guard"] == ["depth_scale"] and half["frames_failed"] == 0
    for row in (jump, half):  # the frames after the fault are those of a source that dropped the faulty input
        assert row["ghost_points_beyond_dropping"] == 0 and row["frames_to_recover"] == 0 and row["false_poses"] == 0
    # Without the guards the same faults pass unseen and put points where nothing is.
    assert not unguarded["joint_jump"]["detected"] and unguarded["joint_jump"]["ghost_points_during"] > 100
    assert not unguarded["depth_half"]["detected"] and unguarded["depth_half"]["ghost_points_during"] > 100
    table = fault_table(guarded).splitlines()
    assert table[2].startswith("| joint_jump | yes | joint_speed | 0 | 1 | 0 | 0 | ")
    assert table[2].endswith("| 0 | 0 | 0 |")
    assert unguarded["joint_jump"]["frames_to_detect"] is None
