import hashlib
import logging
from functools import cache

import mujoco
import numpy as np
import pytest
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from pipeline.config import ConfigError
from workbench.sim.physics import DROP_SIZE_RANGE_M, settle_report, settle_rocks
from workbench.sim.rocks import (
    MIDDLE_EXTENT_OVER_OPENING_M,
    MIN_SMALLEST_EXTENT_M,
    ROCK_FAMILIES,
    ROCK_SIZE_RANGE_M,
    SLAB_THICKNESS_RANGE,
    MeshRocks,
    collision_hull,
    make_rock,
    rock_appearance,
    rock_maker,
)
from workbench.sim.scene import SurfaceKind
from workbench.sim.source import default_rig

GRATE = default_rig().grate

SIZES = (0.15, 0.22, 0.33, 0.5)
SETTLE_CASES = [(n, seed) for n in (1, 2, 3, 5, 7) for seed in (0, 1, 2)]
FAMILIES = tuple(ROCK_FAMILIES)


@cache
def _settled(n_rocks: int, seed: int):
    return settle_rocks(n_rocks, seed, GRATE)


def _planar_regions(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A mesh's planar regions: triangles joined across edges that bend by under 1 deg -> ((R,) each region's share
    of the area, (R, 3) its area-weighted unit normal)."""
    mesh = trimesh.Trimesh(vertices, triangles, process=False)
    flat = mesh.face_adjacency[mesh.face_adjacency_angles < np.deg2rad(1.0)]
    n = len(triangles)
    graph = coo_matrix((np.ones(len(flat)), (flat[:, 0], flat[:, 1])), shape=(n, n))
    _, region = connected_components(graph, directed=False)
    area = np.bincount(region, weights=mesh.area_faces)
    normal = np.stack([np.bincount(region, weights=mesh.area_faces * mesh.face_normals[:, k]) for k in range(3)], 1)
    return area / mesh.area, normal / np.linalg.norm(normal, axis=1, keepdims=True)


def _large_face_share(vertices: np.ndarray, triangles: np.ndarray) -> float:
    """The share of a mesh's area on planar regions of at least 2 % of it each (large flat faces)."""
    share, _ = _planar_regions(vertices, triangles)
    return float(share[share >= 0.02].sum())


