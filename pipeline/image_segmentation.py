"""Stage 3, image branch: rock instance masks on RGB(-D), masked depth, labelled clouds and their left/right fusion.

The paper's steps ("Image rocks segmentation", "Masked point cloud generation and fusion"):
1. per camera, its fixed region of interest around the grate is cropped, resized with the aspect ratio kept and
   padded to the square model input (`Letterbox`);
2. the instance segmentation model gives masks with scores; those above the confidence threshold are mapped back
   to the full image: the camera's "labelled" image (`InstanceModel`: the shipped RockNet, pipeline/rock_model.py,
   or an exported RTMDet-Ins, pipeline/onnx_rtmdet.py). The shipped RockNet is RGB-D: it also takes the camera's
   sensor depth, letterboxed like the image (nearest pixel), where the paper's RTMDet has RGB only;
3. the labels, on the depth's stride grid, select the bilateral-filtered depth (NaN elsewhere): the masked depth,
   unprojected into a labelled cloud in the aux frame (`labelled_cloud`). The pixels of the depth self-filter's
   robot mask are left out too: a mask may spill onto the arm in front of a rock. So are the points the rocks
   stack's box and grizzly filters remove (the runner's `keep_rock_points`), as in the point-cloud branch: a mask's
   edge on the grate behind a rock, and a false detection on the grate or the floor, whose points all go;
4. the 3D centroids of the left and right detections are matched greedily by distance without repeats; a right
   detection closer than the fusion distance to its match takes the left's label, others keep their own
   (`match_detections`, `fuse_detections`). Beyond the paper, a detection scoring below `confirm_below` counts only
   when the other camera's detection is fused with it;
5. each fused label's points become a rock for stage 4 (base frame, PCA box).
`ImageSegmenter` runs the branch on the frame it is given; the live loop may run it beside the pipeline and reuse
its latest rocks while the next masks are computed (workbench/live/segmenters.py), as the paper reuses its masks.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np

from pipeline.breaking_poses import RockCloud
from pipeline.clouds import depth_points_aux
from pipeline.config import ImageSegmentationParams, PipelineParams
from pipeline.devices import Device, onnx_providers, torch_device
from pipeline.frames import CameraResult, Frame, SourceRocks
from pipeline.geometry import transform_points
from pipeline.rock_segmentation import fit_obb
from pipeline.shapes import Bool, Float, Float64, Int, Int32, Real, Shaped, UInt8, checked

PAPER_CONFIDENCE_THRESHOLD = 0.75  # the paper's RTMDet score threshold (table "RTMDet parameters")
PAPER_INPUT_SIZE = 480  # the paper's model input side [px]
PAD_VALUE = 114  # grey of the padding (RTMDet's and YOLO's letterbox value)
DEFAULT_WEIGHTS = Path(__file__).parent / "assets" / "rock_segmenter.pt"


# ---------------------------------------------------------------------------------------------------------------
# 1. Regions of interest.


@dataclass(frozen=True)
class Letterbox:
    """A ROI of an image as the square model input: cropped, resized (aspect ratio kept) into the top-left corner,
    the rest padded. Pixel centres map as in cv2.resize: input x' = (x - x0 + 0.5) * scale_x - 0.5."""

    roi: tuple[int, int, int, int]  # (x0, y0, x1, y1) inside the image, end exclusive
    size: int  # the input's side
    resized: tuple[int, int]  # (w, h) of the resized ROI, w, h <= size

    @staticmethod
    def fit(roi: Sequence[int] | None, image_shape: Sequence[int], size: int) -> Letterbox:
        """The letterbox of `roi` (None: the whole image) clipped to an image of shape (H, W, ...)."""
        h, w = int(image_shape[0]), int(image_shape[1])
        x0, y0, x1, y1 = (0, 0, w, h) if roi is None else (int(v) for v in roi)
        x0, x1 = max(0, min(x0, w)), max(0, min(x1, w))
        y0, y1 = max(0, min(y0, h)), max(0, min(y1, h))
        if x1 - x0 < 1 or y1 - y0 < 1:
            raise ValueError(f"ROI {roi} leaves nothing of a {w}x{h} image")
        scale = size / max(x1 - x0, y1 - y0)
        rw = min(size, max(1, round((x1 - x0) * scale)))
        rh = min(size, max(1, round((y1 - y0) * scale)))
        return Letterbox((x0, y0, x1, y1), int(size), (rw, rh))

    @property
    def scale_x(self) -> float:
        return self.resized[0] / (self.roi[2] - self.roi[0])

    @property
    def scale_y(self) -> float:
        return self.resized[1] / (self.roi[3] - self.roi[1])

    @checked
    def crop(self, rgb: UInt8[np.ndarray, "H W 3"]) -> UInt8[np.ndarray, "{self.size} {self.size} 3"]:
        """Image -> model input."""
        x0, y0, x1, y1 = self.roi
        out = np.full((self.size, self.size, 3), PAD_VALUE, np.uint8)
        out[: self.resized[1], : self.resized[0]] = cv2.resize(
            np.ascontiguousarray(rgb[y0:y1, x0:x1]), self.resized, interpolation=cv2.INTER_AREA
        )
        return out

    @checked
    def crop_nearest(
        self, values: Shaped[np.ndarray, "H W"], fill: float
    ) -> Shaped[np.ndarray, "{self.size} {self.size}"]:
        """Per-pixel values that must not be blended (instance ids, depth with NaN) -> the model input's, of the
        same dtype: each input pixel takes the value of the image pixel its centre falls in; `fill` in the
        padding."""
        x0, y0, x1, y1 = self.roi
        rw, rh = self.resized
        cols = np.minimum(x0 + ((np.arange(rw) + 0.5) / self.scale_x).astype(np.int64), x1 - 1)
        rows = np.minimum(y0 + ((np.arange(rh) + 0.5) / self.scale_y).astype(np.int64), y1 - 1)
        out = np.full((self.size, self.size), fill, values.dtype)
        out[:rh, :rw] = np.asarray(values).take(rows, 0).take(cols, 1)  # two 1-D takes: ~3x a 2-D fancy index
        return out

    @checked
    def image_to_input(self, xy: Real[np.ndarray, "N 2"]) -> Float64[np.ndarray, "N 2"]:
        """Image pixel coordinates (x, y) -> input coordinates."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        s = np.array([self.scale_x, self.scale_y])
        return (xy - np.array(self.roi[:2]) + 0.5) * s - 0.5

    @checked
    def input_to_image(self, xy: Real[np.ndarray, "N 2"]) -> Float64[np.ndarray, "N 2"]:
        """Input coordinates (x, y) -> image pixel coordinates."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        s = np.array([self.scale_x, self.scale_y])
        return (xy + 0.5) / s - 0.5 + np.array(self.roi[:2])

    @checked
    def labels_to_image(
        self, labels: Int[np.ndarray, "{self.size} {self.size}"], image_shape: Sequence[int]
    ) -> Int32[np.ndarray, "{image_shape[0]} {image_shape[1]}"]:
        """Label map of the input -> that of the image, 0 outside the ROI. Each image pixel takes the label of the
        input pixel its centre falls in (nearest neighbour)."""
        x0, y0, x1, y1 = self.roi
        cols = np.minimum(((np.arange(x0, x1) - x0 + 0.5) * self.scale_x).astype(np.int64), self.resized[0] - 1)
        rows = np.minimum(((np.arange(y0, y1) - y0 + 0.5) * self.scale_y).astype(np.int64), self.resized[1] - 1)
        out = np.zeros((int(image_shape[0]), int(image_shape[1])), np.int32)
        out[y0:y1, x0:x1] = np.asarray(labels).take(rows, 0).take(cols, 1)
        return out


