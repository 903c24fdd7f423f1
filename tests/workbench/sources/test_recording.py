"""Recording round trips: every array of a Frame comes back with its dtype and shape; damage is reported by file,
frame and member (every member checked against its CRC-32 in the index), gaps by name, and the frame skipped."""

from __future__ import annotations

import json
import logging
import re
import zipfile
import zlib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from pipeline.frames import CameraFrame, CameraTruth, Frame, FrameTruth, RockTruth
from pipeline.geometry import intrinsics_from_fov, make_T, rot_x
from workbench.sources.recording import RecordingError, RecordingSource, RecordingWriter, write_frame

H, W = 60, 96


def make_frame(index: int, truth: bool = True, names: tuple[str, ...] = ("left", "right")) -> Frame:
    rng = np.random.default_rng(index)
    cams, truths = [], []
    for c, name in enumerate(names):
        depth = rng.uniform(1.0, 3.0, (H, W)).astype(np.float32)
        depth[rng.random((H, W)) < 0.1] = np.nan
        T = make_T(rot_x(np.pi + 0.1 * c), np.array([0.3 * c, -0.2, 2.5]))
        rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        cams.append(CameraFrame(name, rgb, depth, intrinsics_from_fov(W, H, 1.6), T, 0.1 * index + 0.001 * c))
        truths.append(
            CameraTruth(
                robot_mask=rng.random((H, W)) < 0.2,
                rock_ids=rng.integers(0, 4, (H, W), dtype=np.int32),
                depth_ideal_m=depth + np.float32(0.01),
                depth_robot_free_m=depth + np.float32(0.02),
                T_aux_cam=T,
            )
        )
    rock = RockTruth(
        rock_id=3,
        vertices_rock=rng.random((8, 3)),
        triangles=rng.integers(0, 8, (12, 3), dtype=np.int32),
        T_base_rock=make_T(np.eye(3), np.array([1.0, 0.5, 0.2])),
    )
    frame_truth = FrameTruth(
        cameras=tuple(truths),
        q_true=rng.random(4),
        dq_true=rng.random(4) * 0.01,
        T_base_aux=make_T(np.eye(3), np.array([0.0, 0.0, 2.0])),
        T_base_grizzly=make_T(np.eye(3), np.array([2.0, 0.0, 0.0])),
        rocks=(rock,),
    )
    return Frame(index, 0.1 * index, tuple(cams), rng.random(4), frame_truth if truth else None)


def assert_same(a: object, b: object, where: str = "frame") -> None:
    """Deep equality of frames: arrays equal (NaN where NaN), same dtype and shape."""
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray), where
        assert a.dtype == b.dtype and a.shape == b.shape, where
        np.testing.assert_array_equal(a, b, err_msg=where)
    elif isinstance(a, tuple):
        assert isinstance(b, tuple) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    elif hasattr(a, "__dataclass_fields__"):
        assert type(a) is type(b), where
        for name in a.__dataclass_fields__:
            assert_same(getattr(a, name), getattr(b, name), f"{where}.{name}")
    else:
        assert type(a) is type(b) and a == b, f"{where}: {a!r} != {b!r}"


def write_recording(path: Path, frames: list[Frame]) -> None:
    writer = RecordingWriter(path, {"name": "unit test", "seed": 1})
    for frame in frames:
        writer.write(frame)


def test_round_trip_is_exact(tmp_path: Path) -> None:
    frames = [make_frame(i, truth=i != 1) for i in range(3)]
    write_recording(tmp_path / "rec", frames)
    source = RecordingSource(tmp_path / "rec")
    assert len(source) == 3
    assert "unit test" in source.name
    assert source.camera_names == ["left", "right"]
    back = list(source)
    assert [f.index for f in back] == [0, 1, 2]
    assert back[1].truth is None
    for i, (a, b) in enumerate(zip(frames, back, strict=True)):
        assert_same(a, b, f"frame {i}")


def test_without_truth_depth_maps_everything_else_is_read(tmp_path: Path) -> None:
    frames = [make_frame(i) for i in range(2)]
    write_recording(tmp_path / "rec", frames)
    back = list(RecordingSource(tmp_path / "rec", truth_depth_maps=False))
    no_map = np.zeros((0, 0), np.float32)
    for i, (a, b) in enumerate(zip(frames, back, strict=True)):
        cameras = tuple(replace(c, depth_ideal_m=no_map, depth_robot_free_m=no_map) for c in a.truth.cameras)
        assert_same(replace(a, truth=replace(a.truth, cameras=cameras)), b, f"frame {i}")


