"""ZED X-like RGB-D rendering by ray casting (Open3D RaycastingScene, headless).

The static scene (floor, grate, rocks) is fixed for a Renderer, so everything about it is cast once per camera in
`__init__`: its depth, ids, shading, sun shadows and left-right stereo occlusions. Per frame only a small scene of
the robot's meshes is built and cast; occlusion by the union of both scenes is the OR of the occlusions by each, so
per frame the renderer only adds tests against the robot scene (and static-scene tests for the robot's own pixels).
Rays that cannot reach the robot are culled with the convex hulls of the robot meshes' projections in the left image,
in the right eye's image and in the sun's orthographic view; static points are bucketed by cell of the latter two
once, so a frame touches only the points in the cells the robot covers. The robot's own pixels test their sun
shadows and right-eye occlusion on a checkerboard (the other half copy a neighbour on the same link), and skip the
static scene where their rays stay above it; depth, masks and ids stay exact.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.geometry import pixel_rays
from pipeline.o3d import o3d
from pipeline.rig import GrateSpec, Rig
from workbench.sim.culling import (
    CellBuckets,
    LightGrid,
    RobotFrame,
    checkerboard_probes,
    grid_cells,
    grid_shape,
    occluded,
    occluded_by_either,
    project,
    raycasting_scene,
    segment_rays,
    shadow_rays,
)
from workbench.sim.scene import SceneMesh, SurfaceKind
from workbench.sim.shading import (
    BACKGROUND_LINEAR_RGB,
    SENSOR_NOISE_SIGMA_8BIT,
    Lighting,
    ProceduralTexture,
    lambert,
    linear_to_srgb_255,
    textured_albedo,
    vignette,
)
from workbench.sim.stereo_noise import StereoNoise, apply_stereo_noise

__all__ = ["CameraRender", "Lighting", "Renderer", "SimCamera", "StereoNoise", "bench_render", "bench_render_scenario"]

_RIGHT_GRID_PX = 4  # cell of the right-eye culling grid
_ABOVE_STATIC_M = 1e-3  # a ray this far above every static vertex cannot hit the static scene, float rounding or not
_NOISE_TABLE_PAD = 64  # sensor noise: a random crop of a (H + pad, W + pad, 3) table, not normals drawn per frame


@dataclass(frozen=True, eq=False)
class SimCamera:
    name: str
    K: np.ndarray  # (3, 3)
    width: int
    height: int
    T_world_cam: np.ndarray  # (4, 4) left-eye optical frame in world
    baseline_m: float = 0.12

    @property
    def right_eye_world(self) -> np.ndarray:
        """(3,) the right eye's centre: +baseline along the left eye's x axis (same orientation, same K)."""
        return self.T_world_cam[:3, 3] + self.baseline_m * self.T_world_cam[:3, 0]


@dataclass(frozen=True, eq=False)
class CameraRender:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth_m: np.ndarray  # (H, W) float32, noisy stereo depth, NaN invalid
    depth_ideal_m: np.ndarray  # (H, W) float32 noise-free z-depth of the full scene (NaN = no hit)
    depth_robot_free_m: np.ndarray  # (H, W) float32 noise-free z-depth of the scene without ROBOT meshes
    robot_mask: np.ndarray  # (H, W) bool, first surface is kind ROBOT
    rock_ids: np.ndarray  # (H, W) int32, instance_id of the first surface if it is a ROCK, else 0


def _facing(normals: np.ndarray, view_dirs: np.ndarray) -> np.ndarray:
    """(N, 3) primitive normals flipped to face the viewer (against the (N, 3) viewing directions)."""
    flip = np.einsum("ij,ij->i", normals, view_dirs) > 0.0
    return np.where(flip[:, None], -normals, normals)


@dataclass
class _StaticView:
    """All that one camera sees of the static scene, cached once (flat pixel index = row * W + col)."""

    rays: np.ndarray  # (H*W, 6) float32 world rays, direction = R K^-1 u~ so that t_hit is the z-depth
    depth_inf: np.ndarray  # (H*W,) float32 static z-depth, inf = no hit (for "closer hit wins")
    depth_nan: np.ndarray  # (H*W,) float32 the same with NaN
    rock_ids: np.ndarray  # (H*W,) int32
    right_occluded: np.ndarray  # (H*W,) bool, static point not seen from the right eye (static occluders)
    lit_rgb: np.ndarray  # (H*W, 3) float32 sRGB in [0, 255], vignetted, with static-on-static shadows
    shadow_rgb: np.ndarray  # (H*W, 3) float32 the same without the sun term
    vignette: np.ndarray  # (H*W,) float32
    sun_buckets: CellBuckets  # over light-grid cells, of the pixels whose static point the sun reaches
    sun_idx: np.ndarray  # (S,) those pixels, in bucket order
    sun_rays: np.ndarray  # (S, 6) float32 their shadow rays
    right_buckets: CellBuckets  # over right-eye grid cells, of the pixels whose static point the right eye sees
    right_idx: np.ndarray  # (Q,) those pixels, in bucket order
    right_rays: np.ndarray  # (Q, 6) float32 their segment rays from the right eye


# One camera's noise-free flat images: depth (NaN = no hit), robot mask, rock ids, right-eye occlusion, sRGB.
_SceneView = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _own_copy(scene: _SceneView) -> _SceneView:
    """`scene` with its own copies of the arrays a CameraRender hands out (depth, robot mask, rock ids), which a
    caller may change; the right-eye occlusion and the sRGB image are only read, so they are shared."""
    depth, robot_mask, rock_ids, right_occluded, rgb = scene
    return depth.copy(), robot_mask.copy(), rock_ids.copy(), right_occluded, rgb


class Renderer:
    """Renders RGB-D frames of fixed static meshes plus per-frame dynamic (robot) meshes, for several cameras."""

    def __init__(
        self,
        cameras: Sequence[SimCamera],
        static_meshes: Sequence[SceneMesh],
        lighting: Lighting,
        noise: StereoNoise = StereoNoise(),  # noqa: B008 -- frozen, so a shared default is safe
    ) -> None:
        if any(m.kind == SurfaceKind.ROBOT for m in static_meshes):
            raise ValueError("Renderer: ROBOT meshes move, pass them to render() as dynamic meshes")
        self.cameras = list(cameras)
        self.lighting = lighting
        self.noise = noise
        self._to_sun = lighting.to_sun.astype(np.float32)
        self._texture = ProceduralTexture()
        self._static_meshes = list(static_meshes)
        self._static_scene = raycasting_scene(static_meshes)
        vertices = [m.vertices for m in static_meshes]
        static_vertices = np.concatenate(vertices) if vertices else np.zeros((0, 3))
        self._light_grid = LightGrid(lighting.to_sun, static_vertices)
        top_z = float(static_vertices[:, 2].max()) if len(static_vertices) else -np.inf
        self._static_ceiling_z = np.float32(top_z + _ABOVE_STATIC_M)
        # A robot link's texture is sampled at its vertices the first time it is seen, so it moves with the link.
        self._robot_texture: dict[tuple[str, int], np.ndarray] = {}
        self._views = [self._cache_static_view(cam) for cam in self.cameras]
        self._last_pose_key: bytes | None = None
        self._held_scene: tuple[bytes, list[_SceneView]] | None = None  # a pose that held, and its noise-free views
        shape = (max(c.height for c in cameras) + _NOISE_TABLE_PAD, max(c.width for c in cameras) + _NOISE_TABLE_PAD)
        table_rng = np.random.default_rng(0x5EED)
        self._sensor_noise = SENSOR_NOISE_SIGMA_8BIT * table_rng.standard_normal((*shape, 3), dtype=np.float32)

    def _static_albedo(self, rows: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(N,) static mesh index, (N, 3) world points -> (N, 3) float32 textured linear albedo."""
        meshes = self._static_meshes
        scale = np.array([m.texture_scale_m for m in meshes], dtype=np.float32)[rows]
        offsets = np.array([self._texture.offset_for(i) for i in range(len(meshes))]).reshape(-1, 3)[rows]
        value = self._texture.sample(points, scale, offsets)
        albedo = np.array([m.albedo for m in meshes], dtype=np.float32).reshape(-1, 3)[rows]
        strength = np.array([m.texture_strength for m in meshes], dtype=np.float32)[rows]
        return textured_albedo(albedo, strength, value)

    def _cache_static_view(self, cam: SimCamera) -> _StaticView:
        n_px = cam.height * cam.width
        dirs = pixel_rays(cam.K, cam.height, cam.width).reshape(-1, 3) @ cam.T_world_cam[:3, :3].T
        rays = np.empty((n_px, 6), dtype=np.float32)
        rays[:, :3], rays[:, 3:] = cam.T_world_cam[:3, 3], dirs
        hit = self._static_scene.cast_rays(o3d.core.Tensor(rays), nthreads=0)
        depth_inf = hit["t_hit"].numpy().astype(np.float32)
        idx = np.flatnonzero(np.isfinite(depth_inf))
        rows = hit["geometry_ids"].numpy()[idx].astype(np.int64)
        points = cam.T_world_cam[:3, 3] + depth_inf[idx, None] * dirs[idx]
        normals = _facing(hit["primitive_normals"].numpy()[idx], dirs[idx])

        # Sun shadows of the static scene on itself; surfaces facing away from the sun shadow themselves.
        n_dot_l = normals @ self._to_sun
        sun_try = np.flatnonzero(n_dot_l > 0.0)
        sun_rays = shadow_rays(points[sun_try], self._to_sun)
        sun_keep = ~occluded(self._static_scene, sun_rays, np.inf)
        lit = np.zeros(len(idx), dtype=bool)
        lit[sun_try[sun_keep]] = True
        sun_pts = sun_try[sun_keep]
        grid = self._light_grid
        sun_buckets = CellBuckets(grid.cells(points[sun_pts]), grid.shape[0] * grid.shape[1])

        # Left-right occlusion: the point must face the right eye and be visible from it.
        eye_r = cam.right_eye_world
        seen = np.flatnonzero(np.einsum("ij,ij->i", normals, eye_r - points) > 0.0)
        right_rays = segment_rays(eye_r, points[seen])
        visible = ~occluded(self._static_scene, right_rays, 1.0)
        seen, right_rays = seen[visible], right_rays[visible]
        right_occluded = np.zeros(n_px, dtype=bool)
        right_occluded[idx] = True
        right_occluded[idx[seen]] = False
        # The right eye has the left eye's orientation, so a static point's z is the same in both eyes (> 0).
        right_shape = grid_shape(cam.height, cam.width, _RIGHT_GRID_PX)
        right_uv = project(cam.K, cam.T_world_cam[:3, :3], eye_r, points[seen])[0]
        right_buckets = CellBuckets(grid_cells(right_uv, _RIGHT_GRID_PX, right_shape), right_shape[0] * right_shape[1])

        vig = vignette(cam.K, cam.height, cam.width)
        lit_rgb = np.broadcast_to(np.asarray(BACKGROUND_LINEAR_RGB, np.float32), (n_px, 3)).copy()
        shadow_rgb = lit_rgb.copy()
        lit_rgb[idx], shadow_rgb[idx] = lambert(self._static_albedo(rows, points), n_dot_l, lit, self.lighting)
        rock_id = np.array([m.instance_id if m.kind == SurfaceKind.ROCK else 0 for m in self._static_meshes], np.int32)
        rock_ids = np.zeros(n_px, dtype=np.int32)
        rock_ids[idx] = rock_id[rows]
        return _StaticView(
            rays=rays,
            depth_inf=depth_inf,
            depth_nan=np.where(np.isfinite(depth_inf), depth_inf, np.nan).astype(np.float32),
            rock_ids=rock_ids,
            right_occluded=right_occluded,
            lit_rgb=linear_to_srgb_255(lit_rgb * vig[:, None]),
            shadow_rgb=linear_to_srgb_255(shadow_rgb * vig[:, None]),
            vignette=vig,
            sun_buckets=sun_buckets,
            sun_idx=idx[sun_pts][sun_buckets.order],
            sun_rays=sun_rays[sun_keep][sun_buckets.order],
            right_buckets=right_buckets,
            right_idx=idx[seen][right_buckets.order],
            right_rays=right_rays[right_buckets.order],
        )

    def render(
        self, dynamic_meshes: Sequence[SceneMesh], rng: np.random.Generator, pose_key: bytes | None = None
    ) -> list[CameraRender]:
        """One CameraRender per camera, in the cameras' order; `rng` drives all noise.

        `pose_key` names the dynamic meshes' pose (the source passes the robot's joint angles). Once a pose has
        held for two calls its noise-free images are kept, and later calls with its key reuse them (`_own_copy`) and
        only draw the noise anew; a moving robot costs nothing extra. A parked hammer makes that the common case:
        casting the robot was most of a rocks-N frame's render (docs/experiments/performance.md).
        """
        dynamic = [m for m in dynamic_meshes if len(m.triangles)]
        if any(m.kind != SurfaceKind.ROBOT for m in dynamic):
            raise ValueError("Renderer.render: dynamic meshes must be ROBOT meshes (static ones go to __init__)")
        if pose_key is not None and self._held_scene is not None and self._held_scene[0] == pose_key:
            scenes = [_own_copy(scene) for scene in self._held_scene[1]]
        else:
            frame = RobotFrame(dynamic, self._vertex_texture(dynamic), self._light_grid) if dynamic else None
            scenes = [self._scene_view(cam, view, frame) for cam, view in zip(self.cameras, self._views, strict=True)]
            held = pose_key is not None and pose_key == self._last_pose_key
            self._held_scene = (pose_key, [_own_copy(s) for s in scenes]) if held else None
        self._last_pose_key = pose_key
        return [
            self._render_view(cam, view, scene, rng)
            for cam, view, scene in zip(self.cameras, self._views, scenes, strict=True)
        ]

    def _vertex_texture(self, meshes: Sequence[SceneMesh]) -> np.ndarray:
        """(sum V,) float32 texture values at the meshes' vertices, sampled once per (name, vertex count)."""
        values = []
        for i, mesh in enumerate(meshes):
            key = (mesh.name, len(mesh.vertices))
            if key not in self._robot_texture:
                n = len(mesh.vertices)
                offset = np.broadcast_to(self._texture.offset_for(len(self._robot_texture) + 1000 + i), (n, 3))
                scale = np.full(n, mesh.texture_scale_m, dtype=np.float32)
                self._robot_texture[key] = self._texture.sample(mesh.vertices, scale, offset)
            values.append(self._robot_texture[key])
        return np.concatenate(values)

    def _scene_view(self, cam: SimCamera, view: _StaticView, frame: RobotFrame | None) -> _SceneView:
        """The noise-free flat per-pixel images of the whole scene: the static view with the robot composited."""
        depth = view.depth_nan.copy()
        robot_mask = np.zeros(cam.height * cam.width, dtype=bool)
        rock_ids = view.rock_ids.copy()
        right_occluded = view.right_occluded.copy()
        rgb = view.lit_rgb.copy()
        if frame is not None:
            self._composite_robot(cam, view, frame, depth, robot_mask, rock_ids, right_occluded, rgb)
        return depth, robot_mask, rock_ids, right_occluded, rgb

    def _render_view(
        self, cam: SimCamera, view: _StaticView, scene: _SceneView, rng: np.random.Generator
    ) -> CameraRender:
        depth, robot_mask, rock_ids, right_occluded, rgb = scene
        shape = (cam.height, cam.width)
        depth_noisy = apply_stereo_noise(
            depth.reshape(shape), right_occluded.reshape(shape), cam.K[0, 0], cam.baseline_m, self.noise, rng
        )
        oy, ox = rng.integers(0, _NOISE_TABLE_PAD, size=2)
        noise = self._sensor_noise[oy : oy + cam.height, ox : ox + cam.width]
        return CameraRender(
            # One pass that adds, rounds and saturates to uint8, where numpy would take four full-image passes.
            rgb=cv2.add(rgb.reshape(*shape, 3), noise, dtype=cv2.CV_8U),
            depth_m=depth_noisy,
            depth_ideal_m=depth.reshape(shape),
            depth_robot_free_m=view.depth_nan.reshape(shape).copy(),
            robot_mask=robot_mask.reshape(shape),
            rock_ids=rock_ids.reshape(shape),
        )

    def _composite_robot(
        self,
        cam: SimCamera,
        view: _StaticView,
        frame: RobotFrame,
        depth: np.ndarray,
        robot_mask: np.ndarray,
        rock_ids: np.ndarray,
        right_occluded: np.ndarray,
        rgb: np.ndarray,
    ) -> None:
        """Casts the robot for one camera and writes it into the flat per-pixel arrays (closer hit wins)."""
        origin = cam.T_world_cam[:3, 3].astype(np.float32)  # keeps the per-pixel arithmetic in float32
        covered = frame.covered(cam.K, cam.T_world_cam[:3, :3], (cam.height, cam.width), origin, 1)
        cast_idx = np.flatnonzero(covered) if covered is not None else np.arange(len(depth))
        hit = frame.scene.cast_rays(o3d.core.Tensor(view.rays[cast_idx]), nthreads=0)
        t = hit["t_hit"].numpy()
        closer = np.flatnonzero(t < view.depth_inf[cast_idx])
        idx, t = cast_idx[closer], t[closer]
        depth[idx] = t
        robot_mask[idx] = True
        rock_ids[idx] = 0

        # The robot's own pixels: shading, sun shadows and right-eye occlusion by both scenes.
        dirs = view.rays[idx, 3:]
        points = origin + t[:, None] * dirs
        normals = _facing(hit["primitive_normals"].numpy()[closer], dirs)
        n_dot_l = normals @ self._to_sun
        geometry_ids = hit["geometry_ids"].numpy()[closer].astype(np.int64)
        lit = np.flatnonzero(n_dot_l > 0.0)
        source = checkerboard_probes(idx[lit], geometry_ids[lit], cam.height, cam.width)
        probe = np.flatnonzero(source == np.arange(len(lit)))
        sun_rays = shadow_rays(points[lit[probe]], self._to_sun)
        # The robot is mostly above every static vertex, where rays going up (or staying up) cannot hit it.
        if self._to_sun[2] >= 0.0:
            may_hit_static = sun_rays[:, 2] <= self._static_ceiling_z
        else:
            may_hit_static = np.ones(len(probe), dtype=bool)
        sun_blocked = np.zeros(len(lit), dtype=bool)
        sun_blocked[probe] = occluded_by_either(self._static_scene, frame.scene, sun_rays, np.inf, may_hit_static)
        sun_visible = np.zeros(len(idx), dtype=bool)
        sun_visible[lit] = ~sun_blocked[source]
        eye_r = cam.right_eye_world.astype(np.float32)
        faces_right = np.flatnonzero(np.einsum("ij,ij->i", normals, eye_r - points) > 0.0)
        source = checkerboard_probes(idx[faces_right], geometry_ids[faces_right], cam.height, cam.width)
        probe = np.flatnonzero(source == np.arange(len(faces_right)))
        right_rays = segment_rays(eye_r, points[faces_right[probe]])
        may_hit_static = np.minimum(eye_r[2], eye_r[2] + right_rays[:, 5]) <= self._static_ceiling_z
        hidden = np.zeros(len(faces_right), dtype=bool)
        hidden[probe] = occluded_by_either(self._static_scene, frame.scene, right_rays, 1.0, may_hit_static)
        right_occluded[idx] = True
        right_occluded[idx[faces_right[~hidden[source]]]] = False
        albedo = frame.albedo_at(
            geometry_ids, hit["primitive_ids"].numpy()[closer], hit["primitive_uvs"].numpy()[closer]
        )
        shaded, _ = lambert(albedo, n_dot_l, sun_visible, self.lighting)
        rgb[idx] = linear_to_srgb_255(shaded * view.vignette[idx, None])

        # Static pixels the robot may shadow or hide from the right eye: only those in cells the robot covers.
        sel = view.sun_buckets.select(frame.light_cells)
        sel = sel[~robot_mask[view.sun_idx[sel]]]
        shadowed = view.sun_idx[sel[occluded(frame.scene, view.sun_rays[sel], np.inf)]]
        rgb[shadowed] = view.shadow_rgb[shadowed]
        sel = view.right_buckets.select(
            frame.covered(cam.K, cam.T_world_cam[:3, :3], (cam.height, cam.width), eye_r, _RIGHT_GRID_PX)
        )
        sel = sel[~robot_mask[view.right_idx[sel]]]
        right_occluded[view.right_idx[sel[occluded(frame.scene, view.right_rays[sel], 1.0)]]] = True


