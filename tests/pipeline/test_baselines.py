"""The Centroid baseline: one pose per rock, at the highest point near the centroid, orthogonal to the grate."""

from __future__ import annotations

import numpy as np

from pipeline.baselines import centroid_poses, centroid_position
from pipeline.breaking_poses import RockCloud, SwingAxis, generate_poses
from pipeline.config import PoseGenerationParams
from pipeline.rock_segmentation import fit_obb

AXIS = SwingAxis(np.zeros(3), np.array([0.0, 0.0, 1.0]))
UP = np.array([0.0, 0.0, 1.0])
PARAMS = PoseGenerationParams()


def wedge(tilt_deg: float, rng: np.random.Generator) -> RockCloud:
    """A 0.3 x 0.3 m block whose top face rises by tilt_deg towards +x (away from the machine), 1 cm spacing."""
    g = np.arange(-0.15, 0.15 + 1e-9, 0.01)
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    top = np.column_stack([2.0 + x, y, 0.6 + np.tan(np.deg2rad(tilt_deg)) * x + rng.normal(0, 0.001, len(x))])
    centre, rotation, half = fit_obb(top)
    return RockCloud("pcl", 3, top, float(8 * np.prod(half)), centre, rotation, half)


def test_centroid_gives_one_vertical_pose_where_the_surface_generator_follows_the_face():
    rock = wedge(12.0, np.random.default_rng(0))
    centroid = centroid_poses([rock], "pcl", AXIS, UP, PARAMS)
    assert len(centroid.poses) == 1
    (baseline,) = centroid.poses
    np.testing.assert_allclose(baseline.strike_axis_base, [0.0, 0.0, -1.0], atol=1e-12)
    assert baseline.proto.rock_id == 3 and baseline.proto.rock_volume_m3 == rock.volume_m3

    surface = generate_poses([rock], "pcl", AXIS, PARAMS)
    assert len(surface.poses) >= 1
    for pose in surface.poses:  # strikes into the inclined face along its normal, which faces the machine (-x)
        assert abs(np.rad2deg(pose.tilt_rad) - 12.0) < 1.5
        assert pose.strike_axis_base[0] > 0.1


def test_centroid_position_is_the_highest_point_of_the_central_rectangle():
    rock = wedge(12.0, np.random.default_rng(1))
    position = centroid_position(rock, UP, 0.5)
    # The rectangle spans half the box: |x - 2| <= 0.075, so the highest point is at its far (+x) edge.
    assert abs(position[0] - 2.075) < 0.011 and abs(position[1]) <= 0.075 + 1e-9
    inside = (np.abs(rock.points_base[:, 0] - 2.0) <= 0.076) & (np.abs(rock.points_base[:, 1]) <= 0.076)
    assert position[2] == rock.points_base[inside, 2].max()
    # A larger rectangle reaches higher points, near the top edge (the box follows the face, so its flattened
    # rectangle is cos(12 deg) of the face's extent).
    assert centroid_position(rock, UP, 1.0)[2] > position[2] + 0.01


def test_a_steep_rock_still_gets_a_centroid_pose_but_no_surface_pose():
    rock = wedge(40.0, np.random.default_rng(2))
    assert len(centroid_poses([rock], "pcl", AXIS, UP, PARAMS).poses) == 1
    assert len(generate_poses([rock], "pcl", AXIS, PARAMS).poses) == 0


def test_at_most_one_pose_per_rock():
    rng = np.random.default_rng(3)
    rocks = [wedge(5.0, rng), wedge(10.0, rng)]
    assert len(centroid_poses(rocks, "pcl", AXIS, UP, PARAMS).poses) == 2
    assert centroid_poses([], "pcl", AXIS, UP, PARAMS).poses == ()
