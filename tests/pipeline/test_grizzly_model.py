import numpy as np
import pytest
from support.shapes import unchecked

from pipeline.clouds import voxelise
from pipeline.config import GrizzlyFilterParams
from pipeline.geometry import invert, make_T, rot_x, rot_z, transform_points
from pipeline.grizzly_model import (
    GrizzlyFilter,
    GrizzlyModel,
    box_filter,
    build_grizzly_model,
    load_grizzly_model,
)
from pipeline.sdf import boxes_sdf

HALF = np.array([0.5, 0.25, 0.125])  # powers of two: the faces are exact in float32


@pytest.mark.parametrize(
    ("point", "kept"),
    [
        ((0.0, 0.0, 0.0), True),
        ((0.4, -0.2, 0.1), True),
        ((0.5, 0.0, 0.0), True),  # on a face
        ((-0.5, 0.25, 0.0), True),  # on an edge
        ((0.5, -0.25, 0.125), True),  # on a corner
        ((0.5001, 0.0, 0.0), False),
        ((0.0, -0.2501, 0.0), False),
        ((0.0, 0.0, 0.13), False),
        ((0.6, 0.3, 0.2), False),  # beyond a corner
    ],
)
def test_box_filter_axis_aligned(point, kept):
    T_aux_box = make_T(np.eye(3), np.array([1.0, -2.0, 4.0]))
    p = np.asarray(point, np.float32) + np.array([1.0, -2.0, 4.0], np.float32)
    assert box_filter(p[None], T_aux_box, HALF).tolist() == [kept]


def test_box_filter_rotated_box():
    T_aux_box = make_T(rot_z(np.pi / 2) @ rot_x(0.3), np.array([0.5, 0.5, 0.0]))
    inside_box = np.array([[0.45, 0.2, 0.1], [-0.45, -0.2, -0.1], [0.0, 0.0, 0.0]])
    outside_box = np.array([[0.55, 0.0, 0.0], [0.0, 0.3, 0.0], [0.0, 0.0, -0.2]])
    points = transform_points(T_aux_box, np.concatenate([inside_box, outside_box])).astype(np.float32)
    assert box_filter(points, T_aux_box, HALF).tolist() == [True] * 3 + [False] * 3
    # The rotation matters: unrotated, x = 0.55 in the box is y = 0.55 in aux, outside along y.
    assert not box_filter(points[3:4], make_T(np.eye(3), T_aux_box[:3, 3]), HALF)[0]


def test_box_filter_is_the_interval_test_and_the_sdf_form():
    rng = np.random.default_rng(1)
    T_aux_box = make_T(rot_z(0.4) @ rot_x(-0.2), np.array([0.1, 0.2, 0.3]))
    points = rng.uniform(-0.7, 0.7, (20_000, 3)).astype(np.float32)
    keep = box_filter(points, T_aux_box, HALF)
    p_box = transform_points(invert(T_aux_box), points.astype(np.float64))
    interval = np.all(np.abs(p_box) <= HALF, axis=1)
    sdf = np.asarray(boxes_sdf(p_box, np.zeros((1, 3)), np.eye(3)[None], HALF[None]))[:, 0]
    assert 0.02 < keep.mean() < 0.5
    # float32 and float64 may disagree within rounding of a face, nowhere else.
    near_face = np.abs(sdf) < 1e-5
    np.testing.assert_array_equal(keep[~near_face], interval[~near_face])
    np.testing.assert_array_equal(keep[~near_face], (sdf <= 0)[~near_face])


def test_box_filter_shapes():
    assert box_filter(np.zeros((0, 3), np.float32), np.eye(4), HALF).shape == (0,)
    assert box_filter(np.zeros((300, 3)), np.eye(4), HALF).all()  # another bucket size, float64 input
    with unchecked(), pytest.raises(ValueError, match=r"\(N, 3\)"):
        box_filter(np.zeros((4, 2)), np.eye(4), HALF)


# A synthetic grate in its own frame: three bars along x and three along y, 3 cm wide, 8 cm tall, tops at z = 0,
# 40 cm apart, sampled densely on their tops and sides as cameras above would see them.
BAR_W, BAR_H, PITCH = 0.03, 0.08, 0.4


def bar_samples(rng: np.random.Generator, n: int = 60_000) -> np.ndarray:
    along = rng.uniform(-0.6, 0.6, n)
    which = rng.integers(0, 3, n)
    across = (which - 1) * PITCH + rng.uniform(-BAR_W / 2, BAR_W / 2, n)
    z = np.where(rng.random(n) < 0.5, 0.0, rng.uniform(-BAR_H, 0.0, n))
    # Points on the sides: across at a bar's edge.
    side = z < 0
    across[side] = (which[side] - 1) * PITCH + np.where(rng.random(side.sum()) < 0.5, -1, 1) * BAR_W / 2
    xy = np.where(rng.random(n)[:, None] < 0.5, np.c_[along, across], np.c_[across, along])
    return np.c_[xy, z].astype(np.float32)


