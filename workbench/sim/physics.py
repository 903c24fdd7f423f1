"""Rocks dropped on the grate with MuJoCo until they rest, touching and leaning on each other as on a real grizzly.

Each rock is a free body colliding with the convex hull of its render mesh (see `workbench.sim.rocks`); the grate
collides as exactly the boxes it is rendered from (`world.grate_boxes`). Deterministic for a given (n_rocks, seed,
grate, rock maker).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from pipeline.frames import RockTruth
from pipeline.geometry import make_T, transform_points
from pipeline.o3d import o3d
from pipeline.rig import GrateSpec
from workbench.sim.rocks import RockMaker, collision_hull, make_rock, rock_appearance
from workbench.sim.scene import SceneMesh, SurfaceKind
from workbench.sim.world import box_sdf, grate_boxes

ROCK_DENSITY_KG_M3 = 2600.0
DROP_SIZE_RANGE_M = (0.16, 0.45)  # inside the rock range: seven rocks near 0.5 m crowd the grate until some roll off
# (sliding, torsional, rolling [m]) as MuJoCo takes them. The rolling term stands in for the corners and roughness
# that stop a real rock from rolling on bars; without it the smooth-ish hulls roll off the grate far too often.
ROCK_FRICTION = (0.8, 0.01, 0.01)
STEEL_FRICTION = (0.6, 0.01, 0.01)
TIMESTEP_S = 0.002
CHECK_EVERY_S = 0.05
MIN_SIM_S = 0.5  # after the last release: that rock, released at rest, must first fall
MAX_SIM_S = 8.0  # a layout still moving by then is dropped again
REST_HOLD_S = 0.3  # below both thresholds this long: a rock at the top of a bounce is slow only for an instant
REST_SPEED_M_S = 0.005
REST_SPIN_RAD_S = 0.05
MAX_ATTEMPTS = 30
DROP_CLEARANCE_M = 0.02
FOOTPRINT_MARGIN_M = 0.05  # rocks are dropped this far inside the footprint, so few roll over the edge
DUMP_REACH_M = 0.2  # how far from the grate centre a dump lands: a pile there has room to spread before the edge
# Rocks arrive one after another, as they slide off a truck bed: the next is released once those before have landed
# (the pile slower than this), so it is dropped just clear of the pile rather than of rocks still in the air.
RELEASE_SPEED_M_S = 0.2
RELEASE_MIN_GAP_S = 0.1
LEAN_SPACING = (0.45, 0.8)  # drop spot's distance to the rock it is aimed at, over the sum of their bounding radii
# Aimed at the side of a rock that faces the grate centre: one landing on the outer side rolls off down the pile.
LEAN_HALF_ANGLE_RAD = np.pi / 2
# A rock stood on its end leans toward its neighbour by this much, so that it tips onto that rock's flank; it is set
# down this far from the rocks about it, searched in steps of this.
ON_END_LEAN_RAD = (np.radians(5.0), np.radians(25.0))
ON_END_GAP_M = 0.01
ON_END_STEP_M = 0.01
PARK_XY_M = (100.0, 0.0)  # rocks not yet released wait here, far from anything they could touch


class UnsettledLayoutError(RuntimeError):
    """No drop of a seed's rocks came to rest on the grate within MAX_ATTEMPTS: the seed has no scene."""


@dataclass(frozen=True, eq=False)
class SettledRock:
    """A rock at rest on the grate, with its appearance."""

    rock_id: int  # >= 1
    vertices_rock: np.ndarray  # (V, 3) float64 render mesh in the rock frame (origin at the centre of mass)
    triangles: np.ndarray  # (F, 3) int32
    T_base_rock: np.ndarray  # (4, 4) resting pose
    albedo: tuple[float, float, float]
    texture_scale_m: float
    texture_strength: float

    def vertices_base(self) -> np.ndarray:
        """(V, 3) render mesh vertices in the base frame."""
        return transform_points(self.T_base_rock, self.vertices_rock)

    def scene_mesh(self) -> SceneMesh:
        return SceneMesh(
            name=f"rock_{self.rock_id}",
            kind=SurfaceKind.ROCK,
            vertices=self.vertices_base(),
            triangles=self.triangles,
            albedo=self.albedo,
            instance_id=self.rock_id,
            texture_scale_m=self.texture_scale_m,
            texture_strength=self.texture_strength,
        )

    def truth(self) -> RockTruth:
        return RockTruth(self.rock_id, self.vertices_rock, self.triangles, self.T_base_rock)


