"""Log the image branch (pipeline/image_segmentation.py) of a step to Rerun, beside sink.py's layout.

A mask set (the masks of one inference, and the clouds, fusion and rocks made from them) is logged once, at the first
step that uses it; the steps that reuse it while the model runs asynchronously log only its age, and the viewer,
which shows an entity's latest value at the selected time, shows the set those steps used. With `inference: sync`
every step has its own set.

Entity layout (one colour per fused rock label, the same in the masks, the grid labels and the clouds; grey, label
UNCONFIRMED_LABEL, for the detections the fusion dropped because no other camera confirmed them):
    world/aux/<cam>/image/img/roi           Boxes2D: the camera's region of interest, over its RGB
    world/aux/<cam>/image/img/masks         SegmentationImage: the masks in use, as fused rock labels
    world/aux/<cam>/grid/img/labels         SegmentationImage: the eroded labels on the depth's grid (fused labels)
    world/aux/<cam>/grid/img/masked_depth   DepthImage: the bilateral-filtered depth inside the masks
    world/aux/img_rocks/<cam>               Points3D: the camera's labelled cloud (aux frame), fused labels
    world/img_rocks                         Boxes3D: the fused rocks stage 4 gets (base frame), with their volumes
    img/<cam>/input                         EncodedImage (JPEG): the model input (ROI letterboxed to the input size)
    img/mask_age_frames, img/mask_age_s     Scalars: how old the masks in use are (every step)
    img/inference_ms                        Scalars: the inference that produced them, per image
    img/rocks                               Scalars: fused rocks this step (every step)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from pipeline.breaking_poses import RockCloud
from pipeline.frames import Result
from pipeline.image_segmentation import ImageSegmentationDetails
from workbench.sinks.rerun.images import (
    MAX_ROCK_LABELS,
    depth_image,
    jpeg_image,
    label_dtype,
    rock_annotations,
    rock_boxes,
    rock_ids_image,
)

MAX_POINTS_PER_CAMERA = 20_000
UNCONFIRMED_LABEL = MAX_ROCK_LABELS  # a fused label no rock reaches in practice (it would take 255 rocks)


def mask_set_key(details: ImageSegmentationDetails) -> tuple[int, float] | None:
    """Which mask set `details` holds: the frame index and stamp its inference ran on; None before the first one."""
    return None if details.masks is None else (details.masks.frame_index, details.masks.stamp)


def without_mask_set(details: ImageSegmentationDetails) -> ImageSegmentationDetails:
    """`details` less its mask set's arrays (masks, model inputs, labelled clouds): all that `ImageBranchLogger` reads
    of a step that reuses a set it has logged (its key and age)."""
    if details.masks is None:
        return details
    return replace(details, masks=replace(details.masks, cameras=()), clouds=(), fused_labels=())


def shown_labels(fused_labels: np.ndarray) -> np.ndarray:
    """(N,) fused labels -> the labels logged: those the fusion dropped (0: `image_segmentation.confirm_below`)
    as UNCONFIRMED_LABEL, so that the operator sees them."""
    return np.where(fused_labels > 0, fused_labels, UNCONFIRMED_LABEL).astype(np.int32)


def fused_label_table(point_labels: np.ndarray, fused_labels: np.ndarray) -> np.ndarray:
    """camera-local label -> logged fused label (`shown_labels`; 0 for instances without points, i.e. without a
    rock)."""
    table = np.zeros(int(point_labels.max(initial=0)) + 1, np.int32)
    table[point_labels] = shown_labels(fused_labels)
    return table


def fused_label_image(labels: np.ndarray, table: np.ndarray, roi: Sequence[int] | None = None) -> np.ndarray:
    """(H, W) camera-local labels, 0 outside `roi` (x0, y0, x1, y1, e.g. the model's letterbox; None: the whole
    image) -> the logged fused labels by `table` (`fused_label_table`), 0 for no rock and past the table's end: uint8
    while they fit (they do below 255 rocks), else uint16. Looked up inside the ROI only, where the labels are: over
    the whole image the lookup is most of what logging a mask set costs (docs/experiments/performance.md)."""
    x0, y0, x1, y1 = (0, 0, labels.shape[1], labels.shape[0]) if roi is None else roi
    inside = labels[y0:y1, x0:x1]
    dtype = label_dtype(table.max(initial=0))
    lut = np.zeros(max(int(inside.max(initial=0)) + 1, len(table)), dtype)
    lut[: len(table)] = np.minimum(table, np.iinfo(dtype).max)
    lut[0] = 0
    out = np.zeros(labels.shape, dtype)
    out[y0:y1, x0:x1] = lut.take(inside)
    return out


def _annotations() -> list[rr.AnnotationInfo]:
    infos = rock_annotations("img rock")
    infos[UNCONFIRMED_LABEL] = rr.AnnotationInfo(
        id=UNCONFIRMED_LABEL, label="unconfirmed: one camera, score below confirm_below", color=(150, 150, 150)
    )
    return infos


class ImageBranchLogger:
    """Logs `Result.segmentation_details["img"]` and `Result.rock_clouds["img"]`; holds which static contexts it
    has logged. Call `log(rec, result)` after the frame's time is set (RerunSink.log_frame does)."""

    def __init__(self, source: str = "img") -> None:
        self.source = source
        self._contexts: set[str] = set()
        self._series: set[str] = set()
        self._logged: tuple[int, float] | bool | None = False  # the mask set last logged (False: none yet)

    def _context(self, rec: rr.RecordingStream, path: str) -> None:
        if path not in self._contexts:
            rec.log(path, rr.AnnotationContext(_annotations()), static=True)
            self._contexts.add(path)

    def _scalar(self, rec: rr.RecordingStream, path: str, value: float) -> None:
        if path not in self._series:
            rec.log(path, rr.SeriesLines(names=path.split("/")[-1]), static=True)
            self._series.add(path)
        rec.log(path, rr.Scalars(float(value)))

    def _log_mask_set(
        self, rec: rr.RecordingStream, details: ImageSegmentationDetails, rocks: Sequence[RockCloud]
    ) -> None:
        """The entities of one mask set: ROIs, masks and model inputs (JPEG), the inference time, the labelled clouds
        and the fused rocks."""
        clouds = {c.name: (c, f) for c, f in zip(details.clouds, details.fused_labels, strict=True)}
        if details.masks is not None:
            per_image = details.masks.inference_s / max(len(details.masks.cameras), 1)
            self._scalar(rec, "img/inference_ms", per_image * 1e3)
            for cm in details.masks.cameras:
                base = f"world/aux/{cm.name}/image/img"
                x0, y0, x1, y1 = cm.box.roi
                rec.log(
                    f"{base}/roi",
                    rr.Boxes2D(
                        array=[[x0, y0, x1, y1]],
                        array_format=rr.Box2DFormat.XYXY,
                        labels=[f"ROI {cm.name}"],
                        colors=[(255, 220, 0)],
                    ),
                )
                labels = cm.instances.labels
                if cm.name in clouds:
                    cloud, fused = clouds[cm.name]
                    labels = fused_label_image(labels, fused_label_table(cloud.point_labels, fused), cm.box.roi)
                self._context(rec, f"{base}/masks")
                rec.log(f"{base}/masks", rock_ids_image(labels))
                model_input = jpeg_image(cm.model_input)
                if model_input is not None:
                    rec.log(f"img/{cm.name}/input", model_input)
                else:
                    message = f"camera {cm.name}: JPEG encoding of the model input failed"
                    rec.log("log", rr.TextLog(message, level=rr.TextLogLevel.WARN))
        for name, (cloud, fused) in clouds.items():
            table = fused_label_table(cloud.point_labels, fused)
            grid = f"world/aux/{name}/grid/img"
            self._context(rec, f"{grid}/labels")
            rec.log(f"{grid}/labels", rock_ids_image(fused_label_image(cloud.labels_grid, table)))
            rec.log(f"{grid}/masked_depth", depth_image(cloud.masked_depth_m))
            step = -(-len(cloud.points_aux) // MAX_POINTS_PER_CAMERA) or 1
            self._context(rec, f"world/aux/img_rocks/{name}")
            rec.log(
                f"world/aux/img_rocks/{name}",
                rr.Points3D(
                    cloud.points_aux[::step], class_ids=shown_labels(fused[::step]).astype(np.uint16), radii=0.005
                ),
            )
        self._context(rec, "world/img_rocks")
        rec.log(
            "world/img_rocks",
            rock_boxes(
                [r.rock_id for r in rocks],
                [r.centre_base for r in rocks],
                [r.rotation_base for r in rocks],
                [r.half_extents for r in rocks],
                [f"img rock {r.rock_id}: {r.volume_m3 * 1e3:.1f} L" for r in rocks],
            ),
        )

    def log(self, rec: rr.RecordingStream, result: Result) -> None:
        details = result.segmentation_details.get(self.source)
        if not isinstance(details, ImageSegmentationDetails):
            return
        if details.masks is not None:
            self._scalar(rec, "img/mask_age_frames", details.mask_age_frames)
            self._scalar(rec, "img/mask_age_s", details.mask_age_s)
        rocks = result.rock_clouds.get(self.source, ())
        # The masks, their clouds and rocks change only with an inference: the steps that reuse a mask set (a few
        # while the model runs asynchronously) log only its age, and the viewer shows the set logged last.
        mask_set = mask_set_key(details)
        if mask_set != self._logged:
            self._log_mask_set(rec, details, rocks)
            self._logged = mask_set
        self._scalar(rec, "img/rocks", len(rocks))


def camera_views(camera: str) -> list[rrb.View]:
    """Blueprint views of one camera's image branch: its RGB with the ROI and the masks, and the model input."""
    image = f"/world/aux/{camera}/image"
    return [
        rrb.Spatial2DView(origin=image, contents=["$origin/rgb", "$origin/img/**"], name=f"{camera} img masks"),
        rrb.Spatial2DView(origin=f"/img/{camera}", name=f"{camera} model input"),
    ]


def clouds_view(eye_controls: rrb.EyeControls3D | None = None) -> rrb.View:
    """The labelled clouds of every camera (fused labels) and the fused rocks, with the robot."""
    return rrb.Spatial3DView(
        origin="/world",
        contents=["+ /world/robot/**", "+ /world/aux/img_rocks/**", "+ /world/img_rocks"],
        name="img branch: labelled clouds, fused rocks",
        eye_controls=eye_controls,
    )


def series_view() -> rrb.View:
    """The age of the masks in use, the inference time and the rock count over time."""
    return rrb.TimeSeriesView(origin="/img", name="img branch")
