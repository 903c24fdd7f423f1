"""The eval suites' units in-process and as Ray tasks (workbench/eval/distributed.py): results keyed and merged in
key order, failures named by seed, a dead worker's task retried, and a small eval on a real local Ray cluster
(`ray start --head`, 2 CPUs) equal to the in-process run number for number."""

from __future__ import annotations

import os
import secrets
import socket
import subprocess
import sys
import tempfile
from functools import partial
from pathlib import Path

import pytest

from pipeline.config import PipelineParams
from workbench.eval import calibration, image_segmentation, segmentation
from workbench.eval.commands import sim_pipeline
from workbench.eval.distributed import Unit, per_process, rig_key, run_units
from workbench.sim.source import default_rig

# On one test worker (`./wb test` runs them in parallel): `ray stop --force` at the end of a cluster stops every Ray
# process on the machine, another worker's cluster included.
pytestmark = pytest.mark.xdist_group("ray")


def square(x: int) -> int:
    return x * x


def fails_on_odd(x: int) -> int:
    if x % 2:
        raise ValueError(f"odd {x}")
    return x


def dies_once(marker: str, x: int) -> int:
    """Kills its own worker process the first time it runs (a node lost mid-task), then returns x."""
    if not Path(marker).exists():
        Path(marker).touch()
        os._exit(1)
    return x


def test_in_process_results_are_keyed_and_a_failure_names_its_seed_without_sinking_the_run():
    units = [Unit((k,), 100 + k, fails_on_odd, (k,)) for k in (3, 0, 2, 1)]
    results, failures = run_units(units, progress=False)
    assert results == {(0,): 0, (2,): 2}
    assert [(f.key, f.seed) for f in failures] == [((1,), 101), ((3,), 103)]
    assert failures[0].error == "ValueError: odd 1" and "fails_on_odd" in failures[0].traceback
    assert failures[0].report() == {"unit": [1], "seed": 101, "error": "ValueError: odd 1"}
    with pytest.raises(ValueError, match="unique"):
        run_units([Unit((0,), 0, square, (1,)), Unit((0,), 1, square, (2,))], progress=False)


def test_a_per_process_value_is_made_once_per_key_and_dropped_when_the_run_ends():
    made = []

    def shared(key: str, x: int) -> int:
        return per_process(("t", key), lambda: made.append(key) or len(made))

    units = [Unit((k,), 0, shared, ("a" if k < 3 else "b", k)) for k in range(5)]
    results, _ = run_units(units, progress=False)
    assert made == ["a", "b"] and [results[(k,)] for k in range(5)] == [1, 1, 1, 2, 2]
    run_units(units[:1], progress=False)
    assert made == ["a", "b", "a"]  # made anew: the last run's value went with it


def test_a_rig_in_a_key_is_its_file_or_the_object_itself():
    """Two rigs built in code alike are still two sites: only the same object shares a value."""
    from pipeline.rig import Rig

    rig = default_rig()
    assert rig_key(rig) == ("file", str(rig.path))
    first, second = (Rig(rig.name, rig.machine, rig.T_base_aux, rig.grate, rig.cameras) for _ in range(2))
    assert rig_key(first) == rig_key(first) != rig_key(second)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_cluster_address():
    """A real local Ray cluster, 2 CPUs, in a temporary directory, stopped at the end."""
    import ray.cloudpickle

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this test module
    ray_cli = str(Path(sys.executable).with_name("ray"))
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's socket paths live under it
    # Ray >= 2.5x starts a cluster only with an authentication token, which every client must hold: one for this
    # cluster, in its directory, for the cluster and this process (a fresh machine has none in ~/.ray).
    token = Path(temp) / "auth_token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    before = os.environ.get("RAY_AUTH_TOKEN_PATH")
    os.environ["RAY_AUTH_TOKEN_PATH"] = str(token)
    port = _free_port()
    start = [ray_cli, "start", "--head", f"--port={port}", "--num-cpus=2", f"--temp-dir={temp}"]
    start += ["--node-ip-address=127.0.0.1", "--include-dashboard=false", "--disable-usage-stats"]
    try:
        started = subprocess.run(start, capture_output=True, text=True, timeout=120)
        assert started.returncode == 0, f"ray start failed: {started.stdout[-2000:]}{started.stderr[-2000:]}"
        yield f"127.0.0.1:{port}"
    finally:
        subprocess.run([ray_cli, "stop", "--force"], capture_output=True, timeout=120)
        if before is None:
            os.environ.pop("RAY_AUTH_TOKEN_PATH", None)
        else:
            os.environ["RAY_AUTH_TOKEN_PATH"] = before


