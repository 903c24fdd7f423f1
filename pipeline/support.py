"""How the grate and the other rocks hold a rock under a pose's strike: the fifth, support-aware criterion (the
paper's future work: poses that favour the stable regions of the grizzly).

A chisel pressed on a rock outside what holds it tips or slides the rock instead of loading it; pressed over what
holds it, the rock is crushed between the chisel and its supports. The cameras see the rocks from above, and the
grate model (built from the empty grate) says where the bars are, under the rocks too. So, in the grate frame
(z up, its top at z = 0), on a grid of the grate model's cells (`GrateTops.cell_m`) over the grate plane, where the
rocks' points become a height map (each cell: its highest point and that point's rock), as the cameras see them:

- supports of a rock: the cells of bar tops inside the rock's footprint (the convex hull of its cells) and, where it
  leans on or sits on another rock, its cells next to that rock's cells no higher than them (by half of
  `support_contact_m`) and within `support_contact_m` of their height;
- the support polygon: the convex hull of the supports' cell centres;
- a pose's ground point: where its strike line meets the grate plane;
- its support margin: the signed distance of the ground point to the support polygon (positive inside), clipped to
  +-`support_clip_m` (so that one pose far outside does not squeeze every other one's normalised value), and
  -`support_clip_m` for a rock with no support seen;
- what the strike line ends on: another rock (a cell of it within `support_line_radius_m` of the line, between the
  contact and the grate plane, as high as the line there), else a bar (a bar-top cell within that radius of the
  ground point), else an opening.

The margin is the criterion; what the line ends on explains it (logged with it). On the height map a frame's
support takes 5-7 ms per source on one core, where k-d trees over the rocks' points took 13-16 ms.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.config import PrioritisationParams
from pipeline.geometry import invert, transform_points
from pipeline.shapes import Float, Int, checked

ENDS_ON = ("opening", "bar", "rock")  # what a strike line ends on, by code
_NEIGHBOURS = [(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj]


@dataclass(frozen=True, eq=False)
class Support:
    """The support of P poses."""

    margin_m: np.ndarray  # (P,) float64 signed distance of the ground point to the support polygon, + inside
    ends_on: np.ndarray  # (P,) int8 index into ENDS_ON
    ground_grate: np.ndarray  # (P, 2) float64 the strike line's ground point, grate frame xy


@dataclass(frozen=True, eq=False)
class GrateTops:
    """The grate model's bar tops as a raster of the grate plane (cell (i, j) spans x from origin_x + i cell_m and
    y from origin_y + j cell_m), and the grate's frame: what every frame's supports are found in, built once."""

    T_base_grate: np.ndarray  # (4, 4)
    cell_m: float
    origin_xy: np.ndarray  # (2,) float64
    tops: np.ndarray  # (I, J) bool: a model point within a cell of the top lies in the cell

    @classmethod
    @checked
    def from_model(
        cls, points_grate: Float[np.ndarray, "M 3"], T_base_grate: Float[np.ndarray, "4 4"], cell_m: float
    ) -> GrateTops:
        points = np.asarray(points_grate, np.float64).reshape(-1, 3)
        top = points[points[:, 2] >= -cell_m, :2]
        origin = top.min(axis=0) if len(top) else np.zeros(2)
        cells = np.floor((top - origin) / cell_m).astype(np.int64)
        tops = np.zeros(tuple(cells.max(axis=0) + 1) if len(cells) else (0, 0), bool)
        tops[cells[:, 0], cells[:, 1]] = True
        return cls(np.asarray(T_base_grate, np.float64), cell_m, origin, tops)

    def window(self, low: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """(shape) bool: the tops in the cells from `low` (cell indices, may be negative) on; False off the grate."""
        out = np.zeros(shape, bool)
        i0, j0 = np.maximum(low, 0)
        i1, j1 = np.minimum(low + np.array(shape), self.tops.shape)
        if i1 > i0 and j1 > j0:
            out[i0 - low[0] : i1 - low[0], j0 - low[1] : j1 - low[1]] = self.tops[i0:i1, j0:j1]
        return out


@dataclass(frozen=True, eq=False)
class _HeightMap:
    """The rocks' top surface over a window of the grate's raster (one empty cell of margin all round)."""

    low: np.ndarray  # (2,) int64 cell indices of the window's cell (0, 0)
    owner: np.ndarray  # (I, J) int64 rock of the cell's highest point, -1 for none
    height: np.ndarray  # (I, J) float64 that point's z, NaN for none
    leans: np.ndarray  # (I, J) bool: next to another rock's cell no higher (by half the contact) and touching


def _height_map(
    rocks: list[np.ndarray], grate: GrateTops, reach_cells: int, params: PrioritisationParams
) -> tuple[_HeightMap, list[np.ndarray]]:
    """The height map of rocks (grate frame) with `reach_cells` of margin, and each rock's cells in it."""
    cells = [np.floor((r[:, :2] - grate.origin_xy) / grate.cell_m).astype(np.int64) for r in rocks]
    every = np.concatenate(cells) if cells else np.zeros((0, 2), np.int64)
    low = every.min(axis=0) - reach_cells - 1 if len(every) else np.zeros(2, np.int64)
    shape = tuple(every.max(axis=0) - low + reach_cells + 2) if len(every) else (1, 1)
    local = [c - low for c in cells]
    z = np.concatenate([r[:, 2] for r in rocks]) if rocks else np.zeros(0)
    rock = np.repeat(np.arange(len(rocks)), [len(r) for r in rocks])
    flat = np.concatenate([c[:, 0] * shape[1] + c[:, 1] for c in local]) if rocks else np.zeros(0, np.int64)
    order = np.lexsort((z, flat))
    top = order[np.r_[flat[order][1:] != flat[order][:-1], True]] if len(order) else order
    owner, height = np.full(shape[0] * shape[1], -1), np.full(shape[0] * shape[1], np.nan)
    owner[flat[top]], height[flat[top]] = rock[top], z[top]
    owner, height = owner.reshape(shape), height.reshape(shape)
    leans = np.zeros(shape, bool)
    for di, dj in _NEIGHBOURS:
        other = np.roll(owner, (di, dj), (0, 1))  # the margin keeps the wrap-around empty
        other_height = np.roll(height, (di, dj), (0, 1))
        touching = np.abs(other_height - height) <= params.support_contact_m
        leans |= (other >= 0) & (other != owner) & touching & (other_height <= height + params.support_contact_m / 2)
    return _HeightMap(low, owner, height, leans & (owner >= 0)), local


