"""What every eval suite shares: stage-time statistics, the JSON report and its printed table."""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from pipeline.frames import Frame
from pipeline.geometry import invert
from pipeline.robot import Role
from pipeline.runner import Pipeline
from workbench.eval.distributed import Failure
from workbench.files import write_bytes_atomic


def fmt(value: float | None, width: int = 7) -> str:
    """A table cell: `value` with two decimals right-aligned in `width`, "--" where there is none."""
    return f"{'--':>{width}s}" if value is None else f"{value:{width}.2f}"


def stage_times_ms(timings: Iterable[dict[str, float]]) -> dict[str, dict[str, float]]:
    """Median and p95 [ms] of each stage over the steps' `Result.timings_s` (first two left out: JIT compilation)."""
    samples: dict[str, list[float]] = {}
    for step in list(timings)[2:]:
        for stage, seconds in step.items():
            samples.setdefault(stage, []).append(seconds * 1e3)
    return {s: {"median": float(np.median(v)), "p95": float(np.percentile(v, 95))} for s, v in samples.items()}


def T_swing_aux(pipeline: Pipeline, frame: Frame) -> np.ndarray:
    """(4, 4) the swing-axis frame (where the workspace filter is defined) from the aux frame, at the frame's q."""
    T_base_swing = pipeline.robot.joint_frame(Role.SWING, frame.q, np.asarray(pipeline.calibration.joint_offsets))
    return invert(T_base_swing) @ pipeline.calibration.T_base_aux


def ratio(numerator: float, denominator: float) -> float | None:
    return float(numerator / denominator) if denominator else None


def write_report(
    path: Path | None,
    suite: str,
    metrics: dict,
    config: dict,
    wall_s: float | None = None,
    failed: Sequence[Failure] = (),
) -> dict:
    """The suite's report (JSON at `path`, written atomically): metrics, the config that reproduces them, the units
    that failed (by key and seed, `workbench.eval.distributed`) and, where the command measured it, its wall
    time."""
    report = {"suite": suite, "metrics": metrics, "config": config, "failed": [f.report() for f in failed]}
    if wall_s is not None:
        report["wall_s"] = wall_s
    if path is not None:
        write_bytes_atomic(path, json.dumps(report, indent=2).encode())
    return report


def print_metrics(metrics: dict, prefix: str = "") -> None:
    """Nested metrics as `a.b.c  value` lines."""
    for key, value in metrics.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            print_metrics(value, f"{name}.")
        elif isinstance(value, float):
            print(f"{name:60s} {value:.4f}")
        else:
            print(f"{name:60s} {value}")
