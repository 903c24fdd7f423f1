"""Stage 4's Rerun logging (workbench/sinks/rerun/poses.py) read back from the .rrd: arrows ending at the poses along
their strike axes, colours by score and opacity by temporal consistency, clusters by label, the counts per frame."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader
from support.results import result_without_clouds

from pipeline.breaking_poses import BreakingPose, GeneratedPoses, NormalClusters, ProtoPose
from pipeline.frames import Result
from pipeline.prioritisation import ScoredPose
from pipeline.site import SiteNumbers
from workbench.sinks.rerun.poses import ARROW_LENGTH_M, MAX_CLUSTER_POINTS, log_poses

T_MAX = 15


def rgba(r: int, g: int, b: int, a: int) -> int:
    """A colour as Rerun stores it: one 0xRRGGBBAA integer."""
    return (r << 24) | (g << 16) | (b << 8) | a


def pose(position: list[float], normal_projected: list[float], rock_id: int) -> BreakingPose:
    normal = np.array([0.0, 0.0, 1.0])
    proto = ProtoPose("pcl", rock_id, 30, 0.01, np.array(position), normal)
    return BreakingPose(proto, np.array(normal_projected), 0.0, 0.0, 0.0)


def stage4_result(n_cluster_points: int = 4) -> Result:
    """Two rocks' poses: the best (score 0.9) tracked for t_max frames, the other (score 0.2) new this frame."""
    high = pose([1.0, 2.0, 0.5], [0.0, 0.6, 0.8], 1)  # strike axis (0, -0.6, -0.8)
    low = pose([-1.0, 0.5, 0.25], [0.0, 0.0, 1.0], 2)  # straight down
    points = np.arange(3.0 * n_cluster_points).reshape(-1, 3)
    labels = np.resize([0, 0, 1, -1], n_cluster_points)  # two clusters and a noise point
    clusters = NormalClusters("pcl", points, np.tile([0.0, 0.0, 1.0], (n_cluster_points, 1)), labels)
    generated = GeneratedPoses(clusters, (high.proto, low.proto), (high, low), soft_rejected=1, hard_rejected=0)
    high_criteria, high_raw = np.array([1.0, 1, 0, 0, 1]), np.array([1.2, T_MAX, 0.01, 0, 0.04])
    low_criteria, low_raw = np.array([0.0, 0, 1, 0, 0]), np.array([2.5, 0, 0.04, 0, -0.1])
    ranked = (
        ScoredPose(high, np.zeros(4), 0, T_MAX, high_criteria, high_raw, 0.9, 0, "bar"),
        ScoredPose(low, np.zeros(4), 1, 0, low_criteria, low_raw, 0.2, 1, "opening"),
    )
    return result_without_clouds(
        generated_poses={"pcl": generated},
        poses=ranked,
        pose_counts={"output": 2, "proto": 2, "soft_rejected": 1},
        site=SiteNumbers(rocks=2, occupancy=0.25, oversize=None, since_clear_s=None, offered=2, visited=0),
    )


def no_poses(result: Result) -> Result:
    return Result(**{**result.__dict__, "generated_poses": {}, "poses": (), "pose_counts": {"output": 0}})


def log_frames(results: list[Result], rrd: Path, known_series: set[str] | None = None) -> Path:
    """Log `results` as frames 0, 1, ... into a new recording at `rrd`."""
    rec = rr.RecordingStream(f"test_{rrd.stem}")
    rec.save(str(rrd))
    known = set() if known_series is None else known_series
    for t, result in enumerate(results):
        rec.set_time("frame", sequence=t)
        log_poses(rec, result, T_MAX, known)
    rec.flush()
    rec.disconnect()
    return rrd


def the_only(values: dict[str, list], path: str) -> dict[str, list]:
    """The components of the one row logged at `path`, each as its list of values."""
    (row,) = values[path]
    return {name: batch[0] for name, batch in row.items()}


def test_ranked_poses_end_at_the_pose_coloured_by_score_and_faded_when_new(
    tmp_path: Path, logged_values: Callable[..., dict[str, list]]
) -> None:
    ranked = the_only(logged_values(log_frames([stage4_result()], tmp_path / "ranked.rrd")), "/world/poses/ranked")
    L = ARROW_LENGTH_M
    np.testing.assert_allclose(ranked["Arrows3D:vectors"], [[0.0, -0.6 * L, -0.8 * L], [0.0, 0.0, -L]], atol=1e-7)
    np.testing.assert_allclose(
        np.add(ranked["Arrows3D:origins"], ranked["Arrows3D:vectors"]), [[1.0, 2.0, 0.5], [-1.0, 0.5, 0.25]], atol=1e-6
    )
    assert ranked["Arrows3D:labels"] == ["#0 0.90", "#1 0.20"]
    # Highest score: hue 0.16 (yellow), opaque at t_max; lowest: hue 0.66 (blue), alpha 0.25 when new. By hand, with
    # saturation 0.85 and value 1: hsv(0.16) = (1, 1 - 0.85 * 0.04, 0.15), hsv(0.66) = (0.15, 1 - 0.85 * 0.96, 1).
    assert ranked["Arrows3D:colors"] == [rgba(255, 246, 38, 255), rgba(38, 47, 255, 64)]


