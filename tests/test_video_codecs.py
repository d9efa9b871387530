"""Video codec settings (format/codecs/video.py): FFV1's GOP, slices and coder table."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from knonik_torchrl.errors import CodecError
from knonik_torchrl.format import (
    ArraySpec,
    Dataset,
    DatasetWriter,
    Preset,
    StreamPolicy,
    read_episode_file,
)
from knonik_torchrl.format.codecs import (
    FFV1,
    SVTAV1,
    X264,
    X264RGB,
    X265,
    chain_from_json,
    decode_chain,
    encode_chain,
    get_codec,
)

# What FFV1 was before gop/slices/coder existed, and what its headers recorded.
LEGACY = FFV1(gop=12, slices=0, coder="range_def")
LEGACY_JSON = [{"name": "ffv1", "configuration": {"level": 3}}]


def _moving(t=24, h=24, w=32, seed=0, channels=3):
    """A textured scene panning by one pixel a frame, with a little sensor noise."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0 : w + t]
    texture = 25 * np.sin(1.7 * xx * yy / 40)
    waves = [np.sin(0.45 * xx + c) * np.cos(0.3 * yy - c) for c in range(channels)]
    scene = np.stack([128 + 60 * wave + texture for wave in waves], -1)
    frames = np.stack([scene[:, i : i + w] for i in range(t)])
    noisy = frames + rng.normal(0, 2, frames.shape)
    return np.clip(noisy, 0, 255).astype(np.uint8)


STREAMS = {
    "rgb": _moving(),
    "rgb-odd": _moving(t=7, h=17, w=21, seed=1),
    "gray": _moving(channels=1)[..., 0],
    "depth16": _moving(t=9, channels=1)[..., 0].astype(np.uint16) * 250 + 3,
}


@pytest.mark.parametrize("stream", list(STREAMS), ids=str)
@pytest.mark.parametrize(
    "codec",
    [FFV1(), LEGACY, FFV1(gop=5), FFV1(slices=4, coder="range_def"), FFV1(level=1)],
    ids=str,
)
def test_ffv1_settings_round_trip_exactly(codec, stream):
    frames = STREAMS[stream]
    data = encode_chain((codec,), frames)
    # decoded with the codec its header JSON names: the settings live in the bitstream
    chain = chain_from_json(json.loads(json.dumps([codec.to_json()])))
    assert chain == (codec,)
    back = decode_chain(chain, data, ArraySpec.of(frames))
    assert back.dtype == frames.dtype and np.array_equal(back, frames)


@pytest.mark.parametrize("stream", ["rgb", "gray", "depth16"], ids=str)
def test_ffv1_defaults_are_smaller_than_the_legacy_settings(stream):
    # context states kept across frames (one key frame, one slice) are the gain
    frames = STREAMS[stream]
    new, old = (len(encode_chain((c,), frames)) for c in (FFV1(), LEGACY))
    assert new < 0.97 * old, (new, old)
    assert len(encode_chain((FFV1(gop=1),), frames)) > new  # a key frame each frame costs


def test_legacy_settings_are_the_earlier_encoder_options():
    assert LEGACY.options() == {
        "level": "3", "coder": "range_def", "context": "1", "slicecrc": "0",
    }  # fmt: skip
    assert LEGACY.gop_size(200) == 12  # PyAV's default GOP, which the earlier encoder used
    assert FFV1().options()["slices"] == "1" and FFV1().gop_size(200) == 200
    assert FFV1(gop=8).gop_size(200) == 8 and FFV1().gop_size(0) == 1


def test_a_blob_of_the_earlier_encoder_decodes_from_its_recorded_chain():
    frames = STREAMS["rgb"]
    blob = encode_chain((LEGACY,), frames)
    chain = chain_from_json(LEGACY_JSON)  # what headers written before recorded
    assert chain == (FFV1(),)
    assert np.array_equal(decode_chain(chain, blob, ArraySpec.of(frames)), frames)


def test_ffv1_json_leaves_defaults_out():
    assert FFV1().to_json() == LEGACY_JSON[0]
    assert str(FFV1()) == "ffv1(level=3)"
    assert LEGACY.to_json()["configuration"] == {
        "level": 3, "gop": 12, "slices": 0, "coder": "range_def",
    }  # fmt: skip
    assert get_codec(LEGACY.to_json()) == LEGACY
    assert get_codec(FFV1(gop=5).to_json()) == FFV1(gop=5)