def mjcf_floats(a: np.ndarray) -> str:
    """An array as MJCF's space-separated numbers."""
    return " ".join(f"{x:.9g}" for x in np.asarray(a).ravel())


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation about z -> (4,) MuJoCo quaternion (w, x, y, z)."""
    yaw = np.arctan2(R[1, 0], R[0, 0])
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def rocks_and_grate_mjcf(
    hulls: list[tuple[np.ndarray, np.ndarray]],
    grate: GrateSpec,
    floor_z_base: float = 0.0,
    rock_density_kg_m3: float = ROCK_DENSITY_KG_M3,
    rock_friction: float = ROCK_FRICTION[0],
    steel_friction: float | None = None,
) -> tuple[str, str, str]:
    """MJCF fragments (mesh assets, grate box geoms, rock bodies) of the rocks as free bodies colliding as their hulls
    (body, joint and geom "rock<i>") and the grate as its boxes: shared by the settling and the pressing scenes.

    MuJoCo gives a contact the larger friction of its two geoms, so rock on steel slides at `rock_friction` unless
    `steel_friction` is given: then the bars take priority and their value holds for rock on steel."""
    centres, halves, R = grate_boxes(grate, floor_z_base)
    if steel_friction is None:
        steel = f'friction="{mjcf_floats(STEEL_FRICTION)}"'
    else:
        steel = f'friction="{mjcf_floats((steel_friction, *STEEL_FRICTION[1:]))}" priority="1"'
    turned = "" if np.array_equal(R, np.eye(3)) else f' quat="{mjcf_floats(_quat_wxyz(R))}"'
    assets = "\n".join(
        f'    <mesh name="rock{i}" vertex="{mjcf_floats(v)}" face="{mjcf_floats(f)}" inertia="exact"/>'
        for i, (v, f) in enumerate(hulls)
    )
    boxes = "\n".join(
        f'    <geom type="box" pos="{mjcf_floats(c)}"{turned} size="{mjcf_floats(h)}" {steel}/>'
        for c, h in zip(centres, halves, strict=True)
    )
    bodies = "\n".join(
        f'    <body name="rock{i}"><freejoint name="rock{i}"/>'
        f'<geom name="rock{i}" type="mesh" mesh="rock{i}" density="{rock_density_kg_m3:.9g}" '
        f'friction="{mjcf_floats((rock_friction, *ROCK_FRICTION[1:]))}"/></body>'
        for i in range(len(hulls))
    )
    return assets, boxes, bodies


def floor_geom(floor_z_base: float) -> str:
    """The floor plane's MJCF geom (at the base frame's z = 0 unless the machine stands above or below it)."""
    pos = "" if floor_z_base == 0.0 else f' pos="0 0 {floor_z_base:.9g}"'
    return f'<geom type="plane"{pos} size="10 10 0.1"/>'


def _mjcf(hulls: list[tuple[np.ndarray, np.ndarray]], grate: GrateSpec, floor_z_base: float) -> str:
    assets, boxes, bodies = rocks_and_grate_mjcf(hulls, grate, floor_z_base)
    return f"""<mujoco model="grizzly_rocks">
  <option timestep="{TIMESTEP_S}" integrator="implicitfast"/>
  <default><geom condim="6"/></default>
  <asset>
{assets}
  </asset>
  <worldbody>
    {floor_geom(floor_z_base)}
{boxes}
{bodies}
  </worldbody>