# ---------------------------------------------------------------------------------------------------------------
# 2. The model.


@dataclass(frozen=True, eq=False)
class Instances:
    """Instances in one image (model input or full image): a label map and each instance's score."""

    labels: np.ndarray  # (H, W) int32, 0 background, k = instance k (1-based)
    scores: np.ndarray  # (K,) float32, the score of instance k at index k - 1
    centres_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))  # (K, 2) x, y (if known)


@runtime_checkable
class InstanceModel(Protocol):
    """An instance segmentation model over square uint8 RGB inputs (and, if it `uses_depth`, the registered depth)."""

    input_size: int | None  # its own input side: the one it needs (fixed) or runs best at; None = not known
    fixed_input_size: bool  # True: it runs at `input_size` only, whatever the parameters say
    confidence_threshold: float  # its own, used where the parameters give none
    uses_depth: bool  # True: `predict` takes `depth_m`, (B, S, S) float32 metres (NaN invalid) letterboxed like RGB
    runs_on: str  # what runs it, on which device (for a report: `bench` prints it)

    def predict(
        self, inputs: np.ndarray, confidence_threshold: float, mask_threshold: float, depth_m: np.ndarray | None = None
    ) -> list[Instances]: ...  # (B, S, S, 3) uint8 -> per input its instances at (S, S); depth only if uses_depth


