"""Stand-in pipelines for `Stage4Process`, built in its process by the factories here (module-level, so picklable)."""

from __future__ import annotations

import dataclasses
import os

import numpy as np


class RecordingStage4:
    """Stage 4 that says what it was sent and which visited poses it was told of, and fails on frame `fail_on`."""

    def __init__(self, fail_on: int | None = None) -> None:
        self.fail_on = fail_on
        self.visited: list[list[float]] = []

    def pose_visited(self, position_base: np.ndarray) -> None:
        self.visited.append(np.asarray(position_base).tolist())

    def step_poses(self, rocks, params):
        result = rocks.result
        if result.frame_index == self.fail_on:
            raise ValueError(f"frame {result.frame_index} is bad")
        sent = {
            "pid": os.getpid(),
            "cameras": len(result.cameras),
            "cloud_aux": len(result.cloud_aux),
            "cloud_rocks_aux": len(result.cloud_rocks_aux),
            "segmentation_details": len(result.segmentation_details),
        }
        return dataclasses.replace(
            result,
            pose_counts=sent,
            generated_poses={
                "visited": list(self.visited),
                "sources": {name: (s.details, len(s.rocks)) for name, s in rocks.sources.items()},
            },
            timings_s={**result.timings_s, "pose_generation": 0.001},
        )


def recording_stage4(fail_on: int | None = None) -> RecordingStage4:
    return RecordingStage4(fail_on)


def broken_stage4() -> RecordingStage4:
    raise RuntimeError("no machine description here")
