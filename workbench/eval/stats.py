"""What a count of trials can tell: a rate's 95 % interval, a paired difference between two methods tried on the
same scenes, and how many trials a difference of a given size needs before it shows."""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from scipy import stats

CONFIDENCE = 0.95
# Below this many scenes a bootstrap over scenes has too few distinct resamples for its interval to be trusted
# (2 scenes give 3): the difference is reported, its verdict is not.
MIN_SCENES_FOR_VERDICT = 10


def wilson_pct(successes: int, trials: int) -> tuple[float, float] | None:
    """The Wilson score interval of a rate, in percent (None without trials): unlike the normal approximation it
    stays inside [0, 100] and is honest at 0 % and 100 %, where the evaluation's rates often sit."""
    if trials <= 0:
        return None
    ci = stats.binomtest(int(successes), int(trials)).proportion_ci(CONFIDENCE, method="wilson")
    return 100.0 * float(ci.low), 100.0 * float(ci.high)


def paired_difference_pct(
    a: Mapping[int, tuple[int, int]], b: Mapping[int, tuple[int, int]], resamples: int = 5000, seed: int = 0
) -> dict | None:
    """Method a's pooled rate minus method b's, both tried on the same scenes: `a[scene] = (successes, trials)`.
    The 95 % interval resamples whole scenes (a bootstrap over scenes, percentile), which keeps what a scene does to
    both methods together: the methods' trials differ in number and pose, so they cannot be paired one by one.
    `rates_pct`: the two pooled rates over those scenes; `established`: the interval excludes 0 (None below
    `MIN_SCENES_FOR_VERDICT` scenes). None with fewer than two shared scenes with trials."""
    scenes = sorted(s for s in set(a) & set(b) if a[s][1] > 0 and b[s][1] > 0)
    if len(scenes) < 2:
        return None
    counts = np.array([[*a[s], *b[s]] for s in scenes], np.float64)  # (S, 4): successes, trials of a, then of b

    def difference(rows: np.ndarray) -> np.ndarray:
        total = rows.sum(axis=-2)
        return 100.0 * (total[..., 0] / total[..., 1] - total[..., 2] / total[..., 3])

    rng = np.random.default_rng(seed)
    draws = difference(counts[rng.integers(0, len(scenes), (resamples, len(scenes)))])
    lo, hi = np.percentile(draws, [50 * (1 - CONFIDENCE), 50 * (1 + CONFIDENCE)])
    total = counts.sum(axis=0)
    return {
        "rates_pct": [100.0 * total[0] / total[1], 100.0 * total[2] / total[3]],
        "difference_pct": float(difference(counts)),
        "ci95_pct": [float(lo), float(hi)],
        "scenes": len(scenes),
        "established": bool(lo > 0 or hi < 0) if len(scenes) >= MIN_SCENES_FOR_VERDICT else None,
    }


VERDICTS = {True: "established", False: "not established", None: "too few scenes for a verdict"}
"""How a comparison's `established` reads."""


def trials_to_tell_apart(rate_a: float, rate_b: float, alpha: float = 0.05, power: float = 0.8) -> int | None:
    """Trials per method a two-sided two-proportion test needs to show rates `rate_a` and `rate_b` (fractions)
    apart with this power (normal approximation); None when they are equal."""
    if rate_a == rate_b:
        return None
    z_alpha, z_power = stats.norm.ppf(1 - alpha / 2), stats.norm.ppf(power)
    mean = (rate_a + rate_b) / 2
    spread = z_alpha * math.sqrt(2 * mean * (1 - mean)) + z_power * math.sqrt(
        rate_a * (1 - rate_a) + rate_b * (1 - rate_b)
    )
    return math.ceil(spread**2 / (rate_a - rate_b) ** 2)
