"""The whole pipeline on the second simulated site (the pedestal breaker, its smaller raised grate, its cameras): the
self-filter removes that machine, the robot-free cloud holds the grate and every rock, and the output poses are
ones that machine reaches. Nothing here is tuned to the second rig: it runs on the workbench's defaults."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.config import PipelineParams
from pipeline.geometry import transform_points
from pipeline.rig import load_rig
from workbench.eval import self_filter
from workbench.pipelines import make_pipeline
from workbench.sim.rigs import RIGS_DIR
from workbench.sim.source import SimSource

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def pedestal():
    return load_rig(RIGS_DIR / "pedestal.yaml")


@pytest.fixture(scope="module")
def rocks_run(pedestal):
    """A rocks-3 scene on the pedestal site, five frames, hammer parked; the last frame and its result."""
    source = SimSource("rocks-3", n_frames=5, seed=1002, rig=pedestal)
    pipeline = make_pipeline(pedestal)
    frames = [source.frame(i) for i in range(5)]
    results = [pipeline.step(f, PipelineParams()) for f in frames]
    return pipeline, frames[-1], results[-1]


def test_the_second_rig_leaves_its_workspace_to_the_workbench(pedestal):
    assert pedestal.workspace is None  # derived from the machine and the site, not copied from the lab's


def test_self_filter_recall_on_the_second_machine(pedestal):
    source = SimSource("sweep", n_frames=40, seed=0, rig=pedestal)
    frames = [source.frame(i) for i in range(0, 40, 4)]
    metrics = self_filter.evaluate(frames, lambda: make_pipeline(pedestal), PipelineParams(), paddings=(0.0,))
    assert metrics["masks"]["padding_0"]["overall"]["robot_recall"] >= 0.995
    assert metrics["sdf_3d"]["overall"]["robot_points"] > 1000


def test_robot_free_cloud_holds_the_grate_and_every_rock(pedestal, rocks_run):
    _, frame, result = rocks_run
    cloud_base = transform_points(result.T_base_aux, result.cloud_scene_aux.astype(np.float64))
    grate = pedestal.grate
    local = transform_points(np.linalg.inv(grate.T_base_grizzly), cloud_base)
    on_grate = (np.abs(local[:, :2]).max(axis=1) < grate.size_m / 2) & (np.abs(local[:, 2]) < 0.03)
    assert on_grate.sum() > 2000, "the grate's top is missing from the robot-free cloud"
    tree = cKDTree(cloud_base)
    assert len(frame.truth.rocks) == 3
    for rock in frame.truth.rocks:
        vertices_base = transform_points(rock.T_base_rock, rock.vertices_rock)
        top = vertices_base[vertices_base[:, 2] > np.percentile(vertices_base[:, 2], 70)]  # what the cameras see
        near = tree.query_ball_point(top, r=0.02, return_length=True)
        assert (near > 0).mean() > 0.5, f"rock {rock.rock_id} is missing from the robot-free cloud"
    assert len(result.rocks) == 3


def test_output_poses_are_reachable_by_the_pedestal_machine(rocks_run):
    pipeline, frame, result = rocks_run
    assert result.poses, result.pose_counts
    robot = pipeline.robot
    lower, upper = robot.joint_limits.T
    dq = pipeline.calibration.joint_offsets
    tolerance = PipelineParams().reachability.position_tolerance_m
    for scored in result.poses:
        q_model = scored.q + dq
        assert np.all(q_model >= lower - 1e-9) and np.all(q_model <= upper + 1e-9)
        tip = robot.fk(q_model[None], np.zeros(4))[0, robot.tip_index, :3, 3]
        assert np.linalg.norm(tip - scored.pose.position_base) <= tolerance
        # the poses lie on the rocks, over the grate
        local = transform_points(np.linalg.inv(frame.truth.T_base_grizzly), scored.pose.position_base[None])[0]
        assert np.abs(local[:2]).max() < 0.6 and local[2] > 0.0
