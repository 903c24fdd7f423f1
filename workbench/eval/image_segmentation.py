"""`workbench eval segmentation --branch img`: the image branch against the simulator's truth (paper, table
"Performance metrics obtained for the rock segmentation ...", row img).

Protocol: as the point-cloud branch's (workbench/eval/segmentation.py): for each rock count N, `configs` held-out
scenes "rocks-N" (config c uses seed seed_base + c, never a training seed), `frames` frames each, one fresh Pipeline
per config with the image branch synchronous (each frame segmented on its own images). Per rock count:
- avg_count, mae, consistent_pct: the fused rocks (left and right detections of one rock count once) against N;
- precision, recall, f1 at IoU 0.5 over rock points, as for pcl: the fused rocks' points are labelled with the true
  rock within the truth band, a fused rock matches a true rock when the IoU of their point sets (within the image
  branch's cloud) is >= 0.5; the recall counts the true rocks the pcl recall counts (>= MIN_TRUE_POINTS points in
  the rocks cloud), since the image branch's cloud holds no point of a rock it missed;
- mask_ap50 and mask_ap50_95 per camera and over both ("all"): COCO mask AP of the full-image masks against the
  simulator's rock ids, in the ROI, as pycocotools' COCOeval computes it (`MaskAP`): at IoU 0.5, and averaged over
  IoU 0.5:0.05:0.95. True rocks with fewer than MIN_TRUE_AREA_PX visible pixels (slivers behind other rocks) are
  ignored: they count neither as misses nor, when matched, as false positives;
- unmatched rocks: the counted true rocks no fused rock matched (missed, or merged into another), per frame, and
  the visible area of each in the camera that sees most of it (full-image pixels in the ROI), which tells a sliver
  of a rock under others from a rock merged into its neighbour (docs/experiments/image-segmentation.md has what
  they were with the shipped weights);
- inference_ms: per image, preprocessing + model + mapping the masks back (median and p95; each config's first
  step is left out: a fresh pipeline's warm-up).
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from pipeline.config import PipelineParams
from pipeline.image_segmentation import ImageSegmentationDetails
from pipeline.rig import Rig
from pipeline.runner import Pipeline
from workbench.eval.distributed import Failure, config_units, run_units
from workbench.eval.report import fmt

MIN_TRUE_AREA_PX = 60  # true rocks with fewer visible pixels are ignored (the default min_mask_area_px)

# The paper's img row: N -> (avg count, MAE, consistent %).
PAPER_IMG = {
    1: (1.00, 0.00, 100.00),
    2: (1.76, 0.24, 76.40),
    3: (2.83, 0.23, 80.80),
    5: (4.97, 0.10, 92.55),
    7: (6.81, 0.27, 80.32),
}


class MaskAP:
    """COCO mask AP of instance label maps against true instance ids, accumulated over images per key (e.g. camera
    name) and computed by pycocotools' COCOeval (iouType "segm", at most 100 detections per image).

    True rocks under `min_true_area_px` visible pixels (slivers behind other rocks) are left out through COCOeval's
    area range ([min_true_area_px, inf)), not as crowds: a region out of the range is matched with the ordinary mask
    IoU and a detection matched to it is ignored, whereas a crowd would be matched by the intersection over the
    detection's area (a small detection inside a large region would then be ignored whatever its IoU), and an
    `ignore` flag given with the annotations is overwritten by COCOeval from `iscrowd`. The range is symmetric: a
    detection under it that matches nothing is ignored too, not a false positive (the pipeline drops such masks
    before, `min_mask_area_px`, and the training's validation drops them too)."""

    def __init__(self, min_true_area_px: int = MIN_TRUE_AREA_PX) -> None:
        self.min_true_area_px = min_true_area_px
        self.images: list[dict] = []  # COCO images, the key of each in its "key" field
        self.truths: list[dict] = []  # COCO ground-truth annotations (compressed RLE)
        self.detections: list[dict] = []  # COCO results (compressed RLE, score)

    def add(self, key: str, labels: np.ndarray, scores: np.ndarray, truth_ids: np.ndarray) -> None:
        """One image: (H, W) predicted label map (k = instance k, score scores[k - 1], 0 none) and (H, W) true
        instance ids (0 background)."""
        image_id = len(self.images) + 1
        h, w = labels.shape
        self.images.append({"id": image_id, "width": w, "height": h, "key": key})
        truth_ids = np.asarray(truth_ids)
        for rock_id in np.unique(truth_ids[truth_ids != 0]):
            rle = _rle(truth_ids == rock_id)
            self.truths.append(
                {
                    "id": len(self.truths) + 1,
                    "image_id": image_id,
                    "category_id": 1,
                    "segmentation": rle,
                    "area": float(mask_utils.area(rle)),
                    "iscrowd": 0,
                }
            )
        scores = np.asarray(scores, np.float64).reshape(-1)
        for k, score in enumerate(scores, start=1):
            self.detections.append(
                {"image_id": image_id, "category_id": 1, "segmentation": _rle(labels == k), "score": float(score)}
            )

    def extend(self, other: MaskAP) -> None:
        """Append `other`'s images, with their truths and detections, after this one's (ids renumbered): units' sets
        merged in key order make the set one run over the same images makes."""
        first_image, first_truth = len(self.images), len(self.truths)
        self.images += [image | {"id": image["id"] + first_image} for image in other.images]
        self.truths += [
            truth | {"id": truth["id"] + first_truth, "image_id": truth["image_id"] + first_image}
            for truth in other.truths
        ]
        self.detections += [d | {"image_id": d["image_id"] + first_image} for d in other.detections]

    def keys(self) -> list[str]:
        """The keys added, in the order they first came."""
        return list(dict.fromkeys(image["key"] for image in self.images))

    def figures(self, key: str | None = None) -> tuple[float | None, float | None]:
        """(AP50, AP50:95) over the images of `key`, or of all keys (None); None where there is no counted true
        instance."""
        image_ids = [image["id"] for image in self.images if key is None or image["key"] == key]
        if not image_ids:
            return None, None
        truth = COCO()
        truth.dataset = {"images": self.images, "annotations": self.truths, "categories": [{"id": 1, "name": "rock"}]}
        with contextlib.redirect_stdout(io.StringIO()):  # pycocotools prints its progress
            truth.createIndex()
            results = truth.loadRes([dict(d) for d in self.detections]) if self.detections else _no_results(truth)
            coco_eval = COCOeval(truth, results, iouType="segm")
            coco_eval.params.imgIds = image_ids
            coco_eval.params.areaRng = [[self.min_true_area_px, np.inf]]
            coco_eval.params.areaRngLbl = ["counted"]
            coco_eval.params.maxDets = [100]
            coco_eval.evaluate()
            coco_eval.accumulate()
        precision = coco_eval.eval["precision"][:, :, 0, 0, 0]  # (IoU thresholds 0.5:0.05:0.95, recall thresholds)
        if (precision < 0).all():  # COCOeval's mark of "no counted true instance"
            return None, None
        return float(precision[0].mean()), float(precision.mean())


def _rle(mask: np.ndarray) -> dict:
    """(H, W) bool -> COCO compressed RLE."""
    return mask_utils.encode(np.asfortranarray(mask, dtype=np.uint8))


def _no_results(truth: COCO) -> COCO:
    """An empty result set for `truth`'s images (loadRes needs at least one result)."""
    results = COCO()
    results.dataset = {"images": truth.dataset["images"], "annotations": [], "categories": truth.dataset["categories"]}
    results.createIndex()
    return results


@dataclass
class ConfigResult:
    """What one config gives the suite: per frame the image branch's point-instance match and the point-cloud
    branch's, per image after the first frame the inference time [s] (the first warms up), per unmatched true rock
    its visible area in the camera that sees most of it [px], and its images' masks for the COCO mask AP."""

    matches: list = field(default_factory=list)
    pcl_matches: list = field(default_factory=list)
    inference_s: list[float] = field(default_factory=list)
    unmatched_px: list[int] = field(default_factory=list)
    ap: MaskAP = field(default_factory=MaskAP)


def evaluate_config(
    n_rocks: int,
    seed: int,
    frames: int,
    pipeline: Pipeline,
    params: PipelineParams,
    rig: Rig | None = None,
    rock_family: str = "rounded",
    rock_meshes: Path | None = None,
) -> ConfigResult:
    """One config: its rocks of `rock_family`, or from the files of `rock_meshes`."""
    from workbench.eval.segmentation import MIN_TRUE_POINTS, TruthLabeller, match_instances
    from workbench.sim.source import SimSource

    source = SimSource(f"rocks-{n_rocks}", frames, seed, rig, rock_family, rock_meshes)
    labeller = None
    out = ConfigResult()
    for index in range(frames):
        frame = source.frame(index)
        result = pipeline.step_rocks(frame, params).result  # scored before stage 4, which is not run
        details: ImageSegmentationDetails = result.segmentation_details["img"]
        roi_truths = []  # per camera, the true rock ids inside the ROI its masks were made in
        if details.masks is not None:
            if index > 0:
                n_images = len(details.masks.cameras)
                out.inference_s += [details.masks.inference_s / max(n_images, 1)] * n_images
            truths = {c.name: t for c, t in zip(frame.cameras, frame.truth.cameras, strict=True)}
            for cm in details.masks.cameras:
                x0, y0, x1, y1 = cm.box.roi
                roi_truths.append(truths[cm.name].rock_ids[y0:y1, x0:x1])
                out.ap.add(cm.name, cm.instances.labels[y0:y1, x0:x1], cm.instances.scores, roi_truths[-1])
        if labeller is None:
            labeller = TruthLabeller(frame.truth.rocks, frame.truth.T_base_aux)
        points = np.concatenate([c.points_aux for c in details.clouds]).reshape(-1, 3)
        labels = np.concatenate(details.fused_labels) if details.fused_labels else np.zeros(0, np.int32)
        segments = [np.flatnonzero(labels == k) for k in details.rock_ids]
        # Recall over the rocks the point-cloud branch's recall counts (>= MIN_TRUE_POINTS in the rocks cloud).
        pcl_truth = labeller(result.cloud_rocks_aux)
        visible = np.flatnonzero(np.bincount(pcl_truth) >= MIN_TRUE_POINTS)
        out.matches.append(match_instances(segments, labeller(points), counted_ids=visible[visible > 0]))
        out.pcl_matches.append(match_instances([r.point_indices for r in result.rocks], pcl_truth))
        out.unmatched_px += visible_areas(roi_truths, out.matches[-1].unmatched_true_ids)
    return out


def visible_areas(roi_truths: Sequence[np.ndarray], rock_ids: Sequence[int]) -> list[int]:
    """Per rock id, its visible pixels in the camera that shows most of it: `roi_truths` holds each camera's true
    rock ids ((h, w) int) inside its ROI."""
    if not rock_ids:
        return []
    ids = np.asarray(rock_ids, np.int64)
    areas = np.zeros(len(ids), np.int64)
    for truth in roi_truths:
        areas = np.maximum(areas, np.bincount(truth.ravel(), minlength=int(ids.max()) + 1)[ids])
    return areas.tolist()


def evaluate(
    rock_counts: Sequence[int],
    configs: int,
    frames: int,
    seed_base: int,
    make_pipeline: Callable[[], Pipeline],
    params: PipelineParams,
    with_pcl: bool = False,
    rig: Rig | None = None,
    rock_family: str = "rounded",
    rock_meshes: Path | None = None,
    ray: str | None = None,
    progress: bool = True,
) -> tuple[dict, list[Failure]]:
    """(metrics["img"]: rocks_<N> (the pcl table's entries), mask_ap50 per camera and pooled ("all"), inference_ms;
    with `with_pcl` also metrics["pcl"] from the same steps; the units that failed). `make_pipeline()` builds a fresh
    Pipeline (one per config) with an ImageSegmenter among its segmenters; the scenes' rocks are of `rock_family`,
    or from the files of `rock_meshes`. Each rock count x config is a unit, in-process or on the Ray cluster at
    `ray` (`workbench.eval.distributed`): the mask AP is computed once over every unit's images, merged in key
    order, so the figures do not depend on where the units ran, but for the inference times."""
    from workbench.eval.segmentation import summarise

    units = config_units(
        evaluate_config, rock_counts, configs, seed_base, frames, make_pipeline, params, rig, rock_family, rock_meshes
    )
    results, failures = run_units(units, ray, "segmentation", progress)
    ap = MaskAP()
    for key in sorted(results):
        ap.extend(results[key].ap)
    img: dict[str, dict] = {}
    pcl: dict[str, dict] = {}
    for n in rock_counts:
        ran = [results[(n, c)] for c in range(configs) if (n, c) in results]
        if not ran:  # a count whose units all failed has no row
            continue
        matches = [m for r in ran for m in r.matches]
        unmatched_px = [px for r in ran for px in r.unmatched_px]
        img[f"rocks_{n}"] = summarise(n, matches) | {
            "unmatched_rocks_per_frame": len(unmatched_px) / max(len(matches), 1),
            "unmatched_visible_px": sorted(unmatched_px),
        }
        pcl[f"rocks_{n}"] = summarise(n, [m for r in ran for m in r.pcl_matches])
    figures = {key: ap.figures(key) for key in ap.keys()} | {"all": ap.figures()}
    img["mask_ap50"] = {key: f[0] for key, f in figures.items()}
    img["mask_ap50_95"] = {key: f[1] for key, f in figures.items()}
    t_ms = np.array([t for r in results.values() for t in r.inference_s]) * 1e3
    img["inference_ms"] = {
        "median": float(np.median(t_ms)) if len(t_ms) else None,
        "p95": float(np.percentile(t_ms, 95)) if len(t_ms) else None,
        "images": len(t_ms),
    }
    return ({"img": img, "pcl": pcl} if with_pcl else {"img": img}), failures


def _median_px(areas: Sequence[int]) -> str:
    return f"{np.median(areas):.0f}" if len(areas) else "-"


def print_table(metrics: dict) -> None:
    """Per rock count: ours beside the paper's img row, then F1 and the unmatched rocks (per frame, median visible
    area); then mask AP50 per camera and inference time."""
    header = (
        f"{'# rocks':>7s}{'avg count':>17s}{'paper':>7s}{'MAE':>17s}{'paper':>7s}{'cons. %':>9s}{'paper':>7s}"
        f"{'prec.':>7s}{'recall':>7s}{'F1':>7s}{'unm./fr':>9s}{'unm. px':>9s}"
    )
    print(header)
    print("-" * len(header))
    img = metrics["img"]
    for key, m in img.items():
        if not key.startswith("rocks_"):
            continue
        n = int(key.split("_")[1])
        paper = PAPER_IMG.get(n, (None, None, None))
        print(
            f"{n:7d}{m['avg_count']:8.2f} ± {m['avg_count_std']:5.2f}{fmt(paper[0])}"
            f"{m['mae']:8.2f} ± {m['mae_std']:5.2f}{fmt(paper[1])}{m['consistent_pct']:9.2f}{fmt(paper[2])}"
            f"{fmt(m['precision'])}{fmt(m['recall'])}{fmt(m['f1'])}"
            f"{m['unmatched_rocks_per_frame']:9.2f}{_median_px(m['unmatched_visible_px']):>9s}"
        )
    for name, key in (("AP50", "mask_ap50"), ("AP50:95", "mask_ap50_95")):
        aps = ", ".join(f"{k} {fmt(v, 0)}" for k, v in img.get(key, {}).items())
        print(f"mask {name} (COCOeval, true rocks under {MIN_TRUE_AREA_PX} px ignored): {aps}")
    t = img["inference_ms"]
    print(f"inference per image: median {fmt(t['median'], 0)} ms, p95 {fmt(t['p95'], 0)} ms ({t['images']} images)")
