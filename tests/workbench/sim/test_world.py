import dataclasses

import numpy as np
import pytest

from pipeline.geometry import make_T, rot_z
from pipeline.o3d import o3d
from workbench.sim.scene import SurfaceKind
from workbench.sim.source import default_rig
from workbench.sim.world import (
    bar_centres_m,
    box_sdf,
    floor_mesh,
    floor_z_base,
    grate_boxes,
    grate_layout,
    grate_meshes,
)

RIG = default_rig()
GRATE = RIG.grate
TOP = GRATE.T_base_grizzly[:3, 3]


def _bar_edges_across(axis: int) -> np.ndarray:
    """Sorted (lo, hi) edges, along `axis`, of the top-level boxes (bars and frame) that run across it."""
    centres, halves, _ = grate_boxes(GRATE)
    at_top = np.isclose(centres[:, 2] + halves[:, 2], TOP[2])
    across = at_top & (halves[:, axis] < halves[:, 1 - axis])
    lo = centres[across, axis] - halves[across, axis]
    hi = centres[across, axis] + halves[across, axis]
    order = np.argsort(lo)
    return np.stack([lo[order], hi[order]], axis=1)


@pytest.mark.parametrize("axis", [0, 1])
def test_openings_are_the_rigs_opening(axis):
    edges = _bar_edges_across(axis)
    gaps = edges[1:, 0] - edges[:-1, 1]
    np.testing.assert_allclose(gaps, GRATE.opening_m, atol=1e-12)
    inner = edges[1:-1]  # the first and last are the frame
    np.testing.assert_allclose(inner[:, 1] - inner[:, 0], GRATE.bar_width_m, atol=1e-12)
    np.testing.assert_allclose([edges[0, 0], edges[-1, 1]], TOP[axis] + np.array([-1, 1]) * GRATE.size_m / 2)


def test_boxes_span_the_footprint_from_floor_to_top():
    centres, halves, _ = grate_boxes(GRATE)
    assert centres.shape == halves.shape and centres.shape[1] == 3 and np.all(halves > 0)
    lo, hi = (centres - halves).min(axis=0), (centres + halves).max(axis=0)
    np.testing.assert_allclose(lo, [*(TOP[:2] - GRATE.size_m / 2), 0.0], atol=1e-12)
    np.testing.assert_allclose(hi, [*(TOP[:2] + GRATE.size_m / 2), TOP[2]], atol=1e-12)


def test_grate_mesh_is_exactly_the_union_of_the_boxes():
    (mesh,) = grate_meshes(GRATE)
    assert mesh.kind == SurfaceKind.GRATE and mesh.triangles.dtype == np.int32
    centres, halves, _ = grate_boxes(GRATE)
    # Every mesh vertex is on the union's boundary ...
    np.testing.assert_allclose(box_sdf(mesh.vertices, centres, halves).min(axis=1), 0.0, atol=1e-9)
    # ... and the mesh encloses exactly the points inside some box.
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh.vertices.astype(np.float32), mesh.triangles.astype(np.uint32))
    rng = np.random.default_rng(0)
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    points = rng.uniform(lo, hi, (20000, 3))
    sdf = box_sdf(points, centres, halves).min(axis=1)
    points, sdf = points[np.abs(sdf) > 1e-4], sdf[np.abs(sdf) > 1e-4]
    occupied = scene.compute_occupancy(o3d.core.Tensor(points.astype(np.float32))).numpy() > 0.5
    np.testing.assert_array_equal(occupied, sdf < 0)
    assert (sdf < 0).sum() > 100  # the sample did hit the steel


def test_floor_top_is_z0_and_covers_the_scene():
    floor = floor_mesh(RIG)
    assert floor.kind == SurfaceKind.FLOOR
    assert floor.vertices[:, 2].max() == 0.0 == floor_z_base(RIG)
    lo, hi = floor.vertices[:, :2].min(axis=0), floor.vertices[:, :2].max(axis=0)
    assert np.all(lo < [0.0, -GRATE.size_m]) and np.all(hi > TOP[:2] + GRATE.size_m)


@pytest.mark.parametrize(
    ("size_m", "opening_m", "bar_width_m"), [(1.5, 0.12, 0.03), (1.2, 0.10, 0.025), (2.0, 0.2, 0.05)]
)
def test_a_grate_of_any_size_has_equal_openings_inside_a_frame(size_m, opening_m, bar_width_m):
    grate = dataclasses.replace(GRATE, size_m=size_m, opening_m=opening_m, bar_width_m=bar_width_m)
    n, frame_width = grate_layout(grate)
    assert n >= 2 and frame_width >= 2 * bar_width_m - 1e-12
    # The openings, the bars between them and the two frame sides make up the side exactly.
    assert n * opening_m + (n - 1) * bar_width_m + 2 * frame_width == pytest.approx(size_m, abs=1e-12)
    bars = bar_centres_m(grate)
    np.testing.assert_allclose(np.diff(bars), opening_m + bar_width_m, atol=1e-12)
    np.testing.assert_allclose(bars, -bars[::-1], atol=1e-12)  # symmetric about the centre


def test_a_grate_turned_about_z_turns_its_boxes_with_it():
    turned = dataclasses.replace(GRATE, T_base_grizzly=make_T(rot_z(0.4), TOP))
    centres, halves, _ = grate_boxes(GRATE)
    centres_t, halves_t, R_t = grate_boxes(turned)
    np.testing.assert_allclose(R_t, rot_z(0.4))
    np.testing.assert_array_equal(halves_t, halves)
    np.testing.assert_allclose(centres_t - TOP, (centres - TOP) @ rot_z(0.4).T, atol=1e-12)


def test_a_tilted_grate_is_refused():
    from pipeline.geometry import rot_x

    with pytest.raises(ValueError, match="level grates only"):
        grate_boxes(dataclasses.replace(GRATE, T_base_grizzly=make_T(rot_x(0.1), TOP)))