def test_sensor_arrays_are_stored_uncompressed_and_truth_deflated(tmp_path: Path) -> None:
    """Replays read the sensor arrays without inflating them; the truth, read by evaluations, stays small."""
    path, _ = write_frame(tmp_path, make_frame(0))
    with zipfile.ZipFile(path) as archive:
        kinds = {info.filename: info.compress_type for info in archive.infolist()}
    assert kinds["cam0.depth_m.npy"] == kinds["cam1.rgb.npy"] == zipfile.ZIP_STORED
    assert kinds["truth.cam0.depth_ideal_m.npy"] == kinds["truth.q_true.npy"] == zipfile.ZIP_DEFLATED


def test_frames_come_in_index_order_not_name_order(tmp_path: Path) -> None:
    write_recording(tmp_path / "rec", [make_frame(i) for i in (1_000_000, 2, 30)])
    assert [f.index for f in RecordingSource(tmp_path / "rec")] == [2, 30, 1_000_000]


def test_writes_leave_no_temporary_files(tmp_path: Path) -> None:
    write_recording(tmp_path / "rec", [make_frame(i) for i in range(2)])
    write_frame(tmp_path / "rec", make_frame(2))
    names = sorted(p.name for p in (tmp_path / "rec").iterdir())
    assert names == ["frame_000000.npz", "frame_000001.npz", "frame_000002.npz", "index.jsonl", "meta.json"]
    meta = json.loads((tmp_path / "rec" / "meta.json").read_text())
    assert meta["version"] == 1 and meta["source"]["seed"] == 1 and meta["index"] == "index.jsonl"


def test_failed_write_removes_its_temporary_file(tmp_path: Path) -> None:
    frame = make_frame(0)
    object.__setattr__(frame, "q", np.array([object()]))  # unsaveable without pickles
    with pytest.raises(ValueError):
        write_frame(tmp_path, frame)
    assert list(tmp_path.iterdir()) == []


def test_refuses_to_overwrite_a_recording(tmp_path: Path) -> None:
    write_recording(tmp_path / "rec", [make_frame(0)])
    with pytest.raises(FileExistsError):
        RecordingWriter(tmp_path / "rec", {})


def test_camera_names_must_not_change(tmp_path: Path) -> None:
    writer = RecordingWriter(tmp_path / "rec", {})
    writer.write(make_frame(0))
    with pytest.raises(ValueError, match="cameras"):
        writer.write(make_frame(1, names=("left", "middle")))


def test_missing_meta_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match=r"meta\.json: missing"):
        RecordingSource(tmp_path)


def test_wrong_version_names_the_file(tmp_path: Path) -> None:
    write_recording(tmp_path / "rec", [make_frame(0)])
    meta_path = tmp_path / "rec" / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps(meta | {"version": 99}))
    with pytest.raises(RecordingError, match=r"meta\.json: format version 99"):
        RecordingSource(tmp_path / "rec")


def read_all(path: Path, **kw) -> tuple[list[int], RecordingSource]:
    """The indices of the frames a pass over the recording gives, and the source (its notes and damage)."""
    source = RecordingSource(path, **kw)
    return [f.index for f in source], source