def onnx_session_options(num_threads: int | None = None) -> Any:
    """onnxruntime session options for an image-branch model: every graph optimisation, and threads that sleep
    between runs rather than spin. Spinning threads take CPU that the pipeline's stages need when the model runs
    beside them on few cores (docs/experiments/performance.md)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if num_threads is not None:
        options.intra_op_num_threads = num_threads
    return options


def load_instance_model(
    path: str | Path = "", num_threads: int | None = None, runtime: str = "onnxruntime", device: Device = "cpu"
) -> InstanceModel:
    """ "" = the shipped RockNet weights; a .onnx file = an RTMDet-Ins export (onnxruntime); else RockNet weights,
    run by `runtime` ("onnxruntime", "onnxruntime-int8" or "torch"); on `device` (pipeline/devices.py)."""
    path = Path(path) if str(path) else DEFAULT_WEIGHTS
    if not path.exists():
        raise FileNotFoundError(f"image_segmentation.model: {path} does not exist")
    if path.suffix == ".onnx":
        from pipeline.onnx_rtmdet import OnnxRTMDetIns

        return OnnxRTMDetIns(path, num_threads=num_threads, providers=onnx_providers(device))
    from pipeline.rock_model import RockNetModel

    return RockNetModel(
        path,
        num_threads=num_threads,
        runtime=runtime,
        providers=onnx_providers(device),
        torch_device=torch_device(device),
    )


def to_image_instances(instances: Instances, box: Letterbox, image_shape: Sequence[int], min_area_px: int) -> Instances:
    """Model-input instances -> full-image instances: mapped back, those under `min_area_px` dropped, renumbered by
    decreasing score (label 1 = the most confident)."""
    full = box.labels_to_image(instances.labels, image_shape)
    x0, y0, x1, y1 = box.roi
    in_roi = full[y0:y1, x0:x1]  # counted and relabelled over the ROI only (a third of a 960x600 image), the rest 0
    k = len(instances.scores)
    area = np.bincount(in_roi.ravel(), minlength=k + 1)[1 : k + 1]
    order = [i for i in np.argsort(-instances.scores, kind="stable") if area[i] >= min_area_px]
    relabel = np.zeros(k + 1, np.int32)
    relabel[np.asarray(order, np.int64) + 1] = np.arange(1, len(order) + 1)
    in_roi[...] = relabel[in_roi]
    centres = instances.centres_px.reshape(-1, 2)
    centres = box.input_to_image(centres[order]).astype(np.float32) if len(centres) == k else np.zeros((0, 2))
    return Instances(full, instances.scores[order].astype(np.float32), centres)


@dataclass(frozen=True, eq=False)
class CameraMasks:
    """One camera's model input and its instances in the full image."""

    name: str
    box: Letterbox
    model_input: np.ndarray  # (S, S, 3) uint8
    instances: Instances  # labels (H, W) of the full image


@dataclass(frozen=True, eq=False)
class MaskSet:
    """The masks of one inference: which frame they were computed on, and how long it took."""

    frame_index: int
    stamp: float
    cameras: tuple[CameraMasks, ...]
    inference_s: float  # preprocessing, model and mapping back, all cameras


def model_input_size(model: InstanceModel, params: ImageSegmentationParams) -> int:
    """The input side `model` runs at under `params`: a fixed one's own, else the parameters', else the model's
    own, else the paper's."""
    if model.fixed_input_size and model.input_size:
        return model.input_size
    return params.input_size or model.input_size or PAPER_INPUT_SIZE


