"""`workbench grizzly build`: the grate model from snapshots of the empty grate (paper, "Grizzly filter").

The pipeline runs on each snapshot as it would live (self-filter, background fill, fusion); each fused cloud is
taken into the grizzly frame (`snapshot_clouds_grizzly`), and the snapshots become one model
(`pipeline.grizzly_model.build_grizzly_model`), written atomically as an .npz file (`write_grizzly_model`).
"""

from __future__ import annotations

import io
import time
from collections.abc import Iterable
from itertools import islice
from pathlib import Path

import numpy as np

from pipeline.config import PipelineParams, RobotCalibration
from pipeline.frames import Frame
from pipeline.geometry import invert, transform_points
from pipeline.grizzly_model import GrizzlyDescription, GrizzlyModel
from pipeline.rig import Rig
from pipeline.runner import Pipeline
from workbench.files import write_bytes_atomic
from workbench.sources import SourceArgs


def snapshot_clouds_grizzly(
    frames: Iterable[Frame],
    pipeline: Pipeline,
    calibration: RobotCalibration,
    description: GrizzlyDescription,
    params: PipelineParams,
) -> list[np.ndarray]:
    """Each frame's fused cloud (result.cloud_aux) as (N_i, 3) float32 in the grizzly frame, one frame rendered or
    read at a time."""
    T_grizzly_aux = invert(description.T_base_grizzly) @ calibration.T_base_aux
    return [
        transform_points(T_grizzly_aux, pipeline.step(frame, params).cloud_aux).astype(np.float32) for frame in frames
    ]


def write_grizzly_model(path: Path, model: GrizzlyModel) -> int:
    """Write the model as a compressed .npz; a reader never sees a half-written file. Returns the size in bytes."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **model.to_arrays())
    data = buffer.getvalue()
    write_bytes_atomic(path, data)
    return len(data)


def build_from_source(
    source_args: SourceArgs,
    pipeline_params: PipelineParams,
    out: Path,
    rig: Rig,
    calibration: RobotCalibration,
) -> int:
    """`workbench grizzly build` (see its --help): the model of the rig's grate from the first frames of the source,
    written to `out`."""
    from pipeline.grizzly_model import build_grizzly_model
    from workbench.pipelines import make_pipeline

    description = rig.grate.description()
    source = source_args.open(rig)
    pipeline = make_pipeline(rig, calibration)
    t0 = time.perf_counter()
    frames = islice(iter(source), source_args.frames)
    clouds = snapshot_clouds_grizzly(frames, pipeline, calibration, description, pipeline_params)
    model = build_grizzly_model(
        clouds, description.T_grizzly_box, description.box_half_extents, pipeline_params.grizzly
    )
    size = write_grizzly_model(out, model)
    print(f"source: {source.name}, {len(clouds)} snapshots")
    print(
        f"model: {len(model.points_grizzly)} points (voxel {model.voxel_m} m), {len(model.box_centres)} boxes, "
        f"{size / 1e6:.2f} MB"
    )
    print(f"wall time: {time.perf_counter() - t0:.1f} s")
    print(f"wrote {out}")
    return 0
