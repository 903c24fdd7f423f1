"""Rocks for the simulated grate, 0.15-0.5 m and too large to pass its openings: procedural shape families and rocks
from mesh files, all under one contract (`make_rock`'s), so that physics and rendering take any of them.

Families (`ROCK_FAMILIES`):
- rounded (`make_rock`): a star-shaped triangle mesh around its centre: the rays of an icosphere are cut by a random
  convex polytope (the faceted look of broken rock) and then pulled INWARD by smooth noise (dents and surface
  roughness). Inward only, so that every point of the render mesh lies inside the convex hull of the polytope, and
  the mesh stays embedded (each triangle stays in its own cone of rays).
- blocky (`make_blocky_rock`): an angular fragment, as blasted ore breaks: a skewed block cut by a few random
  fracture planes, with flat faces and sharp edges.
- slab (`make_slab_rock`): a flat plate, as bedded rock splits: a polygon outline between two nearly parallel faces,
  its rims chipped.
Blocky rocks and slabs are convex polytopes, so their render and collision surfaces are the same.

`MeshRocks` draws rocks from STL, OBJ or PLY files instead, rescaled to the drawn size.

Physics collides with the convex hull of the render mesh's vertices (`collision_hull`): for a rounded rock the
facets the noise leaves untouched are exactly on that hull, so where a rock rests on a facet, render and collision
surfaces coincide and the rendered rock neither floats nor sinks.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np
import trimesh
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection

from pipeline.config import ConfigError

log = logging.getLogger("workbench.sim.rocks")

RockMaker = Callable[[np.random.Generator, float, float], tuple[np.ndarray, np.ndarray]]
"""(rng, size_m, opening_m) -> ((V, 3) float64 vertices, (F, 3) int32 triangles): one rock under `make_rock`'s
contract."""

ROCK_SIZE_RANGE_M = (0.15, 0.5)  # longest extent
# The two largest extents stay this far above the grate's opening, and the smallest is not a slab, so that a rock
# lying on the grate in any orientation cannot pass an opening.
MIDDLE_EXTENT_OVER_OPENING_M = 0.02
MIN_SMALLEST_EXTENT_M = 0.09
ICOSPHERE_SUBDIVISIONS = 4  # 2562 vertices: ~1 cm spacing on a 0.3 m rock, fine for 960x600 at 3 m
DENT_DEPTH = 0.08  # deepest smooth dent, as a fraction of the radius
ROUGHNESS_DEPTH = 0.012  # fine surface roughness, as a fraction of the radius
# Flat faces are split until no edge is longer: the checks and truth that read a rock's vertices (settle_report's
# contact and support gaps) see its faces, not only its corners; a face resting on a bar wider than this has a vertex
# on it.
MAX_EDGE_M = 0.02
BLOCK_SKEW = 0.2  # random tilt of a blocky rock's six block faces (per normal component; ~11 deg)
SLAB_THICKNESS_RANGE = (0.2, 0.4)  # a slab's thickness over its length, above MIN_SMALLEST_EXTENT_M
SLAB_FACE_TILT_RAD = np.deg2rad(3.0)  # a slab's two faces are flat but not quite parallel
MESH_SUFFIXES = (".stl", ".obj", ".ply")

# Linear-RGB base colours of common rock types; each rock jitters one of them.
_ROCK_PALETTE = (
    (0.42, 0.41, 0.40),  # grey andesite
    (0.22, 0.22, 0.23),  # dark basalt
    (0.58, 0.55, 0.51),  # light granite
    (0.45, 0.34, 0.24),  # brown, iron-stained
    (0.50, 0.33, 0.25),  # reddish oxidised
    (0.40, 0.37, 0.30),  # khaki sandstone
)


@dataclass(frozen=True)
class RockAppearance:
    """The SceneMesh appearance fields of one rock."""

    albedo: tuple[float, float, float]
    texture_scale_m: float
    texture_strength: float


def _smooth_noise(rng: np.random.Generator, directions: np.ndarray, n_waves: int, frequency: float) -> np.ndarray:
    """(N, 3) unit directions -> (N,) smooth random field on the sphere, roughly zero-mean with unit variance."""
    waves = rng.normal(size=(n_waves, 3)) * frequency
    phases = rng.uniform(0.0, 2 * np.pi, n_waves)
    return np.cos(directions @ waves.T + phases).sum(axis=1) / np.sqrt(n_waves / 2)


def _check_size(maker: str, size_m: float) -> None:
    lo, hi = ROCK_SIZE_RANGE_M
    if not lo <= size_m <= hi:
        raise ValueError(f"{maker}: size_m must be in [{lo}, {hi}] m, got {size_m}")


def make_rock(rng: np.random.Generator, size_m: float, opening_m: float) -> tuple[np.ndarray, np.ndarray]:
    """A random rock of longest extent `size_m` that stays on a grate of openings `opening_m` -> ((V, 3) float64
    vertices, (F, 3) int32 triangles).

    The rock frame has its origin at the centre of mass (uniform density) and its axes along the rock's extents,
    longest first: x >= y >= z, with y >= opening_m + MIDDLE_EXTENT_OVER_OPENING_M. The mesh is watertight and
    outward-oriented.
    """
    _check_size("make_rock", size_m)
    middle = np.clip(size_m * rng.uniform(0.7, 0.95), opening_m + MIDDLE_EXTENT_OVER_OPENING_M, size_m)
    extents = np.array([size_m, middle, np.clip(middle * rng.uniform(0.55, 0.9), MIN_SMALLEST_EXTENT_M, middle)])

    # Few hull points make large fracture facets; their radial jitter makes the facets uneven.
    n_points = int(rng.integers(14, 40))
    points = rng.normal(size=(n_points, 3))
    points *= rng.uniform(0.75, 1.0, n_points)[:, None] / np.linalg.norm(points, axis=1, keepdims=True)
    planes = ConvexHull(points).equations  # (P, 4): n . x + d <= 0 inside
    centre = points.mean(axis=0)

    sphere = trimesh.creation.icosphere(subdivisions=ICOSPHERE_SUBDIVISIONS)
    rays = np.asarray(sphere.vertices)
    facing = rays @ planes[:, :3].T  # (V, P)
    slack = -(planes[:, :3] @ centre + planes[:, 3])  # (P,) > 0: centre is inside
    with np.errstate(divide="ignore"):
        hit = np.where(facing > 1e-12, slack / facing, np.inf).min(axis=1)

    dents = DENT_DEPTH * np.clip(_smooth_noise(rng, rays, 8, 2.5), 0.0, 1.5) / 1.5
    roughness = ROUGHNESS_DEPTH * (0.5 + 0.5 * np.tanh(_smooth_noise(rng, rays, 24, 9.0)))
    vertices = centre + rays * (hit * (1.0 - dents - roughness))[:, None]

    # Positive per-axis scaling keeps the mesh embedded and inside its hull; it sets the extents exactly.
    vertices = (vertices - vertices.min(axis=0)) * (extents / np.ptp(vertices, axis=0))
    triangles = np.asarray(sphere.faces, dtype=np.int32)
    vertices -= trimesh.Trimesh(vertices, triangles, process=False).center_mass
    return vertices, triangles


def _polytope(normals: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """The corners of the convex polytope {x : normals @ x <= offsets} ((P, 3), (P,)) -> (C, 3).

    Its interior point is the Chebyshev centre (a linear program): cuts may leave the origin outside.
    """
    norms = np.linalg.norm(normals, axis=1)
    # Maximise r subject to n_i . x + r |n_i| <= b_i: the centre of the largest ball inside.
    lp = linprog(
        [0, 0, 0, -1], A_ub=np.column_stack([normals, norms]), b_ub=offsets, bounds=[(None, None)] * 3 + [(0, None)]
    )
    if not lp.success or lp.x[3] <= 0:
        raise RuntimeError("_polytope: the half-spaces leave no interior")
    return HalfspaceIntersection(np.column_stack([normals, -offsets]), lp.x[:3]).intersections


def _cut(
    normals: np.ndarray, offsets: np.ndarray, cut_normals: np.ndarray, depths: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Half-spaces ((P, 3), (P,)) with planes added along the (K, 3) `cut_normals`, each removing the share `depths`
    ((K,), of the polytope's width along it) from its far side -> ((P + K, 3), (P + K,))."""
    along = _polytope(normals, offsets) @ cut_normals.T  # (C, K)
    high, low = along.max(axis=0), along.min(axis=0)
    return np.concatenate([normals, cut_normals]), np.concatenate([offsets, high - depths * (high - low)])