def model_inputs(
    frame: Frame, model: InstanceModel, params: ImageSegmentationParams
) -> tuple[list[Letterbox], np.ndarray, np.ndarray | None]:
    """Step 1 for every camera of `frame`: each ROI's letterbox, the (B, S, S, 3) uint8 inputs and, for an RGB-D
    model, the (B, S, S) sensor depth letterboxed like them (it is registered to the RGB), else None."""
    size = model_input_size(model, params)
    boxes = [Letterbox.fit(params.roi(c.name), c.rgb.shape, size) for c in frame.cameras]
    inputs = np.stack([b.crop(c.rgb) for b, c in zip(boxes, frame.cameras, strict=True)])
    if not model.uses_depth:
        return boxes, inputs, None
    return (
        boxes,
        inputs,
        np.stack([b.crop_nearest(c.depth_m, np.nan) for b, c in zip(boxes, frame.cameras, strict=True)]),
    )


def infer_masks(frame: Frame, model: InstanceModel, params: ImageSegmentationParams) -> MaskSet:
    """Steps 1-2 for every camera of `frame` in one batch."""
    t0 = time.perf_counter()
    boxes, inputs, depth_m = model_inputs(frame, model, params)
    threshold = model.confidence_threshold if params.confidence_threshold is None else params.confidence_threshold
    if depth_m is not None:
        predicted = model.predict(inputs, threshold, params.mask_threshold, depth_m=depth_m)
    else:
        predicted = model.predict(inputs, threshold, params.mask_threshold)
    cameras = tuple(
        CameraMasks(c.name, b, x, to_image_instances(p, b, c.rgb.shape, params.min_mask_area_px))
        for c, b, x, p in zip(frame.cameras, boxes, inputs, predicted, strict=True)
    )
    return MaskSet(frame.index, frame.stamp, cameras, time.perf_counter() - t0)


# ---------------------------------------------------------------------------------------------------------------
# 3. Masked depth and labelled clouds.


@checked
def erode_labels(labels: Int[np.ndarray, "H W"], radius_px: int) -> Int32[np.ndarray, "H W"]:
    """The label map with each instance eroded by `radius_px` (a square window) from the background and from
    the other instances. Eroded over the instances' bounding box grown by the radius only (the ROI's masks cover a
    fraction of the image): every window that can change a label lies inside it, so the labels are those of the
    whole image's erosion."""
    labels = np.asarray(labels)
    if radius_px <= 0:
        return labels.astype(np.int32, copy=False)
    out = np.zeros(labels.shape, np.int32)
    rows, cols = np.flatnonzero(labels.any(axis=1)), np.flatnonzero(labels.any(axis=0))
    if not len(rows):
        return out
    r0, r1 = max(int(rows[0]) - radius_px, 0), int(rows[-1]) + radius_px + 1
    c0, c1 = max(int(cols[0]) - radius_px, 0), int(cols[-1]) + radius_px + 1
    lab = labels[r0:r1, c0:c1].astype(np.uint16)
    kernel = np.ones((2 * radius_px + 1, 2 * radius_px + 1), np.uint8)
    low, high = cv2.erode(lab, kernel), cv2.dilate(lab, kernel)
    out[r0:r1, c0:c1] = np.where(low == high, lab, 0)
    return out


@dataclass(frozen=True, eq=False)
class LabelledCloud:
    """One camera's labelled image on the stride grid, its masked depth and their cloud in the aux frame."""

    name: str
    labels_grid: np.ndarray  # (h, w) int32 instance labels (eroded), 0 = no rock
    masked_depth_m: np.ndarray  # (h, w) float32 the bilateral-filtered depth, NaN outside the rocks and where removed
    points_aux: np.ndarray  # (N, 3) float32
    point_labels: np.ndarray  # (N,) int32 camera-local instance label of each point


