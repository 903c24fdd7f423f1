"""`workbench eval segmentation`: the point-cloud rock segmentation against the simulator's rocks (paper, table
"Performance metrics obtained for the rock segmentation ...", row pcl).

Protocol: for each rock count N, `configs` held-out scenes "rocks-N" (hammer parked; config c uses seed
seed_base + c), each one settled layout whose `frames` differ by sensor noise, one fresh Pipeline per config. Per
rock count, over all its frames:
- avg_count (and its std): segments per frame; mae: mean |segments - N|; consistent_pct: % of frames with exactly N;
- instance precision, recall and F1 at IoU 0.5 over rock points, summed over frames (micro average): each point of
  the rocks cloud gets the id of the true rock whose mesh surface lies within TRUTH_BAND_M of it, else 0 (grate
  leftovers, noise); a segment and a true rock match when the IoU of their point sets is >= 0.5 (greedy, one to
  one, highest IoU first). precision = matched segments / segments; recall = matched true rocks / true rocks with
  at least MIN_TRUE_POINTS points in the cloud (rocks the cameras barely see cannot be segmented and are not
  counted);
- merge_pct: % of frames where a segment holds >= MERGE_SHARE of each of two or more true rocks' points (counted
  rocks: those with >= MIN_TRUE_POINTS points), merged_rocks_per_frame: the mean number of rocks in such segments.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from pipeline.config import PipelineParams
from pipeline.frames import Frame, RockTruth
from pipeline.geometry import transform_points
from pipeline.rig import Rig
from pipeline.runner import Pipeline
from workbench.eval.distributed import Failure, config_units, run_units
from workbench.eval.report import fmt

TRUTH_BAND_M = 0.03  # a cloud point within this distance of a rock's mesh surface belongs to that rock
SAMPLE_SPACING_M = 0.004  # mean spacing of the samples of each rock's surface (well under the band)
IOU_THRESHOLD = 0.5
MIN_TRUE_POINTS = 20  # a true rock with fewer points in the rocks cloud is not counted in the recall
MERGE_SHARE = 0.2  # a segment holding this share of each of two rocks' points merges them
BRANCHES = ("pcl", "img", "all")  # "img" and "all": workbench/eval/image_segmentation.py

# The paper's pcl row: N -> (avg count, MAE, consistent %).
PAPER_PCL = {
    1: (1.01, 0.01, 99.33),
    2: (1.73, 0.27, 73.15),
    3: (2.78, 0.28, 74.93),
    5: (4.48, 0.52, 65.67),
    7: (5.31, 1.70, 15.32),
}


def sample_rock_surfaces(
    rocks: Sequence[RockTruth], spacing_m: float = SAMPLE_SPACING_M, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) points on the rocks' mesh surfaces in the base frame, about `spacing_m` apart, and (M,) their rock ids.

    Each mesh's vertices plus area-weighted uniform samples of its triangles (deterministic for `seed`).
    """
    rng = np.random.default_rng(seed)
    points, ids = [np.zeros((0, 3))], [np.zeros(0, np.int64)]
    for rock in rocks:
        v = np.asarray(rock.vertices_rock, np.float64)
        a, b, c = (v[rock.triangles[:, k]] for k in range(3))
        areas = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        n = int(np.ceil(areas.sum() / spacing_m**2))
        tri = rng.choice(len(areas), n, p=areas / areas.sum()) if n and areas.sum() > 0 else np.zeros(0, np.int64)
        u, w = rng.random((2, len(tri)))
        flip = u + w > 1.0
        u[flip], w[flip] = 1.0 - u[flip], 1.0 - w[flip]
        surface = a[tri] + u[:, None] * (b[tri] - a[tri]) + w[:, None] * (c[tri] - a[tri])
        on_rock = transform_points(rock.T_base_rock, np.concatenate([v, surface]))
        points.append(on_rock)
        ids.append(np.full(len(on_rock), rock.rock_id, np.int64))
    return np.concatenate(points), np.concatenate(ids)


