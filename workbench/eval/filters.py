"""`workbench eval filters`: points removed and time taken by each point-cloud filter (paper, appendix "Point cloud
filters characterization").

Both stacks start from the fused cloud of both cameras (`Result.cloud_aux`): the rocks stack is the box filter `b`,
the 3D self-filter `s` and the grizzly filter `g` (`g∘s∘b`); the scene stack is the workspace filter `w` and the
3D self-filter `s` (`s∘w`). Per frame and per filter:
- abs_pct: points the filter removes, in % of the stack's input (so a stack's abs_pct is the sum of its filters',
  100 (1 - out / in));
- rel_pct: points the filter removes, in % of its own input (the preceding filter's output); none for a stack;
- ms: the filter's time from `Result.timings_s` (a stack's is the sum of its filters'), the first two frames left
  out (JIT compilation).
Each is reported as mean, std and median over frames (a frame whose filter input is empty has no rel_pct).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from pipeline.config import PipelineParams
from pipeline.frames import Frame, Result
from pipeline.runner import Pipeline

WARMUP_FRAMES = 2  # left out of the times (JIT compilation)

# name -> (timing keys, input attribute, output attribute) of each filter, stack by stack, in the paper's order.
ROCKS_FILTERS = {
    "b": (("box_filter",), "cloud_aux", "cloud_box_aux"),
    "s_rocks": (("sdf_self_filter_rocks",), "cloud_box_aux", "cloud_box_robot_free_aux"),
    "g": (("grizzly_filter",), "cloud_box_robot_free_aux", "cloud_rocks_aux"),
}
SCENE_FILTERS = {
    "w": (("workspace_filter",), "cloud_aux", "cloud_workspace_aux"),
    "s_scene": (("sdf_self_filter_scene",), "cloud_workspace_aux", "cloud_scene_aux"),
}
STACKS = {"gsb": ROCKS_FILTERS, "sw": SCENE_FILTERS}
NAMES = ("b", "s_rocks", "g", "gsb", "w", "s_scene", "sw")

# The paper's table: name -> (abs %, rel %, ms); None where it has no value.
PAPER = {
    "b": (87.53, 87.53, 4.21),
    "s_rocks": (0.04, 0.30, 6.34),
    "g": (4.49, 35.12, 34.67),
    "gsb": (92.05, None, 45.23),
    "w": (58.16, 58.16, 4.35),
    "s_scene": (4.87, 11.62, 40.93),
    "sw": (63.4, None, 45.28),
}
PAPER_INPUT_POINTS = (107.3e3, 2.3e3)  # mean, std


def _pct(removed: int, of: int) -> float | None:
    return 100.0 * removed / of if of else None


def frame_stats(result: Result) -> dict[str, dict[str, float | None]]:
    """One step's abs_pct, rel_pct and ms (None where the stage did not run) for every filter and stack."""
    n_in = len(result.cloud_aux)
    stats: dict[str, dict[str, float | None]] = {}

    def ms(keys: Sequence[str]) -> float | None:
        times = [result.timings_s[k] for k in keys if k in result.timings_s]
        return 1e3 * sum(times) if times else None

    for stack, filters in STACKS.items():
        for name, (keys, before, after) in filters.items():
            n_before, n_after = len(getattr(result, before)), len(getattr(result, after))
            stats[name] = {
                "abs_pct": _pct(n_before - n_after, n_in),
                "rel_pct": _pct(n_before - n_after, n_before),
                "ms": ms(keys),
            }
        last = list(filters.values())[-1][2]
        stats[stack] = {
            "abs_pct": _pct(n_in - len(getattr(result, last)), n_in),
            "rel_pct": None,
            "ms": ms([k for keys, _, _ in filters.values() for k in keys]),
        }
    return stats


def _mean_std(values: Iterable[float | None]) -> dict[str, float | None]:
    v = np.array([x for x in values if x is not None], dtype=np.float64)
    if not len(v):
        return {"mean": None, "std": None, "median": None}
    return {"mean": float(v.mean()), "std": float(v.std()), "median": float(np.median(v))}


def summarise(results: Sequence[Result]) -> dict:
    """Mean, std and median over the steps of every filter's abs_pct, rel_pct and ms, and of the input cloud's size."""
    per_frame = [frame_stats(r) for r in results]
    timed = per_frame[WARMUP_FRAMES:] or per_frame
    filters = {
        name: {
            "abs_pct": _mean_std(f[name]["abs_pct"] for f in per_frame),
            "rel_pct": _mean_std(f[name]["rel_pct"] for f in per_frame),
            "ms": _mean_std(f[name]["ms"] for f in timed),
        }
        for name in NAMES
    }
    return {
        "filters": filters,
        "input_points": _mean_std(len(r.cloud_aux) for r in results),
        "frames": len(results),
        "timed_frames": len(timed),
    }


def evaluate(frames: Iterable[Frame], pipeline: Pipeline, params: PipelineParams) -> dict:
    """Run `pipeline` over `frames` (in order: the background model carries over) and summarise its filters."""
    return summarise([pipeline.step_rocks(frame, params).result for frame in frames])  # no stage 4: not scored


def _cell(stats: dict[str, float | None]) -> str:
    if stats["mean"] is None:
        return f"{'--':>15s}"
    return f"{stats['mean']:7.2f} ± {stats['std']:5.2f}"


def _paper(value: float | None) -> str:
    return f"{'--':>6s}" if value is None else f"{value:6.2f}"


def print_table(metrics: dict) -> None:
    """The paper's table, ours (mean ± std) with the paper's value beside each column."""
    labels = {
        "b": "Box (b)",
        "s_rocks": "3D Self-filter (s)",
        "g": "Grizzly (g)",
        "gsb": "g∘s∘b",
        "w": "Workspace (w)",
        "s_scene": "3D Self-filter (s)",
        "sw": "s∘w",
    }
    inp = metrics["input_points"]
    print(
        f"input cloud: {inp['mean'] / 1e3:.1f} ± {inp['std'] / 1e3:.1f} k points "
        f"(paper {PAPER_INPUT_POINTS[0] / 1e3:.1f} ± {PAPER_INPUT_POINTS[1] / 1e3:.1f} k); "
        f"{metrics['frames']} frames, times over {metrics['timed_frames']}"
    )
    header = f"{'':7s}{'Filter':20s}{'Absolute [%]':>17s}{'paper':>8s}{'Relative [%]':>17s}{'paper':>8s}"
    header += f"{'Time [ms]':>17s}{'paper':>8s}{'median':>8s}"
    print(header)
    for stack, names in (("rocks", ("b", "s_rocks", "g", "gsb")), ("scene", ("w", "s_scene", "sw"))):
        print("-" * len(header))
        for name in names:
            m, (p_abs, p_rel, p_ms) = metrics["filters"][name], PAPER[name]
            print(
                f"{stack:7s}{labels[name]:20s}{_cell(m['abs_pct']):>17s}{_paper(p_abs):>8s}"
                f"{_cell(m['rel_pct']):>17s}{_paper(p_rel):>8s}{_cell(m['ms']):>17s}{_paper(p_ms):>8s}"
                f"{_paper(m['ms']['median']):>8s}"
            )
