"""Video codecs over ``(T, H, W, 3)`` uint8 streams (and gray/16-bit planes for FFV1).

Encoded with PyAV codec contexts directly, without a container: the blob is a small
header (frame count, coded size, decoder extradata) followed by the raw packets and
their sizes. Frames with odd sizes are padded to even by repeating the last row/column
and cropped on decode. Decoding writes each frame into one preallocated ``(T, H, W, C)``
output as the decoder produces it (colour transforms through small reused scratch
buffers), so a decode holds about one output plus a few frames. Encoders and decoders
run with one thread per stream, so throughput scales with processes, and PyAV releases
the GIL while coding.

Lossless codecs: :class:`YCOCGX264` (reversible YCoCg-R colour transform into 10-bit
4:4:4 planes + x264 qp 0), :class:`X264RGB` (x264 qp 0 on G,B,R planes) and
:class:`FFV1`. Lossy: :class:`X264`, :class:`X265`, :class:`SVTAV1` with CRF and pixel
format. ``x264`` in ``yuv444p`` at qp 0 is *not* exact for RGB input (the RGB->YUV
conversion rounds), so those codecs report ``lossless = False`` whatever their settings.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from fractions import Fraction
from typing import Any, ClassVar

import numpy as np

from knonik_torchrl.errors import CodecError
from knonik_torchrl.format.codecs.base import Codec, register_codec
from knonik_torchrl.format.spec import ArraySpec

__all__ = [
    "YCOCGX264",
    "X264RGB",
    "FFV1",
    "X264",
    "X265",
    "SVTAV1",
    "ycocg_r_forward",
    "ycocg_r_inverse",
]

_HEADER = struct.Struct(
    "<2sBBIHHII"
)  # magic, version, flags, frames, width, height, extradata, packets
_MAGIC = b"KV"
_BT601 = 5  # av.video.reformatter.Colorspace.ITU601


def ycocg_r_forward(rgb: np.ndarray) -> np.ndarray:
    """Reversible YCoCg-R: ``(..., 3)`` uint8 -> ``(3, ...)`` uint16 planes (Y, Co+256, Cg+256).

    Examples:
        >>> x = np.array([[0, 0, 0], [255, 0, 255], [12, 200, 90]], dtype=np.uint8)
        >>> np.array_equal(ycocg_r_inverse(ycocg_r_forward(x)), x)
        True
    """
    r, g, b = (rgb[..., i].astype(np.int16) for i in range(3))
    co = r - b
    t = b + (co >> 1)
    cg = g - t
    y = t + (cg >> 1)
    return np.stack([y, co + 256, cg + 256]).astype(np.uint16)


def ycocg_r_inverse(
    planes: np.ndarray, *, chunk: int = 4, out: np.ndarray | None = None
) -> np.ndarray:
    """Inverse of :func:`ycocg_r_forward`: ``(3, ...)`` planes -> ``(..., 3)`` uint8.

    Works ``chunk`` frames at a time on int16 scratch buffers that stay in cache (about
    25 us per 128x128 frame on one core), writing into ``out`` (``(..., 3)`` uint8,
    allocated if ``None``). ``planes`` is left unchanged.
    """
    planes = np.asarray(planes)
    lead = planes.shape[1:]
    flat = planes.reshape(3, lead[0] if len(lead) > 1 else 1, -1)
    if out is None:
        out = np.empty((*lead, 3), dtype=np.uint8)
    dst = out.reshape(flat.shape[1], flat.shape[2], 3)
    scratch = _InverseScratch(chunk, flat.shape[2])
    for s in range(0, flat.shape[1], chunk):
        scratch.apply(flat[:, s : s + chunk], dst[s : s + chunk])
    return out


class _InverseScratch:
    """Reusable int16 buffers for the inverse YCoCg-R of up to ``frames`` frames."""

    def __init__(self, frames: int, pixels: int) -> None:
        self.planes = np.empty((3, frames, pixels), dtype=np.int16)
        self.tmp = np.empty((frames, pixels), dtype=np.int16)

    def apply(self, block: np.ndarray, dst: np.ndarray) -> None:
        """``block``: ``(3, k, pixels)`` Y, Co+256, Cg+256 planes; ``dst``: ``(k, pixels, 3)``."""
        np.copyto(self.planes[:, : block.shape[1]], block, casting="unsafe")  # fits int16
        self.run(block.shape[1], dst)

    def run(self, k: int, dst: np.ndarray) -> None:
        """Inverse transform of the first ``k`` frames of :attr:`planes` into ``dst``."""
        planes, t = self.planes[:, :k], self.tmp[:k]
        y, co, cg = planes
        co -= 256
        cg -= 256
        np.right_shift(cg, 1, out=t)
        np.subtract(y, t, out=t)  # t = y - (cg >> 1)
        cg += t  # g
        np.right_shift(co, 1, out=y)
        t -= y  # b
        co += t  # r
        dst[..., 0], dst[..., 1], dst[..., 2] = co, cg, t


# Pixels a decoder may allocate per frame beyond the declared coded size: FFmpeg checks
# the frame's width aligned to its stride alignment (up to 64) against ``max_pixels``.
_PIXEL_SLACK = 128


def _av() -> Any:
    try:
        import av
    except ImportError as exc:  # pragma: no cover - av is a dependency
        raise CodecError(f"video codecs need PyAV (pip install av): {exc}") from None
    return av


def _pad_even(array: np.ndarray) -> np.ndarray:
    h, w = array.shape[1], array.shape[2]
    ph, pw = h % 2, w % 2
    if not (ph or pw):
        return array
    pad = [(0, 0), (0, ph), (0, pw)] + [(0, 0)] * (array.ndim - 3)
    return np.pad(array, pad, mode="edge")


def _plane(
    frame: Any, index: int, dtype: type, height: int, width: int, channels: int = 1
) -> np.ndarray:
    plane = frame.planes[index]
    item = np.dtype(dtype).itemsize * channels
    buf: np.ndarray = np.frombuffer(memoryview(plane), dtype=dtype)
    buf = (
        buf.reshape(height, plane.line_size // item, channels)
        if channels > 1
        else buf.reshape(height, plane.line_size // item)
    )
    return buf[:, :width]


def _set_plane(frame: Any, index: int, data: np.ndarray) -> None:
    plane = frame.planes[index]
    height = data.shape[0]
    row = data.reshape(height, -1).view(np.uint8)
    if row.shape[1] != plane.line_size:
        padded = np.zeros((height, plane.line_size), dtype=np.uint8)
        padded[:, : row.shape[1]] = row
        row = padded
    plane.update(np.ascontiguousarray(row).tobytes())


# bytes per pixel of each pixel format the video codecs decode to (8 when not listed)
_BYTES_PER_PIXEL = {
    "yuv420p": 1.5,
    "yuv444p": 3.0,
    "yuv444p10le": 6.0,
    "gbrp": 3.0,
    "rgb24": 3.0,
    "bgr0": 4.0,
    "gray": 1.0,
    "gray16le": 2.0,
}


class _Video(Codec):
    """Shared encode/decode loop; subclasses convert between arrays and frames."""

    kind: ClassVar[str] = "array_to_bytes"
    encoder: ClassVar[str]
    decoder: ClassVar[str]
    needs_size: ClassVar[bool] = False  # decoder must be told width/height (FFV1)
    # Frames a decoder holds at once: H.264/HEVC keep up to 16 reference frames, plus
    # the frame being decoded and the one being handed out (intra codecs: 2).
    frames_held: ClassVar[int] = 18
    # A decoder context's own tables and buffers, whatever the frame size (measured here:
    # h264/hevc well under 1 MiB; FFV1's per-slice range-coder contexts about 2.3 MiB).
    context_bytes: ClassVar[int] = 1 << 20

    def accepts(self, spec: ArraySpec) -> str | None:
        if spec.dtype != "uint8" or len(spec.shape) != 4 or spec.shape[3] != 3:
            return f"expected (T, H, W, 3) uint8 frames, got {spec}"
        return None

    def decodes(self, spec: ArraySpec) -> str | None:
        """``None`` if a blob of this codec can decode into ``spec``, else the reason.

        :meth:`accepts` without the encoder-only limits (e.g. a smallest frame size).
        """
        return _Video.accepts(self, spec)

    def decode_workspace(self, spec: ArraySpec) -> int:
        """The decoder's frames (``frames_held``, padded by 32 pixels a side), its context
        and our conversion scratch.

        An upper bound: for 30 frames of 128x128, measured beyond the blob and the output
        (peak RSS) against this bound: YCoCg-R x264 3.1 vs 4.9 MiB, x264 1.1 vs 3.0 MiB,
        FFV1 2.3 vs 3.4 MiB (``tests/test_format_codecs.py`` checks it).
        """
        height, width = int(spec.shape[1]), int(spec.shape[2])
        padded = (height + 64) * (width + 64)
        per_pixel = _BYTES_PER_PIXEL.get(self.pix_fmt(spec), 8.0)
        frames = int(self.frames_held * padded * per_pixel)
        return self.context_bytes + frames + height * width * 3 * 2

    # -- hooks --------------------------------------------------------------
    def pix_fmt(self, spec: ArraySpec) -> str:
        raise NotImplementedError

    def options(self) -> dict[str, str]:
        return {}

    def gop_size(self, frames: int) -> int | None:
        """Frames per key frame for a stream of ``frames`` frames (``None``: the encoder's
        default, e.g. 12 for FFV1, 250 for x264)."""
        return None

    def to_frames(self, array: np.ndarray, pix_fmt: str) -> list[Any]:
        raise NotImplementedError

    def frame_writer(self, out: np.ndarray, height: int, width: int) -> _FrameWriter:
        """An object whose ``write(t, frame)`` stores decoded frame ``t`` into ``out``.

        ``out`` has the shape of the original stream; ``height``/``width`` are the coded
        (even) sizes, so writers crop as they copy.
        """
        raise NotImplementedError

    def color_range(self) -> int | None:
        return None

    def fallback_options(self, options: dict[str, str]) -> dict[str, str] | None:
        """Options to retry with when the encoder refuses ``options`` for a frame size
        (``None``: none; the error stands). The bitstream records what was used."""
        return None

    def _encode_frames(
        self, padded: np.ndarray, pix_fmt: str, options: dict[str, str]
    ) -> tuple[list[bytes], bytes]:
        """``(packets, extradata)`` of ``padded`` encoded with ``options``."""
        av = _av()
        height, width = padded.shape[1], padded.shape[2]
        cc = av.CodecContext.create(self.encoder, "w")
        cc.width, cc.height, cc.pix_fmt = width, height, pix_fmt
        cc.time_base = Fraction(1, 20)
        cc.framerate = Fraction(20, 1)
        cc.thread_count = 1
        if self.color_range() is not None:
            cc.color_range = self.color_range()
        gop = self.gop_size(len(padded))
        if gop is not None:
            cc.gop_size = gop
        cc.options = options
        packets: list[bytes] = []
        for i, frame in enumerate(self.to_frames(padded, pix_fmt)):
            frame.pts = i
            packets.extend(bytes(p) for p in cc.encode(frame))
        packets.extend(bytes(p) for p in cc.encode(None))
        return packets, bytes(cc.extradata or b"")

    # -- codec --------------------------------------------------------------
    def encode(self, data: np.ndarray) -> bytes:
        av = _av()
        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner at info level
        spec = ArraySpec.of(data)
        padded = _pad_even(data)
        height, width = padded.shape[1], padded.shape[2]
        pix_fmt = self.pix_fmt(spec)
        options = self.options()
        try:
            try:
                packets, extradata = self._encode_frames(padded, pix_fmt, options)
            except av.FFmpegError:
                fallback = self.fallback_options(options)
                if fallback is None:
                    raise
                packets, extradata = self._encode_frames(padded, pix_fmt, fallback)
        except (av.FFmpegError, ValueError) as exc:
            raise CodecError(
                f"codec {self.name!r} ({self.encoder}): cannot encode {spec}: {exc}"
            ) from None
        header = _HEADER.pack(_MAGIC, 1, 0, len(data), width, height, len(extradata), len(packets))
        sizes = np.array([len(p) for p in packets], dtype="<u4").tobytes()
        return b"".join([header, extradata, sizes, *packets])

    def decode(self, data: bytes, spec: ArraySpec) -> np.ndarray:
        av = _av()
        view = memoryview(data)
        try:
            magic, version, _, frames, width, height, n_extra, n_packets = _HEADER.unpack_from(view)
        except struct.error:
            raise CodecError(
                f"codec {self.name!r}: blob of {len(data)} bytes is too short"
            ) from None
        if magic != _MAGIC or version != 1:
            raise CodecError(
                f"codec {self.name!r}: not a video blob (magic {bytes(magic)!r}, version {version})"
            )
        reason = self.decodes(spec)
        if reason is not None:
            raise CodecError(f"codec {self.name!r}: cannot decode into {spec}: {reason}")
        coded = (spec.shape[2] + spec.shape[2] % 2, spec.shape[1] + spec.shape[1] % 2)
        if (width, height) != coded:
            raise CodecError(
                f"codec {self.name!r}: blob holds {width}x{height} frames, expected "
                f"{coded[0]}x{coded[1]} for {spec}"
            )
        pos = _HEADER.size
        extradata = bytes(view[pos : pos + n_extra])
        pos += n_extra
        sizes = np.frombuffer(view[pos : pos + 4 * n_packets], dtype="<u4")
        pos += 4 * n_packets
        if len(sizes) != n_packets or pos + int(sizes.sum()) != len(view):
            raise CodecError(
                f"codec {self.name!r}: packet table does not match blob size {len(data)}"
            )
        if frames != spec.shape[0]:
            raise CodecError(
                f"codec {self.name!r}: blob holds {frames} frames, expected {spec.shape[0]}"
            )
        # Only now, with the blob's sizes checked against ``spec``, allocate the output.
        out = np.empty(spec.shape, dtype=spec.np_dtype)
        writer = self.frame_writer(out, height, width)
        count = 0
        try:
            dc = av.CodecContext.create(self.decoder, "r")
            dc.thread_count = 1
            # The bitstream sets the frame size, not our header: the decoder refuses
            # frames larger than the declared size before allocating them.
            dc.options = {"max_pixels": str((width + _PIXEL_SLACK) * (height + _PIXEL_SLACK))}
            if self.needs_size:
                dc.width, dc.height = width, height
            if extradata:
                dc.extradata = extradata
            # Each frame goes straight into ``out`` and is dropped, so the decoder's
            # buffer pool recycles it: peak memory is the output plus a few frames.
            for size in [*sizes, None]:
                if size is None:
                    decoded = dc.decode(None)
                else:
                    decoded = dc.decode(av.Packet(bytes(view[pos : pos + int(size)])))
                    pos += int(size)
                for frame in decoded:
                    if count == frames:
                        raise CodecError(
                            f"codec {self.name!r}: blob holds more than the {frames} frames "
                            "it declares"
                        )
                    reason = writer.check(frame)
                    if reason is not None:
                        raise CodecError(f"codec {self.name!r} ({self.decoder}): {reason}")
                    writer.write(count, frame)
                    count += 1
                del decoded
            writer.flush()
        except (av.FFmpegError, ValueError, TypeError, IndexError) as exc:
            raise CodecError(
                f"codec {self.name!r} ({self.decoder}): cannot decode: {exc}"
            ) from None
        if count != frames:
            raise CodecError(f"codec {self.name!r}: decoded {count} frames, expected {frames}")
        return out


class _FrameWriter:
    """Copies decoded frames into a preallocated output, cropping odd sizes."""

    #: pixel formats :meth:`write` reads planes of directly (empty: any, converted)
    formats: tuple[str, ...] = ()

    def __init__(self, out: np.ndarray, height: int, width: int) -> None:
        self.out = out
        self.height, self.width = height, width  # coded (even) size
        self.h, self.w = out.shape[1], out.shape[2]  # output size

    def check(self, frame: Any) -> str | None:
        """``None`` if :meth:`write` can take ``frame`` (the declared size and a pixel
        format it reads), else the reason."""
        if (frame.width, frame.height) != (self.width, self.height):
            return (
                f"decoded a {frame.width}x{frame.height} frame, the blob declares "
                f"{self.width}x{self.height}"
            )
        if self.formats and frame.format.name not in self.formats:
            return f"decoded a {frame.format.name} frame, expected {' or '.join(self.formats)}"
        return None

    def write(self, t: int, frame: Any) -> None:
        raise NotImplementedError

    def flush(self) -> None:
        """Called once after the last frame."""


class _YCoCgWriter(_FrameWriter):
    """10-bit Y, Co, Cg planes -> RGB, inverse YCoCg-R every ``chunk`` frames."""

    chunk = 4
    formats = ("yuv444p10le",)

    def __init__(self, out: np.ndarray, height: int, width: int) -> None:
        super().__init__(out, height, width)
        self.scratch = _InverseScratch(self.chunk, self.h * self.w)
        self.start, self.pending = 0, 0

    def write(self, t: int, frame: Any) -> None:
        if self.pending == self.chunk:
            self.flush()
        if self.pending == 0:
            self.start = t
        planes = self.scratch.planes[:, self.pending].reshape(3, self.h, self.w)
        for c in range(3):
            plane = _plane(frame, c, np.uint16, self.height, self.width)
            np.copyto(planes[c], plane[: self.h, : self.w], casting="unsafe")  # <= 1023
        self.pending += 1

    def flush(self) -> None:
        if self.pending:
            k, s = self.pending, self.start
            self.scratch.run(k, self.out[s : s + k].reshape(k, self.h * self.w, 3))
            self.pending = 0


class _GBRPWriter(_FrameWriter):
    """x264rgb: G, B, R planes (or anything swscale turns into rgb24)."""

    def write(self, t: int, frame: Any) -> None:
        dst = self.out[t]
        if frame.format.name != "gbrp":
            dst[...] = frame.to_ndarray(format="rgb24")[: self.h, : self.w]
            return
        for c, rgb in ((0, 1), (1, 2), (2, 0)):  # planes are G, B, R
            dst[:, :, rgb] = _plane(frame, c, np.uint8, self.height, self.width)[: self.h, : self.w]


class _BGR0Writer(_FrameWriter):
    formats = ("bgr0",)

    def write(self, t: int, frame: Any) -> None:
        bgr0 = _plane(frame, 0, np.uint8, self.height, self.width, channels=4)
        self.out[t] = bgr0[: self.h, : self.w, 2::-1]


class _GrayWriter(_FrameWriter):
    """One gray8 / gray16le plane per frame into ``(T, H, W)``."""

    def __init__(self, out: np.ndarray, height: int, width: int) -> None:
        super().__init__(out, height, width)
        self.formats = ("gray",) if out.dtype == np.uint8 else ("gray16le",)

    def write(self, t: int, frame: Any) -> None:
        plane = _plane(frame, 0, self.out.dtype.type, self.height, self.width)
        self.out[t] = plane[: self.h, : self.w]


class _RGBWriter(_FrameWriter):
    """YUV -> rgb24 through swscale (one thread, BT.601), then into ``out``."""

    def __init__(self, out: np.ndarray, height: int, width: int, color_range: int | None) -> None:
        from av.video.reformatter import VideoReformatter

        super().__init__(out, height, width)
        self.reformatter = VideoReformatter()
        self.color_range = color_range

    def write(self, t: int, frame: Any) -> None:
        rgb = self.reformatter.reformat(
            frame,
            format="rgb24",
            src_colorspace=_BT601,
            dst_colorspace=_BT601,
            src_color_range=self.color_range,
            dst_color_range=2,
            threads=1,
        )
        self.out[t] = _plane(rgb, 0, np.uint8, self.height, self.width, channels=3)[
            : self.h, : self.w
        ]


@register_codec
@dataclass(frozen=True)
class YCOCGX264(_Video):
    """Bit-exact: YCoCg-R (Y 8-bit, Co/Cg 9-bit) in 10-bit 4:4:4 planes, x264 at qp 0."""

    name: ClassVar[str] = "ycocg_x264"
    encoder: ClassVar[str] = "libx264"
    decoder: ClassVar[str] = "h264"
    preset: str = "veryslow"

    def pix_fmt(self, spec: ArraySpec) -> str:
        return "yuv444p10le"

    def options(self) -> dict[str, str]:
        return {"qp": "0", "preset": self.preset}

    def __post_init__(self) -> None:
        _check_settings(self, choices={"preset": _X26X_PRESETS})

    def to_frames(self, array: np.ndarray, pix_fmt: str) -> list[Any]:
        av = _av()
        planes = ycocg_r_forward(array)  # (3, T, H, W)
        frames = []
        for t in range(array.shape[0]):
            frame = av.VideoFrame(array.shape[2], array.shape[1], pix_fmt)
            for c in range(3):
                _set_plane(frame, c, planes[c, t])
            frames.append(frame)
        return frames

    def frame_writer(self, out: np.ndarray, height: int, width: int) -> _FrameWriter:
        return _YCoCgWriter(out, height, width)


@register_codec
@dataclass(frozen=True)
class X264RGB(_Video):
    """libx264rgb on G,B,R planes; bit-exact at ``qp=0`` (the default)."""

    name: ClassVar[str] = "x264rgb"
    encoder: ClassVar[str] = "libx264rgb"
    decoder: ClassVar[str] = "h264"
    qp: int = 0
    preset: str = "veryslow"

    @property
    def lossless(self) -> bool:
        return self.qp == 0

    def pix_fmt(self, spec: ArraySpec) -> str:
        return "rgb24"

    def options(self) -> dict[str, str]:
        return {"qp": str(self.qp), "preset": self.preset}

    def __post_init__(self) -> None:
        _check_settings(self, choices={"preset": _X26X_PRESETS}, ranges={"qp": (0, 51)},
                        integers=("qp",))

    def to_frames(self, array: np.ndarray, pix_fmt: str) -> list[Any]:
        av = _av()
        return [av.VideoFrame.from_ndarray(np.ascontiguousarray(a), format="rgb24") for a in array]

    def frame_writer(self, out: np.ndarray, height: int, width: int) -> _FrameWriter:
        return _GBRPWriter(out, height, width)


_FFV1_CODERS = ("range_def", "range_tab")
#: libx264/libx265 speed presets
_X26X_PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow",
                 "slower", "veryslow", "placebo")
_X264_TUNES = ("", "film", "animation", "grain", "stillimage", "psnr", "ssim", "fastdecode",
               "zerolatency")
_X265_TUNES = ("", "psnr", "ssim", "grain", "zerolatency", "fastdecode", "animation")
_YUV_FORMATS = ("yuv444p", "yuv420p", "yuv444p10le", "yuv420p10le")


def _check_settings(codec: Any, *, choices: Mapping[str, tuple[Any, ...]] | None = None,
                    ranges: Mapping[str, tuple[float, float]] | None = None,
                    integers: tuple[str, ...] = ()) -> None:
    """Refuse a codec setting outside its choices or range, when the codec is built (it
    failed at the first encode, after a dataset recording it had been created, or was
    clamped by the encoder while the header recorded the value asked for)."""
    for field_name, allowed in (choices or {}).items():
        value = getattr(codec, field_name)
        if value not in allowed:
            raise CodecError(
                f"codec {codec.name!r}: {field_name} must be one of {list(allowed)}, got "
                f"{value!r}")
    for field_name, (low, high) in (ranges or {}).items():
        value = getattr(codec, field_name)
        whole = field_name in integers
        kinds = (int,) if whole else (int, float)
        if isinstance(value, bool) or not isinstance(value, kinds) or not low <= value <= high:
            kind = "an integer" if whole else "a number"
            raise CodecError(
                f"codec {codec.name!r}: {field_name} must be {kind} in [{low:g}, {high:g}], "
                f"got {value!r}")




@register_codec
@dataclass(frozen=True)
class FFV1(_Video):
    """FFV1 (intra, range coder): bit-exact RGB (as bgr0), gray8 and gray16 planes.

    FFV1 predicts each pixel from its neighbours only, but its adaptive context states
    carry from frame to frame until the next key frame. ``gop`` is the frames per key
    frame (``0``: only the first frame), ``slices`` the slices per frame (each restarts
    the states; ``0``: the encoder's choice) and ``coder`` the range coder's state table.
    The defaults (one key frame, one slice, ``range_tab``) store LIBERO-Object 128x128
    cameras smaller than the settings used before (``gop=12``, the encoder's 4 slices,
    ``range_def``): on 5 held-out episodes eye-in-hand 9.4%, agentview 18.0% (a camera's
    luma as a gray8 plane: 11%), and encode and decode no slower. The settings live in the
    bitstream, so every FFV1 blob decodes whatever its recorded configuration; defaults
    are left out of the JSON (``ffv1(level=3)`` as before).

    Examples:
        >>> FFV1().to_json()
        {'name': 'ffv1', 'configuration': {'level': 3}}
        >>> str(FFV1(gop=12, slices=0, coder="range_def"))
        'ffv1(level=3,gop=12,slices=0,coder=range_def)'
    """

    name: ClassVar[str] = "ffv1"
    encoder: ClassVar[str] = "ffv1"
    decoder: ClassVar[str] = "ffv1"
    needs_size: ClassVar[bool] = True
    frames_held: ClassVar[int] = 2  # no reference frames: only context states carry over
    context_bytes: ClassVar[int] = 3 << 20
    level: int = 3
    gop: int = 0
    slices: int = 1
    coder: str = "range_tab"

    def __post_init__(self) -> None:
        _check_settings(self, choices={"level": (0, 1, 3)})
        for field_name in ("gop", "slices"):
            value = getattr(self, field_name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise CodecError(
                    f"codec 'ffv1': {field_name} must be an integer >= 0, got {value!r}"
                )
        if self.coder not in _FFV1_CODERS:
            raise CodecError(
                f"codec 'ffv1': coder must be one of {list(_FFV1_CODERS)}, got {self.coder!r}"
            )

    def to_json(self) -> dict[str, Any]:
        out = super().to_json()
        config = out["configuration"]
        for field_name in ("gop", "slices", "coder"):
            if config[field_name] == getattr(FFV1, field_name):
                del config[field_name]
        return out

    def accepts(self, spec: ArraySpec) -> str | None:
        shape = spec.shape
        if spec.dtype == "uint8" and len(shape) == 4 and shape[3] == 3:
            return None
        if spec.dtype in ("uint8", "uint16") and (
            len(shape) == 3 or (len(shape) == 4 and shape[3] == 1)
        ):
            return None
        return f"expected (T, H, W, 3) uint8 or (T, H, W[, 1]) uint8/uint16, got {spec}"

    def decodes(self, spec: ArraySpec) -> str | None:
        return self.accepts(spec)

    def pix_fmt(self, spec: ArraySpec) -> str:
        if len(spec.shape) == 4 and spec.shape[3] == 3:
            return "bgr0"
        return "gray" if spec.dtype == "uint8" else "gray16le"

    def options(self) -> dict[str, str]:
        opts = {"level": str(self.level), "coder": self.coder, "context": "1", "slicecrc": "0"}
        return {**opts, "slices": str(self.slices)} if self.slices else opts

    def fallback_options(self, options: dict[str, str]) -> dict[str, str] | None:
        """FFmpeg's FFV1 encoder takes only some slice counts per frame size (frames over
        352x288 need 4 or more): a refused count becomes the encoder's choice."""
        if "slices" not in options:
            return None
        return {k: v for k, v in options.items() if k != "slices"}

    def gop_size(self, frames: int) -> int:
        return self.gop or max(frames, 1)

    def to_frames(self, array: np.ndarray, pix_fmt: str) -> list[Any]:
        av = _av()
        frames = []
        for image in array:
            if pix_fmt == "bgr0":
                bgr0 = np.zeros((*image.shape[:2], 4), dtype=np.uint8)
                bgr0[..., 0], bgr0[..., 1], bgr0[..., 2] = (
                    image[..., 2],
                    image[..., 1],
                    image[..., 0],
                )
                frame = av.VideoFrame(image.shape[1], image.shape[0], "bgr0")
                _set_plane(frame, 0, bgr0)
            else:
                frame = av.VideoFrame.from_ndarray(
                    np.ascontiguousarray(image.reshape(image.shape[:2])), format=pix_fmt
                )
            frames.append(frame)
        return frames

    def frame_writer(self, out: np.ndarray, height: int, width: int) -> _FrameWriter:
        if out.ndim == 4 and out.shape[3] == 3:
            return _BGR0Writer(out, height, width)
        return _GrayWriter(out.reshape(out.shape[:3]), height, width)


