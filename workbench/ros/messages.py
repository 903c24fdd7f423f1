"""ROS messages to and from the workbench's arrays: images, depth, camera info, joint states, transforms, outputs.

Works on the message objects `rosbags` deserialises, for ROS 1 and ROS 2 alike (their field names differ only in
`CameraInfo`: `K`/`P` in ROS 1, `k`/`p` in ROS 2, and in the `seq` of the ROS 1 header). Decoders raise
`MessageError` with the reason; the caller adds the topic and the message's index.

Encodings read:
- colour, `sensor_msgs/Image`: rgb8, bgr8, rgba8, bgra8 (the ZED wrapper's), mono8;
  `sensor_msgs/CompressedImage`: JPEG or PNG (told apart by their magic bytes), BGR channel order as
  image_transport's `compressed` plugin writes them ("...; jpeg compressed rgb8" is read as RGB).
- depth, `sensor_msgs/Image`: 32FC1 metres (the ZED's; 0, NaN, inf invalid), 16UC1 or mono16 millimetres (0 invalid);
  `sensor_msgs/CompressedImage`: image_transport's `compressedDepth` PNG (16UC1 millimetres, or 32FC1 as quantised
  inverse depth), or a plain 16-bit PNG in millimetres.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import cache

import cv2
import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore
from scipy.spatial.transform import Rotation

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
JOINT_STATE = "sensor_msgs/msg/JointState"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
POSE_ARRAY = "geometry_msgs/msg/PoseArray"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
IMAGE_TYPES = (IMAGE, COMPRESSED_IMAGE)

JPEG_MAGIC = b"\xff\xd8"
PNG_MAGIC = b"\x89PNG"
COMPRESSED_DEPTH_HEADER = struct.Struct("<iff")  # compressed_depth_image_transport's ConfigHeader: format, A, B
POINT_FIELD_FLOAT32 = 7
POINT_FIELD_FLOAT64 = 8
TF_MESSAGE_ROS1 = "geometry_msgs/TransformStamped[] transforms\n"


class MessageError(ValueError):
    """A message that cannot be decoded; the text says why (the caller names the topic and the message index)."""


@cache
def typestore(ros1: bool) -> Typestore:
    """Message types of ROS 1 Noetic or ROS 2 Humble (tf2_msgs/TFMessage added to Noetic's, which lacks it)."""
    if not ros1:
        return get_typestore(Stores.ROS2_HUMBLE)
    store = get_typestore(Stores.ROS1_NOETIC)
    store.register(get_types_from_msg(TF_MESSAGE_ROS1, TF_MESSAGE))
    return store


# ---------------------------------------------------------------------------------------------------------------
# Decoding


def stamp_ns(msg: object) -> int:
    """The message's header stamp in integer nanoseconds."""
    stamp = msg.header.stamp  # type: ignore[attr-defined]
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def frame_id(msg: object) -> str:
    """The header's frame id without the leading slash ROS 1 allowed."""
    return str(msg.header.frame_id).lstrip("/")  # type: ignore[attr-defined]


def _image_array(msg: object, channels: int, dtype: np.dtype) -> np.ndarray:
    """(H, W[, C]) view of a `sensor_msgs/Image`'s data, honouring `step` (row padding) and `is_bigendian`."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)  # type: ignore[attr-defined]
    data = np.asarray(msg.data, np.uint8)  # type: ignore[attr-defined]
    row = w * channels * dtype.itemsize
    if h == 0 or w == 0:
        raise MessageError(f"empty image ({w}x{h})")
    if step < row or data.size < step * (h - 1) + row:
        raise MessageError(f"image data of {data.size} bytes too short for {w}x{h} at step {step}")
    if data.size < step * h:  # the last row's padding may be left out
        data = np.concatenate([data, np.zeros(step * h - data.size, np.uint8)])
    rows = data[: step * h].reshape(h, step)[:, :row]
    order = ">" if msg.is_bigendian else "<"  # type: ignore[attr-defined]
    array = np.ascontiguousarray(rows).view(dtype.newbyteorder(order) if dtype.itemsize > 1 else dtype)
    shape = (h, w, channels) if channels > 1 else (h, w)
    return array.reshape(shape)


def _imdecode(data: np.ndarray, flags: int, what: str) -> np.ndarray:
    head = bytes(data[:4])
    if not (head.startswith(JPEG_MAGIC) or head.startswith(PNG_MAGIC)):
        raise MessageError(f"{what}: neither JPEG nor PNG data (starts with {head.hex()})")
    image = cv2.imdecode(data, flags)
    if image is None:
        raise MessageError(f"{what}: corrupt image data ({data.size} bytes)")
    return image


def decode_colour(msg: object, msgtype: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB from a `sensor_msgs/Image` or `CompressedImage`."""
    if msgtype == COMPRESSED_IMAGE:
        fmt = str(msg.format)  # type: ignore[attr-defined]
        data = np.asarray(msg.data, np.uint8)  # type: ignore[attr-defined]
        image = _imdecode(data, cv2.IMREAD_COLOR, f"compressed colour {fmt!r}")
        # image_transport's compressed plugin encodes BGR; a publisher that says it compressed rgb8 stored RGB.
        return image if fmt.replace(" ", "").endswith("compressedrgb8") else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    encoding = str(msg.encoding).lower()  # type: ignore[attr-defined]
    if encoding in ("rgb8", "bgr8", "8uc3"):
        image = _image_array(msg, 3, np.dtype(np.uint8))
        return np.ascontiguousarray(image) if encoding == "rgb8" else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if encoding in ("rgba8", "bgra8", "8uc4"):
        image = _image_array(msg, 4, np.dtype(np.uint8))
        return cv2.cvtColor(image, cv2.COLOR_RGBA2RGB if encoding == "rgba8" else cv2.COLOR_BGRA2RGB)
    if encoding in ("mono8", "8uc1"):
        return cv2.cvtColor(_image_array(msg, 1, np.dtype(np.uint8)), cv2.COLOR_GRAY2RGB)
    raise MessageError(f"unknown colour encoding {msg.encoding!r} (known: rgb8, bgr8, rgba8, bgra8, mono8)")  # type: ignore[attr-defined]


def millimetres_to_metres(mm: np.ndarray) -> np.ndarray:
    """(H, W) uint16 millimetres, 0 invalid -> float32 metres, NaN invalid."""
    depth = mm.astype(np.float32)
    depth *= np.float32(0.001)
    depth[mm == 0] = np.nan
    return depth


def _metres(depth: np.ndarray) -> np.ndarray:
    """float32 metres with every invalid value (0, negative, NaN, inf) NaN."""
    depth = depth.astype(np.float32, copy=True)
    depth[~(np.isfinite(depth) & (depth > 0))] = np.nan
    return depth


def decode_depth(msg: object, msgtype: str) -> np.ndarray:
    """(H, W) float32 metres, NaN invalid, from a `sensor_msgs/Image` or `CompressedImage` (see the module doc)."""
    if msgtype == COMPRESSED_IMAGE:
        fmt = str(msg.format)  # type: ignore[attr-defined]
        data = np.asarray(msg.data, np.uint8)  # type: ignore[attr-defined]
        original = fmt.split(";")[0].strip().lower()
        if "compresseddepth" in fmt.lower().replace(" ", ""):
            if "rvl" in fmt.lower():
                raise MessageError(f"unknown depth encoding {fmt!r} (RVL is not supported; compressedDepth png is)")
            if data.size < COMPRESSED_DEPTH_HEADER.size:
                raise MessageError(f"compressedDepth data of {data.size} bytes is shorter than its header")
            _, quant_a, quant_b = COMPRESSED_DEPTH_HEADER.unpack(bytes(data[: COMPRESSED_DEPTH_HEADER.size]))
            image = _imdecode(data[COMPRESSED_DEPTH_HEADER.size :], cv2.IMREAD_UNCHANGED, f"depth {fmt!r}")
            if image.dtype != np.uint16 or image.ndim != 2:
                raise MessageError(
                    f"depth {fmt!r}: expected a 16-bit single-channel PNG, got {image.dtype} {image.shape}"
                )
            if original in ("16uc1", "mono16"):
                return millimetres_to_metres(image)
            if original == "32fc1":  # quantised inverse depth: d = A / (v - B), v = 0 invalid
                depth = np.full(image.shape, np.nan, np.float32)
                valid = image > 0
                depth[valid] = np.float32(quant_a) / (image[valid].astype(np.float32) - np.float32(quant_b))
                return _metres(depth)
            raise MessageError(f"unknown depth encoding {fmt!r} (known: 16UC1 or 32FC1 compressedDepth)")
        if data[:4].tobytes().startswith(PNG_MAGIC):
            image = _imdecode(data, cv2.IMREAD_UNCHANGED, f"depth {fmt!r}")
            if image.dtype == np.uint16 and image.ndim == 2:
                return millimetres_to_metres(image)
        raise MessageError(f"unknown depth encoding {fmt!r} (known: compressedDepth png, 16-bit PNG in mm)")
    encoding = str(msg.encoding).lower()  # type: ignore[attr-defined]
    if encoding == "32fc1":
        return _metres(_image_array(msg, 1, np.dtype(np.float32)))
    if encoding in ("16uc1", "mono16"):
        return millimetres_to_metres(_image_array(msg, 1, np.dtype(np.uint16)))
    raise MessageError(f"unknown depth encoding {msg.encoding!r} (known: 32FC1 metres, 16UC1 millimetres)")  # type: ignore[attr-defined]


def image_size(msg: object, msgtype: str) -> tuple[int, int] | None:
    """(height, width) of a raw image without decoding it; None for a compressed one (known only once decoded)."""
    return (int(msg.height), int(msg.width)) if msgtype == IMAGE else None  # type: ignore[attr-defined]


@dataclass(frozen=True, eq=False)
class Intrinsics:
    K: np.ndarray  # (3, 3) of the rectified image: P's left 3x3 where P is set, else K
    height: int
    width: int


def decode_camera_info(msg: object) -> Intrinsics:
    """The pinhole intrinsics of a `sensor_msgs/CameraInfo` (ROS 1 or ROS 2 field names)."""
    ros2 = hasattr(msg, "k")
    k = np.asarray(msg.k if ros2 else msg.K, np.float64)  # type: ignore[attr-defined]
    p = np.asarray(msg.p if ros2 else msg.P, np.float64)  # type: ignore[attr-defined]
    h, w = int(msg.height), int(msg.width)  # type: ignore[attr-defined]
    if h <= 0 or w <= 0:
        raise MessageError(f"CameraInfo without an image size ({w}x{h})")
    # For rectified images (image_rect_color, registered depth) P holds the intrinsics; K is the raw camera's.
    if p.size == 12 and p[0] > 0 and p[5] > 0:
        K = p.reshape(3, 4)[:, :3].copy()
    elif k.size == 9 and k[0] > 0 and k[4] > 0:
        K = k.reshape(3, 3).copy()
    else:
        raise MessageError("CameraInfo with neither P nor K set (fx = 0)")
    if not np.all(np.isfinite(K)):
        raise MessageError("CameraInfo intrinsics are not finite")
    return Intrinsics(K, h, w)


def decode_joint_positions(msg: object, names: tuple[str, ...]) -> np.ndarray:
    """(len(names),) float64 positions of the named joints of a `sensor_msgs/JointState` (any order, extras ignored)."""
    msg_names = [str(n) for n in msg.name]  # type: ignore[attr-defined]
    position = np.asarray(msg.position, np.float64)  # type: ignore[attr-defined]
    if len(position) != len(msg_names):
        raise MessageError(f"{len(msg_names)} joint names but {len(position)} positions")
    index = {n: i for i, n in enumerate(msg_names)}
    missing = [n for n in names if n not in index]
    if missing:
        raise MessageError(f"joints {missing} missing (the message names {msg_names})")
    q = position[[index[n] for n in names]]
    if not np.all(np.isfinite(q)):
        raise MessageError(f"non-finite joint positions {q}")
    return q


def transform_matrix(transform: object) -> np.ndarray:
    """(4, 4) from a `geometry_msgs/Transform`."""
    t, r = transform.translation, transform.rotation  # type: ignore[attr-defined]
    quat_xyzw = np.array([r.x, r.y, r.z, r.w], np.float64)
    norm = np.linalg.norm(quat_xyzw)
    if not np.isfinite(norm) or abs(norm - 1.0) > 1e-3:
        raise MessageError(f"rotation quaternion of norm {norm:.6f}, not a unit quaternion")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quat_xyzw / norm).as_matrix()
    T[:3, 3] = (t.x, t.y, t.z)
    return T


