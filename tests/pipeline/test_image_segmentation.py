"""The image branch: ROI letterbox, masked depth and labelled clouds, left/right fusion, the segmenter."""

from __future__ import annotations

import dataclasses
import types
import warnings

import cv2
import numpy as np
import onnxruntime
import pytest
from support.image_branch import SquareModel, branch_params, frame_and_cameras
from support.shapes import unchecked

from pipeline.config import ComputeParams, ConfigError, ImageSegmentationParams, PipelineParams, from_dict, to_dict
from pipeline.image_segmentation import (
    PAD_VALUE,
    ImageSegmenter,
    Instances,
    LabelledCloud,
    Letterbox,
    erode_labels,
    fuse_detections,
    infer_masks,
    labelled_cloud,
    match_detections,
    model_input_size,
    onnx_session_options,
    rocks_from_labels,
    to_image_instances,
)

ROI = (100, 50, 400, 250)  # 300 x 200, asymmetric about the image centre


# --- Regions of interest --------------------------------------------------------------------------------------


def test_letterbox_fit_keeps_aspect_and_pads_bottom_right() -> None:
    box = Letterbox.fit(ROI, (600, 960, 3), 480)
    assert box.resized == (480, 320)  # scale 1.6 on both axes
    assert box.scale_x == pytest.approx(1.6) and box.scale_y == pytest.approx(1.6)
    rgb = np.zeros((600, 960, 3), np.uint8)
    rgb[50:250, 100:400] = 200
    x = box.crop(rgb)
    assert x.shape == (480, 480, 3) and x.dtype == np.uint8
    assert (x[:320] == 200).all() and (x[320:] == PAD_VALUE).all()


def test_letterbox_tall_roi_pads_right() -> None:
    box = Letterbox.fit((10, 0, 110, 400), (600, 960, 3), 200)
    assert box.resized == (50, 200)


def test_letterbox_clips_roi_to_image_and_rejects_empty() -> None:
    assert Letterbox.fit((-20, -10, 2000, 700), (600, 960), 480).roi == (0, 0, 960, 600)
    assert Letterbox.fit(None, (600, 960), 480).roi == (0, 0, 960, 600)
    with pytest.raises(ValueError, match="leaves nothing"):
        Letterbox.fit((1000, 0, 1100, 100), (600, 960), 480)


def test_crop_content_lands_where_image_to_input_says() -> None:
    rgb = np.zeros((600, 960, 3), np.uint8)
    rgb[120:140, 300:330] = 255  # a patch centred at image (314.5, 129.5)
    box = Letterbox.fit(ROI, rgb.shape, 480)
    x = box.crop(rgb)
    ys, xs = np.nonzero(x[..., 0] > 127)
    centre = box.image_to_input(np.array([[314.5, 129.5]]))[0]
    assert np.array([xs.mean(), ys.mean()]) == pytest.approx(centre, abs=0.6)
    assert box.input_to_image(box.image_to_input(np.array([[123.0, 77.0]])))[0] == pytest.approx([123.0, 77.0])


def test_labels_mapped_back_land_on_hand_computed_pixels() -> None:
    # Input columns [160, 176) are image columns x with floor((x - 100 + 0.5) * 1.6) in [160, 176): x = 200..209;
    # input rows [32, 48) are image rows y with floor((y - 50 + 0.5) * 1.6) in [32, 48): y = 70..79.
    box = Letterbox.fit(ROI, (600, 960), 480)
    labels = np.zeros((480, 480), np.int32)
    labels[32:48, 160:176] = 3
    full = box.labels_to_image(labels, (600, 960))
    assert full.shape == (600, 960)
    ys, xs = np.nonzero(full == 3)
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (200, 209, 70, 79)
    assert (full > 0).sum() == 100


