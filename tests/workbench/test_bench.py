import json
import os
from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.config import PipelineParams
from pipeline.image_segmentation import ImageSegmentationDetails, MaskSet
from workbench import cli
from workbench.bench import bench, preload, table_lines, time_decoding
from workbench.record import record_bag
from workbench.sim.source import SimSource, default_rig
from workbench.sources import SourceArgs
from workbench.sources.bag import open_bag_source

LAB = default_rig()

MS = 1e-3


class FakeClock:
    """Wall time that moves only when the stub pipeline says a step took some: the table math without sleeping."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class StubPipeline:
    """Stands in for the Pipeline: each step takes its given seconds on the clock and returns the given timings."""

    def __init__(self, clock: FakeClock, steps: list[tuple[float, dict, dict]]) -> None:
        self.clock = clock
        self.steps = iter(steps)

    def step(self, frame, params):
        seconds, timings, latency = next(self.steps)
        self.clock.t += seconds
        return SimpleNamespace(timings_s=timings, output_latency_s=latency, segmentation_details={})


def synthetic_run(warmup: int = 2):
    """`warmup` absurdly slow steps, then 21 timed steps k = 0..20: 100 ms each but step 10 (1.1 s); the cloud ready
    after k ms, the poses after 2k ms; bilateral k ms, unproject 1 ms, rock_segmentation 3 ms on even k only."""
    clock = FakeClock()
    slow = (10.0, {"bilateral": 1e3, "unproject": 1e3}, {"cloud": 1e3, "poses": 1e3})
    steps = [slow] * warmup
    for k in range(21):
        timings = {"bilateral": k * MS, "unproject": 1 * MS} | ({"rock_segmentation": 3 * MS} if k % 2 == 0 else {})
        steps.append((1.1 if k == 10 else 0.1, timings, {"cloud": k * MS, "poses": 2 * k * MS}))
    return bench(range(len(steps)), StubPipeline(clock, steps), PipelineParams(), warmup=warmup, clock=clock)


def test_warm_up_steps_are_run_but_not_counted():
    metrics = synthetic_run()
    assert metrics["frames"] == 21
    assert metrics["stages"]["bilateral"]["ms_p95"] < 100
    assert metrics["outputs"]["cloud"]["frames"] == 21


def test_output_frequency_is_outputs_per_wall_second_and_latency_is_its_percentiles():
    out = synthetic_run()["outputs"]
    # 21 outputs over 20 x 0.1 s + 1.1 s of back-to-back steps; the median step is 0.1 s.
    assert out["cloud"]["hz"] == pytest.approx(21 / 3.1)
    assert out["poses"]["hz"] == pytest.approx(21 / 3.1)
    assert out["cloud"]["hz_median_step"] == pytest.approx(10.0)
    assert out["cloud"]["latency_ms_p50"] == pytest.approx(10.0)
    assert out["cloud"]["latency_ms_p95"] == pytest.approx(19.0)
    assert out["poses"]["latency_ms_p50"] == pytest.approx(20.0)
    assert out["poses"]["latency_ms_p95"] == pytest.approx(38.0)


def test_windows_are_the_last_frames_and_only_those_the_run_is_long_enough_for():
    windows = synthetic_run()["windows"]
    assert set(windows) == {"20"}
    cloud = windows["20"]["cloud"]  # steps k = 1..20: 19 x 0.1 s + 1.1 s
    assert cloud["frames"] == 20
    assert cloud["hz"] == pytest.approx(20 / 3.0)
    assert cloud["latency_ms_p50"] == pytest.approx(10.5)
    assert cloud["latency_ms_p95"] == pytest.approx(np.percentile(np.arange(1, 21), 95))


def test_stage_nodes_and_untimed_statistics():
    metrics = synthetic_run()
    stages = metrics["stages"]
    assert list(stages) == ["bilateral", "unproject", "rock_segmentation"]  # the runner's order, from the timings
    assert stages["bilateral"] == {"ms_p50": pytest.approx(10.0), "ms_p95": pytest.approx(19.0)}
    assert stages["rock_segmentation"] == {"ms_p50": pytest.approx(3.0), "ms_p95": pytest.approx(3.0)}
    # A paper node is the per-step sum of its stages; nodes with none of their stages timed are left out.
    nodes = metrics["nodes"]
    assert set(nodes) == {"pcl_preprocessing + pcl_processing", "pcl_rocks_segmentator"}
    assert nodes["pcl_preprocessing + pcl_processing"]["ms_p50"] == pytest.approx(11.0)
    assert metrics["step"]["ms_p50"] == pytest.approx(100.0)
    # What the stages leave of each step [ms]: the step, less bilateral (k), unproject (1), rock segmentation (3).
    untimed = [(1100 if k == 10 else 100) - k - 1 - (3 if k % 2 == 0 else 0) for k in range(21)]
    assert metrics["untimed"]["ms_p50"] == pytest.approx(np.median(untimed))


def test_the_table_puts_the_papers_figures_beside_ours():
    text = "\n".join(table_lines(synthetic_run()))
    assert "9.875" in text and "672.83" in text  # poses, window 20
    assert "10.068" in text and "379.83" in text  # cloud, window 20
    assert "99.17" in text  # pcl_rocks_segmentator
    assert "ROS" in text  # the footnote on what the paper's node latencies hold


def test_preload_keeps_frames_in_memory_without_truth():
    frames, seconds = preload(SimSource("rocks-1", n_frames=5, seed=0), 2)
    assert len(frames) == 2 and seconds > 0
    assert all(f.truth is None for f in frames)


def test_bench_command_writes_the_json_report(tmp_path, capsys):
    path = tmp_path / "bench.json"
    assert cli.bench(SourceArgs(scenario="sweep-1", frames=2), warmup=1, json=path) == 0
    report = json.loads(path.read_text())
    assert report["suite"] == "bench"
    metrics, config = report["metrics"], report["config"]
    assert set(metrics["outputs"]) == {"cloud", "poses"}
    for output in metrics["outputs"].values():
        assert {"latency_ms_p50", "latency_ms_p95", "hz"} <= set(output)
        assert 0 < output["latency_ms_p50"] <= output["latency_ms_p95"]
    assert {"bilateral", "rock_segmentation"} <= set(metrics["stages"])
    for stage in metrics["stages"].values():
        assert set(stage) == {"ms_p50", "ms_p95"} and 0 <= stage["ms_p50"] <= stage["ms_p95"]
    assert (config["scenario"], config["frames"], config["warmup"], config["seed"]) == ("sweep-1", 2, 1, 0)
    assert config["machine"].endswith("machine.yaml")
    out = capsys.readouterr().out
    assert "rendered into memory" in out
    devices = config["host"]["devices"]
    assert set(devices) == {"jax"}, "without the image branch the pipeline computes with JAX alone"
    assert devices["jax"].startswith(("cpu (", "cuda (")) and f"devices: jax {devices['jax']}\n" in out
    if config["host"]["cpu_steal_pct"] is not None:  # Linux: the hypervisor's share, said beside the timings
        assert 0 <= config["host"]["cpu_steal_pct"] <= 100
        assert f"the hypervisor took {config['host']['cpu_steal_pct']:.1f} %" in out


def test_no_timed_steps_is_an_error_not_a_table_of_nans():
    clock = FakeClock()
    steps = [(0.1, {"bilateral": 0.01}, {"cloud": 0.01})] * 2
    with pytest.raises(ValueError, match="warm-up"):
        bench(range(2), StubPipeline(clock, steps), PipelineParams(), warmup=2, clock=clock)


class Passes:
    """A re-iterable source of `n` stub frames per pass that counts its passes."""

    def __init__(self, n: int) -> None:
        self.n, self.passes = n, 0

    def __iter__(self):
        self.passes += 1
        for _ in range(self.n):
            yield SimpleNamespace(cameras=(SimpleNamespace(shape=(6, 8)), SimpleNamespace(shape=(6, 8))))


def test_time_decoding_passes_through_the_source_again_until_enough_frames_are_timed():
    source = Passes(2)
    timing = time_decoding(source, 5, warmup=1)
    assert source.passes == 3 and timing["frames"] == 5 and timing["image_sizes"] == [((6, 8), (6, 8))]
    assert 0 <= timing["cpu_ms_p50"] <= timing["cpu_ms_p95"] and 0 <= timing["wall_ms_p50"] <= timing["wall_ms_p95"]
    with pytest.raises(ValueError, match="no frames"):
        time_decoding(Passes(0), 1)


def test_the_image_branchs_mask_age_is_reported_when_it_runs():
    assert "image_masks" not in synthetic_run()  # no image branch: nothing to report

    class WithMasks(StubPipeline):
        def __init__(self, clock, steps, ages):
            super().__init__(clock, steps)
            self.ages = iter(ages)

        def step(self, frame, params):
            result = super().step(frame, params)
            age = next(self.ages)
            masks = MaskSet(0, 0.0, (), 0.0)
            details = ImageSegmentationDetails(masks, age, 0.0, (), (), (1, 2))  # masks of two rocks
            rocks = ("rock 1", "rock 2") if age < 6 else ()  # the step with 6-frame-old masks went without them
            return SimpleNamespace(
                **vars(result) | {"segmentation_details": {"img": details}, "rock_clouds": {"img": rocks}}
            )

    clock = FakeClock()
    steps = [(0.1, {"bilateral": MS}, {"cloud": MS, "poses": 2 * MS})] * 6
    ages = [0, 0, 1, 2, 3, 6]  # the first two are warm-up
    metrics = bench(range(6), WithMasks(clock, steps, ages), PipelineParams(), warmup=2, clock=clock)
    assert metrics["image_masks"] == {
        "age_frames_mean": 3.0,
        "age_frames_p50": 2.5,
        "age_frames_max": 6,
        "steps_without_its_rocks": 1,
    }
    expected = (
        "the masks in use were 3.0 frames old on average (median 2.5, max 6); 1 of 4 steps went without its rocks"
    )
    assert any(expected in line for line in table_lines(metrics))


@pytest.mark.slow
def test_decode_timing_reads_both_cameras_at_960x600(tmp_path, machine):
    """The decode benchmark (`workbench bench --decode-only`) on a bag of 960x600 frames (JPEG colour, 16-bit
    depth): every frame read, both cameras at full size, wall and CPU times per frame (how fast is the benchmark's
    to report, not a test's)."""
    from workbench.sim.source import SimSource

    path, _ = record_bag(SimSource("sweep-7", 10, 0), tmp_path / "sweep.mcap", LAB)
    timing = time_decoding(open_bag_source(path, LAB), 20, warmup=2)
    print(f"decode per frame: {timing} (load {os.getloadavg()[0]:.1f})")
    assert timing["frames"] == 20 and timing["image_sizes"] == [((600, 960), (600, 960))]
    for key in ("wall_ms_p50", "wall_ms_p95", "cpu_ms_p50", "cpu_ms_p95"):
        assert 0.0 < timing[key] < float("inf"), key


def test_bench_decode_only_times_the_bags_frames(tmp_path, sample_bag):
    from workbench.cli import bench

    report = tmp_path / "decode.json"
    assert bench(SourceArgs(source=f"bag:{sample_bag}", frames=4), decode_only=True, warmup=1, json=report) == 0
    metrics = json.loads(report.read_text())["metrics"]
    assert metrics["frames"] == 4 and metrics["image_sizes"] == [[[600, 960], [600, 960]]]
    assert 0 < metrics["cpu_ms_p50"] <= metrics["cpu_ms_p95"]
