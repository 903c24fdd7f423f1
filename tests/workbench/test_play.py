"""`workbench play`: a bag's messages published on their topics, the latched ones once, restamped when looping."""

from __future__ import annotations

import os

import pytest

from workbench.play import play
from workbench.ros import messages as m
from workbench.ros.bagfile import BagError
from workbench.ros.dds import LATCHED, QosProfile, participant


def test_looping_restamps_each_pass_and_publishes_latched_topics_once(tmp_path, bags):
    bag = bags.write(bags.synthetic("ros2.mcap", n=3), tmp_path, "ros2.mcap")
    network = participant(230 - os.getpid() % 20, localhost=True)
    joints = network.reader(bags.TM.joint_states, m.JOINT_STATE, QosProfile(reliable=True, depth=20))
    tf = network.reader(bags.TM.tf_static, m.TF_MESSAGE, LATCHED)
    published = play(bag, network, loop=True, rate=4.0, wait_s=2.0, max_loops=2)
    assert published[bags.TM.joint_states] == 6 and published[bags.TM.tf_static] == 1
    stamps = [m.stamp_ns(joints.decode(d)) for d in joints.take()]
    first = [bags.T0 + i * bags.PERIOD for i in range(3)]
    assert stamps[:3] == first
    # The second pass: the same stamps moved on by one offset, about one period after the first pass's last.
    offsets = {b - a for a, b in zip(first, stamps[3:], strict=True)}
    assert len(offsets) == 1
    assert first[-1] + 0.5 * bags.PERIOD < first[0] + offsets.pop() < first[-1] + 2 * bags.PERIOD
    assert len(tf.take()) == 1


def test_a_ros_1_bag_is_refused_with_the_way_to_convert_it(tmp_path, bags):
    bag = bags.write(bags.synthetic("ros1.bag", n=1), tmp_path, "ros1.bag")
    with pytest.raises(BagError, match="rosbags-convert"):
        play(bag, participant(231, localhost=True), wait_s=0.0)
