"""Procedural rocks: irregular, blocky, 0.15-0.5 m, too large to pass the grate's openings.

A rock is a star-shaped triangle mesh around its centre: the rays of an icosphere are cut by a random convex polytope
(the blocky, faceted look of broken rock) and then pulled INWARD by smooth noise (dents and surface roughness).
Inward only, so that every point of the render mesh lies inside the convex hull of the polytope, and the mesh stays
embedded (each triangle stays in its own cone of rays). Physics collides with the convex hull of the render mesh's
vertices (`collision_hull`): the facets the noise leaves untouched are exactly on that hull, so where a rock rests
on a facet, render and collision surfaces coincide and the rendered rock neither floats nor sinks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import ConvexHull

ROCK_SIZE_RANGE_M = (0.15, 0.5)  # longest extent
# The two largest extents stay this far above the grate's opening, and the smallest is not a slab, so that a rock
# lying on the grate in any orientation cannot pass an opening.
MIDDLE_EXTENT_OVER_OPENING_M = 0.02
MIN_SMALLEST_EXTENT_M = 0.09
ICOSPHERE_SUBDIVISIONS = 4  # 2562 vertices: ~1 cm spacing on a 0.3 m rock, fine for 960x600 at 3 m
DENT_DEPTH = 0.08  # deepest smooth dent, as a fraction of the radius
ROUGHNESS_DEPTH = 0.012  # fine surface roughness, as a fraction of the radius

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


def make_rock(rng: np.random.Generator, size_m: float, opening_m: float) -> tuple[np.ndarray, np.ndarray]:
    """A random rock of longest extent `size_m` that stays on a grate of openings `opening_m` -> ((V, 3) float64
    vertices, (F, 3) int32 triangles).

    The rock frame has its origin at the centre of mass (uniform density) and its axes along the rock's extents,
    longest first: x >= y >= z, with y >= opening_m + MIDDLE_EXTENT_OVER_OPENING_M. The mesh is watertight and
    outward-oriented.
    """
    lo, hi = ROCK_SIZE_RANGE_M
    if not lo <= size_m <= hi:
        raise ValueError(f"make_rock: size_m must be in [{lo}, {hi}] m, got {size_m}")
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