</mujoco>"""


def _random_quat(rng: np.random.Generator) -> np.ndarray:
    """(4,) uniformly random unit quaternion (w, x, y, z)."""
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _on_end_rotation(rng: np.random.Generator, toward_xy: np.ndarray) -> Rotation:
    """R_base_rock that stands a rock on its end: its longest axis (the rock frame's x, by the rock makers' contract)
    leaning ON_END_LEAN_RAD from vertical, its top toward `toward_xy` (a direction in the base xy plane), turned at
    random about that axis."""
    toward = np.array([*toward_xy, 0.0]) / np.linalg.norm(toward_xy)
    upright = Rotation.from_euler("y", -90.0, degrees=True)  # rock x -> base z
    lean = Rotation.from_rotvec(np.cross([0.0, 0.0, 1.0], toward) * rng.uniform(*ON_END_LEAN_RAD))
    return lean * upright * Rotation.from_euler("x", rng.uniform(0.0, 2 * np.pi))


def _inside(points: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """(N,) whether each of (N, 3) points lies inside the convex hull of facet planes (F, 4) (n . x + d <= 0)."""
    return (points @ planes[:, :3].T + planes[:, 3] <= 0.0).all(axis=1)


def _set_on_end(
    rng: np.random.Generator, placed_base: list[np.ndarray], hull_rock: np.ndarray, grate: GrateSpec
) -> np.ndarray | None:
    """(7,) a free joint's qpos that stands a rock (its hull's (H, 3) vertices in its frame) on its end on the grate
    beside one of the rocks resting there (each its (N, 3) hull vertices in the base frame), leaning toward it, as
    near as it stands without touching any, so that it tips onto it; None without rocks or without room."""
    if not placed_base:
        return None
    centre, axes = _grate_centre_and_axes(grate)
    j = int(rng.integers(len(placed_base)))
    neighbour_xy = placed_base[j][:, :2].mean(axis=0)
    inward = centre[:2] - neighbour_xy
    angle = np.arctan2(inward[1], inward[0]) + rng.uniform(-LEAN_HALF_ANGLE_RAD, LEAN_HALF_ANGLE_RAD)
    away = np.array([np.cos(angle), np.sin(angle)])
    rotation = _on_end_rotation(rng, -away)
    hull_turned = rotation.apply(hull_rock)
    height = centre[2] - hull_turned[:, 2].min() + DROP_CLEARANCE_M
    clear = hull_turned * (1.0 + ON_END_GAP_M / np.linalg.norm(hull_rock, axis=1).max())
    clear_planes = ConvexHull(clear).equations
    placed_planes = [ConvexHull(h).equations for h in placed_base]
    reach = grate.size_m / 2 - np.linalg.norm(hull_turned[:, :2], axis=1).max()
    for d in np.arange(0.0, grate.size_m, ON_END_STEP_M):
        xy = neighbour_xy + d * away
        if np.abs(axes.T @ (xy - centre[:2])).max() > reach:
            return None
        position = np.array([*xy, height])
        # Hulls of many vertices set down side by side: one's vertex inside the other is how they would meet.
        if not any(
            _inside(clear + position, planes).any() or _inside(hull - position, clear_planes).any()
            for hull, planes in zip(placed_base, placed_planes, strict=True)
        ):
            return np.concatenate([position, rotation.as_quat(scalar_first=True)])
    return None


def _grate_centre_and_axes(grate: GrateSpec) -> tuple[np.ndarray, np.ndarray]:
    """((3,) the grate's top centre, (2, 2) its x and y axes as columns) in the base frame."""
    T = np.asarray(grate.T_base_grizzly, np.float64)
    return T[:3, 3], T[:2, :2]


def _drop_spot(
    rng: np.random.Generator, positions: np.ndarray, radii: np.ndarray, r: float, grate: GrateSpec
) -> np.ndarray:
    """(3,) where a rock of bounding radius r is released, given the (K, 3) centres of the K rocks released before.

    The first lands near a dump centre; each later one is aimed beside a random earlier rock, close enough that their
    bounding spheres overlap sideways, so it lands on that rock's flank and comes to rest against or on it.
    """
    centre, axes = _grate_centre_and_axes(grate)
    reach = max(grate.size_m / 2 - r - FOOTPRINT_MARGIN_M, 0.05)
    if len(positions) == 0:
        xy = centre[:2] + rng.uniform(-DUMP_REACH_M, DUMP_REACH_M, 2)
    else:
        j = rng.integers(len(positions))
        inward = centre[:2] - positions[j, :2]
        angle = np.arctan2(inward[1], inward[0]) + rng.uniform(-LEAN_HALF_ANGLE_RAD, LEAN_HALF_ANGLE_RAD)
        xy = positions[j, :2] + rng.uniform(*LEAN_SPACING) * (radii[j] + r) * np.array([np.cos(angle), np.sin(angle)])
    # Inside the footprint, along the grate's own axes (for a grate along the base's: exactly the base-frame clip).
    xy = centre[:2] + axes @ np.clip(axes.T @ (xy - centre[:2]), -reach, reach)
    # Just clear of every bounding sphere below: a rock dropped from higher hits the flank hard and bounces away.
    touching = radii[: len(positions)] + r
    d = np.linalg.norm(positions[:, :2] - xy, axis=1)
    lift = np.sqrt(np.maximum(touching**2 - d**2, 0.0))
    z = np.max([centre[2] + r, *(positions[:, 2] + lift)]) + DROP_CLEARANCE_M
    return np.array([*xy, z])


def _grate_local(points_base: np.ndarray, grate: GrateSpec) -> np.ndarray:
    """(N, 3) base-frame points relative to the grate's top centre, in its axes (z up)."""
    centre, axes = _grate_centre_and_axes(grate)
    d = points_base - centre
    return np.column_stack([d[:, :2] @ axes, d[:, 2]])


def _simulate(
    model: mujoco.MjModel,
    rng: np.random.Generator,
    radii: np.ndarray,
    hulls_rock: list[np.ndarray],
    grate: GrateSpec,
    on_end: int,
) -> tuple[np.ndarray, bool]:
    """Dump the rocks one by one -> ((R, 4, 4) final poses T_base_rock, whether every rock came to rest); the last
    `on_end` are stood on their ends instead (`_set_on_end`; dumped where there is no room). `hulls_rock`: each
    rock's collision hull vertices in its frame.

    A rock is released once those before it have landed, at a spot chosen from where they lie, so it is aimed at the
    pile as it stands; rocks not yet released are held still, far away.
    """
    data = mujoco.MjData(model)
    n = model.nbody - 1
    qpos = data.qpos.reshape(n, 7)
    qvel = data.qvel.reshape(n, 6)
    parked = np.array([[PARK_XY_M[0] + 2.0 * i, PARK_XY_M[1], 10.0, 1.0, 0.0, 0.0, 0.0] for i in range(n)])
    steps = round(CHECK_EVERY_S / TIMESTEP_S)
    released = 0
    released_at = -np.inf
    still_s = 0.0
    while data.time < MAX_SIM_S and still_s < REST_HOLD_S:
        speed = np.linalg.norm(qvel[:released, :3], axis=1).max(initial=0.0)
        if released < n and speed < RELEASE_SPEED_M_S and data.time >= released_at + RELEASE_MIN_GAP_S:
            start = None
            if released >= n - on_end:
                placed_base = [
                    hulls_rock[b] @ data.xmat[b + 1].reshape(3, 3).T + data.xpos[b + 1] for b in range(released)
                ]
                start = _set_on_end(rng, placed_base, hulls_rock[released], grate)
            if start is None:
                spot = _drop_spot(rng, qpos[:released, :3], radii, radii[released], grate)
                start = np.concatenate([spot, _random_quat(rng)])
            qpos[released] = start
            released += 1
            released_at = data.time
        # Reset every check: left alone, the waiting rocks would fall all the while.
        qpos[released:] = parked[released:]
        qvel[released:] = 0.0
        mujoco.mj_step(model, data, nstep=steps)
        centres = _grate_local(qpos[:released, :3], grate)
        if np.any(np.abs(centres[:, :2]).max(axis=1) > grate.size_m / 2) or np.any(centres[:, 2] < -grate.bar_height_m):
            break  # a rock whose centre left the grate is off it: no need to wait for the rest
        slow = np.linalg.norm(qvel[:released, :3], axis=1).max() < REST_SPEED_M_S
        slow &= np.linalg.norm(qvel[:released, 3:], axis=1).max() < REST_SPIN_RAD_S
        landed = released == n and data.time >= released_at + MIN_SIM_S
        still_s = still_s + CHECK_EVERY_S if slow and landed else 0.0
    poses = np.stack([make_T(data.xmat[b].reshape(3, 3), data.xpos[b]) for b in range(1, n + 1)])
    return poses, still_s >= REST_HOLD_S


def _on_grate(vertices_base: np.ndarray, grate: GrateSpec) -> bool:
    """Inside the footprint, and no deeper in an opening than the bars are tall: corners sink in, rocks do not pass."""
    local = _grate_local(vertices_base, grate)
    inside = np.abs(local[:, :2]).max() <= grate.size_m / 2
    return bool(inside and local[:, 2].min() > -grate.bar_height_m)


def settle_rocks(
    n_rocks: int,
    seed: int,
    grate: GrateSpec,
    floor_z_base: float = 0.0,
    make: RockMaker = make_rock,
    on_end: int = 0,
) -> list[SettledRock]:
    """`n_rocks` random rocks made by `make` (default: the rounded family; see `workbench.sim.rocks.rock_maker`)
    dropped on `grate` (the floor at `floor_z_base`) and simulated until they rest; rock ids 1..n_rocks.

    The last `on_end` rocks are stood on their ends beside the pile, leaning toward a rock there, where most stay
    upright or come to rest against it: layouts of standing and leaning rocks, which a dump rarely makes.

    A layout where a rock rolls off, falls into an opening or does not come to rest is dropped again from new random
    poses (same rocks), drawn from the same seeded generator, so the result stays deterministic.
    """
    if n_rocks < 0:
        raise ValueError(f"settle_rocks: n_rocks must be >= 0, got {n_rocks}")
    if not 0 <= on_end <= n_rocks:
        raise ValueError(f"settle_rocks: on_end must be between 0 and n_rocks ({n_rocks}), got {on_end}")
    if n_rocks == 0:
        return []
    rng = np.random.default_rng(seed)
    meshes = [make(rng, float(rng.uniform(*DROP_SIZE_RANGE_M)), grate.opening_m) for _ in range(n_rocks)]
    looks = [rock_appearance(rng) for _ in range(n_rocks)]
    hulls = [collision_hull(v) for v, _ in meshes]
    model = mujoco.MjModel.from_xml_string(_mjcf(hulls, grate, floor_z_base))
    radii = np.array([np.linalg.norm(v, axis=1).max() for v, _ in meshes])
    for _ in range(MAX_ATTEMPTS):
        poses, at_rest = _simulate(model, rng, radii, [h for h, _ in hulls], grate, on_end)
        if at_rest and all(_on_grate(transform_points(T, v), grate) for T, (v, _) in zip(poses, meshes, strict=True)):
            return [
                SettledRock(i + 1, v, f, T, look.albedo, look.texture_scale_m, look.texture_strength)
                for i, ((v, f), T, look) in enumerate(zip(meshes, poses, looks, strict=True))
            ]
    raise UnsettledLayoutError(
        f"settle_rocks: no resting layout for {n_rocks} rocks (seed {seed}) in {MAX_ATTEMPTS} drops"
    )


def settle_report(rocks: list[SettledRock], grate: GrateSpec, contact_m: float = 0.005) -> dict:
    """Checks of a settled layout, measured on the render meshes (vertices against the other surfaces).

    Per rock: the deepest penetration into the grate or another rock, the gap to the nearest support (grate or
    rock), the lowest point relative to the grate top (negative where a corner sinks into an opening), and whether
    it lies inside the footprint. A rock-rock pair closer than
    `contact_m` counts as touching.
    """
    centres, halves, R = grate_boxes(grate)
    verts = [r.vertices_base() for r in rocks]
    scenes = []
    for r, v in zip(rocks, verts, strict=True):
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(v.astype(np.float32), r.triangles.astype(np.uint32))
        scenes.append(scene)
    n = len(rocks)
    centres_base = np.array([r.T_base_rock[:3, 3] for r in rocks]).reshape(n, 3)
    radii = np.array([np.linalg.norm(r.vertices_rock, axis=1).max() for r in rocks])
    signed = np.full((n, n), np.inf)  # signed[i, j]: min signed distance of rock i's vertices to rock j's mesh
    for i in range(n):
        for j in range(n):
            # Bounding spheres apart by more than the contact distance cannot touch: skip the exact query.
            if i != j and np.linalg.norm(centres_base[i] - centres_base[j]) < radii[i] + radii[j] + contact_m:
                query = o3d.core.Tensor(verts[i].astype(np.float32))
                signed[i, j] = scenes[j].compute_signed_distance(query).numpy().min()
    pair = np.minimum(signed, signed.T)
    per_rock = []
    for i, v in enumerate(verts):
        to_grate = box_sdf(v @ R, centres @ R, halves).min()  # in the boxes' axes
        others = pair[i].min()
        per_rock.append(
            {
                "rock_id": rocks[i].rock_id,
                "penetration_mm": float(1e3 * max(0.0, -to_grate, -others)),
                "support_gap_mm": float(1e3 * max(0.0, min(to_grate, others))),
                "lowest_above_top_mm": float(1e3 * _grate_local(v, grate)[:, 2].min()),
                "inside_footprint": bool(np.abs(_grate_local(v, grate)[:, :2]).max() <= grate.size_m / 2),
            }
        )
    return {
        "n_rocks": n,
        "max_penetration_mm": max((r["penetration_mm"] for r in per_rock), default=0.0),
        "max_support_gap_mm": max((r["support_gap_mm"] for r in per_rock), default=0.0),
        "min_lowest_above_top_mm": min((r["lowest_above_top_mm"] for r in per_rock), default=0.0),
        "all_inside_footprint": all(r["inside_footprint"] for r in per_rock),
        "n_touching_pairs": int(np.triu(pair < contact_m, 1).sum()),
        "rocks": per_rock,
    }
