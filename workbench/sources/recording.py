"""Save a rendered sequence of frames and replay it, so that timing the pipeline never includes rendering.

A recording is a folder:
    meta.json            {"format": "hammer-workbench-recording", "version": 1, "source": {...}, "camera_names": [...],
                         "index": "index.jsonl"}
    index.jsonl          one line per frame written, in order: {"index": 3, "crc32": {"cam0.rgb": "89abcdef", ...}},
                         the CRC-32 of each of the frame's members
    frame_000000.npz     everything in one `Frame`, truth included (npz, no pickles): the sensor arrays stored
    frame_000001.npz ... uncompressed, the truth deflated (float depth maps hardly compress and inflate slowly, so
                         a fully compressed frame reads several times slower)

Checksums are CRC-32, the zip format's own: the writer has them from `zipfile` for nothing, the members read through
`zipfile` are checked against them as they are read, and only the large members read in place (below) cost a pass
of zlib's crc32, quicker than SHA-256. CRC-32 catches the damage a recording meets (a failing disk or copy, a block
of stray bytes: every burst up to 32 bits, anything else but once in 4 billion); it does not resist forgery (only a
keyed hash would), which a recording need not. The index lives outside the frame files so that a frame file deleted
or replaced is noticed. It is appended to, a line after its frame's file is in place and flushed to disk, rather
than rewritten whole for every frame, which would cost more with each frame: every line names a complete frame, and
a line a crash cut short is reported and ignored (its frame then reads as one the index does not list).

A replay checks each member it reads against the index and reports what it cannot use rather than stopping (logged
as it happens, and in `RecordingSource.summary_lines`): a damaged frame (a member whose bytes or size do not match, a
truncated or garbled file) is an error naming the file, the frame and the member to blame where there is one, and
the frame is skipped; a frame the index lists whose file is gone is a gap, reported by name when the recording is
opened. A recording written before the index existed (no "index" in meta.json) still reads: its members are checked
against the CRC-32s in their own files, and a frame missing from it goes unnoticed (said once, when opened). A small
member reused from the previous frame (below) is not read again, so damage to it is not seen: the frame gets the
copy that was checked.

A replay reads the large uncompressed members (the images and depth maps, ~8 MB a frame) straight from the file
into their arrays, one copy, where `zipfile` copies them into a bytes object, checks the CRC and numpy copies them
out again: a saving that counts on a machine whose live loop is bound by its CPU (timings:
docs/experiments/performance.md).

Every frame file is written to a temporary name in the same folder and moved into place with `os.replace`, so a
reader (or a crash) never sees a half-written file under its final name.
"""

from __future__ import annotations

import io
import json
import logging
import os
import re
import struct
import zipfile
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.frames import CameraFrame, CameraTruth, Frame, FrameTruth, RockTruth
from workbench.files import open_atomic, write_bytes_atomic

FORMAT = "hammer-workbench-recording"
VERSION = 1
META_FILE = "meta.json"
INDEX_FILE = "index.jsonl"
FRAME_FILE = re.compile(r"frame_(\d+)\.npz")
MAX_LISTED = 10  # a summary names this many frames of each kind at most

log = logging.getLogger("workbench.sources.recording")


class RecordingError(Exception):
    """A recording that cannot be read; the message names the file and the reason."""


