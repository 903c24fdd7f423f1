"""Parameters (frozen dataclasses, the paper's defaults) and the machine and rig descriptions the pipeline is given.

Parameters are changed by building a new object (`dataclasses.replace`), never by mutating one. They convert to and
from plain dicts (`to_dict`, `from_dict`) so that YAML or TOML files and GUIs can carry them; a bad entry raises
`ConfigError` naming its dotted path. Each parameter is declared once, as its dataclass field: the field's docstring
is the CLI's help (tyro), a `Literal` type lists its choices, and a `tunable` field's range is the GUI's slider.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Hashable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

import numpy as np
import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A parameter or description file entry is missing, unknown or of the wrong type; the message names it."""


@dataclass(frozen=True)
class Range:
    """Where the GUI's tuning slider of a parameter goes: from `low` to `high` in steps of `step`, shown as `label`."""

    low: float
    high: float
    step: float
    label: str


def tunable(default: Any, low: float, high: float, step: float, label: str) -> Any:
    """A parameter field the GUI's tuning tab shows as a slider (its `Range` in the field's metadata)."""
    return field(default=default, metadata={"range": Range(low, high, step, label)})


def field_range(owner: type, name: str) -> Range | None:
    """The slider range of field `name` of dataclass `owner`, None where it is not tunable."""
    return next((f.metadata.get("range") for f in dataclasses.fields(owner) if f.name == name), None)


def _section(params: object) -> str:
    """The dotted path of a parameters section in PipelineParams (e.g. "self_filter"), for error messages."""
    # An optional section (the workspace) is hinted `WorkspaceParams | None`: its class is one of the union's args.
    names = {
        t: name for name, tp in typing.get_type_hints(PipelineParams).items() for t in typing.get_args(tp) or (tp,)
    }
    return names.get(type(params), type(params).__name__)


def _check_choices(params: object) -> None:
    """ConfigError naming the field when a `Literal` field (or a tuple of them) holds something else."""
    for name, tp in typing.get_type_hints(type(params)).items():
        value, choices = getattr(params, name), None
        if typing.get_origin(tp) is Literal:
            choices, values = typing.get_args(tp), [value]
        elif typing.get_origin(tp) is tuple and typing.get_origin(typing.get_args(tp)[0]) is Literal:
            choices, values = typing.get_args(typing.get_args(tp)[0]), list(value)
        if choices is not None and any(v not in choices for v in values):
            expected = ", ".join(repr(c) for c in choices)
            raise ConfigError(f"{_section(params)}.{name}: expected {expected}; got {value!r}")


def _check_finite(params: object) -> None:
    """ConfigError naming the field when a float (or an entry of a tuple of them) is NaN or infinite: a file's
    numbers are checked as they are read, the CLI's and the code's are not."""
    for f in dataclasses.fields(params):  # type: ignore[arg-type]
        value = getattr(params, f.name)
        if any(isinstance(v, float) and not math.isfinite(v) for v in (value if isinstance(value, tuple) else [value])):
            raise ConfigError(f"{_section(params)}.{f.name}: expected a finite number, got {value!r}")


def _expect(params: object, name: str, ok: bool, expected: str) -> None:
    """ConfigError "section.name: expected ..., got value" unless `ok`: the one form of the range rules."""
    if not ok:
        raise ConfigError(f"{_section(params)}.{name}: expected {expected}, got {getattr(params, name)!r}")


def _at_least(params: object, low: int, *names: str, note: str = "") -> None:
    """Each field in `names` must be >= low; `note` says what the bound itself means (e.g. "0 disables it")."""
    for name in names:
        _expect(params, name, getattr(params, name) >= low, f">= {low}" + (f" ({note})" if note else ""))


def _positive(params: object, *names: str) -> None:
    """Each field in `names` must be > 0 (a size, radius or tolerance that 0 would make empty or undefined)."""
    for name in names:
        _expect(params, name, getattr(params, name) > 0, "> 0")


def _below(params: object, low: str, high: str) -> None:
    """Field `low` must be below field `high`: the two ends of a range, which would otherwise hold nothing."""
    lo, hi = getattr(params, low), getattr(params, high)
    if not lo < hi:
        section = _section(params)
        raise ConfigError(f"{section}.{low} ({lo}) must be below {section}.{high} ({hi})")


class _Section:
    """A parameters section: its choices and finite numbers are checked when it is made, then its own rules
    (`_check`), so that a bad value is refused where it is given rather than failing or emptying every frame."""

    def __post_init__(self) -> None:
        _check_choices(self)
        _check_finite(self)
        self._check()

    def _check(self) -> None:
        """Ranges and relations between fields; ConfigError naming the field."""


@dataclass(frozen=True)
class AcquisitionParams(_Section):
    stride: int = 2
    """Pixel stride used when depth maps become point clouds (paper appendix "Sensor data acquisition")."""
    min_depth_m: float = 0.3
    """Depths below this are treated as invalid (the ZED X minimum range)."""
    max_depth_m: float = 8.0
    """Depths above this are treated as invalid."""
    flying_pixel_threshold_m: float = 0.10
    """A pixel farther than this from both the nearest and the farthest depth of its 3x3 neighbourhood lies between
    two surfaces (a stereo "flying pixel" at a depth edge) and is dropped; 0 disables. 0.10 m is ~4 sigma of the
    stereo noise at 3 m and far above the depth change between neighbours on surfaces seen obliquely (~2 cm)."""

    def _check(self) -> None:
        _at_least(self, 1, "stride")
        _at_least(self, 0, "min_depth_m")
        _below(self, "min_depth_m", "max_depth_m")
        _at_least(self, 0, "flying_pixel_threshold_m", note="0 disables it")


@dataclass(frozen=True)
class BilateralParams(_Section):
    kernel_size: int = 7
    """Kernel side [px] (paper appendix "Bilateral filter"): the k x k square ("jax") or the disc of radius k // 2
    inside it ("opencv")."""
    sigma_space_px: float = 5.0
    """Spatial standard deviation [px]."""
    sigma_range_mm: float = 20.0
    """Range standard deviation [mm] (paper: 20; depth maps in ZED units, millimetres)."""
    implementation: Literal["opencv", "jax"] = "opencv"
    """"opencv": OpenCV's `cv2.bilateralFilter` at full resolution, then the stride grid taken; its window is the disc
    of radius kernel_size // 2 inside the square (29 of the 49 taps for 7, like the paper's Open3D filter), made
    NaN- and range-aware by a sentinel depth. "jax": the square-window JAX filter (the paper's other filter) evaluated
    at the stride grid only. Both use the same sigmas; pipeline/bilateral.py says how they agree."""

    def _check(self) -> None:
        # An even side has no centre pixel: neither window is defined for it.
        _expect(self, "kernel_size", self.kernel_size >= 1 and self.kernel_size % 2 == 1, "an odd size >= 1")
        _positive(self, "sigma_space_px", "sigma_range_mm")


