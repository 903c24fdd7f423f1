"""The static world of a rig: the floor and the steel grate ("grizzly"), as render meshes and as the boxes physics
collides with.

The grate is a union of boxes (bars, perimeter frame, legs) laid out from the rig's grate (size, bar width and height,
opening). `grate_boxes` is the single description: the render mesh is their exact boolean union and MuJoCo gets the
same boxes as collision geoms, so what the cameras see and what the rocks rest on cannot drift apart.
"""

from __future__ import annotations

import manifold3d
import numpy as np

from pipeline.geometry import transform_points
from pipeline.rig import GrateSpec, Rig
from workbench.sim.scene import SceneMesh, SurfaceKind

MIN_FRAME_WIDTH_BARS = 2  # the perimeter frame is at least this many bar widths wide
FRAME_HEIGHT_M = 0.12  # deeper than the bars, as a perimeter beam carrying them
LEG_WIDTH_M = 0.10

FLOOR_SIZE_M = 8.0  # covers the machine, the grate and what the cameras see of the floor
FLOOR_CENTRE_TOWARDS_GRATE = 0.75
FLOOR_THICKNESS_M = 0.1

GRATE_ALBEDO = (0.33, 0.32, 0.31)  # worn steel, slightly warm from rust and rock dust
FLOOR_ALBEDO = (0.52, 0.51, 0.48)  # concrete