def decode_tf(msg: object) -> list[tuple[str, str, np.ndarray]]:
    """(parent, child, T_parent_child) of each transform of a `tf2_msgs/TFMessage`."""
    out = []
    for ts in msg.transforms:  # type: ignore[attr-defined]
        out.append((frame_id(ts), str(ts.child_frame_id).lstrip("/"), transform_matrix(ts.transform)))
    return out


def decode_pose_array(msg: object) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) positions and (N, 3, 3) rotations of a `geometry_msgs/PoseArray`, in its order."""
    poses = list(msg.poses)  # type: ignore[attr-defined]
    positions = np.array([[p.position.x, p.position.y, p.position.z] for p in poses], np.float64).reshape(-1, 3)
    quats = np.array([[p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w] for p in poses])
    rotations = Rotation.from_quat(quats).as_matrix() if len(poses) else np.zeros((0, 3, 3))
    return positions, rotations


def decode_position(msg: object) -> np.ndarray:
    """(3,) float64 position of a `geometry_msgs/PoseStamped`, checked finite."""
    p = msg.pose.position  # type: ignore[attr-defined]
    position = np.array([p.x, p.y, p.z], np.float64)
    if not np.all(np.isfinite(position)):
        raise MessageError(f"non-finite position {position}")
    return position


def decode_point_cloud(msg: object) -> np.ndarray:
    """(N, 3) float32 x, y, z of a `sensor_msgs/PointCloud2` with float32 x, y, z fields."""
    fields = {str(f.name): f for f in msg.fields}  # type: ignore[attr-defined]
    if any(n not in fields or int(fields[n].datatype) != POINT_FIELD_FLOAT32 for n in "xyz"):
        raise MessageError("PointCloud2 without float32 x, y, z fields")
    n = int(msg.width) * int(msg.height)  # type: ignore[attr-defined]
    step = int(msg.point_step)  # type: ignore[attr-defined]
    data = np.asarray(msg.data, np.uint8)[: n * step].reshape(n, step)  # type: ignore[attr-defined]
    dtype = np.dtype(">f4" if msg.is_bigendian else "<f4")  # type: ignore[attr-defined]
    offsets = [int(fields[c].offset) for c in "xyz"]
    return np.stack([data[:, o : o + 4].copy().view(dtype)[:, 0] for o in offsets], axis=1).astype(np.float32)


def decode_point_table(msg: object) -> dict[str, np.ndarray]:
    """field -> (N,) float64 of a `sensor_msgs/PointCloud2` whose fields are all float64 (`point_table`'s)."""
    fields = list(msg.fields)  # type: ignore[attr-defined]
    if any(int(f.datatype) != POINT_FIELD_FLOAT64 for f in fields):
        raise MessageError("PointCloud2 table with fields other than float64")
    n, step = int(msg.width) * int(msg.height), int(msg.point_step)  # type: ignore[attr-defined]
    data = np.asarray(msg.data, np.uint8)[: n * step].reshape(n, step)  # type: ignore[attr-defined]
    dtype = np.dtype(">f8" if msg.is_bigendian else "<f8")  # type: ignore[attr-defined]
    offsets = {str(f.name): int(f.offset) for f in fields}
    return {name: data[:, o : o + 8].copy().view(dtype)[:, 0].astype(np.float64) for name, o in offsets.items()}


# ---------------------------------------------------------------------------------------------------------------
# Encoding


def metres_to_millimetres(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) float32 metres, NaN invalid -> uint16 millimetres, 0 invalid (and beyond 65.535 m)."""
    mm = np.rint(depth_m * np.float32(1000.0))
    mm[~((mm >= 1.0) & (mm <= np.iinfo(np.uint16).max))] = 0.0  # NaN, <= 0 and out of range -> invalid
    return mm.astype(np.uint16)


def encode_jpeg(rgb: np.ndarray, quality: int) -> np.ndarray:
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise MessageError("JPEG encoding failed")
    return data.reshape(-1)


class MessageFactory:
    """Builds ROS 1 or ROS 2 messages from arrays, and serialises them."""

    def __init__(self, ros1: bool) -> None:
        self.ros1 = ros1
        self.store = typestore(ros1)
        self.types = self.store.types

    def serialize(self, msg: object, msgtype: str) -> bytes:
        raw = self.store.serialize_ros1(msg, msgtype) if self.ros1 else self.store.serialize_cdr(msg, msgtype)
        return bytes(raw)

    def header(self, stamp: int, frame: str) -> object:
        t = self.types["builtin_interfaces/msg/Time"](sec=stamp // 1_000_000_000, nanosec=stamp % 1_000_000_000)
        Header = self.types["std_msgs/msg/Header"]
        return Header(seq=0, stamp=t, frame_id=frame) if self.ros1 else Header(stamp=t, frame_id=frame)

    def image(self, stamp: int, frame: str, array: np.ndarray, encoding: str) -> object:
        """A raw `sensor_msgs/Image` of a (H, W) or (H, W, C) array, little-endian, no row padding."""
        array = np.ascontiguousarray(array)
        h, w = array.shape[:2]
        data = array.astype(array.dtype.newbyteorder("<"), copy=False).view(np.uint8).reshape(-1)
        return self.types[IMAGE](
            header=self.header(stamp, frame),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=0,
            step=array.strides[0],
            data=data,
        )

    def compressed_image(self, stamp: int, frame: str, data: np.ndarray, fmt: str) -> object:
        return self.types[COMPRESSED_IMAGE](
            header=self.header(stamp, frame), format=fmt, data=np.asarray(data, np.uint8)
        )

    def camera_info(self, stamp: int, frame: str, K: np.ndarray, height: int, width: int) -> object:
        """Rectified pinhole: no distortion, R = I, P = [K | 0]."""
        k = np.asarray(K, np.float64).reshape(-1)
        p = np.concatenate([np.asarray(K, np.float64), np.zeros((3, 1))], axis=1).reshape(-1)
        fields = {"D" if self.ros1 else "d": np.zeros(5), "K" if self.ros1 else "k": k}
        fields |= {"R" if self.ros1 else "r": np.eye(3).reshape(-1), "P" if self.ros1 else "p": p}
        roi = self.types["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        )
        return self.types[CAMERA_INFO](
            header=self.header(stamp, frame),
            height=height,
            width=width,
            distortion_model="plumb_bob",
            binning_x=0,
            binning_y=0,
            roi=roi,
            **fields,
        )

    def joint_state(self, stamp: int, names: tuple[str, ...], q: np.ndarray) -> object:
        empty = np.zeros(0, np.float64)
        return self.types[JOINT_STATE](
            header=self.header(stamp, ""),
            name=list(names),
            position=np.asarray(q, np.float64),
            velocity=empty,
            effort=empty,
        )

    def _transform(self, T: np.ndarray) -> object:
        quat = Rotation.from_matrix(T[:3, :3]).as_quat()  # x, y, z, w
        translation = self.types["geometry_msgs/msg/Vector3"](x=T[0, 3], y=T[1, 3], z=T[2, 3])
        rotation = self.types["geometry_msgs/msg/Quaternion"](x=quat[0], y=quat[1], z=quat[2], w=quat[3])
        return self.types["geometry_msgs/msg/Transform"](translation=translation, rotation=rotation)

    def tf_message(self, stamp: int, edges: list[tuple[str, str, np.ndarray]]) -> object:
        """A `tf2_msgs/TFMessage` of (parent, child, T_parent_child)."""
        TransformStamped = self.types["geometry_msgs/msg/TransformStamped"]
        transforms = [
            TransformStamped(header=self.header(stamp, parent), child_frame_id=child, transform=self._transform(T))
            for parent, child, T in edges
        ]
        return self.types[TF_MESSAGE](transforms=transforms)

    def pose_array(self, stamp: int, frame: str, positions: np.ndarray, rotations: np.ndarray) -> object:
        Point, Quaternion = self.types["geometry_msgs/msg/Point"], self.types["geometry_msgs/msg/Quaternion"]
        Pose = self.types["geometry_msgs/msg/Pose"]
        quats = Rotation.from_matrix(rotations).as_quat() if len(rotations) else np.zeros((0, 4))
        poses = [
            Pose(position=Point(x=p[0], y=p[1], z=p[2]), orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))
            for p, q in zip(np.asarray(positions, np.float64), quats, strict=True)
        ]
        return self.types[POSE_ARRAY](header=self.header(stamp, frame), poses=poses)

    def point_cloud(self, stamp: int, frame: str, points: np.ndarray) -> object:
        """An unordered (height 1) `sensor_msgs/PointCloud2` of float32 x, y, z, little-endian, 12 bytes a point."""
        points = np.ascontiguousarray(points, dtype="<f4").reshape(-1, 3)
        PointField = self.types["sensor_msgs/msg/PointField"]
        fields = [PointField(name=c, offset=4 * i, datatype=POINT_FIELD_FLOAT32, count=1) for i, c in enumerate("xyz")]
        return self.types[POINT_CLOUD2](
            header=self.header(stamp, frame),
            height=1,
            width=len(points),
            fields=fields,
            is_bigendian=False,
            point_step=12,
            row_step=12 * len(points),
            data=points.view(np.uint8).reshape(-1),
            is_dense=bool(np.all(np.isfinite(points))),
        )

    def point_table(self, stamp: int, frame: str, columns: dict[str, np.ndarray]) -> object:
        """A `sensor_msgs/PointCloud2` used as a table: one point per row, one float64 field per column (named by
        the keys, in their order), little-endian."""
        names = list(columns)
        n = len(next(iter(columns.values()))) if columns else 0
        table = np.zeros((n, len(names)), "<f8")
        for j, name in enumerate(names):
            table[:, j] = np.asarray(columns[name], np.float64)
        PointField = self.types["sensor_msgs/msg/PointField"]
        fields = [PointField(name=c, offset=8 * j, datatype=POINT_FIELD_FLOAT64, count=1) for j, c in enumerate(names)]
        return self.types[POINT_CLOUD2](
            header=self.header(stamp, frame),
            height=1,
            width=n,
            fields=fields,
            is_bigendian=False,
            point_step=8 * len(names),
            row_step=8 * len(names) * n,
            data=table.view(np.uint8).reshape(-1),
            is_dense=True,
        )

    def diagnostics(self, stamp: int, statuses: list[tuple[int, str, str, dict[str, str]]]) -> object:
        """A `diagnostic_msgs/DiagnosticArray` of (level: 0 OK, 1 WARN, 2 ERROR, 3 STALE, name, message, values)."""
        KeyValue = self.types["diagnostic_msgs/msg/KeyValue"]
        Status = self.types["diagnostic_msgs/msg/DiagnosticStatus"]
        status = [
            Status(
                level=level,
                name=name,
                message=message,
                hardware_id="",
                values=[KeyValue(key=k, value=str(v)) for k, v in values.items()],
            )
            for level, name, message, values in statuses
        ]
        return self.types[DIAGNOSTIC_ARRAY](header=self.header(stamp, ""), status=status)
