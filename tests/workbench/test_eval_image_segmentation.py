"""The image branch's evaluation: mask AP matching on hand-made masks, the unmatched rocks' visible areas; the shipped
segmenter on simulator frames."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import PipelineParams
from pipeline.image_segmentation import DEFAULT_WEIGHTS
from workbench.eval.image_segmentation import MaskAP, evaluate, visible_areas


def _truth() -> np.ndarray:
    truth = np.zeros((40, 40), np.int32)
    truth[0:10, 0:10] = 5
    truth[20:30, 20:30] = 9
    truth[35:37, 35:37] = 11  # 4 px: ignored
    return truth


def test_mask_ap_counts_tp_fp_and_ignores_slivers() -> None:
    pred = np.zeros((40, 40), np.int32)
    pred[0:10, 0:9] = 1  # IoU 0.9 with rock 5
    pred[20:30, 20:24] = 2  # IoU 0.4 with rock 9: false positive
    pred[35:37, 35:37] = 3  # the ignored sliver
    ap = MaskAP(min_true_area_px=10)
    ap.add("left", pred, np.array([0.9, 0.8, 0.95]), _truth())
    # Ignored 0.95, TP 0.9, FP 0.8 with 2 counted true rocks: precision 1 up to recall 0.5, no recall beyond. Were
    # the sliver counted, the 0.95 would be a TP of 3 (AP 67 / 101); were it a false positive, AP 25.5 / 101.
    assert ap.figures("left")[0] == pytest.approx(51 / 101)
    assert ap.figures() == ap.figures("left")


def test_mask_ap_matches_one_to_one() -> None:
    pred = np.zeros((40, 40), np.int32)
    pred[0:10, 0:10] = 1
    truth = np.zeros((40, 40), np.int32)
    truth[0:10, 0:10] = 2
    ap = MaskAP(min_true_area_px=1)
    ap.add("left", pred, np.array([0.9]), truth)
    assert ap.figures() == (pytest.approx(1.0), pytest.approx(1.0))
    empty = MaskAP(min_true_area_px=1)
    empty.add("left", np.zeros((40, 40), np.int32), np.zeros(0), truth)
    assert empty.figures() == (0.0, 0.0)


def test_mask_ap_hand_computed() -> None:
    # Ranked by score TP, FP, TP with 2 true instances: precision 1 up to recall 0.5, then 2/3 up to recall 1 (in
    # label order, FP first, it would be 2/3 throughout).
    truth = np.zeros((40, 40), np.int32)
    truth[0:10, 0:10], truth[20:30, 20:30] = 1, 2
    pred = np.zeros((40, 40), np.int32)
    pred[12:18, 0:10], pred[0:10, 0:10], pred[20:30, 20:30] = 1, 2, 3
    ap = MaskAP(min_true_area_px=1)
    ap.add("left", pred, np.array([0.8, 0.9, 0.7]), truth)
    assert ap.figures()[0] == pytest.approx((51 * 1.0 + 50 * 2 / 3) / 101)
    # One prediction of IoU 0.72 (72 of the 100 true pixels, none outside): a TP at IoU 0.5-0.7, a miss at 0.75-0.95.
    one = np.zeros((40, 40), np.int32)
    one[0:10, 0:10] = 1
    partial = np.zeros((40, 40), np.int32)
    partial[0:8, 0:9] = 1
    ap = MaskAP(min_true_area_px=1)
    ap.add("left", partial, np.array([0.9]), one)
    assert ap.figures() == (pytest.approx(1.0), pytest.approx(0.5))
    nothing = MaskAP()
    nothing.add("left", np.zeros((40, 40), np.int32), np.zeros(0), np.zeros((40, 40), np.int32))
    assert nothing.figures() == (None, None) and MaskAP().figures() == (None, None)
    acc = MaskAP()
    acc.add("left", np.zeros((40, 40), np.int32), np.zeros(0), _truth())
    acc.add("right", one, np.array([0.9]), one)
    assert acc.keys() == ["left", "right"]
    assert acc.figures("left") == (0.0, 0.0) and acc.figures("right") == (pytest.approx(1.0), pytest.approx(1.0))
    assert acc.figures()[0] == pytest.approx(34 / 101)  # pooled: 1 of 3 true rocks found, at precision 1


def test_mask_ap_sets_merged_give_the_figures_of_one_set_over_the_same_images() -> None:
    rng = np.random.default_rng(3)
    images = []
    for _ in range(6):
        truth = np.zeros((16, 16), np.int64)
        truth[2:8, 2:8], truth[9:15, 4:12] = 1, 2
        labels = np.roll(truth, rng.choice([0, 1, 4], 2), axis=(0, 1))  # 4 px: off its rock
        images.append((str(rng.choice(["left", "right"])), labels, rng.uniform(0.3, 1.0, 2), truth))
    whole, parts = MaskAP(min_true_area_px=1), [MaskAP(min_true_area_px=1) for _ in range(3)]
    for i, image in enumerate(images):
        whole.add(*image)
        parts[i // 2].add(*image)
    merged = MaskAP(min_true_area_px=1)
    for part in parts:
        merged.extend(part)
    assert (merged.images, merged.truths, merged.detections) == (whole.images, whole.truths, whole.detections)
    assert merged.figures() == whole.figures() and merged.figures("left") == whole.figures("left")
    assert 0.0 < whole.figures()[0] < 1.0  # some masks shifted off their rock: the figures are not trivial


def test_point_matching_counts_the_given_rocks_for_recall() -> None:
    from workbench.eval.segmentation import match_instances

    # The image branch's cloud holds only its masks' points: rock 2, missed, has no point in it.
    truth = np.array([1] * 30 + [0] * 5)
    m = match_instances([np.arange(30)], truth, min_true_points=20)
    assert (m.n_true, m.matched_true) == (1, 1)
    m = match_instances([np.arange(30)], truth, min_true_points=20, counted_ids=np.array([1, 2]))
    assert (m.n_true, m.matched_true, m.matched_predicted) == (2, 1, 1)
    assert m.unmatched_true_ids == (2,)


def test_visible_areas_in_the_camera_that_sees_most() -> None:
    left, right = np.zeros((20, 22), np.int32), np.zeros((20, 30), np.int32)  # the left one cropped to its ROI
    left[10:12, 2:7] = 3  # 10 px
    right[5:8, 20:26] = 3  # 18 px
    left[10:20, 12:22] = 4  # 100 px
    assert visible_areas([left, right], [3, 4, 7]) == [18, 100, 0]
    assert visible_areas([left, right], []) == []


@pytest.mark.slow
@pytest.mark.skipif(not DEFAULT_WEIGHTS.exists(), reason="no shipped segmenter weights")
def test_shipped_segmenter_on_simulator_frames() -> None:
    from workbench.pipelines import make_pipeline
    from workbench.sim.source import default_rig

    rig = default_rig()
    pipeline = make_pipeline(rig, image_branch=True)
    metrics, failures = evaluate(
        (3,),
        1,
        2,
        1000,
        lambda: make_pipeline(rig, image_branch=True),
        pipeline.effective_params(PipelineParams()),
        rig=rig,
        progress=False,
    )
    assert failures == []
    metrics = metrics["img"]
    assert metrics["rocks_3"]["consistent_pct"] == 100.0
    assert metrics["rocks_3"]["f1"] > 0.8
    assert metrics["mask_ap50"]["all"] > 0.8
    assert metrics["inference_ms"]["images"] == 2  # 2 frames x 2 cameras, the first frame left out
    assert len(metrics["rocks_3"]["unmatched_visible_px"]) == 2 * metrics["rocks_3"]["unmatched_rocks_per_frame"]
