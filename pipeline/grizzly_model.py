"""The steel grate ("grizzly") as the pipeline knows it (paper, "Point cloud filters": box filter, grizzly filter).

- `GrizzlyDescription`: where the grate and the box around it are (the rig's grate, pipeline/rig.py).
- `box_filter`: keep the points inside that box, SDF_box(p_box, s) <= 0.
- `GrizzlyModel`, `build_grizzly_model`: the grate model P_grizzly, fused from snapshots of the empty grate,
  box-filtered and voxelised, and its k-means boxes B_box; built offline, stored as arrays in an .npz file.
- `GrizzlyFilter`: remove the grate from a box-filtered cloud, with spheres of radius r about the model's points
  (KD-tree) or with the k-means boxes (box SDF on a grid of candidate boxes).

All point arrays are float32 (the working precision of the filters); transforms are float64 (4, 4) `T_a_b`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy.cluster.vq import kmeans2
from scipy.spatial import cKDTree

from pipeline.clouds import voxelise
from pipeline.config import GrizzlyFilterParams
from pipeline.geometry import invert, padded_to_bucket, transform_points
from pipeline.sdf import box_sdf
from pipeline.shapes import Bool, Float, checked

_KMEANS_SEED = 0
_KMEANS_ITERATIONS = 30
# Candidate-box cells are this fraction of the median box side: small enough that a cell meets few boxes.
_CELL_PER_BOX_SIDE = 0.5
_GRID_SLACK_M = 1e-4
# Far from anything and of zero size: the box that grid cells with fewer candidates are padded with.
_NO_BOX_CENTRE = 1e6
_DISTANCE_CELL_M = 0.01  # distance-grid cell: ~0.45 M cells over a 1.5 m grate, built once per filter
_DISTANCE_GRID_REACH_M = 0.1  # grid margin around the model and the largest distance it resolves


@dataclass(frozen=True, eq=False)
class GrizzlyDescription:
    """The grate's pose and the box filter's box, both in the robot base frame."""

    T_base_grizzly: np.ndarray
    """(4, 4) the grizzly frame: the grate's top-centre, z up."""
    T_base_box: np.ndarray
    """(4, 4) the box filter's box: its centre and axes."""
    box_half_extents: np.ndarray
    """(3,) the box's half-extents s [m] along its axes."""
    size_m: float | None = None
    """Side of the square grate [m] (the site's numbers: its occupancy); None: not known."""
    opening_m: float | None = None
    """Clear opening between two bars [m] (the site's numbers: rocks too large to pass); None: not known."""

    @property
    def T_grizzly_box(self) -> np.ndarray:
        """(4, 4) the box in the grizzly frame, the frame the model is built in."""
        return invert(self.T_base_grizzly) @ self.T_base_box


def _transformed_rows(points: jax.Array, R: jax.Array, t: jax.Array) -> jax.Array:
    """(N, 3) points -> (N, 3) R^T (p - t), written per coordinate row so that XLA fuses it with what follows
    (a (N, 3) @ (3, 3) product is a separate, slower kernel; docs/experiments/performance.md)."""
    d = [points[:, i] - t[i] for i in range(3)]
    return jnp.stack([sum(d[i] * R[i, j] for i in range(3)) for j in range(3)], axis=1)


@jax.jit
def _inside_box(points: jax.Array, R: jax.Array, t: jax.Array, half_extents: jax.Array) -> jax.Array:
    return box_sdf(_transformed_rows(points, R, t), half_extents) <= 0.0


@checked
def box_filter(
    points_aux: Float[np.ndarray, "N 3"], T_aux_box: Float[np.ndarray, "4 4"], half_extents: Float[np.ndarray, " 3"]
) -> Bool[np.ndarray, " N"]:
    """Points, the box's pose and half-extents s -> keep: SDF_box(p_box, s) <= 0 (paper, box filter), so the points
    on the box's faces, edges and corners are kept."""
    points = _as_cloud(points_aux)
    if len(points) == 0:
        return np.zeros(0, bool)
    R = np.asarray(T_aux_box[:3, :3], np.float32)
    t = np.asarray(T_aux_box[:3, 3], np.float32)
    keep = _inside_box(padded_to_bucket(points), R, t, np.asarray(half_extents, np.float32))
    return np.asarray(keep)[: len(points)]


