"""The image branch's Rerun logging: the documented entities land in a valid .rrd."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader
from support.image_branch import SquareModel, frame_and_cameras
from support.results import result_without_clouds

from pipeline.config import ImageSegmentationParams, PipelineParams
from pipeline.frames import Frame, Result
from pipeline.image_segmentation import ImageSegmenter, Instances
from workbench.sinks.rerun.image_branch import (
    UNCONFIRMED_LABEL,
    ImageBranchLogger,
    camera_views,
    fused_label_image,
    fused_label_table,
)
from workbench.sinks.rerun.payload import SinkFeed
from workbench.sinks.rerun.sink import RerunSink


class _SquareModel(SquareModel):
    """Two instances in every input: the square in the centre (0.9) and a smaller one in the top-left corner (0.8)."""

    def predict(self, inputs: np.ndarray, confidence_threshold: float, mask_threshold: float) -> list[Instances]:
        labels = np.zeros((64, 64), np.int32)
        labels[24:40, 24:40] = 1
        labels[3:15, 3:15] = 2
        return [Instances(labels, np.array([0.9, 0.8], np.float32)) for _ in inputs]


class _WeakInLeftModel(_SquareModel):
    """The left camera also sees a second instance, scoring 0.5; the right one sees only the first."""

    def predict(self, inputs: np.ndarray, confidence_threshold: float, mask_threshold: float) -> list[Instances]:
        left, right = super().predict(inputs, confidence_threshold, mask_threshold)
        right_labels = np.where(right.labels == 2, 0, right.labels)
        return [Instances(left.labels, np.array([0.9, 0.5], np.float32)), Instances(right_labels, right.scores[:1])]


def _step(no_depth_under_rock_2: bool = False, model: _SquareModel | None = None) -> tuple[Frame, Result]:
    # Without depth under rock 2: e.g. the mask lies over the robot, whose pixels stage 2 leaves NaN.
    hole = (slice(0, 22), slice(0, 22)) if no_depth_under_rock_2 else None
    frame, cameras = frame_and_cameras(0, hole)
    seg = ImageSegmentationParams(rois=(), min_mask_area_px=1, inference="sync", confirm_below=0.6)
    out = ImageSegmenter(model or _SquareModel()).segment(
        frame, cameras, np.eye(4), PipelineParams(image_segmentation=seg)
    )
    return frame, result_without_clouds(
        cameras, rock_clouds={"img": out.rocks}, segmentation_details={"img": out.details}
    )


def _log_once(result: Result, rrd: Path) -> Path:
    """Log `result`'s image branch at frame 0 into a new recording at `rrd`."""
    rec = rr.RecordingStream(f"test_{rrd.stem}")
    rec.save(str(rrd))
    rec.set_time("frame", sequence=0)
    ImageBranchLogger().log(rec, result)
    rec.flush()
    rec.disconnect()
    return rrd


def test_fused_label_table() -> None:
    assert fused_label_table(np.array([1, 1, 3]), np.array([2, 2, 5])).tolist() == [0, 2, 0, 5]
    # Instance 2's points were dropped by the fusion (fused label 0): logged as unconfirmed, not as no rock.
    assert fused_label_table(np.array([1, 2, 2]), np.array([3, 0, 0])).tolist() == [0, 3, UNCONFIRMED_LABEL]


@pytest.mark.parametrize("most_rocks", [UNCONFIRMED_LABEL, 300])
def test_fused_label_image_is_the_whole_image_lookup(most_rocks: int) -> None:
    rng = np.random.default_rng(most_rocks)
    roi = (5, 3, 37, 20)  # x0, y0, x1, y1
    labels = np.zeros((24, 40), np.int32)
    labels[3:20, 5:37] = rng.integers(0, 9, (17, 32))  # labels 7 and 8: instances past the table's end
    table = np.array([0, 2, 0, most_rocks, 1, 5, UNCONFIRMED_LABEL], np.int32)
    expected = np.where(labels < len(table), table[np.minimum(labels, len(table) - 1)], 0)
    image = fused_label_image(labels, table, roi)
    assert image.dtype == (np.uint8 if most_rocks <= 255 else np.uint16)
    np.testing.assert_array_equal(image, expected)
    np.testing.assert_array_equal(fused_label_image(labels, table), expected)  # the whole image


def test_a_detection_the_fusion_dropped_is_logged_as_unconfirmed(
    tmp_path: Path, logged_values: Callable[..., dict[str, list]]
) -> None:
    _, result = _step(model=_WeakInLeftModel())
    assert len(result.rock_clouds["img"]) == 1  # the 0.5 detection only the left camera saw is no rock
    values = logged_values(_log_once(result, tmp_path / "unconfirmed.rrd"))

    def class_ids(camera: str) -> set[int]:
        rows = values[f"/world/aux/img_rocks/{camera}"]
        return {int(c) for row in rows for batch in row["Points3D:class_ids"] for c in batch}

    assert class_ids("left") == {1, UNCONFIRMED_LABEL} and class_ids("right") == {1}


def test_logs_the_documented_entities(tmp_path: Path) -> None:
    _, result = _step()
    assert len(result.rock_clouds["img"]) == 2
    rrd = tmp_path / "img.rrd"
    rec = rr.RecordingStream("test_img")
    rec.save(str(rrd))
    rec.set_time("frame", sequence=0)
    logger = ImageBranchLogger()
    logger.log(rec, result)
    logger.log(rec, result)  # static contexts once, then only the data
    rec.flush()
    rec.disconnect()
    paths = set(RrdReader(rrd).store().schema().entity_paths())
    for cam in ("left", "right"):
        for p in (
            f"/world/aux/{cam}/image/img/roi",
            f"/world/aux/{cam}/image/img/masks",
            f"/world/aux/{cam}/grid/img/labels",
            f"/world/aux/{cam}/grid/img/masked_depth",
            f"/world/aux/img_rocks/{cam}",
            f"/img/{cam}/input",
        ):
            assert p in paths, p
    assert {"/world/img_rocks", "/img/mask_age_frames", "/img/inference_ms", "/img/rocks"} <= paths
    assert len(camera_views("left")) == 2


