"""The live path end to end on loopback only: `workbench play` publishes the sample bag, `workbench run --source ros2
--out ros2` reads it and publishes its outputs, and a subscriber here checks them against a bag run of the same
data. Player and run are processes of their own, as on a machine; discovery is unicast over 127.0.0.1."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from workbench.ros import messages as m
from workbench.ros.dds import QosProfile, participant
from workbench.sinks.bag import CLOUD_TOPIC, POSES_TOPIC, read_output_bag
from workbench.sinks.ros2 import SCORE_FIELDS, SCORES_TOPIC, STATUS_QOS, STATUS_TOPIC
from workbench.sources import SourceArgs

REPO = Path(__file__).resolve().parents[2]


def _workbench(*args: str, log: Path) -> subprocess.Popen:
    env = os.environ | {"PYTHONUNBUFFERED": "1"}
    with open(log, "w") as out:
        command = [sys.executable, "-c", "from workbench.cli import main; main()", *args]
        return subprocess.Popen(command, cwd=REPO, stdout=out, stderr=out, env=env)


@pytest.mark.slow
def test_play_run_and_a_subscriber_on_loopback_give_the_bag_runs_outputs(tmp_path, sample_bag):
    from workbench.cli import run

    reference = tmp_path / "reference.mcap"
    assert run(SourceArgs(source=f"bag:{sample_bag}"), rrd=tmp_path / "reference.rrd", out_bag=reference) == 0
    ref_poses, ref_clouds = read_output_bag(reference)

    domain = 200 + os.getpid() % 30
    network = participant(domain, localhost=True)
    outputs = QosProfile(reliable=True, depth=10)
    readers = {
        POSES_TOPIC: network.reader(POSES_TOPIC, m.POSE_ARRAY, outputs),
        SCORES_TOPIC: network.reader(SCORES_TOPIC, m.POINT_CLOUD2, outputs),
        CLOUD_TOPIC: network.reader(CLOUD_TOPIC, m.POINT_CLOUD2, outputs),
        STATUS_TOPIC: network.reader(STATUS_TOPIC, m.DIAGNOSTIC_ARRAY, STATUS_QOS),
    }
    received: dict[str, list] = {topic: [] for topic in readers}
    live = [f"--source=ros2:{domain}", "--ros-localhost", "--ros-stale-s=1", "--ros-stop-after-s=8", "--out=ros2"]
    runner = _workbench("run", *live, f"--rrd={tmp_path / 'live.rrd'}", log=tmp_path / "run.log")
    # Frames 5 s apart, so that the run's first frame (which compiles its kernels) drops none; the player waits for
    # the run's subscriptions before its first message.
    player = _workbench(
        "play", str(sample_bag), f"--domain={domain}", "--localhost", "--rate=0.02", "--wait-s=60",
        log=tmp_path / "play.log",
    )  # fmt: skip
    deadline = time.monotonic() + 150
    while runner.poll() is None and time.monotonic() < deadline:
        for topic, reader in readers.items():
            received[topic] += [reader.decode(d) for d in reader.take()]
        time.sleep(0.05)
    for topic, reader in readers.items():
        received[topic] += [reader.decode(d) for d in reader.take()]
    player.wait(timeout=30)
    run_log = (tmp_path / "run.log").read_text()
    assert runner.returncode == 0 and player.returncode == 0, run_log + (tmp_path / "play.log").read_text()

    assert "3 frames to the pipeline, 0 dropped" in run_log
    assert "latency from a frame's last input message to its outputs' publication" in run_log
    poses, clouds = received[POSES_TOPIC], received[CLOUD_TOPIC]
    assert [m.stamp_ns(p) for p in poses] == [p.stamp_ns for p in ref_poses]
    assert [m.stamp_ns(c) for c in clouds] == [c.stamp_ns for c in ref_clouds]
    for msg, ref in zip(poses, ref_poses, strict=True):
        positions, rotations = m.decode_pose_array(msg)
        assert m.frame_id(msg) == "base" and len(positions) > 0
        np.testing.assert_allclose(positions, ref.positions, atol=1e-6)
        np.testing.assert_allclose(rotations, ref.rotations, atol=1e-6)
    for msg, ref in zip(clouds, ref_clouds, strict=True):
        np.testing.assert_allclose(m.decode_point_cloud(msg), ref.cloud, atol=1e-5)
    for msg, ref in zip(received[SCORES_TOPIC], ref_poses, strict=True):
        table = m.decode_point_table(msg)
        assert tuple(table) == SCORE_FIELDS
        np.testing.assert_allclose(np.stack([table[c] for c in "xyz"], axis=1), ref.positions, atol=1e-6)
        np.testing.assert_array_equal(table["rank"], np.arange(len(ref.positions)))
        assert np.all(np.diff(table["score"]) <= 1e-12)  # best first
    # Once the player has finished, the inputs fall silent: the status says so before the run ends.
    last = received[STATUS_TOPIC][-1].status
    assert last[0].name == "workbench: pipeline" and last[0].level == 1 and "inputs stopped" in last[0].message
    assert {s.level for s in last[1:]} == {3}  # every input STALE
