"""A source played several times as one run (a soak): indices continue, time goes on across passes."""

from __future__ import annotations

import numpy as np

from pipeline.frames import CameraFrame, Frame
from workbench.live.loop import RunSummary, process_tree_resources
from workbench.sources import CYCLE_PAUSE_S, Cycled


class ThreeFrames:
    camera_names = ("c",)

    def __iter__(self):
        K = np.array([[100.0, 0.0, 15.5], [0.0, 100.0, 11.5], [0.0, 0.0, 1.0]])
        for i in range(3):
            camera = CameraFrame("c", np.zeros((24, 32, 3), np.uint8), np.ones((24, 32), np.float32), K, np.eye(4),
                                 5.0 + 0.1 * i)  # fmt: skip
            yield Frame(10 + i, 5.0 + 0.1 * i, (camera,), np.zeros(4))

    def __len__(self) -> int:
        return 3


def test_each_pass_numbers_on_and_starts_a_pause_after_the_last():
    frames = list(Cycled(ThreeFrames(), 3))
    assert [f.index for f in frames] == list(range(9))
    stamps = np.array([f.stamp for f in frames])
    np.testing.assert_allclose(stamps[:3], [0.0, 0.1, 0.2], atol=1e-12)
    np.testing.assert_allclose(np.diff(stamps), [0.1, 0.1, 0.2 + CYCLE_PAUSE_S - 0.2] * 2 + [0.1, 0.1], atol=1e-9)
    assert all(f.cameras[0].stamp == f.stamp for f in frames)
    assert Cycled(ThreeFrames(), 3).camera_names == ("c",) and len(Cycled(ThreeFrames(), 3)) == 9


def test_the_summary_says_how_memory_and_open_files_went():
    rss, fds = process_tree_resources()
    assert rss > 10 and fds >= 3
    summary = RunSummary(resources=[(1, 400.0, 12), (501, 430.0, 12), (1001, 410.0, 13)])
    assert "memory: 400 MB at frame 1, 410 MB at frame 1001 (peak 430 MB); open files 12 -> 13" in "\n".join(
        summary.lines()
    )
