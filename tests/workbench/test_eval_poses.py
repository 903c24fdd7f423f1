"""`workbench eval poses`: the report's keys, and the independent feasibility check catching infeasible poses."""

import dataclasses

import numpy as np
import pytest

from pipeline.config import PipelineParams
from pipeline.frames import RockTruth
from workbench.eval import poses
from workbench.sim.source import SimSource


@pytest.fixture(scope="module")
def stepped(new_pipeline):
    pipeline = new_pipeline()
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


def _cube(T_base_rock: np.ndarray) -> RockTruth:
    import trimesh

    box = trimesh.creation.box((0.2, 0.2, 0.2))
    return RockTruth(1, np.asarray(box.vertices), np.asarray(box.faces, np.int32), T_base_rock)


def test_upward_area_within_the_angles_on_cubes():
    up, angles = np.array([0.0, 0.0, 1.0]), (np.deg2rad(32.0), np.deg2rad(47.0))
    # Upright: only the top faces up (the sides are vertical), and it is flat.
    assert poses.upward_area_within([_cube(np.eye(4))], up, angles).tolist() == [100.0, 100.0]
    # Rolled 45 deg about x: two faces up, each 45 deg from z; then 40 deg: faces at 40 and 50 deg, the 40-deg one
    # within 47 deg only, the 50-deg one in neither; equal areas, so half the upward area.
    rolled = np.eye(4)
    for roll_deg, expected in ((45.0, [0.0, 100.0]), (40.0, [0.0, 50.0])):
        c, s = np.cos(np.deg2rad(roll_deg)), np.sin(np.deg2rad(roll_deg))
        rolled[:3, :3] = [[1, 0, 0], [0, c, -s], [0, s, c]]
        np.testing.assert_allclose(poses.upward_area_within([_cube(rolled)], up, angles), expected, atol=1e-9)
    # Two rocks pool their areas; no rock, no upward surface.
    both = poses.upward_area_within([_cube(np.eye(4)), _cube(rolled)], up, angles)
    np.testing.assert_allclose(both, [100 / 3, 200 / 3], atol=1e-9)
    assert np.isnan(poses.upward_area_within([], up, angles)).all()


def test_summary_per_rock_count():
    frames = [
        poses.FramePoses(2, np.array([5.0, 15.0]), np.array([True, True]), {"output": 2, "proto": 4}),
        poses.FramePoses(0, np.zeros(0), np.zeros(0, bool), {"output": 0, "proto": 1}),
    ]
    m = poses.summarise(2, frames)
    assert m["avg_count"] == 1.0 and m["per_rock"] == 0.5 and m["avg_abs_pitch_deg"] == 10.0
    assert m["feasible_pct"] == 100.0 and m["stage_counts_per_frame"]["proto"] == 2.5 and m["frames"] == 2
    assert m["upward_area_within_soft_pct"] is None  # FramePoses made without the scene's truth
    frames = [dataclasses.replace(f, upward_area_within_pct=(20.0 + 10 * i, 5.0)) for i, f in enumerate(frames)]
    m = poses.summarise(2, frames)
    assert m["upward_area_within_soft_pct"] == 25.0 and m["upward_area_within_hard_pct"] == 5.0


@pytest.mark.slow
def test_labels_share_stages_1_to_3_and_get_what_each_gets_alone(new_pipeline):
    built: list[bool] = []

    def pipeline(image_branch: bool):
        built.append(image_branch)
        return new_pipeline(image_branch)

    together, _ = poses.evaluate((1,), 1, 3, 0, pipeline, PipelineParams(), labels=("pcl", "pcl+img"))
    assert built == [True]  # one pipeline for the config, with the image branch that pcl+img needs
    alone = {label: poses.evaluate((1,), 1, 3, 0, pipeline, PipelineParams(), labels=(label,))[0] for label in together}
    assert built == [True, False, True]  # the image branch only where a source needs it
    for label in ("pcl", "pcl+img"):
        row = together[label]["rocks_1"]
        assert row == alone[label][label]["rocks_1"]
        assert {"avg_count", "avg_abs_pitch_deg", "feasible_pct", "per_rock", "stage_counts_per_frame"} <= set(row)
        assert row["frames"] == 3
        assert row["feasible_pct"] in (None, 100.0)
    assert together["pcl"] != together["pcl+img"]  # each label's own sources
