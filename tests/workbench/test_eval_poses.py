"""`workbench eval poses`: the report's keys, and the independent feasibility check catching infeasible poses."""

import dataclasses

import numpy as np
import pytest

from pipeline.config import PipelineParams, load_machine
from workbench.eval import poses
from workbench.pipelines import make_pipeline
from workbench.sim.source import DEFAULT_MACHINE, SimSource, nominal_calibration


@pytest.fixture(scope="module")
def stepped():
    pipeline = make_pipeline(load_machine(DEFAULT_MACHINE), nominal_calibration())
    source = SimSource("rocks-3", 2, 11)
    result = None
    for i in range(2):
        result = pipeline.step(source.frame(i), PipelineParams())
    return pipeline, result


def test_feasibility_check_accepts_the_outputs_and_catches_a_wrong_joint_solution(stepped):
    pipeline, result = stepped
    params = PipelineParams()
    assert result.poses and poses.feasible(result, pipeline, params).all()
    bad = dataclasses.replace(result.poses[0], q=result.poses[0].q + np.array([0.0, 0.05, 0.0, 0.0]))
    tampered = dataclasses.replace(result, poses=(bad, *result.poses[1:]))
    ok = poses.feasible(tampered, pipeline, params)
    assert not ok[0] and ok[1:].all()
    strict = dataclasses.replace(
        params, pose_generation=dataclasses.replace(params.pose_generation, theta_hard_rad=1e-3)
    )
    expected = [p.pose.tilt_rad <= 1e-3 + 1e-9 for p in result.poses]  # the hard constraint decides alone
    assert poses.feasible(result, pipeline, strict).tolist() == expected and not all(expected)


def test_summary_per_rock_count():
    frames = [
        poses.FramePoses(2, np.array([5.0, 15.0]), np.array([True, True]), {"output": 2, "proto": 4}),
        poses.FramePoses(0, np.zeros(0), np.zeros(0, bool), {"output": 0, "proto": 1}),
    ]
    m = poses.summarise(2, frames)
    assert m["avg_count"] == 1.0 and m["per_rock"] == 0.5 and m["avg_abs_pitch_deg"] == 10.0
    assert m["feasible_pct"] == 100.0 and m["stage_counts_per_frame"]["proto"] == 2.5 and m["frames"] == 2


@pytest.mark.slow
def test_labels_share_stages_1_to_3_and_get_what_each_gets_alone():
    desc = load_machine(DEFAULT_MACHINE)
    built: list[bool] = []

    def pipeline(image_branch: bool):
        built.append(image_branch)
        return make_pipeline(desc, nominal_calibration(), image_branch=image_branch)

    together = poses.evaluate((1,), 1, 3, 0, pipeline, PipelineParams(), labels=("pcl", "pcl+img"))
    assert built == [True]  # one pipeline for the config, with the image branch that pcl+img needs
    alone = {label: poses.evaluate((1,), 1, 3, 0, pipeline, PipelineParams(), labels=(label,)) for label in together}
    assert built == [True, False, True]  # the image branch only where a source needs it
    for label in ("pcl", "pcl+img"):
        row = together[label]["rocks_1"]
        assert row == alone[label][label]["rocks_1"]
        assert {"avg_count", "avg_abs_pitch_deg", "feasible_pct", "per_rock", "stage_counts_per_frame"} <= set(row)
        assert row["frames"] == 3
        assert row["feasible_pct"] in (None, 100.0)
    assert together["pcl"] != together["pcl+img"]  # each label's own sources