class TruthLabeller:
    """Labels aux-frame cloud points with the id of the true rock within `band_m` of them (0: none). The rocks are
    static in a config, so their surface samples and KD-tree are built once."""

    def __init__(
        self,
        rocks: Sequence[RockTruth],
        T_base_aux: np.ndarray,
        band_m: float = TRUTH_BAND_M,
        spacing_m: float = SAMPLE_SPACING_M,
    ) -> None:
        points, self.sample_ids = sample_rock_surfaces(rocks, spacing_m)
        self.tree = cKDTree(points) if len(points) else None
        self.T_base_aux = np.asarray(T_base_aux, np.float64)
        self.band_m = band_m
        self.rock_ids = np.array(sorted(r.rock_id for r in rocks), np.int64)

    def __call__(self, cloud_aux: np.ndarray) -> np.ndarray:
        """(N, 3) points in the aux frame -> (N,) int64 rock ids, 0 for points near no rock."""
        cloud_aux = np.asarray(cloud_aux, np.float64).reshape(-1, 3)
        labels = np.zeros(len(cloud_aux), np.int64)
        if self.tree is None or not len(cloud_aux):
            return labels
        _, nearest = self.tree.query(transform_points(self.T_base_aux, cloud_aux), distance_upper_bound=self.band_m)
        hit = nearest < len(self.sample_ids)
        labels[hit] = self.sample_ids[nearest[hit]]
        return labels


@dataclass(frozen=True)
class FrameMatch:
    """One frame's instance matching: counts of segments, counted true rocks and matches, and merges."""

    n_predicted: int
    n_true: int  # true rocks with >= min_true_points points in the cloud
    matched_predicted: int  # segments matched to any true rock
    matched_true: int  # counted true rocks matched to a segment
    merging_segments: int  # segments holding >= merge_share of each of two or more counted rocks
    merged_rocks: int  # counted rocks inside those segments
    unmatched_true_ids: tuple[int, ...] = ()  # counted true rocks no segment matched (missed, or merged into another)
    rocks_s: float = 0.0  # the pipeline's wall time for the frame up to its rocks (`Pipeline.step_rocks`)


def match_instances(
    segments: Sequence[np.ndarray],
    truth: np.ndarray,
    iou_threshold: float = IOU_THRESHOLD,
    min_true_points: int = MIN_TRUE_POINTS,
    merge_share: float = MERGE_SHARE,
    counted_ids: np.ndarray | None = None,
) -> FrameMatch:
    """Greedy one-to-one matching by IoU of `segments` (each an array of point indices) with the true rocks of
    `truth` ((N,) rock id per point, 0 = no rock). The true rocks counted (recall, merges) are those with at least
    `min_true_points` points in `truth`, or the ids `counted_ids` when given: a cloud made of the segments' own
    points (the image branch's masked depth) holds no point of the rocks it missed."""
    truth = np.asarray(truth, np.int64)
    ids = np.asarray([] if counted_ids is None else counted_ids, np.int64)
    k = max(int(truth.max(initial=0)), int(ids.max(initial=0))) + 1
    sizes = np.bincount(truth, minlength=k)
    if counted_ids is None:
        counted = sizes >= min_true_points
    else:
        counted = np.zeros(k, bool)
        counted[ids] = True
    counted[0] = False
    inter = np.array([np.bincount(truth[np.asarray(s, np.int64)], minlength=k) for s in segments]).reshape(-1, k)
    seg_sizes = np.array([len(s) for s in segments], np.int64)
    union = seg_sizes[:, None] + sizes[None, :] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1), 0.0)
    iou[:, 0] = 0.0  # "no rock" is not an instance
    used_seg, used_rock = set(), set()
    for flat in np.argsort(-iou, axis=None, kind="stable"):
        s, r = divmod(int(flat), k)
        if iou[s, r] < iou_threshold:
            break
        if s not in used_seg and r not in used_rock:
            used_seg.add(s)
            used_rock.add(r)
    holds = (inter >= merge_share * sizes[None, :]) & counted[None, :] & (inter > 0)
    per_segment = holds.sum(axis=1)
    return FrameMatch(
        n_predicted=len(segments),
        n_true=int(counted.sum()),
        matched_predicted=len(used_seg),
        matched_true=sum(1 for r in used_rock if counted[r]),
        merging_segments=int((per_segment >= 2).sum()),
        merged_rocks=int(per_segment[per_segment >= 2].sum()),
        unmatched_true_ids=tuple(int(r) for r in np.flatnonzero(counted) if r not in used_rock),
    )