def _legacy_to_scene_mesh(
    mesh: o3d.geometry.TriangleMesh,
    name: str,
    kind: SurfaceKind,
    albedo: tuple[float, float, float],
    instance_id: int = 0,
) -> SceneMesh:
    return SceneMesh(
        name=name,
        kind=kind,
        vertices=np.asarray(mesh.vertices, dtype=np.float64),
        triangles=np.asarray(mesh.triangles, dtype=np.int32),
        albedo=albedo,
        instance_id=instance_id,
    )


def bench_scene(rng: np.random.Generator, grate: GrateSpec) -> tuple[list[SceneMesh], list[list[SceneMesh]]]:
    """A static scene of ~50k triangles (floor, `grate`'s bars, 25 rocks) and 50 frames of 12 robot-like meshes of
    ~2k triangles (a swinging chain of cylinders over the grate)."""
    geo = o3d.geometry.TriangleMesh
    floor = geo.create_box(12.0, 12.0, 0.01).translate((-4.0, -6.0, -0.01))
    static = [_legacy_to_scene_mesh(floor, "floor", SurfaceKind.FLOOR, (0.35, 0.33, 0.30))]
    size, T = grate.size_m, grate.T_base_grizzly
    half = size / 2
    for i, c in enumerate(np.linspace(-half, half, 11)):
        for axis in range(2):
            extent = [size, size, 0.08]
            extent[axis] = 0.03
            corner = np.array([-half, -half, -0.08])
            corner[axis] = c - 0.015
            bar = geo.create_box(*extent).translate(corner).transform(T)
            static.append(_legacy_to_scene_mesh(bar, f"bar{axis}_{i}", SurfaceKind.GRATE, (0.3,) * 3))
    for r in range(25):
        rock = geo.create_sphere(rng.uniform(0.08, 0.2), resolution=32)
        v = np.asarray(rock.vertices) * rng.uniform(0.8, 1.2, size=(1, 3))
        centre = T[:3, :3] @ np.array([*rng.uniform(-half + 0.2, half - 0.2, size=2), 0.1]) + T[:3, 3]
        rock.vertices = o3d.utility.Vector3dVector(v + centre)
        albedo = tuple(rng.uniform(0.25, 0.45) * np.array([1.0, 0.95, 0.9]))
        static.append(_legacy_to_scene_mesh(rock, f"rock{r}", SurfaceKind.ROCK, albedo, instance_id=r + 1))
    link = geo.create_cylinder(radius=0.15, height=0.4, resolution=48, split=20)  # 2016 triangles, along z
    frames = []
    for k in range(50):
        swing = 0.3 * np.sin(0.2 * k)
        meshes = []
        for j in range(12):
            s = j / 11
            centre = np.array([0.3 + 1.8 * s, 0.6 * swing * s, 1.2 + 0.8 * s - 0.9 * s * s])
            R = geo.get_rotation_matrix_from_xyz((0.0, 1.2 + 0.5 * s, swing))
            posed = geo(link).rotate(R, center=(0.0, 0.0, 0.0)).translate(centre)
            meshes.append(_legacy_to_scene_mesh(posed, f"link{j}", SurfaceKind.ROBOT, (0.8, 0.6, 0.1)))
        frames.append(meshes)
    return static, frames