@dataclass(frozen=True)
class SelfFilterParams(_Section):
    primitive: Literal["boxes", "spheres"] = "boxes"
    """Slice primitive projected into the depth maps: "boxes" (oriented bounding boxes) or "spheres"."""
    n_slices: int = 6
    """Slices per link mesh along its bounding box's major axis."""
    link_padding_m: float = tunable(0.05, 0.0, 0.3, 0.005, "self-filter link padding [m]")
    """Added to every slice box's half-extents or sphere's radius (covers hoses and calibration error)."""
    cylinder_padding_m: float = tunable(0.05, 0.0, 0.3, 0.005, "self-filter cylinder padding [m]")
    """Added to every hydraulic cylinder's radius."""
    near_clip_m: float = 0.05
    """Robot geometry closer to a camera than this is clipped at this depth before projection."""
    sdf_threshold_m: float = 0.03
    """3D self-filter: points whose signed distance to the robot is at or below this are removed."""
    mode: Literal["both", "depth", "3d"] = "both"
    """'both': mask the robot in the depth maps and run the 3D SDF self-filter s in both filter stacks (the paper's
    pipeline); 'depth': the depth maps only; '3d': the 3D filter only (for cameras placed so that nothing of interest
    between a camera and the robot may be dropped)."""

    def _check(self) -> None:
        _at_least(self, 1, "n_slices")
        _at_least(self, 0, "link_padding_m", "cylinder_padding_m")
        _positive(self, "near_clip_m")  # projection divides by the depth: the clip plane must lie in front


@dataclass(frozen=True)
class BackgroundParams(_Section):
    k: int = 1
    """Frame interval of the frame-to-frame difference F(t) = |I(t) - I(t-k)| > d_th. 1 (100 ms at 10 Hz): a change
    is seen, and its end detected, one frame after it happens; a drift slower than d_th per frame is then followed by
    B frame by frame rather than flagged, which is what a quasi-static model should do with it."""
    d_th_m: float = tunable(0.10, 0.005, 1.0, 0.005, "background d_th [m]")
    """Depth change [m] above which a pixel counts as changed. Stereo noise at the working range (~3 m) is
    sigma_z = z^2 * 0.15 px / (f b) ~ 2.4 cm, so the difference of two frames has sigma ~ 3.4 cm; 0.10 m is ~3 sigma,
    where ~0.3 % of static pixels flicker, and still below the smallest rock (0.15 m) moving or breaking."""
    lambda_frames: int = tunable(10, 1, 100, 1, "background lambda [frames]")
    """Frames a changed pixel must stay unchanged (D(t) counting down to 0) before it can update the background:
    10 frames = 1 s at 10 Hz, long enough for the hammer to pass and for a struck or dumped rock to come to rest."""
    v_th: float = tunable(0.05, 0.0, 1.0, 0.01, "background v_th")
    """If fewer than this share of the pixels valid in both frames changed, the frame is globally static and every
    unmasked valid pixel updates the background. 5 % sits above stereo noise at d_th (~0.3 %) plus a struck rock (a
    0.3 m rock at 3 m is ~46 px across, ~0.3 % of 960x600) and the flicker at the hammer's edges, and well below a
    dump of rocks or a bumped camera (tens of %)."""

    def _check(self) -> None:
        if not (self.k >= 1 and self.lambda_frames >= 1):  # both counted in frames, as BackgroundModel requires
            raise ConfigError(
                f"background.k and background.lambda_frames: expected >= 1, got {self.k} and {self.lambda_frames}"
            )
        _positive(self, "d_th_m")
        _expect(self, "v_th", 0 <= self.v_th <= 1, "a share in [0, 1] (0: no frame is globally static)")


@dataclass(frozen=True)
class WorkspaceParams(_Section):
    """The cylindrical sector about the swing axis that the hammer can work in (paper, "Workspace filter"), in the
    swing joint's frame (z its axis). A rig gives it or the workbench derives it from the rig (pipeline/rig.py)."""

    r_min_m: float
    """Smallest radial distance from the swing axis kept (inside it: the machine's own body)."""
    r_max_m: float
    """Largest radial distance kept (the chisel's reach)."""
    theta_min_rad: float
    """Smallest swing-frame azimuth atan2(y, x) kept."""
    theta_max_rad: float
    """Largest azimuth kept."""
    floor_offset_m: float
    """Floor plane: points p with floor_normal . p = floor_offset_m."""
    roof_offset_m: float
    """Roof plane: points p with roof_normal . p = roof_offset_m; points must lie below it."""
    floor_normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """Floor plane normal in the swing-axis frame (pointing into the workspace)."""
    z_min_m: float = 0.05
    """Points must be more than this above the floor plane (the floor itself is removed)."""
    roof_normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """Roof plane normal in the swing-axis frame (pointing out of the workspace, up)."""

    def _check(self) -> None:
        if not 0 <= self.r_min_m < self.r_max_m:
            raise ConfigError(f"workspace: expected 0 <= r_min_m < r_max_m, got {self.r_min_m} and {self.r_max_m}")
        if not self.theta_min_rad < self.theta_max_rad:
            raise ConfigError(
                f"workspace: expected theta_min_rad < theta_max_rad, got {self.theta_min_rad} and {self.theta_max_rad}"
            )
        # The plane tests compare n . p with offsets in metres, which holds for unit normals only.
        for name in ("floor_normal", "roof_normal"):
            _expect(self, name, abs(math.hypot(*getattr(self, name)) - 1) <= 1e-3, "a unit vector")
        if self.floor_normal == self.roof_normal:  # parallel planes: the slab between them must not be empty
            floor = self.floor_offset_m + self.z_min_m
            if not floor < self.roof_offset_m:
                raise ConfigError(
                    f"workspace.floor_offset_m + workspace.z_min_m ({floor}) must be below "
                    f"workspace.roof_offset_m ({self.roof_offset_m})"
                )