@checked
def labelled_cloud(
    name: str,
    labels_image: Int[np.ndarray, "H W"],
    depth_grid_m: Float[np.ndarray, " (H+{stride}-1)//{stride} (W+{stride}-1)//{stride}"],
    stride: int,
    K_grid: Float[np.ndarray, "3 3"],
    T_aux_cam: Float[np.ndarray, "4 4"],
    erosion_px: int = 0,
    min_points: int = 1,
    keep_points: Callable[[Float[np.ndarray, "N 3"]], Bool[np.ndarray, " N"]] | None = None,
) -> LabelledCloud:
    """Full-image labels + the depth on the stride grid (pixel (r, c) = image pixel (stride r, stride c), intrinsics
    K_grid) -> the labelled cloud p = d K_grid^-1 (c, r, 1) in the aux frame. `keep_points` (of aux points) removes
    points, e.g. the rocks stack's box and grizzly filters; their depth is NaN in the masked depth.
    Instances left with fewer than `min_points` points are dropped."""
    labels_grid = erode_labels(labels_image, erosion_px)[::stride, ::stride]
    if labels_grid.shape != depth_grid_m.shape:
        raise ValueError(f"camera {name}: labels on the grid are {labels_grid.shape}, depth is {depth_grid_m.shape}")
    masked = np.where(labels_grid > 0, depth_grid_m, np.float32(np.nan)).astype(np.float32)
    points = depth_points_aux(masked, K_grid, T_aux_cam)
    pixels = np.flatnonzero(np.isfinite(masked.reshape(-1)))  # the points' grid pixels (row-major)
    if keep_points is not None and len(points):
        keep = np.asarray(keep_points(points), bool)
        masked.reshape(-1)[pixels[~keep]] = np.nan
        points, pixels = points[keep], pixels[keep]
    point_labels = labels_grid.reshape(-1)[pixels].astype(np.int32)
    # Every label's count, those without any point (e.g. a mask over the robot's NaN pixels) included: a count only
    # up to the largest label with points left such instances on the grid without a point.
    counts = np.bincount(point_labels, minlength=int(labels_grid.max(initial=0)) + 1)
    small = np.flatnonzero(counts < min_points)
    small = small[small > 0]
    if len(small):
        drop = np.isin(labels_grid, small)
        labels_grid = np.where(drop, 0, labels_grid)
        masked[drop] = np.nan
        kept_points = ~np.isin(point_labels, small)
        points, point_labels = points[kept_points], point_labels[kept_points]
    return LabelledCloud(name, labels_grid.astype(np.int32), masked, points, point_labels)


# ---------------------------------------------------------------------------------------------------------------
# 4. Left/right fusion.


@checked
def match_detections(
    a: Float[np.ndarray, "A 3"], b: Float[np.ndarray, "B 3"], max_distance_m: float
) -> list[tuple[int, int]]:
    """Centroids a and b -> pairs (i, j): greedily the closest remaining pair first, each detection used at
    most once, pairs at or beyond `max_distance_m` left unmatched."""
    a, b = np.asarray(a, np.float64).reshape(-1, 3), np.asarray(b, np.float64).reshape(-1, 3)
    if not len(a) or not len(b):
        return []
    distance = np.linalg.norm(a[:, None] - b[None], axis=2)
    used_a, used_b, pairs = set(), set(), []
    for flat in np.argsort(distance, axis=None, kind="stable"):
        i, j = divmod(int(flat), len(b))
        if distance[i, j] >= max_distance_m:
            break
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    return pairs


