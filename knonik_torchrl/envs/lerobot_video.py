"""Camera streams of LeRobot v3 datasets: mp4 files written and read the way LeRobot does.

LeRobot 0.4.4 (``lerobot/datasets/video_utils.py``) encodes each episode of a camera
into its own mp4 with PyAV — ``libsvtav1``, ``yuv420p``, ``crf=30``, ``g=2`` (a key
frame every second frame), SVT-AV1 ``preset=12`` — from RGB frames that swscale turns
into limited-range BT.601 YUV, then appends the episode to the camera's current file by
stream copy (no re-encoding), so one file holds several episodes back to back. Each
episode's place in its file is its ``[from_timestamp, to_timestamp)`` in
``meta/episodes``, and frame ``k`` of the episode sits at ``from_timestamp +
timestamp[k]``. :func:`encode_episode_video` and :func:`concat_videos` write files
the same way; :func:`decode_frames` reads exactly the frames at given timestamps,
refusing any that lies further than ``tolerance_s`` from a decoded frame (LeRobot's
``tolerance_s`` is 1e-4 s too).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from fractions import Fraction
from typing import Any

import numpy as np

from knonik_torchrl.errors import CodecError, CorruptEpisodeError

__all__ = [
    "LEROBOT_CRF",
    "LEROBOT_GOP",
    "LEROBOT_PIX_FMT",
    "LEROBOT_SVTAV1_PRESET",
    "VCODECS",
    "check_frame_size",
    "codec_options",
    "concat_videos",
    "decode_frames",
    "decode_image",
    "encode_episode_video",
    "video_duration",
    "video_info",
]

#: LeRobot 0.4.4's defaults for recorded datasets (``LeRobotDataset.create`` /
#: ``encode_video_frames``): constant rate factor, GOP size, pixel format, SVT-AV1 preset.
LEROBOT_CRF = 30
LEROBOT_GOP = 2
LEROBOT_PIX_FMT = "yuv420p"
LEROBOT_SVTAV1_PRESET = 12

#: Encoders an export may use (LeRobot's software encoders; "h264" is libx264).
VCODECS = ("libsvtav1", "h264")


def _av() -> Any:
    import av

    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner at info level
    return av


def codec_options(
    vcodec: str, *, crf: int | None = LEROBOT_CRF, g: int | None = LEROBOT_GOP,
    preset: int | None = None,
) -> dict[str, str]:
    """The encoder options LeRobot passes for ``vcodec`` (its ``_get_codec_options``).

    Examples:
        >>> codec_options("libsvtav1")
        {'g': '2', 'crf': '30', 'preset': '12'}
        >>> codec_options("h264", crf=23)
        {'g': '2', 'crf': '23'}
    """
    if vcodec not in VCODECS:
        raise ValueError(f"vcodec {vcodec!r} is not supported; expected one of {list(VCODECS)}")
    options: dict[str, str] = {}
    if g is not None:
        options["g"] = str(g)
    if crf is not None:
        options["crf"] = str(crf)
    if vcodec == "libsvtav1":
        options["preset"] = str(LEROBOT_SVTAV1_PRESET if preset is None else preset)
    return options


def check_frame_size(vcodec: str, height: int, width: int, *, where: str) -> None:
    """Refuse a frame size the encoder cannot take (:data:`LEROBOT_PIX_FMT` 4:2:0 halves
    both sides, so they must be even); an export calls it on the schema's shape before
    it writes anything.

    Raises:
        CodecError: an odd height or width (names ``where``, the size and the fix).

    Examples:
        >>> check_frame_size("h264", 16, 32, where="cam")
        >>> check_frame_size("h264", 15, 32, where="cam")
        Traceback (most recent call last):
        ...
        knonik_torchrl.errors.CodecError: cam: h264 yuv420p needs even frame sizes, got 15x32; crop or pad the camera to an even size first
    """  # noqa: E501
    if height % 2 or width % 2:
        raise CodecError(
            f"{where}: {vcodec} {LEROBOT_PIX_FMT} needs even frame sizes, got "
            f"{height}x{width}; crop or pad the camera to an even size first"
        )


def encode_episode_video(
    frames: np.ndarray, path: str | os.PathLike[str], fps: int, *, vcodec: str = "libsvtav1",
    crf: int | None = LEROBOT_CRF, g: int | None = LEROBOT_GOP, preset: int | None = None,
    where: str | None = None,
) -> float:
    """Encode one episode's ``(T, H, W, 3)`` uint8 RGB frames into the mp4 ``path``.

    ``where`` names the frames in error messages (default: ``path``).

    Returns:
        The file's duration in seconds (``T / fps``), as LeRobot measures it.

    Raises:
        CodecError: odd frame sizes (4:2:0 needs even ones) or an encoder failure.
    """
    av = _av()
    where = where or repr(str(path))
    if frames.ndim != 4 or frames.shape[3] != 3 or frames.dtype != np.uint8 or not len(frames):
        raise CodecError(
            f"{where}: expected (T, H, W, 3) uint8 frames with T > 0, got "
            f"{frames.dtype} {frames.shape}"
        )
    height, width = int(frames.shape[1]), int(frames.shape[2])
    check_frame_size(vcodec, height, width, where=where)
    try:
        with av.open(str(path), "w") as out:
            stream = out.add_stream(vcodec, fps, options=codec_options(vcodec, crf=crf, g=g,
                                                                       preset=preset))
            stream.pix_fmt = LEROBOT_PIX_FMT
            stream.width, stream.height = width, height
            for image in frames:
                frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
                out.mux(stream.encode(frame))
            out.mux(stream.encode(None))
    except (av.FFmpegError, ValueError) as exc:
        raise CodecError(f"{where}: {vcodec} cannot encode {frames.shape}: {exc}") from None
    return video_duration(path)


def video_duration(path: str | os.PathLike[str]) -> float:
    """Duration in seconds of the first video stream (LeRobot's ``get_video_duration_in_s``)."""
    av = _av()
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        if stream.duration is not None:
            return float(stream.duration * stream.time_base)
        return float(container.duration / av.time_base)


def concat_videos(inputs: Sequence[str | os.PathLike[str]], output: str | os.PathLike[str]) -> None:
    """Append mp4 files of one encoder setting into ``output`` by stream copy.

    Each input's packets are shifted by the durations of the inputs before it, so the
    ``k``-th frame of input ``i`` plays at ``sum(durations[:i]) + k / fps`` — the
    ``from_timestamp`` arithmetic of LeRobot's ``concatenate_video_files``.
    """
    av = _av()
    with av.open(str(output), "w", options={"movflags": "faststart"}) as out:
        out_stream: Any = None
        offset = Fraction(0)  # seconds
        for path in inputs:
            with av.open(str(path)) as src:
                stream = src.streams.video[0]
                if out_stream is None:
                    out_stream = out.add_stream_from_template(template=stream, opaque=True)
                    out_stream.time_base = stream.time_base
                base = stream.time_base
                shift = int(offset / base)
                for packet in src.demux(stream):
                    if packet.dts is None:  # the demuxer's flush packet
                        continue
                    packet.pts = None if packet.pts is None else packet.pts + shift
                    packet.dts += shift
                    packet.stream = out_stream
                    out.mux(packet)
                offset += Fraction(stream.duration) * base


def video_info(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``info`` block LeRobot stores for a video feature (its ``get_video_info``)."""
    av = _av()
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        return {
            "video.height": int(stream.height),
            "video.width": int(stream.width),
            "video.codec": stream.codec.canonical_name,
            "video.pix_fmt": stream.pix_fmt,
            "video.is_depth_map": False,
            "video.fps": int(stream.base_rate),
            "video.channels": 3,
            "has_audio": bool(container.streams.audio),
        }


def _missing(path: str, key: str, target: float, near: float | None, tol: float) -> Exception:
    seen = "no frame decoded" if near is None else f"the nearest decoded frame is at {near:.6f} s"
    return CorruptEpisodeError(
        f"{path!r} ({key}): no frame within {tol:g} s of timestamp {target:.6f} s ({seen}); "
        "the episode's from_timestamp/timestamp columns do not match the video: fix the "
        "metadata, or pass a larger tolerance_s"
    )


def decode_frames(
    path: str | os.PathLike[str], timestamps: Sequence[float], *, shape: tuple[int, int, int],
    tolerance_s: float = 1e-4, key: str = "",
) -> np.ndarray:
    """The frames of ``path`` at ``timestamps`` (seconds in the file), ``(N, H, W, 3)`` uint8.

    Seeks to the key frame before the earliest timestamp, decodes forward and keeps, for
    each timestamp, the decoded frame within ``tolerance_s`` of it. ``shape`` is the
    ``(H, W, 3)`` the dataset declares; the output is allocated only once the first
    frame matched it.

    Raises:
        CorruptEpisodeError: a timestamp with no frame within ``tolerance_s``, or frames
            of another size than ``shape``.
    """
    av = _av()
    name = str(path)
    wanted = np.asarray(timestamps, dtype=np.float64)
    order = np.argsort(wanted, kind="stable")
    targets = wanted[order]
    out: np.ndarray | None = None
    j, last = 0, None
    try:
        with av.open(name) as container:
            stream = container.streams.video[0]
            base = stream.time_base
            if len(targets):
                container.seek(max(0, int(Fraction(targets[0]) / base)), stream=stream,
                               backward=True, any_frame=False)
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                t = float(frame.pts * base)
                if j < len(targets) and targets[j] < t - tolerance_s:
                    raise _missing(name, key, float(targets[j]), t if last is None else last,
                                   tolerance_s)
                if j < len(targets) and abs(t - targets[j]) <= tolerance_s:
                    if (frame.height, frame.width, 3) != tuple(shape):
                        raise CorruptEpisodeError(
                            f"{name!r} ({key}): frames are {frame.height}x{frame.width}, "
                            f"the dataset's info.json declares shape {list(shape)}; fix the "
                            "feature's shape in meta/info.json"
                        )
                    if out is None:
                        out = np.empty((len(targets), *shape), dtype=np.uint8)
                    image = frame.to_ndarray(format="rgb24")
                    while j < len(targets) and abs(t - targets[j]) <= tolerance_s:
                        out[order[j]] = image
                        j += 1
                last = t
                if j == len(targets):
                    break
    except av.FFmpegError as exc:
        raise CorruptEpisodeError(f"{name!r} ({key}): cannot decode the video: {exc}") from None
    if j < len(targets):
        raise _missing(name, key, float(targets[j]), last, tolerance_s)
    return out if out is not None else np.empty((0, *shape), dtype=np.uint8)


def decode_image(data: bytes, *, where: str) -> np.ndarray:
    """One PNG or JPEG image (a LeRobot ``image`` feature's bytes) as ``(H, W, 3)`` uint8."""
    av = _av()
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        codec = "png"
    elif data[:2] == b"\xff\xd8":
        codec = "mjpeg"
    else:
        raise CorruptEpisodeError(
            f"{where}: image bytes start with {data[:8]!r}; expected a PNG or JPEG image"
        )
    try:
        context = av.CodecContext.create(codec, "r")
        frames = [*context.decode(av.Packet(data)), *context.decode(None)]
    except av.FFmpegError as exc:
        raise CorruptEpisodeError(f"{where}: cannot decode the {codec} image: {exc}") from None
    if len(frames) != 1:
        raise CorruptEpisodeError(f"{where}: expected one image, decoded {len(frames)}")
    return frames[0].to_ndarray(format="rgb24")
