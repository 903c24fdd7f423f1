"""`workbench eval filters` and `workbench eval segmentation`: report keys, per-point truth labels, IoU matching."""

from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.config import PipelineParams
from pipeline.frames import RockTruth
from pipeline.geometry import invert, make_T, transform_points
from workbench.eval import filters, segmentation
from workbench.sim.source import SimSource


def _check_filters_consistent(metrics, results):
    assert set(metrics["filters"]) == set(filters.NAMES)
    for name in filters.NAMES:
        assert set(metrics["filters"][name]) == {"abs_pct", "rel_pct", "ms"}
        for stats in metrics["filters"][name].values():
            assert set(stats) == {"mean", "std", "median"}
    for stack, last in (("gsb", "cloud_rocks_aux"), ("sw", "cloud_scene_aux")):
        expected = np.mean([100.0 * (1 - len(getattr(r, last)) / len(r.cloud_aux)) for r in results])
        assert metrics["filters"][stack]["abs_pct"]["mean"] == pytest.approx(expected)
        parts = [n for n in filters.STACKS[stack]]
        assert sum(metrics["filters"][n]["abs_pct"]["mean"] for n in parts) == pytest.approx(expected)
        assert metrics["filters"][stack]["rel_pct"]["mean"] is None
    # the first filter of a stack sees the stack's input: its relative share is its absolute one
    for first in ("b", "w"):
        assert metrics["filters"][first]["rel_pct"]["mean"] == pytest.approx(
            metrics["filters"][first]["abs_pct"]["mean"]
        )


def test_filter_stats_on_known_sizes():
    cloud = lambda n: np.zeros((n, 3), np.float32)  # noqa: E731
    timings = {k: 0.001 for k in ("workspace_filter", "sdf_self_filter_scene", "box_filter", "grizzly_filter")}
    result = SimpleNamespace(
        cloud_aux=cloud(1000),
        cloud_box_aux=cloud(200),
        cloud_box_robot_free_aux=cloud(150),
        cloud_rocks_aux=cloud(60),
        cloud_workspace_aux=cloud(400),
        cloud_scene_aux=cloud(300),
        timings_s=timings,
    )
    stats = filters.frame_stats(result)
    assert stats["b"] == {"abs_pct": 80.0, "rel_pct": 80.0, "ms": pytest.approx(1.0)}
    assert stats["s_rocks"]["abs_pct"] == pytest.approx(5.0) and stats["s_rocks"]["rel_pct"] == pytest.approx(25.0)
    assert stats["s_rocks"]["ms"] is None  # the stage did not run
    assert stats["g"]["abs_pct"] == pytest.approx(9.0) and stats["g"]["rel_pct"] == pytest.approx(60.0)
    assert stats["gsb"] == {"abs_pct": pytest.approx(94.0), "rel_pct": None, "ms": pytest.approx(2.0)}
    assert stats["s_scene"]["rel_pct"] == pytest.approx(25.0) and stats["sw"]["abs_pct"] == pytest.approx(70.0)
    _check_filters_consistent(filters.summarise([result, result]), [result, result])


@pytest.mark.slow
def test_filters_report_on_sweep(new_pipeline):
    source = SimSource("sweep", n_frames=3, seed=0)
    pipeline = new_pipeline()
    results = [pipeline.step(f, PipelineParams()) for f in source]
    metrics = filters.summarise(results)
    _check_filters_consistent(metrics, results)
    assert metrics["input_points"]["mean"] > 1000
    assert metrics["filters"]["gsb"]["ms"]["mean"] > 0 and metrics["filters"]["sw"]["ms"]["mean"] > 0


def _cube(rock_id, T_base_rock, half=0.1):
    v = np.array([[x, y, z] for x in (-half, half) for y in (-half, half) for z in (-half, half)], np.float64)
    # two triangles per face, vertex index = 4 x + 2 y + z
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = np.array([t for a, b, c, d in faces for t in ((a, b, c), (a, c, d))], np.int32)
    return RockTruth(rock_id, v, tris, T_base_rock)


def test_truth_labels_on_a_known_mesh():
    T_base_rock = make_T(np.eye(3), np.array([1.0, -0.5, 0.3]))
    rock = _cube(3, T_base_rock)
    T_base_aux = make_T(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), np.array([0.2, 0.1, -0.4]))
    on_surface, ids = segmentation.sample_rock_surfaces([rock], spacing_m=0.02, seed=7)
    assert set(ids) == {3}
    # on the cube's surface: max |coordinate| in the rock frame is the half side
    local = transform_points(invert(T_base_rock), on_surface)
    assert np.allclose(np.abs(local).max(axis=1), 0.1)
    labeller = segmentation.TruthLabeller([rock], T_base_aux)
    rng = np.random.default_rng(0)
    face_points = rng.uniform(-0.1, 0.1, (200, 3))
    face_points[:, 2] = 0.1  # on the top face
    outside = face_points + np.array([0.0, 0.0, 0.1])  # 10 cm above it
    cloud_aux = transform_points(
        invert(T_base_aux), transform_points(T_base_rock, np.concatenate([face_points, outside]))
    )
    labels = labeller(cloud_aux)
    assert np.all(labels[:200] == 3)
    assert np.all(labels[200:] == 0)
    assert labeller(np.zeros((0, 3))).shape == (0,)