def test_round_trip_image_mask_to_input_and_back() -> None:
    """A rectangle of the image, sampled into the input at its pixel centres, maps back onto the same pixels
    (upsampling ROI) or within a pixel of them (downsampling ROI)."""
    for roi, size, exact in ((ROI, 480, True), ((37, 91, 901, 571), 320, False)):
        box = Letterbox.fit(roi, (600, 960), size)
        truth = np.zeros((600, 960), bool)
        truth[150:230, 260:340] = True
        centres = box.input_to_image(np.stack(np.meshgrid(np.arange(size), np.arange(size)), -1).reshape(-1, 2))
        cols, rows = np.floor(centres[:, 0] + 0.5).astype(int), np.floor(centres[:, 1] + 0.5).astype(int)
        inside = (cols >= 0) & (cols < 960) & (rows >= 0) & (rows < 600)
        inp = np.zeros(size * size, np.int32)
        inp[inside] = truth[rows[inside], cols[inside]]
        valid = np.zeros((size, size), bool)
        valid[: box.resized[1], : box.resized[0]] = True
        back = box.labels_to_image(np.where(valid, inp.reshape(size, size), 0), (600, 960)) > 0
        if exact:
            assert (back == truth).all()
        else:
            assert (back & truth).sum() / (back | truth).sum() > 0.95
            ys, xs = np.nonzero(back)
            assert abs(xs.mean() - 299.5) < 1.0 and abs(ys.mean() - 189.5) < 1.0


def test_to_image_instances_drops_small_and_orders_by_score() -> None:
    box = Letterbox.fit(ROI, (600, 960), 480)
    labels = np.zeros((480, 480), np.int32)
    labels[0:40, 0:40] = 1  # score 0.8, 625 image px
    labels[100:140, 100:140] = 2  # score 0.95
    labels[200:203, 200:203] = 3  # score 0.99 but tiny
    out = to_image_instances(Instances(labels, np.array([0.8, 0.95, 0.99], np.float32)), box, (600, 960), 50)
    assert out.scores.tolist() == pytest.approx([0.95, 0.8])
    assert set(np.unique(out.labels)) == {0, 1, 2}
    assert (out.labels == 1).sum() == 625 and out.labels[50 + 70, 100 + 70] == 1


# --- Masked depth and labelled clouds -------------------------------------------------------------------------


def test_erode_labels_separates_touching_instances() -> None:
    labels = np.zeros((10, 12), np.int32)
    labels[2:8, 1:6] = 1
    labels[2:8, 6:11] = 2
    eroded = erode_labels(labels, 1)
    assert (eroded == 1).sum() == 4 * 3 and (eroded == 2).sum() == 4 * 3
    assert not eroded[:, 5].any() and not eroded[:, 6].any()
    assert (erode_labels(labels, 0) == labels).all()


@pytest.mark.parametrize("radius_px", [1, 3])
def test_erode_labels_within_the_instances_box_is_the_whole_image_erosion(radius_px: int) -> None:
    rng = np.random.default_rng(radius_px)
    kernel = np.ones((2 * radius_px + 1, 2 * radius_px + 1), np.uint8)
    for rows, cols in ((slice(5, 19), slice(8, 30)), (slice(0, 12), slice(20, 40)), (slice(0, 24), slice(0, 40))):
        labels = np.zeros((24, 40), np.int32)  # instances inside, on an edge, and over the whole image
        blocks = rng.integers(0, 6, (8, 14)).repeat(4, axis=0).repeat(4, axis=1)  # touching 4x4 instances, holes
        labels[rows, cols] = blocks[: rows.stop - rows.start, : cols.stop - cols.start]
        lab = labels.astype(np.uint16)
        whole = np.where(cv2.erode(lab, kernel) == cv2.dilate(lab, kernel), lab, 0)
        np.testing.assert_array_equal(erode_labels(labels, radius_px), whole)
    assert not erode_labels(np.zeros((4, 5), np.int32), radius_px).any()