@dataclass(frozen=True)
class GrizzlyFilterParams(_Section):
    method: Literal["spheres", "boxes"] = "spheres"
    """"spheres": remove points within sphere_radius_m of the grizzly model's points (KD-tree; the paper's
    experiments); "boxes": remove points inside the k-means boxes approximating the model."""
    sphere_radius_m: float = 0.02
    """Radius r of the sphere around each model point: points with min_p ||p - p_grizzly|| - r <= 0 are removed."""
    n_boxes: int = 64
    """k of the k-means box approximation (used by the "boxes" method)."""
    voxel_m: float = 0.01
    """Voxel size used when the model is built from the fused snapshots."""

    def _check(self) -> None:
        _positive(self, "sphere_radius_m", "voxel_m")
        _at_least(self, 1, "n_boxes")


@dataclass(frozen=True)
class RockSegmentationParams(_Section):
    voxel_m: float = 0.012
    """Voxel size of the downsampling before DBSCAN (the paper gives none): finer voxels and a smaller eps let DBSCAN
    separate more of the rocks that touch. Chosen with eps_m and min_points on tuning seeds 0-2 of rocks-1/3/7, kept
    after the crease split on seeds 0-35 (docs/experiments/rock-segmentation.md)."""
    eps_m: float = tunable(0.025, 0.005, 0.2, 0.001, "rocks DBSCAN eps [m]")
    """DBSCAN neighbourhood radius: rocks closer than ~eps join one cluster, so it must stay small, yet above the
    voxel diagonal (2.1 cm at 1.2 cm voxels) so that one rock's surface stays connected."""
    min_points: int = tunable(6, 1, 50, 1, "rocks DBSCAN min points")
    """DBSCAN: points within eps, the voxel itself included, that make a voxel a core point: thin contact bridges
    between touching rocks fall below it and stop joining them."""
    split_crease_m: float = tunable(0.01, 0.0, 0.04, 0.001, "crease depth [m]")
    """Crease split of the DBSCAN clusters (z up): a height-map cell is on a crease between two rocks where a chord
    of half-length split_scale_m, centred on it, passes more than this above it. Where two flanks of slopes a and b
    meet, the chord passes split_scale_m (tan a + tan b) / 2 above the crease, 1 cm for two 12 deg flanks; on one
    convex rock it passes below, and over the smooth dents of an irregular rock (a few % of its radius deep, spread
    over much of it) only a few mm above. 0 disables the split (the paper's plain DBSCAN)."""
    split_scale_m: float = 0.045
    """Crease split: half-length of the chords, rounded to whole cells (3 of 1.5 cm; 2 on the diagonals): long enough
    to average the noise of a few cells, short against the smallest rock (0.15 m), so that a chord across a crease
    does not span the whole of a rock and its neighbour's far side."""
    split_cell_m: float = 0.015
    """Crease split: side of the height-map cells (voxel_m if that is larger). Each cell holds the height of its
    highest voxel; at about the point spacing of stride 2 at 2.5-3 m (~1.2 cm) a rock's top has few empty cells,
    which would cut its regions apart."""
    split_smoothing_m: float = 0.01
    """Crease split: standard deviation of the Gaussian that smooths the height map over its occupied cells (0:
    none), about the stereo depth noise at 3 m, so that the chords see the surface rather than its noise."""
    split_min_part_m2: float = 0.0034
    """Crease split: a region of non-crease cells smaller than this from above (15 cells of 1.5 cm, a 6 cm square)
    is no rock of its own but the end of a crease, a ridge between dents or noise: its voxels join the nearest
    part."""
    min_cluster_points: int = 70
    """Clusters (after the split) with fewer voxels are noise, not rocks: ~0.01 m2 at 1.2 cm voxels, a third of what
    the cameras see of the smallest (0.15 m) rock, between the sizes of the grate leftovers the grizzly filter misses
    and of the rocks that are not mostly hidden on tuning seeds 0-115 (docs/experiments/rock-segmentation.md)."""
    min_top_m: float = 0.065
    """Clusters whose highest voxel is lower than this in the cloud's frame are noise. The rocks cloud is in the aux
    frame, which the paper sets at the grate's top centre (z up). The grate leftovers lie on its bars and frame and
    reach a few cm above its top; rocks rise at least their smallest extent above it unless they sink into an
    opening. Set between the two on tuning seeds 0-115 (docs/experiments/rock-segmentation.md). For a cloud in
    another frame, shift it or set it very low (-1e9 disables it)."""
    min_extent_m: float = 0.08
    """Clusters whose bounding box's largest side is below this are noise (rocks on the grate exceed its openings)."""
    max_extent_m: float = 1.5
    """Clusters whose bounding box's largest side exceeds this are not a rock (e.g. an unfiltered part of the arm).
    DBSCAN merges touching rocks into one cluster and the crease split misses some contacts, so a pile of them may
    span more than 1 m: the bound is the grate's side, as a cluster longer than the grate is not rock material lying
    on it."""

    def _check(self) -> None:
        _positive(self, "voxel_m", "eps_m", "split_scale_m")
        _at_least(self, 1, "min_points")
        _at_least(self, 0, "split_crease_m", note="0 disables the split")
        _at_least(self, 0, "split_cell_m", note="0: voxel_m")
        _at_least(self, 0, "split_smoothing_m", note="0: no smoothing")
        _at_least(self, 0, "split_min_part_m2", "min_cluster_points", "min_extent_m")
        _below(self, "min_extent_m", "max_extent_m")


