"""Fixtures shared by the workbench tests: what a Rerun recording logged, and ROS bags to read (the committed sample,
small synthetic ones)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from pipeline.frames import CameraFrame, Frame
from pipeline.geometry import intrinsics_from_fov, make_T, rot_x, rot_z
from pipeline.rig import CameraSpec
from workbench.record import write_frame_messages, write_tf_static
from workbench.ros import messages as m
from workbench.ros.bagfile import BagWriter
from workbench.ros.topics import rig_topic_map
from workbench.sim.source import default_rig

BAG_FORMATS = ("ros1.bag", "ros2.mcap", "ros2-sqlite3")


def _logged_values(path: Path, timeline: str | None = "frame") -> dict[str, list]:
    """Entity path -> per non-static row its component values ({component: [value]}, row ids left out), in order;
    only the rows on `timeline` when one is given. One element per row, not per chunk: how the SDK's batcher groups
    rows into chunks depends on timing (a loaded machine groups two rows that an idle one sends apart)."""
    values: dict[str, list] = {}
    for chunk in RrdReader(path).store().stream().to_chunks():
        if chunk.is_static or (timeline is not None and timeline not in chunk.timeline_names):
            continue
        batch = chunk.to_record_batch()
        columns = {name: batch.column(name).to_pylist() for name in sorted(batch.schema.names) if ":" in name}
        rows = values.setdefault(chunk.entity_path, [])
        rows += [{name: [column[i]] for name, column in columns.items()} for i in range(batch.num_rows)]
    return values


@pytest.fixture
def logged_values() -> Callable[..., dict[str, list]]:
    """`logged_values(rrd_path, timeline="frame")`: what a recording logged, per entity path."""
    return _logged_values


@pytest.fixture(scope="session")
def sample_bag() -> Path:
    """The committed sample recording: a ROS 2 bag of the simulator's sweep-7 (JPEG colour, millimetre depth)."""
    return Path(__file__).resolve().parents[2] / "recordings" / "sample-sweep-7-seed0.mcap"


class BagEvents:
    """What a bag will hold, as a list of [topic, msgtype, log time, message], editable before it is written."""

    def __init__(self, fmt: str) -> None:
        self.ros1 = fmt.startswith("ros1")
        self.factory = m.MessageFactory(self.ros1)
        self.items: list[list] = []

    def write(self, topic, msgtype, t, msg, latched=False):
        self.items.append([topic, msgtype, t, msg])

    def of(self, topic: str) -> list[list]:
        return [e for e in self.items if e[0] == topic]

    def drop(self, topic: str, index: int | None = None) -> None:
        victims = self.of(topic) if index is None else [self.of(topic)[index]]
        self.items = [e for e in self.items if not any(e is v for v in victims)]

    def edit(self, topic: str, index: int, **changes) -> None:
        event = self.of(topic)[index]
        event[3] = dataclasses.replace(event[3], **changes)

    def restamp(self, topic: str, index: int, stamp: int) -> None:
        event = self.of(topic)[index]
        header = event[3].header
        t = type(header.stamp)(sec=stamp // 10**9, nanosec=stamp % 10**9)
        event[3] = dataclasses.replace(event[3], header=dataclasses.replace(header, stamp=t))


class SyntheticBags:
    """Bags built from small synthetic frames with the recorder's own message writer (`write_frame_messages`), then
    edited message by message (`BagEvents`) to make each kind of damage, and written in any of `BAG_FORMATS`."""

    H, W = 20, 32
    JOINTS = ("swing", "boom", "arm", "hammer")  # the simulated excavator's, which open_bag_source checks by default
    T0 = 1_700_000_000 * 10**9
    PERIOD = 100_000_000  # 10 Hz
    # The lab's cameras and machine, their intrinsics and poses left to the bags (the synthetic frames have their own).
    RIG = dataclasses.replace(default_rig(), cameras=tuple(CameraSpec(c.name) for c in default_rig().cameras))
    TM = rig_topic_map(RIG)
    LEFT, RIGHT = TM.cameras["left"], TM.cameras["right"]

    def make_frame(self, i: int, h: int = H, w: int = W, smooth: bool = False) -> Frame:
        """Random images (or, `smooth`, a reddish gradient that JPEG keeps), asymmetric intrinsics, distinct poses."""
        rng = np.random.default_rng(i)
        cams = []
        for c, name in enumerate(("left", "right")):
            depth = rng.uniform(1.0, 3.0, (h, w)).astype(np.float32)
            depth[rng.random((h, w)) < 0.1] = np.nan
            T = make_T(rot_x(np.pi + 0.1 * c) @ rot_z(0.2), np.array([0.3 * c, -0.2, 2.5]))
            rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
            if smooth:
                ramp = np.linspace(0, 40, w)[None, :, None] + np.linspace(0, 20, h)[:, None, None]
                rgb = (np.array([180.0, 90.0, 30.0]) + ramp).astype(np.uint8)
            K = intrinsics_from_fov(w, h, 1.6) + np.array([[0, 0, 1.5], [0, 0, -0.7], [0, 0, 0]])  # asymmetric
            cams.append(CameraFrame(name, rgb, depth, K, T, i * self.PERIOD / 1e9))
        return Frame(i, i * self.PERIOD / 1e9, tuple(cams), rng.uniform(-1, 1, 4))

    def synthetic(
        self, fmt: str, n: int = 5, colour: str = "raw", depth: str = "32FC1", joints: bool = True, **kw
    ) -> BagEvents:
        """The messages of `n` frames (`make_frame(i, **kw)`), /tf_static first, one joint state per frame."""
        events = BagEvents(fmt)
        for i in range(n):
            frame = self.make_frame(i, **kw)
            if i == 0:
                write_tf_static(events, frame, self.TM, self.T0)
            write_frame_messages(events, frame, self.TM, self.JOINTS, self.T0 + i * self.PERIOD, colour, depth)
        if not joints:
            events.drop(self.TM.joint_states)
        return events

    @staticmethod
    def bag_path(directory: Path, fmt: str) -> tuple[Path, str]:
        name = {"ros1.bag": "x.bag", "ros2.mcap": "x.mcap", "ros2-sqlite3": "x_bag"}[fmt]
        return directory / name, ("sqlite3" if fmt == "ros2-sqlite3" else "mcap")

    def write(self, events: BagEvents, directory: Path, fmt: str) -> Path:
        path, storage = self.bag_path(directory, fmt)
        writer = BagWriter(path, storage)
        for topic, msgtype, t, msg in sorted(events.items, key=lambda e: e[2]):
            writer.write(topic, msgtype, t, msg)
        return writer.close()

    @staticmethod
    def data_file(path: Path) -> Path:
        """The file holding a bag's messages: the bag itself, or the .mcap or .db3 in a bag folder."""
        return path if path.is_file() else next(p for p in path.iterdir() if p.suffix in (".mcap", ".db3"))


@pytest.fixture(scope="session")
def bags() -> SyntheticBags:
    return SyntheticBags()


@pytest.fixture(params=BAG_FORMATS)
def bag_format(request) -> str:
    """Each bag format in turn (ROS 1, ROS 2 MCAP, ROS 2 sqlite3); a test parametrizes `bag_format` for fewer."""
    return request.param