@checked
def fuse_detections(
    clouds: Sequence[LabelledCloud],
    max_distance_m: float,
    scores: Sequence[Float[np.ndarray, " _K"]] | None = None,
    confirm_below: float = 0.0,
) -> list[Int32[np.ndarray, " _N"]]:
    """Per camera, the fused label of each point of its cloud, 0 for a detection left unconfirmed (below).

    The first camera's instances keep their labels (1..n); each next camera's are matched against the fused rocks
    so far (their points' centroids, `match_detections`): a match takes that rock's label, the others get new
    labels. `scores` (per camera, the score of instance k at index k - 1) with `confirm_below` > 0 make a detection
    scoring below it a weak one: the strong detections are matched with the rocks holding a strong one first, then
    the rest by distance, and a rock made of one weak detection alone is dropped. A rock the model is unsure of and
    no other camera confirms is most often a fragment of a rock it split in two, or a speck."""
    fused: list[np.ndarray] = []
    rock_points: dict[int, list[np.ndarray]] = {}
    rock_strong: dict[int, bool] = {}
    for index, cloud in enumerate(clouds):
        local = np.unique(cloud.point_labels)
        centroids = np.array([cloud.points_aux[cloud.point_labels == k].mean(axis=0) for k in local]).reshape(-1, 3)
        strong = np.ones(len(local), bool)
        if scores is not None and confirm_below > 0:
            strong = np.asarray(scores[index], np.float64)[local - 1] >= confirm_below
        known = sorted(rock_points)
        known_centroids = np.array([np.concatenate(rock_points[k]).mean(axis=0) for k in known]).reshape(-1, 3)
        known_strong = np.array([rock_strong[k] for k in known], bool)
        label_of: dict[int, int] = {}  # local label -> rock label
        taken: set[int] = set()  # the rocks a detection of this camera took
        # Strong with strong first, then what is left of either (without scores all are strong: the first matches all).
        for known_subset, local_subset in (
            (np.flatnonzero(known_strong), np.flatnonzero(strong)),
            (np.arange(len(known)), np.arange(len(local))),
        ):
            known_left = [i for i in known_subset if known[i] not in taken]
            local_left = [j for j in local_subset if int(local[j]) not in label_of]
            for i, j in match_detections(known_centroids[known_left], centroids[local_left], max_distance_m):
                label_of[int(local[local_left[j]])] = known[known_left[i]]
                taken.add(known[known_left[i]])
        next_label = max(known, default=0) + 1
        for k in local:
            if int(k) not in label_of:
                label_of[int(k)] = next_label
                next_label += 1
        table = np.zeros(int(local.max(initial=0)) + 1, np.int32)
        for k, v in label_of.items():
            table[k] = v
        fused.append(table[np.asarray(cloud.point_labels, np.int64)])
        for j, k in enumerate(local):
            label = label_of[int(k)]
            rock_points.setdefault(label, []).append(cloud.points_aux[cloud.point_labels == k])
            rock_strong[label] = rock_strong.get(label, False) or bool(strong[j])
    unconfirmed = [k for k, parts in rock_points.items() if len(parts) == 1 and not rock_strong[k]]
    if unconfirmed:
        fused = [np.where(np.isin(labels, unconfirmed), 0, labels).astype(np.int32) for labels in fused]
    return fused


@checked
def rocks_from_labels(
    points_aux: Float[np.ndarray, "N 3"],
    labels: Int[np.ndarray, " N"],
    T_base_aux: Float[np.ndarray, "4 4"],
    source: str = "img",
) -> tuple[RockCloud, ...]:
    """Fused aux points and their labels -> one base-frame rock per label (> 0), in label order."""
    rocks = []
    for k in np.unique(labels[labels > 0]):
        points_base = transform_points(T_base_aux, points_aux[labels == k]).astype(np.float64)
        centre, axes, half = fit_obb(points_base)
        rocks.append(RockCloud(source, int(k), points_base, float(8.0 * np.prod(half)), centre, axes, half))
    return tuple(rocks)


@dataclass(frozen=True, eq=False)
class BranchOutput:
    """Steps 1-5 on one frame: its masks, the labelled clouds of its depth, their fusion and the rocks."""

    masks: MaskSet
    clouds: tuple[LabelledCloud, ...]  # per camera with masks
    fused_labels: tuple[np.ndarray, ...]  # per camera, (N,) fused label of each point of its cloud
    rocks: tuple[RockCloud, ...]