class _LossyVideo(_Video):
    """RGB <-> YUV through swscale (one thread), BT.601, full range unless ``full_range=False``."""

    full_range: bool
    label: ClassVar[str] = ""
    min_size: ClassVar[int] = 0  # smallest height/width the encoder handles safely

    @property
    def lossless(self) -> bool:
        return False

    def accepts(self, spec: ArraySpec) -> str | None:
        reason = super().accepts(spec)
        if reason is None and min(spec.shape[1:3]) < self.min_size:
            size = self.min_size
            got = f"{spec.shape[1]}x{spec.shape[2]}"
            return f"{self.label} needs frames of at least {size}x{size}, got {got}"
        return reason

    def color_range(self) -> int | None:
        from av.video.reformatter import ColorRange

        return int(ColorRange.JPEG if self.full_range else ColorRange.MPEG)

    def to_frames(self, array: np.ndarray, pix_fmt: str) -> list[Any]:
        av = _av()
        from av.video.reformatter import VideoReformatter

        reformatter = VideoReformatter()
        frames = []
        for image in array:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            frames.append(
                reformatter.reformat(
                    frame,
                    format=pix_fmt,
                    src_colorspace=_BT601,
                    dst_colorspace=_BT601,
                    src_color_range=2,
                    dst_color_range=self.color_range(),
                    threads=1,
                )
            )
        return frames

    def frame_writer(self, out: np.ndarray, height: int, width: int) -> _FrameWriter:
        return _RGBWriter(out, height, width, self.color_range())


