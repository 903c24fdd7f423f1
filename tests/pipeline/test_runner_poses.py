"""Stage 4 in the runner: ranked, feasible poses on a simulated scene, the visited pose, and a plug-in source."""

import dataclasses

import numpy as np
import pytest
from support.frames import a_frame_later

from pipeline.breaking_poses import RockCloud
from pipeline.config import PipelineParams
from pipeline.geometry import invert, transform_points
from pipeline.grizzly_model import load_grizzly_model
from pipeline.prioritisation import PoseProcessor
from pipeline.robot import Role
from pipeline.runner import Pipeline, SourceRocks
from workbench.sim.source import SimSource, default_rig


def make(segmenters=()) -> Pipeline:
    source = SimSource("rocks-3", n_frames=1, seed=7)
    return Pipeline(
        source.robot,
        source.rig.robot_calibration(),
        grizzly=source.rig.grate.description(),
        grizzly_model=load_grizzly_model(source.rig.grate.model),
        segmenters=segmenters,
        workspace=source.rig.workspace,
    )


@pytest.fixture(scope="module")
def run():
    source = SimSource("rocks-3", n_frames=4, seed=7)
    pipeline = make()
    frames = [source.frame(i) for i in range(4)]
    results = [pipeline.step(f, PipelineParams()) for f in frames]
    return pipeline, frames, results


def test_every_output_pose_is_feasible_and_ranked(run):
    pipeline, frames, results = run
    params = PipelineParams()
    robot, dq = pipeline.robot, np.asarray(pipeline.calibration.joint_offsets)
    for result in results:
        assert {"pose_generation", "pose_processing"} <= set(result.timings_s)
        assert 0 < result.output_latency_s["cloud"] < result.output_latency_s["poses"]
        assert result.poses, "three rocks on the grate give poses"
        assert [p.rank for p in result.poses] == list(range(len(result.poses)))
        assert all(a.score >= b.score for a, b in zip(result.poses, result.poses[1:], strict=False))
        assert result.pose_counts["output"] == len(result.poses)
        for scored in result.poses:
            pose = scored.pose
            assert pose.tilt_rad <= params.pose_generation.theta_hard_rad + 1e-9
            tip = robot.tip_pose(scored.q, dq)[:3, 3]
            assert np.linalg.norm(tip - pose.position_base) <= params.reachability.position_tolerance_m
            joints = scored.q + dq
            assert np.all(joints >= robot.joint_limits[:, 0]) and np.all(joints <= robot.joint_limits[:, 1])
            assert 0.0 <= scored.criteria.min() and scored.criteria.max() <= 1.0
    # A parked hammer over a still scene: poses persist, so temporal consistency grows.
    assert max(p.temporal for p in results[-1].poses) == len(frames) - 1


def test_visited_pose_moves_the_best_pose_away(run):
    pipeline, frames, results = run
    best = results[-1].poses[0].pose.position_base
    pipeline.pose_visited(best)
    later = a_frame_later(frames[-1])
    result = pipeline.step(later, PipelineParams())
    assert np.linalg.norm(result.poses[0].pose.position_base - best) > 0.05


def test_centroid_generator_gives_vertical_poses_one_per_rock(run):
    _, frames, _ = run
    params = PipelineParams()
    params = dataclasses.replace(
        params, pose_generation=dataclasses.replace(params.pose_generation, generator="centroid")
    )
    result = make().step(frames[0], params)
    assert 0 < len(result.poses) <= len(result.rocks)
    for scored in result.poses:
        assert np.rad2deg(scored.pose.tilt_rad) < 1.0  # orthogonal to the (level) grate


class FlatRockSegmenter:
    """A stand-in second source: one flat 20 cm rock top on the grate, in the base frame."""

    name = "img"

    def segment(self, frame, cameras, T_base_aux, params, keep_rock_points=None):
        g = np.arange(-0.1, 0.1 + 1e-9, 0.01)
        x, y = (a.ravel() for a in np.meshgrid(g, g))
        points = np.column_stack([2.3 + x, 0.45 + y, np.full(len(x), 0.6)])
        rock = RockCloud("img", 1, points, 0.008, points.mean(axis=0), np.eye(3), np.array([0.1, 0.1, 0.0]))
        return SourceRocks((rock,), details={"masks": "shown to the user"})


