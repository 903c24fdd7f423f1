"""Frames made from others, for tests that step a scene again."""

from __future__ import annotations

import dataclasses

import numpy as np

from pipeline.frames import Frame


def a_frame_later(frame: Frame, n: int = 1, period_s: float = 0.1) -> Frame:
    """The same scene `n` frames later, as a camera would deliver it: later stamps, and depth that differs from
    every other frame's (here shifted by n x 0.1 mm), since the entry guards leave out a camera whose depth repeats
    its last bit for bit."""
    dt = n * period_s
    shift = np.float32(n * 1e-4)
    cameras = tuple(dataclasses.replace(c, depth_m=c.depth_m + shift, stamp=c.stamp + dt) for c in frame.cameras)
    return dataclasses.replace(frame, index=frame.index + n, stamp=frame.stamp + dt, cameras=cameras)