def _digest(vertices: np.ndarray, triangles: np.ndarray) -> str:
    # Rounded to 1 nm, so that a last-bit difference in a maths library does not count as a change.
    return hashlib.sha256(np.round(vertices, 9).tobytes() + triangles.tobytes()).hexdigest()[:16]


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("size", SIZES)
def test_rock_size_and_shape(family, size, seed):
    vertices, triangles = ROCK_FAMILIES[family](np.random.default_rng(seed), size, GRATE.opening_m)
    assert vertices.ndim == 2 and vertices.shape[1] == 3 and vertices.dtype == np.float64
    assert triangles.ndim == 2 and triangles.shape[1] == 3 and triangles.dtype == np.int32
    extents = np.ptp(vertices, axis=0)
    assert extents[0] == pytest.approx(size) and np.all(np.diff(extents) <= 1e-12)
    # The two largest extents do not fit an opening and the smallest is no thin slab: no pose falls through.
    assert extents[1] >= GRATE.opening_m + MIDDLE_EXTENT_OVER_OPENING_M - 1e-12
    assert extents[2] >= MIN_SMALLEST_EXTENT_M - 1e-12
    mesh = trimesh.Trimesh(vertices, triangles, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    np.testing.assert_allclose(mesh.center_mass, 0.0, atol=1e-12)
    assert len(vertices) >= 200  # the vertex-based checks (settle_report) see faces, not only corners


def test_rounded_rocks_are_those_before_the_families():
    # Every figure so far rests on these meshes (digests taken before the other families were added).
    assert ROCK_FAMILIES["rounded"] is make_rock
    expected = {(0, 0.3): "ccf0cfbe12e6dd04", (1, 0.17): "b95279646174bfc5", (2, 0.5): "5f207670518d9506"}
    for (seed, size), digest in expected.items():
        assert _digest(*make_rock(np.random.default_rng(seed), size, 0.12)) == digest, (seed, size)


@pytest.mark.parametrize("family", FAMILIES)
def test_a_seed_makes_one_rock_and_seeds_differ(family):
    make = ROCK_FAMILIES[family]
    a, b, c = (make(np.random.default_rng(s), 0.3, GRATE.opening_m) for s in (4, 4, 5))
    assert _digest(*a) == _digest(*b) and _digest(*a) != _digest(*c)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_blocky_rocks_are_flat_faced_and_rounded_ones_are_not(seed):
    # Blasted ore breaks along planes: nearly all of a blocky rock's area lies on a few large flat faces, while a
    # rounded rock's dents and roughness bend its surface everywhere.
    blocky = ROCK_FAMILIES["blocky"](np.random.default_rng(seed), 0.3, GRATE.opening_m)
    rounded = make_rock(np.random.default_rng(seed), 0.3, GRATE.opening_m)
    assert _large_face_share(*blocky) > 0.9
    assert _large_face_share(*rounded) < 0.1
    share, _ = _planar_regions(*blocky)
    assert (share >= 0.02).sum() <= 16  # few faces, not a tessellated sphere


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("size", SIZES)
def test_slabs_are_flat_plates(size, seed):
    vertices, triangles = ROCK_FAMILIES["slab"](np.random.default_rng(seed), size, GRATE.opening_m)
    extents = np.ptp(vertices, axis=0)
    # As thin as the family's range allows, but no thinner than a rock that cannot slip through an opening.
    assert extents[2] / extents[0] <= max(SLAB_THICKNESS_RANGE[1], MIN_SMALLEST_EXTENT_M / size) + 1e-9
    # Its two largest flat regions are its top and bottom faces: opposite, near the plate's plane (z).
    share, normal = _planar_regions(vertices, triangles)
    top, bottom = np.argsort(-share)[:2]
    assert share[top] + share[bottom] > 0.3
    assert normal[top, 2] * normal[bottom, 2] < 0
    assert np.all(np.abs(normal[[top, bottom], 2]) > np.cos(np.deg2rad(15.0)))


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("size", SIZES)
def test_render_mesh_is_inside_its_collision_hull(family, size):
    vertices, _ = ROCK_FAMILIES[family](np.random.default_rng(7), size, GRATE.opening_m)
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


@pytest.mark.parametrize("family", FAMILIES)
def test_make_rock_rejects_sizes_out_of_range(family):
    lo, hi = ROCK_SIZE_RANGE_M
    for size in (lo - 0.01, hi + 0.01):
        with pytest.raises(ValueError, match="size_m"):
            ROCK_FAMILIES[family](np.random.default_rng(0), size, GRATE.opening_m)


def test_unknown_family_lists_the_valid_ones():
    with pytest.raises(ValueError, match="rounded, blocky, slab"):
        rock_maker("granite")


def _write_mesh(path, mesh: trimesh.Trimesh) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(path)


def _turned(mesh: trimesh.Trimesh, seed: int) -> trimesh.Trimesh:
    """`mesh` rotated at random and moved off the origin, as a scan's mesh comes."""
    T = trimesh.transformations.random_rotation_matrix(np.random.default_rng(seed).random(3))
    T[:3, 3] = (120.0, -40.0, 7.0)
    return mesh.copy().apply_transform(T)


def test_mesh_files_become_rocks_of_the_drawn_size(tmp_path):
    # Any scale (millimetres here), any pose, any of the three formats.
    _write_mesh(tmp_path / "a_box.stl", _turned(trimesh.creation.box((300.0, 200.0, 120.0)), 0))
    _write_mesh(tmp_path / "b_lump.obj", _turned(trimesh.creation.icosphere(3).apply_scale((250.0, 210.0, 160.0)), 1))
    _write_mesh(tmp_path / "c_prism.ply", _turned(trimesh.creation.cylinder(90.0, 150.0, sections=7), 2))
    (tmp_path / "notes.txt").write_text("not a mesh")
    rocks = MeshRocks(tmp_path)
    assert [p.name for p in rocks.paths] == ["a_box.stl", "b_lump.obj", "c_prism.ply"]
    shapes = set()
    for seed in range(12):
        vertices, triangles = rocks(np.random.default_rng(seed), 0.3, GRATE.opening_m)
        extents = np.ptp(vertices, axis=0)
        assert extents[0] == pytest.approx(0.3) and np.all(np.diff(extents) <= 1e-12)
        mesh = trimesh.Trimesh(vertices, triangles, process=False)
        assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
        np.testing.assert_allclose(mesh.center_mass, 0.0, atol=1e-12)
        shapes.add(tuple(extents.round(6)))
    assert len(shapes) == 3  # each file is drawn
    a, b = (rocks(np.random.default_rng(3), 0.25, GRATE.opening_m) for _ in range(2))
    np.testing.assert_array_equal(a[0], b[0])  # same seed, same rock


def test_a_mesh_file_is_centred_and_aligned_to_its_extents(tmp_path):
    _write_mesh(tmp_path / "box.stl", _turned(trimesh.creation.box((300.0, 200.0, 120.0)), 0))
    vertices, _ = MeshRocks(tmp_path)(np.random.default_rng(0), 0.3, GRATE.opening_m)
    np.testing.assert_allclose(vertices.max(axis=0), [0.15, 0.1, 0.06], atol=1e-9)
    np.testing.assert_allclose(vertices.min(axis=0), [-0.15, -0.1, -0.06], atol=1e-9)


def test_a_mesh_too_narrow_for_the_grate_is_scaled_up_to_stay_on_it(tmp_path):
    _write_mesh(tmp_path / "bar.stl", trimesh.creation.box((2.5, 1.0, 1.0)))
    vertices, _ = MeshRocks(tmp_path)(np.random.default_rng(0), 0.3, GRATE.opening_m)
    middle = GRATE.opening_m + MIDDLE_EXTENT_OVER_OPENING_M
    np.testing.assert_allclose(np.ptp(vertices, axis=0), [2.5 * middle, middle, middle], atol=1e-9)


def test_mesh_files_that_cannot_be_rocks_are_named(tmp_path, caplog):
    _write_mesh(tmp_path / "plate" / "plate.obj", trimesh.creation.box((10.0, 10.0, 1.0)))
    with pytest.raises(ConfigError, match=r"plate\.obj.*too elongated or flat"):
        MeshRocks(tmp_path / "plate")(np.random.default_rng(0), 0.3, GRATE.opening_m)
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "broken.ply").write_bytes(b"ply\nformat nonsense\n\x00\x01")
    with pytest.raises(ConfigError, match=r"broken\.ply"):
        MeshRocks(tmp_path / "broken")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match=r"no \.stl, \.obj, \.ply files"):
        MeshRocks(tmp_path / "empty")
    # An open mesh (a box without its lid) is closed by its convex hull, with a warning naming it.
    open_box = trimesh.creation.box((0.3, 0.2, 0.15))
    open_box.update_faces(np.arange(len(open_box.faces)) >= 2)
    assert not open_box.is_watertight
    _write_mesh(tmp_path / "open" / "open.stl", open_box)
    with caplog.at_level(logging.WARNING, logger="workbench.sim.rocks"):
        vertices, triangles = MeshRocks(tmp_path / "open")(np.random.default_rng(0), 0.3, GRATE.opening_m)
    assert "open.stl" in caplog.text and "convex hull" in caplog.text
    assert trimesh.Trimesh(vertices, triangles, process=False).is_watertight
    np.testing.assert_allclose(np.ptp(vertices, axis=0), [0.3, 0.2, 0.15], atol=1e-9)


