"""Synchronising a bag's messages into frames (workbench/sources/bag_sync.py): joint states interpolated to the
image stamps, cameras paired within the tolerance, and what cannot be paired skipped and counted."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from workbench.ros import messages as m
from workbench.sources.bag import open_bag_source
from workbench.sources.bag_sync import interpolate_joints


def test_interpolation_exact_sample_midpoint_and_limits():
    stamps = np.array([0, 100, 200]) * 10**6
    q = np.array([[0.0, 1.0], [0.1, 2.0], [0.3, 2.0]])
    np.testing.assert_array_equal(interpolate_joints(stamps, q, 100 * 10**6, 10**9)[0], [0.1, 2.0])
    np.testing.assert_allclose(interpolate_joints(stamps, q, 125 * 10**6, 10**9)[0], [0.15, 2.0])
    assert interpolate_joints(stamps, q, -1, 10**9) == (None, "before the first joint state")
    assert interpolate_joints(stamps, q, 201 * 10**6, 10**9) == (None, "after the last joint state")
    assert interpolate_joints(stamps, q, 150 * 10**6, 50 * 10**6)[0] is None  # samples 100 ms apart: a gap
    assert interpolate_joints(np.zeros(0), np.zeros((0, 2)), 0, 1)[0] is None


def test_interpolation_turns_the_short_way_across_pi():
    q, _ = interpolate_joints(np.array([0, 10]), np.array([[np.pi - 0.1], [-np.pi + 0.1]]), 5, 100)
    assert abs(abs(q[0]) - np.pi) < 1e-9  # through pi, not through 0


def test_joint_state_interpolated_to_the_image_stamp_not_the_last_sample(tmp_path, bag_format, bags):
    """Joint states at 50 Hz, 7 ms off the image stamps, logged before the images: a moving arm's angles at the
    image stamp are the line between the samples on either side (a stale sample would lag by up to 20 ms)."""
    events = bags.synthetic(bag_format, 4, joints=False)
    velocity = np.array([0.5, -0.2, 0.1, 1.0])  # rad/s
    for k in range(-2, 4 * 5 + 2):
        t = bags.T0 + k * 20_000_000 + 7_000_000
        q = 0.1 + velocity * (t - bags.T0) / 1e9
        events.write(bags.TM.joint_states, m.JOINT_STATE, t, events.factory.joint_state(t, bags.JOINTS, q))
    frames = list(open_bag_source(bags.write(events, tmp_path, bag_format), bags.RIG))
    assert len(frames) == 4
    for frame in frames:
        np.testing.assert_allclose(frame.q, 0.1 + velocity * frame.index * bags.PERIOD / 1e9, atol=1e-12)


def test_frames_outside_the_joint_states_are_skipped_and_counted(tmp_path, caplog, bags):
    events = bags.synthetic("ros2.mcap", 5)
    events.drop(bags.TM.joint_states, 4)  # the last frame's joint state
    events.drop(bags.TM.joint_states, 0)  # the first frame's
    source = open_bag_source(bags.write(events, tmp_path, "ros2.mcap"), bags.RIG)
    assert [round(f.stamp - 1.7e9, 1) for f in source] == [0.1, 0.2, 0.3]
    assert source.stats.skipped == {"frame before the first joint state": 1, "frame after the last joint state": 1}
    assert "left/zed_node/rgb/image_rect_color message 0" in caplog.text


def test_joint_gap_larger_than_the_map_allows_skips_the_frame(tmp_path, bags):
    events = bags.synthetic("ros2.mcap", 5)
    events.drop(bags.TM.joint_states, 2)
    tm = dataclasses.replace(bags.TM, joint_max_gap_s=0.15)  # samples 0.2 s apart around frame 2
    source = open_bag_source(bags.write(events, tmp_path, "ros2.mcap"), bags.RIG, tm)
    assert len(list(source)) == 4
    assert source.stats.skipped == {"frame between joint states further apart than joint_max_gap_s": 1}


@pytest.mark.parametrize("bag_format", ["ros1.bag", "ros2.mcap"])
def test_cameras_paired_within_the_tolerance_and_unpaired_ones_counted(tmp_path, bag_format, bags):
    events = bags.synthetic(bag_format, 6)
    for i in range(6):  # the right camera runs 8 ms late: within 20 ms
        for topic in (bags.RIGHT.colour, bags.RIGHT.depth, bags.RIGHT.camera_info):
            events.restamp(topic, i, bags.T0 + i * bags.PERIOD + 8_000_000)
    for topic in (bags.RIGHT.colour, bags.RIGHT.depth):  # frame 3's right capture is lost
        events.drop(topic, 3)
    source = open_bag_source(bags.write(events, tmp_path, bag_format), bags.RIG)
    frames = list(source)
    assert [round((source.stamp_ns(f.index) - bags.T0) / bags.PERIOD) for f in frames] == [0, 1, 2, 4, 5]
    assert frames[3].cameras[1].stamp - frames[3].cameras[0].stamp == pytest.approx(0.008, abs=1e-6)
    assert source.stats.skipped == {"left capture without a partner within the tolerance": 1}
    assert "frames; messages read" in source.summary_lines()[0]


def test_cameras_further_apart_than_the_tolerance_are_never_mixed(tmp_path, bags):
    events = bags.synthetic("ros2.mcap", 4)
    for i in range(4):
        for topic in (bags.RIGHT.colour, bags.RIGHT.depth, bags.RIGHT.camera_info):
            events.restamp(topic, i, bags.T0 + i * bags.PERIOD + 50_000_000)
    source = open_bag_source(bags.write(events, tmp_path, "ros2.mcap"), bags.RIG)
    assert list(source) == []
    assert sum(source.stats.skipped.values()) == 8  # every capture of both cameras


def test_colour_without_its_depth_is_skipped(tmp_path, bags):
    events = bags.synthetic("ros2.mcap", 4)
    events.drop(bags.LEFT.depth, 1)
    source = open_bag_source(bags.write(events, tmp_path, "ros2.mcap"), bags.RIG)
    assert len(list(source)) == 3
    assert source.stats.skipped == {
        "left colour without depth": 1,
        "right capture without a partner within the tolerance": 1,
    }