def score_frame(frame: Frame, labeller: TruthLabeller, pipeline: Pipeline, params: PipelineParams) -> FrameMatch:
    """One pipeline step up to the rocks (`Pipeline.step_rocks`: segmentation is scored before stage 4, whose poses
    would cost time for nothing), its segments matched to the truth of `labeller`, with the step's wall time."""
    t0 = time.perf_counter()
    result = pipeline.step_rocks(frame, params).result
    rocks_s = time.perf_counter() - t0
    match = match_instances([r.point_indices for r in result.rocks], labeller(result.cloud_rocks_aux))
    return dataclasses.replace(match, rocks_s=rocks_s)


def evaluate_config(
    n_rocks: int,
    seed: int,
    frames: int,
    pipeline: Pipeline,
    params: PipelineParams,
    rig: Rig | None = None,
    rock_family: str = "rounded",
    rock_meshes: Path | None = None,
) -> list[FrameMatch]:
    """One config: scene "rocks-N" of `seed` (its rocks of `rock_family`, or from the files of `rock_meshes`), one
    renderer, one truth KD-tree, `frames` frames scored as they are rendered (`score_frame`)."""
    rendered = _rendered(n_rocks, seed, frames, rig, rock_family, rock_meshes)
    return [score_frame(frame, labeller, pipeline, params) for frame, labeller in rendered]


def _rendered(
    n_rocks: int, seed: int, frames: int, rig: Rig | None, rock_family: str, rock_meshes: Path | None
) -> Iterator[tuple[Frame, TruthLabeller]]:
    """A config's frames in order (the simulator's sensor noise runs on from frame to frame), each with the truth
    labeller of its rocks, built from the first (the rocks are static in a config)."""
    from workbench.sim.source import SimSource

    source = SimSource(f"rocks-{n_rocks}", frames, seed, rig, rock_family, rock_meshes)
    labeller: TruthLabeller | None = None
    for index in range(frames):
        frame = source.frame(index)
        labeller = labeller or TruthLabeller(frame.truth.rocks, frame.truth.T_base_aux)
        yield frame, labeller


@dataclass(frozen=True)
class Layout:
    """A config rendered once and kept, to score many parameter sets on (`workbench tune`): its frames, their truth
    left out (the pipeline never reads it; it is 2/3 of a frame's bytes), and the truth labeller of its rocks."""

    frames: tuple[Frame, ...]
    labeller: TruthLabeller


def render_layout(n_rocks: int, seed: int, frames: int, rig: Rig | None = None, rock_family: str = "rounded") -> Layout:
    """The config `evaluate_config` scores, rendered: the same frames, in the same order."""
    rendered = list(_rendered(n_rocks, seed, frames, rig, rock_family, None))
    return Layout(tuple(dataclasses.replace(frame, truth=None) for frame, _ in rendered), rendered[0][1])


def score_layout(layout: Layout, pipeline: Pipeline, params: PipelineParams) -> list[FrameMatch]:
    """`evaluate_config`'s matches for a rendered layout: `pipeline` (fresh) stepped over its frames."""
    return [score_frame(frame, layout.labeller, pipeline, params) for frame in layout.frames]


def _ratio(a: int, b: int) -> float | None:
    return a / b if b else None