@register_codec
@dataclass(frozen=True)
class X264(_LossyVideo):
    """Lossy H.264 (libx264) with ``crf`` and ``pix_fmt`` ``yuv444p``, ``yuv420p`` or their
    10-bit forms (``yuv444p10le``, ``yuv420p10le``).

    ``tune="psnr"`` turns off psycho-visual tuning: about 0.7 dB more PSNR at equal size
    on LIBERO frames (at a higher ``crf`` for the same size). 10-bit coding of the 8-bit
    frames (a finer RGB->YUV conversion, more precise prediction) saves 3-6% at equal
    PSNR there. ``params`` passes ``x264-params`` (``"qcomp=0.5:chroma-qp-offset=-2"``);
    it is left out of the JSON when empty, so chains without it serialise as before.

    Examples:
        >>> X264(params="qcomp=0.5").options()["x264-params"]
        'qcomp=0.5'
        >>> "params" in X264().to_json()["configuration"]
        False
    """

    name: ClassVar[str] = "x264"
    encoder: ClassVar[str] = "libx264"
    decoder: ClassVar[str] = "h264"
    crf: float = 18.0
    pix_fmt_name: str = "yuv444p"
    preset: str = "slow"
    full_range: bool = True
    tune: str = ""
    params: str = ""

    def __post_init__(self) -> None:
        _check_settings(self, choices={"pix_fmt_name": _YUV_FORMATS, "preset": _X26X_PRESETS,
                                       "tune": _X264_TUNES}, ranges={"crf": (0, 51)})

    def pix_fmt(self, spec: ArraySpec) -> str:
        return self.pix_fmt_name

    def options(self) -> dict[str, str]:
        opts = {"crf": str(self.crf), "preset": self.preset}
        if self.tune:
            opts["tune"] = self.tune
        return {**opts, "x264-params": self.params} if self.params else opts

    def to_json(self) -> dict[str, Any]:
        out = super().to_json()
        if not self.params:
            del out["configuration"]["params"]
        return out


