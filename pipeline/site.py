"""The site's numbers for the operator, per frame: how full the grate is, which rocks cannot pass it, how long since
it was last clear, and the poses offered and visited.

- occupancy: the share of the grate's top covered by rocks seen from above (the union of the rocks' footprints, the
  convex hulls of their points in the grate plane, rasterised on `OCCUPANCY_CELL_M` cells);
- oversize: rocks whose oriented box's middle side is wider than the grate's opening. A rock passes a square
  opening long axis first when its two shorter sides fit it; the box of a rock seen from above underestimates its
  height, so the middle side is at most the true one and the count errs towards passing;
- since clear: seconds since the last frame with no rock on the grate (None before the first such frame);
- offered: this frame's poses; visited: the poses a controller reported reached since the start.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.breaking_poses import RockCloud
from pipeline.geometry import invert, transform_points
from pipeline.grizzly_model import GrizzlyDescription

OCCUPANCY_CELL_M = 0.01


@dataclass(frozen=True)
class SiteNumbers:
    """One frame's site numbers (see the module's docstring); None where the grate's size or opening is unknown."""

    rocks: int
    occupancy: float | None
    oversize: int | None
    since_clear_s: float | None
    offered: int
    visited: int


def grate_occupancy(rocks_base: Sequence[np.ndarray], T_base_grate: np.ndarray, size_m: float) -> float:
    """The share of a square grate of side `size_m` (top centre and z up at `T_base_grate`) covered by the footprints
    of rocks (their base-frame points)."""
    cells = max(1, round(size_m / OCCUPANCY_CELL_M))
    raster = np.zeros((cells, cells), np.uint8)
    T_grate_base = invert(T_base_grate)
    for points in rocks_base:
        if len(points) < 3:
            continue
        xy = transform_points(T_grate_base, np.asarray(points, np.float64))[:, :2]
        pixels = np.round((xy + size_m / 2) / OCCUPANCY_CELL_M).astype(np.int32)
        cv2.fillConvexPoly(raster, cv2.convexHull(pixels), 1)
    return float(raster.mean())


def oversize_count(half_extents: Sequence[np.ndarray], opening_m: float) -> int:
    """How many rocks (their oriented boxes' half-extents) have a middle side wider than `opening_m`."""
    return sum(int(2 * np.sort(np.asarray(h, np.float64))[1] > opening_m) for h in half_extents)


class SiteWatch:
    """The site's numbers frame after frame: the state is when the grate was last clear."""

    def __init__(self) -> None:
        self.last_clear_stamp: float | None = None

    def update(
        self, stamp: float, rocks: Sequence[RockCloud], offered: int, visited: int, grate: GrizzlyDescription | None
    ) -> SiteNumbers:
        """This frame's numbers from its rocks, on `grate` (None, or one without its size or opening: those numbers
        are None)."""
        if not rocks:
            self.last_clear_stamp = stamp
        since = None if self.last_clear_stamp is None else max(0.0, stamp - self.last_clear_stamp)
        size_m, opening_m = (None, None) if grate is None else (grate.size_m, grate.opening_m)
        points = [r.points_base for r in rocks]
        return SiteNumbers(
            rocks=len(rocks),
            occupancy=None if size_m is None else grate_occupancy(points, grate.T_base_grizzly, size_m),
            oversize=None if opening_m is None else oversize_count([r.half_extents for r in rocks], opening_m),
            since_clear_s=since,
            offered=offered,
            visited=visited,
        )
