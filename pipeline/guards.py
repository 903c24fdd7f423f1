"""Guards against a site that yields silently empty results: checks of the site's geometry (the workspace holds the
grate, every camera sees it, the machine reaches it) and a watch on outputs that stay empty. What they find are
warnings a step's `Result.warnings` carries, for the run's summary and the Rerun log."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from pipeline.clouds import workspace_filter
from pipeline.config import WorkspaceParams
from pipeline.frames import CameraFrame
from pipeline.geometry import invert, project, transform_points
from pipeline.grizzly_model import GrizzlyDescription
from pipeline.shapes import Bool, Float, checked

EMPTY_FRAMES_BEFORE_WARNING = 5  # an output empty this many frames in a row is reported (once per such run)
GRATE_SAMPLES_PER_SIDE = 7  # the grate's top is checked at this many points along each side
ABOVE_GRATE_M = 0.05  # the points the machine must reach lie this far above the grate's top (a rock's surface)
SOME_OF_THE_GRATE = 0.5  # below this share of the grate seen or reached, a warning says how much


@checked
def grate_top_points_base(grizzly: GrizzlyDescription, above_m: float = 0.0) -> Float[np.ndarray, "N 3"]:
    """(N, 3) a grid over the grate's top face (its box's footprint), `above_m` above it, in the base frame."""
    hx, hy = grizzly.box_half_extents[:2]
    u = np.linspace(-1.0, 1.0, GRATE_SAMPLES_PER_SIDE)
    x, y = np.meshgrid(u * hx, u * hy, indexing="ij")
    local = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, above_m)])
    return transform_points(grizzly.T_base_grizzly, local)


def _share(mask: np.ndarray) -> str:
    return f"{100.0 * mask.mean():.0f} %"


@checked
def site_warnings(
    grizzly: GrizzlyDescription,
    workspace: WorkspaceParams,
    T_base_aux: Float[np.ndarray, "4 4"],
    T_swing_aux: Float[np.ndarray, "4 4"],
    cameras: Sequence[CameraFrame],
    reaches: Callable[[np.ndarray], np.ndarray],
) -> list[str]:
    """What of the site's geometry would leave an output empty: a workspace that leaves out the grate, a camera
    that does not see it, a machine that cannot reach it. `reaches((N, 3) base points)` -> (N,) bool says whether
    the chisel reaches each point striking straight down."""
    warnings = []
    top_base = grate_top_points_base(grizzly)
    top_aux = transform_points(invert(T_base_aux), top_base)
    inside = workspace_filter(top_aux.astype(np.float32), workspace, T_swing_aux)
    if not inside.any():
        warnings.append("the workspace excludes the whole grate: the robot-free cloud holds none of it")
    elif not inside.all():
        warnings.append(f"the workspace leaves out part of the grate: it keeps {_share(inside)} of the grate's top")
    for camera in cameras:
        seen = _in_image(camera, top_aux)
        if not seen.any():
            warnings.append(f"camera {camera.name} sees no part of the grate (check its K and T_aux_cam)")
        elif seen.mean() < SOME_OF_THE_GRATE:
            warnings.append(f"camera {camera.name} sees only {_share(seen)} of the grate's top")
    reached = np.asarray(reaches(grate_top_points_base(grizzly, ABOVE_GRATE_M)), bool)
    if not reached.any():
        warnings.append("the machine cannot reach the grate: no point of its top is reachable with the chisel down")
    elif reached.mean() < SOME_OF_THE_GRATE:
        warnings.append(f"the machine reaches only {_share(reached)} of the grate's top with the chisel down")
    return warnings


@checked
def _in_image(camera: CameraFrame, points_aux: Float[np.ndarray, "N 3"]) -> Bool[np.ndarray, " N"]:
    uv, z = project(camera.K, invert(camera.T_aux_cam), points_aux)
    height, width = camera.shape
    with np.errstate(invalid="ignore"):
        return (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < width - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < height - 0.5)


@dataclass
class EmptyOutputWatch:
    """Counts, per output, the frames in a row it came out empty; says so once when a run reaches
    `EMPTY_FRAMES_BEFORE_WARNING`, and again when the output has points after such a run."""

    frames: int = EMPTY_FRAMES_BEFORE_WARNING
    _empty_since: dict[str, int] = field(default_factory=dict)  # output -> first frame index of its empty run
    _runs: dict[str, int] = field(default_factory=dict)  # output -> frames in its current empty run

    def update(self, frame_index: int, sizes: dict[str, int]) -> list[str]:
        """`sizes`: output name -> its points this frame; the warnings this frame gives rise to."""
        warnings = []
        for name, size in sizes.items():
            run = self._runs.get(name, 0)
            if size == 0:
                if run == 0:
                    self._empty_since[name] = frame_index
                self._runs[name] = run + 1
                if run + 1 == self.frames:
                    warnings.append(
                        f"the {name} has been empty for {self.frames} frames (since frame {self._empty_since[name]})"
                    )
            else:
                if run >= self.frames:
                    warnings.append(f"the {name} has points again after {run} empty frames")
                self._runs[name] = 0
        return warnings
