"""Frame encodings for links: what of a camera frame crosses the network, and how.

A raw RGB-D frame at 640x480 is 2.1 MB (RGB bytes + float32 depth): about 170 ms per ``observe`` on
a 100 Mbit/s link. A consumer asks for what it needs (``ObserveRequest.rgb`` / ``depth_encoding``):
JPEG colour for a VLM, depth as 16-bit millimetres (PNG or zstd, lossless at 1 mm), or nothing. The
default stays raw and float32, so no consumer loses precision without asking for it.

Decoding is bounded: the image header's size is checked against the intrinsics before any pixel is
decoded, and zstd output is capped at the expected byte count (a reply's bytes came over the network).
"""

from __future__ import annotations

import struct
from typing import Any, Literal

import cv2
import numpy as np
import zstandard
from pydantic import BaseModel, ConfigDict, Field, model_validator

from agentvln.shared.arrays import Blob, NDArray
from agentvln.shared.messages import CameraIntrinsics, CameraView, Pose, RGBDFrame

RGBEncoding = Literal["raw", "jpeg", "png"]
"""raw: H*W*3 bytes, exact; jpeg: lossy at ``jpeg_quality``; png: lossless, compressed."""
DepthEncoding = Literal["none", "float32", "uint16_mm_png", "uint16_mm_zstd"]
"""none: no depth; float32: metres, exact; uint16_mm_*: rounded to the millimetre (0 = no reading,
also for NaN, negative and beyond 65.535 m), lossless at that precision."""
DEPTH_MM_MAX = 65535
_ZSTD_LEVEL = 1  # 640x480 depth: a few ms; higher levels save little on depth noise


class EncodedImage(BaseModel):
    """An image's bytes as encoded, and the encoding they need to become an array again."""

    encoding: RGBEncoding
    quality: int | None = Field(default=None, ge=1, le=100, description="JPEG quality it was encoded at")
    data: Blob


class EncodedDepth(BaseModel):
    encoding: Literal["float32", "uint16_mm_png", "uint16_mm_zstd"]
    data: Blob


class EncodedFrame(BaseModel):
    """A frame as a link carries it: colour (and depth, if asked) encoded; ``decode()`` gives the arrays."""

    model_config = ConfigDict(arbitrary_types_allowed=True)

    seq: int = Field(ge=0)
    stamp: float
    intrinsics: CameraIntrinsics
    pose: Pose
    rgb: EncodedImage
    depth: EncodedDepth | None = None
    instance: NDArray | None = Field(default=None, description="H x W int32 instance ids (simulator only)")

    @model_validator(mode="after")
    def _instance_shape(self) -> EncodedFrame:
        shape = (self.intrinsics.height, self.intrinsics.width)
        if self.instance is not None and (self.instance.dtype != np.int32 or self.instance.shape != shape):
            raise ValueError(f"instance must be int32 {shape[0]}x{shape[1]}")
        return self

    def decode(self) -> RGBDFrame | CameraView:
        """The arrays: an RGBDFrame with depth, a CameraView without. ValueError on a malformed payload."""
        rgb = decode_rgb(self.rgb, self.intrinsics)
        common: dict[str, Any] = {"seq": self.seq, "stamp": self.stamp, "intrinsics": self.intrinsics,
                                  "pose": self.pose, "rgb": rgb}
        if self.depth is None:
            return CameraView(**common)
        return RGBDFrame(**common, depth=decode_depth(self.depth, self.intrinsics), instance=self.instance)


# -- colour ------------------------------------------------------------------------------------

def encode_rgb(rgb: np.ndarray, encoding: RGBEncoding, quality: int = 85) -> EncodedImage:
    if encoding == "raw":
        return EncodedImage(encoding="raw", data=np.ascontiguousarray(rgb).tobytes())
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)  # OpenCV writes BGR, as the dataset export does
    if encoding == "jpeg":
        return EncodedImage(encoding="jpeg", quality=quality, data=_imencode(".jpg", bgr,
                                                                          [cv2.IMWRITE_JPEG_QUALITY, quality]))
    return EncodedImage(encoding="png", data=_imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1]))


def decode_rgb(image: EncodedImage, intrinsics: CameraIntrinsics) -> np.ndarray:
    h, w = intrinsics.height, intrinsics.width
    if image.encoding == "raw":
        if len(image.data) != h * w * 3:
            raise ValueError(f"raw rgb holds {len(image.data)} bytes; {h}x{w}x3 needs {h * w * 3}")
        return np.frombuffer(image.data, np.uint8).reshape(h, w, 3)
    bgr = _imdecode(image.data, image.encoding, (w, h), cv2.IMREAD_COLOR)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