def synthetic_model(rng: np.random.Generator, n_boxes: int = 48) -> GrizzlyModel:
    T_grizzly_box = make_T(np.eye(3), np.array([0.0, 0.0, 0.4]))
    return build_grizzly_model(
        [bar_samples(rng)], T_grizzly_box, np.array([0.65, 0.65, 0.5]), GrizzlyFilterParams(n_boxes=n_boxes)
    )


@pytest.fixture(scope="module")
def model() -> GrizzlyModel:
    return synthetic_model(np.random.default_rng(0))


def test_both_methods_remove_the_bars_and_keep_what_is_above(model):
    rng = np.random.default_rng(2)
    T_aux_grizzly = make_T(rot_z(0.3), np.array([1.0, -0.5, -0.2]))
    grizzly_filter = GrizzlyFilter(model, T_aux_grizzly)
    on_bars = bar_samples(rng, 5000)
    above = on_bars[on_bars[:, 2] == 0] + np.array([0.0, 0.0, 0.05], np.float32)
    for method in ("spheres", "boxes"):
        params = GrizzlyFilterParams(method=method)
        assert not grizzly_filter.keep(transform_points(T_aux_grizzly, on_bars), params).any(), method
        assert grizzly_filter.keep(transform_points(T_aux_grizzly, above), params).all(), method


def test_methods_agree_near_the_grate(model):
    rng = np.random.default_rng(3)
    grizzly_filter = GrizzlyFilter(model, np.eye(4))
    # The lower half of what the box filter keeps (it starts 3 cm below the grate's top): the grate and rocks on it.
    points = np.c_[rng.uniform(-0.65, 0.65, (50_000, 2)), rng.uniform(-0.03, 0.5, 50_000)].astype(np.float32)
    spheres = grizzly_filter.keep(points, GrizzlyFilterParams(method="spheres"))
    boxes = grizzly_filter.keep(points, GrizzlyFilterParams(method="boxes"))
    assert 1 - spheres.mean() > 0.015 and 1 - boxes.mean() > 0.01  # the test volume does reach the grate
    # They differ by construction in the shell the spheres add about the surface (r = 2 cm), which boxes lack.
    assert (spheres == boxes).mean() >= 0.98


def test_sphere_method_is_the_brute_force_minimum():
    rng = np.random.default_rng(4)
    model = GrizzlyModel(rng.uniform(-0.2, 0.2, (300, 3)), 0.01, np.zeros((1, 3)), np.full((1, 3), 0.01))
    points = rng.uniform(-0.3, 0.3, (2000, 3)).astype(np.float32)
    r = 0.03
    expected = np.linalg.norm(points[:, None] - model.points_grizzly[None], axis=2).min(axis=1) - r > 0
    got = GrizzlyFilter(model, np.eye(4)).keep(points, GrizzlyFilterParams(sphere_radius_m=r))
    np.testing.assert_array_equal(got, expected)
    # Exactly at distance r from a model point: removed (the paper keeps SDF > 0 only).
    on_sphere = model.points_grizzly[:1] + np.array([[0.0, 0.0, 0.03125]], np.float32)
    exact = GrizzlyModel(model.points_grizzly[:1], 0.01, np.zeros((1, 3)), np.zeros((1, 3)))
    assert not GrizzlyFilter(exact, np.eye(4)).keep(on_sphere, GrizzlyFilterParams(sphere_radius_m=0.03125))[0]


@pytest.mark.parametrize("r", [0.005, 0.02, 0.05, 0.095, 0.2])
def test_sphere_method_with_its_distance_grid_equals_the_kd_tree_alone(model, r):
    # The grid decides most points from a cell's distance; any radius, including ones beyond the grid's reach (0.1 m),
    # must give exactly the KD-tree's answer.
    rng = np.random.default_rng(6)
    T_aux_grizzly = make_T(rot_z(0.3), np.array([1.0, -0.5, -0.2]))
    grizzly_filter = GrizzlyFilter(model, T_aux_grizzly)
    points_grizzly = np.c_[rng.uniform(-0.9, 0.9, (40_000, 2)), rng.uniform(-0.2, 0.4, 40_000)]
    points = transform_points(T_aux_grizzly, points_grizzly).astype(np.float32)
    d, _ = grizzly_filter._tree.query(points, k=1)
    np.testing.assert_array_equal(grizzly_filter.keep(points, GrizzlyFilterParams(sphere_radius_m=r)), d > r)