@pytest.mark.parametrize(
    ("config", "message"),
    [
        (
            {"coder": "golomb"},
            "codec 'ffv1': coder must be one of ['range_def', 'range_tab'], got 'golomb'",
        ),
        ({"gop": -1}, "codec 'ffv1': gop must be an integer >= 0, got -1"),
        ({"slices": "4"}, "codec 'ffv1': slices must be an integer >= 0, got '4'"),
        ({"gop": True}, "codec 'ffv1': gop must be an integer >= 0, got True"),
    ],
    ids=["coder", "negative-gop", "string-slices", "bool-gop"],
)
def test_ffv1_refuses_bad_settings(config, message):
    with pytest.raises(CodecError, match=re.escape(message)):
        get_codec({"name": "ffv1", "configuration": {"level": 3, **config}})


def test_episode_with_ffv1_reads_back_from_its_header(tmp_path):
    frames = STREAMS["rgb"]
    preset = Preset("ffv1-only", rgb=StreamPolicy(((FFV1(),),)))
    with DatasetWriter(tmp_path / "ds", preset=preset) as w:
        w.add_episode({"cam": frames, "t": np.arange(len(frames), dtype=np.int64)})
    ds = Dataset(tmp_path / "ds")
    header = ds.read_header(0)
    assert header.blobs["cam"].codecs == LEGACY_JSON  # same record as before
    assert np.array_equal(ds.read_episode(0)["cam"], frames)
    _, arrays = read_episode_file(tmp_path / "ds" / ds.episode(0).file)
    assert np.array_equal(arrays["cam"], frames)


@pytest.mark.parametrize("dtype, channels", [("uint16", None), ("uint8", None), ("uint8", 3)],
                         ids=["depth16", "gray8", "rgb"])
def test_ffv1_codes_frames_larger_than_352x288(dtype, channels):
    """FFmpeg's FFV1 encoder refuses one slice above 352x288 (ENOSYS): a 640x480 depth
    camera failed the -fast presets and fell back to zstd in lossless; the refused count
    now becomes the encoder's choice."""
    rng = np.random.default_rng(0)
    shape = (2, 480, 640) if channels is None else (2, 480, 640, channels)
    high = 4096 if dtype == "uint16" else 256
    frames = rng.integers(0, high, shape).astype(dtype)
    frames[:, :240] = frames[:, :1]  # some structure: the coder's contexts adapt
    codec = FFV1()
    assert np.array_equal(codec.decode(codec.encode(frames), ArraySpec.of(frames)), frames)


@pytest.mark.parametrize("make, named", [
    (lambda: X264(preset="fastest"), "codec 'x264': preset must be one of ['ultrafast'"),
    (lambda: X264(crf=100), "codec 'x264': crf must be a number in [0, 51], got 100"),
    (lambda: X264(pix_fmt_name="gray"), "codec 'x264': pix_fmt_name must be one of"),
    (lambda: X264(tune="fast"), "codec 'x264': tune must be one of"),
    (lambda: X265(crf=-1), "codec 'x265': crf must be a number in [0, 51], got -1"),
    (lambda: SVTAV1(crf=30.5), "codec 'svtav1': crf must be an integer in [1, 63], got 30.5"),
    (lambda: SVTAV1(preset=20), "codec 'svtav1': preset must be an integer in [-2, 13]"),
    (lambda: FFV1(level=7), "codec 'ffv1': level must be one of [0, 1, 3], got 7"),
    (lambda: X264RGB(qp=100), "codec 'x264rgb': qp must be an integer in [0, 51], got 100"),
    (lambda: get_codec({"name": "ycocg_x264", "configuration": {"preset": "x"}}),
     "codec 'ycocg_x264': preset must be one of"),
], ids=["x264-preset", "x264-crf", "x264-pix-fmt", "x264-tune", "x265-crf", "svt-crf",
        "svt-preset", "ffv1-level", "x264rgb-qp", "ycocg-preset"])
def test_video_settings_are_checked_when_the_codec_is_built(make, named):
    """They failed at the first encode (after a dataset recording them was created) or
    were clamped by the encoder while headers recorded the value asked for."""
    with pytest.raises(CodecError, match=re.escape(named)):
        make()
