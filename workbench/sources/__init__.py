"""Where frames come from: any iterable of `Frame` with a name (the simulator, a saved recording, a ROS bag).

`SourceArgs` is the one source argument of the commands that read frames (run, bench, record, grizzly build and the
eval suites that replay a sequence): a simulator scenario, a recording folder (`--replay`), a bag (`--source
bag:PATH`) or live ROS 2 topics (`--source ros2[:DOMAIN]`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from pipeline.frames import Frame
from pipeline.rig import Rig


class Source(Protocol):
    """An iterator of frames. `name` says where they come from (shown in logs and summaries)."""

    name: str

    def __iter__(self) -> Iterator[Frame]: ...


class SourceError(Exception):
    """A source argument that names no usable source; the CLI prints it without a traceback."""


@dataclass(frozen=True)
class SourceArgs:
    """Where the frames come from: the simulator by default, else a recording folder or a ROS bag."""

    scenario: str = "rocks-7"
    """Simulator scenario: empty | rocks-N (hammer parked) | sweep[-N] | strike-cycle[-N] | calibration, with an
    optional rock family suffix :rounded | :blocky | :slab (e.g. rocks-7:blocky; default rounded)."""
    frames: int = 20
    """Frames to simulate (a recording or a bag plays in full)."""
    seed: int = 0
    """Simulator seed (same seed, same frames)."""
    rock_family: str | None = None
    """Simulated rocks' shape family (rounded | blocky | slab); overrides the scenario's."""
    rock_meshes: Path | None = None
    """A folder of STL/OBJ/PLY rock meshes the simulator drops instead of procedural rocks (each drawn per seed,
    scaled to the drawn rock size, larger where the grate's openings need it)."""
    replay: Path | None = None
    """A recording folder written by `workbench record`, played instead of the simulator."""
    source: str | None = None
    """bag:PATH plays a ROS 1 (.bag) or ROS 2 (folder, .mcap, .db3) bag instead of the simulator; ros2[:DOMAIN]
    reads the rig's topics live over DDS (domain default: ROS_DOMAIN_ID, else 0), no ROS installation needed."""
    topics: Path | None = None
    """With a bag or ROS 2, the topic map file (YAML or TOML; workbench/ros/topics.py); default: the rig's topics
    (the ZED ROS 2 wrapper's names where it gives none)."""
    ros_localhost: bool = False
    """With ROS 2 (--source ros2, run --out ros2): find other nodes on this machine only, by unicast over
    127.0.0.1 (as ROS_LOCALHOST_ONLY=1 does); no multicast-capable interface needed."""
    ros_stale_s: float = 1.0
    """With --source ros2: an input topic silent this long [s] is reported stopped."""
    ros_stop_after_s: float = 0.0
    """With --source ros2: end the run once no frame has completed for this long [s]; 0 runs until Ctrl-C."""
    cycles: int = 1
    """Play the recording, bag or scenario this many times in a row, as one run (a soak): each pass starts
    `CYCLE_PAUSE_S` after the last one ended, its frames numbered on."""

    @property
    def bag(self) -> Path | None:
        """The bag of `--source bag:PATH`; None for the simulator (`--source sim` or none) and for ROS 2."""
        if self.source in (None, "sim") or self.ros2:
            return None
        if not self.source.startswith("bag:") or self.source == "bag:":
            raise SourceError(
                f"--source {self.source!r}: expected bag:PATH (a ROS 1 or ROS 2 bag), ros2[:DOMAIN] or sim"
            )
        return Path(self.source.removeprefix("bag:"))

    @property
    def ros2(self) -> bool:
        """Whether the frames come from live ROS 2 topics (`--source ros2[:DOMAIN]`)."""
        return self.source is not None and (self.source == "ros2" or self.source.startswith("ros2:"))

    @property
    def ros2_domain(self) -> int | None:
        """The DDS domain of `--source ros2:DOMAIN`; None for `ros2` (ROS_DOMAIN_ID's)."""
        return ros2_domain(self.source or "")

    @property
    def label(self) -> str:
        """A short name for the run's outputs: the bag's or recording's name, ros2-<domain>, else
        scenario[:rocks]-seed<seed>."""
        if self.ros2:
            from workbench.ros.dds import domain_id

            return f"ros2-{domain_id(self.ros2_domain)}"
        if self.bag is not None:
            return self.bag.stem
        if self.replay is not None:
            return f"{self.replay.name}-seed{self.seed}"
        rocks = self.rock_meshes.name if self.rock_meshes else self.rock_family
        return f"{self.scenario}{f':{rocks}' if rocks else ''}-seed{self.seed}"

    def open(
        self,
        rig: Rig,
        cameras: Path | None = None,
        frames: int | None = None,
        truth_depth_maps: bool = False,
    ) -> Source:
        """The source: the bag of the rig (its topics mapped, extrinsics from `cameras`, else the bag's /tf_static,
        else the rig's), else the recording (its truth's depth maps only with `truth_depth_maps`), else the simulator
        on the rig (`frames` in place of the argument's, e.g. with warm-up frames added)."""
        if self.ros2:
            from workbench.sources.ros2 import open_ros2_source

            return open_ros2_source(self, rig, cameras)
        if self.bag is not None:
            from workbench.sources.bag import open_bag_source

            return open_bag_source(self.bag, rig, self.topics, cameras)
        if self.cycles < 1:
            raise SourceError(f"--cycles {self.cycles}: expected 1 or more")
        if self.cycles > 1:
            return Cycled(dataclasses.replace(self, cycles=1).open(rig, cameras, frames, truth_depth_maps), self.cycles)
        if self.replay is not None:
            from workbench.sources.recording import RecordingSource

            return RecordingSource(self.replay, truth_depth_maps=truth_depth_maps)
        from workbench.sim.source import SimSource

        n_frames = self.frames if frames is None else frames
        return SimSource(self.scenario, n_frames, self.seed, rig, self.rock_family, self.rock_meshes)


CYCLE_PAUSE_S = 60.0  # between two passes of a cycled source: long enough for any joint to get back to its start


class Cycled:
    """A finite source played `cycles` times as one sequence: each pass's frame indices continue the last pass's and
    its stamps start `CYCLE_PAUSE_S` after the last pass ended, so time goes on as the entry guards expect (a
    machine parked between passes). Anything else (its name, cameras, summary) is the source's."""

    def __init__(self, source: Source, cycles: int) -> None:
        self.source, self.cycles = source, cycles

    def __getattr__(self, name: str):
        return getattr(self.source, name)

    def __len__(self) -> int:
        return len(self.source) * self.cycles

    def __iter__(self) -> Iterator[Frame]:
        index_offset, stamp_offset = 0, 0.0
        for _ in range(self.cycles):
            first_index = last_index = None
            first_stamp = last_stamp = 0.0
            for frame in self.source:
                if first_index is None:
                    first_index, first_stamp = frame.index, frame.stamp
                last_index, last_stamp = frame.index, frame.stamp
                dt = stamp_offset - first_stamp
                cameras = tuple(dataclasses.replace(c, stamp=c.stamp + dt) for c in frame.cameras)
                yield dataclasses.replace(
                    frame, index=frame.index - first_index + index_offset, stamp=frame.stamp + dt, cameras=cameras
                )
            if first_index is None:
                return
            index_offset += last_index - first_index + 1
            stamp_offset += last_stamp - first_stamp + CYCLE_PAUSE_S


def ros2_domain(spec: str) -> int | None:
    """The domain of a `ros2[:DOMAIN]` argument (None for plain `ros2`); SourceError if DOMAIN is not a number."""
    _, _, domain = spec.partition(":")
    if not domain:
        return None
    if not domain.isdigit() or int(domain) > 232:
        raise SourceError(f"{spec!r}: the DDS domain must be a number from 0 to 232")
    return int(domain)
