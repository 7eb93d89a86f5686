"""Frame encodings for links: exact where lossless, bounded where lossy, and refused when malformed."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from agentvln.shared.codec import Encoding, decode, encode
from agentvln.shared.contracts.body import EncodedFrame, Observation, ObserveRequest, observation
from agentvln.shared.frames import EncodedDepth, EncodedImage, decode_depth, decode_rgb, depth_to_mm, encode_frame
from agentvln.shared.messages import BodyState, CameraIntrinsics, CameraView, Pose, RGBDFrame

K = CameraIntrinsics.from_hfov(64, 48)


def _frame(seed: int = 0) -> RGBDFrame:
    """A smooth picture (what JPEG is for) with noise, and depth with holes (0, NaN) and a far reading."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:48, 0:64]
    rgb = np.stack([xx * 4, yy * 5, (xx + yy) * 2], axis=-1) + rng.integers(0, 6, (48, 64, 3))
    depth = rng.uniform(0.3, 9.0, (48, 64)).astype(np.float32)
    depth[0, 0], depth[0, 1], depth[0, 2] = 0.0, np.nan, 80.0
    return RGBDFrame(seq=3, stamp=1.0, intrinsics=K, pose=Pose(), rgb=rgb.clip(0, 255).astype(np.uint8), depth=depth,
                     instance=np.arange(48 * 64, dtype=np.int32).reshape(48, 64))


def _wire(obs: Observation) -> Observation:
    """Through msgpack as a skill reply travels."""
    return Observation.model_validate(decode(encode(obs, Encoding.MSGPACK), Encoding.MSGPACK))


STATE = BodyState(seq=0, x=0.0, y=0.0, yaw=0.0)


@pytest.mark.parametrize("rgb", ["raw", "png"])
def test_lossless_colour_is_exact(rgb: str) -> None:
    frame = _frame()
    obs = _wire(observation(frame, STATE, ObserveRequest(rgb=rgb, depth=False)))  # type: ignore[arg-type]
    assert isinstance(obs.frame, EncodedFrame) or rgb == "raw"
    view = obs.decoded()
    assert type(view) is CameraView and np.array_equal(view.rgb, frame.rgb)


def test_jpeg_error_is_bounded_and_shrinks_with_quality() -> None:
    frame = _frame()
    errors = []
    for quality in (50, 95):
        obs = _wire(observation(frame, STATE, ObserveRequest(rgb="jpeg", jpeg_quality=quality, depth=False)))
        assert isinstance(obs.frame, EncodedFrame) and obs.frame.rgb.quality == quality
        errors.append(np.abs(obs.decoded().rgb.astype(int) - frame.rgb).mean())
    assert errors[1] < errors[0] < 12 and errors[1] < 4


def test_default_reply_is_the_raw_float32_frame() -> None:
    frame = _frame()
    obs = _wire(observation(frame, STATE, ObserveRequest()))
    assert type(obs.frame) is RGBDFrame and obs.frame.instance is None
    assert np.array_equal(obs.frame.rgb, frame.rgb) and np.array_equal(obs.frame.depth, frame.depth, equal_nan=True)


@pytest.mark.parametrize("depth", ["uint16_mm_png", "uint16_mm_zstd"])
def test_millimetre_depth_is_exact_to_the_millimetre(depth: str) -> None:
    frame = _frame()
    obs = _wire(observation(frame, STATE, ObserveRequest(depth_encoding=depth, instances=True)))  # type: ignore[arg-type]
    got = obs.decoded()
    assert isinstance(got, RGBDFrame) and got.depth.dtype == np.float32
    assert np.array_equal(got.rgb, frame.rgb) and np.array_equal(got.instance, frame.instance)
    valid = np.isfinite(frame.depth) & (frame.depth > 0) & (frame.depth < 65.535)
    assert np.abs(got.depth[valid] - frame.depth[valid]).max() <= 0.0005 + 1e-6
    assert got.depth[0, 0] == 0 and got.depth[0, 1] == 0 and got.depth[0, 2] == 0  # no reading stays no reading
    assert np.array_equal(depth_to_mm(got.depth), depth_to_mm(frame.depth))  # lossless at 1 mm


def test_float32_depth_with_jpeg_colour_keeps_depth_exact() -> None:
    frame = _frame()
    got = _wire(observation(frame, STATE, ObserveRequest(rgb="jpeg"))).decoded()
    assert isinstance(got, RGBDFrame) and got.instance is None
    assert np.array_equal(got.depth, frame.depth, equal_nan=True)


def test_compressed_frames_are_smaller() -> None:
    frame = _frame()
    sizes = {d: len(encode(observation(frame, STATE, ObserveRequest(rgb="jpeg", depth_encoding=d)), Encoding.MSGPACK))
             for d in ("none", "float32", "uint16_mm_zstd")}
    assert sizes["none"] < sizes["uint16_mm_zstd"] < sizes["float32"]


@pytest.mark.parametrize("request_", [
    {"rgb": "webp"}, {"rgb": "jpeg", "jpeg_quality": 0}, {"jpeg_quality": 101}, {"depth_encoding": "uint8"},
    {"depth": False, "depth_encoding": "float32"}, {"depth_encoding": "none", "instances": True},
])
def test_bad_requests_are_refused(request_: dict) -> None:
    with pytest.raises(ValidationError):
        ObserveRequest.model_validate(request_)


def test_depth_flag_and_encoding_agree() -> None:
    assert ObserveRequest(depth=False).depth_mode == "none" and not ObserveRequest(depth=False).encoded
    assert ObserveRequest(depth_encoding="none").depth_mode == "none"
    assert ObserveRequest(depth_encoding="uint16_mm_png").encoded and ObserveRequest(rgb="jpeg").encoded


def test_an_image_of_another_size_is_refused_before_decoding() -> None:
    big = encode_frame(RGBDFrame(seq=0, stamp=0.0, intrinsics=CameraIntrinsics.from_hfov(128, 96), pose=Pose(),
                                 rgb=np.zeros((96, 128, 3), np.uint8), depth=np.ones((96, 128), np.float32)),
                       "jpeg", "uint16_mm_png")
    with pytest.raises(ValueError, match="intrinsics say"):
        decode_rgb(big.rgb, K)
    assert big.depth is not None
    with pytest.raises(ValueError, match="intrinsics say"):
        decode_depth(big.depth, K)


@pytest.mark.parametrize(("image", "depth"), [
    (EncodedImage(encoding="raw", data=b"\0" * 10), None),
    (EncodedImage(encoding="jpeg", data=b"not a jpeg"), None),
    (EncodedImage(encoding="png", data=b"\x89PNG\r\n\x1a\n" + b"\0" * 20), None),
    (None, EncodedDepth(encoding="uint16_mm_zstd", data=b"garbage")),
    (None, EncodedDepth(encoding="float32", data=b"\0" * 12)),
])
def test_malformed_payloads_are_value_errors(image: EncodedImage | None, depth: EncodedDepth | None) -> None:
    with pytest.raises(ValueError):
        if image is not None:
            decode_rgb(image, K)
        else:
            assert depth is not None
            decode_depth(depth, K)


def test_zstd_that_inflates_past_the_frame_is_refused() -> None:
    import zstandard

    bomb = EncodedDepth(encoding="uint16_mm_zstd", data=zstandard.ZstdCompressor().compress(b"\0" * (1 << 24)))
    with pytest.raises(ValueError, match="needs"):
        decode_depth(bomb, K)