def test_each_ranked_pose_carries_its_rank_score_source_rock_and_criteria_raw_and_normalised(
    tmp_path: Path, logged_values: Callable[..., dict[str, list]]
) -> None:
    values = logged_values(log_frames([stage4_result(), stage4_result()], tmp_path / "criteria.rrd"))
    ranked = the_only({"x": values["/world/poses/ranked"][:1]}, "x")
    details = {name.split(":")[-1]: v for name, v in ranked.items() if not name.startswith("Arrows3D")}
    assert details["rank"] == [0, 1] and details["score"] == [0.9, 0.2] and details["rock_id"] == [1, 2]
    assert details["source"] == ["pcl", "pcl"] and details["track_id"] == [0, 1]
    assert details["distance"] == [1.0, 0.0] and details["volume"] == [0.0, 1.0]
    assert details["distance_m"] == [1.2, 2.5] and details["temporal_frames"] == [T_MAX, 0]
    assert details["support"] == [1.0, 0.0] and details["support_m"] == [0.04, -0.1]
    assert details["ends_on"] == ["bar", "opening"]
    # The best pose's score and criteria as time series: one value per frame.
    assert [row["Scalars:scalars"][0] for row in values["/poses/best/score"]] == [[0.9], [0.9]]
    assert [row["Scalars:scalars"][0] for row in values["/poses/best/distance"]] == [[1.0], [1.0]]


def test_best_pose_is_the_top_ranked_drawn_larger_in_red(
    tmp_path: Path, logged_values: Callable[..., dict[str, list]]
) -> None:
    best = the_only(logged_values(log_frames([stage4_result()], tmp_path / "best.rrd")), "/world/poses/best")
    L = 1.4 * ARROW_LENGTH_M
    np.testing.assert_allclose(best["Arrows3D:vectors"], [[0.0, -0.6 * L, -0.8 * L]], atol=1e-7)
    np.testing.assert_allclose(np.add(best["Arrows3D:origins"], best["Arrows3D:vectors"]), [[1.0, 2.0, 0.5]], atol=1e-6)
    assert best["Arrows3D:colors"] == [rgba(255, 60, 60, 255)]


def test_proto_poses_point_along_their_normals_and_candidates_end_at_their_poses(
    tmp_path: Path, logged_values: Callable[..., dict[str, list]]
) -> None:
    values = logged_values(log_frames([stage4_result()], tmp_path / "proto.rrd"))
    proto, candidates = the_only(values, "/world/poses/proto"), the_only(values, "/world/poses/candidates")
    np.testing.assert_allclose(proto["Arrows3D:origins"], [[1.0, 2.0, 0.5], [-1.0, 0.5, 0.25]])
    np.testing.assert_allclose(proto["Arrows3D:vectors"], [[0.0, 0.0, 0.6 * ARROW_LENGTH_M]] * 2, atol=1e-7)
    np.testing.assert_allclose(
        np.add(candidates["Arrows3D:origins"], candidates["Arrows3D:vectors"]),
        [[1.0, 2.0, 0.5], [-1.0, 0.5, 0.25]],
        atol=1e-6,
    )


def test_clusters_are_coloured_by_label_with_noise_grey(
    tmp_path: Path, logged_values: Callable[..., dict[str, list]]
) -> None:
    clusters = the_only(
        logged_values(log_frames([stage4_result()], tmp_path / "clusters.rrd")), "/world/poses/clusters/pcl"
    )
    np.testing.assert_array_equal(clusters["Points3D:positions"], np.arange(12.0).reshape(4, 3))
    same, other, noise = clusters["Points3D:colors"][1:]
    assert clusters["Points3D:colors"][0] == same != other
    assert noise == rgba(115, 115, 115, 255)  # 0.45 grey


def test_a_large_cloud_of_clusters_is_thinned_to_the_cap(
    tmp_path: Path, logged_values: Callable[..., dict[str, list]]
) -> None:
    n = 2 * MAX_CLUSTER_POINTS + 5  # every third point: no more than the cap
    result = stage4_result(n)
    clusters = the_only(logged_values(log_frames([result], tmp_path / "thinned.rrd")), "/world/poses/clusters/pcl")
    points = result.generated_poses["pcl"].clusters.points_base
    np.testing.assert_array_equal(clusters["Points3D:positions"], points[::3])


