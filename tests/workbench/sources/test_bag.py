"""Playing ROS bags as a source (workbench/sources/bag.py): frames in (ROS 1, ROS 2 MCAP and sqlite3) losslessly
or at the sample's encodings, and bad input, each named by its topic and message index.

Bags are built from small synthetic frames (the `bags` fixture, tests/workbench/conftest.py), then edited message
by message to make each kind of damage."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest

from workbench.ros import messages as m
from workbench.ros.bagfile import BagError
from workbench.sources.bag import open_bag_source


def test_lossless_round_trip_of_every_camera_field(tmp_path, bag_format, bags):
    source = open_bag_source(bags.write(bags.synthetic(bag_format), tmp_path, bag_format), bags.RIG)
    frames = list(source)
    assert [f.index for f in frames] == list(range(5))
    assert source.camera_names == ["left", "right"]
    for got in frames:
        want = bags.make_frame(got.index)
        assert got.stamp == pytest.approx(1.7e9 + want.stamp, abs=1e-6)
        assert source.stamp_ns(got.index) == bags.T0 + got.index * bags.PERIOD
        np.testing.assert_array_equal(got.q, want.q)
        assert got.truth is None
        for a, b in zip(got.cameras, want.cameras, strict=True):
            assert a.name == b.name
            np.testing.assert_array_equal(a.rgb, b.rgb)
            np.testing.assert_array_equal(a.depth_m, b.depth_m)  # NaN where NaN
            assert a.depth_m.dtype == np.float32 and a.rgb.dtype == np.uint8
            np.testing.assert_array_equal(a.K, b.K)
            np.testing.assert_allclose(a.T_aux_cam, b.T_aux_cam, atol=1e-12)  # via the tf_static chain
    assert source.stats.frames == 5 and not source.stats.skipped


@pytest.mark.parametrize("bag_format", ["ros1.bag", "ros2.mcap"])
def test_sample_encodings_jpeg_colour_and_millimetre_depth(tmp_path, bag_format, bags):
    source = open_bag_source(
        bags.write(bags.synthetic(bag_format, 2, colour="jpeg", depth="16UC1", smooth=True), tmp_path, bag_format),
        bags.RIG,
    )
    got = list(source)[1].cameras[0]
    want = bags.make_frame(1, smooth=True).cameras[0]
    np.testing.assert_array_equal(np.isnan(got.depth_m), np.isnan(want.depth_m))
    assert np.nanmax(np.abs(got.depth_m - want.depth_m)) <= 0.0005 + 1e-6  # half a millimetre
    assert np.abs(got.rgb.astype(int) - want.rgb).mean() < 2  # JPEG is lossy, the channels stay in their order


def test_max_frames_stops_early(tmp_path, bags):
    path = bags.write(bags.synthetic("ros2.mcap", 5), tmp_path, "ros2.mcap")
    assert [f.index for f in open_bag_source(path, bags.RIG, max_frames=2)] == [0, 1]
    assert list(open_bag_source(path, bags.RIG, max_frames=0)) == []


def test_sample_recording_plays(sample_bag, rig):
    source = open_bag_source(sample_bag, rig)
    frames = list(source)
    assert len(frames) >= 3 and not source.stats.skipped
    assert [c.rgb.shape for c in frames[0].cameras] == [(600, 960, 3)] * 2


def test_missing_topic(tmp_path, bag_format, bags):
    events = bags.synthetic(bag_format, 2)
    events.drop(bags.RIGHT.depth)
    with pytest.raises(BagError, match=r"topic /right/zed_node/depth/depth_registered \(right depth\) is not in"):
        open_bag_source(bags.write(events, tmp_path, bag_format), bags.RIG)


def test_corrupt_bag_mid_stream_stops_with_the_last_message_read(tmp_path, bag_format, bags):
    """Big enough for several chunks (pages): 64 kB overwritten a third of the way in break a chunk (page) of each
    format, found while reading, after the first frames. (Damage inside image data that leaves the structure
    intact can go unnoticed: rosbags writes no chunk checksums.)"""
    path = bags.write(bags.synthetic(bag_format, 12, h=240, w=320), tmp_path, bag_format)
    target = bags.data_file(path)
    data = bytearray(target.read_bytes())
    k = len(data) * 3 // 10
    data[k : k + 65536] = np.random.default_rng(0).bytes(65536)
    target.write_bytes(bytes(data))
    source = open_bag_source(path, bags.RIG)
    frames = []
    with pytest.raises(BagError, match=r"unreadable after \d+ messages \(the last read: /\S+ message \d+\)") as e:
        for frame in source:
            frames.append(frame)
    assert 0 < len(frames) < 12, e.value


def test_unknown_encoding_on_the_first_message_stops_the_run(tmp_path, bag_format, bags):
    events = bags.synthetic(bag_format, 3)
    events.edit(bags.LEFT.colour, 0, encoding="yuv422")
    with pytest.raises(BagError, match=r"image_rect_color message 0 .*unknown colour encoding 'yuv422'"):
        open_bag_source(bags.write(events, tmp_path, bag_format), bags.RIG)


def test_unknown_encoding_later_skips_that_frame_with_a_warning(tmp_path, bag_format, caplog, bags):
    events = bags.synthetic(bag_format, 4)
    events.edit(bags.RIGHT.depth, 2, encoding="yuv422")
    source = open_bag_source(bags.write(events, tmp_path, bag_format), bags.RIG)
    with caplog.at_level(logging.WARNING, "workbench.sources.bag"):
        stamps = [round((source.stamp_ns(f.index) - bags.T0) / bags.PERIOD) for f in source]
    assert stamps == [0, 1, 3]
    assert source.stats.skipped == {f"{bags.RIGHT.depth}: image undecodable": 1}
    assert f"{bags.RIGHT.depth} message 2" in caplog.text and "unknown depth encoding 'yuv422'" in caplog.text


def test_depth_size_not_matching_camera_info(tmp_path, bag_format, caplog, bags):
    small = np.ones((bags.H // 2, bags.W // 2), np.float32)
    events = bags.synthetic(bag_format, 4)
    bad = events.factory.image(bags.T0 + 2 * bags.PERIOD, "x", small, "32FC1")
    events.edit(bags.LEFT.depth, 2, height=bad.height, width=bad.width, step=bad.step, data=bad.data)
    source = open_bag_source(bags.write(events, tmp_path, bag_format), bags.RIG)
    assert len(list(source)) == 3
    assert (
        f"{bags.LEFT.depth} message 2" in caplog.text and "image is 16x10 but its CameraInfo says 32x20" in caplog.text
    )
    events = bags.synthetic(bag_format, 2)
    events.edit(bags.LEFT.depth, 0, height=bad.height, width=bad.width, step=bad.step, data=bad.data)
    with pytest.raises(BagError, match=r"depth_registered message 0 .*image is 16x10 but its CameraInfo says 32x20"):
        open_bag_source(bags.write(events, tmp_path / "first", bag_format), bags.RIG)


def test_non_monotonic_stamps_drop_the_message_and_its_frame(tmp_path, bag_format, caplog, bags):
    events = bags.synthetic(bag_format, 5)
    events.restamp(bags.RIGHT.colour, 3, bags.T0 + 1 * bags.PERIOD)  # message 3 stamped as message 1 was
    source = open_bag_source(bags.write(events, tmp_path, bag_format), bags.RIG)
    with caplog.at_level(logging.WARNING, "workbench.sources.bag"):
        stamps = [round((source.stamp_ns(f.index) - bags.T0) / bags.PERIOD) for f in source]
    assert stamps == [0, 1, 2, 4]
    reason = f"{bags.RIGHT.colour}: stamp not after the previous message's (non-monotonic)"
    assert source.stats.skipped[reason] == 1
    assert f"{bags.RIGHT.colour} message 3" in caplog.text


@pytest.mark.parametrize("bag_format", ["ros1.bag", "ros2.mcap"])
def test_joint_names_missing_from_the_joint_state(tmp_path, bag_format, bags):
    events = bags.synthetic(bag_format, 2)
    events.edit(bags.TM.joint_states, 0, name=["a", "b", "c", "d"])
    with pytest.raises(BagError, match=r"/joint_states message 0 .*joints \['swing', 'boom', 'arm', 'hammer'\]"):
        open_bag_source(bags.write(events, tmp_path, bag_format), bags.RIG)


def test_extrinsics_missing_from_tf_static_or_taken_from_a_calibration_file(tmp_path, bags):
    events = bags.synthetic("ros2.mcap", 2)
    events.drop(bags.TM.tf_static)
    path = bags.write(events, tmp_path, "ros2.mcap")
    with pytest.raises(BagError, match="no /tf_static in the bag"):
        open_bag_source(path, bags.RIG)
    calibration = tmp_path / "cameras.yaml"
    T = {c.name: c.T_aux_cam.tolist() for c in bags.make_frame(0).cameras}
    calibration.write_text(f"fixed: left\nT_aux_cams: {T}\n")
    frame = next(iter(open_bag_source(path, bags.RIG, camera_calibration=calibration)))
    np.testing.assert_array_equal(frame.cameras[1].T_aux_cam, bags.make_frame(0).cameras[1].T_aux_cam)
    wrong_aux = dataclasses.replace(bags.TM, aux_frame="world")
    path2 = bags.write(bags.synthetic("ros2.mcap", 2), tmp_path / "b", "ros2.mcap")
    with pytest.raises(BagError, match="does not connect the aux frame 'world' to left's frame"):
        open_bag_source(path2, bags.RIG, wrong_aux)


def test_the_controllers_visited_poses_are_handed_over_at_the_frame_they_precede(tmp_path, bags):
    events = bags.synthetic("ros2.mcap", n=3)
    f = events.factory
    Pose, Point, Quaternion = (f.types[f"geometry_msgs/msg/{n}"] for n in ("Pose", "Point", "Quaternion"))
    base = bags.RIG.machine_description().base_frame
    for t, frame_id, x in ((bags.T0 + 15 * bags.PERIOD // 10, base, 1.5), (bags.T0 + bags.PERIOD // 2, "camera", 9.0)):
        pose = Pose(position=Point(x=x, y=0.2, z=0.3), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
        msg = f.types[m.POSE_STAMPED](header=f.header(t, frame_id), pose=pose)
        events.write(bags.TM.pose_visited, m.POSE_STAMPED, t, msg)
    source = open_bag_source(bags.write(events, tmp_path, "ros2.mcap"), bags.RIG)
    handed = [source.take_visited(frame) for frame in source]
    assert [len(h) for h in handed] == [0, 0, 1]  # stamped between frames 1 and 2
    np.testing.assert_allclose(handed[2][0], [1.5, 0.2, 0.3])
    assert any("visited pose unusable" in reason for reason in source.stats.skipped)  # the one in the camera frame