def summarise(n_rocks: int, matches: Sequence[FrameMatch]) -> dict:
    """The metrics of one rock count from its frames' matches."""
    counts = np.array([m.n_predicted for m in matches], np.float64)
    errors = np.abs(counts - n_rocks)
    matched_pred = sum(m.matched_predicted for m in matches)
    matched_true = sum(m.matched_true for m in matches)
    precision = _ratio(matched_pred, sum(m.n_predicted for m in matches))
    recall = _ratio(matched_true, sum(m.n_true for m in matches))
    f1 = None
    if precision is not None and recall is not None:
        f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {
        "avg_count": float(counts.mean()),
        "avg_count_std": float(counts.std()),
        "mae": float(errors.mean()),
        "mae_std": float(errors.std()),
        "consistent_pct": float(100.0 * np.mean(counts == n_rocks)),
        "precision": precision,
        "recall": recall,
        "f1": f1,
        "merge_pct": float(100.0 * np.mean([m.merging_segments > 0 for m in matches])),
        "merged_rocks_per_frame": float(np.mean([m.merged_rocks for m in matches])),
        "counted_true_rocks_per_frame": float(np.mean([m.n_true for m in matches])),
        "frames": len(matches),
    }


def evaluate(
    rock_counts: Sequence[int],
    configs: int,
    frames: int,
    seed_base: int,
    make_pipeline: Callable[[], Pipeline],
    params: PipelineParams,
    rig: Rig | None = None,
    rock_family: str = "rounded",
    rock_meshes: Path | None = None,
    ray: str | None = None,
    progress: bool = True,
) -> tuple[dict, list[Failure]]:
    """(metrics["pcl"]["rocks_<N>"] for each rock count on `rig` (default: the lab), its rocks of `rock_family` (or
    from the files of `rock_meshes`), the units that failed); `make_pipeline()` builds a fresh Pipeline (one per
    config). Each rock count x config is a unit, in-process or on the Ray cluster at `ray`
    (`workbench.eval.distributed`); the figures do not depend on where the units ran, but for "rocks_ms_p50", the
    median time of the pipeline up to the rocks."""
    units = config_units(
        evaluate_config, rock_counts, configs, seed_base, frames, make_pipeline, params, rig, rock_family, rock_meshes
    )
    results, failures = run_units(units, ray, "segmentation", progress)
    matches = {n: [m for c in range(configs) for m in results.get((n, c), [])] for n in rock_counts}
    out = {  # a count whose units all failed has no row
        f"rocks_{n}": summarise(n, matches[n])
        | {"rocks_ms_p50": float(1e3 * np.median([m.rocks_s for m in matches[n]]))}
        for n in rock_counts
        if matches[n]
    }
    return {"pcl": out}, failures


def print_table(metrics: dict) -> None:
    """Per rock count: ours beside the paper's pcl row (avg count, MAE, consistent %), then F1 and merges."""
    header = (
        f"{'# rocks':>7s}{'avg count':>17s}{'paper':>7s}{'MAE':>17s}{'paper':>7s}{'cons. %':>9s}{'paper':>7s}"
        f"{'prec.':>7s}{'recall':>7s}{'F1':>7s}{'merge %':>9s}{'merged/fr':>10s}"
    )
    print(header)
    print("-" * len(header))
    for key, m in metrics["pcl"].items():
        n = int(key.split("_")[1])
        paper = PAPER_PCL.get(n, (None, None, None))
        print(
            f"{n:7d}{m['avg_count']:8.2f} ± {m['avg_count_std']:5.2f}{fmt(paper[0])}"
            f"{m['mae']:8.2f} ± {m['mae_std']:5.2f}{fmt(paper[1])}{m['consistent_pct']:9.2f}{fmt(paper[2])}"
            f"{fmt(m['precision'])}{fmt(m['recall'])}{fmt(m['f1'])}{m['merge_pct']:9.2f}"
            f"{m['merged_rocks_per_frame']:10.2f}"
        )
    print(
        f"instances: IoU >= {IOU_THRESHOLD} over rock points (truth: within {TRUTH_BAND_M * 100:g} cm of a rock's "
        f"mesh); recall over true rocks with >= {MIN_TRUE_POINTS} points in the rocks cloud"
    )