@dataclass(frozen=True)
class ImageSegmentationParams(_Section):
    """The image branch (paper, "Image rocks segmentation", "Masked point cloud generation and fusion")."""

    input_size: int | None = None
    """Square model input side [px]; ROIs are resized with the aspect ratio kept and padded. None: the model's own,
    i.e. the size RockNet weights record (the size they were trained at; the shipped ones: 480), else the paper's 480.
    A model with a fixed input shape (an ONNX export) uses its own whatever this says. Larger inputs were tried
    and not kept (docs/experiments/image-segmentation.md)."""
    confidence_threshold: float | None = None
    """Detections below this score are dropped. None: the model's own. An RTMDet export's is the paper's 0.75
    (table "RTMDet parameters"); a RockNet's is chosen on its validation split when it is trained and kept with its
    weights (a centre heatmap's peak is not RTMDet's score: at 0.75 the shipped weights miss rocks)."""
    rois: tuple[tuple[str, int, int, int, int], ...] = ()
    """Per camera, its region of interest around the grate: (camera name, x0, y0, x1, y1) [px of the full image, end
    exclusive], fixed and calibrated offline; a camera without one here uses the rig's, else its whole image; a ROI
    is clipped to the image."""
    model: str = ""
    """The segmentation model: "" = the shipped RockNet weights (pipeline/assets/rock_segmenter.pt); a path to other
    RockNet weights (.pt, from `workbench train-segmenter`) or to an ONNX export of an RTMDet-Ins model (.onnx,
    mmdeploy's output layout: dets, labels, masks), run with onnxruntime."""
    runtime: Literal["onnxruntime", "onnxruntime-int8", "torch"] = "onnxruntime-int8"
    """What runs a RockNet's network: its int8 graph beside the weights under onnxruntime (`workbench
    quantise-segmenter` or `train-segmenter` makes it; the fastest on a CPU), its float ONNX export under
    onnxruntime, or torch (as trained)."""
    mask_threshold: float = 0.5
    """A pixel belongs to an instance when its mask probability reaches this."""
    min_mask_area_px: int = 60
    """Instances with fewer pixels in the full image are dropped (a 0.15 m rock at 3 m covers ~500 px; slivers of
    rocks hidden behind others and specks are smaller)."""
    mask_erosion_px: int = 1
    """Each mask is eroded by this many full-image pixels before it selects depth, so that its boundary pixels, whose
    depth may belong to the grate behind the rock (flying pixels, mask edge error), stay out of the rock's cloud."""
    fusion_distance_m: float = 0.15
    """Left/right fusion: a right detection takes the label of the left one assigned to it (greedy by centroid
    distance, no repeats) when their clouds' centroids are closer than this; else it keeps its own label. Each camera
    sees its own side of a rock, so the centroids of one rock's two views differ by up to ~a third of its size; the
    greedy assignment pairs them before any pair of neighbouring rocks. Chosen on selection seeds 920-949 from the
    distances between views of one rock and of neighbours (docs/experiments/image-segmentation.md)."""
    confirm_below: float = tunable(0.0, 0.0, 1.0, 0.01, "image rocks confirmed below [score]")
    """Left/right fusion: a detection scoring below this is a rock only when another camera's detection is fused
    with it (a strong one is matched first; `fuse_detections`). 0: every detection is a rock (the paper's fusion).
    For a model whose least certain detections are mostly a fragment of a rock it split or a speck on the grate,
    seen by one camera; the shipped weights need none (chosen on selection seeds 920-979:
    docs/experiments/image-segmentation.md)."""
    min_rock_points: int = 10
    """A detection whose masked depth leaves fewer valid points (on the stride grid) gives no rock cloud."""
    inference: Literal["async", "sync"] = "async"
    """How the live loop runs the branch (workbench/live/segmenters.py): "async" on a worker thread beside the
    pipeline (the model, then the masked clouds of the same frame, their fusion and the rocks' stage-4 poses), each
    step using the latest finished rocks and poses (their age is recorded), as the paper reuses its masks; only the
    first step waits. "sync": every step runs the branch on its own frame. Evaluation always runs it on each frame."""
    min_interval_s: float = tunable(0.5, 0.0, 2.0, 0.05, "image masks min interval [s]")
    """"async": a frame goes to the worker only when its stamp is at least this much after the last frame it took
    (0: whenever the worker is free), so that the branch leaves the pipeline the CPU it needs; its masks are then up
    to this much older, which the paper's quasi-static grate allows (chosen with the live loop and the bench on a
    recorded sweep-7: docs/experiments/image-segmentation.md)."""
    max_age_s: float = tunable(2.0, 0.2, 10.0, 0.1, "image rocks max age [s]")
    """"async": rocks from a frame stamped more than this before the step's are not used; stage 4 then has the other
    sources' rocks only, and the step says so when it starts and when it ends. The pile may have changed since (a
    strike, a rock through the grate), and a worker starved of CPU or stuck would otherwise hand over its last rocks
    for ever. About twice the oldest measured on 2 cores, 1 s (docs/experiments/image-segmentation.md)."""
    worker_nice: int = 10
    """Niceness (0-19) of the "async" branch's worker thread and the threads it starts, set when the worker starts
    (Linux; elsewhere it runs at the pipeline's priority). The branch then takes the CPU the pipeline leaves: its
    masks and rocks get older, the poses output faster where the CPU is short (docs/experiments/image-segmentation.md
    has the live loop's rates at 0, 10 and 19)."""

    def _check(self) -> None:
        if not self.min_interval_s >= 0:
            raise ConfigError(f"image_segmentation.min_interval_s: expected >= 0 s, got {self.min_interval_s}")
        if not self.max_age_s > 0:
            raise ConfigError(f"image_segmentation.max_age_s: expected > 0 s, got {self.max_age_s}")
        if not 0 <= self.worker_nice <= 19:
            raise ConfigError(f"image_segmentation.worker_nice: expected 0 to 19, got {self.worker_nice}")
        if not 0 <= self.confirm_below <= 1:
            raise ConfigError(f"image_segmentation.confirm_below: expected a score in [0, 1], got {self.confirm_below}")
        if self.input_size is not None and not (self.input_size >= 32 and self.input_size % 32 == 0):
            raise ConfigError(f"image_segmentation.input_size: a multiple of 32 or null, got {self.input_size}")
        names = [r[0] for r in self.rois]
        if len(set(names)) != len(names):
            raise ConfigError(f"image_segmentation.rois: one ROI per camera, got {names}")
        for name, x0, y0, x1, y1 in self.rois:
            if not (x0 < x1 and y0 < y1):
                raise ConfigError(
                    f"image_segmentation.rois ({name}): expected x0 < x1 and y0 < y1, got {x0, y0, x1, y1}"
                )
        if self.confidence_threshold is not None:
            _expect(self, "confidence_threshold", 0 <= self.confidence_threshold <= 1, "a score in [0, 1] or null")
        _expect(self, "mask_threshold", 0 < self.mask_threshold <= 1, "a probability in (0, 1]")
        _at_least(self, 0, "min_mask_area_px", "mask_erosion_px")
        _at_least(self, 0, "fusion_distance_m", note="0 fuses no detections")
        _at_least(self, 1, "min_rock_points")

    def roi(self, camera: str) -> tuple[int, int, int, int] | None:
        """(x0, y0, x1, y1) of `camera`'s ROI, None if it has none."""
        return next((tuple(r[1:]) for r in self.rois if r[0] == camera), None)  # type: ignore[return-value]