@pytest.mark.parametrize("damage", ["truncate", "garbage"])
def test_corrupt_frame_is_skipped_and_named(tmp_path: Path, damage: str, caplog) -> None:
    write_recording(tmp_path / "rec", [make_frame(i) for i in range(3)])
    bad = tmp_path / "rec" / "frame_000001.npz"
    data = bad.read_bytes()
    bad.write_bytes(data[: len(data) // 2] if damage == "truncate" else b"not a zip file at all")
    with caplog.at_level(logging.ERROR, "workbench"):
        indices, source = read_all(tmp_path / "rec")
    assert indices == [0, 2]
    assert len(source.damaged) == 1 and "frame_000001.npz: corrupt or truncated" in source.damaged[0]
    assert "frame_000001.npz: corrupt or truncated" in caplog.text
    assert source.summary_lines()[0] == "replay: 1 damaged frame skipped"


def test_a_missing_member_names_the_file_frame_and_member(tmp_path: Path) -> None:
    write_recording(tmp_path / "rec", [make_frame(0)])
    path = tmp_path / "rec" / "frame_000000.npz"
    with np.load(path) as npz:
        arrays = {k: npz[k] for k in npz.files if k != "cam1.K"}
    np.savez_compressed(path, **arrays)
    indices, source = read_all(tmp_path / "rec")
    assert indices == [] and len(source.damaged) == 1
    assert "frame_000000.npz: frame 0, member cam1.K: missing from the file" in source.damaged[0]


def test_members_unchanged_from_the_previous_frame_are_reused_as_copies(tmp_path: Path) -> None:
    from dataclasses import replace

    first = make_frame(0)
    same_rock = replace(make_frame(1), truth=replace(make_frame(1).truth, rocks=first.truth.rocks))
    moved = replace(first.truth.rocks[0], vertices_rock=first.truth.rocks[0].vertices_rock + 1.0)
    other_rock = replace(make_frame(2), truth=replace(make_frame(2).truth, rocks=(moved,)))
    writer = RecordingWriter(tmp_path / "rec", {"name": "test"})
    for frame in (first, same_rock, other_rock):
        writer.write(frame)
    frames = iter(RecordingSource(tmp_path / "rec"))
    back = next(frames)
    assert_same(first, back)
    back.truth.rocks[0].vertices_rock[:] = 0.0  # a consumer writing into its frame must not change the next one
    for original in (same_rock, other_rock):
        assert_same(original, next(frames))


def test_large_stored_members_are_read_in_place_exactly(tmp_path: Path, monkeypatch) -> None:
    """With the size limit at 0 every uncompressed member takes the direct read (the test frames are small)."""
    from workbench.sources import recording

    monkeypatch.setattr(recording, "_REUSE_MAX_BYTES", 0)
    calls = []
    direct = recording.read_stored_member
    monkeypatch.setattr(recording, "read_stored_member", lambda f, info: calls.append(info.filename) or direct(f, info))
    frames = [make_frame(i) for i in range(2)]
    write_recording(tmp_path / "rec", frames)
    for i, (a, b) in enumerate(zip(frames, RecordingSource(tmp_path / "rec"), strict=True)):
        assert_same(a, b, f"frame {i}")
    assert "cam0.rgb.npy" in calls and "cam1.depth_m.npy" in calls
    assert not any(name.startswith("truth.") for name in calls)  # deflated: read through zipfile, CRC checked


@pytest.mark.parametrize("damage", ["local header", "array header"])
def test_a_damaged_member_read_in_place_names_the_file(tmp_path: Path, monkeypatch, damage: str) -> None:
    from workbench.sources import recording

    monkeypatch.setattr(recording, "_REUSE_MAX_BYTES", 0)
    write_recording(tmp_path / "rec", [make_frame(0)])
    path = tmp_path / "rec" / "frame_000000.npz"
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo("cam0.rgb.npy")
    data = bytearray(path.read_bytes())
    if damage == "local header":
        data[info.header_offset : info.header_offset + 4] = b"XXXX"
    else:  # the .npy header claims another shape: its bytes no longer match the member's size
        start = data.index(b"'shape': (", info.header_offset)
        data[start + 10] = ord("9") if data[start + 10] != ord("9") else ord("8")
    path.write_bytes(bytes(data))
    indices, source = read_all(tmp_path / "rec")
    assert indices == []
    assert "frame_000000.npz: frame 0, member cam0.rgb: damaged" in source.damaged[0]


def member_data_span(path: Path, member: str) -> tuple[int, int]:
    """Where a stored member's bytes (its .npy header and data) lie in a frame file: (offset, size)."""
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo(f"{member}.npy")
    data = path.read_bytes()
    name_len, extra_len = np.frombuffer(data[info.header_offset + 26 : info.header_offset + 30], "<u2")
    return info.header_offset + 30 + int(name_len) + int(extra_len), info.file_size


def test_the_index_lists_every_frame_with_the_crc32_of_each_member(tmp_path: Path) -> None:
    write_recording(tmp_path / "rec", [make_frame(i) for i in (0, 1, 5)])
    lines = [json.loads(line) for line in (tmp_path / "rec" / "index.jsonl").read_text().splitlines()]
    assert [line["index"] for line in lines] == [0, 1, 5]
    with zipfile.ZipFile(tmp_path / "rec" / "frame_000005.npz") as archive:
        crcs = {info.filename.removesuffix(".npy"): zlib.crc32(archive.read(info)) for info in archive.infolist()}
    assert {key: int(crc, 16) for key, crc in lines[2]["crc32"].items()} == crcs


@pytest.mark.parametrize("read", ["in place", "through zipfile"])
def test_stray_bytes_in_a_member_are_an_error_naming_the_frame_and_member(tmp_path, monkeypatch, read) -> None:
    """What a user found: random bytes written over part of a stored depth map were read without a word."""
    from workbench.sources import recording

    if read == "in place":  # as the full-size images and depth maps are read (the test frames are small)
        monkeypatch.setattr(recording, "_REUSE_MAX_BYTES", 0)
    write_recording(tmp_path / "rec", [make_frame(i) for i in range(3)])
    path = tmp_path / "rec" / "frame_000001.npz"
    offset, size = member_data_span(path, "cam0.depth_m")
    data = bytearray(path.read_bytes())
    data[offset + size - 4096 : offset + size] = np.random.default_rng(0).bytes(4096)
    path.write_bytes(bytes(data))
    indices, source = read_all(tmp_path / "rec")
    assert indices == [0, 2]
    (reason,) = source.damaged
    assert reason.startswith(f"{path}: frame 1, member cam0.depth_m: ")
    assert ("checksum mismatch" if read == "in place" else "Bad CRC-32") in reason
    assert f"replay: skipped {reason}" in source.summary_lines()


def test_a_frame_file_replaced_by_another_is_noticed(tmp_path: Path) -> None:
    write_recording(tmp_path / "rec", [make_frame(i) for i in range(2)])
    rec = tmp_path / "rec"
    (rec / "frame_000001.npz").write_bytes((rec / "frame_000000.npz").read_bytes())
    indices, source = read_all(rec)
    assert indices == [0]
    assert re.search(
        r"frame_000001\.npz: frame 1, member \S+: checksum mismatch: CRC-32 \w+ in the file", source.damaged[0]
    )


def test_a_deleted_frame_is_reported_as_a_gap_when_opened(tmp_path: Path, caplog) -> None:
    """What a user found: a deleted frame file was skipped without a word ("4 ok, 0 failed")."""
    write_recording(tmp_path / "rec", [make_frame(i) for i in range(5)])
    (tmp_path / "rec" / "frame_000002.npz").unlink()
    (tmp_path / "rec" / "frame_000004.npz").unlink()
    with caplog.at_level(logging.WARNING, "workbench"):
        source = RecordingSource(tmp_path / "rec")
    expected = "2 frames missing (listed in the index, no file): frame_000002.npz, frame_000004.npz"
    assert expected in caplog.text
    assert [f.index for f in source] == [0, 1, 3]
    assert source.summary_lines() == [f"replay: {expected}"]


def test_an_old_recording_without_an_index_still_reads_and_says_so_once(tmp_path, monkeypatch, caplog) -> None:
    from workbench.sources import recording

    monkeypatch.setattr(recording, "_REUSE_MAX_BYTES", 0)
    frames = [make_frame(i) for i in range(3)]
    write_recording(tmp_path / "rec", frames)
    meta_path = tmp_path / "rec" / "meta.json"
    meta = json.loads(meta_path.read_text())
    del meta["index"]
    meta_path.write_text(json.dumps(meta))
    (tmp_path / "rec" / "index.jsonl").unlink()
    (tmp_path / "rec" / "frame_000001.npz").unlink()  # unnoticed: nothing says it was written
    with caplog.at_level(logging.INFO, "workbench"):
        source = RecordingSource(tmp_path / "rec")
        back = list(source)
    assert caplog.text.count("written before recordings had index.jsonl") == 1
    assert [f.index for f in back] == [0, 2] and not source.damaged
    assert_same(frames[2], back[1])
    # Its members are still checked, against the CRC-32s in their own file.
    path = tmp_path / "rec" / "frame_000002.npz"
    offset, size = member_data_span(path, "cam1.rgb")
    data = bytearray(path.read_bytes())
    data[offset + size - 1] ^= 0xFF
    path.write_bytes(bytes(data))
    indices, source = read_all(tmp_path / "rec")
    assert indices == [0] and "frame 2, member cam1.rgb: checksum mismatch" in source.damaged[0]


def test_an_index_line_cut_short_is_ignored_and_its_frame_still_read(tmp_path: Path) -> None:
    """A crash while a line was appended: the frame's file is whole (it was in place first)."""
    frames = [make_frame(i) for i in range(3)]
    write_recording(tmp_path / "rec", frames)
    index = tmp_path / "rec" / "index.jsonl"
    index.write_text(index.read_text()[:-100])
    indices, source = read_all(tmp_path / "rec")
    assert indices == [0, 1, 2] and not source.damaged
    assert source.notes[0].startswith("index.jsonl line 3 unreadable (JSONDecodeError")
    assert source.notes[1].startswith("1 frame file not in index.jsonl (checked against its own CRC-32s only)")
