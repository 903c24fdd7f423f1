from functools import cache

import mujoco
import numpy as np
import pytest
import trimesh

from workbench.sim.physics import settle_report, settle_rocks
from workbench.sim.rocks import ROCK_SIZE_RANGE_M, collision_hull, make_rock, rock_appearance
from workbench.sim.scene import SurfaceKind
from workbench.sim.source import default_rig

GRATE = default_rig().grate

SIZES = (0.15, 0.22, 0.33, 0.5)
SETTLE_CASES = [(n, seed) for n in (1, 2, 3, 5, 7) for seed in (0, 1, 2)]


@cache
def _settled(n_rocks: int, seed: int):
    return settle_rocks(n_rocks, seed, GRATE)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("size", SIZES)
def test_rock_size_and_shape(size, seed):
    vertices, triangles = make_rock(np.random.default_rng(seed), size, GRATE.opening_m)
    assert vertices.ndim == 2 and vertices.shape[1] == 3 and vertices.dtype == np.float64
    assert triangles.ndim == 2 and triangles.shape[1] == 3 and triangles.dtype == np.int32
    extents = np.ptp(vertices, axis=0)
    assert extents[0] == pytest.approx(size) and np.all(np.diff(extents) <= 0)
    assert extents[1] > GRATE.opening_m  # the two largest extents do not fit an opening
    mesh = trimesh.Trimesh(vertices, triangles, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    np.testing.assert_allclose(mesh.center_mass, 0.0, atol=1e-12)


@pytest.mark.parametrize("size", SIZES)
def test_render_mesh_is_inside_its_collision_hull(size):
    vertices, _ = make_rock(np.random.default_rng(7), size, GRATE.opening_m)
    hull_vertices, hull_triangles = collision_hull(vertices)
    hull = trimesh.Trimesh(hull_vertices, hull_triangles)
    assert hull.is_watertight and hull.is_convex
    # A convex hull contains the render mesh iff it contains its vertices: test them against every face plane.
    normals, origins = hull.face_normals, hull.triangles[:, 0]
    heights = np.einsum("fk,vfk->vf", normals, vertices[:, None] - origins[None])
    assert heights.max() < 1e-9


def test_rocks_are_irregular_and_differ():
    a, _ = make_rock(np.random.default_rng(0), 0.3, GRATE.opening_m)
    b, _ = make_rock(np.random.default_rng(1), 0.3, GRATE.opening_m)
    assert not np.allclose(a, b)
    radius = np.linalg.norm(a, axis=1)
    assert radius.std() / radius.mean() > 0.05  # not a sphere


def test_make_rock_rejects_sizes_out_of_range():
    lo, hi = ROCK_SIZE_RANGE_M
    for size in (lo - 0.01, hi + 0.01):
        with pytest.raises(ValueError, match="size_m"):
            make_rock(np.random.default_rng(0), size, GRATE.opening_m)


def test_rock_appearance_is_a_valid_varied_colour():
    looks = [rock_appearance(np.random.default_rng(s)) for s in range(20)]
    albedos = np.array([look.albedo for look in looks])
    assert np.all((albedos > 0) & (albedos < 1))
    assert len({tuple(a) for a in albedos.round(3)}) == len(looks)
    assert all(look.texture_scale_m > 0 and 0 < look.texture_strength <= 1 for look in looks)


@pytest.mark.parametrize(("n_rocks", "seed"), SETTLE_CASES)
def test_settled_rocks_rest_on_the_grate_without_interpenetrating(n_rocks, seed):
    rocks = _settled(n_rocks, seed)
    assert [r.rock_id for r in rocks] == list(range(1, n_rocks + 1))
    for r in rocks:
        R = r.T_base_rock[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert r.scene_mesh().kind == SurfaceKind.ROCK and r.scene_mesh().instance_id == r.rock_id
    report = settle_report(rocks, GRATE)
    assert report["max_penetration_mm"] < 5.0
    assert report["max_support_gap_mm"] < 5.0  # each rock touches the grate or another rock
    assert report["all_inside_footprint"]
    # Rock corners may sink into an opening, as on a real grizzly, but none falls in or through.
    assert report["min_lowest_above_top_mm"] > -1e3 * GRATE.bar_height_m


def test_dumped_rocks_settle_touching_and_leaning_on_each_other():
    # Rocks dumped from a truck arrive as a pile: on most grates several pairs touch, not just the odd one.
    touching = [settle_report(_settled(7, seed), GRATE)["n_touching_pairs"] for seed in range(5)]
    assert sum(t >= 2 for t in touching) >= 4


def test_settled_layouts_are_those_of_the_pinned_mujoco():
    # Every seed's scene, hence every eval figure and the shipped segmenter's training data, rests on these
    # layouts; settling is chaotic, so another MuJoCo moves them by centimetres (4.2.0: up to 7 cm here).
    expected = {
        (1, 0): [[1.837938, -0.051432, 0.466874]],
        (3, 0): [[2.224971, 0.199816, 0.466810], [2.475106, -0.104128, 0.475330], [1.729219, 0.291069, 0.491731]],
    }
    for (n_rocks, seed), centres in expected.items():
        got = np.stack([r.T_base_rock[:3, 3] for r in _settled(n_rocks, seed)])
        assert np.abs(got - np.array(centres)).max() < 1e-4, (
            f"rocks-{n_rocks} seed {seed} settles at {got.round(6).tolist()}: the simulator's scenes changed "
            f"(mujoco {mujoco.__version__}; constraints.txt pins the version the figures were measured with)"
        )


def test_settling_is_deterministic():
    again = settle_rocks(5, 1, GRATE)
    for a, b in zip(_settled(5, 1), again, strict=True):
        np.testing.assert_array_equal(a.T_base_rock, b.T_base_rock)
        np.testing.assert_array_equal(a.vertices_rock, b.vertices_rock)
        assert a.albedo == b.albedo
    other = _settled(5, 2)
    assert not np.allclose(np.stack([r.T_base_rock for r in again]), np.stack([r.T_base_rock for r in other]))


def test_no_rocks():
    assert settle_rocks(0, 0, GRATE) == []
    assert settle_report([], GRATE)["n_rocks"] == 0
