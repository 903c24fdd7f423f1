"""Rock segmentation: DBSCAN == brute force (3-D and 6-D), separation and merging, the crease split, cluster filters,
re-projection, volume pins."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from pipeline.clouds import voxelise
from pipeline.config import RockSegmentationParams
from pipeline.rock_segmentation import RockSegment, dbscan, fit_obb, segment_rocks, split_clusters

# The fixtures below are sized for these parameters (a 2.5 cm grid, eps 5 cm), not for whatever the defaults are.
PARAMS = RockSegmentationParams(voxel_m=0.025, eps_m=0.05, min_points=5, min_cluster_points=15)
NO_SPLIT = dataclasses.replace(PARAMS, split_crease_m=0.0)  # the paper's voxels + DBSCAN, without the crease split


def reference_dbscan(points: np.ndarray, eps: float, min_points: int) -> np.ndarray:
    """Textbook DBSCAN on the full distance matrix; a border point takes its nearest core neighbour's cluster."""
    d = np.linalg.norm(points[:, None] - points[None], axis=2)
    near = d <= eps
    core = near.sum(axis=1) >= min_points
    labels = np.full(len(points), -1)
    cluster = 0
    for seed in range(len(points)):
        if not core[seed] or labels[seed] >= 0:
            continue
        labels[seed] = cluster
        stack = [seed]
        while stack:
            p = stack.pop()
            for q in np.flatnonzero(near[p] & core & (labels < 0)):
                labels[q] = cluster
                stack.append(q)
        cluster += 1
    for p in np.flatnonzero(~core):
        candidates = np.flatnonzero(near[p] & core)
        if len(candidates):
            labels[p] = labels[candidates[np.argmin(d[p, candidates])]]
    return labels


