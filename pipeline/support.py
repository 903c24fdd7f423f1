"""How the grate and the other rocks hold a rock under a pose's strike: the fifth, support-aware criterion (the
paper's future work: poses that favour the stable regions of the grizzly).

A chisel pressed on a rock outside what holds it tips or slides the rock instead of loading it; pressed over what
holds it, the rock is crushed between the chisel and its supports. The camera sees the rocks from above, and the
grate model (built from the empty grate) says where the bars are, under the rocks too. So, in the grate frame
(z up, its top at z = 0):

- supports of a rock: the bar tops of the grate model inside the rock's footprint (the convex hull of its points
  seen from above) and, where it leans on or sits on another rock, its points within `support_contact_m` of a point
  of that rock no higher than it (by half that distance: a rock resting on this one touches it from above);
- the support polygon: the convex hull of the supports in the grate plane;
- a pose's ground point: where its strike line meets the grate plane;
- its support margin: the signed distance of the ground point to the support polygon (positive inside), clipped to
  +-`support_clip_m` (so that one pose far outside does not squeeze every other one's normalised value), and
  -`support_clip_m` for a rock with no support seen;
- what the strike line ends on: another rock (its points within `support_line_radius_m` of the line between the
  contact and the grate plane), else a bar (bar tops within that radius of the ground point), else an opening.

The margin is the criterion; what the line ends on explains it (logged with it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from pipeline.config import PrioritisationParams
from pipeline.geometry import invert, transform_points
from pipeline.shapes import Float, Float64, Int, checked

ENDS_ON = ("opening", "bar", "rock")  # what a strike line ends on, by code


@dataclass(frozen=True, eq=False)
class Support:
    """The support of P poses."""

    margin_m: np.ndarray  # (P,) float64 signed distance of the ground point to the support polygon, + inside
    ends_on: np.ndarray  # (P,) int8 index into ENDS_ON
    ground_grate: np.ndarray  # (P, 2) float64 the strike line's ground point, grate frame xy


@dataclass(frozen=True, eq=False)
class GrateTops:
    """The grate model's bar tops in the grate frame (one per `band_m` cell of the grate plane), the frame, and a
    k-d tree over them: what every frame's supports are found in, built once."""

    T_base_grate: np.ndarray  # (4, 4)
    tops_xy: np.ndarray  # (M, 2) float64 the cells holding model points within `band_m` of the top
    tree_xy: cKDTree | None  # None without tops

    @classmethod
    @checked
    def from_model(
        cls, points_grate: Float[np.ndarray, "M 3"], T_base_grate: Float[np.ndarray, "4 4"], band_m: float
    ) -> GrateTops:
        points = np.asarray(points_grate, np.float64).reshape(-1, 3)
        cells = np.unique(np.floor(points[points[:, 2] >= -band_m, :2] / band_m), axis=0)
        tops = (cells + 0.5) * band_m
        return cls(np.asarray(T_base_grate, np.float64), tops, cKDTree(tops) if len(tops) else None)


def _inside_convex(hull_xy: np.ndarray, points_xy: np.ndarray) -> np.ndarray:
    """(N,) bool: the points inside or on a convex polygon (its vertices in order, either way round)."""
    edges = np.roll(hull_xy, -1, axis=0) - hull_xy
    rel = points_xy[:, None, :] - hull_xy[None]
    cross = edges[None, :, 0] * rel[..., 1] - edges[None, :, 1] * rel[..., 0]
    return np.all(cross >= -1e-12, axis=1) | np.all(cross <= 1e-12, axis=1)