def test_labelled_cloud_unprojection_convention() -> None:
    """Grid pixel (r, c) is image pixel (2r, 2c); p_cam = d K_grid^-1 (c, r, 1), then into aux by T_aux_cam."""
    stride = 2
    K_grid = np.array([[200.0, 0.0, 110.0], [0.0, 180.0, 70.0], [0.0, 0.0, 1.0]])  # asymmetric
    T_aux_cam = np.eye(4)
    T_aux_cam[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T_aux_cam[:3, 3] = [0.5, -0.2, 3.0]
    depth = np.full((150, 240), 2.0, np.float32)
    depth[40, 30] = 2.5
    labels_image = np.zeros((300, 480), np.int32)
    labels_image[80, 60] = 4  # grid (40, 30)
    labels_image[81, 61] = 4  # not on the grid: dropped
    cloud = labelled_cloud("cam", labels_image, depth, stride, K_grid, T_aux_cam)
    assert cloud.point_labels.tolist() == [4]
    p_cam = 2.5 * np.array([(30 - 110.0) / 200.0, (40 - 70.0) / 180.0, 1.0])
    assert cloud.points_aux[0] == pytest.approx(T_aux_cam[:3, :3] @ p_cam + T_aux_cam[:3, 3], abs=1e-5)
    assert np.isfinite(cloud.masked_depth_m).sum() == 1 and cloud.masked_depth_m[40, 30] == 2.5


def test_labelled_cloud_masks_invalid_depth_and_drops_small_instances() -> None:
    K_grid = np.array([[100.0, 0.0, 20.0], [0.0, 100.0, 10.0], [0.0, 0.0, 1.0]])
    depth = np.full((20, 40), 3.0, np.float32)
    depth[0:5, 0:5] = np.nan
    labels_image = np.zeros((20, 40), np.int32)
    labels_image[0:10, 0:10] = 1  # 100 px, 25 without depth
    labels_image[15:17, 30:32] = 2  # 4 points < min_points
    cloud = labelled_cloud("cam", labels_image, depth, 1, K_grid, np.eye(4), min_points=10)
    assert (cloud.point_labels == 1).sum() == 75 and 2 not in cloud.point_labels
    assert (cloud.labels_grid == 2).sum() == 0
    assert np.isnan(cloud.masked_depth_m[16, 31])


def test_labelled_cloud_drops_the_last_instance_when_it_has_no_depth() -> None:
    # The highest-numbered instance lies wholly on invalid depth (e.g. over the robot's NaN pixels): it must leave
    # the grid too, or the grid holds a label no point has (the sink's label table would not cover it).
    depth_grid = np.full((10, 20), 3.0, np.float32)
    depth_grid[:, 15:] = np.nan  # image columns 30 and on
    labels_image = np.zeros((20, 40), np.int32)
    labels_image[0:10, 0:10] = 1
    labels_image[5:15, 32:38] = 2
    cloud = labelled_cloud("cam", labels_image, depth_grid, 2, np.eye(3), np.eye(4), min_points=1)
    assert set(np.unique(cloud.labels_grid)) == {0, 1} == {0, *np.unique(cloud.point_labels)}


def test_labelled_cloud_removes_the_points_keep_points_rejects_and_then_drops_small_instances() -> None:
    # Instance 1 straddles x = 0 in the aux frame (a mask's edge over the grate): its points at x < 0 go. Instance 2
    # lies wholly at x < 0 (a false detection on the grate): it loses every point and leaves the grid.
    K_grid = np.array([[100.0, 0.0, 20.0], [0.0, 100.0, 10.0], [0.0, 0.0, 1.0]])
    depth = np.full((20, 40), 1.0, np.float32)
    labels_image = np.zeros((20, 40), np.int32)
    labels_image[0:10, 15:25] = 1  # columns 15-19 at x < 0, 20-24 at x >= 0
    labels_image[12:16, 0:6] = 2
    seen = []

    def keep(points_aux: np.ndarray) -> np.ndarray:
        seen.append(len(points_aux))
        return points_aux[:, 0] >= 0.0

    cloud = labelled_cloud("cam", labels_image, depth, 1, K_grid, np.eye(4), min_points=10, keep_points=keep)
    assert seen == [100 + 24]  # one call over every masked point
    assert (cloud.points_aux[:, 0] >= 0.0).all()
    assert cloud.point_labels.tolist() == [1] * 50
    assert set(np.unique(cloud.labels_grid)) == {0, 1}
    assert np.isfinite(cloud.masked_depth_m).sum() == 50 and np.isnan(cloud.masked_depth_m[0:10, 15:20]).all()
    untouched = labelled_cloud("cam", labels_image, depth, 1, K_grid, np.eye(4), min_points=10)
    assert len(untouched.points_aux) == 124


def test_labelled_cloud_shape_mismatch_raises() -> None:
    with unchecked(), pytest.raises(ValueError, match="labels on the grid"):
        labelled_cloud("cam", np.zeros((10, 10), np.int32), np.zeros((4, 4), np.float32), 2, np.eye(3), np.eye(4))


# --- Left/right fusion ---------------------------------------------------------------------------------------


def test_match_detections_greedy_without_repeats_and_threshold() -> None:
    left = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [5.0, 5.0, 0.0]])
    right = np.array([[1.02, 0.0, 0.0], [0.05, 0.0, 0.0], [5.0, 5.3, 0.0]])  # fewer on the right
    pairs = match_detections(left, right, 0.1)
    assert sorted(pairs) == [(0, 1), (1, 0)]  # (3, 2) is 0.3 m apart: beyond the threshold
    # Two left detections closest to the same right one: only the closer is matched (no repeats).
    pairs = match_detections(np.array([[0.0, 0, 0], [0.03, 0, 0]]), np.array([[0.02, 0, 0]]), 0.1)
    assert pairs == [(1, 0)]
    # More detections on the right side.
    pairs = match_detections(np.array([[0.0, 0, 0]]), np.array([[0.5, 0, 0], [0.04, 0, 0], [0.06, 0, 0]]), 0.1)
    assert pairs == [(0, 1)]
    assert match_detections(np.zeros((0, 3)), right, 0.1) == []
    assert match_detections(left, np.zeros((0, 3)), 0.1) == []