def _frame_arrays(frame: Frame) -> dict[str, np.ndarray]:
    """Frame -> flat dict of arrays keyed `cam<i>.<f>`, `truth.<f>`, `truth.cam<i>.<f>`, `truth.rock<j>.<f>`."""
    arrays: dict[str, np.ndarray] = {
        "index": np.int64(frame.index),
        "stamp": np.float64(frame.stamp),
        "q": frame.q,
        "n_cameras": np.int64(len(frame.cameras)),
        "has_truth": np.bool_(frame.truth is not None),
    }
    for i, cam in enumerate(frame.cameras):
        arrays |= {
            f"cam{i}.name": np.str_(cam.name),
            f"cam{i}.rgb": cam.rgb,
            f"cam{i}.depth_m": cam.depth_m,
            f"cam{i}.K": cam.K,
            f"cam{i}.T_aux_cam": cam.T_aux_cam,
            f"cam{i}.stamp": np.float64(cam.stamp),
        }
    truth = frame.truth
    if truth is not None:
        arrays |= {
            "truth.n_cameras": np.int64(len(truth.cameras)),
            "truth.q_true": truth.q_true,
            "truth.dq_true": truth.dq_true,
            "truth.T_base_aux": truth.T_base_aux,
            "truth.T_base_grizzly": truth.T_base_grizzly,
            "truth.n_rocks": np.int64(len(truth.rocks)),
        }
        for i, ct in enumerate(truth.cameras):
            arrays |= {
                f"truth.cam{i}.robot_mask": ct.robot_mask,
                f"truth.cam{i}.rock_ids": ct.rock_ids,
                f"truth.cam{i}.depth_ideal_m": ct.depth_ideal_m,
                f"truth.cam{i}.depth_robot_free_m": ct.depth_robot_free_m,
                f"truth.cam{i}.T_aux_cam": ct.T_aux_cam,
            }
        for j, rock in enumerate(truth.rocks):
            arrays |= {
                f"truth.rock{j}.rock_id": np.int64(rock.rock_id),
                f"truth.rock{j}.vertices_rock": rock.vertices_rock,
                f"truth.rock{j}.triangles": rock.triangles,
                f"truth.rock{j}.T_base_rock": rock.T_base_rock,
            }
    return arrays


def _frame_from_arrays(a: Any) -> Frame:
    """Inverse of `_frame_arrays` (`a` maps keys to arrays; what it raises for a missing key passes through)."""
    cameras = tuple(
        CameraFrame(
            name=str(a[f"cam{i}.name"]),
            rgb=a[f"cam{i}.rgb"],
            depth_m=a[f"cam{i}.depth_m"],
            K=a[f"cam{i}.K"],
            T_aux_cam=a[f"cam{i}.T_aux_cam"],
            stamp=float(a[f"cam{i}.stamp"]),
        )
        for i in range(int(a["n_cameras"]))
    )
    truth = None
    if bool(a["has_truth"]):
        camera_truths = tuple(
            CameraTruth(
                robot_mask=a[f"truth.cam{i}.robot_mask"],
                rock_ids=a[f"truth.cam{i}.rock_ids"],
                depth_ideal_m=a[f"truth.cam{i}.depth_ideal_m"],
                depth_robot_free_m=a[f"truth.cam{i}.depth_robot_free_m"],
                T_aux_cam=a[f"truth.cam{i}.T_aux_cam"],
            )
            for i in range(int(a["truth.n_cameras"]))
        )
        rocks = tuple(
            RockTruth(
                rock_id=int(a[f"truth.rock{j}.rock_id"]),
                vertices_rock=a[f"truth.rock{j}.vertices_rock"],
                triangles=a[f"truth.rock{j}.triangles"],
                T_base_rock=a[f"truth.rock{j}.T_base_rock"],
            )
            for j in range(int(a["truth.n_rocks"]))
        )
        truth = FrameTruth(
            cameras=camera_truths,
            q_true=a["truth.q_true"],
            dq_true=a["truth.dq_true"],
            T_base_aux=a["truth.T_base_aux"],
            T_base_grizzly=a["truth.T_base_grizzly"],
            rocks=rocks,
        )
    return Frame(index=int(a["index"]), stamp=float(a["stamp"]), cameras=cameras, q=a["q"], truth=truth)


def frame_file_name(index: int) -> str:
    return f"frame_{index:06d}.npz"


def write_frame(folder: Path, frame: Frame) -> tuple[Path, dict[str, int]]:
    """Write `frame` atomically to `folder/frame_<index>.npz`; that path and the CRC-32 of each member (by key)."""
    path = Path(folder) / frame_file_name(frame.index)
    with open_atomic(path) as f, zipfile.ZipFile(f, "w") as archive:
        for key, array in _frame_arrays(frame).items():
            # The layout np.savez writes (one .npy per key), so np.load reads it; no pickles: reading a recording
            # must never run code (the reader loads with allow_pickle=False too).
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.asanyarray(array), allow_pickle=False)
            compression = zipfile.ZIP_DEFLATED if key.startswith("truth.") else zipfile.ZIP_STORED
            archive.writestr(f"{key}.npy", buffer.getvalue(), compress_type=compression, compresslevel=1)
        checksums = {info.filename.removesuffix(".npy"): info.CRC for info in archive.infolist()}
    return path, checksums