def test_box_method_is_the_brute_force_minimum_box_sdf(model):
    """The candidate grid is only a broad phase: the result is min SDF_box > 0 over all K boxes."""
    rng = np.random.default_rng(5)
    T_aux_grizzly = make_T(rot_z(-0.8), np.array([0.3, 0.2, 0.1]))
    grizzly_filter = GrizzlyFilter(model, T_aux_grizzly)
    assert grizzly_filter.candidates_per_point < len(model.box_centres)
    p_grizzly = np.c_[rng.uniform(-0.8, 0.8, (30_000, 2)), rng.uniform(-0.12, 0.05, 30_000)]
    # Box corners and face centres too, the points a broad phase is likeliest to get wrong.
    signs = np.array([[1, 1, 1], [-1, -1, -1], [1, -1, 0], [0, 0, 1]])
    corners = (model.box_centres[:, None] + signs[None] * model.box_half_extents[:, None]).reshape(-1, 3)
    p_grizzly = np.concatenate([p_grizzly, corners]).astype(np.float32)
    n = len(model.box_centres)
    sdf = np.asarray(boxes_sdf(p_grizzly, model.box_centres, np.tile(np.eye(3, dtype=np.float32), (n, 1, 1)),
                               model.box_half_extents)).min(axis=1)  # fmt: skip
    got = grizzly_filter.keep(transform_points(T_aux_grizzly, p_grizzly), GrizzlyFilterParams(method="boxes"))
    settled = np.abs(sdf) > 1e-5  # the aux round trip moves points by float32 rounding
    np.testing.assert_array_equal(got[settled], (sdf > 0)[settled])
    assert not got[len(p_grizzly) - len(corners) :][settled[len(p_grizzly) - len(corners) :]].any()


def test_grizzly_filter_empty_and_far_points(model):
    grizzly_filter = GrizzlyFilter(model, np.eye(4))
    for method in ("spheres", "boxes"):
        params = GrizzlyFilterParams(method=method)
        assert grizzly_filter.keep(np.zeros((0, 3), np.float32), params).shape == (0,)
        assert grizzly_filter.keep(np.array([[5.0, 5.0, 0.0], [0.0, 0.0, 2.0]]), params).all()


def test_build_reduces_points_and_is_deterministic():
    clouds = [bar_samples(np.random.default_rng(i)) for i in range(2)]
    # Points off the grate that the box filter must drop: the floor below and a wall beside it.
    clutter = np.random.default_rng(9).uniform(-2.0, 2.0, (5000, 3)).astype(np.float32)
    clutter[:, 2] = np.where(np.abs(clutter[:, 2]) < 0.2, -1.0, clutter[:, 2])
    clouds.append(clutter[(np.abs(clutter[:, 0]) > 0.7) | (clutter[:, 2] < -0.2)])
    T_grizzly_box, half = make_T(np.eye(3), np.array([0.0, 0.0, 0.4])), np.array([0.65, 0.65, 0.5])
    params = GrizzlyFilterParams(n_boxes=16, voxel_m=0.02)
    a = build_grizzly_model(clouds, T_grizzly_box, half, params)
    b = build_grizzly_model(clouds, T_grizzly_box, half, params)
    bars = sum(len(c) for c in clouds[:2])
    assert 0 < len(a.points_grizzly) < bars / 4  # voxelised: many snapshot points per voxel
    assert np.all(np.abs(a.points_grizzly[:, :2]) <= 0.65) and np.all(a.points_grizzly[:, 2] >= -0.1)
    assert len(a.box_centres) == 16 and np.all(a.box_half_extents >= 0)
    np.testing.assert_array_equal(a.points_grizzly, b.points_grizzly)
    np.testing.assert_array_equal(a.box_centres, b.box_centres)
    np.testing.assert_array_equal(a.box_half_extents, b.box_half_extents)
    # Every model point lies in its partition's box, so in some box.
    q = np.abs(a.points_grizzly[:, None] - a.box_centres[None]) - a.box_half_extents[None]
    assert np.all(np.any(np.all(q <= 1e-6, axis=2), axis=1))


def test_build_with_too_few_points():
    with pytest.raises(ValueError, match="fewer than the 64 boxes"):
        build_grizzly_model([np.zeros((10, 3), np.float32)], np.eye(4), HALF, GrizzlyFilterParams())


def test_voxelise_means_hand_computed():
    points = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [0.51, 0.0, 0.0], [-0.01, 0.0, 0.0]], np.float32)
    out = voxelise(points, 0.1)[0]
    np.testing.assert_allclose(out, [[-0.01, 0.0, 0.0], [0.02, 0.02, 0.02], [0.51, 0.0, 0.0]], atol=1e-7)


def test_npz_round_trip(tmp_path, model):
    path = tmp_path / "model.npz"
    np.savez_compressed(path, **model.to_arrays())
    loaded = load_grizzly_model(path)
    assert loaded.voxel_m == model.voxel_m
    for name in ("points_grizzly", "box_centres", "box_half_extents"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(model, name))
        assert getattr(loaded, name).dtype == np.float32
    np.savez(path, points_grizzly=model.points_grizzly)
    with pytest.raises(ValueError, match="missing array"):
        load_grizzly_model(path)