def grate_layout(grate: GrateSpec) -> tuple[int, float]:
    """(openings per direction, perimeter frame width [m]): as many openings of the rig's size, bars between them,
    as fit inside a frame at least MIN_FRAME_WIDTH_BARS bars wide; the frame takes the rest of the side."""
    pitch = grate.opening_m + grate.bar_width_m
    n = int((grate.size_m - 2 * MIN_FRAME_WIDTH_BARS * grate.bar_width_m + grate.bar_width_m) // pitch)
    return n, (grate.size_m - n * grate.opening_m - (n - 1) * grate.bar_width_m) / 2


def bar_centres_m(grate: GrateSpec) -> np.ndarray:
    """(openings - 1,) centre offsets of the inner bars from the grate centre, the same along x and y."""
    n, frame_width = grate_layout(grate)
    inner_half = grate.size_m / 2 - frame_width
    pitch = grate.opening_m + grate.bar_width_m
    return -inner_half + grate.opening_m + grate.bar_width_m / 2 + pitch * np.arange(n - 1)


def grate_boxes(grate: GrateSpec, floor_z_base: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """((B, 3) centres in the base frame, (B, 3) half-sizes, (3, 3) R_base_box of every box) of the grate's boxes:
    bars, frame, and legs down to the floor at height `floor_z_base`. Level grates only (z up, turned about z)."""
    T = np.asarray(grate.T_base_grizzly, np.float64)
    R = T[:3, :3]
    if not np.allclose(R[:, 2], [0.0, 0.0, 1.0], atol=1e-9):
        raise ValueError("the simulator builds level grates only: T_base_grizzly's z axis must be the base's")
    cx, cy, top = T[:3, 3]
    axis_aligned = np.array_equal(R, np.eye(3))
    _, frame_width = grate_layout(grate)
    half = grate.size_m / 2
    bar_z = top - grate.bar_height_m / 2
    bar_len_half = half - frame_width / 2  # bars end inside the frame so the union has no seams
    offsets, zs, halves = [], [], []  # box centres as (dx, dy) in the grate's axes and z in the base frame
    for offset in bar_centres_m(grate):
        offsets += [(0.0, offset), (offset, 0.0)]
        zs += [bar_z, bar_z]
        halves += [
            (bar_len_half, grate.bar_width_m / 2, grate.bar_height_m / 2),
            (grate.bar_width_m / 2, bar_len_half, grate.bar_height_m / 2),
        ]
    frame_z = top - FRAME_HEIGHT_M / 2
    side = half - frame_width / 2
    for sign in (-1.0, 1.0):
        offsets += [(0.0, sign * side), (sign * side, 0.0)]
        zs += [frame_z, frame_z]
        halves += [(half, frame_width / 2, FRAME_HEIGHT_M / 2), (frame_width / 2, half, FRAME_HEIGHT_M / 2)]
    leg_top = top - FRAME_HEIGHT_M
    leg_offset = half - LEG_WIDTH_M / 2
    for sx in (-1.0, 1.0):
        for sy in (-1.0, 1.0):
            offsets.append((sx * leg_offset, sy * leg_offset))
            zs.append((leg_top + floor_z_base) / 2)
            halves.append((LEG_WIDTH_M / 2, LEG_WIDTH_M / 2, (leg_top - floor_z_base) / 2))
    d = np.array(offsets, dtype=np.float64)
    # Axis-aligned, the centres are c + d exactly (the settled layouts depend on the boxes to the last bit).
    xy = np.array([cx, cy]) + (d if axis_aligned else d @ R[:2, :2].T)
    centres = np.column_stack([xy, np.array(zs, dtype=np.float64)])
    return centres, np.array(halves, dtype=np.float64), R.copy()


def box_sdf(points: np.ndarray, centres: np.ndarray, halves: np.ndarray) -> np.ndarray:
    """(N, 3) points, (B, 3) box centres and half-sizes -> (N, B) signed distances (negative inside)."""
    q = np.abs(points[:, None, :] - centres[None]) - halves[None]
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(q.max(axis=-1), 0.0)
    return outside + inside


def _union_of_boxes(
    centres: np.ndarray, halves: np.ndarray, R: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Exact boolean union of boxes (their axes R's columns; default the frame's) -> ((V, 3) float64 vertices,
    (F, 3) int32 triangles), watertight."""
    if R is not None and not np.array_equal(R, np.eye(3)):
        local = _union_of_boxes(centres @ R, halves)  # built in the boxes' axes, then turned
        return local[0] @ R.T, local[1]
    parts = [
        manifold3d.Manifold.cube(tuple(2 * h), center=True).translate(tuple(c))
        for c, h in zip(centres, halves, strict=True)
    ]
    mesh = manifold3d.Manifold.batch_boolean(parts, manifold3d.OpType.Add).to_mesh64()
    return np.asarray(mesh.vert_properties[:, :3], dtype=np.float64), np.asarray(mesh.tri_verts, dtype=np.int32)


def grate_meshes(grate: GrateSpec, floor_z_base: float = 0.0) -> list[SceneMesh]:
    """The steel grate (bars, frame and legs as one watertight union), kind GRATE, in the base frame."""
    vertices, triangles = _union_of_boxes(*grate_boxes(grate, floor_z_base))
    return [
        SceneMesh(
            name="grate",
            kind=SurfaceKind.GRATE,
            vertices=vertices,
            triangles=triangles,
            albedo=GRATE_ALBEDO,
            texture_scale_m=0.02,
            texture_strength=0.35,
        )
    ]


def floor_z_base(rig: Rig) -> float:
    """The floor's height in the base frame, under the grate (the floor is the site's z = 0 plane)."""
    T_base_world = rig.T_base_world
    if not np.allclose(T_base_world[:3, 2], [0.0, 0.0, 1.0], atol=1e-9):
        raise ValueError("the simulator needs a machine standing level: T_world_base's z axis must be the site's")
    return float(T_base_world[2, 3])


def floor_mesh(rig: Rig) -> SceneMesh:
    """A concrete slab whose top face is the site's floor, kind FLOOR, centred `FLOOR_CENTRE_TOWARDS_GRATE` of the
    way from the machine to the grate (it covers both and what the cameras see around the grate)."""
    grate_xy = np.asarray(rig.grate.T_base_grizzly, np.float64)[:2, 3]
    z = floor_z_base(rig)
    half = np.array([FLOOR_SIZE_M / 2, FLOOR_SIZE_M / 2, FLOOR_THICKNESS_M / 2])
    centre = np.array([*(FLOOR_CENTRE_TOWARDS_GRATE * grate_xy), z - FLOOR_THICKNESS_M / 2])
    vertices, triangles = _union_of_boxes(centre[None], half[None])
    return SceneMesh(
        name="floor",
        kind=SurfaceKind.FLOOR,
        vertices=vertices,
        triangles=triangles,
        albedo=FLOOR_ALBEDO,
        texture_scale_m=0.15,
        texture_strength=0.25,
    )


def grate_frame_points(grate: GrateSpec, points_base: np.ndarray) -> np.ndarray:
    """(N, 3) base-frame points in the grizzly frame (the grate's top centre, z up)."""
    return transform_points(np.linalg.inv(np.asarray(grate.T_base_grizzly, np.float64)), points_base)
