"""Images handed to Rerun over their own memory log exactly what the archetypes' constructors log."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import rerun as rr
from scipy.spatial.transform import Rotation

from workbench.sinks.rerun.images import depth_image, rock_boxes, rock_ids_image, segmentation_image


def test_images_over_their_own_memory_log_as_the_archetype_constructors_do(
    tmp_path: Path, logged_values: Callable[..., dict[str, list]]
) -> None:
    rng = np.random.default_rng(0)
    ids8 = rng.integers(0, 6, (30, 40), dtype=np.uint8)
    ids16 = rng.integers(0, 900, (30, 40), dtype=np.uint16)
    depth_m = rng.uniform(0.5, 3.0, (30, 40)).astype(np.float32)
    depth_m[::7] = np.nan
    depth_m[1, :6] = [-1.0, 0.0, 0.0004, 70.0, np.inf, -np.inf]  # invalid: not positive, or beyond 65.534 m
    depth_m[2, :2] = [65.534, 65.5346]  # the largest depth a uint16 holds in millimetres, and one that rounds past it
    depth_mm = np.where(np.isfinite(depth_m), np.rint(depth_m * np.float32(1000.0)), 0.0)
    depth_mm = np.where((depth_mm > 0) & (depth_mm < 65535), depth_mm, 0).astype(np.uint16)
    rrd = tmp_path / "images.rrd"
    rec = rr.RecordingStream("test_images")
    rec.set_sinks(rr.FileSink(str(rrd)))
    rec.set_time("frame", sequence=0)
    for name, ours, theirs in (
        ("ids8", segmentation_image(ids8, opacity=0.5), rr.SegmentationImage(ids8, opacity=0.5)),
        ("ids16", segmentation_image(ids16), rr.SegmentationImage(ids16)),
        ("depth", depth_image(depth_m), rr.DepthImage(depth_mm, meter=1000.0, colormap="turbo")),
    ):
        rec.log(f"ours/{name}", ours)
        rec.log(f"theirs/{name}", theirs)
    rec.flush()
    rec.disconnect()
    values = logged_values(rrd, timeline=None)
    for name in ("ids8", "ids16", "depth"):
        assert values[f"/ours/{name}"] == values[f"/theirs/{name}"], name


def test_rock_ids_log_as_uint8_while_they_fit_else_uint16(
    tmp_path: Path, logged_values: Callable[..., dict[str, list]]
) -> None:
    small = np.array([[0, 3], [255, -2]], np.int32)
    large = np.array([[0, 300], [70000, -1]], np.int64)
    narrow = np.array([[0, 3], [255, 7]], np.uint8)
    rrd = tmp_path / "ids.rrd"
    rec = rr.RecordingStream("test_rock_ids")
    rec.set_sinks(rr.FileSink(str(rrd)))
    rec.set_time("frame", sequence=0)
    for name, ours, theirs in (
        ("small", rock_ids_image(small), rr.SegmentationImage(np.array([[0, 3], [255, 0]], np.uint8), opacity=0.5)),
        ("large", rock_ids_image(large, None), rr.SegmentationImage(np.array([[0, 300], [65535, 0]], np.uint16))),
        ("narrow", rock_ids_image(narrow), rr.SegmentationImage(narrow.copy(), opacity=0.5)),
    ):
        rec.log(f"ours/{name}", ours)
        rec.log(f"theirs/{name}", theirs)
    rec.flush()
    rec.disconnect()
    values = logged_values(rrd, timeline=None)
    for name in ("small", "large", "narrow"):
        assert values[f"/ours/{name}"] == values[f"/theirs/{name}"], name


def test_rock_boxes_log_as_one_rotation_per_box_does(
    tmp_path: Path, logged_values: Callable[..., dict[str, list]]
) -> None:
    # The rotations converted in one call give each box the quaternion a call of its own gives; no rocks, no boxes.
    rotations = Rotation.from_euler("xyz", [[0.1, 0.2, 0.3], [1.0, -0.5, 2.0]]).as_matrix()
    centres, half = np.array([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]]), np.array([[0.1, 0.2, 0.3], [0.2, 0.2, 0.1]])
    theirs = rr.Boxes3D(
        centers=centres,
        half_sizes=half,
        quaternions=[rr.Quaternion(xyzw=Rotation.from_matrix(R).as_quat()) for R in rotations],
        class_ids=[1, 2],
        labels=["a", "b"],
        fill_mode="MajorWireframe",
    )
    rrd = tmp_path / "boxes.rrd"
    rec = rr.RecordingStream("test_rock_boxes")
    rec.set_sinks(rr.FileSink(str(rrd)))
    rec.set_time("frame", sequence=0)
    rec.log("ours", rock_boxes([1, 2], centres, rotations, half, ["a", "b"]))
    rec.log("theirs", theirs)
    rec.log("none", rock_boxes([], [], [], [], []))
    rec.flush()
    rec.disconnect()
    values = logged_values(rrd, timeline=None)
    assert values["/ours"] == values["/theirs"]
    assert "/none" in values