def _polytope_rock(normals: np.ndarray, offsets: np.ndarray, extents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The polytope {x : normals @ x <= offsets} scaled per axis to the (3,) `extents`, its faces split to
    MAX_EDGE_M and its centre of mass at the origin -> ((V, 3) float64 vertices, (F, 3) int32 triangles).

    Positive per-axis scaling keeps faces flat and the polytope convex; it sets the extents exactly.
    """
    corners = _polytope(normals, offsets)
    corners = (corners - corners.min(axis=0)) * (extents / np.ptp(corners, axis=0))
    hull = trimesh.convex.convex_hull(corners)
    return _finish(hull.vertices, hull.faces)


def _finish(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A watertight outward mesh ((V, 3), (F, 3)) with its edges split to MAX_EDGE_M (its surface unchanged) and its
    centre of mass moved to the origin -> ((V', 3) float64, (F', 3) int32)."""
    vertices, triangles = trimesh.remesh.subdivide_to_size(vertices, triangles, MAX_EDGE_M, max_iter=20)
    triangles = np.asarray(triangles, dtype=np.int32)
    return vertices - trimesh.Trimesh(vertices, triangles, process=False).center_mass, triangles


def make_blocky_rock(rng: np.random.Generator, size_m: float, opening_m: float) -> tuple[np.ndarray, np.ndarray]:
    """An angular fragment, as blasted ore breaks, under `make_rock`'s contract -> ((V, 3) float64 vertices, (F, 3)
    int32 triangles).

    A block whose six faces are tilted at random, cut by two to five random fracture planes, each taking 10-40 % of
    its width: a convex polytope of few large flat faces meeting at sharp edges, without roughness.
    """
    _check_size("make_blocky_rock", size_m)
    middle = np.clip(size_m * rng.uniform(0.65, 0.95), opening_m + MIDDLE_EXTENT_OVER_OPENING_M, size_m)
    extents = np.array([size_m, middle, np.clip(middle * rng.uniform(0.55, 0.9), MIN_SMALLEST_EXTENT_M, middle)])
    block = np.concatenate([np.eye(3), -np.eye(3)]) + rng.normal(0.0, BLOCK_SKEW, (6, 3))
    n_cuts = int(rng.integers(2, 6))
    fractures = rng.normal(size=(n_cuts, 3))
    normals, offsets = _cut(block, rng.uniform(0.8, 1.0, 6), fractures, rng.uniform(0.1, 0.4, n_cuts))
    return _polytope_rock(normals, offsets, extents)


def make_slab_rock(rng: np.random.Generator, size_m: float, opening_m: float) -> tuple[np.ndarray, np.ndarray]:
    """A flat plate, as bedded rock splits, under `make_rock`'s contract -> ((V, 3) float64 vertices, (F, 3) int32
    triangles).

    A five- to eight-sided outline between two flat, nearly parallel faces (z), thickness SLAB_THICKNESS_RANGE of
    the length but never under MIN_SMALLEST_EXTENT_M (so slabs shorter than ~0.23 m are thicker than that), its rims
    chipped by two to five bevels.
    """
    _check_size("make_slab_rock", size_m)
    middle = np.clip(size_m * rng.uniform(0.6, 0.95), opening_m + MIDDLE_EXTENT_OVER_OPENING_M, size_m)
    thickness = np.clip(size_m * rng.uniform(*SLAB_THICKNESS_RANGE), MIN_SMALLEST_EXTENT_M, middle)
    # Sides spread around the outline, each within 0.3 of its even spacing, so the outline is closed.
    n_sides = int(rng.integers(5, 9))
    angles = 2 * np.pi * (np.arange(n_sides) + rng.uniform(-0.3, 0.3, n_sides)) / n_sides + rng.uniform(0, 2 * np.pi)
    sides = np.column_stack([np.cos(angles), np.sin(angles), np.zeros(n_sides)])
    faces = np.column_stack([rng.normal(0.0, SLAB_FACE_TILT_RAD, (2, 2)), [1.0, -1.0]])
    # The outline's radius is ~1 and the faces are in proportion, so the per-axis scaling to the extents is nearly
    # uniform in z and keeps the faces' small tilts small.
    normals = np.concatenate([sides, faces])
    offsets = np.concatenate([rng.uniform(0.85, 1.0, n_sides), np.full(2, thickness / size_m)])
    # Bevels: planes 30-60 deg from the faces, on either face's rim, each taking 3-12 % of the width along it.
    n_chips = int(rng.integers(2, 6))
    heading = rng.uniform(0, 2 * np.pi, n_chips)
    rise = rng.uniform(np.pi / 6, np.pi / 3, n_chips) * rng.choice([-1.0, 1.0], n_chips)
    chips = np.column_stack([np.cos(heading) * np.cos(rise), np.sin(heading) * np.cos(rise), np.sin(rise)])
    normals, offsets = _cut(normals, offsets, chips, rng.uniform(0.03, 0.12, n_chips))
    return _polytope_rock(normals, offsets, np.array([size_m, middle, thickness]))


ROCK_FAMILIES: dict[str, RockMaker] = {"rounded": make_rock, "blocky": make_blocky_rock, "slab": make_slab_rock}


def check_rock_family(family: str) -> str:
    """`family` if it names a procedural family; else ConfigError (a ValueError) listing the valid ones."""
    if family not in ROCK_FAMILIES:
        raise ConfigError(f"unknown rock family {family!r}; valid: {', '.join(ROCK_FAMILIES)}")
    return family


@cache
def _load_rock_mesh(path: Path, stamp: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The mesh file `path` (`stamp`: its mtime and size, so that an edited file is read again) normalised: longest
    extent 1, centre of mass at the origin, axes along its principal axes of inertia sorted by extent, longest first
    -> ((V, 3) float64 vertices, (F, 3) int32 triangles), read-only (cached)."""
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as e:  # trimesh raises whatever its format's parser raises
        raise ConfigError(f"rock mesh {path}: cannot be read: {e}") from e
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ConfigError(f"rock mesh {path}: holds no triangles")
    if mesh.is_watertight:
        mesh.fix_normals()  # consistent, outward winding
    else:
        log.warning("rock mesh %s is not watertight: its convex hull is used", path)
        mesh = mesh.convex_hull
    if not mesh.volume > 0:
        raise ConfigError(f"rock mesh {path}: encloses no volume")
    vertices = mesh.vertices - mesh.center_mass
    axes = mesh.principal_inertia_vectors  # (3, 3), one axis per row
    R = axes[np.argsort(-np.ptp(vertices @ axes.T, axis=0))]
    R[2] *= np.sign(np.linalg.det(R))  # a rotation, so the winding stays outward
    vertices = vertices @ R.T
    vertices /= np.ptp(vertices, axis=0)[0]
    triangles = np.asarray(mesh.faces, dtype=np.int32)
    vertices.flags.writeable = triangles.flags.writeable = False
    return vertices, triangles


class MeshRocks:
    """Rocks from the STL, OBJ and PLY files of a folder (other files are ignored), as a `RockMaker`: each rock is a
    file drawn with the rng from the sorted list, its centre of mass at the origin and its axes along its principal
    axes (longest extent first), scaled uniformly to longest extent `size_m`.

    A file keeps its shape: where that scale would leave its middle extent under opening_m +
    MIDDLE_EXTENT_OVER_OPENING_M or its smallest under MIN_SMALLEST_EXTENT_M (it could fall through the grate), it
    is scaled up just enough instead, so the rock is longer than `size_m`; a file so elongated or flat that this
    takes it past the largest rock size (ROCK_SIZE_RANGE_M) is rejected, naming it. A mesh that is not watertight is
    replaced by its convex hull, with a warning; an unreadable file raises ConfigError naming it. Files are read
    once per process (and again when changed).
    """

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise ConfigError(f"rock meshes {self.folder}: not a folder")
        self.paths = sorted(p for p in self.folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES and p.is_file())
        if not self.paths:
            raise ConfigError(f"rock meshes {self.folder}: no {', '.join(MESH_SUFFIXES)} files")
        self.meshes = [_load_rock_mesh(p, (p.stat().st_mtime_ns, p.stat().st_size)) for p in self.paths]

    def __call__(self, rng: np.random.Generator, size_m: float, opening_m: float) -> tuple[np.ndarray, np.ndarray]:
        _check_size("MeshRocks", size_m)
        # Every file is checked, not only the drawn one, so that a bad file fails every seed alike.
        floors = np.array([opening_m + MIDDLE_EXTENT_OVER_OPENING_M, MIN_SMALLEST_EXTENT_M])
        least_scales = [np.max(floors / np.ptp(v, axis=0)[1:]) for v, _ in self.meshes]
        for path, scale in zip(self.paths, least_scales, strict=True):
            if scale > ROCK_SIZE_RANGE_M[1]:
                raise ConfigError(
                    f"rock mesh {path}: too elongated or flat: to keep its middle extent >= {floors[0]:.3f} m and "
                    f"its smallest >= {floors[1]:.3f} m on this grate it would be {scale:.2f} m long, over the "
                    f"largest rock size {ROCK_SIZE_RANGE_M[1]} m"
                )
        i = int(rng.integers(len(self.meshes)))
        vertices, triangles = self.meshes[i]
        return _finish(vertices * max(size_m, least_scales[i]), triangles)


def rock_maker(family: str = "rounded", meshes: Path | None = None) -> RockMaker:
    """The rocks of a scene: from the mesh files of the folder `meshes` when given (`MeshRocks`; `family` is then
    unused), else of the procedural `family` (`ROCK_FAMILIES`)."""
    if meshes is not None:
        return MeshRocks(meshes)
    return ROCK_FAMILIES[check_rock_family(family)]


def collision_hull(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) rock vertices -> the convex hull physics collides with: ((H, 3) vertices, (G, 3) int32 triangles)."""
    hull = trimesh.convex.convex_hull(vertices)
    return np.asarray(hull.vertices, dtype=np.float64), np.asarray(hull.faces, dtype=np.int32)


def rock_appearance(rng: np.random.Generator) -> RockAppearance:
    """A varied grey or brown albedo and texture, so that rocks do not share one colour to threshold on."""
    base = np.array(_ROCK_PALETTE[int(rng.integers(len(_ROCK_PALETTE)))])
    albedo = np.clip(base * rng.uniform(0.8, 1.2) + rng.normal(0.0, 0.02, 3), 0.05, 0.9)
    return RockAppearance(
        albedo=(float(albedo[0]), float(albedo[1]), float(albedo[2])),
        texture_scale_m=float(rng.uniform(0.01, 0.05)),
        texture_strength=float(rng.uniform(0.2, 0.6)),
    )