class RecordingWriter:
    """Writes frames into a new recording folder, each listed in its index with its members' CRC-32s. `meta`
    describes the source (JSON-serialisable)."""

    def __init__(self, path: Path, meta: dict[str, Any]) -> None:
        self.path = Path(path)
        if (self.path / META_FILE).exists():
            raise FileExistsError(f"{self.path / META_FILE}: a recording already exists here")
        self.path.mkdir(parents=True, exist_ok=True)
        self._meta: dict[str, Any] = {
            "format": FORMAT, "version": VERSION, "source": meta, "camera_names": None, "index": INDEX_FILE,
        }  # fmt: skip
        write_bytes_atomic(self.path / INDEX_FILE, b"")
        self._write_meta()

    def _write_meta(self) -> None:
        write_bytes_atomic(self.path / META_FILE, json.dumps(self._meta, indent=2).encode())

    def write(self, frame: Frame) -> Path:
        """Append one frame; every frame must have the camera names of the first."""
        names = [cam.name for cam in frame.cameras]
        if self._meta["camera_names"] is None:
            self._meta["camera_names"] = names
            self._write_meta()
        elif names != self._meta["camera_names"]:
            raise ValueError(f"Frame[{frame.index}]: cameras {names}, the recording has {self._meta['camera_names']}")
        path, checksums = write_frame(self.path, frame)
        line = {"index": frame.index, "crc32": {key: f"{crc:08x}" for key, crc in checksums.items()}}
        # Appended once the frame's file is in place (see the module's docstring), and on disk before the next frame.
        with open(self.path / INDEX_FILE, "a", encoding="utf-8") as index:
            index.write(json.dumps(line, separators=(",", ":")) + "\n")
            index.flush()
            os.fsync(index.fileno())
        return path


# Larger members (images, depth maps) change from frame to frame; stored uncompressed, they are read in place.
_REUSE_MAX_BYTES = 1 << 20
Decoded = dict[str, tuple[tuple[int, int], np.ndarray]]  # member -> ((CRC-32, size), its array)


_TRUTH_DEPTH_MAPS = ("depth_ideal_m", "depth_robot_free_m")
_NO_MAP = np.zeros((0, 0), np.float32)


_LOCAL_HEADER = struct.Struct("<4s22xHH")  # a zip member's local header: signature, ..., name and extra lengths


def read_stored_member(file: Any, info: zipfile.ZipInfo) -> tuple[np.ndarray, int]:
    """The array of an uncompressed .npy member, read from the open zip `file` into it directly, and the CRC-32 of
    the member's bytes (see the module's docstring). Raises zipfile.BadZipFile, ValueError or EOFError for a member
    whose headers or size are damaged."""
    file.seek(info.header_offset)
    signature, name_len, extra_len = _LOCAL_HEADER.unpack(file.read(_LOCAL_HEADER.size))
    if signature != b"PK\x03\x04":
        raise zipfile.BadZipFile(f"member {info.filename}: no local header at offset {info.header_offset}")
    data_offset = info.header_offset + _LOCAL_HEADER.size + name_len + extra_len
    file.seek(data_offset)
    version = np.lib.format.read_magic(file)
    read_header = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
    if version not in read_header:  # 3.0 (UTF-8 field names) is never written for a frame's arrays
        raise ValueError(f"member {info.filename}: .npy format {version[0]}.{version[1]}, expected 1.0 or 2.0")
    shape, fortran_order, dtype = read_header[version](file)
    if dtype.hasobject:
        raise ValueError(f"member {info.filename}: object arrays need pickles, which a recording never holds")
    array = np.empty(shape, dtype, order="F" if fortran_order else "C")
    header_size = file.tell() - data_offset
    if header_size + array.nbytes != info.file_size:
        raise ValueError(f"member {info.filename}: a {shape} {dtype} array in {info.file_size} bytes")
    file.seek(data_offset)
    crc = zlib.crc32(file.read(header_size))
    data = memoryview(array.reshape(-1, order="A")).cast("B")
    got = file.readinto(data)
    if got != array.nbytes:
        raise EOFError(f"member {info.filename}: {got} of its {array.nbytes} bytes")
    return array, zlib.crc32(data, crc)