@pytest.mark.slow
def test_units_on_a_real_cluster_come_back_keyed_failures_named_and_dead_workers_retried(ray_cluster_address, tmp_path):
    units = [Unit((k,), 100 + k, fails_on_odd, (k,)) for k in range(4)]
    units.append(Unit((9,), 109, dies_once, (str(tmp_path / "died"), 9)))
    results, failures = run_units(units, ray_cluster_address, progress=False)
    assert results == {(0,): 0, (2,): 2, (9,): 9}  # the unit whose worker died ran again, on a new worker
    assert (tmp_path / "died").exists()
    assert [(f.seed, f.error) for f in failures] == [(101, "ValueError: odd 1"), (103, "ValueError: odd 3")]


@pytest.mark.slow
def test_a_small_eval_on_the_cluster_equals_the_in_process_run_number_for_number(ray_cluster_address):
    make = partial(sim_pipeline, default_rig())
    args = ((1, 3), 2, 2, 2000, make, PipelineParams())
    here, here_failed = segmentation.evaluate(*args, progress=False)
    there, there_failed = segmentation.evaluate(*args, ray=ray_cluster_address, progress=False)
    assert here_failed == there_failed == []
    assert set(here["pcl"]) == {"rocks_1", "rocks_3"}
    for rows in (here["pcl"], there["pcl"]):
        for row in rows.values():
            assert row.pop("rocks_ms_p50") > 0  # a time, the one figure that depends on where the unit ran
    assert there == here


@pytest.mark.slow
def test_the_image_branch_on_the_cluster_equals_the_in_process_run_mask_ap_included(ray_cluster_address):
    """Its mask AP is one COCOeval over every unit's images: merged in key order, it is the same wherever they ran."""
    rig = default_rig()
    make = partial(sim_pipeline, rig, True)
    params = make().effective_params(PipelineParams())
    args = ((2, 3), 1, 2, 2000, make, params)
    here, here_failed = image_segmentation.evaluate(*args, with_pcl=True, progress=False)
    there, there_failed = image_segmentation.evaluate(*args, with_pcl=True, ray=ray_cluster_address, progress=False)
    assert here_failed == there_failed == []
    for metrics in (here, there):
        assert metrics["img"].pop("inference_ms")["images"] == 4  # 2 units x 1 frame after the first x 2 cameras
    assert here["img"]["mask_ap50"]["all"] > 0.5
    assert there == here


def trial_that_dies_once(config: dict, *, marker: str) -> None:
    """A Tune trial whose worker process dies the first time it runs (a node lost mid-trial)."""
    from ray import tune

    if not Path(marker).exists():
        Path(marker).touch()
        os._exit(1)
    tune.report({"objective": config["x"]})


@pytest.mark.slow
def test_a_search_trial_whose_worker_dies_runs_again(ray_cluster_address, tmp_path):
    import ray
    from ray import tune

    from workbench.tune import search_run_config

    ray.init(address=ray_cluster_address, log_to_driver=False)
    try:
        trainable = tune.with_parameters(trial_that_dies_once, marker=str(tmp_path / "died"))
        tuner = tune.Tuner(
            tune.with_resources(trainable, {"cpu": 1}),
            param_space={"x": 3.0},
            tune_config=tune.TuneConfig(metric="objective", mode="max", num_samples=1),
            run_config=search_run_config(tmp_path, progress=False),
        )
        [result] = list(tuner.fit())
    finally:
        ray.shutdown()
    assert (tmp_path / "died").exists()
    assert result.error is None and result.metrics["objective"] == 3.0