@checked
def run_branch(
    frame: Frame,
    cameras: tuple[CameraResult, ...],
    T_base_aux: Float[np.ndarray, "4 4"],
    model: InstanceModel,
    params: PipelineParams,
    keep_points: Callable[[Float[np.ndarray, "N 3"]], Bool[np.ndarray, " N"]] | None = None,
) -> BranchOutput:
    """Steps 1-5 on `frame`, its stage-2 `cameras` giving the depth. `keep_points` filters the labelled clouds (see
    `labelled_cloud`)."""
    p = params.image_segmentation
    masks = infer_masks(frame, model, p)
    by_name = {c.name: c for c in masks.cameras}
    clouds = []
    for camera, result in zip(frame.cameras, cameras, strict=True):
        cm = by_name.get(camera.name)
        if cm is None or cm.instances.labels.shape != camera.rgb.shape[:2]:
            continue
        clouds.append(
            labelled_cloud(
                camera.name,
                cm.instances.labels,
                result.depth_self_filtered_m,  # bilateral-filtered, the robot's pixels NaN (see step 3)
                result.stride,
                result.K_grid,
                camera.T_aux_cam,
                p.mask_erosion_px,
                p.min_rock_points,
                keep_points,
            )
        )
    scores = [by_name[c.name].instances.scores for c in clouds]
    fused = fuse_detections(clouds, p.fusion_distance_m, scores, p.confirm_below)
    points = np.concatenate([c.points_aux for c in clouds]).reshape(-1, 3) if clouds else np.zeros((0, 3))
    labels = np.concatenate(fused) if fused else np.zeros(0, np.int32)
    return BranchOutput(masks, tuple(clouds), tuple(fused), rocks_from_labels(points, labels, T_base_aux))


# ---------------------------------------------------------------------------------------------------------------
# The plug-in source.


@dataclass(frozen=True, eq=False)
class ImageSegmentationDetails:
    """What the image branch did in one step (for inspection and the Rerun recording)."""

    masks: MaskSet | None  # the masks used (None: no inference has finished yet)
    mask_age_frames: int  # frames between the masks' frame and this one (0: computed on this frame)
    mask_age_s: float
    clouds: tuple[LabelledCloud, ...]  # per camera with masks
    fused_labels: tuple[np.ndarray, ...]  # per camera, (N,) fused label of each point of its cloud
    rock_ids: tuple[int, ...]  # the fused labels, one per rock


class ImageSegmenter:
    """The image branch as a segmentation source of the runner (`Pipeline(..., segmenters=[ImageSegmenter()])`):
    steps 1-5 on the frame it is given. `model`: an InstanceModel; default: loaded from
    `params.image_segmentation.model` (and reloaded when it changes)."""

    name = "img"

    def __init__(self, model: InstanceModel | None = None, num_threads: int | None = None):
        self._model = model
        self._loaded: tuple | None = None  # the loaded model's (model, runtime, onnxruntime providers, torch device)
        self._fixed_model = model is not None
        self._num_threads = num_threads

    def model(self, params: PipelineParams) -> InstanceModel:
        """The model `params` name, on their device."""
        device = params.compute.device
        model, runtime = params.image_segmentation.model, params.image_segmentation.runtime
        wanted = (model, runtime, onnx_providers(device), torch_device(device))
        if not self._fixed_model and (self._model is None or self._loaded != wanted):
            self._model = load_instance_model(model, self._num_threads, runtime, device)
            self._loaded = wanted
        assert self._model is not None
        return self._model

    @checked
    def segment(
        self,
        frame: Frame,
        cameras: tuple[CameraResult, ...],
        T_base_aux: Float[np.ndarray, "4 4"],
        params: PipelineParams,
        keep_rock_points: Callable[[Float[np.ndarray, "N 3"]], Bool[np.ndarray, " N"]] | None = None,
    ) -> SourceRocks:
        model = self.model(params)
        out = run_branch(frame, cameras, T_base_aux, model, params, keep_rock_points)
        rock_ids = tuple(r.rock_id for r in out.rocks)
        details = ImageSegmentationDetails(out.masks, 0, 0.0, out.clouds, out.fused_labels, rock_ids)
        return SourceRocks(out.rocks, details)

    def reused(self, rocks: SourceRocks, frame: Frame) -> SourceRocks:
        """Rocks segmented on an earlier frame, as used on `frame`: their masks' age counted from it."""
        details = rocks.details
        if not isinstance(details, ImageSegmentationDetails) or details.masks is None:
            return rocks
        age_frames, age_s = frame.index - details.masks.frame_index, frame.stamp - details.masks.stamp
        return replace(rocks, details=replace(details, mask_age_frames=age_frames, mask_age_s=age_s))
