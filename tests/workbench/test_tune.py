"""`workbench tune`'s parts without a search: the space from the parameter definitions, the objective and its
latency constraint, the arguments' checks, the importance, the files (the search itself runs on a real cluster in
test_eval_distributed.py)."""

from __future__ import annotations

import csv
import io

import pytest

from pipeline.config import TUNABLES, ConfigError, PipelineParams
from workbench.eval.segmentation import FrameMatch
from workbench.tune import LATENCY_PENALTY, TuneArgs, importance, score, search_space, trials_csv, with_values

PATHS = ("rock_segmentation.eps_m", "rock_segmentation.min_points")


def match(n_predicted: int, rocks_s: float = 0.05) -> FrameMatch:
    return FrameMatch(n_predicted, 5, n_predicted, n_predicted, 0, 0, rocks_s=rocks_s)


def test_the_space_is_the_parameter_definitions_ranges_and_steps():
    space = search_space(PATHS)
    eps, points = (next(t for t in TUNABLES if t.path == p) for p in PATHS)
    assert (space[PATHS[0]].lower, space[PATHS[0]].upper, space[PATHS[0]].sampler.q) == (eps.min, eps.max, eps.step)
    assert space[PATHS[1]].lower == points.min and space[PATHS[1]].sampler.q == points.step
    assert type(space[PATHS[1]]).__name__ == "Integer" and type(space[PATHS[0]]).__name__ == "Float"


def test_values_are_set_by_path_and_checked_against_their_range():
    params = with_values(PipelineParams(), {PATHS[0]: 0.04, PATHS[1]: 9})
    assert params.rock_segmentation.eps_m == 0.04 and params.rock_segmentation.min_points == 9
    with pytest.raises(ConfigError, match="between"):
        with_values(PipelineParams(), {PATHS[0]: 5.0})


def test_the_objective_weighs_its_parts_and_the_latency_constraint_costs_the_penalty():
    # Two layouts of two frames; each layout's first frame is a slow warm-up the latency leaves out.
    counted = [(5, match(5, 0.3)), (5, match(4)), (7, match(7, 0.3)), (7, match(7))]
    pressed = [{"outcome": "success"}, {"outcome": "no_contact"}]
    s = score(counted, pressed, TuneArgs(segmentation_weight=1.0, pressing_weight=0.5))
    assert s.consistent_pct == 75.0 and s.success_pct == 50.0 and s.objective == 75.0 + 25.0
    assert s.rocks_ms_p50 == pytest.approx(50.0)
    slow = score(counted, [], TuneArgs(max_rocks_ms=40.0))
    assert slow.objective == pytest.approx(75.0 - LATENCY_PENALTY)
    assert score(counted, [], TuneArgs(max_rocks_ms=60.0)).objective == 75.0


def test_the_arguments_are_checked():
    with pytest.raises(ConfigError, match="not tunable"):
        TuneArgs(parameters=("rock_segmentation.voxel_m",))
    with pytest.raises(ConfigError, match="overlap"):
        TuneArgs(tuning_seed_base=2010)
    with pytest.raises(ConfigError, match="weights"):
        TuneArgs(segmentation_weight=0.0)
    with pytest.raises(ConfigError, match="batches"):
        TuneArgs(tuning_seeds=2, batches=3)
    with pytest.raises(ConfigError, match="warm-up"):
        TuneArgs(frames=1, max_rocks_ms=100.0)


def _rows():
    # The objective follows eps alone: its importance must dominate min_points'.
    rows = []
    for k in range(12):
        eps, points = 0.01 + 0.01 * k, 1 + (7 * k) % 40
        rows.append({"trial": f"t{k}", "parameters": {PATHS[0]: eps, PATHS[1]: points}, "objective": 100 - 500 * eps,
                     "batches": 3, "consistent_pct": None, "success_pct": None, "rocks_ms_p50": None, "wall_s": 1.0,
                     "error": None})  # fmt: skip
    return rows


def test_importance_ranks_the_parameter_the_objective_follows_first():
    weights = importance(_rows(), TuneArgs(parameters=PATHS))
    assert set(weights) == set(PATHS) and weights[PATHS[0]] > weights[PATHS[1]]
    assert importance(_rows()[:2], TuneArgs(parameters=PATHS)) == {}  # too few complete trials


def test_the_trials_table_has_a_row_per_trial_with_its_parameters():
    table = list(csv.reader(io.StringIO(trials_csv(_rows(), PATHS).decode())))
    assert table[0][:3] == ["trial", *PATHS] and len(table) == 13
    assert table[1][:3] == ["t0", "0.01", "1"]