@dataclass(frozen=True, eq=False)
class GrizzlyModel:
    """P_grizzly and B_box, in the grizzly frame. The boxes are axis-aligned there, as the grate's bars are."""

    points_grizzly: np.ndarray
    """(M, 3) float32 the voxelised model points."""
    voxel_m: float
    """The voxel size the points were reduced with."""
    box_centres: np.ndarray
    """(K, 3) float32 centres of the k-means partitions' bounding boxes."""
    box_half_extents: np.ndarray
    """(K, 3) float32 their half-extents: the partition's points' bounds grown by half a voxel."""

    def __post_init__(self) -> None:
        for name in ("points_grizzly", "box_centres", "box_half_extents"):
            value = np.asarray(getattr(self, name), np.float32)
            if value.ndim != 2 or value.shape[1] != 3:
                raise ValueError(f"GrizzlyModel.{name}: expected shape (N, 3), got {value.shape}")
            object.__setattr__(self, name, value)
        if len(self.box_centres) != len(self.box_half_extents):
            raise ValueError("GrizzlyModel: box_centres and box_half_extents disagree on the number of boxes")

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The arrays of an .npz file (`np.savez_compressed(f, **model.to_arrays())`)."""
        return {
            "points_grizzly": self.points_grizzly,
            "voxel_m": np.float64(self.voxel_m),
            "box_centres": self.box_centres,
            "box_half_extents": self.box_half_extents,
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray] | np.lib.npyio.NpzFile) -> GrizzlyModel:
        missing = [k for k in ("points_grizzly", "voxel_m", "box_centres", "box_half_extents") if k not in arrays]
        if missing:
            raise ValueError(f"grizzly model: missing array(s) {', '.join(missing)}")
        return cls(
            points_grizzly=arrays["points_grizzly"],
            voxel_m=float(arrays["voxel_m"]),
            box_centres=arrays["box_centres"],
            box_half_extents=arrays["box_half_extents"],
        )


def load_grizzly_model(path: Path) -> GrizzlyModel:
    with np.load(Path(path), allow_pickle=False) as arrays:
        try:
            return GrizzlyModel.from_arrays(arrays)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None


@checked
def build_grizzly_model(
    clouds_grizzly: list[Float[np.ndarray, "_N 3"]],
    T_grizzly_box: Float[np.ndarray, "4 4"],
    box_half_extents: Float[np.ndarray, " 3"],
    params: GrizzlyFilterParams,
) -> GrizzlyModel:
    """Snapshots of the empty grate, each a cloud in the grizzly frame -> the model (paper, grizzly filter): fused,
    box-filtered to the grate, voxelised (voxel means), then k-means (k = params.n_boxes, fixed seed) partitions
    and their axis-aligned bounding boxes (of the partitions' voxels)."""
    fused = np.concatenate([_as_cloud(c) for c in clouds_grizzly]) if clouds_grizzly else np.zeros((0, 3), np.float32)
    inside = fused[box_filter(fused, T_grizzly_box, box_half_extents)]
    if len(inside) < params.n_boxes:
        raise ValueError(
            f"grizzly model: {len(inside)} snapshot points inside the box, fewer than the {params.n_boxes} boxes"
        )
    points = voxelise(np.asarray(inside, np.float64), params.voxel_m)[0].astype(np.float32)
    _, labels = kmeans2(
        points.astype(np.float64), params.n_boxes, iter=_KMEANS_ITERATIONS, minit="++", rng=_KMEANS_SEED
    )
    used = np.unique(labels)  # k-means may leave a centroid without points; it gets no box
    lo = np.stack([points[labels == k].min(axis=0) for k in used])
    hi = np.stack([points[labels == k].max(axis=0) for k in used])
    # Each model point stands for its voxel, and the mean sits inside it, up to a voxel from the surface it samples:
    # the boxes bound the voxel cubes about the points, not the means alone, or they would fall short of the bars.
    half_extents = 0.5 * (hi - lo) + 0.5 * params.voxel_m
    return GrizzlyModel(
        points_grizzly=points, voxel_m=params.voxel_m, box_centres=0.5 * (lo + hi), box_half_extents=half_extents
    )


@jax.jit
def _outside_boxes(
    points: jax.Array,
    R: jax.Array,
    t: jax.Array,
    grid_origin: jax.Array,
    inv_cell_m: jax.Array,
    cell_boxes: jax.Array,
    centres: jax.Array,
    half_extents: jax.Array,
) -> jax.Array:
    """(N, 3) aux-frame points -> (N,) min box SDF > 0 over each point's candidate boxes (those meeting its grid
    cell); points off the grid have none and are kept."""
    p = _transformed_rows(points, R, t)
    shape = jnp.array(cell_boxes.shape[:2])
    ij = jnp.floor((p[:, :2] - grid_origin) * inv_cell_m).astype(jnp.int32)
    on_grid = jnp.all((ij >= 0) & (ij < shape), axis=1)
    ij = jnp.clip(ij, 0, shape - 1)
    candidates = cell_boxes[ij[:, 0], ij[:, 1]]  # (N, C)
    n, c = candidates.shape
    p_box = (p[:, None, :] - centres[candidates]).reshape(n * c, 3)
    # box_sdf takes row i of the half-extents per axis, so a (3, N C) table gives every (point, box) pair its own box:
    # one fused kernel, faster than mapping box_sdf over the pairs (docs/experiments/performance.md).
    sdf = box_sdf(p_box, half_extents[candidates].reshape(n * c, 3).T)
    return (jnp.min(sdf.reshape(n, c), axis=1) > 0.0) | ~on_grid


def _candidate_grid(
    centres: np.ndarray, half_extents: np.ndarray
) -> tuple[np.ndarray, np.float32, np.ndarray, np.ndarray, np.ndarray]:
    """The broad phase of the boxes method: a grid over the boxes' footprint in the grizzly xy-plane, each cell
    listing the boxes that meet it, padded with a null box to the largest count. A point is then tested against its
    cell's few boxes rather than all K, exactly, since a box a point is inside meets the point's cell.

    Returns ((2,) grid origin, 1 / cell side, (I, J, C) box indices, (K + 1, 3) centres, (K + 1, 3) half-extents)."""
    lo = (centres - half_extents)[:, :2].astype(np.float32)
    hi = (centres + half_extents)[:, :2].astype(np.float32)
    cell_m = max(_CELL_PER_BOX_SIDE * float(np.median(hi - lo)), 1e-3)
    inv_cell = np.float32(1.0 / cell_m)
    origin = (lo.min(axis=0) - np.float32(cell_m)).astype(np.float32)
    shape = np.floor((hi.max(axis=0) - origin) * inv_cell).astype(int) + 2
    # The cells are found in float32 as the filter finds them; the slack absorbs the rounding of the point's own
    # transform, so a point inside a box (p in [lo, hi]) always lands in a cell that lists it.
    slack = np.float32(_GRID_SLACK_M)
    first = np.floor((lo - slack - origin) * inv_cell).astype(int)
    last = np.floor((hi + slack - origin) * inv_cell).astype(int)
    lists: list[list[list[int]]] = [[[] for _ in range(shape[1])] for _ in range(shape[0])]
    for k, ((i0, j0), (i1, j1)) in enumerate(zip(first, last, strict=True)):
        for i in range(i0, i1 + 1):
            for j in range(j0, j1 + 1):
                lists[i][j].append(k)
    null = len(centres)
    width = max(1, max(len(cell) for row in lists for cell in row))
    cell_boxes = np.full((*shape, width), null, np.int32)
    for i, row in enumerate(lists):
        for j, cell in enumerate(row):
            cell_boxes[i, j, : len(cell)] = cell
    all_centres = np.concatenate([centres, np.full((1, 3), _NO_BOX_CENTRE)]).astype(np.float32)
    all_half = np.concatenate([half_extents, np.zeros((1, 3))]).astype(np.float32)
    return origin, inv_cell, cell_boxes, all_centres, all_half


class _DistanceGrid:
    """The distance from each cell centre of a grid over the model (aux frame) to the nearest model point, so that
    most points are decided by one lookup: a point lies within the cell's half-diagonal h of its centre, so its own
    distance is within h of the centre's. Only points whose answer that bound leaves open go to the KD-tree."""

    def __init__(self, tree: cKDTree, model_points_aux: np.ndarray) -> None:
        self.origin = model_points_aux.min(axis=0) - _DISTANCE_GRID_REACH_M
        shape = np.ceil((model_points_aux.max(axis=0) + _DISTANCE_GRID_REACH_M - self.origin) / _DISTANCE_CELL_M)
        self.shape = shape.astype(np.int64)
        axes = [self.origin[i] + (np.arange(self.shape[i]) + 0.5) * _DISTANCE_CELL_M for i in range(3)]
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        # Beyond the reach the distance reads +inf: such cells are decided as far, for any radius below the reach.
        d, _ = tree.query(centres, k=1, distance_upper_bound=_DISTANCE_GRID_REACH_M, workers=-1)
        self.distance = d.astype(np.float32).reshape(tuple(self.shape))
        self.half_diagonal = float(np.sqrt(3.0) / 2.0 * _DISTANCE_CELL_M)

    def bounds(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) aux points -> ((N,) lower, (N,) upper) bounds on each point's distance to the model."""
        cell = np.floor((points - self.origin.astype(np.float32)) / np.float32(_DISTANCE_CELL_M)).astype(np.int64)
        inside = np.all((cell >= 0) & (cell < self.shape), axis=1)
        d = np.full(len(points), np.inf, np.float32)
        c = cell[inside]
        d[inside] = self.distance[c[:, 0], c[:, 1], c[:, 2]]
        return d - self.half_diagonal, d + self.half_diagonal


class GrizzlyFilter:
    """Removes the grate from box-filtered clouds. Built once per model and grate pose (T_aux_grizzly): the KD-tree
    over the model points in the aux frame, a distance grid over them, and the boxes' candidate grid in the grizzly
    frame."""

    @checked
    def __init__(self, model: GrizzlyModel, T_aux_grizzly: Float[np.ndarray, "4 4"]) -> None:
        self.model = model
        self.T_aux_grizzly = np.asarray(T_aux_grizzly, np.float64)
        model_points_aux = transform_points(self.T_aux_grizzly, model.points_grizzly.astype(np.float64))
        self._tree = cKDTree(model_points_aux)
        self._distance_grid = _DistanceGrid(self._tree, model_points_aux)
        # p_grizzly = R_aux_grizzly^T (p_aux - t_aux_grizzly), the form `_transformed_rows` computes.
        self._R = np.asarray(self.T_aux_grizzly[:3, :3], np.float32)
        self._t = np.asarray(self.T_aux_grizzly[:3, 3], np.float32)
        self._grid = _candidate_grid(model.box_centres, model.box_half_extents)

    @property
    def candidates_per_point(self) -> int:
        """C, the boxes each point is tested against by the "boxes" method (of K in the model)."""
        return self._grid[2].shape[2]

    @checked
    def keep(self, points_aux: Float[np.ndarray, "N 3"], params: GrizzlyFilterParams) -> Bool[np.ndarray, " N"]:
        """Aux-frame points -> keep, False on the grate. "spheres": min over the model points of
        ||p - p_g|| - r > 0; "boxes": min over the k-means boxes of SDF_box > 0 (paper, grizzly filter)."""
        points = _as_cloud(points_aux)
        if len(points) == 0:
            return np.zeros(0, bool)
        if params.method == "spheres":
            r = params.sphere_radius_m
            lower, upper = self._distance_grid.bounds(points)
            keep = lower > r
            if r + self._distance_grid.half_diagonal >= _DISTANCE_GRID_REACH_M:
                undecided = np.arange(len(points))  # the grid's distances were cut off below this radius
            else:
                undecided = np.flatnonzero(~keep & (upper > r))
            # The search bound is exclusive; the next float up makes it include distance r itself (removed).
            d, _ = self._tree.query(points[undecided], k=1, distance_upper_bound=np.nextafter(r, np.inf), workers=-1)
            keep[undecided] = d > r
            return keep
        origin, inv_cell, cell_boxes, centres, half_extents = self._grid
        keep = _outside_boxes(
            padded_to_bucket(points), self._R, self._t, origin, inv_cell, cell_boxes, centres, half_extents
        )
        return np.asarray(keep)[: len(points)]


def _as_cloud(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"expected (N, 3) points, got shape {points.shape}")
    return points