def test_a_plugged_in_segmenter_feeds_stage_four(run):
    _, frames, _ = run
    result = make([FlatRockSegmenter()]).step(frames[0], PipelineParams())
    assert set(result.rock_clouds) == {"pcl", "img"} and "img_segmentation" in result.timings_s
    assert result.segmentation_details == {"img": {"masks": "shown to the user"}}
    img = [p for p in result.poses if p.pose.proto.source == "img"]
    assert len(img) == 1 and np.rad2deg(img[0].pose.tilt_rad) < 1.0
    # Sources not named in the parameters are left out.
    params = PipelineParams()
    only_pcl = dataclasses.replace(
        params, pose_generation=dataclasses.replace(params.pose_generation, sources=("pcl",))
    )
    result = make([FlatRockSegmenter()]).step(frames[0], only_pcl)
    assert all(p.pose.proto.source == "pcl" for p in result.poses)


class WarningSegmenter:
    """A source whose output carries a warning about itself (as the live loop's scheduler's do), and no rocks."""

    name = "img"

    def segment(self, frame, cameras, T_base_aux, params, keep_rock_points=None):
        return SourceRocks((), warnings=("img: its latest rocks are 3.0 s old",))


def test_a_sources_warnings_land_in_the_steps_warnings(run):
    _, frames, _ = run
    result = make([WarningSegmenter()]).step(frames[0], PipelineParams())
    assert "img: its latest rocks are 3.0 s old" in result.warnings
    assert result.rock_clouds["img"] == ()


class KeepRecordingSegmenter:
    """A source that keeps the rocks-stack filter the runner hands it each step, and gives no rocks."""

    name = "img"

    def __init__(self) -> None:
        self.keeps = []

    def segment(self, frame, cameras, T_base_aux, params, keep_rock_points=None):
        self.keeps.append(keep_rock_points)
        return SourceRocks(())


def test_sources_get_the_rocks_stacks_box_and_grizzly_filters(run):
    _, frames, _ = run
    recorder = KeepRecordingSegmenter()
    pipeline = make([recorder])
    result = pipeline.step(frames[0], PipelineParams())
    keep = recorder.keeps[0]
    # What the point-cloud branch kept as rock points passes; the grate's own points and the floor far off do not.
    assert len(result.cloud_rocks_aux) > 100 and keep(result.cloud_rocks_aux).all()
    T_aux_grizzly = invert(pipeline.calibration.T_base_aux) @ pipeline.grizzly.T_base_grizzly
    model = load_grizzly_model(default_rig().grate.model)
    on_grate = transform_points(T_aux_grizzly, model.points_grizzly[::25])
    assert len(on_grate) > 100 and not keep(on_grate.astype(np.float32)).any()
    off_box = result.cloud_rocks_aux[:10] + np.float32([5.0, 5.0, 0.0])
    assert not keep(off_box).any()
    assert keep(np.zeros((0, 3), np.float32)).shape == (0,)


def test_step_is_step_rocks_then_step_poses_and_stage_4_can_run_again_with_its_own_processor(run):
    _, frames, results = run
    pipeline = make()
    params = PipelineParams()
    own = PoseProcessor()
    for frame, expected in zip(frames, results, strict=True):
        rocks = pipeline.step_rocks(frame, params)
        assert rocks.result.poses == () and "pose_generation" not in rocks.result.timings_s
        again = pipeline.step_poses(rocks, params, own)
        result = pipeline.step_poses(rocks, params)
        for r in (again, result):
            assert [p.pose.position_base.tolist() for p in r.poses] == [
                p.pose.position_base.tolist() for p in expected.poses
            ]
            assert set(r.timings_s) == set(expected.timings_s)
            assert r.output_latency_s["poses"] >= r.output_latency_s["cloud"]
        assert [p.temporal for p in result.poses] == [p.temporal for p in expected.poses]
    # Each processor tracked the poses of every frame once: neither saw the other's calls.
    assert own is not pipeline.processor
    assert [p.temporal for p in again.poses] == [p.temporal for p in result.poses]