class MemberError(Exception):
    """One member of a frame file that cannot be used: `member` names it (its key), the message says why."""

    def __init__(self, member: str, reason: str) -> None:
        super().__init__(reason)
        self.member = member


class _FrameMembers:
    """One frame's members, as `_frame_from_arrays` reads them (`members[key]`), each checked against `checksums`
    (its CRC-32 by key, from the index; None: against the file's own) as it is read: MemberError where it does not
    match or cannot be read. A small member is decoded only when it differs from the previous frame's member of
    that name (by the zip's CRC-32 and size): a sequence's rock meshes, intrinsics and extrinsics are the same in
    every frame, and decoding their ~50 small members again was a good part of a frame's read
    (docs/experiments/performance.md). A reused array is a copy of the one kept in `last`, so no two frames share
    memory. Without `truth_depth_maps` the truth's depth maps are not inflated (the larger part of a frame's read)
    and read as (0, 0). Large uncompressed members are read from `file` (the zip's) by `read_stored_member`."""

    def __init__(
        self, npz: Any, file: Any, last: Decoded, checksums: dict[str, int] | None, truth_depth_maps: bool = True
    ) -> None:
        self._npz, self._file, self._last = npz, file, last
        self._checksums, self._truth_depth_maps = checksums, truth_depth_maps

    def __getitem__(self, key: str) -> np.ndarray:
        try:
            info = self._npz.zip.getinfo(f"{key}.npy")
        except KeyError:
            raise MemberError(key, "missing from the file") from None
        if not self._truth_depth_maps and key.startswith("truth.cam") and key.endswith(_TRUTH_DEPTH_MAPS):
            return _NO_MAP.copy()
        expected = info.CRC if self._checksums is None else self._checksums.get(key)
        if expected is None:
            raise MemberError(key, f"not in {INDEX_FILE}'s checksums of this frame")
        if expected != info.CRC:
            raise MemberError(key, f"checksum mismatch: CRC-32 {info.CRC:08x} in the file, {expected:08x} in the index")
        try:
            if info.file_size > _REUSE_MAX_BYTES:
                if info.compress_type != zipfile.ZIP_STORED:
                    return self._npz[key]  # zipfile checks its CRC-32 (`info.CRC`, the index's) as it reads it
                array, crc = read_stored_member(self._file, info)
                if crc != expected:
                    raise MemberError(key, f"checksum mismatch: CRC-32 {crc:08x} read, {expected:08x} written")
                return array
            signature = (info.CRC, info.file_size)
            cached = self._last.get(key)
            if cached is None or cached[0] != signature:
                cached = (signature, self._npz[key])
                self._last[key] = cached
            return cached[1].copy()
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as e:
            raise MemberError(key, f"damaged ({type(e).__name__}: {e})") from e


