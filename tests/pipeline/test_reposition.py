"""Reposition suggestions on hand-built rocks (box surfaces standing on the grate, whose frame sits at x = 2 m,
z = 0.4 m in the base): where a topple push meets the rock and which way it goes, the baseline's, and which rocks
get one."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.breaking_poses import BreakingPose, ProtoPose, RockCloud
from pipeline.config import ConfigError, RepositionParams
from pipeline.geometry import make_T, transform_points
from pipeline.prioritisation import ScoredPose
from pipeline.reposition import REASONS, push_lines, push_reasons, suggest_pushes

PARAMS = RepositionParams()
T_BASE_GRATE = make_T(np.eye(3), np.array([2.0, 0.0, 0.4]))


def box_points(centre_xy: tuple[float, float], size_xy: tuple[float, float], height: float) -> np.ndarray:
    """(N, 3) grate-frame points every 1 cm on the top and the four sides of a box standing on the grate."""
    (cx, cy), (wx, wy) = centre_xy, size_xy
    xs, ys, zs = (np.arange(-w / 2, w / 2 + 1e-9, 0.01) for w in (wx, wy, height))
    top = np.array([[x, y, height] for x in xs for y in ys])
    sides = [[s * wx / 2, y, z + height / 2] for s in (-1, 1) for y in ys for z in zs]
    sides += [[x, s * wy / 2, z + height / 2] for s in (-1, 1) for x in xs for z in zs]
    return np.concatenate([top, np.array(sides)]) + np.array([cx, cy, 0.0])


def rock_cloud(points_grate: np.ndarray, rock_id: int = 1) -> RockCloud:
    points = transform_points(T_BASE_GRATE, points_grate)
    low, high = points.min(axis=0), points.max(axis=0)
    half = (high - low) / 2
    return RockCloud("pcl", rock_id, points, float(8 * np.prod(half)), (low + high) / 2, np.eye(3), half)


def test_a_topple_push_meets_a_tall_rock_high_on_its_back_and_goes_across_its_short_side_toward_the_centre():
    points = box_points((0.3, 0.0), (0.1, 0.3), 0.3)
    first, second = push_lines(points, PARAMS)
    np.testing.assert_allclose(first.direction_grate, [-1.0, 0.0, 0.0], atol=1e-6)  # x is short, the centre at -x
    np.testing.assert_allclose(second.direction_grate, [1.0, 0.0, 0.0], atol=1e-6)
    top = np.percentile(points[:, 2], 98.0)
    assert first.contact_grate[2] == pytest.approx(top - 0.25 * top, abs=1e-6)
    assert first.contact_grate[0] == pytest.approx(0.35, abs=0.006)  # the face away from the centre
    assert second.contact_grate[0] == pytest.approx(0.25, abs=0.006)
    assert first.stroke_m == pytest.approx(0.1, abs=0.01)  # its width along the push


def test_a_rock_turned_in_the_plane_is_pushed_across_its_own_short_side():
    c, s = np.cos(0.5), np.sin(0.5)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    points = box_points((0.0, 0.0), (0.12, 0.4), 0.25) @ R.T + np.array([0.0, -0.3, 0.0])
    first = push_lines(points, PARAMS)[0]
    short = R @ np.array([1.0, 0.0, 0.0])
    assert abs(first.direction_grate @ short) == pytest.approx(1.0, abs=1e-3)
    assert first.direction_grate[1] > 0  # the sense toward the centre (the rock lies at -y)


def test_the_baseline_pushes_at_half_height_toward_the_centre():
    points = box_points((0.0, 0.3), (0.1, 0.3), 0.3)
    (line,) = push_lines(points, dataclasses.replace(PARAMS, rule="centre"))
    np.testing.assert_allclose(line.direction_grate, [0.0, -1.0, 0.0], atol=1e-9)
    top = np.percentile(points[:, 2], 98.0)
    assert line.contact_grate[2] == pytest.approx(0.5 * top, abs=1e-6)
    assert line.contact_grate[1] == pytest.approx(0.45, abs=0.006)


def test_a_flat_rock_gets_no_push_and_the_parameters_are_checked():
    assert push_lines(box_points((0.0, 0.3), (0.3, 0.3), 0.04), PARAMS) == []
    with pytest.raises(ConfigError, match="contact_depth_share"):
        RepositionParams(contact_depth_share=1.0)
    with pytest.raises(ConfigError, match="min_stroke_m"):
        RepositionParams(min_stroke_m=0.5)
    with pytest.raises(ConfigError, match="rule"):
        RepositionParams(rule="sideways")


def _suggest(rocks, reasons, reaches, obstructed=lambda p, a: np.zeros(len(p), bool)):
    return suggest_pushes(rocks, reasons, T_BASE_GRATE, reaches, obstructed, PARAMS)


def _reach_all(points, axes):
    np.testing.assert_allclose(axes, np.tile([0.0, 0.0, -1.0], (len(points), 1)))  # the chisel held vertical
    return np.ones(len(points), bool), np.zeros((len(points), 4))


def test_a_push_is_offered_where_its_start_and_end_are_reached_and_its_start_is_clear():
    rock = rock_cloud(box_points((0.3, 0.0), (0.1, 0.3), 0.3))
    (push,) = _suggest([rock], [REASONS[0]], _reach_all)
    np.testing.assert_allclose(push.direction_base, [-1.0, 0.0, 0.0], atol=1e-6)
    assert push.start_base[0] == pytest.approx(push.contact_base[0] + PARAMS.standoff_m)
    assert push.end_base[0] == pytest.approx(push.contact_base[0] - push.stroke_m)
    assert push.reason == REASONS[0] and push.rock_id == 1

    def short_of_the_far_side(points, axes):  # no reach beyond x = 2.38 m: the toward-centre push starts at 2.40
        return points[:, 0] < 2.38, np.zeros((len(points), 4))

    (other,) = _suggest([rock], [REASONS[0]], short_of_the_far_side)
    np.testing.assert_allclose(other.direction_base, [1.0, 0.0, 0.0], atol=1e-6)
    assert _suggest([rock], [REASONS[0]], lambda p, a: (np.zeros(len(p), bool), np.zeros((len(p), 4)))) == ()
    assert _suggest([rock], [REASONS[0]], _reach_all, lambda p, a: np.ones(len(p), bool)) == ()
    assert _suggest([rock], [None], _reach_all) == ()


def _scored(position_base, support_m: float, ends_on: str = "bar") -> ScoredPose:
    proto = ProtoPose("pcl", 1, 20, 0.01, np.asarray(position_base, float), np.array([0.0, 0.0, 1.0]))
    pose = BreakingPose(proto, np.array([0.0, 0.0, 1.0]), 0.0, -np.pi, 0.0)
    raw = np.array([1.0, 1.0, 0.01, 0.0, support_m])
    return ScoredPose(pose, np.zeros(4), 0, 1, np.zeros(5), raw, 1.0, 0, ends_on)


def test_a_rock_needs_a_push_without_a_candidate_on_it_or_with_every_pose_on_it_poorly_held():
    rock = rock_cloud(box_points((0.3, 0.0), (0.1, 0.3), 0.3))
    on_top = rock.centre_base + np.array([0.0, 0.0, rock.half_extents[2]])
    elsewhere = on_top + np.array([0.0, 0.6, 0.0])
    assert push_reasons([rock], np.array([elsewhere]), []) == [REASONS[0]]
    assert push_reasons([rock], np.array([on_top]), [_scored(on_top, 0.02)]) == [None]
    assert push_reasons([rock], np.array([on_top]), [_scored(on_top, -0.02)]) == [REASONS[1]]
    assert push_reasons([rock], np.array([on_top]), [_scored(on_top, -0.02, ends_on="")]) == [None]  # not computed
    assert push_reasons([rock], np.array([on_top]), []) == [None]  # a candidate, unreachable: a push won't help


def test_a_rock_needs_a_push_only_after_needing_one_persist_frames_in_a_row():
    from pipeline.reposition import NeedWatch

    params = dataclasses.replace(PARAMS, persist_frames=3)
    watch, here, there = NeedWatch(), np.array([[2.0, 0.0, 0.5]]), np.array([[2.3, 0.0, 0.5]])
    seen = [watch.update(here + 0.01 * k, [True], params, 0.05)[0] for k in range(4)]
    assert seen == [False, False, True, True]  # the rock jitters by 1 cm a frame: still the same rock
    assert not watch.update(there, [True], params, 0.05)[0]  # another rock starts its own count
    watch.update(here, [False], params, 0.05)
    assert not any(watch.update(here, [True], params, 0.05)[0] for _ in range(2))  # a frame with a pose resets it
