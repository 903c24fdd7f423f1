"""The live ROS 2 source on loopback: synthetic frames published over DDS as a driver would (`write_frame_messages`),
read back synchronised, with the newest frame kept when the consumer is behind, and stream stops reported."""

from __future__ import annotations

import itertools
import os
import queue
import threading
import time

import numpy as np
import pytest

from workbench.record import write_frame_messages, write_tf_static
from workbench.ros import messages as m
from workbench.ros.dds import LATCHED, QosProfile, participant
from workbench.sources.ros2 import Ros2Source

# A domain of its own per test (and per pytest process), so that tests never hear each other.
_domains = itertools.count(100 + (os.getpid() % 40) * 3)


class DdsPublisher:
    """What `write_frame_messages` writes, published on DDS instead of a bag."""

    def __init__(self, participant) -> None:
        self.participant = participant
        self.factory = m.MessageFactory(ros1=False)
        self.writers = {}
        self.skip: set[str] = set()  # topics not published (a stream that stopped)

    def write(self, topic, msgtype, t, msg, latched=False):
        if topic in self.skip:
            return
        if topic not in self.writers:
            qos = LATCHED if latched else QosProfile(reliable=True, depth=10)
            self.writers[topic] = self.participant.writer(topic, msgtype, qos)
        self.writers[topic].publish(msg)


class Collector:
    """Iterates a source on a thread of its own; `get()` waits for the next frame."""

    def __init__(self, source: Ros2Source) -> None:
        self.frames: queue.Queue = queue.Queue()
        self.thread = threading.Thread(target=lambda: [self.frames.put(f) for f in source], daemon=True)
        self.thread.start()

    def get(self, timeout: float = 5.0):
        return self.frames.get(timeout=timeout)


@pytest.fixture
def live(bags):
    """(source, publisher, publish(i)) on a fresh domain; publish(i) sends synthetic frame i (raw colour, 32FC1)."""
    network = participant(next(_domains), localhost=True)
    source = Ros2Source(network, bags.TM, bags.JOINTS, bags.RIG, stale_after_s=0.5, stop_after_s=4.0)
    source.subscribe()  # before the first message (iterating would subscribe too late for it)
    publisher = DdsPublisher(network)

    def publish(i: int) -> None:
        frame = bags.make_frame(i)
        if i == 0:
            write_tf_static(publisher, frame, bags.TM, bags.T0)
        write_frame_messages(publisher, frame, bags.TM, bags.JOINTS, bags.T0 + i * bags.PERIOD, "raw", "32FC1")

    yield source, publisher, publish
    source.stop()


def test_frames_arrive_synchronised_with_their_joints_images_and_camera_poses(live, bags):
    source, _, publish = live
    collector = Collector(source)
    for i in range(3):
        publish(i)
        frame = collector.get()
        sent = bags.make_frame(i)
        assert frame.index == i and source.stamp_ns(i) == bags.T0 + i * bags.PERIOD
        np.testing.assert_array_equal(frame.q, sent.q)
        for got, want in zip(frame.cameras, sent.cameras, strict=True):
            np.testing.assert_array_equal(got.rgb, want.rgb)
            np.testing.assert_allclose(got.depth_m, want.depth_m, equal_nan=True)
            np.testing.assert_allclose(got.K, want.K)
            np.testing.assert_allclose(got.T_aux_cam, want.T_aux_cam, atol=1e-9)  # from /tf_static
    assert source.stats.dropped == 0


def test_a_consumer_that_is_behind_gets_the_newest_frame_and_the_others_count_as_dropped(live, bags):
    source, _, publish = live
    frames = iter(source)
    publish(0)
    next(frames)
    for i in range(1, 6):  # while the consumer is busy with frame 0
        publish(i)
        time.sleep(0.1)
    time.sleep(0.3)
    newest = next(frames)
    assert source.stamp_ns(newest.index) == bags.T0 + 5 * bags.PERIOD
    assert source.stats.dropped == 4
    assert "4 dropped" in source.summary_lines()[0]


@pytest.mark.parametrize("stopping", ["right camera", "joints"])
def test_a_stream_that_stops_is_reported_and_the_run_resumes_when_it_returns(live, bags, stopping):
    source, publisher, publish = live
    topics, stream = {
        "right camera": ({bags.RIGHT.colour, bags.RIGHT.depth, bags.RIGHT.camera_info}, ("right", "colour")),
        "joints": ({bags.TM.joint_states}, ("", "joints")),
    }[stopping]
    name = source.streams[stream].name
    collector = Collector(source)
    publish(0)
    collector.get()
    publisher.skip = topics
    for i in range(1, 10):  # 0.9 s without them
        publish(i)
        time.sleep(0.1)
    assert any(name in e and "stopped" in e for e in source.stats.events), source.stats.events
    assert source.streams[stream].state == "stopped"
    publisher.skip = set()
    for i in range(10, 13):
        publish(i)
        time.sleep(0.1)
    frame = collector.get()
    assert source.stamp_ns(frame.index) >= bags.T0 + 10 * bags.PERIOD
    time.sleep(0.2)
    assert any(name in e and "resumed" in e for e in source.stats.events), source.stats.events
    assert source.streams[stream].state == "ok"


def test_visited_poses_in_the_base_frame_are_handed_over_and_others_skipped(live, bags):
    source, publisher, _ = live
    Collector(source)
    f = publisher.factory
    Pose, Point, Quaternion = (f.types[f"geometry_msgs/msg/{n}"] for n in ("Pose", "Point", "Quaternion"))
    for frame_id, x in ((source.base_frame, 1.5), ("camera", 9.0)):
        pose = Pose(position=Point(x=x, y=0.2, z=0.3), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
        msg = f.types["geometry_msgs/msg/PoseStamped"](header=f.header(bags.T0, frame_id), pose=pose)
        publisher.write(bags.TM.pose_visited, m.POSE_STAMPED, 0, msg)
    deadline = time.monotonic() + 3
    visited = []
    while len(visited) < 1 and time.monotonic() < deadline:
        visited += source.take_visited()
        time.sleep(0.05)
    time.sleep(0.2)
    visited += source.take_visited()
    assert len(visited) == 1
    np.testing.assert_allclose(visited[0], [1.5, 0.2, 0.3])
    assert any("not in the base frame" in r for r in source.stats.bag.skipped)


def test_a_stream_whose_stamps_fall_behind_the_others_is_reported_lagging(live, bags):
    source, _, _ = live
    now = time.monotonic()
    for health in source.streams.values():
        health.last_arrival_s, health.newest_stamp_ns, health.state = now, bags.T0 + 10**9, "ok"
    source.streams[("", "joints")].newest_stamp_ns = bags.T0  # 1 s behind the cameras (lag_after_s is 0.5)
    source._check_health(now)
    assert source.streams[("", "joints")].state == "lagging"
    assert source.streams[("left", "colour")].state == "ok"
    assert any("joint states" in e and "lagging" in e and "1.00 s behind" in e for e in source.stats.events)