@dataclass(frozen=True)
class PoseGenerationParams(_Section):
    generator: Literal["surface", "centroid"] = "surface"
    """"surface": the paper's surface-normal generator; "centroid": the Centroid baseline (Lampinen et al.)."""
    sources: tuple[Literal["pcl", "img"], ...] = ("pcl", "img")
    """Segmentation sources whose rocks yield poses (those the runner has; "img" joins with the image branch)."""
    normal_radius_m: float = 0.03
    """Radius of the neighbourhood a surface normal is fitted to (the paper gives none): ~2.5 rock-cloud point
    spacings at stride 2, small against the 0.15 m smallest rock, so faces stay apart."""
    normal_max_neighbours: int = 30
    """At most this many nearest points within the radius enter a normal's fit."""
    cluster_eps: float = tunable(0.03, 0.005, 0.2, 0.001, "normals DBSCAN eps [m]")
    """DBSCAN radius over (point, normal) pairs in the joint metric sqrt(|dp|^2 + (normal_weight_m |dn|)^2) [m]."""
    normal_weight_m: float = 0.2
    """Metres one unit of normal difference counts as: at 0.2 m, normals 8.6 deg apart (|dn| = 0.15) are as far as
    points 3 cm apart, so DBSCAN chains points across a face but not over a crease; a smaller weight merges each
    rock's top into one cluster, a larger one breaks faces into clusters below P_min. Chosen with cluster_eps and
    cluster_min_points on tuning seeds 0-2 of rocks-1/3/7 for the paper's poses per rock (its pcl rows)."""
    cluster_min_points: int = tunable(8, 1, 50, 1, "normals DBSCAN min points")
    """DBSCAN core-point count (itself included) over (point, normal) pairs."""
    min_cluster_points: int = tunable(10, 0, 200, 1, "P_min [points]")
    """P_min: a normal cluster needs more points than this to yield a proto pose."""
    theta_soft_rad: float = tunable(0.5618, 0.01, 1.5, 0.01, "theta_soft [rad]")
    """Soft deviation angle: proto poses whose mean normal is further than this from the base z axis are dropped."""
    theta_hard_rad: float = tunable(0.3618, 0.01, 1.5, 0.01, "theta_hard [rad]")
    """Hard deviation angle: poses whose projected normal is further than this from the base z axis are dropped."""
    centroid_region_fraction: float = 0.5
    """Centroid baseline: the search rectangle about the centroid spans this fraction of the rock's box extents."""

    def _check(self) -> None:
        _positive(self, "normal_radius_m", "cluster_eps")
        # Open3D gives a point with fewer than three neighbours its default normal (0, 0, 1), not a fitted one.
        _at_least(self, 3, "normal_max_neighbours", note="a plane's fit needs three points")
        _at_least(self, 0, "normal_weight_m", note="0: the points' positions only")
        _at_least(self, 1, "cluster_min_points")
        _at_least(self, 0, "min_cluster_points")
        fraction = self.centroid_region_fraction
        _expect(self, "centroid_region_fraction", 0 < fraction <= 1, "a fraction in (0, 1]")
        if not 0 < self.theta_hard_rad <= self.theta_soft_rad < math.pi / 2:
            raise ConfigError(
                "pose_generation: expected 0 < theta_hard_rad <= theta_soft_rad < pi/2, "
                f"got {self.theta_hard_rad} and {self.theta_soft_rad}"
            )


@dataclass(frozen=True)
class ReachabilityParams(_Section):
    position_tolerance_m: float = 0.005
    """A pose is reachable when the IK puts the chisel tip within this distance of it ..."""
    axis_tolerance_rad: float = 0.02
    """... with the chisel axis within this angle of the pose's strike axis, all joints within their limits."""
    approach_length_m: float = tunable(0.25, 0.0, 0.6, 0.01, "approach column length [m]")
    """A pose is struck along its axis: the column this long back from the contact along the strike axis must hold no
    point of the robot-free rocks cloud, or the chisel meets another rock (or the same rock's bulge) first; 0: no
    check."""
    approach_radius_m: float = tunable(0.04, 0.0, 0.2, 0.005, "approach column radius [m]")
    """The column's radius: the chisel's shank and the reaching error's spread across the axis [m]."""
    approach_contact_m: float = 0.05
    """Points nearer the contact than this along the axis are the face struck and its stereo noise (which reaches 3-4
    cm off the true surface in the lab's clouds), not an obstacle [m]."""
    approach_min_points: int = 10
    """A column holding at least this many points is obstructed (fewer are stray points)."""

    def _check(self) -> None:
        # The IK weighs the axis error by position_tolerance_m / axis_tolerance_rad; at 0 no pose is within either.
        _positive(self, "position_tolerance_m", "axis_tolerance_rad")
        _at_least(self, 0, "approach_length_m", "approach_radius_m", "approach_contact_m")
        _at_least(self, 1, "approach_min_points")


@dataclass(frozen=True)
class PrioritisationParams(_Section):
    lambda_distance: float = tunable(1.0, 0.0, 10.0, 0.1, "lambda_1 distance")
    """lambda_1: weight of the (inverse) distance to the end-effector."""
    lambda_temporal: float = tunable(2.0, 0.0, 10.0, 0.1, "lambda_2 temporal")
    """lambda_2: weight of temporal consistency."""
    lambda_volume: float = tunable(3.0, 0.0, 10.0, 0.1, "lambda_3 volume")
    """lambda_3: weight of rock volume."""
    lambda_last_visited: float = tunable(5.0, 0.0, 10.0, 0.1, "lambda_4 last visited")
    """lambda_4: weight of the distance to the last visited pose."""
    lambda_support: float = tunable(0.0, 0.0, 10.0, 0.1, "lambda_5 support")
    """lambda_5 (not in the paper): weight of the rock's support under the strike (pipeline/support.py); 0 keeps
    the paper's ranking, and leaves the support uncomputed (0 for every pose)."""
    support_line_radius_m: float = 0.02
    """A bar or another rock within this distance of a strike line is what the line ends on [m]."""
    support_contact_m: float = 0.02
    """A rock's points this close to another rock's, below its centre, are where it leans on that rock [m]."""
    support_clip_m: float = 0.1
    """Support margins are clipped to +-this, and a rock with no support seen gets -this [m]."""
    t_max: int = tunable(15, 1, 100, 1, "t_max [frames]")
    """Upper bound of the temporal-consistency counter [frames]."""
    distance_epsilon_m: float = 1e-3
    """The paper's small constant added to the distance to the end-effector before it is inverted."""
    redundancy_distance_m: float = tunable(0.05, 0.0, 0.5, 0.005, "redundancy distance [m]")
    """Merged poses closer than this to a pose ranked before them (larger normal cluster first) are redundant."""
    track_distance_m: float = 0.05
    """A pose is the same as last frame's nearest tracked pose when within this distance (temporal consistency)."""

    def _check(self) -> None:
        lambdas = ("lambda_distance", "lambda_temporal", "lambda_volume", "lambda_last_visited", "lambda_support")
        _at_least(self, 0, *lambdas, note="0 disables it")
        _at_least(self, 1, "t_max")
        _positive(self, "distance_epsilon_m")  # the distance to the end-effector is inverted: 0 may divide by 0
        _at_least(self, 0, "redundancy_distance_m", "track_distance_m")
        _positive(self, "support_line_radius_m", "support_contact_m", "support_clip_m")