def same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal noise and equal clusters up to a renaming of the cluster labels."""
    if not np.array_equal(a < 0, b < 0):
        return False
    pairs = set(zip(a[a >= 0].tolist(), b[b >= 0].tolist(), strict=True))
    return len(pairs) == len({x for x, _ in pairs}) == len({y for _, y in pairs})


def sphere_surface(rng: np.random.Generator, centre, radius: float, n: int, noise_m: float = 0.0) -> np.ndarray:
    directions = rng.normal(size=(n, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return (np.asarray(centre) + directions * radius + rng.normal(0.0, noise_m, (n, 3))).astype(np.float32)


def box_surface(rng: np.random.Generator, size, n: int) -> np.ndarray:
    """n points uniform over the surface of an axis-aligned box of `size`, centred at the origin."""
    size = np.asarray(size, dtype=np.float64)
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]]).repeat(2)
    face = rng.choice(6, n, p=areas / areas.sum())
    points = rng.uniform(-0.5, 0.5, (n, 3)) * size
    axis = face // 2
    points[np.arange(n), axis] = np.where(face % 2, 0.5, -0.5) * size[axis]
    return points.astype(np.float32)


def seen_from_above(
    rng: np.random.Generator, centre, radii, n: int, noise_m: float = 0.003, bumps: float = 0.0
) -> np.ndarray:
    """n points of the part of an ellipsoid's surface the cameras above see (directions with z > -0.3), its radius
    modulated by smooth bumps of relative amplitude `bumps` (a few long waves over the sphere of directions)."""
    directions = rng.normal(size=(3 * n, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    directions = directions[directions[:, 2] > -0.3][:n]
    waves = np.random.default_rng(99).normal(size=(6, 3)) * 2.5
    phases = np.random.default_rng(98).uniform(0, 2 * np.pi, 6)
    radius = 1.0 + bumps * np.cos(directions @ waves.T + phases).sum(axis=1) / np.sqrt(3)
    points = np.asarray(centre) + directions * np.asarray(radii) * radius[:, None]
    return (points + rng.normal(0.0, noise_m, points.shape)).astype(np.float32)


def synthetic_rocks(rng: np.random.Generator, n_points: int = 30_000) -> tuple[np.ndarray, np.ndarray]:
    """A rocks cloud as two cameras above the grate see it -> ((N, 3) float32 points, (N,) rock index 0..6).

    Seven rotated ellipsoids of 0.15-0.45 m resting on z = 0, their upward-facing surfaces sampled with 1.5 cm noise;
    rocks 1 and 2 touch, as do 4 and 5.
    """
    sizes = rng.uniform(0.15, 0.45, (7, 3))
    sizes[:, 2] = np.minimum(sizes[:, 2], sizes[:, :2].min(axis=1))
    xy = np.array([[-0.7, -0.6], [0.0, -0.6], [0.0, -0.6], [0.75, 0.15], [-0.7, 0.3], [-0.7, 0.3], [0.3, 0.85]])
    xy[2, 0] += 0.95 * (sizes[1, 0] + sizes[2, 0]) / 2  # resting rocks press into each other a little
    xy[5, 0] += 0.95 * (sizes[4, 0] + sizes[5, 0]) / 2
    area = sizes[:, 0] * sizes[:, 1] + sizes[:, 2] * (sizes[:, 0] + sizes[:, 1])
    counts = rng.multinomial(n_points, area / area.sum())
    clouds, owners = [], []
    for k in range(7):
        directions = rng.normal(size=(4 * counts[k], 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        directions = directions[directions[:, 2] > -0.3][: counts[k]]
        yaw = Rotation.from_euler("z", rng.uniform(0, np.pi)).as_matrix() if k not in (1, 2, 4, 5) else np.eye(3)
        surface = (directions * sizes[k] / 2) @ yaw.T + [*xy[k], sizes[k, 2] / 2]
        clouds.append(surface + rng.normal(0.0, 0.015, surface.shape))
        owners.append(np.full(len(surface), k))
    return np.concatenate(clouds).astype(np.float32), np.concatenate(owners)


class TestDbscan:
    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_matches_brute_force(self, seed: int):
        rng = np.random.default_rng(seed)
        blobs = [rng.normal(rng.uniform(-1, 1, 3), 0.06, (60, 3)) for _ in range(4)]
        points = np.concatenate([*blobs, rng.uniform(-1.2, 1.2, (60, 3))])
        labels = dbscan(points, 0.1, 5)
        expected = reference_dbscan(points, 0.1, 5)
        assert same_partition(labels, expected)
        assert (expected < 0).sum() > 0 and expected.max() >= 2  # the case has noise and several clusters

    @pytest.mark.parametrize("seed", [0, 1])
    def test_six_dimensional_features_match_brute_force(self, seed: int):
        # The surface-pose clustering's use: (point, weighted normal) pairs. Two blobs share their positions and
        # differ only in the normal coordinates, so only a 6-D metric separates them.
        rng = np.random.default_rng(seed)
        positions = rng.normal(0.0, 0.05, (2, 80, 3))
        normals = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])[:, None] + rng.normal(0.0, 0.02, (2, 80, 3))
        features = np.concatenate([positions, 0.1 * normals], axis=2).reshape(-1, 6)
        features = np.concatenate([features, rng.uniform(-0.3, 0.3, (20, 6))])
        labels = dbscan(features, 0.06, 5)
        assert same_partition(labels, reference_dbscan(features, 0.06, 5))
        first, second = labels[:80], labels[80:160]
        assert (first >= 0).mean() > 0.9 and (second >= 0).mean() > 0.9
        assert len(set(first[first >= 0])) == len(set(second[second >= 0])) == 1
        assert set(first[first >= 0]) != set(second[second >= 0])
        by_position = dbscan(features[:, :3], 0.06, 5)[:160]
        assert len(set(by_position[by_position >= 0])) == 1  # the positions alone merge them

    def test_one_dimensional_input(self):
        assert dbscan(np.array([0.0, 0.01, 0.02, 5.0, 5.01, 9.0]), 0.05, 2).tolist() == [0, 0, 0, 1, 1, -1]

    def test_core_partition_matches_open3d(self):
        from pipeline.o3d import o3d

        rng = np.random.default_rng(3)
        points = np.concatenate([rng.normal(rng.uniform(-1, 1, 3), 0.07, (80, 3)) for _ in range(4)])
        ours = dbscan(points, 0.08, 6)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        theirs = np.asarray(cloud.cluster_dbscan(0.08, 6))
        core = (np.linalg.norm(points[:, None] - points[None], axis=2) <= 0.08).sum(axis=1) >= 6
        assert np.array_equal(ours < 0, theirs < 0)
        assert same_partition(ours[core], theirs[core])

    def test_labels_numbered_by_first_core_point(self):
        points = np.array([[5.0, 0, 0], [5.01, 0, 0], [0.0, 0, 0], [0.01, 0, 0], [9.0, 0, 0]])
        assert dbscan(points, 0.05, 2).tolist() == [0, 0, 1, 1, -1]

    def test_border_point_joins_nearest_core(self):
        # Cores at 0.1 and -0.09 (each with two private neighbours); the border point at 0 is within eps of both.
        points = np.array([[0.1], [0.16], [0.19], [-0.09], [-0.15], [-0.18], [0.0]]) * [1.0, 0.0, 0.0]
        assert dbscan(points, 0.1, 4).tolist() == [0, 0, 0, 1, 1, 1, 1]

    def test_min_points_counts_the_point_itself(self):
        pair = np.array([[0.0, 0, 0], [0.01, 0, 0]])
        assert dbscan(pair, 0.05, 2).tolist() == [0, 0]
        assert dbscan(pair, 0.05, 3).tolist() == [-1, -1]

    @pytest.mark.parametrize("n", [0, 1])
    @pytest.mark.parametrize("d", [1, 3, 6])
    def test_degenerate_sizes(self, n: int, d: int):
        labels = dbscan(np.zeros((n, d)), 0.1, 1)
        assert labels.shape == (n,) and labels.dtype == np.int64
        assert labels.tolist() == [0] * n


class TestVoxelise:
    def test_means_and_map(self):
        points = np.array([[0.001, 0.001, 0.001], [0.009, 0.009, 0.009], [0.015, 0.0, 0.0]], dtype=np.float32)
        voxels, voxel_of_point = voxelise(points, 0.01)
        assert voxels.shape == (2, 3)
        assert voxel_of_point[0] == voxel_of_point[1] != voxel_of_point[2]
        np.testing.assert_allclose(voxels[voxel_of_point[0]], [0.005] * 3, atol=1e-7)
        np.testing.assert_allclose(voxels[voxel_of_point[2]], [0.015, 0, 0], atol=1e-7)

    def test_empty(self):
        voxels, voxel_of_point = voxelise(np.zeros((0, 3), np.float32), 0.02)
        assert voxels.shape == (0, 3) and voxel_of_point.shape == (0,)


class TestObb:
    def test_rotated_box_pin(self):
        rng = np.random.default_rng(4)
        R = Rotation.from_euler("zyx", [0.7, 0.2, -0.3]).as_matrix()
        points = box_surface(rng, (0.4, 0.2, 0.1), 20_000) @ R.T + [1.0, -2.0, 0.5]
        centre, axes, half = fit_obb(points)
        np.testing.assert_allclose(half, [0.2, 0.1, 0.05], atol=2e-3)
        np.testing.assert_allclose(centre, [1.0, -2.0, 0.5], atol=2e-3)
        np.testing.assert_allclose(np.abs(axes.T @ R), np.eye(3), atol=1e-2)
        np.testing.assert_allclose(axes.T @ axes, np.eye(3), atol=1e-12)
        assert np.linalg.det(axes) == pytest.approx(1.0)

    def test_single_point(self):
        centre, axes, half = fit_obb(np.array([[1.0, 2.0, 3.0]]))
        np.testing.assert_allclose(centre, [1, 2, 3])
        np.testing.assert_allclose(half, 0.0)
        assert np.linalg.det(axes) == pytest.approx(1.0)


class TestSplitClusters:
    """The crease split at the default parameters, on voxels of the default size, as segment_rocks gives it."""

    @staticmethod
    def voxels_and_dbscan(points: np.ndarray, params: RockSegmentationParams) -> tuple[np.ndarray, np.ndarray]:
        voxels, _ = voxelise(points, params.voxel_m)
        return voxels, dbscan(voxels, params.eps_m, params.min_points)

    def test_splits_two_touching_spheres_that_dbscan_merges(self):
        rng = np.random.default_rng(20)
        params = RockSegmentationParams()
        points = np.concatenate(
            [
                seen_from_above(rng, (0, 0, 0.15), [0.15] * 3, 8000),
                seen_from_above(rng, (0.29, 0.02, 0.12), [0.12] * 3, 5000),
            ]
        )
        voxels, clusters = self.voxels_and_dbscan(points, params)
        assert clusters.max() == 0 and (clusters == 0).mean() > 0.99  # DBSCAN: one cluster
        parts = split_clusters(voxels, clusters, params)
        assert parts.max() == 1
        # Each sphere is one part: the voxels' parts agree with the nearer centre, away from the contact.
        owner = np.where(
            np.linalg.norm(voxels[:, :2] - [0.29, 0.02], axis=1) < np.linalg.norm(voxels[:, :2], axis=1), 1, 0
        )
        far = np.abs(voxels[:, 0] - 0.15) > 0.04
        assert same_partition(parts[far & (parts >= 0)], owner[far & (parts >= 0)])
        segments, labels = segment_rocks(points, params)
        assert len(segments) == 2
        assert np.mean(labels[:8000] == labels[0]) > 0.97 and np.mean(labels[8000:] == labels[-1]) > 0.97

    @pytest.mark.parametrize("seed", [21, 22, 23])
    def test_keeps_one_bumpy_ellipsoid_whole(self, seed: int):
        rng = np.random.default_rng(seed)
        params = RockSegmentationParams()
        radii = rng.uniform(0.1, 0.22, 3)
        points = seen_from_above(rng, (0, 0, radii[2]), radii, 12_000, bumps=0.06)
        voxels, clusters = self.voxels_and_dbscan(points, params)
        assert clusters.max() == 0
        assert np.array_equal(split_clusters(voxels, clusters, params), clusters)
        segments, _ = segment_rocks(points, params)
        assert len(segments) == 1

    def test_noise_and_separate_clusters_kept(self):
        rng = np.random.default_rng(24)
        params = RockSegmentationParams()
        points = np.concatenate(
            [seen_from_above(rng, (0, 0, 0.1), [0.1] * 3, 3000), seen_from_above(rng, (0.5, 0, 0.1), [0.1] * 3, 3000)]
        )
        labels = np.r_[np.zeros(3000, np.int64), np.ones(3000, np.int64)]
        labels[::50] = -1
        assert np.array_equal(split_clusters(points, labels, params), labels)

    def test_disabled_and_empty(self):
        params = RockSegmentationParams(split_crease_m=0.0)
        points, _ = synthetic_rocks(np.random.default_rng(25), 6000)
        labels = np.zeros(len(points), np.int64)
        assert np.array_equal(split_clusters(points, labels, params), labels)
        assert split_clusters(np.zeros((0, 3)), np.zeros(0, np.int64), RockSegmentationParams()).shape == (0,)
        assert split_clusters(np.zeros((4, 3)), np.full(4, -1), RockSegmentationParams()).tolist() == [-1] * 4


class TestSegmentRocks:
    @pytest.mark.parametrize("params", [PARAMS, NO_SPLIT], ids=["split", "dbscan"])
    def test_separates_spheres_10cm_apart(self, params: RockSegmentationParams):
        rng = np.random.default_rng(5)
        apart = np.concatenate(
            [sphere_surface(rng, (0, 0, 0), 0.15, 4000), sphere_surface(rng, (0.4, 0, 0), 0.15, 4000)]
        )
        segments, labels = segment_rocks(apart, params)
        assert len(segments) == 2
        assert len(set(labels[:4000])) == 1 and len(set(labels[4000:])) == 1 and labels[0] != labels[4000]

    def test_dbscan_merges_touching_spheres_and_the_split_separates_them(self):
        rng = np.random.default_rng(5)
        touching = np.concatenate(
            [sphere_surface(rng, (0, 0, 0), 0.15, 4000), sphere_surface(rng, (0.3, 0, 0), 0.15, 4000)]
        )
        segments, labels = segment_rocks(touching, NO_SPLIT)
        assert len(segments) == 1 and np.all(labels == 1)
        segments, labels = segment_rocks(touching, PARAMS)
        assert len(segments) == 2
        assert np.mean(labels[:4000] == labels[0]) > 0.97 and np.mean(labels[4000:] == labels[-1]) > 0.97

    def test_segment_fields_and_labels_agree(self):
        points, _ = synthetic_rocks(np.random.default_rng(6), 12_000)
        segments, labels = segment_rocks(points, PARAMS)
        assert labels.shape == (len(points),) and labels.dtype == np.int64
        assert [s.rock_id for s in segments] == list(range(1, len(segments) + 1))
        for s in segments:
            assert isinstance(s, RockSegment)
            assert np.array_equal(s.point_indices, np.flatnonzero(labels == s.rock_id))
            assert s.centre.shape == (3,) and s.rotation.shape == (3, 3) and s.half_extents.shape == (3,)
            assert s.volume_m3 == pytest.approx(8 * np.prod(s.half_extents))
            local = np.abs((points[s.point_indices] - s.centre) @ s.rotation)
            assert np.all(local <= s.half_extents + 1e-6)

    def test_synthetic_scene_gives_its_five_groups_without_the_split(self):
        points, owner = synthetic_rocks(np.random.default_rng(7))
        segments, labels = segment_rocks(points, NO_SPLIT)
        # Touching rocks merge (1 with 2, 4 with 5): seven rocks, five segments, each the union of its rocks.
        groups = np.array([0, 1, 1, 2, 3, 3, 4])[owner]
        gaps = [cKDTree(points[groups == g]).query(points[groups != g])[0].min() for g in range(5)]
        assert min(gaps) > 0.08  # the fixture's separate groups are apart by more than eps plus noise
        assert len(segments) == 5
        assert same_partition(labels - 1, groups)

    def test_split_only_refines_the_dbscan_groups(self):
        points, owner = synthetic_rocks(np.random.default_rng(7))
        segments, _ = segment_rocks(points, PARAMS)
        groups = np.array([0, 1, 1, 2, 3, 3, 4])[owner]
        assert len(segments) >= 5
        assert all(len(set(groups[s.point_indices])) == 1 for s in segments)

    def test_clusters_below_min_cluster_points_dropped(self):
        rng = np.random.default_rng(8)
        rock = sphere_surface(rng, (0, 0, 0), 0.15, 3000)
        pebble = sphere_surface(rng, (1, 0, 0), 0.02, 300)  # dense, but ~12 voxels
        params = dataclasses.replace(PARAMS, min_extent_m=0.0)
        segments, labels = segment_rocks(np.concatenate([rock, pebble]), params)
        assert len(segments) == 1
        assert np.all(labels[:3000] == 1) and np.all(labels[3000:] == 0)

    def test_clusters_outside_the_extents_dropped(self):
        rng = np.random.default_rng(9)
        rock = sphere_surface(rng, (0, 0, 0), 0.15, 3000)
        bar = np.column_stack([rng.uniform(-1.0, 1.0, 3000), rng.uniform(-0.02, 0.02, (3000, 2))]) + np.array([0, 1, 0])
        patch = np.column_stack([rng.uniform(-0.02, 0.02, (300, 2)), np.zeros(300)]) + np.array([0, -1, 0])
        params = dataclasses.replace(PARAMS, min_cluster_points=1)
        segments, labels = segment_rocks(np.concatenate([rock, bar, patch]).astype(np.float32), params)
        assert len(segments) == 1
        assert np.all(labels[:3000] == 1) and np.all(labels[3000:] == 0)

    def test_clusters_below_min_top_dropped(self):
        # A grate leftover: a 0.24 x 0.1 m patch within 4 cm of the grate's top (z = 0 in the aux frame), as many
        # voxels as a small rock, beside a rock resting on the grate.
        rng = np.random.default_rng(16)
        rock = seen_from_above(rng, (0, 0, 0.1), [0.12, 0.1, 0.1], 4000)
        patch = np.column_stack([rng.uniform(-0.12, 0.12, (2000, 1)) + 0.6, rng.uniform(-0.05, 0.05, 2000)])
        patch = np.column_stack([patch, rng.uniform(0.0, 0.04, 2000)]).astype(np.float32)
        points = np.concatenate([rock, patch])
        segments, labels = segment_rocks(points, PARAMS)
        assert len(segments) == 1 and np.all(labels[:4000] == 1) and np.all(labels[4000:] == 0)
        segments, _ = segment_rocks(points, dataclasses.replace(PARAMS, min_top_m=-1e9))
        assert len(segments) == 2

    def test_reprojection_returns_every_point_of_the_rock(self):
        rng = np.random.default_rng(15)
        rock = sphere_surface(rng, (0, 0, 0), 0.2, 20_000, noise_m=0.01)
        stray = np.array([[2.0, 2.0, 2.0]], dtype=np.float32)
        segments, labels = segment_rocks(np.concatenate([rock, stray]), PARAMS)
        assert len(segments) == 1
        assert np.array_equal(segments[0].point_indices, np.arange(20_000))
        assert labels[-1] == 0

    def test_reprojection_takes_sparse_points_inside_the_box(self):
        # Points too sparse to be core voxels, inside the rock's box, are the rock's (the paper's rule).
        rng = np.random.default_rng(10)
        rock = sphere_surface(rng, (0, 0, 0), 0.2, 8000)
        inner = np.array([[0.0, 0.0, 0.0], [0.05, -0.05, 0.02]], dtype=np.float32)
        segments, labels = segment_rocks(np.concatenate([rock, inner]), PARAMS)
        assert len(segments) == 1 and np.all(labels == 1)

    def test_overlapping_boxes_assign_to_nearest_cluster(self):
        # An L-shaped rock whose box covers its inner corner, where a small rock lies; single points there are
        # DBSCAN noise inside both boxes (the small rock's centre) or inside the L's only.
        rng = np.random.default_rng(11)
        arm_x = box_surface(rng, (0.6, 0.1, 0.1), 6000) + np.array([0.3, 0.05, 0.05])
        arm_y = box_surface(rng, (0.1, 0.5, 0.1), 5000) + np.array([0.05, 0.35, 0.05])
        pebble = sphere_surface(rng, (0.3, 0.3, 0.05), 0.07, 3000)
        lone = np.array([[0.3, 0.3, 0.05], [0.17, 0.17, 0.05]], dtype=np.float32)
        points = np.concatenate([arm_x, arm_y, pebble, lone]).astype(np.float32)
        segments, labels = segment_rocks(points, dataclasses.replace(PARAMS, min_extent_m=0.0))
        assert len(segments) == 2
        l_rock, small = labels[0], labels[11_000]
        assert l_rock != small and np.all(labels[:11_000] == l_rock) and np.all(labels[11_000:14_000] == small)
        box = segments[l_rock - 1]
        assert np.all(np.abs((lone - box.centre) @ box.rotation) <= box.half_extents)  # the L's box covers both
        assert labels[-2] == small and labels[-1] == l_rock

    def test_box_volume_pin(self):
        points = box_surface(np.random.default_rng(12), (0.4, 0.2, 0.1), 30_000)
        R = Rotation.from_euler("z", 0.4).as_matrix()
        segments, _ = segment_rocks((points @ R.T + [0.3, 0.1, 0.2]).astype(np.float32), PARAMS)
        assert len(segments) == 1
        assert segments[0].volume_m3 == pytest.approx(0.008, rel=0.03)
        np.testing.assert_allclose(np.sort(segments[0].half_extents), [0.05, 0.1, 0.2], atol=2e-3)

    @pytest.mark.parametrize("n", [0, 1])
    def test_degenerate_sizes(self, n: int):
        segments, labels = segment_rocks(np.zeros((n, 3), np.float32), PARAMS)
        assert segments == [] and labels.shape == (n,) and labels.dtype == np.int64
        assert np.all(labels == 0)

    def test_all_noise(self):
        points = np.random.default_rng(13).uniform(-2, 2, (500, 3)).astype(np.float32)
        segments, labels = segment_rocks(points, PARAMS)
        assert segments == [] and np.all(labels == 0)

    def test_deterministic(self):
        points, _ = synthetic_rocks(np.random.default_rng(14), 10_000)
        first, labels_first = segment_rocks(points, PARAMS)
        second, labels_second = segment_rocks(points.copy(), PARAMS)
        assert np.array_equal(labels_first, labels_second)
        for s, t in zip(first, second, strict=True):
            assert np.array_equal(s.point_indices, t.point_indices)
            assert np.array_equal(s.rotation, t.rotation) and np.array_equal(s.half_extents, t.half_extents)
