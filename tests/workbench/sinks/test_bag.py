"""The output bag (workbench/sinks/bag.py): ranked poses and the robot-free cloud in the base frame, with the
input stamps."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.geometry import make_T, rot_x, rot_z
from workbench.ros.bagfile import SIM_STAMP_ORIGIN_NS
from workbench.sinks.bag import BagSink, output_stamps, read_output_bag
from workbench.sources.bag import open_bag_source


def fake_result(n_poses: int, T_base_aux: np.ndarray) -> SimpleNamespace:
    rng = np.random.default_rng(n_poses)
    poses = []
    for rank in range(n_poses):
        R = rot_z(0.3 * rank) @ rot_x(np.pi - 0.1 * rank)
        pose = SimpleNamespace(position_base=rng.random(3), R_base_pose=R)
        poses.append(SimpleNamespace(pose=pose, rank=rank))
    poses.reverse()  # the sink writes rank order whatever the tuple's order
    cloud = rng.random((50, 3)).astype(np.float32)
    return SimpleNamespace(poses=tuple(poses), T_base_aux=T_base_aux, cloud_scene_aux=cloud)


@pytest.mark.parametrize("name", ["out.bag", "out.mcap"])
def test_sink_writes_ranked_poses_and_the_cloud_in_the_base_frame_with_input_stamps(tmp_path, name, bags):
    T_base_aux = make_T(rot_z(0.5), np.array([2.0, 0.1, 0.4]))
    sink = BagSink(tmp_path / name, base_frame="base_link", stamp_ns=lambda f: bags.T0 + 7 + f.index * bags.PERIOD)
    results = [fake_result(n, T_base_aux) for n in (3, 0, 5)]
    for i, result in enumerate(results):
        sink.log_frame(bags.make_frame(i), result)
    sink.close()
    sink.close()
    poses, clouds = read_output_bag(tmp_path / name)
    assert (
        [p.stamp_ns for p in poses] == [c.stamp_ns for c in clouds] == [bags.T0 + 7 + i * bags.PERIOD for i in range(3)]
    )
    assert {p.frame_id for p in poses + clouds} == {"base_link"}
    for got_poses, got_cloud, result in zip(poses, clouds, results, strict=True):
        ranked = sorted(result.poses, key=lambda p: p.rank)
        np.testing.assert_allclose(got_poses.positions, np.reshape([p.pose.position_base for p in ranked], (-1, 3)))
        np.testing.assert_allclose(
            got_poses.rotations, np.reshape([p.pose.R_base_pose for p in ranked], (-1, 3, 3)), atol=1e-12
        )
        want = result.cloud_scene_aux @ T_base_aux[:3, :3].T + T_base_aux[:3, 3]
        np.testing.assert_allclose(got_cloud.cloud, want, atol=1e-6)


def test_output_stamps_are_the_bags_exact_input_stamps_or_the_simulators_time(tmp_path, bags):
    events = bags.synthetic("ros2.mcap", 3)
    events.restamp(bags.LEFT.colour, 1, bags.T0 + bags.PERIOD + 123)  # nanoseconds a float of 1.7e9 s cannot hold
    events.restamp(bags.LEFT.depth, 1, bags.T0 + bags.PERIOD + 123)
    events.restamp(bags.LEFT.camera_info, 1, bags.T0 + bags.PERIOD + 123)
    source = open_bag_source(bags.write(events, tmp_path, "ros2.mcap"), bags.RIG)
    stamps = output_stamps(source)
    assert [stamps(f) for f in source] == [bags.T0, bags.T0 + bags.PERIOD + 123, bags.T0 + 2 * bags.PERIOD]
    assert output_stamps([])(bags.make_frame(2)) == SIM_STAMP_ORIGIN_NS + 2 * bags.PERIOD