@dataclass(frozen=True)
class PlausibilityParams(_Section):
    """The guards at the pipeline's entry (pipeline/plausibility.py): what well-formed input may not be."""

    enabled: bool = True
    """Check each frame before it reaches any state; off: every frame is used as it comes."""
    joint_limit_margin_rad: float = 0.1
    """A joint (q + dq) this far beyond its URDF limits is a glitching reading and the frame is refused; the margin
    allows for the zero offsets' calibration error and encoder noise."""
    joint_speed_factor: float = 1.5
    """A joint that moved faster than this times its URDF velocity limit since the last frame used is a glitching
    reading and the frame is refused."""
    principal_point_tolerance: float = 0.25
    """A camera whose principal point lies farther than this share of the image's size from its centre has a K for
    another image size and is left out of the frame."""
    min_valid_depth_share: float = 0.01
    """A camera with less than this share of its depth in the acquisition range is left out (a stopped camera, or
    depth in another unit)."""
    depth_scale_tolerance: float = 0.25
    """A camera whose depth is, in the median, more than this factor off its last depth used is left out (a wrong
    scale); frame to frame a scene changes far less."""

    robot_model_miss_share: float = 0.02
    """A camera in which more than this share of the robot model's pixels (its meshes at q, as the camera's
    extrinsics put them) see beyond the model's surface is left out, and a frame all of whose cameras do is refused:
    the robot is not where its joints and that camera say (a stuck encoder, a bumped camera). The simulator's clean
    runs stay under 1 % (both rigs, sweeps and strike cycles). 1: not checked."""
    robot_model_clear_frames: int = 3
    """A camera left out by the robot model's check returns once its view fits the model this many frames in a
    row."""
    robot_model_margin_at_1m_m: float = 0.02
    """A robot-model pixel whose depth lies beyond the model's surface by more than this times the depth squared
    [m per m^2] sees through where the model puts the arm. Stereo depth error grows with the square of the depth
    (z^2 sigma_d / (f b)), and comes in correlated patches: 2 cm at 1 m is ~6 cm at the lab's 1.7 m, ~35 cm at the
    pedestal's 4.2 m."""

    def _check(self) -> None:
        _at_least(self, 0, "joint_limit_margin_rad", "principal_point_tolerance", "depth_scale_tolerance")
        _positive(self, "joint_speed_factor", "robot_model_margin_at_1m_m")
        _at_least(self, 0, "robot_model_clear_frames")
        for name in ("min_valid_depth_share", "robot_model_miss_share"):
            _expect(self, name, 0 <= getattr(self, name) <= 1, "a share in [0, 1]")


@dataclass(frozen=True)
class RepositionParams(_Section):
    """Reposition suggestions (pipeline/reposition.py, beyond the paper): a push for a rock that offers no strike."""

    enabled: bool = True
    """Suggest pushes (each frame with a rock that needs one costs an IK solve of its candidate pushes)."""
    rule: Literal["topple", "centre"] = "topple"
    """"topple": high on the rock's side, across its shortest horizontal extent, to lay it on a broad face;
    "centre": the plain baseline, at half its height toward the grate's centre. Topple is the default: in the
    reposition trial it gave a pose as often or more, moved the other rocks far less and was in reach more often."""
    contact_depth_share: float = tunable(0.25, 0.05, 0.5, 0.05, "push contact below top [share of height]")
    """The topple push meets the rock this share of its height below its top: higher turns it more, but the point
    slips over the top if too high."""
    stroke_share: float = tunable(1.0, 0.2, 2.0, 0.1, "push stroke [share of width]")
    """The stroke beyond the contact, as a share of the rock's width along the push (clipped to the two bounds)."""
    min_stroke_m: float = 0.05
    """The shortest stroke [m]."""
    max_stroke_m: float = 0.3
    """The longest stroke [m]."""
    standoff_m: float = 0.05
    """The chisel's point is lowered this far back from the contact before it moves [m]."""
    band_m: float = 0.02
    """The rock's points within this height of the contact (and this far from the push's line) find its back [m]."""
    min_height_m: float = 0.06
    """A rock lower than this above the grate has nothing to turn over and gets no push [m]."""
    persist_frames: int = tunable(5, 1, 30, 1, "push after [frames]")
    """A rock gets a push once it has needed one this many frames in a row (its centre within the prioritisation's
    track_distance_m from frame to frame): one frame's poses come and go with the stereo noise."""

    def _check(self) -> None:
        _expect(self, "contact_depth_share", 0 < self.contact_depth_share < 1, "a share in (0, 1)")
        _positive(self, "stroke_share", "min_stroke_m", "band_m")
        _below(self, "min_stroke_m", "max_stroke_m")
        _at_least(self, 0, "standoff_m", "min_height_m")
        _at_least(self, 1, "persist_frames")


Device = Literal["auto", "cpu", "cuda"]  # where torch, JAX and onnxruntime compute (pipeline/devices.py)


@dataclass(frozen=True)
class ComputeParams(_Section):
    """Where the pipeline computes (pipeline/devices.py)."""

    device: Device = "auto"
    """The JAX kernels, the image branch's torch network and its onnxruntime sessions on "cpu"; on "cuda" (an error
    names each library without CUDA here: JAX's CUDA plugin, torch's CUDA build, onnxruntime's GPU build); "auto":
    CUDA in each library that has it here, the CPU in the others."""