def _cloud(name: str, centroids: dict[int, tuple[float, float, float]]) -> LabelledCloud:
    points, labels = [], []
    for k, c in centroids.items():
        offsets = np.array([[0.01, 0, 0], [-0.01, 0, 0], [0, 0.01, 0], [0, -0.01, 0]])
        points.append(np.asarray(c) + offsets)
        labels += [k] * 4
    pts = np.concatenate(points).astype(np.float32) if points else np.zeros((0, 3), np.float32)
    return LabelledCloud(
        name, np.zeros((1, 1), np.int32), np.zeros((1, 1), np.float32), pts, np.array(labels, np.int32)
    )


def test_fuse_detections_propagates_left_labels_and_keeps_unmatched() -> None:
    left = _cloud("left", {1: (0.0, 0.0, 0.0), 2: (0.5, 0.0, 0.0), 3: (1.0, 1.0, 0.0)})
    right = _cloud("right", {1: (0.52, 0.02, 0.0), 2: (0.03, 0.0, 0.0), 3: (1.0, 1.3, 0.0), 4: (2.0, 0.0, 0.0)})
    fused_left, fused_right = fuse_detections([left, right], 0.1)
    assert fused_left.tolist() == left.point_labels.tolist()
    by_local = {int(k): int(fused_right[right.point_labels == k][0]) for k in np.unique(right.point_labels)}
    assert by_local[1] == 2 and by_local[2] == 1  # matched: the left's labels
    assert by_local[3] not in (1, 2, 3) and by_local[4] not in (1, 2, 3)  # beyond the threshold / unmatched: new
    assert by_local[3] != by_local[4]
    # Only one camera with detections: its labels stand.
    assert [f.tolist() for f in fuse_detections([_cloud("l", {}), right], 0.1)][1] == right.point_labels.tolist()


