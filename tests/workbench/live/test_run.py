"""What `workbench run` keeps beside its recording: the history of the parameters changed while it ran."""

from __future__ import annotations

import dataclasses
import json

from pipeline.config import PipelineParams
from workbench.live.run import ParamsHistory


def test_each_applied_change_is_appended_to_the_history_with_its_old_and_new_value(tmp_path):
    start = PipelineParams()
    history = ParamsHistory(tmp_path / "run.params-history.jsonl", start)
    heavier = dataclasses.replace(start, prioritisation=dataclasses.replace(start.prioritisation, lambda_volume=4.5))
    history(heavier)
    history(heavier)  # nothing changed: no line
    history(start)
    lines = [json.loads(line) for line in (tmp_path / "run.params-history.jsonl").read_text().splitlines()]
    assert [line["changes"] for line in lines] == [
        [{"path": "prioritisation.lambda_volume", "old": 3.0, "new": 4.5}],
        [{"path": "prioritisation.lambda_volume", "old": 4.5, "new": 3.0}],
    ]
    assert all(line["time"].endswith("+00:00") for line in lines)


def test_frames_stop_once_asked_and_a_live_source_stays_latest_only():
    import threading

    from workbench.live.run import StoppableFrames

    class Live(list):
        latest_only = True

    requested = threading.Event()
    frames = StoppableFrames(Live([0, 1, 2, 3]), requested)
    assert frames.latest_only and not StoppableFrames([0], requested).latest_only
    out = []
    for f in frames:
        out.append(f)
        if f == 1:
            requested.set()
    assert out == [0, 1]