# -- depth -------------------------------------------------------------------------------------

def depth_to_mm(depth: np.ndarray) -> np.ndarray:
    """Metres to uint16 millimetres, rounded; NaN, <= 0 and beyond 65.535 m become 0 (no reading)."""
    mm = np.rint(np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0) * 1000.0)
    mm[(mm < 0) | (mm > DEPTH_MM_MAX)] = 0
    return mm.astype(np.uint16)


def encode_depth(depth: np.ndarray, encoding: DepthEncoding) -> EncodedDepth | None:
    if encoding == "none":
        return None
    if encoding == "float32":
        return EncodedDepth(encoding="float32", data=np.ascontiguousarray(depth, dtype="<f4").tobytes())
    mm = depth_to_mm(depth)
    if encoding == "uint16_mm_png":
        return EncodedDepth(encoding=encoding, data=_imencode(".png", mm, [cv2.IMWRITE_PNG_COMPRESSION, 1]))
    raw = np.ascontiguousarray(mm, dtype="<u2").tobytes()
    return EncodedDepth(encoding=encoding, data=zstandard.ZstdCompressor(level=_ZSTD_LEVEL).compress(raw))


def decode_depth(depth: EncodedDepth, intrinsics: CameraIntrinsics) -> np.ndarray:
    """float32 metres, H x W; 0 where the mm encodings had no reading."""
    h, w = intrinsics.height, intrinsics.width
    if depth.encoding == "float32":
        if len(depth.data) != h * w * 4:
            raise ValueError(f"float32 depth holds {len(depth.data)} bytes; {h}x{w} needs {h * w * 4}")
        return np.frombuffer(depth.data, "<f4").reshape(h, w).astype(np.float32, copy=False)
    if depth.encoding == "uint16_mm_png":
        mm = _imdecode(depth.data, "png", (w, h), cv2.IMREAD_UNCHANGED)
        if mm.dtype != np.uint16 or mm.shape != (h, w):
            raise ValueError(f"depth PNG must be 16-bit single channel {h}x{w}, got {mm.dtype} {mm.shape}")
    else:
        expected = h * w * 2
        try:
            with zstandard.ZstdDecompressor().stream_reader(depth.data) as reader:
                raw = reader.read(expected + 1)  # bounded: never more than one byte past the frame
        except zstandard.ZstdError as exc:
            raise ValueError(f"depth zstd: {exc}") from None
        if len(raw) != expected:
            raise ValueError(f"depth zstd holds {len(raw)} bytes; {h}x{w} uint16 needs {expected}")
        mm = np.frombuffer(raw, "<u2").reshape(h, w)
    return mm.astype(np.float32) / np.float32(1000.0)


# -- images, bounded ---------------------------------------------------------------------------

def _imencode(ext: str, image: np.ndarray, params: list[int]) -> bytes:
    ok, data = cv2.imencode(ext, image, params)
    if not ok:
        raise RuntimeError(f"{ext} encoding failed")
    return data.tobytes()


def _imdecode(data: bytes, fmt: str, size: tuple[int, int], flags: int) -> np.ndarray:
    """Decode only an image whose header says ``size`` (w, h): a small payload cannot claim a huge one."""
    found = image_size(data, fmt)
    if found != size:
        raise ValueError(f"{fmt} image is {found}, the intrinsics say {size}")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if image is None:
        raise ValueError(f"{fmt} image does not decode")
    return image


def image_size(data: bytes, fmt: str) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR or a JPEG's start-of-frame marker; None if there is none."""
    if fmt == "png":
        if len(data) < 24 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
            return None
        w, h = struct.unpack(">II", data[16:24])
        return (w, h)
    if data[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 9 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # markers without a length
            i += 2
            continue
        length = struct.unpack(">H", data[i + 2:i + 4])[0]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # SOFn
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return (w, h)
        i += 2 + length
    return None


def encode_frame(frame: RGBDFrame, rgb: RGBEncoding, depth: DepthEncoding, quality: int = 85,
                 instances: bool = False) -> EncodedFrame:
    """The frame as a link carries it (instance ids raw, with depth only)."""
    return EncodedFrame(seq=frame.seq, stamp=frame.stamp, intrinsics=frame.intrinsics, pose=frame.pose,
                        rgb=encode_rgb(frame.rgb, rgb, quality), depth=encode_depth(frame.depth, depth),
                        instance=frame.instance if instances and depth != "none" else None)