class PosingSegmenter(FlatRockSegmenter):
    """A source that hands over its rock's poses, made by `generate(source, rocks, params)` under `made_with`."""

    def __init__(self, generate, made_with) -> None:
        self.generate, self.made_with = generate, made_with

    def segment(self, frame, cameras, T_base_aux, params, keep_rock_points=None):
        rocks = super().segment(frame, cameras, T_base_aux, params).rocks
        self.poses = self.generate(self.name, rocks, self.made_with)
        return SourceRocks(rocks, None, self.poses, self.made_with.pose_generation)


def test_a_sources_own_poses_are_used_only_when_made_under_the_steps_parameters(run):
    _, frames, _ = run
    params = PipelineParams()
    pipeline = make()
    segmenter = PosingSegmenter(pipeline.generate_poses, params)
    result = make([segmenter]).step(frames[0], params)
    assert result.generated_poses["img"] is segmenter.poses  # taken as they were, not generated again
    assert any(p.pose.proto.source == "img" for p in result.poses)
    # Poses made under other settings (here a P_min larger than the rock, which leaves its cluster out) are
    # generated again under the step's.
    stricter = dataclasses.replace(
        params, pose_generation=dataclasses.replace(params.pose_generation, min_cluster_points=10_000)
    )
    segmenter = PosingSegmenter(pipeline.generate_poses, stricter)
    result = make([segmenter]).step(frames[0], params)
    assert segmenter.poses.poses == () and result.generated_poses["img"] is not segmenter.poses
    assert len(result.generated_poses["img"].poses) == 1


def test_the_swing_axis_is_the_same_at_every_configuration():
    """Stage 4 takes the swing axis once: the swing joint turns the arm about it, so no reading moves it."""
    pipeline = make()
    axis, dq = pipeline.swing_axis, np.asarray(pipeline.calibration.joint_offsets)
    for q in ([0.0, 0.0, 0.0, 0.0], [0.8, -0.4, 0.9, -0.7], [-1.0, 0.3, -0.2, 0.5]):
        T_base_joint = pipeline.robot.joint_frame(Role.SWING, np.array(q), dq)
        np.testing.assert_allclose(T_base_joint[:3, 3], axis.origin_base, atol=1e-12)
    assert axis.direction_base[2] > 0.99


def test_the_support_criterion_weighs_only_where_asked_and_the_site_numbers_come_with_every_frame(run):
    _, frames, results = run
    plain = results[-1]
    assert all(p.ends_on == "" and p.raw_criteria[4] == 0.0 for p in plain.poses)  # lambda_5 0: not computed
    site = plain.site
    assert site.rocks == len(plain.rock_clouds["pcl"]) > 0 and site.offered == len(plain.poses)
    assert 0 < site.occupancy < 1 and site.oversize >= 0 and site.since_clear_s is None  # never seen clear
    pipeline = make()
    params = PipelineParams()
    weighted = dataclasses.replace(params, prioritisation=dataclasses.replace(params.prioritisation, lambda_support=5))
    for frame in frames:
        result = pipeline.step(frame, weighted)
    assert {p.ends_on for p in result.poses} <= {"bar", "opening", "rock"} and result.poses
    margins = np.array([p.raw_criteria[4] for p in result.poses])
    assert np.all(np.abs(margins) <= params.prioritisation.support_clip_m) and np.ptp(margins) > 0
    # The same poses as without the weight, ranked with it: the best supported ones move up.
    assert sorted(p.pose.position_base.tolist() for p in result.poses) == sorted(
        p.pose.position_base.tolist() for p in plain.poses
    )
    assert np.corrcoef([p.rank for p in result.poses], margins)[0, 1] < 0
