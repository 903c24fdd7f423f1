"""The site's numbers: the grate's occupancy, the rocks too large to pass, the time since the grate was clear."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.breaking_poses import RockCloud
from pipeline.grizzly_model import GrizzlyDescription
from pipeline.site import SiteWatch, grate_occupancy, oversize_count

T_BASE_GRATE = np.eye(4)
T_BASE_GRATE[:3, 3] = (2.0, 0.5, -1.0)  # the grate's top centre, away from the base


def square(x: float, y: float, side: float) -> np.ndarray:
    """A rock's top: points over a side x side square centred at (x, y) of the grate, in the base frame."""
    u = np.linspace(-side / 2, side / 2, 20)
    xx, yy = np.meshgrid(u + x, u + y)
    grate = np.column_stack([xx.ravel(), yy.ravel(), np.full(xx.size, 0.1)])
    return grate + T_BASE_GRATE[:3, 3]


def test_occupancy_is_the_share_of_the_grate_under_the_rocks_footprints() -> None:
    rocks = [square(-0.3, 0.0, 0.2), square(0.3, 0.2, 0.4)]
    assert grate_occupancy(rocks, T_BASE_GRATE, 1.0) == pytest.approx((0.2**2 + 0.4**2) / 1.0, rel=0.08)
    assert grate_occupancy([], T_BASE_GRATE, 1.0) == 0.0
    # A rock half off the grate covers only its part on it.
    assert grate_occupancy([square(0.5, 0.0, 0.2)], T_BASE_GRATE, 1.0) == pytest.approx(0.02, rel=0.15)


def test_a_rock_is_too_large_when_its_middle_side_exceeds_the_opening() -> None:
    half_extents = [np.array([0.3, 0.04, 0.03]), np.array([0.2, 0.16, 0.1]), np.array([0.05, 0.12, 0.02])]
    # Sides 0.6 x 0.08 x 0.06 and 0.1 x 0.24 x 0.04 pass a 0.25 m opening long axis first; 0.4 x 0.32 x 0.2 does not.
    assert oversize_count(half_extents, 0.25) == 1
    # Through a 0.09 m one, only the first passes: its middle side is 0.08 m, the third's 0.1 m.
    assert oversize_count(half_extents, 0.09) == 2


def test_the_time_since_clear_counts_from_the_last_frame_without_rocks() -> None:
    watch = SiteWatch()
    points = square(0, 0, 0.2)
    rock = [RockCloud("pcl", 1, points, 0.002, points.mean(axis=0), np.eye(3), np.array([0.1, 0.1, 0.05]))]
    grate = GrizzlyDescription(T_BASE_GRATE, T_BASE_GRATE, np.ones(3), size_m=1.0, opening_m=0.25)
    first = watch.update(0.0, rock, 3, 0, grate)
    assert first.since_clear_s is None and first.rocks == 1 and first.offered == 3 and first.oversize == 0
    assert watch.update(1.0, [], 0, 0, grate).since_clear_s == 0.0
    later = watch.update(3.5, rock, 2, 1, grate)
    assert later.since_clear_s == pytest.approx(2.5) and later.visited == 1
    unknown = watch.update(4.0, rock, 2, 1, None)  # a site without its grate's geometry
    assert unknown.occupancy is None and unknown.oversize is None and unknown.since_clear_s == pytest.approx(3.0)
