"""The support criterion on hand-built scenes (grate frame = base frame, bars along x at y = +-0.1 m, their tops at
z = 0): a rock on two bars, a rock over an opening, a rock leaning on another."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import PrioritisationParams
from pipeline.support import ENDS_ON, GrateTops, pose_support

PARAMS = PrioritisationParams()
DOWN = np.array([0.0, 0.0, -1.0])


def bars(*ys: float) -> GrateTops:
    """Bar tops (2 cm wide, along x over [-0.5, 0.5]) centred at the given y, sampled every 5 mm."""
    x = np.arange(-0.5, 0.5001, 0.005)
    rows = [np.column_stack([x, np.full_like(x, y + dy), np.zeros_like(x)]) for y in ys for dy in (-0.01, 0, 0.01)]
    return GrateTops.from_model(np.concatenate(rows), np.eye(4), cell_m=0.01)


def slab(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float | None = None) -> np.ndarray:
    """A rock's visible top: a grid over [x0, x1] x [y0, y1], its height going from z0 at x0 to z1 at x1."""
    x, y = np.meshgrid(np.arange(x0, x1 + 1e-9, 0.01), np.arange(y0, y1 + 1e-9, 0.01))
    z = z0 + (x - x0) / (x1 - x0) * ((z0 if z1 is None else z1) - z0)
    return np.column_stack([x.ravel(), y.ravel(), z.ravel()])


def support(positions: list, rock: list, rocks: list, grate: GrateTops, axes: np.ndarray = DOWN):
    positions = np.array(positions, float)
    return pose_support(positions, np.tile(axes, (len(positions), 1)), np.array(rock), rocks, grate, PARAMS)


def test_a_rock_on_two_bars_is_held_between_them_and_its_strike_lines_end_on_a_bar_or_the_opening() -> None:
    rock = slab(-0.1, 0.1, -0.13, 0.13, 0.1)
    found = support([[0.0, 0.0, 0.1], [0.0, 0.1, 0.1]], [0, 0], [rock], bars(-0.1, 0.1))
    # The supports are the bar tops under the rock: a rectangle x in [-0.1, 0.1], y in [-0.11, 0.11].
    assert found.margin_m[0] == pytest.approx(0.1, abs=0.006)  # nearest edges: x = +-0.1
    assert 0 < found.margin_m[1] < found.margin_m[0]  # near the rectangle's edge
    assert [ENDS_ON[k] for k in found.ends_on] == ["opening", "bar"]
    np.testing.assert_allclose(found.ground_grate, [[0.0, 0.0], [0.0, 0.1]], atol=1e-9)


def test_a_rock_over_an_opening_on_one_bar_is_held_by_that_bar_only() -> None:
    rock = slab(-0.05, 0.05, 0.03, 0.11, 0.06)
    found = support([[0.0, 0.06, 0.06], [0.0, 0.1, 0.06]], [0, 0], [rock], bars(-0.1, 0.1))
    # Its supports are the strip y in [0.09, 0.11] under it: 3 cm from the pose.
    assert found.margin_m[0] == pytest.approx(-0.03, abs=0.008)
    assert found.margin_m[1] >= 0  # over the bar
    assert ENDS_ON[found.ends_on[0]] == "opening" and ENDS_ON[found.ends_on[1]] == "bar"
    on_two_bars = support([[0.0, 0.0, 0.1]], [0], [slab(-0.1, 0.1, -0.13, 0.13, 0.1)], bars(-0.1, 0.1))
    assert found.margin_m[0] < 0 < on_two_bars.margin_m[0]


def test_a_rock_leaning_on_another_is_held_where_it_touches_it() -> None:
    below = slab(-0.12, 0.12, -0.12, 0.12, 0.1)  # on the bars at y = +-0.1
    leaning = slab(0.125, 0.25, -0.04, 0.04, 0.11, 0.03)  # over the opening, its high end on the first one's edge
    grate = bars(-0.1, 0.1)
    found = support([[0.24, 0.0, 0.04], [0.14, 0.0, 0.1]], [1, 1], [below, leaning], grate)
    # Held only along x ~ 0.125 where it touches the first rock: its far end is far outside, clipped.
    assert found.margin_m[0] == pytest.approx(-PARAMS.support_clip_m)
    assert found.margin_m[1] == pytest.approx(-0.015, abs=0.008)
    assert ENDS_ON[found.ends_on[0]] == "opening"
    # Struck next to the first rock, the line meets it before the grate.
    found = support([[0.14, 0.0, 0.1]], [1], [below, leaning], grate, axes=np.array([-0.6, 0.0, -0.8]))
    assert ENDS_ON[found.ends_on[0]] == "rock"
    # The first rock is not held by the one leaning on it: its supports stay the bar tops under it.
    on_bars = support([[0.0, 0.0, 0.1]], [0], [below, leaning], grate)
    alone = support([[0.0, 0.0, 0.1]], [0], [below], grate)
    assert on_bars.margin_m[0] == pytest.approx(alone.margin_m[0])


def test_without_any_support_seen_the_margin_is_the_lowest() -> None:
    found = support([[0.0, 0.0, 0.05]], [0], [slab(-0.05, 0.05, -0.05, 0.05, 0.05)], bars(-0.3))
    assert found.margin_m[0] == -PARAMS.support_clip_m and ENDS_ON[found.ends_on[0]] == "opening"
