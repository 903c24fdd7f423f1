"""The image branch's evaluation: mask AP matching on hand-made masks, the unmatched rocks' visible areas; the shipped
segmenter on simulator frames."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import PipelineParams, load_machine
from pipeline.image_segmentation import DEFAULT_WEIGHTS
from workbench.eval.image_segmentation import MaskAP, average_precision, evaluate, match_masks, visible_areas


def _truth() -> np.ndarray:
    truth = np.zeros((40, 40), np.int32)
    truth[0:10, 0:10] = 5
    truth[20:30, 20:30] = 9
    truth[35:37, 35:37] = 11  # 4 px: ignored
    return truth


def test_match_masks_tp_fp_and_ignored() -> None:
    pred = np.zeros((40, 40), np.int32)
    pred[0:10, 0:9] = 1  # IoU 0.9 with rock 5
    pred[20:30, 20:24] = 2  # IoU 0.4 with rock 9: false positive
    pred[35:37, 35:37] = 3  # the ignored sliver
    scores, outcome, n_true = match_masks(pred, np.array([0.9, 0.8, 0.95]), _truth(), min_true_area_px=10)
    assert outcome.tolist() == [1, 0, -1] and n_true == 2
    assert scores.tolist() == pytest.approx([0.9, 0.8, 0.95])


def test_match_masks_one_to_one() -> None:
    pred = np.zeros((40, 40), np.int32)
    pred[0:10, 0:10] = 1
    truth = np.zeros((40, 40), np.int32)
    truth[0:10, 0:10] = 2
    _, outcome, _ = match_masks(pred, np.array([0.9]), truth, min_true_area_px=1)
    assert outcome.tolist() == [1]
    _, outcome, n = match_masks(np.zeros((40, 40), np.int32), np.zeros(0), truth, min_true_area_px=1)
    assert outcome.tolist() == [] and n == 1


def test_average_precision_hand_computed() -> None:
    # Ranked TP, FP, TP with 2 true instances: precision 1 up to recall 0.5, then 2/3 up to recall 1.
    ap = average_precision(np.array([0.9, 0.8, 0.7]), np.array([1, 0, 1]), 2)
    assert ap == pytest.approx((51 * 1.0 + 50 * 2 / 3) / 101)
    assert average_precision(np.array([0.9]), np.array([1]), 1) == pytest.approx(1.0)
    assert average_precision(np.zeros(0), np.zeros(0, np.int64), 3) == 0.0
    assert average_precision(np.zeros(0), np.zeros(0, np.int64), 0) is None
    acc = MaskAP()
    acc.add("left", np.zeros((40, 40), np.int32), np.zeros(0), _truth())
    assert acc.ap("left") == 0.0 and acc.ap() == 0.0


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
    from workbench.sim.source import DEFAULT_MACHINE, nominal_calibration

    desc = load_machine(DEFAULT_MACHINE)
    metrics = evaluate(
        (3,), 1, 2, 1000, lambda: make_pipeline(desc, nominal_calibration(), image_branch=True), PipelineParams()
    )["img"]
    assert metrics["rocks_3"]["consistent_pct"] == 100.0
    assert metrics["rocks_3"]["f1"] > 0.8
    assert metrics["mask_ap50"]["all"] > 0.8
    assert metrics["inference_ms"]["images"] == 2  # 2 frames x 2 cameras, the first frame left out
    assert len(metrics["rocks_3"]["unmatched_visible_px"]) == 2 * metrics["rocks_3"]["unmatched_rocks_per_frame"]
