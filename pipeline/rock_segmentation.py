"""Point cloud rocks segmentation (paper, "Point cloud rocks segmentation") and each rock's volume.

    1. voxelise: the rocks cloud (box- and grizzly-filtered) becomes one point per occupied voxel, the mean of its
       points (a numpy grid, because step 4 needs the point-to-voxel map: ~2 ms for 30k points, where Open3D's
       `voxel_down_sample` takes ~1.5 ms without the map and `voxel_down_sample_and_trace` ~5.5 ms with it);
    2. cluster: exact DBSCAN on the voxels (`dbscan`, on a scipy KD-tree): as fast as Open3D's `cluster_dbscan`
       on the same voxels (~8 ms for 6k voxels on 2 cores), without the copy into an Open3D cloud, and with a
       deterministic rule for border points where Open3D's depends on its visiting order;
    3. filter: clusters with fewer than `min_cluster_points` voxels, or whose box's largest side is outside
       [`min_extent_m`, `max_extent_m`], are noise;
    4. re-project: a kept cluster gets every input point inside its bounding box. The box is the PCA-oriented box
       of the cluster's voxels grown by half a voxel on every side, which is about where the voxels' points
       reach (voxel means lie up to half a voxel inside the surface they sample). Points of a kept cluster's
       voxels always stay in it; a point inside the boxes of several clusters goes to the cluster with the nearest
       voxel, as the boxes of touching or interlocked rocks overlap.

Each rock's oriented box is then fitted to its re-projected points by PCA (`fit_obb`, ~0.4 ms for 6k points):
deterministic, with its axes ordered and signed by a fixed rule, where Open3D's `get_oriented_bounding_box`
(~0.6 ms) needs a copy into an Open3D cloud and a convex hull per rock and orders its axes as the hull falls. The
volume is the paper's: eight times the product of that box's half-extents, i.e. the box's volume, an overestimate
of the rock's (a sphere fills 52 % of its box). DBSCAN cannot split touching rocks (the paper says so): a pile is
one segment, and its box's volume is the pile's.

Timings on the shared 2-core machine, min / median of 30 runs with the default parameters: a synthetic cloud of
seven rocks (1.5 cm noise), 30k points -> 6.3k voxels, 13.9 / 14.3 ms (40k: 16.3 / 16.5 ms); the simulated
"rocks-7" scene, 7.6k points -> 2.4k voxels, 4.7-5.7 / 5.0-5.9 ms over three frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from pipeline.clouds import voxelise
from pipeline.config import RockSegmentationParams

_WORKERS = 2


@dataclass(frozen=True, eq=False)
class RockSegment:
    """One rock of the frame: its points in the input cloud and the oriented box fitted to them."""

    rock_id: int  # 1..K in this frame
    point_indices: np.ndarray  # (n,) int64 indices into the input cloud (the re-projected, pre-voxel points)
    centre: np.ndarray  # (3,) float64 OBB centre, in the input cloud's frame
    rotation: np.ndarray  # (3, 3) float64 OBB axes as columns (major axis first, right-handed)
    half_extents: np.ndarray  # (3,) float64 along the columns of `rotation`
    volume_m3: float  # 8 * prod(half_extents)


def dbscan(points: np.ndarray, eps: float, min_points: int) -> np.ndarray:
    """Exact DBSCAN of (N, D) points (any D: positions, or positions with weighted normals) -> (N,) int64 labels:
    0..C-1 per cluster, -1 for noise.

    A point is core when at least `min_points` points, itself included (as in Open3D and scikit-learn), lie within
    distance <= eps of it. Clusters are the connected components of the core points under that relation; a non-core
    point within eps of a core point is a border point and joins the cluster of its nearest core neighbour (DBSCAN
    leaves the choice to the visiting order; the nearest one makes it deterministic). Clusters are numbered by their
    lowest-index core point.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2:
        raise ValueError(f"dbscan: expected (N, D) points, got shape {points.shape}")
    n = len(points)
    labels = np.full(n, -1, dtype=np.int64)
    if n == 0:
        return labels
    pairs = cKDTree(points).query_pairs(eps, output_type="ndarray")  # (M, 2), i < j, each pair once
    i, j = pairs[:, 0], pairs[:, 1]
    core = np.bincount(pairs.ravel(), minlength=n) + 1 >= min_points
    core_idx = np.flatnonzero(core)
    if len(core_idx) == 0:
        return labels
    both = core[i] & core[j]
    position = np.cumsum(core) - 1  # index of a core point among the core points
    # Weak connectivity of the one-way (i < j) edges is the undirected one, without the symmetrised copy.
    graph = csr_matrix(
        (np.ones(int(both.sum()), dtype=np.int8), (position[i[both]], position[j[both]])),
        shape=(len(core_idx), len(core_idx)),
    )
    _, components = connected_components(graph, directed=True, connection="weak")
    labels[core_idx] = components

    mixed = core[i] != core[j]
    border, anchor = np.where(core[i[mixed]], j[mixed], i[mixed]), np.where(core[i[mixed]], i[mixed], j[mixed])
    if len(border):
        distance = np.linalg.norm(points[border] - points[anchor], axis=1)
        order = np.lexsort((anchor, distance, border))
        first = order[np.unique(border[order], return_index=True)[1]]
        labels[border[first]] = labels[anchor[first]]
    return labels