def _polygon_margin(supports_xy: np.ndarray, point_xy: np.ndarray) -> float:
    """Signed distance of a point to the convex hull of supports (positive inside; a hull of one or two points is a
    point or a segment, and every point off it outside)."""
    hull = cv2.convexHull(np.ascontiguousarray(supports_xy, np.float32))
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
    tops = grate.tree_xy
    label = np.repeat(np.arange(len(rocks)), [len(r) for r in rocks])
    every = np.concatenate(rocks) if rocks else np.zeros((0, 3))
    every_tree = cKDTree(every) if len(every) else None
    neighbours = _Neighbours(rocks, params.support_contact_m)
    polygons: dict[int, np.ndarray | None] = {}
    for i in range(n):
        k = int(pose_rock[i])
        if k not in polygons:
            polygons[k] = _supports(k, rocks, neighbours, grate, params)
        if polygons[k] is not None:
            margin[i] = np.clip(_polygon_margin(polygons[k], ground[i]), -params.support_clip_m, params.support_clip_m)
        # The other rocks' points near the strike line's segment down to the grate: those in its bounding sphere.
        middle = positions[i] + 0.5 * t_ground[i] * axes[i]
        bound = 0.5 * t_ground[i] + params.support_line_radius_m
        near = np.asarray(every_tree.query_ball_point(middle, bound), np.int64) if every_tree is not None else []
        others = every[near[label[near] != k]] if len(near) else every[:0]
        if len(others):
            rel = others - positions[i]
            along = rel @ axes[i]
            lateral_sq = np.einsum("nk,nk->n", rel, rel) - along**2
            if np.any((along > 0) & (along < t_ground[i]) & (lateral_sq < params.support_line_radius_m**2)):
                ends_on[i] = ENDS_ON.index("rock")
                continue
        if tops is not None and descends[i] and tops.query_ball_point(ground[i], params.support_line_radius_m):
            ends_on[i] = ENDS_ON.index("bar")
    return Support(margin, ends_on, ground)


class _Neighbours:
    """Per rock a k-d tree and its bounds grown by `reach_m`: the rocks within reach of a rock are those whose grown
    bounds overlap its own, and only their trees are searched."""

    def __init__(self, rocks: list[np.ndarray], reach_m: float) -> None:
        self.rocks, self.reach_m = rocks, reach_m
        self.trees = [cKDTree(r) if len(r) else None for r in rocks]
        self.low = np.array([r.min(axis=0) - reach_m if len(r) else np.full(3, np.inf) for r in rocks]).reshape(-1, 3)
        self.high = np.array([r.max(axis=0) + reach_m if len(r) else np.full(3, -np.inf) for r in rocks]).reshape(-1, 3)

    def contacts(self, k: int) -> np.ndarray:
        """(n_k,) bool: the points of rock k within reach of a point of another rock no higher than them (by half
        the reach)."""
        rock = self.rocks[k]
        held = np.zeros(len(rock), bool)
        overlap = np.all((self.low <= self.high[k]) & (self.high >= self.low[k]), axis=1)
        for j in np.flatnonzero(overlap):
            if j == k or self.trees[j] is None:
                continue
            distance, nearest = self.trees[j].query(rock, distance_upper_bound=self.reach_m)
            near = distance <= self.reach_m
            below = np.zeros(len(rock), bool)
            below[near] = self.rocks[j][nearest[near], 2] <= rock[near, 2] + self.reach_m / 2
            held |= below
        return held


def _supports(
    k: int, rocks: list[np.ndarray], neighbours: _Neighbours, grate: GrateTops, params: PrioritisationParams
) -> Float64[np.ndarray, "S 2"] | None:
    """The support points (grate-plane xy) of rock k, None where none is seen."""
    rock = rocks[k]
    found = []
    if grate.tree_xy is not None and len(rock) >= 3:
        footprint = cv2.convexHull(np.ascontiguousarray(rock[:, :2], np.float32))[:, 0].astype(np.float64)
        low, high = rock[:, :2].min(axis=0), rock[:, :2].max(axis=0)
        near = grate.tops_xy[grate.tree_xy.query_ball_point((low + high) / 2, float(np.linalg.norm(high - low)) / 2)]
        found.append(near[_inside_convex(footprint, near)])
    if len(rock):
        found.append(rock[neighbours.contacts(k), :2])
    supports = np.concatenate(found) if found else np.zeros((0, 2))
    return supports if len(supports) else None