def test_fuse_detections_drops_weak_detections_no_camera_confirms() -> None:
    left = _cloud("left", {1: (0.0, 0.0, 0.0), 2: (1.0, 0.0, 0.0), 3: (2.0, 0.0, 0.0)})
    right = _cloud("right", {1: (0.02, 0.0, 0.0), 2: (1.03, 0.0, 0.0), 3: (3.0, 0.0, 0.0), 4: (4.0, 0.0, 0.0)})
    left_scores, right_scores = np.array([0.9, 0.5, 0.5]), np.array([0.5, 0.9, 0.5, 0.9])
    fused_left, fused_right = fuse_detections([left, right], 0.1, [left_scores, right_scores], confirm_below=0.6)
    by_left = {int(k): int(fused_left[left.point_labels == k][0]) for k in np.unique(left.point_labels)}
    by_right = {int(k): int(fused_right[right.point_labels == k][0]) for k in np.unique(right.point_labels)}
    assert by_left[1] == by_right[1] == 1  # weak on the right, confirmed by the left
    assert by_left[2] == by_right[2] == 2  # weak on the left, confirmed by the right
    assert by_left[3] == 0 and by_right[3] == 0  # weak, seen by one camera each: dropped
    assert by_right[4] not in (0, 1, 2, 3)  # strong, seen by one camera: a rock
    # Without a confirmation threshold every detection is a rock, as in the paper's fusion.
    paper = fuse_detections([left, right], 0.1, [left_scores, right_scores], confirm_below=0.0)
    assert [f.tolist() for f in paper] == [f.tolist() for f in fuse_detections([left, right], 0.1)]
    assert all((f > 0).all() for f in paper)


def test_fuse_detections_matches_strong_detections_first() -> None:
    # The right camera splits the left's rock in two: a weak fragment next to its centroid, a strong one further.
    left = _cloud("left", {1: (0.0, 0.0, 0.0)})
    right = _cloud("right", {1: (0.01, 0.0, 0.0), 2: (0.06, 0.0, 0.0)})
    scores = [np.array([0.9]), np.array([0.5, 0.9])]
    fused_left, fused_right = fuse_detections([left, right], 0.1, scores, confirm_below=0.6)
    assert set(fused_left.tolist()) == {1}
    assert fused_right[right.point_labels == 2].tolist() == [1] * 4  # the strong fragment takes the rock
    assert fused_right[right.point_labels == 1].tolist() == [0] * 4  # the weak one is left alone: dropped
    _, by_distance = fuse_detections([left, right], 0.1)
    assert by_distance[right.point_labels == 1].tolist() == [1] * 4 and set(by_distance.tolist()) == {1, 2}


def test_default_fusion_distance_joins_far_views_of_one_rock_and_not_neighbours() -> None:
    # The bounds measured on the selection seeds (ImageSegmentationParams.fusion_distance_m): two views of one rock
    # lay up to 0.126 m apart; a rock's view and its neighbour's, seen by the other camera only, 0.156 m (1st pct).
    distance = ImageSegmentationParams().fusion_distance_m
    left = _cloud("left", {1: (0.0, 0.0, 0.0), 2: (1.0, 0.0, 0.0)})
    right = _cloud("right", {1: (0.0, 0.126, 0.0), 2: (1.0, 0.156, 0.0)})
    _, fused_right = fuse_detections([left, right], distance)
    assert fused_right[right.point_labels == 1].tolist() == [1] * 4
    assert set(fused_right[right.point_labels == 2].tolist()) == {3}


def test_rocks_from_labels_in_base_frame() -> None:
    T_base_aux = np.eye(4)
    T_base_aux[:3, 3] = [2.0, 0.0, 0.4]
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.1, 0.1, (100, 3))
    points[50:, 0] += 1.0
    labels = np.repeat([2, 5], 50)
    rocks = rocks_from_labels(points, labels, T_base_aux)
    assert [r.rock_id for r in rocks] == [2, 5] and all(r.source == "img" for r in rocks)
    assert rocks[1].centre_base == pytest.approx([3.0, 0.0, 0.4], abs=0.02)
    assert rocks[0].volume_m3 == pytest.approx(8 * np.prod(rocks[0].half_extents))
    assert rocks_from_labels(np.zeros((0, 3)), np.zeros(0, np.int32), T_base_aux) == ()


# --- Parameters ---------------------------------------------------------------------------------------------------


