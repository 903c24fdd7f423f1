"""The `workbench eval ...` commands of stage 4."""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

from pipeline.config import PipelineParams, load_machine, load_params, to_dict


def eval_poses(
    rocks: tuple[int, ...] = (1, 2, 3, 5, 7),
    configs: int = 30,
    frames: int = 200,
    seed_base: int = 1000,
    generator: str = "surface",
    params: Path | None = None,
    json: Path | None = None,
) -> int:
    """Rock-breaking poses per rock count: average pose count and |pitch| per source, and their feasibility.

    Args:
        rocks: rock counts N to evaluate (scenario rocks-N, hammer parked).
        configs: rock layouts per count; config c uses seed seed_base + c (held out from the tuning seeds).
        frames: frames per config (same layout, different sensor noise).
        seed_base: seed of config 0.
        generator: "surface" (the paper's generator) or "centroid" (the Centroid baseline).
        params: pipeline parameters file; default: the paper's values.
        json: write the report here too.
    """
    from workbench.cli import make_pipeline
    from workbench.eval import poses
    from workbench.eval.report import write_report
    from workbench.sim.source import DEFAULT_MACHINE, nominal_calibration

    pipeline_params = load_params(params) if params else PipelineParams()
    if generator not in ("surface", "centroid"):
        print(f"eval poses: --generator must be 'surface' or 'centroid', got {generator!r}", file=sys.stderr)
        return 2
    pipeline_params = dataclasses.replace(
        pipeline_params, pose_generation=dataclasses.replace(pipeline_params.pose_generation, generator=generator)
    )
    desc = load_machine(DEFAULT_MACHINE)
    t0 = time.perf_counter()
    metrics = poses.evaluate(
        rocks,
        configs,
        frames,
        seed_base,
        lambda: make_pipeline(desc, nominal_calibration()),
        pipeline_params,
        log=lambda line: print(line, flush=True),
    )
    wall = time.perf_counter() - t0
    config = {"rocks": list(rocks), "configs": configs, "frames": frames, "seed_base": seed_base}
    write_report(json, "poses", metrics, {**config, "generator": generator, "params": to_dict(pipeline_params)})
    poses.print_table(metrics, generator)
    print(f"wall time: {wall:.1f} s")
    return 0