def test_an_instance_without_depth_is_logged(tmp_path: Path) -> None:
    # The model's last instance has no valid depth in either camera: it yields no rock and no point, and logging the
    # step must not fail on it (the live loop's sink did on ~30 % of the frames of a sweep before this was fixed).
    _, result = _step(no_depth_under_rock_2=True)
    assert len(result.rock_clouds["img"]) == 1
    _log_once(result, tmp_path / "no_depth.rrd")


def _rows(path: Path) -> dict[str, int]:
    rows: dict[str, int] = {}
    for chunk in RrdReader(path).store().stream().to_chunks():
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def test_a_mask_set_is_logged_once_and_its_age_every_step(tmp_path: Path) -> None:
    # Steps 0 and 1 use one mask set (as the asynchronous branch reuses its latest), step 2 a new one.
    _, result = _step()
    details = result.segmentation_details["img"]
    newer = dataclasses.replace(details, masks=dataclasses.replace(details.masks, frame_index=2, stamp=0.2))
    steps = [result, result, dataclasses.replace(result, segmentation_details={"img": newer})]
    rrd = tmp_path / "sets.rrd"
    rec = rr.RecordingStream("test_img_sets")
    rec.save(str(rrd))
    logger = ImageBranchLogger()
    for t, step in enumerate(steps):
        rec.set_time("frame", sequence=t)
        logger.log(rec, step)
    rec.flush()
    rec.disconnect()
    rows = _rows(rrd)
    for cam in ("left", "right"):
        for path in (f"/world/aux/{cam}/image/img/masks", f"/img/{cam}/input", f"/world/aux/{cam}/grid/img/labels"):
            assert rows[path] == 2, path
    assert rows["/img/inference_ms"] == rows["/world/img_rocks"] == 2
    assert rows["/img/mask_age_frames"] == rows["/img/rocks"] == 3


def _reused_then_new() -> list[tuple[Frame, Result]]:
    """Frames 0 and 1 use one mask set, frame 2 a new one."""
    frame, result = _step()
    details = result.segmentation_details["img"]
    newer = dataclasses.replace(details, masks=dataclasses.replace(details.masks, frame_index=2, stamp=0.2))
    results = [result, result, dataclasses.replace(result, segmentation_details={"img": newer})]
    return [(dataclasses.replace(frame, index=t), r) for t, r in enumerate(results)]


def test_the_sink_feed_sends_each_mask_set_once_and_logs_what_the_whole_results_log(
    tmp_path: Path, logged_values: Callable[..., dict[str, list]]
) -> None:
    steps = _reused_then_new()
    taken: list[Result] = []
    feed = SinkFeed(lambda frame, result, bulk: taken.append(result))
    for step in steps:
        feed(*step)
    sent = [r.segmentation_details["img"] for r in taken]
    assert [len(d.masks.cameras) for d in sent] == [2, 0, 2] and [len(d.clouds) for d in sent] == [2, 0, 2]
    assert [d.mask_age_frames for d in sent] == [0, 0, 0] and len(taken[1].rock_clouds["img"]) == 2

    for name, feed_of in (("whole", lambda sink: sink.log_frame), ("fed", lambda sink: SinkFeed(sink.log_frame))):
        sink = RerunSink("test_feed", tmp_path / f"{name}.rrd")
        observe = feed_of(sink)
        for step in steps:
            observe(*step)
        sink.close()
    whole, fed = logged_values(tmp_path / "whole.rrd"), logged_values(tmp_path / "fed.rrd")
    assert "/world/aux/left/image/img/masks" in whole and fed == whole


def test_the_sink_feed_sends_a_set_whole_again_after_a_failed_call() -> None:
    steps = _reused_then_new()
    taken: list[Result] = []

    def fails_first(frame: Frame, result: Result, bulk: bool) -> None:
        taken.append(result)
        if len(taken) == 1:
            raise RuntimeError("the sink is gone")

    feed = SinkFeed(fails_first)
    with pytest.raises(RuntimeError, match="gone"):
        feed(*steps[0])
    feed(*steps[1])
    feed(*steps[1])
    assert [len(r.segmentation_details["img"].masks.cameras) for r in taken] == [2, 2, 0]


def test_a_model_input_that_fails_to_encode_is_a_warning(tmp_path: Path, monkeypatch) -> None:
    import workbench.sinks.rerun.images

    monkeypatch.setattr(workbench.sinks.rerun.images.cv2, "imencode", lambda *args: (False, np.zeros(0, np.uint8)))
    _, result = _step()
    rows = _rows(_log_once(result, tmp_path / "no_jpeg.rrd"))
    assert rows["/log"] == 2 and "/img/left/input" not in rows
    assert rows["/world/aux/left/image/img/masks"] == 1


def test_no_details_logs_nothing(tmp_path: Path) -> None:
    """A step without the image branch's details (the branch is off) logs no entity, static or not, although its
    rocks are there; the same step with them logs its entities."""
    _, result = _step()
    without = _log_once(Result(**{**result.__dict__, "segmentation_details": {}}), tmp_path / "none.rrd")
    assert list(RrdReader(without).store().schema().entity_paths()) == []
    with_details = _log_once(result, tmp_path / "some.rrd")
    assert "/img/rocks" in RrdReader(with_details).store().schema().entity_paths()