def test_params_round_trip_with_rois() -> None:
    p = ImageSegmentationParams(rois=(("left", 1, 2, 3, 4),), fusion_distance_m=0.2)
    q = from_dict(ImageSegmentationParams, to_dict(p))
    assert q == p and q.roi("left") == (1, 2, 3, 4) and q.roi("right") is None
    assert ImageSegmentationParams().roi("right") is None  # the rig's, filled in by Pipeline.effective_params
    with pytest.raises(ConfigError, match="one ROI per camera"):
        ImageSegmentationParams(rois=(("left", 1, 2, 3, 4), ("left", 0, 0, 9, 9)))
    with pytest.raises(ConfigError, match="inference"):
        ImageSegmentationParams(inference="later")
    with pytest.raises(ConfigError, match="confirm_below"):
        ImageSegmentationParams(confirm_below=1.5)
    for bad in (0, 100, -32):
        with pytest.raises(ConfigError, match="input_size"):
            ImageSegmentationParams(input_size=bad)


@pytest.mark.parametrize(
    ("own", "fixed", "param", "expected"),
    [
        (640, False, None, 640),  # weights trained at 640
        (640, False, 480, 480),  # the parameters choose for a model that takes any size
        (None, False, None, 480),  # nothing known: the paper's
        (None, False, 512, 512),
        (320, True, 480, 320),  # a fixed-shape export runs at its own
    ],
)
def test_model_input_size_resolution(own: int | None, fixed: bool, param: int | None, expected: int) -> None:
    model = types.SimpleNamespace(input_size=own, fixed_input_size=fixed)
    assert model_input_size(model, ImageSegmentationParams(input_size=param)) == expected


# --- The segmenter ---------------------------------------------------------------


def test_segmenter_synchronous_fuses_both_cameras_into_one_rock() -> None:
    segmenter = ImageSegmenter(SquareModel())
    frame, cameras = frame_and_cameras(0)
    out = segmenter.segment(frame, cameras, np.eye(4), branch_params(False))
    assert len(out.rocks) == 1  # the same square seen by both cameras 0.1 m apart: one rock
    d = out.details
    assert d.mask_age_frames == 0 and len(d.clouds) == 2 and d.rock_ids == (1,)
    assert all(c.point_labels.size for c in d.clouds)
    assert out.rocks[0].points_base.shape[0] == sum(len(c.points_aux) for c in d.clouds)


def test_segmenter_keeps_a_weak_detection_only_where_the_other_camera_confirms_it() -> None:
    class ScoredModel(SquareModel):
        def __init__(self, scores: tuple[float, ...]) -> None:
            super().__init__()
            self.scores = scores

        def predict(self, inputs, confidence_threshold, mask_threshold):
            out = super().predict(inputs, confidence_threshold, mask_threshold)
            return [Instances(o.labels, np.array([s], np.float32)) for o, s in zip(out, self.scores, strict=True)]

    def rocks(scores: tuple[float, ...], confirm_below: float) -> int:
        params = branch_params(False)
        seg = dataclasses.replace(params.image_segmentation, confirm_below=confirm_below)
        frame, cameras = frame_and_cameras(0)
        if len(scores) == 1:  # the right camera sees nothing
            frame, cameras = dataclasses.replace(frame, cameras=frame.cameras[:1]), cameras[:1]
        out = ImageSegmenter(ScoredModel(scores)).segment(
            frame, cameras, np.eye(4), PipelineParams(image_segmentation=seg)
        )
        return len(out.rocks)

    assert rocks((0.5, 0.5), 0.6) == 1  # weak in both cameras: each confirms the other
    assert rocks((0.5,), 0.6) == 0  # weak, one camera only: dropped
    assert rocks((0.5,), 0.0) == 1 and rocks((0.9,), 0.6) == 1


