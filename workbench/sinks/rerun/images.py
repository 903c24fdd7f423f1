"""What the Rerun sink (sink.py) and the image branch's logger (image_branch.py) share:
rock colours, and images handed to Rerun over their own memory."""

from __future__ import annotations

import colorsys
from collections.abc import Sequence

import cv2
import numpy as np
import pyarrow as pa
import rerun as rr
from rerun.components import ImageBufferBatch, ImageFormat
from rerun.encodings import ChannelDatatype
from scipy.spatial.transform import Rotation

JPEG_QUALITY = 80
MAX_ROCK_LABELS = 255  # rock ids / labels above this get Rerun's default class colours
_CHANNEL_TYPES = {np.dtype(np.uint8): ChannelDatatype.U8, np.dtype(np.uint16): ChannelDatatype.U16}


def rock_annotations(label: str = "rock") -> list[rr.AnnotationInfo]:
    """Background transparent; rock k gets a hue stepped by the golden ratio so neighbouring ids differ."""
    infos = [rr.AnnotationInfo(id=0, label="no rock", color=(0, 0, 0, 0))]
    for k in range(1, MAX_ROCK_LABELS + 1):
        r, g, b = colorsys.hsv_to_rgb((k * 0.618034) % 1.0, 0.75, 0.95)
        infos.append(rr.AnnotationInfo(id=k, label=f"{label} {k}", color=(int(r * 255), int(g * 255), int(b * 255))))
    return infos


def image_fields(image: np.ndarray) -> dict:
    """(H, W) uint8 or uint16 -> an image archetype's buffer and format over the array's own memory. The archetypes'
    constructors copy an image twice on the way to arrow, which takes several times as long, and a frame logs 14
    images (docs/experiments/performance.md); pyarrow keeps the array alive for as long as Rerun holds the buffer."""
    h, w = image.shape
    flat = np.ascontiguousarray(image).reshape(-1).view(np.uint8)
    values = pa.Array.from_buffers(pa.uint8(), flat.size, [None, pa.py_buffer(flat)])
    offsets = pa.array([0, flat.size], pa.int32())
    buffer = ImageBufferBatch(pa.ListArray.from_arrays(offsets, values, type=ImageBufferBatch._ARROW_DATATYPE))
    return {"buffer": buffer, "format": ImageFormat(width=w, height=h, channel_datatype=_CHANNEL_TYPES[image.dtype])}


def jpeg_image(rgb: np.ndarray, quality: int = JPEG_QUALITY) -> rr.EncodedImage | None:
    """(H, W, 3) uint8 RGB -> a JPEG EncodedImage (None when OpenCV fails to encode it). OpenCV encodes it, several
    times faster than Image.compress, in the BGR order cvtColor gives, where a reversed view would be copied byte by
    byte. A JPEG is much smaller than the raw image, so the .rrd's compression and write of it cost next to nothing
    (docs/experiments/performance.md)."""
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    return rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg") if ok else None


def segmentation_image(class_ids: np.ndarray, opacity: float | None = None) -> rr.SegmentationImage:
    """(H, W) uint8 or uint16 class ids, as `rr.SegmentationImage(class_ids, opacity=opacity)` logs them."""
    return rr.SegmentationImage.from_fields(**image_fields(class_ids), opacity=opacity)


def label_dtype(max_label: int) -> type[np.unsignedinteger]:
    """The dtype rock ids up to `max_label` are logged in: uint8 while they fit, else uint16."""
    return np.uint8 if max_label <= np.iinfo(np.uint8).max else np.uint16


def rock_ids_image(ids: np.ndarray, opacity: float | None = 0.5) -> rr.SegmentationImage:
    """(H, W) integer rock ids / labels, 0 = none -> a SegmentationImage of them: uint8 while every id fits (the usual
    case: half the bytes to convert and write), else uint16; negatives log as 0 and ids beyond 65535 as 65535."""
    ids = np.asarray(ids)
    if ids.dtype == np.uint8:
        return segmentation_image(ids, opacity=opacity)
    dtype = label_dtype(ids.max(initial=0))
    return segmentation_image(np.clip(ids, 0, np.iinfo(dtype).max).astype(dtype), opacity=opacity)


def depth_image(depth_m: np.ndarray) -> rr.DepthImage:
    """(H, W) float32 metres (NaN invalid) -> uint16 millimetres, rounded to the nearest, 0 = invalid (NaN, <= 0.5 mm
    or beyond the 65.534 m a uint16 holds): a quarter of the size of float32 in the .rrd. OpenCV converts in one
    saturating pass (negatives to 0; NaN and what lies beyond to the maximum) and a threshold sets the maximum to 0,
    many times faster than setting it through a boolean mask, for the ~10 depth images a frame logs
    (docs/experiments/performance.md)."""
    depth_mm = cv2.multiply(np.ascontiguousarray(depth_m, np.float32), 1000.0, dtype=cv2.CV_16U)
    depth_mm = cv2.threshold(depth_mm, np.iinfo(np.uint16).max - 1, 0, cv2.THRESH_TOZERO_INV)[1]
    return rr.DepthImage.from_fields(**image_fields(depth_mm), meter=1000.0, colormap="turbo")


def rock_boxes(
    ids: Sequence[int], centres: np.ndarray, rotations: np.ndarray, half_extents: np.ndarray, labels: Sequence[str]
) -> rr.Boxes3D:
    """K rocks' oriented boxes ((K, 3) centres, (K, 3, 3) rotations, (K, 3) half-extents) as wireframes coloured by
    rock id. The rotations are converted in one Rotation call, faster than a call per rock
    (docs/experiments/performance.md)."""
    xyzw = Rotation.from_matrix(np.reshape(rotations, (-1, 3, 3))).as_quat() if len(ids) else np.zeros((0, 4))
    return rr.Boxes3D(
        centers=np.reshape(centres, (-1, 3)),
        half_sizes=np.reshape(half_extents, (-1, 3)),
        quaternions=[rr.Quaternion(xyzw=q) for q in xyzw],
        class_ids=list(ids),
        labels=list(labels),
        fill_mode="MajorWireframe",
    )