@pytest.mark.slow
def test_a_small_search_on_the_cluster_writes_a_params_file_and_scores_it_on_held_out_seeds(
    ray_cluster_address, tmp_path
):
    import json

    from pipeline.config import load_params
    from workbench.tune import TuneArgs, tune_command

    args = TuneArgs(rocks=(1,), tuning_seeds=2, batches=1, trials=2, frames=1, held_out_configs=1)
    assert tune_command(args, PipelineParams(), None, tmp_path, ray_cluster_address, False, "test") == 0
    summary = json.loads((tmp_path / "tune.json").read_text())
    assert len(summary["trials"]) == 2 and summary["complete"] >= 1
    defaults = summary["default"]["parameters"]
    assert summary["trials"][0]["parameters"] == defaults  # the search starts from the defaults
    best = load_params(tmp_path / "best_params.yaml")
    assert best.rock_segmentation.eps_m == summary["best"]["parameters"]["rock_segmentation.eps_m"]
    held = summary["best"]["held_out"], summary["default"]["held_out"]
    assert all(set(h["consistent_pct"]) == {"1"} for h in held)
    assert summary["beat_defaults"] == (held[0]["objective"] > held[1]["objective"])
    for name in ("report.md", "trials.csv", "objective.png", "importance.png"):
        assert (tmp_path / name).stat().st_size > 0


@pytest.mark.slow
def test_the_calibration_suite_on_the_cluster_equals_the_in_process_run(ray_cluster_address):
    """Its ICP guesses and noise draws are units; the keypoint draws solve with the cameras the reported ICP left."""
    args = {"icp_frames": 2, "icp_trials": 2, "keypoint_frames": 6, "noise_draws": 2, "log": lambda line: None}
    here = calibration.evaluate(**args, progress=False)
    there = calibration.evaluate(**args, ray=ray_cluster_address, progress=False)
    assert here["failed"] == there["failed"] == []
    assert len(here["icp"]["trials"]) == 2 and here["keypoints"]["noise_draws"]["draws"] == 2
    assert here["keypoints"]["step3"]["converged"]
    assert _untimed(there) == _untimed(here)


def _untimed(value):
    """A report's metrics without its times (which depend on where the units ran)."""
    if isinstance(value, dict):
        timed = ("ms", "wall_s", "render_s")
        return {
            k: _untimed(v) for k, v in value.items() if k not in timed and "time" not in k and not k.endswith("_ms")
        }
    if isinstance(value, list):
        return [_untimed(v) for v in value]
    return value


@pytest.mark.slow
def test_the_single_stream_suites_on_the_cluster_equal_the_in_process_runs(ray_cluster_address, tmp_path, run_cli):
    """Self-filter (a unit per padding, one for the 3D filter), faults (a unit per fault), occlusion (one stream; the
    filters suite goes through the same command body): the same report wherever the units ran."""
    import json

    suites = {
        "self-filter": ["--scenario", "sweep-2", "--frames", "3", "--paddings", "0", "0.05"],
        "faults": ["--scenario", "sweep-2", "--frames", "8", "--at", "3", "--faults", "joint_jump", "depth_half"],
        "occlusion": ["--scenario", "sweep-2", "--frames", "4", "--warmup", "2"],
    }
    for suite, flags in suites.items():
        reports = []
        for where in ([], ["--ray", ray_cluster_address]):
            out = tmp_path / f"{suite}-{len(where)}.json"
            assert run_cli(["eval", suite, *flags, *where, "--json", str(out)]) == 0, suite
            reports.append(json.loads(out.read_text())["metrics"])
        assert _untimed(reports[1]) == _untimed(reports[0]), suite
        assert reports[0], suite