def test_an_rgbd_model_gets_each_camera_s_depth_letterboxed_like_its_rgb() -> None:
    class DepthModel(SquareModel):
        uses_depth = True

        def predict(self, inputs, confidence_threshold, mask_threshold, depth_m=None):
            self.depth_m = depth_m
            return super().predict(inputs, confidence_threshold, mask_threshold)

    model = DepthModel()
    frame, _ = frame_and_cameras(0)
    frame.cameras[1].depth_m[:, 40:] = 3.0  # the right camera's right half is farther
    frame.cameras[1].depth_m[0, 0] = np.nan
    infer_masks(frame, model, branch_params(False).image_segmentation)
    box = Letterbox.fit(None, (60, 80), 64)  # 80x60 -> 64x48, rows 48-63 padding
    assert model.depth_m.shape == (2, 64, 64) and model.depth_m.dtype == np.float32
    for depth, camera in zip(model.depth_m, frame.cameras, strict=True):
        np.testing.assert_array_equal(depth, box.crop_nearest(camera.depth_m, np.nan))
    right = model.depth_m[1]
    assert np.isnan(right[0, 0]) and np.isnan(right[48:]).all()
    assert (right[:48, 1:32] == 2.0).all() and (right[:48, 32:] == 3.0).all(), "no blending across the step"


def test_segmenter_leaves_out_the_robots_pixels() -> None:
    frame, cameras = frame_and_cameras(0)
    full = ImageSegmenter(SquareModel()).segment(frame, cameras, np.eye(4), branch_params(False))
    masked = []
    for c in cameras:
        d = c.depth_self_filtered_m.copy()
        d[:20] = np.nan  # the robot's mask covers the top of the square (grid rows 15-24)
        masked.append(dataclasses.replace(c, depth_self_filtered_m=d))
    part = ImageSegmenter(SquareModel()).segment(frame, tuple(masked), np.eye(4), branch_params(False))
    n_full = sum(len(c.points_aux) for c in full.details.clouds)
    n_part = sum(len(c.points_aux) for c in part.details.clouds)
    assert 0 < n_part < n_full


def test_segmenter_leaves_the_rocks_poses_to_stage_4_and_ages_reused_rocks() -> None:
    segmenter = ImageSegmenter(SquareModel())
    out = segmenter.segment(*frame_and_cameras(0), np.eye(4), branch_params())
    assert out.poses is None and out.poses_params is None
    assert out.details.mask_age_frames == 0 and out.details.masks.frame_index == 0
    later, _ = frame_and_cameras(3)
    reused = segmenter.reused(out, later)
    assert reused.rocks is out.rocks and reused.details.masks is out.details.masks
    assert reused.details.mask_age_frames == 3 and reused.details.mask_age_s == pytest.approx(0.3)


def test_onnx_sessions_sleep_between_runs_and_take_the_threads_given() -> None:
    options = onnx_session_options(3)
    assert options.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert options.intra_op_num_threads == 3
    assert onnx_session_options().intra_op_num_threads == 0  # onnxruntime's own choice


def test_the_segmenter_loads_its_model_again_on_another_device(monkeypatch: pytest.MonkeyPatch) -> None:
    """ "auto" on a machine whose onnxruntime claims CUDA: the model is loaded again for it, and says what its session
    took (this build's onnxruntime has no CUDA provider and leaves it out)."""
    segmenter = ImageSegmenter()
    on_cpu = segmenter.model(PipelineParams(compute=ComputeParams(device="cpu")))
    assert segmenter.model(PipelineParams(compute=ComputeParams(device="cpu"))) is on_cpu
    assert on_cpu.runs_on == "onnxruntime-int8 on CPUExecutionProvider"
    cuda = ("CUDAExecutionProvider", "CPUExecutionProvider")
    providers = {"auto": cuda, "cpu": cuda[1:]}
    monkeypatch.setattr("pipeline.image_segmentation.onnx_providers", providers.get)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # onnxruntime's about the provider it does not have
        on_auto = segmenter.model(PipelineParams(compute=ComputeParams(device="auto")))
    assert on_auto is not on_cpu
    if "CUDAExecutionProvider" not in onnxruntime.get_available_providers():
        assert on_auto.runs_on == "onnxruntime-int8 on CPUExecutionProvider"