@dataclass(frozen=True)
class PipelineParams:
    acquisition: AcquisitionParams = field(default_factory=AcquisitionParams)
    bilateral: BilateralParams = field(default_factory=BilateralParams)
    self_filter: SelfFilterParams = field(default_factory=SelfFilterParams)
    background: BackgroundParams = field(default_factory=BackgroundParams)
    workspace: WorkspaceParams | None = None
    """The workspace filter's sector; None: the rig's (given in it or derived from it)."""
    grizzly: GrizzlyFilterParams = field(default_factory=GrizzlyFilterParams)
    rock_segmentation: RockSegmentationParams = field(default_factory=RockSegmentationParams)
    image_segmentation: ImageSegmentationParams = field(default_factory=ImageSegmentationParams)
    pose_generation: PoseGenerationParams = field(default_factory=PoseGenerationParams)
    reachability: ReachabilityParams = field(default_factory=ReachabilityParams)
    prioritisation: PrioritisationParams = field(default_factory=PrioritisationParams)
    reposition: RepositionParams = field(default_factory=RepositionParams)
    plausibility: PlausibilityParams = field(default_factory=PlausibilityParams)
    compute: ComputeParams = field(default_factory=ComputeParams)


def parameter_changes(old: Any, new: Any) -> list[tuple[str, Any, Any]]:
    """(dotted path, old value, new value) of every leaf of two parameter sets (or their dicts) that differs."""

    def leaves(tree: Any, prefix: str = "") -> dict[str, Any]:
        if not isinstance(tree, dict):
            return {prefix.rstrip("."): tree}
        out: dict[str, Any] = {}
        for key, value in tree.items():
            out |= leaves(value, f"{prefix}{key}.")
        return out

    before, after = leaves(to_dict(old)), leaves(to_dict(new))
    return [(path, before.get(path), value) for path, value in after.items() if before.get(path) != value]