def test_matching_perfect_split_merged():
    truth = np.repeat([0, 1, 2, 3], [30, 100, 100, 10])  # rock 3 has too few points to count
    idx = lambda label: np.flatnonzero(truth == label)  # noqa: E731
    r1, r2 = idx(1), idx(2)

    perfect = segmentation.match_instances([r1, r2], truth)
    assert (perfect.n_predicted, perfect.n_true, perfect.matched_predicted, perfect.matched_true) == (2, 2, 2, 2)
    assert perfect.merging_segments == 0

    # rock 1 split 60/40: the larger part still matches; split in three (40/30/30): nothing does
    split = segmentation.match_instances([r1[:60], r1[60:], r2], truth)
    assert (split.n_predicted, split.matched_predicted, split.matched_true) == (3, 2, 2)
    shattered = segmentation.match_instances([r1[:40], r1[40:70], r1[70:]], truth)
    assert (shattered.matched_predicted, shattered.matched_true) == (0, 0)

    # rocks 1 and 2 in one segment (with some grate points): IoU 0.5 with each, one of them matched, one merge
    merged = segmentation.match_instances([np.concatenate([r1, r2, idx(0)[:5]])], truth)
    assert (merged.matched_predicted, merged.matched_true) == (0, 0)  # 100 / 205 < 0.5
    merged = segmentation.match_instances([np.concatenate([r1, r2])], truth)
    assert (merged.matched_predicted, merged.matched_true) == (1, 1)
    assert (merged.merging_segments, merged.merged_rocks) == (1, 2)

    # the uncounted rock may be matched (precision) but does not add to the recall
    small = segmentation.match_instances([idx(3)], truth)
    assert (small.matched_predicted, small.matched_true, small.n_true) == (1, 0, 2)
    assert segmentation.match_instances([], np.zeros(0, np.int64)).n_true == 0

    m = segmentation.summarise(2, [perfect, merged])
    assert m["avg_count"] == 1.5 and m["mae"] == 0.5 and m["consistent_pct"] == 50.0
    assert m["precision"] == pytest.approx(3 / 3) and m["recall"] == pytest.approx(3 / 4)
    assert m["merge_pct"] == 50.0 and m["merged_rocks_per_frame"] == 1.0


@pytest.mark.slow
def test_segmentation_metrics_one_rock(new_pipeline):
    """One rock alone on the grate is segmented as that one rock in every frame: counted once, matched whole."""
    metrics, failed = segmentation.evaluate(
        [1], configs=1, frames=2, seed_base=1000, make_pipeline=new_pipeline, params=PipelineParams()
    )
    assert failed == []
    m = metrics["pcl"]["rocks_1"]
    assert set(m) >= {"avg_count", "mae", "consistent_pct", "f1", "precision", "recall", "merge_pct"}
    assert m["frames"] == 2
    assert m["avg_count"] == 1.0 and m["mae"] == 0.0 and m["consistent_pct"] == 100.0
    assert m["f1"] == 1.0
    assert m["counted_true_rocks_per_frame"] == 1.0


@pytest.mark.slow
def test_segmentation_is_scored_without_stage_4(new_pipeline):
    def pipeline_without_stage_4():
        pipeline = new_pipeline()

        def step_poses(*args, **kwargs):
            raise AssertionError("eval segmentation ran stage 4")

        pipeline.step_poses = step_poses
        return pipeline

    metrics, failed = segmentation.evaluate([1], 1, 1, 1000, pipeline_without_stage_4, PipelineParams())
    assert failed == [] and metrics["pcl"]["rocks_1"]["avg_count"] >= 1


@pytest.mark.slow
def test_a_rendered_layout_scored_by_copies_of_one_pipeline_equals_the_config_scored_as_rendered(new_pipeline, rig):
    """What `workbench tune` scores (a layout rendered once, each scoring by a copy of one unused pipeline) is what
    `eval segmentation` scores: the same matches, whichever copy and however often."""
    import copy
    import dataclasses

    params = PipelineParams()
    streamed = segmentation.evaluate_config(3, 11, 3, new_pipeline(), params, rig)
    layout = segmentation.render_layout(3, 11, 3, rig)
    template = new_pipeline()
    scorings = [segmentation.score_layout(layout, copy.deepcopy(template), params) for _ in range(2)]

    def untimed(matches):
        return [dataclasses.replace(m, rocks_s=0.0) for m in matches]

    assert untimed(scorings[0]) == untimed(streamed) == untimed(scorings[1])
    assert all(f.truth is None for f in layout.frames)
    assert not template.backgrounds  # the copies' state stayed theirs