class RecordingSource:
    """Replays a recording folder as a `Source`: frames in index order, loaded one at a time, a damaged one skipped
    and reported (the module's docstring; `summary_lines`).

    `truth_depth_maps=False` leaves the truth's noise-free depth maps unread (CameraTruth.depth_ideal_m and
    depth_robot_free_m are (0, 0) arrays), for consumers that never read them: the live loop, the bench."""

    def __init__(self, path: Path, truth_depth_maps: bool = True) -> None:
        self.path = Path(path)
        self.truth_depth_maps = truth_depth_maps
        meta_path = self.path / META_FILE
        try:
            meta = json.loads(meta_path.read_text())
        except FileNotFoundError as e:
            raise RecordingError(f"{meta_path}: missing, {self.path} is not a recording") from e
        except (OSError, ValueError) as e:
            raise RecordingError(f"{meta_path}: unreadable ({e})") from e
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise RecordingError(f"{meta_path}: not a {FORMAT} meta file")
        if meta.get("version") != VERSION:
            raise RecordingError(f"{meta_path}: format version {meta.get('version')}, this reader reads {VERSION}")
        self.meta: dict[str, Any] = meta
        self.camera_names: list[str] = meta.get("camera_names") or []
        source = meta.get("source")
        described = source.get("name") if isinstance(source, dict) else None
        self.name = f"recording {self.path}" + (f" of {described}" if described else "")
        self.notes: list[str] = []  # what opening it found: gaps, an old or damaged index
        self.damaged: list[str] = []  # the frames the last pass skipped, each with the reason
        on_disk = {int(m.group(1)): p for p in self.path.iterdir() if (m := FRAME_FILE.fullmatch(p.name))}
        self._checksums = self._read_index(meta.get("index"))
        if self._checksums is not None:
            self._note("frame", "missing (listed in the index, no file)", set(self._checksums) - set(on_disk))
            self._note(
                "frame file",
                f"not in {INDEX_FILE} (checked against its own CRC-32s only)",
                set(on_disk) - set(self._checksums),
            )
        self._files = sorted(on_disk.items())

    def _note(self, noun: str, what: str, indices: set[int]) -> None:
        """A note, logged, of the frames `indices` (by file name), if any."""
        if indices:
            names = ", ".join(frame_file_name(i) for i in sorted(indices)[:MAX_LISTED])
            more = f" and {len(indices) - MAX_LISTED} more" if len(indices) > MAX_LISTED else ""
            self.notes.append(f"{_count(len(indices), noun)} {what}: {names}{more}")
            log.warning("%s: %s", self.path, self.notes[-1])

    def _read_index(self, name: object) -> dict[int, dict[str, int]] | None:
        """Each listed frame's members' CRC-32s (a later line for a frame replaces an earlier one); None without an
        index, with a note saying what that leaves unchecked."""
        if name is None:
            self.notes.append(
                f"written before recordings had {INDEX_FILE}: members are checked against the CRC-32s in their own "
                "files only, and a missing frame goes unnoticed"
            )
            log.info("%s: %s", self.path, self.notes[-1])
            return None
        path = self.path / str(name)
        try:
            lines = path.read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as e:
            self.notes.append(
                f"{path.name} unreadable ({e}): members are checked against their files' own CRC-32s only, and a "
                "missing frame goes unnoticed"
            )
            log.warning("%s: %s", self.path, self.notes[-1])
            return None
        checksums: dict[int, dict[str, int]] = {}
        for number, line in enumerate(lines, 1):
            try:
                entry = json.loads(line)
                index = entry["index"]
                if not isinstance(index, int):
                    raise ValueError(f"index {index!r}")
                checksums[index] = {str(key): int(crc, 16) for key, crc in entry["crc32"].items()}
            except (ValueError, KeyError, TypeError, AttributeError) as e:  # one cut short by a crash, most likely
                self.notes.append(f"{path.name} line {number} unreadable ({type(e).__name__}: {e}), ignored")
                log.warning("%s: %s", self.path, self.notes[-1])
        return checksums

    def __len__(self) -> int:
        return len(self._files)

    def __iter__(self) -> Iterator[Frame]:
        self.damaged = []
        decoded: Decoded = {}
        for index, path in self._files:
            try:
                frame = self._load(index, path, decoded)
            except RecordingError as e:  # a replay keeps going: the frame is reported and skipped
                self.damaged.append(str(e))
                log.error("skipped %s", e)
                continue
            yield frame

    def summary_lines(self) -> list[str]:
        """What opening the recording and the last pass over it found wrong, for a run's summary."""
        lines = [f"replay: {note}" for note in self.notes]
        if self.damaged:
            lines.append(f"replay: {_count(len(self.damaged), 'damaged frame')} skipped")
            lines += [f"replay: skipped {reason}" for reason in self.damaged[:MAX_LISTED]]
        return lines

    def _load(self, index: int, path: Path, decoded: Decoded) -> Frame:
        checksums = None if self._checksums is None else self._checksums.get(index)
        try:
            with open(path, "rb") as file, np.load(file, allow_pickle=False) as npz:
                members = _FrameMembers(npz, file, decoded, checksums, self.truth_depth_maps)
                frame = _frame_from_arrays(members)
        except MemberError as e:
            raise RecordingError(f"{path}: frame {index}, member {e.member}: {e}") from e
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as e:
            raise RecordingError(f"{path}: corrupt or truncated ({type(e).__name__}: {e})") from e
        names = [cam.name for cam in frame.cameras]
        if self.camera_names and names != self.camera_names:
            raise RecordingError(f"{path}: cameras {names}, meta.json says {self.camera_names}")
        if path.name != frame_file_name(frame.index):
            raise RecordingError(f"{path}: holds frame {frame.index}")
        return frame


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"