def to_dict(obj: Any) -> Any:
    """A dataclass tree as plain dicts, lists and scalars (tuples become lists, arrays nested lists)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): to_dict(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _convert(value: Any, tp: Any, path: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, path)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in (a for a in args if a is not type(None)):
            try:
                return _convert(value, arg, path)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError("; ".join(errors))
    if origin is Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise ConfigError(f"{path}: expected {', '.join(repr(c) for c in choices)}; got {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{path}: expected a list, got {type(value).__name__} {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{path}: expected {len(args)} entries, got {len(value)}")
        return tuple(_convert(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if origin is dict:
        key_tp, val_tp = typing.get_args(tp)
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a mapping, got {type(value).__name__}")
        return {_convert(k, key_tp, path): _convert(v, val_tp, f"{path}.{k}") for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ConfigError(f"{path}: expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    if tp is Path:
        if not isinstance(value, str | Path):
            raise ConfigError(f"{path}: expected a path, got {value!r}")
        return Path(value)
    if tp is np.ndarray:
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"{path}: expected a numeric array, got {value!r}") from e
        if not np.all(np.isfinite(arr)):
            raise ConfigError(f"{path}: array has non-finite entries")
        return arr
    raise ConfigError(f"{path}: unsupported field type {tp!r}")


def from_dict(cls: type[T], data: Any, path: str = "params") -> T:
    """Build `cls` from a (possibly partial) dict; missing fields keep their defaults, unknown ones and missing
    required ones are an error."""
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{path}: unknown field(s) {', '.join(unknown)}; known: {', '.join(fields)}")
    required = [
        name
        for name, f in fields.items()
        if f.init and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    if missing := [name for name in required if name not in data]:
        raise ConfigError(f"{path}: missing field(s) {', '.join(missing)}")
    kwargs = {name: _convert(value, hints[name], f"{path}.{name}") for name, value in data.items()}
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise ConfigError(f"{path}: {e}") from e


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, but a key given twice in one mapping is an error: PyYAML keeps the last silently."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        lines: dict[Any, int] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue  # `<<: *anchor` merges a mapping whose keys the ones given here may override
            key, line = self.construct_object(key_node, deep=True), key_node.start_mark.line + 1
            if not isinstance(key, Hashable):
                continue  # the safe loader's own error names it
            if key in lines:
                raise yaml.constructor.ConstructorError(
                    problem=f"duplicate key {key!r} on line {line} (first on line {lines[key]})"
                )
            lines[key] = line
        return super().construct_mapping(node, deep)


def read_mapping(path: Path) -> dict[str, Any]:
    """Read a YAML (.yaml/.yml) or TOML (.toml) file into a dict, with errors that name the file (a duplicate key
    and text that is not UTF-8 among them)."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as e:
        raise ConfigError(f"{path}: cannot read ({e.strerror})") from e
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text (byte {e.object[e.start]:#04x} at offset {e.start})") from None
    try:
        if path.suffix == ".toml":
            data = tomllib.loads(text)
        elif path.suffix in (".yaml", ".yml"):
            data = yaml.load(text, Loader=_UniqueKeyLoader)
        else:
            raise ConfigError(f"{path}: unknown format (use .yaml, .yml or .toml)")
    except (yaml.YAMLError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"{path}: not valid {path.suffix[1:].upper()}: {e}") from e
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping")
    return data


@dataclass(frozen=True)
class Tunable:
    """A parameter the Tuning tab shows: its dotted path in PipelineParams, a label and the range a user may set."""

    path: str
    label: str
    min: float
    max: float
    step: float
    integer: bool = False


def tunables(params_type: type = PipelineParams, prefix: str = "") -> tuple[Tunable, ...]:
    """Every field of the parameters' dataclass tree declared `tunable` (pipeline/config.py), in declaration order."""
    out: list[Tunable] = []
    hints = typing.get_type_hints(params_type)
    for f in dataclasses.fields(params_type):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            out += tunables(tp, f"{prefix}{f.name}.")
        elif (r := f.metadata.get("range")) is not None:
            out.append(Tunable(f"{prefix}{f.name}", r.label, r.low, r.high, r.step, integer=tp is int))
    return tuple(out)


TUNABLES = tunables()


def get_path(params: PipelineParams, path: str) -> Any:
    """The value of the parameter at dotted `path` (e.g. "rock_segmentation.eps_m")."""
    value = params
    for name in path.split("."):
        value = getattr(value, name)
    return value


def with_value(params: PipelineParams, path: str, value: Any) -> PipelineParams:
    """A new PipelineParams with the parameter at dotted `path` set to `value`, checked as a parameters file is
    (`from_dict`) and, for a tunable one, against its range; ConfigError with the reason when invalid."""
    tunable = next((t for t in TUNABLES if t.path == path), None)
    if tunable is not None:
        if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        if not tunable.min <= value <= tunable.max:
            raise ConfigError(f"{path}: expected between {tunable.min} and {tunable.max}, got {value}")
        if tunable.integer:
            if float(value) != int(value):
                raise ConfigError(f"{path}: expected an integer, got {value}")
            value = int(value)
        else:
            value = float(value)
    data = to_dict(params)
    node = data
    *parents, leaf = path.split(".")
    for name in parents:
        if not isinstance(node, dict) or name not in node:
            raise ConfigError(f"{path}: no such parameter")
        node = node[name]
    if not isinstance(node, dict) or leaf not in node:
        raise ConfigError(f"{path}: no such parameter")
    node[leaf] = copy.deepcopy(value)
    return from_dict(PipelineParams, data)


def load_params(path: Path) -> PipelineParams:
    data = read_mapping(path)
    try:
        return from_dict(PipelineParams, data)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


@dataclass(frozen=True)
class JointRoles:
    """The URDF joint that plays each role of the 4-DOF hammer; q holds their readings in this order."""

    swing: str
    """Turns the whole arm about a vertical axis (the first actuated joint from the base)."""
    boom: str
    """Raises the boom."""
    arm: str
    """Folds the arm (stick) at the boom's end."""
    hammer: str
    """Pitches the hammer at the arm's end."""


@dataclass(frozen=True)
class ChiselShape:
    """What of the hammer touches the rock in a pressing trial, in the tip frame (tip at z = 0, z up the chisel): a
    cone point, the shank above it and the bottom of the hammer body."""

    point_length_m: float
    """Length of the cone point [m]."""
    point_tip_radius_m: float
    """Radius of the point's blunt end [m]."""
    shank_radius_m: float
    """Radius of the chisel's shank, where the point widens to [m]."""
    shank_top_m: float
    """Height of the shank's top above the tip [m]."""
    body_bottom_m: float
    """Height of the hammer body's bottom above the tip [m]."""
    body_top_m: float
    """Height of the hammer body's top above the tip [m]."""
    body_radius_m: float
    """Radius of the hammer body [m]."""
    mass_kg: float
    """The moving mass the rock feels (the chisel and a share of the hammer) [kg]."""


@dataclass(frozen=True)
class HammerPercussion:
    """The hammer's blows, for the pressing trials' percussive load: a piston strikes the chisel's top at
    `piston_speed_m_s`, each blow carrying `blow_energy_j`; its momentum passes through the chisel into the rock."""

    blow_rate_hz: float
    """Blows per second [Hz] (makers give blows per minute)."""
    blow_energy_j: float
    """Energy of one blow [J] (makers give an "energy class" in ft-lb; 1 ft-lb = 1.356 J)."""
    piston_speed_m_s: float
    """The piston's speed when it strikes [m/s]: with the energy it sets the blow's impulse, 2 E / v."""

    def __post_init__(self) -> None:
        for name in ("blow_rate_hz", "blow_energy_j", "piston_speed_m_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"HammerPercussion.{name}: expected > 0, got {getattr(self, name)}")

    @property
    def impulse_n_s(self) -> float:
        """Momentum one blow gives the chisel [N s]: the piston's, m v = 2 E / v."""
        return 2.0 * self.blow_energy_j / self.piston_speed_m_s


@dataclass(frozen=True)
class MachineDescription:
    """The machine the pipeline works for: nothing about a particular excavator is hard-coded elsewhere."""

    urdf: Path
    """URDF with triangle-mesh links (paths in it are relative to the URDF's folder)."""
    cylinders: Path
    """YAML with the hydraulic cylinders' pin points and radii (URDF cannot express closed chains)."""
    joints: JointRoles
    """The four actuated joints by role (swing, boom, arm, hammer): the order of q."""
    tip_frame: str
    """The chisel-tip frame (a URDF link, usually massless, on the hammer)."""
    chisel_link: str
    """The link that carries the chisel (the hammer's): its frame and the tip frame give the strike axis."""
    chisel: ChiselShape | None = None
    """The chisel's shape, for the pressing trials (which need it); None: no pressing trials on this machine."""
    percussion: HammerPercussion | None = None
    """The hammer's blows, for the pressing trials' percussive load; None: constant pushes only."""
    base_frame: str = "base"
    """The robot base link."""
    home_q: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    """The parked configuration (hammer raised, clear of the grate)."""

    @property
    def joint_names(self) -> tuple[str, str, str, str]:
        """The actuated joints in the order of q: swing, boom, arm, hammer."""
        r = self.joints
        return (r.swing, r.boom, r.arm, r.hammer)


def load_machine(path: Path) -> MachineDescription:
    """Load a machine description file; relative paths in it are resolved against its folder."""
    path = Path(path)
    data = read_mapping(path)
    try:
        desc = from_dict(MachineDescription, data, "machine")
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    for name in ("urdf", "cylinders"):
        target = getattr(desc, name)
        if not target.is_absolute():
            desc = dataclasses.replace(desc, **{name: (path.parent / target).resolve()})
        if not getattr(desc, name).exists():
            raise ConfigError(f"{path}: machine.{name} points to {getattr(desc, name)}, which does not exist")
    return desc


@dataclass(frozen=True, eq=False)
class RobotCalibration:
    """Where the machine stands relative to the cameras' aux frame, and its kinematic zero-pose corrections.

    Written by the reprojection-error calibration (paper, "Reprojection error minimization").
    """

    T_base_aux: np.ndarray
    """(4, 4) the aux frame in the robot base frame (its rotation is set by inspection; its position calibrated)."""
    joint_offsets: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    """dq: corrections added to the encoder readings, the model is posed at FK(q + dq)."""

    def __post_init__(self) -> None:
        T = np.asarray(self.T_base_aux, dtype=np.float64)
        R = T[:3, :3] if T.shape == (4, 4) else None
        if R is None or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or not np.allclose(T[3], [0, 0, 0, 1]):
            raise ConfigError("calibration.T_base_aux: expected a 4x4 rigid transform")
        object.__setattr__(self, "T_base_aux", T)


def load_robot_calibration(path: Path) -> RobotCalibration:
    data = read_mapping(path)
    try:
        return from_dict(RobotCalibration, data, "calibration")
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
