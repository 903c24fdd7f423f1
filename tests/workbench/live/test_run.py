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


class SlowToClose:
    """Stands in for the live view's sink: its close waits as long as asked, as one flushing to a slow viewer does."""

    def __init__(self, close_s: float) -> None:
        self.close_s = close_s

    def show(self, value: object) -> object:
        return value

    def close(self) -> None:
        import time

        time.sleep(self.close_s)


def test_the_live_view_is_closed_in_order_when_it_can_be_and_killed_when_its_close_hangs(capsys):
    import time

    from workbench.live.run import close_live_view
    from workbench.sinks.newest_only import NewestOnly
    from workbench.sinks.observer_process import ObserverProcess

    for close_s, killed in ((0.0, False), (600.0, True)):
        live = ObserverProcess(SlowToClose, close_s, name="live")
        feed = NewestOnly(lambda frame, result, live=live: live.call("show", frame), "live feed")
        feed(1, None)
        t0 = time.monotonic()
        close_live_view(live, feed, timeout_s=0.5)
        assert time.monotonic() - t0 < 5.0
        assert live._process.exitcode is not None, "the sink's process has ended"
        assert ("not closed in order" in capsys.readouterr().out) == killed


def test_a_live_view_that_cannot_start_still_finishes_the_recording_begun(tmp_path, monkeypatch):
    import pytest

    from pipeline.config import PipelineParams
    from workbench.live import run as run_module
    from workbench.sim.source import default_rig
    from workbench.sources import SourceArgs

    real = run_module.ObserverProcess

    def no_live_view(*args, name: str = "", **kwargs):
        if name == "rerun-live":
            raise RuntimeError("RerunSink: the web viewer exited with code 1")
        return real(*args, name=name, **kwargs)

    monkeypatch.setattr(run_module, "ObserverProcess", no_live_view)
    rrd = tmp_path / "run.rrd"
    with pytest.raises(RuntimeError, match="web viewer exited"):
        run_module.run_live(SourceArgs(scenario="rocks-1", frames=1), PipelineParams(), rrd, default_rig(), serve=True)
    assert rrd.exists() and not list(tmp_path.glob(".*.partial")), sorted(p.name for p in tmp_path.iterdir())
