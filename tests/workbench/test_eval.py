"""The eval suites on a few simulated frames: the reports have the documented metrics with sane values."""

import json

import pytest

from pipeline.config import PipelineParams
from workbench.eval import occlusion, self_filter
from workbench.eval.report import write_report
from workbench.sim.source import SimSource

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def sweep_frames():
    source = SimSource("sweep-2", n_frames=30, seed=2)
    return [source.frame(i) for i in range(12, 30, 3)]


def test_self_filter_report(sweep_frames, new_pipeline, tmp_path):
    metrics = self_filter.evaluate(sweep_frames, new_pipeline, PipelineParams(), paddings=(0.0, 0.05))
    for padding in ("padding_0", "padding_0.05"):
        overall = metrics["masks"][padding]["overall"]
        assert overall["robot_recall"] > 0.9
        assert 0.3 < overall["robot_precision"] <= 1.0
    # more padding: recall cannot drop, precision cannot rise
    tight, padded = (metrics["masks"][p]["overall"] for p in ("padding_0", "padding_0.05"))
    assert padded["robot_recall"] >= tight["robot_recall"]
    assert padded["robot_precision"] <= tight["robot_precision"]
    cloud = metrics["sdf_3d"]["overall"]
    assert cloud["robot_points"] > 1000 and cloud["cloud_robot_surface_points_left_pct"] < 1.0
    assert cloud["cloud_nonrobot_removed_pct"] < 5.0
    path = tmp_path / "sf.json"
    write_report(path, "self-filter", metrics, {"frames": len(sweep_frames)})
    assert json.loads(path.read_text())["suite"] == "self-filter"


def test_occlusion_report(sweep_frames, new_pipeline):
    metrics = occlusion.evaluate(sweep_frames, new_pipeline(), PipelineParams(), warmup=sweep_frames[2].index)
    overall = metrics["overall"]
    assert overall["masked_workspace_pixels"] > 0
    assert 0.0 <= overall["filled_coverage"] <= 1.0
    assert overall["filled_coverage_all"] <= overall["filled_coverage"] + 1e-9
    assert 0.0 < overall["observed_mae_m"] < 0.1
    # After the warm-up the sweep has uncovered nearly all of the workspace the arm hides: it is filled from the
    # background models, about as well as the cameras measure what they see.
    assert overall["filled_coverage"] > 0.9
    assert overall["filled_mae_m"] < 1.5 * overall["observed_mae_m"]
    assert {"bilateral", "depth_self_filter", "background"} <= set(metrics["times_ms"])
