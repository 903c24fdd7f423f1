"""Bag files (workbench/ros/bagfile.py): the writer's folder bag and its refusals, and what cannot be opened:
no such bag, not a bag, a truncated one."""

from __future__ import annotations

import pytest

from workbench.ros.bagfile import BagError, BagWriter
from workbench.sim.source import default_rig
from workbench.sources.bag import open_bag_source

LAB = default_rig()


def test_bag_folder_with_mcap_and_compressed_topics_found_under_the_default_names(tmp_path, bags):
    events = bags.synthetic("ros2.mcap", 2, colour="jpeg")
    writer = BagWriter(tmp_path / "folder_bag")
    for topic, msgtype, t, msg in events.items:
        writer.write(topic, msgtype, t, msg)
    path = writer.close()
    assert (path / "metadata.yaml").exists()
    assert len(list(open_bag_source(path, LAB))) == 2  # .../image_rect_color/compressed read for .../image_rect_color


def test_writer_refuses_to_overwrite_and_leaves_nothing_on_abort(tmp_path):
    (tmp_path / "old.mcap").write_bytes(b"x")
    with pytest.raises(BagError, match="exists already"):
        BagWriter(tmp_path / "old.mcap")
    writer = BagWriter(tmp_path / "new.bag")
    writer.abort()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.mcap"]


def test_truncated_bag(tmp_path, bag_format, bags):
    path = bags.write(bags.synthetic(bag_format, 3), tmp_path, bag_format)
    data = bags.data_file(path).read_bytes()
    bags.data_file(path).write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(BagError, match=r"cannot be opened as a ROS bag \(truncated, corrupt"):
        open_bag_source(path, LAB)


def test_not_a_bag_and_no_such_bag(tmp_path):
    (tmp_path / "notes.bag").write_text("hello")
    with pytest.raises(BagError, match="cannot be opened as a ROS bag"):
        open_bag_source(tmp_path / "notes.bag", LAB)
    with pytest.raises(BagError, match="no such bag"):
        open_bag_source(tmp_path / "absent.mcap", LAB)