def _time_frames(renderer: Renderer, frames: Sequence[Sequence[SceneMesh]], n_frames: int) -> tuple[float, float]:
    import time

    rng = np.random.default_rng(0)
    times = []
    for k in range(n_frames):
        start = time.perf_counter()
        renderer.render(frames[k % len(frames)], rng)
        times.append(1e3 * (time.perf_counter() - start))
    return float(np.median(times)), float(np.percentile(times, 95))


def bench_render(n_frames: int = 50, rig: Rig | None = None) -> tuple[float, float]:
    """Median and p95 ms to render `rig`'s cameras (default: the simulated lab's) over `n_frames` frames of the
    synthetic scene on its grate."""
    from workbench.sim.source import default_rig

    rig = rig or default_rig()
    rng = np.random.default_rng(0)
    static, frames = bench_scene(rng, rig.grate)
    cameras = [
        SimCamera(c.name, c.K, c.width_px, c.height_px, rig.T_base_aux @ c.T_aux_cam, c.stereo_baseline_m)
        for c in rig.cameras
    ]
    return _time_frames(Renderer(cameras, static, Lighting.random(rng)), frames, n_frames)


def bench_render_scenario(scenario: str, n_frames: int = 50, seed: int = 0) -> tuple[float, float]:
    """Median and p95 ms to render both cameras of a simulator scenario (its real grate, rocks and posed robot)."""
    from workbench.sim.source import SimSource  # imports this module

    source = SimSource(scenario, n_frames, seed)
    frames = [source.poser.meshes(q) for q in source.q_true]
    return _time_frames(source.renderer, frames, n_frames)


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="Time the renderer: both cameras at 960x600.")
    parser.add_argument("--scenario", help="a SimSource scenario (e.g. sweep); default: the synthetic bench scene")
    parser.add_argument("--frames", type=int, default=50)
    args = parser.parse_args()
    if args.scenario:
        median_ms, p95_ms = bench_render_scenario(args.scenario, args.frames)
    else:
        median_ms, p95_ms = bench_render(args.frames)
    print(f"render {args.scenario or 'bench scene'}, 2 cameras: median {median_ms:.1f} ms, p95 {p95_ms:.1f} ms")
