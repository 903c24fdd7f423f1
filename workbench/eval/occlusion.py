"""`workbench eval occlusion`: the filled depth inside the robot's mask against the depth of the scene without it.

On the cloud's pixel grid, once the arm has swept the grate (frames from `warmup` on):
- filled_mae_m: |I_filled - robot-free truth| over masked pixels that got a value (their background was observed);
- filled_coverage: share of masked pixels with a surface behind them that got a value, counting the pixels whose
  hidden surface lies in the hammer's workspace (the grate and its rocks: where the fill is used); behind the cab and
  tracks, which never move, nothing can be observed, so filled_coverage_all, over every masked pixel, is lower;
- observed_mae_m: the raw depth's own error against the truth on pixels the robot does not cover (the yardstick:
  filled pixels should be about as good as observed ones); observed_filtered_mae_m the same after the bilateral.
Medians are reported beside the means because stereo depth has heavy-tailed errors at depth edges.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence

import numpy as np

from pipeline.clouds import valid_depth, workspace_filter
from pipeline.config import PipelineParams
from pipeline.frames import Frame
from pipeline.geometry import unproject
from pipeline.runner import Pipeline
from workbench.eval.report import T_swing_aux, ratio, stage_times_ms


def _summary(errors: list[np.ndarray]) -> tuple[float | None, float | None]:
    e = np.concatenate(errors) if errors else np.zeros(0)
    return (float(e.mean()), float(np.median(e))) if len(e) else (None, None)


def evaluate(frames: Iterable[Frame], pipeline: Pipeline, params: PipelineParams, warmup: int) -> dict:
    filled_err: dict[str, list[np.ndarray]] = defaultdict(list)
    observed_err: dict[str, list[np.ndarray]] = defaultdict(list)
    observed_filtered_err: dict[str, list[np.ndarray]] = defaultdict(list)
    masked: dict[str, int] = defaultdict(int)
    covered: dict[str, int] = defaultdict(int)
    masked_all: dict[str, int] = defaultdict(int)
    covered_all: dict[str, int] = defaultdict(int)
    timings: list[dict[str, float]] = []
    params = pipeline.effective_params(params)
    for frame in frames:
        result = pipeline.step_rocks(frame, params).result  # no stage 4: not scored
        timings.append(result.timings_s)
        if frame.index < warmup:
            continue
        T_swing = T_swing_aux(pipeline, frame)
        for cam, out, truth in zip(frame.cameras, result.cameras, frame.truth.cameras, strict=True):
            s = out.stride
            free = truth.depth_robot_free_m[::s, ::s]
            ideal = truth.depth_ideal_m[::s, ::s]
            behind = out.robot_mask & np.isfinite(free)
            got = behind & np.isfinite(out.filled_m)
            masked_all[cam.name] += int(behind.sum())
            covered_all[cam.name] += int(got.sum())
            # The hidden surface's true position decides whether the pixel is in the workspace.
            points_cam, pixels = unproject(np.where(behind, free, np.float32(np.nan)), out.K_grid)
            in_workspace = np.zeros_like(behind)
            in_workspace[pixels[:, 0], pixels[:, 1]] = workspace_filter(
                points_cam, params.workspace, T_swing @ truth.T_aux_cam
            )
            masked[cam.name] += int(in_workspace.sum())
            covered[cam.name] += int((in_workspace & got).sum())
            filled_err[cam.name].append(np.abs(out.filled_m[got] - free[got]))
            raw = valid_depth(cam.depth_m, params.acquisition)[::s, ::s]
            seen = ~out.robot_mask & ~truth.robot_mask[::s, ::s] & np.isfinite(ideal)
            ok = seen & np.isfinite(raw)
            observed_err[cam.name].append(np.abs(raw[ok] - ideal[ok]))
            ok = seen & np.isfinite(out.depth_m)
            observed_filtered_err[cam.name].append(np.abs(out.depth_m[ok] - ideal[ok]))

    def block(keys: Sequence[str]) -> dict:
        f_mae, f_med = _summary([e for k in keys for e in filled_err[k]])
        o_mae, o_med = _summary([e for k in keys for e in observed_err[k]])
        of_mae, of_med = _summary([e for k in keys for e in observed_filtered_err[k]])
        return {
            "filled_mae_m": f_mae,
            "filled_median_ae_m": f_med,
            "filled_coverage": ratio(sum(covered[k] for k in keys), sum(masked[k] for k in keys)),
            "filled_coverage_all": ratio(sum(covered_all[k] for k in keys), sum(masked_all[k] for k in keys)),
            "observed_mae_m": o_mae,
            "observed_median_ae_m": o_med,
            "observed_filtered_mae_m": of_mae,
            "observed_filtered_median_ae_m": of_med,
            "filled_to_observed_mae": ratio(f_mae or 0.0, o_mae or 0.0) if f_mae is not None else None,
            "masked_workspace_pixels": sum(masked[k] for k in keys),
        }

    names = list(masked)
    return {"overall": block(names), **{n: block([n]) for n in names}, "times_ms": stage_times_ms(timings)}