def test_a_scene_settles_from_mesh_files(tmp_path):
    _write_mesh(tmp_path / "box.stl", _turned(trimesh.creation.box((3.0, 2.2, 1.4)), 0))
    _write_mesh(tmp_path / "lump.ply", _turned(trimesh.creation.icosphere(3).apply_scale((3.0, 2.5, 1.8)), 1))
    rocks = settle_rocks(3, 0, GRATE, make=rock_maker(meshes=tmp_path))
    assert [r.rock_id for r in rocks] == [1, 2, 3]
    for r in rocks:
        extents = np.ptp(r.vertices_rock, axis=0)
        assert DROP_SIZE_RANGE_M[0] <= extents[0] <= DROP_SIZE_RANGE_M[1]
        assert extents[1] >= GRATE.opening_m + MIDDLE_EXTENT_OVER_OPENING_M - 1e-9
    report = settle_report(rocks, GRATE)
    assert report["all_inside_footprint"] and report["max_penetration_mm"] < 5.0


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


@pytest.mark.slow
def test_a_blocky_scene_settles_and_renders():
    from workbench.sources import SourceArgs

    source = SourceArgs(scenario="rocks-5", frames=1, seed=3, rock_family="blocky").open(default_rig())
    assert source.name == "sim:rocks-5:blocky:seed3"
    report = settle_report(source.rocks, GRATE)
    assert report["n_rocks"] == 5 and report["all_inside_footprint"] and report["max_penetration_mm"] < 5.0
    assert report["max_support_gap_mm"] < 5.0
    frame = source.frame(0)
    seen = set().union(*(np.unique(c.rock_ids).tolist() for c in frame.truth.cameras)) - {0}
    assert seen == {1, 2, 3, 4, 5}


def _long_axis_elevation_deg(rock) -> float:
    """How far the rock's longest axis (its frame's x) rises from the horizontal."""
    return float(np.degrees(np.arcsin(abs(rock.T_base_rock[2, 0]))))


def test_rocks_stood_on_their_ends_rest_steeper_than_the_same_rocks_dumped():
    dumped, stood = [], []
    for family in ("blocky", "rounded"):
        for seed in range(4):
            for on_end, out in ((0, dumped), (2, stood)):
                rocks = settle_rocks(4, seed, GRATE, make=rock_maker(family), on_end=on_end)
                report = settle_report(rocks, GRATE)
                assert report["all_inside_footprint"] and report["max_penetration_mm"] < 5.0
                out += [_long_axis_elevation_deg(r) for r in rocks[2:]]
    # The same rocks (drawn before the drop) either way; stood on end, most stay up or lean on a neighbour.
    assert np.mean(stood) > np.mean(dumped) + 15.0
    assert sum(e > 45.0 for e in stood) >= len(stood) / 3


def test_on_end_counts_beyond_the_rocks_are_refused():
    with pytest.raises(ValueError, match="on_end"):
        settle_rocks(2, 0, GRATE, on_end=3)