def _centres(cells: np.ndarray, low: np.ndarray, grate: GrateTops) -> np.ndarray:
    """(n, 2) grate-plane xy of window cells."""
    return grate.origin_xy + (cells + low + 0.5) * grate.cell_m


def _supports(k: int, cells: np.ndarray, surface: _HeightMap, grate: GrateTops) -> np.ndarray | None:
    """The support polygon of rock k (its window `cells`): the convex hull (cv2's) of its support cells' centres in
    the grate plane, None where none is seen."""
    corner = cells.min(axis=0)
    (i0, j0), (i1, j1) = corner, cells.max(axis=0) + 1
    footprint = np.zeros((i1 - i0, j1 - j0), np.uint8)
    cv2.fillConvexPoly(footprint, cv2.convexHull(np.ascontiguousarray((cells - corner)[:, ::-1], np.int32)), 1)
    held = footprint.astype(bool) & grate.window(surface.low + corner, footprint.shape)
    held |= (surface.owner[i0:i1, j0:j1] == k) & surface.leans[i0:i1, j0:j1]
    supports = np.argwhere(held) + corner
    if not len(supports):
        return None
    return cv2.convexHull(np.ascontiguousarray(_centres(supports, surface.low, grate), np.float32))


def _polygon_margin(hull: np.ndarray, point_xy: np.ndarray) -> float:
    """Signed distance of a point to a convex hull (cv2's, positive inside; a hull of one or two points is a point or
    a segment, and every point off it outside)."""
    return float(cv2.pointPolygonTest(hull, (float(point_xy[0]), float(point_xy[1])), True))


@checked
def pose_support(
    positions_base: Float[np.ndarray, "P 3"],
    strike_axes_base: Float[np.ndarray, "P 3"],
    pose_rock: Int[np.ndarray, " P"],
    rocks_base: Sequence[Float[np.ndarray, "_ 3"]],
    grate: GrateTops,
    params: PrioritisationParams,
) -> Support:
    """The support of P poses on rocks `rocks_base` (the points of each rock of the poses' segmentation, base frame;
    pose i strikes rock `pose_rock[i]`, an index into them)."""
    T_grate_base = invert(grate.T_base_grate)
    positions = transform_points(T_grate_base, np.asarray(positions_base, np.float64).reshape(-1, 3))
    axes = np.asarray(strike_axes_base, np.float64).reshape(-1, 3) @ T_grate_base[:3, :3].T
    rocks = [transform_points(T_grate_base, np.asarray(r, np.float64).reshape(-1, 3)) for r in rocks_base]
    n = len(positions)
    margin = np.full(n, -params.support_clip_m)
    ends_on = np.zeros(n, np.int8)
    # The strike line reaches the grate plane at t = -z / a_z; a strike that does not descend never does.
    descends = axes[:, 2] < -1e-6
    t_ground = np.where(descends, -positions[:, 2] / np.where(descends, axes[:, 2], -1.0), 0.0)
    ground = positions[:, :2] + t_ground[:, None] * axes[:, :2]
    reach = int(np.ceil(params.support_line_radius_m / grate.cell_m))
    surface, cells = _height_map(rocks, grate, reach, params)
    shape = np.array(surface.owner.shape)
    square = np.array([(di, dj) for di in range(-reach, reach + 1) for dj in range(-reach, reach + 1)])
    polygons: dict[int, np.ndarray | None] = {}
    for i in range(n):
        k = int(pose_rock[i])
        if k not in polygons:
            polygons[k] = _supports(k, cells[k], surface, grate) if len(cells[k]) else None
        if polygons[k] is not None:
            margin[i] = np.clip(_polygon_margin(polygons[k], ground[i]), -params.support_clip_m, params.support_clip_m)
        # The line from the contact to the grate plane, sampled every half cell, against the other rocks' cells.
        t = np.linspace(0.0, t_ground[i], max(2, int(np.ceil(2 * t_ground[i] / grate.cell_m)) + 1))
        line = positions[i] + t[:, None] * axes[i]
        at = np.floor((line[:, :2] - grate.origin_xy) / grate.cell_m).astype(np.int64) - surface.low
        near = (at[:, None, :] + square[None]).reshape(-1, 2)
        inside = np.all((near >= 0) & (near < shape), axis=1)
        near, line_z = near[inside], np.repeat(line[:, 2], len(square))[inside]
        owner, height = surface.owner[near[:, 0], near[:, 1]], surface.height[near[:, 0], near[:, 1]]
        if np.any((owner >= 0) & (owner != k) & (height >= line_z - params.support_line_radius_m)):
            ends_on[i] = ENDS_ON.index("rock")
            continue
        ground_cell = np.floor((ground[i] - grate.origin_xy) / grate.cell_m).astype(np.int64)
        if descends[i] and grate.window(ground_cell - reach, (2 * reach + 1, 2 * reach + 1)).any():
            ends_on[i] = ENDS_ON.index("bar")
    return Support(margin, ends_on, ground)
