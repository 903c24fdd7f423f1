"""The pose processor: normalisation, temporal consistency, redundancy filtering, scoring and the visited pose."""

from __future__ import annotations

import dataclasses
from dataclasses import replace

import numpy as np
import pytest

from pipeline.breaking_poses import BreakingPose, ProtoPose
from pipeline.config import ConfigError, PrioritisationParams
from pipeline.prioritisation import PoseProcessor, TemporalTracker, normalise, remove_redundant, score

PARAMS = PrioritisationParams()


def pose(x: float, y: float = 0.0, size: int = 50, volume: float = 0.01) -> BreakingPose:
    proto = ProtoPose("pcl", 1, size, volume, np.array([x, y, 0.5]), np.array([0.0, 0.0, 1.0]))
    return BreakingPose(proto, np.array([0.0, 0.0, 1.0]), 0.0, -np.pi, 0.0)


def test_normalise_min_max_and_all_equal():
    np.testing.assert_allclose(normalise(np.array([1.0, 2.0, 3.0])), [0.0, 0.5, 1.0])
    np.testing.assert_allclose(normalise(np.array([5.0, -5.0])), [1.0, 0.0])
    np.testing.assert_array_equal(normalise(np.array([0.3, 0.3, 0.3])), [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(normalise(np.array([7.0])), [0.0])
    assert normalise(np.zeros(0)).shape == (0,)


def test_temporal_consistency_rises_to_t_max_and_falls_to_zero_then_is_forgotten():
    params = dataclasses.replace(PARAMS, t_max=3)
    tracker = TemporalTracker()
    here = np.array([[2.0, 0.0, 0.5]])
    counts = [
        int(tracker.update(here + np.array([0.01 * k, 0.0, 0.0]), params)[1][0]) for k in range(6)
    ]  # drifting by 1 cm a frame
    assert counts == [0, 1, 2, 3, 3, 3]
    ids = {int(tracker.update(here + np.array([0.05, 0.0, 0.0]), params)[0][0]) for _ in range(2)}
    assert len(ids) == 1  # still the same track
    falls = []
    for _ in range(4):
        tracker.update(np.zeros((0, 3)), params)
        falls.append([t.count for t in tracker.tracks])
    assert falls == [[2], [1], [0], []]
    track_id, count = tracker.update(here, params)
    assert count[0] == 0 and track_id[0] not in ids  # a new track


def test_tracks_match_one_to_one_and_new_poses_start_at_zero():
    tracker = TemporalTracker()
    tracker.update(np.array([[2.0, 0.0, 0.5], [2.5, 0.0, 0.5]]), PARAMS)
    ids, counts = tracker.update(np.array([[2.01, 0.0, 0.5], [2.02, 0.0, 0.5], [2.5, 0.3, 0.5]]), PARAMS)
    assert sorted(counts.tolist()) == [0, 0, 1]  # one match for the first track; the far pose is new
    assert counts[0] == 1 and len(set(ids.tolist())) == 3
    # The unmatched track at 2.5 fell below 0 and was dropped: the matched one and the two new ones remain.
    assert sorted(t.count for t in tracker.tracks) == [0, 0, 1]


def test_redundancy_keeps_the_better_supported_pose():
    poses = [pose(2.0, size=20), pose(2.03, size=90), pose(2.2, size=10), pose(2.24, size=30)]
    kept = remove_redundant(poses, 0.05)
    assert [p.proto.cluster_size for p in kept] == [90, 30]
    assert len(remove_redundant(poses, 0.01)) == 4
    assert remove_redundant([], 0.05) == []


def test_score_is_the_weighted_sum():
    weighted = replace(PARAMS, lambda_support=4.0)
    np.testing.assert_allclose(score(np.eye(5), weighted), [1.0, 2.0, 3.0, 5.0, 4.0])
    np.testing.assert_allclose(score(np.full((1, 5), 0.5), weighted), [7.5])
    assert score(np.eye(5), PARAMS)[4] == 0.0  # the support weighs nothing by default: the paper's ranking


def test_distance_criterion_ranks_the_nearest_first():
    only_distance = PrioritisationParams(lambda_temporal=0, lambda_volume=0, lambda_last_visited=0)
    poses = [pose(2.5), pose(2.0), pose(3.0)]
    ranked = PoseProcessor().process(poses, np.zeros((3, 4)), np.array([1.9, 0.0, 0.5]), only_distance)
    assert [p.pose.position_base[0] for p in ranked] == [2.0, 2.5, 3.0]
    assert [p.rank for p in ranked] == [0, 1, 2]
    assert ranked[0].criteria[0] == 1.0 and ranked[-1].criteria[0] == 0.0
    # The inverse distance is normalised, not the distance: the middle pose is nearer the worse end.
    assert ranked[1].criteria[0] == pytest.approx((1 / 0.601 - 1 / 1.101) / (1 / 0.101 - 1 / 1.101))


def test_volume_and_last_visited_change_the_ranking():
    poses = [pose(2.0, volume=0.001), pose(2.5, volume=0.05)]
    eef = np.array([2.0, 0.0, 0.5])
    processor = PoseProcessor()
    ranked = processor.process(poses, np.zeros((2, 4)), eef, PARAMS)
    assert ranked[0].pose.proto.rock_volume_m3 == 0.05  # lambda_3 = 3 beats lambda_1 = 1
    processor.visited(np.array([2.5, 0.0, 0.5]))
    ranked = processor.process(poses, np.zeros((2, 4)), eef, PARAMS)
    assert ranked[0].pose.proto.rock_volume_m3 == 0.001  # far from the visited pose: lambda_4 = 5 wins
    with pytest.raises(ValueError, match="visited"):
        processor.visited(np.array([np.nan, 0.0, 0.0]))


def test_raw_criteria_are_what_the_normalised_ones_come_from():
    poses = [pose(2.0, volume=0.001), pose(2.5, volume=0.05)]
    eef = np.array([2.0, 0.0, 1.5])
    processor = PoseProcessor()
    processor.visited(np.array([2.5, 0.0, 0.5]))
    ranked = sorted(processor.process(poses, np.zeros((2, 4)), eef, PARAMS), key=lambda p: p.pose.proto.rock_volume_m3)
    np.testing.assert_allclose(ranked[0].raw_criteria, [1.0, 0, 0.001, 0.5, 0.0])
    np.testing.assert_allclose(ranked[1].raw_criteria, [np.hypot(0.5, 1.0), 0, 0.05, 0.0, 0.0])
    assert ranked[0].criteria[0] == 1.0 and ranked[1].criteria[0] == 0.0  # nearer, higher


def test_temporal_criterion_prefers_the_stable_pose():
    only_temporal = PrioritisationParams(lambda_distance=0, lambda_volume=0, lambda_last_visited=0)
    processor = PoseProcessor()
    eef = np.zeros(3)
    for _ in range(3):
        processor.process([pose(2.0)], np.zeros((1, 4)), eef, only_temporal)
    ranked = processor.process([pose(2.5), pose(2.0)], np.zeros((2, 4)), eef, only_temporal)
    assert ranked[0].pose.position_base[0] == 2.0 and ranked[0].temporal == 3 and ranked[1].temporal == 0


def test_no_poses():
    assert PoseProcessor().process([], np.zeros((0, 4)), np.zeros(3), PARAMS) == ()


def test_negative_weights_are_refused():
    with pytest.raises(ConfigError, match="lambda_volume"):
        PrioritisationParams(lambda_volume=-1.0)