@register_codec
@dataclass(frozen=True)
class X265(_LossyVideo):
    """Lossy HEVC (libx265) with ``crf`` and ``pix_fmt``; frames at least 64x64.

    (libx265 corrupts its heap on some small frame sizes such as 18x36, so smaller
    streams are refused and a preset falls through to its next candidate.)
    """

    name: ClassVar[str] = "x265"
    encoder: ClassVar[str] = "libx265"
    decoder: ClassVar[str] = "hevc"
    label: ClassVar[str] = "x265"
    min_size: ClassVar[int] = 64
    crf: float = 20.0
    pix_fmt_name: str = "yuv444p"
    preset: str = "slow"
    full_range: bool = True
    tune: str = ""

    def __post_init__(self) -> None:
        _check_settings(self, choices={"pix_fmt_name": _YUV_FORMATS, "preset": _X26X_PRESETS,
                                       "tune": _X265_TUNES}, ranges={"crf": (0, 51)})

    def pix_fmt(self, spec: ArraySpec) -> str:
        return self.pix_fmt_name

    def options(self) -> dict[str, str]:
        return {
            **({"tune": self.tune} if self.tune else {}),
            "crf": str(self.crf),
            "preset": self.preset,
            "x265-params": "log-level=error:pools=1:frame-threads=1",
        }


@register_codec
@dataclass(frozen=True)
class SVTAV1(_LossyVideo):
    """Lossy AV1 (libsvtav1 encoder, libdav1d decoder), 4:2:0; frames at least 64x64."""

    name: ClassVar[str] = "svtav1"
    encoder: ClassVar[str] = "libsvtav1"
    decoder: ClassVar[str] = "libdav1d"
    label: ClassVar[str] = "SVT-AV1"
    min_size: ClassVar[int] = 64
    crf: int = 30
    preset: int = 6
    full_range: bool = True

    def __post_init__(self) -> None:
        _check_settings(self, ranges={"crf": (1, 63), "preset": (-2, 13)},
                        integers=("crf", "preset"))

    def pix_fmt(self, spec: ArraySpec) -> str:
        return "yuv420p"

    def options(self) -> dict[str, str]:
        return {"crf": str(self.crf), "preset": str(self.preset), "svtav1-params": "lp=1"}
