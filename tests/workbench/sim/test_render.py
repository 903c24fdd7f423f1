"""Renderer: convention pins, ground truth against separate renders, stereo noise and shading."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pipeline.geometry import look_at, project
from pipeline.o3d import o3d
from workbench.sim.render import CameraRender, Lighting, Renderer, SimCamera, StereoNoise
from workbench.sim.scene import SceneMesh, SurfaceKind

K_ASYM = np.array([[60.0, 0.0, 30.3], [0.0, 50.0, 20.7], [0.0, 0.0, 1.0]])  # fx != fy, principal point off-centre
SUN_FROM_ABOVE = Lighting(sun_direction_world=np.array([0.3, 0.2, -1.0]))
EXACT = StereoNoise(flying_pixel_fraction=0.0, hole_count_mean=0.0)  # noise only, nothing invalidated at random


def box(
    lo: tuple[float, float, float],
    hi: tuple[float, float, float],
    kind: SurfaceKind = SurfaceKind.GRATE,
    instance_id: int = 0,
    name: str = "box",
) -> SceneMesh:
    size = np.subtract(hi, lo)
    mesh = o3d.geometry.TriangleMesh.create_box(*size).translate(lo)
    return SceneMesh(
        name=name,
        kind=kind,
        vertices=np.asarray(mesh.vertices),
        triangles=np.asarray(mesh.triangles, dtype=np.int32),
        albedo=(0.5, 0.5, 0.5),
        instance_id=instance_id,
        texture_strength=0.0,
    )


def sphere(centre: tuple[float, float, float], radius: float, instance_id: int) -> SceneMesh:
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius, resolution=12).translate(centre)
    return SceneMesh(
        f"rock{instance_id}",
        SurfaceKind.ROCK,
        np.asarray(mesh.vertices),
        np.asarray(mesh.triangles, dtype=np.int32),
        (0.4, 0.38, 0.35),
        instance_id,
    )


def wall(z: float, half: float = 20.0, kind: SurfaceKind = SurfaceKind.FLOOR) -> SceneMesh:
    """A thin slab whose near face is the plane z = `z` (world = camera frame for the identity camera)."""
    return box((-half, -half, z), (half, half, z + 0.01), kind=kind, name=f"wall{z}")


def camera(K: np.ndarray = K_ASYM, width: int = 64, height: int = 48, T: np.ndarray | None = None) -> SimCamera:
    return SimCamera("test", K, width, height, np.eye(4) if T is None else T)


def render_one(static, dynamic=(), cam=None, noise=EXACT, seed=0, lighting=SUN_FROM_ABOVE) -> CameraRender:
    renderer = Renderer([cam or camera()], static, lighting, noise)
    return renderer.render(list(dynamic), np.random.default_rng(seed))[0]


def test_outputs_have_the_documented_shapes_and_dtypes():
    r = render_one(
        [wall(2.0), sphere((0.0, 0.0, 1.5), 0.2, 3)], [box((0.3, 0.1, 1.0), (0.5, 0.3, 1.2), SurfaceKind.ROBOT)]
    )
    assert r.rgb.shape == (48, 64, 3) and r.rgb.dtype == np.uint8
    for depth in (r.depth_m, r.depth_ideal_m, r.depth_robot_free_m):
        assert depth.shape == (48, 64) and depth.dtype == np.float32
    assert r.robot_mask.shape == (48, 64) and r.robot_mask.dtype == bool and r.robot_mask.any()
    assert r.rock_ids.shape == (48, 64) and r.rock_ids.dtype == np.int32 and (r.rock_ids == 3).any()


def test_plane_gives_its_z_depth_with_asymmetric_intrinsics():
    r = render_one([wall(1.5)])
    np.testing.assert_allclose(r.depth_ideal_m, 1.5, atol=1e-5)  # z-depth, not ray length (corners are farther)
    np.testing.assert_allclose(r.depth_robot_free_m, 1.5, atol=1e-5)


def test_plate_lands_on_the_pixels_project_predicts():
    # A thin plate facing the camera: a pixel sees it iff its centre (integer u, v) projects inside the rectangle.
    lo, hi = np.array([0.05, -0.12, 1.0]), np.array([0.2, -0.02, 1.001])
    r = render_one([wall(3.0), box(tuple(lo), tuple(hi), SurfaceKind.ROCK, instance_id=7)])
    (u0, v0), (u1, v1) = project(K_ASYM, np.eye(4), np.array([lo, [hi[0], hi[1], lo[2]]]))[0]
    v, u = np.mgrid[0:48, 0:64]
    inside = (u > u0 + 0.05) & (u < u1 - 0.05) & (v > v0 + 0.05) & (v < v1 - 0.05)
    outside = (u < u0 - 0.05) | (u > u1 + 0.05) | (v < v0 - 0.05) | (v > v1 + 0.05)
    assert inside.sum() > 20
    assert (r.rock_ids[inside] == 7).all() and (r.rock_ids[outside] == 0).all()
    np.testing.assert_allclose(r.depth_ideal_m[inside], 1.0, atol=1e-5)


def ground_truth_scene():
    static = [wall(2.5), sphere((-0.25, 0.05, 1.6), 0.2, 1), sphere((0.35, 0.0, 1.8), 0.25, 2)]
    robot = [
        box((-0.3, -0.5, 1.2), (-0.1, 0.1, 1.3), SurfaceKind.ROBOT, name="link0"),
        box((0.0, 0.15, 1.0), (0.6, 0.25, 1.1), SurfaceKind.ROBOT, name="link1"),
    ]
    return static, robot


def test_ground_truth_matches_separate_renders():
    static, robot = ground_truth_scene()
    full = render_one(static, robot)
    robot_alone = render_one([], robot)
    static_alone = render_one(static)

    np.testing.assert_array_equal(full.depth_robot_free_m, static_alone.depth_ideal_m)
    expected_mask = np.isfinite(robot_alone.depth_ideal_m) & ~(robot_alone.depth_ideal_m >= static_alone.depth_ideal_m)
    np.testing.assert_array_equal(full.robot_mask, expected_mask)
    assert full.robot_mask.sum() > 50
    np.testing.assert_array_equal(full.depth_ideal_m[full.robot_mask], robot_alone.depth_ideal_m[full.robot_mask])
    np.testing.assert_array_equal(full.depth_ideal_m[~full.robot_mask], static_alone.depth_ideal_m[~full.robot_mask])
    assert (full.rock_ids[full.robot_mask] == 0).all()

    for rock in static[1:]:
        hit = full.rock_ids == rock.instance_id
        assert hit.sum() > 20
        uv = project(K_ASYM, np.eye(4), rock.vertices)[0]
        rows, cols = np.nonzero(hit)
        assert (cols >= uv[:, 0].min() - 0.5).all() and (cols <= uv[:, 0].max() + 0.5).all()
        assert (rows >= uv[:, 1].min() - 0.5).all() and (rows <= uv[:, 1].max() + 0.5).all()


def test_no_hit_and_too_close_are_nan():
    r = render_one([box((-0.1, -0.1, 1.0), (0.1, 0.1, 1.1)), box((-0.14, -0.05, 0.2), (-0.08, 0.05, 0.21))])
    assert np.isnan(r.depth_ideal_m).any()
    assert np.isnan(r.depth_m[np.isnan(r.depth_ideal_m)]).all()
    assert np.isnan(r.depth_m[np.abs(r.depth_ideal_m - 0.2) < 1e-4]).all()  # under StereoNoise.min_range_m
    assert np.isfinite(r.depth_m[np.abs(r.depth_ideal_m - 1.0) < 1e-4]).mean() > 0.9


def test_depth_error_grows_with_z_squared():
    cam = camera(np.array([[200.0, 0.0, 159.5], [0.0, 200.0, 119.5], [0.0, 0.0, 1.0]]), 320, 240)
    noise = StereoNoise(sigma_disparity_px=0.15, flying_pixel_fraction=0.0, hole_count_mean=0.0)
    sigmas = []
    for z in (1.0, 2.0):
        errors = [render_one([wall(z)], cam=cam, noise=noise, seed=s).depth_m - z for s in range(4)]
        sigmas.append(np.std(errors))
        expected = z**2 * 0.15 / (200.0 * 0.12)
        assert 0.75 * expected < sigmas[-1] < 1.25 * expected
    assert 3.2 < sigmas[1] / sigmas[0] < 4.8


@pytest.mark.parametrize("dynamic", [False, True], ids=["static occluder", "robot occluder"])
def test_occlusion_shadow_is_left_of_a_foreground_box(dynamic):
    # The right eye sits at +x: it cannot see the background just left of the box (in the left image).
    cam = camera(np.array([[200.0, 0.0, 80.0], [0.0, 200.0, 60.0], [0.0, 0.0, 1.0]]), 160, 120)
    kind = SurfaceKind.ROBOT if dynamic else SurfaceKind.GRATE
    occluder = box((-0.1, -0.1, 1.0), (0.1, 0.1, 1.1), kind)
    r = render_one([wall(2.0), *([] if dynamic else [occluder])], [occluder] if dynamic else [], cam=cam)
    row = 60
    u_left, u_right = 80 - 200 * 0.1, 80 + 200 * 0.1  # box edges
    width = 200 * 0.12 * (1 / 1.0 - 1 / 2.0)  # f b (1/z_near - 1/z_far) = 12 px
    shadow = np.arange(int(np.ceil(u_left - width + 0.5)), int(u_left - 0.5))
    assert np.isfinite(r.depth_ideal_m[row, shadow]).all()
    assert np.isnan(r.depth_m[row, shadow]).all()
    assert np.isfinite(r.depth_m[row, : int(u_left - width - 1)]).all()
    assert np.isfinite(r.depth_m[row, int(u_left) + 1 : int(u_right)]).all()  # the box itself
    assert np.isfinite(r.depth_m[row, int(u_right) + 1 :]).all()


def test_same_seed_is_identical_and_another_seed_differs():
    static, robot = ground_truth_scene()
    renderer = Renderer([camera()], static, SUN_FROM_ABOVE)
    a, b = (renderer.render(robot, np.random.default_rng(5))[0] for _ in range(2))
    c = renderer.render(robot, np.random.default_rng(6))[0]
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.depth_m, b.depth_m)
    assert not np.array_equal(a.rgb, c.rgb)
    assert not np.allclose(a.depth_m, c.depth_m, equal_nan=True)


def test_a_held_pose_reuses_its_images_and_draws_new_noise():
    static, robot = ground_truth_scene()
    moved = [replace(m, vertices=m.vertices + np.array([0.05, 0.0, 0.0])) for m in robot]
    fresh = Renderer([camera()], static, SUN_FROM_ABOVE)
    keyed = Renderer([camera()], static, SUN_FROM_ABOVE)
    poses = [(robot, b"a")] * 4 + [(moved, b"b")] * 3 + [(robot, b"a")]
    for k, (meshes, key) in enumerate(poses):
        want = fresh.render(meshes, np.random.default_rng(k))[0]
        got = keyed.render(meshes, np.random.default_rng(k), pose_key=key)[0]
        for name in ("rgb", "depth_m", "depth_ideal_m", "depth_robot_free_m", "robot_mask", "rock_ids"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=f"frame {k}: {name}")
        got.depth_ideal_m[:] = 0.0  # what a caller does to its frame does not reach the next one
    assert keyed._held_scene is None, "the last pose was seen once: nothing is kept for it"


@pytest.mark.parametrize("dynamic", [False, True], ids=["static caster", "robot caster"])
def test_box_casts_a_shadow_where_the_sun_predicts(dynamic):
    T = look_at(np.array([0.0, 0.0, 3.0]), np.zeros(3), up=np.array([0.0, 1.0, 0.0]))
    cam = camera(np.array([[80.0, 0.0, 40.0], [0.0, 80.0, 30.0], [0.0, 0.0, 1.0]]), 80, 60, T)
    floor = box((-5.0, -5.0, -0.01), (5.0, 5.0, 0.0), SurfaceKind.FLOOR)
    caster = box((-0.15, -0.15, 0.8), (0.15, 0.15, 1.0), SurfaceKind.ROBOT if dynamic else SurfaceKind.GRATE)
    sun = np.array([0.5, 0.0, -1.0]) / np.linalg.norm([0.5, 0.0, -1.0])
    r = render_one(
        [floor, *([] if dynamic else [caster])], [caster] if dynamic else [], cam=cam, lighting=Lighting(sun)
    )
    centre_bottom = np.array([0.0, 0.0, 0.8])
    shadow = centre_bottom - centre_bottom[2] / sun[2] * sun  # along the sun's rays down to the floor
    lit = np.array([-shadow[0], 0.0, 0.0])  # mirrored: beside the box, away from its shadow
    (us, vs), (ul, vl) = np.round(project(cam.K, np.linalg.inv(T), np.array([shadow, lit]))[0]).astype(int)
    luma = r.rgb.astype(float).mean(axis=2)
    assert not r.robot_mask[vs, us] and r.rock_ids[vs, us] == 0
    assert luma[vs - 1 : vs + 2, us - 1 : us + 2].mean() < 0.6 * luma[vl - 1 : vl + 2, ul - 1 : ul + 2].mean()


def test_full_resolution_render_of_the_lab_cameras_is_consistent():
    from workbench.sim.source import default_rig

    rig = default_rig()
    cams = [SimCamera(c.name, c.K, c.width_px, c.height_px, rig.T_base_aux @ c.T_aux_cam) for c in rig.cameras]
    static = [box((-2.0, -3.0, -0.01), (6.0, 3.0, 0.0), SurfaceKind.FLOOR), sphere((2.0, 0.0, 0.5), 0.2, 1)]
    robot = [box((1.0, -0.1, 1.0), (2.0, 0.1, 1.2), SurfaceKind.ROBOT)]
    renders = Renderer(cams, static, Lighting.random(np.random.default_rng(0))).render(robot, np.random.default_rng(1))
    assert len(renders) == 2
    for r in renders:
        assert r.rgb.shape == (rig.cameras[0].height_px, rig.cameras[0].width_px, 3)
        assert r.robot_mask.any() and (r.rock_ids == 1).any()
        assert np.nanmean(np.abs(r.depth_m - r.depth_ideal_m)) < 0.05


def test_robot_meshes_render_exactly_as_the_same_meshes_made_static():
    # Checks the per-frame culling and the OR of the two scenes' occlusions against the all-static (cached) path.
    T = look_at(np.array([-1.0, 1.2, 0.2]), np.array([0.1, 0.0, 1.6]), up=np.array([0.0, -1.0, 0.0]))
    cam = camera(np.array([[70.0, 0.0, 41.0], [0.0, 65.0, 27.0], [0.0, 0.0, 1.0]]), 80, 60, T)
    static, robot = ground_truth_scene()
    as_static = [box(tuple(m.vertices.min(0)), tuple(m.vertices.max(0)), SurfaceKind.GRATE) for m in robot]
    lighting = Lighting(np.array([0.6, -0.5, 0.4]))
    a = render_one(static, robot, cam=cam, noise=StereoNoise(), lighting=lighting, seed=3)
    b = render_one(static + as_static, cam=cam, noise=StereoNoise(), lighting=lighting, seed=3)
    assert a.robot_mask.sum() > 100
    np.testing.assert_array_equal(a.depth_ideal_m, b.depth_ideal_m)
    np.testing.assert_array_equal(np.isnan(a.depth_m), np.isnan(b.depth_m))
    assert np.abs(a.rgb.astype(int) - b.rgb.astype(int)).max() <= 1


def test_checkerboard_probes_copy_only_even_neighbours_of_the_same_group():
    from workbench.sim.culling import checkerboard_probes

    height, width = 7, 9
    region = np.zeros((height, width), dtype=bool)
    region[1:6, 1:8] = True
    region[3, 0] = True  # odd square whose only 4-neighbour in the region is in another group: tests itself
    groups_img = np.where(np.arange(width) < 4, 0, 1)[None, :].repeat(height, axis=0)
    groups_img[3, 0] = 1
    pixels = np.flatnonzero(region)
    source = checkerboard_probes(pixels, groups_img.ravel()[pixels], height, width)
    row, col = np.divmod(pixels, width)
    even = (row + col) % 2 == 0
    assert (source[even] == np.flatnonzero(even)).all()
    moved = source != np.arange(len(pixels))
    assert not moved[even].any() and moved.sum() > 0.4 * len(pixels)
    src_row, src_col = row[source], col[source]
    assert (np.abs(src_row - row) + np.abs(src_col - col))[moved].max() == 1
    assert (groups_img.ravel()[pixels[source]] == groups_img.ravel()[pixels]).all()
    assert not moved[pixels == 3 * width]
