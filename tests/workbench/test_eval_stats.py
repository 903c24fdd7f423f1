"""The evaluation's statistics against textbook values: Wilson intervals, the paired bootstrap over scenes, and the
trials a two-proportion test needs."""

import numpy as np
import pytest

from workbench.eval.stats import paired_difference_pct, trials_to_tell_apart, wilson_pct


def test_wilson_interval_matches_the_textbook_and_stays_inside_0_100():
    lo, hi = wilson_pct(36, 36)  # the centroid:img: 100 % [90.4, 100]
    assert lo == pytest.approx(90.4, abs=0.05) and hi == pytest.approx(100.0)
    lo, hi = wilson_pct(81, 100)  # Wilson (1927) as in Newcombe (1998), 81/100: 0.7222-0.8749 (no continuity)
    assert lo == pytest.approx(72.22, abs=0.01) and hi == pytest.approx(87.49, abs=0.01)
    assert wilson_pct(0, 10)[0] == 0.0 and wilson_pct(0, 0) is None


def test_the_paired_difference_resamples_scenes_and_says_when_it_is_established():
    rng = np.random.default_rng(1)
    better = {s: (int(rng.binomial(6, 0.95)), 6) for s in range(40)}
    worse = {s: (int(rng.binomial(6, 0.6)), 6) for s in range(40)}
    out = paired_difference_pct(better, worse)
    pooled = 100 * (sum(k for k, _ in better.values()) - sum(k for k, _ in worse.values())) / 240
    assert out["difference_pct"] == pytest.approx(pooled) and out["scenes"] == 40
    lo, hi = out["ci95_pct"]
    assert lo < out["difference_pct"] < hi and lo > 0 and out["established"]
    same = paired_difference_pct(better, better)
    assert same["difference_pct"] == 0.0 and not same["established"]
    few = {0: (3, 6), 1: (6, 6)}
    assert paired_difference_pct(few, {0: (4, 6)}) is None  # one shared scene: no interval
    two = paired_difference_pct(few, {0: (6, 6), 1: (6, 6)})
    assert two["difference_pct"] == -25.0 and two["established"] is None  # 2 scenes: no verdict
    mixed = {s: ((6, 6) if s % 2 else (3, 6)) for s in range(20)}
    flipped = {s: ((3, 6) if s % 2 else (6, 6)) for s in range(20)}
    noisy = paired_difference_pct(mixed, flipped)
    assert noisy["ci95_pct"][0] < 0 < noisy["ci95_pct"][1] and noisy["established"] is False


def test_trials_to_tell_ten_points_apart():
    # 90 % against 80 %, alpha 0.05, power 0.8: ~199 trials per group (Fleiss's formula without continuity).
    assert trials_to_tell_apart(0.9, 0.8) == pytest.approx(199, abs=2)
    assert trials_to_tell_apart(0.5, 0.5) is None
    assert trials_to_tell_apart(0.95, 0.85) < trials_to_tell_apart(0.9, 0.8)