def fit_obb(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PCA-oriented bounding box of (n, 3) points, n >= 1 -> ((3,) centre, (3, 3) axes as columns, (3,) half-extents).

    The axes are the covariance's eigenvectors by decreasing variance; each of the first two points so that its
    largest-magnitude component is positive and the third is their cross product, so equal inputs give equal boxes.
    The extents are the points' ranges along the axes; the centre is the middle of those ranges.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    mean = points.mean(axis=0)
    offset = points - mean
    _, vectors = np.linalg.eigh(offset.T @ offset)
    axes = vectors[:, ::-1].copy()
    for k in range(2):
        if axes[np.argmax(np.abs(axes[:, k])), k] < 0:
            axes[:, k] = -axes[:, k]
    axes[:, 2] = np.cross(axes[:, 0], axes[:, 1])
    local = offset @ axes
    low, high = local.min(axis=0), local.max(axis=0)
    return mean + axes @ ((low + high) / 2), axes, (high - low) / 2


def segment_rocks(points: np.ndarray, params: RockSegmentationParams) -> tuple[list[RockSegment], np.ndarray]:
    """Segment the (N, 3) rocks cloud into rocks -> (segments, (N,) int64 rock_id of each point, 0 = no rock)."""
    points = np.asarray(points).reshape(-1, 3)
    n = len(points)
    rock_of_point = np.zeros(n, dtype=np.int64)
    if n == 0:
        return [], rock_of_point

    # 1-2. Voxelise, then cluster the voxels.
    voxels, voxel_of_point = voxelise(points, params.voxel_m)
    cluster_of_voxel = dbscan(voxels, params.eps_m, params.min_points)

    # 3. Keep the clusters that are rock-sized; their grown boxes are the re-projection boxes.
    order = np.argsort(cluster_of_voxel, kind="stable")
    starts = np.searchsorted(cluster_of_voxel[order], np.arange(cluster_of_voxel.max() + 2))
    boxes: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    rock_of_voxel = np.zeros(len(voxels), dtype=np.int64)
    for c in range(len(starts) - 1):
        members = order[starts[c] : starts[c + 1]]
        if len(members) < params.min_cluster_points:
            continue
        centre, axes, half = fit_obb(voxels[members])
        half = half + params.voxel_m / 2
        if not params.min_extent_m <= 2 * half.max() <= params.max_extent_m:
            continue
        boxes.append((centre, axes, half))
        rock_of_voxel[members] = len(boxes)
    if not boxes:
        return [], rock_of_point

    # 4. Re-project: points of kept voxels stay with their cluster, the others join the boxes they lie in.
    rock_of_point = rock_of_voxel[voxel_of_point]
    free = np.flatnonzero(rock_of_point == 0)
    inside = np.zeros((len(boxes), len(free)), dtype=bool)
    for b, (centre, axes, half) in enumerate(boxes):
        inside[b] = np.all(np.abs((points[free] - centre) @ axes) <= half, axis=1)
    hits = inside.sum(axis=0)
    single = hits == 1
    rock_of_point[free[single]] = np.argmax(inside[:, single], axis=0) + 1
    shared = np.flatnonzero(hits > 1)
    if len(shared):
        nearest = np.full((len(boxes), len(shared)), np.inf)
        for b in np.flatnonzero(inside[:, shared].any(axis=1)):
            in_b = inside[b, shared]
            tree = cKDTree(voxels[rock_of_voxel == b + 1])
            nearest[b, in_b] = tree.query(points[free[shared[in_b]]], workers=_WORKERS)[0]
        rock_of_point[free[shared]] = np.argmin(nearest, axis=0) + 1

    # The rocks' boxes and volumes, from their re-projected points.
    segments = []
    point_order = np.argsort(rock_of_point, kind="stable")
    bounds = np.searchsorted(rock_of_point[point_order], np.arange(len(boxes) + 2))
    for rock_id in range(1, len(boxes) + 1):
        indices = point_order[bounds[rock_id] : bounds[rock_id + 1]]
        centre, axes, half = fit_obb(points[indices])
        segments.append(RockSegment(rock_id, indices, centre, axes, half, float(8 * np.prod(half))))
    return segments, rock_of_point