def test_counts_are_logged_every_frame_and_their_series_declared_once(
    tmp_path: Path, logged_values: Callable[..., dict[str, list]]
) -> None:
    """Each count is a scalar per frame; its series (static) is declared the first time only, as `known_series`
    (updated in place) says: a count declared before, by an earlier call, is not declared again."""
    known = {"output"}
    result = stage4_result()
    rrd = log_frames([result, no_poses(result)], tmp_path / "counts.rrd", known)
    values = logged_values(rrd)
    assert [row["Scalars:scalars"] for row in values["/poses/output"]] == [[[2.0]], [[0.0]]]
    assert [row["Scalars:scalars"] for row in values["/poses/soft_rejected"]] == [[[1.0]]]
    best = {f"best/{name}" for name in ("score", "distance", "temporal", "volume", "last_visited", "support")}
    site = {f"site/{name}" for name in ("rocks", "occupancy", "offered", "visited")}
    assert known == {"output", "proto", "soft_rejected"} | best | site
    static = [c.entity_path for c in RrdReader(rrd).store().stream().to_chunks() if c.is_static]
    declared = ["/poses/proto", "/poses/soft_rejected", *(f"/poses/{b}" for b in best)]
    assert sorted(p for p in static if p.startswith("/poses/")) == sorted(declared)
    # The site's numbers as series too; those the site cannot give (no opening: oversize) are left out.
    assert [row["Scalars:scalars"] for row in values["/site/occupancy"]] == [[[0.25]], [[0.25]]]
    assert "/site/rocks" in values and "/site/oversize" not in values and "/site/since_clear_s" not in values


def test_a_frame_without_poses_clears_the_arrows(tmp_path: Path, logged_values: Callable[..., dict[str, list]]) -> None:
    result = stage4_result()
    values = logged_values(log_frames([result, no_poses(result)], tmp_path / "cleared.rrd"))
    for path in ("/world/poses/ranked", "/world/poses/best", "/world/poses/proto", "/world/poses/candidates"):
        first, second = values[path]
        assert len(first["Arrows3D:vectors"][0]) > 0 and second["Arrows3D:vectors"] == [[]], path
    first, second = values["/world/poses/ranked"]
    assert first["RankedPose:rank"] == [[0, 1]] and second["RankedPose:rank"] == [[]]  # no stale details


@pytest.mark.parametrize(("temporal", "alpha"), [(0, 64), (T_MAX // 2, 153), (T_MAX, 255), (2 * T_MAX, 255)])
def test_opacity_grows_with_temporal_consistency_up_to_t_max(
    tmp_path: Path, logged_values: Callable[..., dict[str, list]], temporal: int, alpha: int
) -> None:
    """Alpha 0.25 + 0.75 t_c / t_max, capped at 1: 0.25 when new, 0.6 at 7 of 15 frames, opaque from t_max on."""
    result = stage4_result()
    tracked = (ScoredPose(**{**result.poses[0].__dict__, "temporal": temporal}),)
    ranked = the_only(
        logged_values(log_frames([Result(**{**result.__dict__, "poses": tracked})], tmp_path / "alpha.rrd")),
        "/world/poses/ranked",
    )
    assert ranked["Arrows3D:colors"][0] & 0xFF == alpha


def test_pushes_are_arrows_from_their_start_to_their_stroke_s_end_with_their_rock_and_reason(
    tmp_path: Path, logged_values: Callable[..., dict[str, list]]
) -> None:
    from pipeline.reposition import REASONS, Push

    push = Push(
        "pcl", 3, REASONS[0], np.array([2.0, 0.1, 0.6]), np.array([-1.0, 0.0, 0.0]), 0.2,
        np.array([2.05, 0.1, 0.6]), np.zeros(4),
    )  # fmt: skip
    result = Result(**{**stage4_result().__dict__, "pushes": (push,)})
    values = logged_values(log_frames([result, no_poses(stage4_result())], tmp_path / "pushes.rrd"))
    first, second = values["/world/poses/pushes"]
    np.testing.assert_allclose(first["Arrows3D:origins"][0], [[2.05, 0.1, 0.6]], atol=1e-6)
    np.testing.assert_allclose(first["Arrows3D:vectors"][0], [[-0.25, 0.0, 0.0]], atol=1e-6)
    assert first["Arrows3D:labels"] == [["push rock 3"]] and first["Push:reason"] == [[REASONS[0]]]
    assert first["Push:rock_id"] == [[3]] and first["Push:stroke_m"] == [[0.2]]
    assert second["Arrows3D:vectors"] == [[]]  # gone when the rock needs none
