"""Codecs: registry, JSON form, array codecs (hypothesis), video codecs on small frames."""

from __future__ import annotations

import gc
import os
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from knonik_torchrl.errors import CodecError, UnknownCodecError
from knonik_torchrl.format import SUPPORTED_DTYPES, ArraySpec
from knonik_torchrl.format.codecs import (
    FFV1,
    SVTAV1,
    X264,
    X264RGB,
    X265,
    YCOCGX264,
    Alias,
    Bytes,
    Constant,
    Delta,
    Shuffle,
    Zstd,
    chain_decode_workspace,
    chain_from_json,
    chain_to_json,
    decode_chain,
    encode_chain,
    get_codec,
    registered_codecs,
)
from knonik_torchrl.format.codecs.array import MAX_LZMA_DICT, Lzma, ZigZag
from knonik_torchrl.format.codecs.rank import shortlist
from knonik_torchrl.format.codecs.video import ycocg_r_forward, ycocg_r_inverse
from knonik_torchrl.format.presets import LOWDIM_CANDIDATES
from knonik_torchrl.metrics import peak_rss, process_tree_rss, reset_peak_rss


def _roundtrip(chain, array):
    data = encode_chain(chain, array)
    return data, decode_chain(chain, data, ArraySpec.of(array))


def _frames(t=6, h=20, w=24, seed=0, channels=3):
    """Smooth moving frames without noise (what video codecs are for)."""
    yy, xx = np.mgrid[0:h, 0:w]
    out = []
    for i in range(t):
        chans = [
            128 + 90 * np.sin(0.3 * xx + 0.2 * i + c) * np.cos(0.25 * yy - 0.1 * i)
            for c in range(channels)
        ]
        out.append(np.stack(chans, -1))
    rng = np.random.default_rng(seed)
    return np.clip(np.array(out) + rng.normal(0, 1, (t, h, w, channels)), 0, 255).astype(np.uint8)


def _psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255**2 / mse)


# -- registry and JSON ----------------------------------------------------------------
def test_registry_has_every_codec():
    assert set(registered_codecs()) >= {
        "bytes", "shuffle", "delta", "zigzag", "zstd", "lzma", "alias", "constant",
        "ycocg_x264", "x264rgb", "ffv1", "x264", "x265", "svtav1",
    }  # fmt: skip


@pytest.mark.parametrize(
    "codec",
    [
        Bytes(order="F"),
        Shuffle(),
        Delta(op="xor"),
        Zstd(5),
        ZigZag(),
        Lzma(6),
        Shuffle(order="F", msb_first=True),
        YCOCGX264(),
        X264RGB(),
        FFV1(),
        X264(crf=20),
        X265(),
        SVTAV1(),
        Alias(columns=(0, 3), sources=(("obs/ee_pos", 0), ("states", 1))),
        Constant(columns=(2,), values="000000000000f87f"),
    ],
    ids=str,
)
def test_json_round_trip(codec):
    assert chain_from_json(chain_to_json([codec])) == (codec,)
    assert get_codec(codec.to_json()) == codec


def test_unknown_codec():
    with pytest.raises(
        UnknownCodecError,
        match=re.escape("unknown codec 'brotli': expected one of alias, bytes, constant, delta"),
    ):
        get_codec({"name": "brotli", "configuration": {}})


def test_invalid_configuration():
    with pytest.raises(
        CodecError, match=re.escape("codec 'zstd': invalid configuration {'speed': 3}")
    ):
        get_codec({"name": "zstd", "configuration": {"speed": 3}})
    with pytest.raises(
        CodecError, match=re.escape("codec 'zstd': level must be an integer in [-7, 22], got 40")
    ):
        Zstd(40)
    with pytest.raises(
        CodecError, match=re.escape("codec 'delta': op must be 'sub' or 'xor', got 'add'")
    ):
        Delta(op="add")
    with pytest.raises(
        CodecError, match=re.escape("codec 'bytes': order must be 'C' or 'F', got 'X'")
    ):
        Bytes(order="X")
    with pytest.raises(
        CodecError, match=re.escape("codec 'lzma': level must be an integer in [0, 9], got 12")
    ):
        Lzma(12)
    with pytest.raises(
        CodecError, match=re.escape("codec 'shuffle': msb_first must be true or false, got 'yes'")
    ):
        get_codec({"name": "shuffle", "configuration": {"msb_first": "yes"}})


def test_invalid_chain():
    with pytest.raises(
        CodecError, match=re.escape("invalid codec chain ['zstd(level=19)', 'bytes(order=C)']")
    ):
        encode_chain((Zstd(), Bytes()), np.zeros(3))
    with pytest.raises(CodecError, match=re.escape("then exactly one array->bytes codec")):
        encode_chain((Delta(),), np.zeros(3))


# -- array codecs -----------------------------------------------------------------------
@settings(max_examples=60, deadline=None)
@given(
    array=hnp.arrays(
        dtype=st.sampled_from(SUPPORTED_DTYPES).map(np.dtype),
        shape=hnp.array_shapes(min_dims=1, max_dims=3, min_side=1, max_side=6),
    ),
    chain=st.sampled_from(LOWDIM_CANDIDATES),
)
def test_array_chains_exact(array, chain):
    _, back = _roundtrip(chain, array)
    assert back.dtype == array.dtype and back.shape == array.shape
    assert back.tobytes() == array.tobytes()  # bit-exact, NaN payloads and -0.0 included
    assert back.flags.writeable


def test_delta_exact_on_special_floats():
    x = np.array([[np.nan, -0.0], [np.inf, 1e-308], [-np.inf, 5e-324], [0.0, np.nan]])
    for op in ("sub", "xor"):
        _, back = _roundtrip((Delta(op=op), Shuffle(order="F"), Zstd(3)), x)
        assert back.tobytes() == x.tobytes()


def test_column_codecs_alone():
    x = np.array([[np.nan, 1.0, -0.0], [np.inf, 1.0, -0.0]])
    spec = ArraySpec.of(x)
    constant = Constant(columns=(1, 2), values=x[0, 1:].tobytes().hex())
    assert constant.encoded_spec(spec) == ArraySpec("float64", (2, 1))
    back = constant.decode(constant.encode(x), spec)
    assert back.tobytes() == x.tobytes() and back.flags.writeable
    with pytest.raises(
        CodecError, match=re.escape("'constant': the columns do not hold the configured values")
    ):
        Constant(columns=(0,), values=x[0, 1:2].tobytes().hex()).encode(x)
    with pytest.raises(
        CodecError, match=re.escape("codec 'constant': values hold 8 byte(s), expected 16 for 2")
    ):
        Constant(columns=(1, 2), values="00" * 8).decode(x[:, :1], spec)
    alias = Alias(columns=(1,), sources=(("obs/k", 0),))
    assert alias.encoded_spec(ArraySpec("int8", (5, 2, 3))) == ArraySpec("int8", (5, 5))
    assert alias.decode_workspace(spec) == spec.nbytes
    with pytest.raises(
        CodecError,
        match=re.escape(
            "codec 'alias': columns [1] repeat columns of ['obs/k'], which the episode reader "
            "resolves (knonik_torchrl.format.episode.decode_keys)"
        ),
    ):
        alias.decode(alias.encode(x), spec)
    with pytest.raises(CodecError, match=re.escape("codec 'alias': 2 column(s) but 1 source(s)")):
        Alias(columns=(0, 1), sources=(("k", 0),))
    with pytest.raises(CodecError, match=re.escape("lowercase hex digits, got 'ABCD'")):
        Constant(columns=(0,), values="ABCD")


def test_zigzag_and_msb_first_planes():
    # small differences of either sign become small unsigned numbers: zero high bytes
    x = np.array([0, -1, 1, -2, 2**62, -(2**63)], dtype=np.int64)
    z = ZigZag().encode(x).view(np.uint64)
    assert z.tolist() == [0, 1, 2, 3, 2**63, 2**64 - 1]
    assert ZigZag().decode(ZigZag().encode(x), ArraySpec.of(x)).tolist() == x.tolist()
    # on floats it works on the bit patterns: exact for NaN payloads, -0.0 and subnormals
    bits = np.array([0x7FF8000000000001, 0x8000000000000000, 1, 0xFFF0000000000000], np.uint64)
    f = bits.view(np.float64).reshape(2, 2)
    _, back = _roundtrip((Delta(), ZigZag(), Shuffle(order="F", msb_first=True), Zstd(3)), f)
    assert back.tobytes() == f.tobytes()
    walk = 1.0 + np.cumsum(np.random.default_rng(0).normal(0, 1e-3, (64, 2)), axis=0)
    plain = encode_chain((Delta(), Shuffle(order="F"), Zstd(19)), walk)  # deltas of both signs
    zig = encode_chain((Delta(), ZigZag(), Shuffle(order="F"), Zstd(19)), walk)
    assert len(zig) < 0.97 * len(plain)  # 797 against 840 bytes
    msb = Shuffle(order="F", msb_first=True).encode(np.array([[1, 2]], dtype=np.uint16))
    assert msb == b"\x00\x00\x01\x02"


def _lzma_stream(data: bytes) -> bytes:
    return Lzma().encode(data)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: _lzma_stream(bytes(1 << 16)), "the {n}-byte stream holds more than 100 bytes; expected 100 bytes for ArraySpec(dtype='uint8', shape=(100,))"),  # noqa: E501
        (lambda: _lzma_stream(bytes(100))[:-4], "the {n}-byte stream is truncated; expected 100 bytes"),  # noqa: E501
        (lambda: _lzma_stream(bytes(100)) + b"\x00", "1 byte(s) after the end of the stream"),
        (lambda: b"\xe0\xff\xff" + bytes(20), "cannot decompress {n} bytes: "),
    ],
    ids=["inflates-to-64KiB", "truncated", "trailing-byte", "garbage"],
)  # fmt: skip
def test_lzma_decodes_at_most_the_declared_size(make, message):
    data = make()
    with pytest.raises(CodecError, match=re.escape("codec 'lzma': " + message.format(n=len(data)))):
        Lzma().decode(data, ArraySpec("uint8", (100,)))


def test_lzma_dictionary_follows_the_declared_size():
    # the decoder's only allocation besides its output: bounded by the spec, not the blob
    assert Lzma().decode_workspace(ArraySpec("uint8", (100,))) == 4096
    assert Lzma().decode_workspace(ArraySpec("float64", (1000, 110))) == 1 << 20
    assert Lzma().decode_workspace(ArraySpec("uint8", (1 << 32,))) == MAX_LZMA_DICT
    data = np.random.default_rng(0).normal(size=(300, 4))
    assert _roundtrip((Delta(), ZigZag(), Shuffle(order="F"), Lzma()), data)[1].tobytes() == (
        data.tobytes()
    )


# -- ranking candidates by a quick proxy ------------------------------------------------------
_RANKED = (
    (Bytes(), Zstd(19)),
    (Delta(), Shuffle(order="F"), Zstd(19)),
    (Delta(), Shuffle(order="F"), Lzma()),
    (Bytes(),),
)


def test_shortlist_keeps_the_best_group_in_order():
    smooth = np.cumsum(np.full((400, 3), 0.25), axis=0)
    assert shortlist(_RANKED, smooth) == _RANKED[1:3]  # both coders of the delta layout
    noise = np.random.default_rng(0).integers(0, 256, (400, 3), dtype=np.uint8)
    assert (Bytes(),) in shortlist(_RANKED, noise)  # raw stays a candidate for noise
    assert shortlist(_RANKED, smooth, tolerance=100.0) == _RANKED
    assert shortlist(_RANKED[:1], smooth) == _RANKED[:1]  # one group: nothing to rank


def test_shortlist_returns_everything_when_no_proxy_encodes():
    frames = np.zeros((2, 8, 8, 3), dtype=np.uint8)
    video = ((FFV1(), Zstd(19)), (FFV1(), Lzma()), (FFV1(level=1),))
    assert shortlist(video, np.zeros((2, 3, 5, 5), dtype=np.float32)) == video
    assert shortlist(video, frames) != video


def test_encode_episode_encodes_only_the_shortlist(monkeypatch):
    """Only the best group's chains are encoded in full (the others once, at zstd 3), and
    the result is the exhaustive search's on this key."""
    import knonik_torchrl.format.presets as presets
    from knonik_torchrl.format import Preset, StreamPolicy, encode_episode

    full: list = []
    real = presets.encode_chain

    def spy(chain, array):
        full.append(tuple(chain))
        return real(chain, array)

    preset = Preset("ranked", array=StreamPolicy(_RANKED))
    x = np.cumsum(np.random.default_rng(1).normal(0, 1e-3, (200, 4)), axis=0)
    exhaustive = StreamPolicy(_RANKED).encode("x", x)
    monkeypatch.setattr(presets, "encode_chain", spy)
    enc = encode_episode({"x": x}, preset=preset)
    assert set(full) == set(shortlist(_RANKED, x)) and len(full) < len(_RANKED)
    assert enc.arrays["x"].chain == exhaustive[0] and enc.arrays["x"].data == exhaustive[1]


def test_zstd_corrupt_data():
    with pytest.raises(CodecError, match=re.escape("codec 'zstd': cannot decompress 5 bytes")):
        Zstd().decode(b"hello", ArraySpec("uint8", (5,)))


def test_bytes_wrong_size():
    with pytest.raises(CodecError, match=re.escape("codec 'bytes': got 3 bytes, expected 8 for")):
        Bytes().decode(b"abc", ArraySpec("float64", (1,)))


# -- video codecs ---------------------------------------------------------------------------
def test_ycocg_r_exact_on_every_colour():
    v = np.arange(256, dtype=np.uint8)
    rgb = np.stack(np.meshgrid(v, v, v, indexing="ij"), -1).reshape(-1, 3)
    planes = ycocg_r_forward(rgb)
    assert planes[0].max() <= 255 and planes[1:].max() <= 511 and planes[1:].min() >= 1
    assert np.array_equal(ycocg_r_inverse(planes), rgb)


LOSSLESS = [YCOCGX264(preset="ultrafast"), YCOCGX264(), X264RGB(preset="ultrafast"), FFV1()]


@pytest.mark.parametrize("codec", LOSSLESS, ids=str)
@pytest.mark.parametrize("size", [(20, 24), (17, 19), (16, 33)], ids=["even", "odd", "odd-width"])
def test_lossless_video_exact(codec, size):
    frames = _frames(5, *size)
    data, back = _roundtrip((codec,), frames)
    assert codec.lossless
    assert np.array_equal(back, frames)


def test_lossless_video_on_noise():
    frames = np.random.default_rng(1).integers(0, 256, (3, 16, 16, 3), dtype=np.uint8)
    for codec in LOSSLESS:
        assert np.array_equal(_roundtrip((codec,), frames)[1], frames), codec


@pytest.mark.parametrize(
    ("codec", "min_psnr"),
    [
        (X264(crf=18, pix_fmt_name="yuv444p", preset="ultrafast"), 30),
        (X264(crf=18, pix_fmt_name="yuv420p", preset="ultrafast"), 28),
        (X264(crf=18, full_range=False, preset="ultrafast"), 30),
        (X264RGB(qp=10, preset="ultrafast"), 30),
    ],
    ids=str,
)
@pytest.mark.parametrize("size", [(32, 32), (17, 35)], ids=["even", "odd"])
def test_lossy_video(codec, min_psnr, size):
    frames = _frames(6, *size)
    data, back = _roundtrip((codec,), frames)
    assert not codec.lossless
    assert back.shape == frames.shape and back.dtype == np.uint8
    assert _psnr(frames, back) > min_psnr
    assert len(data) < frames.nbytes


@pytest.mark.parametrize(
    ("codec", "label"),
    [(SVTAV1(crf=30, preset=10), "SVT-AV1"), (X265(crf=20, preset="ultrafast"), "x265")],
    ids=str,
)
def test_svtav1_x265(codec, label):
    frames = _frames(8, 64, 67)
    data, back = _roundtrip((codec,), frames)
    assert _psnr(frames, back) > 30 and back.shape == frames.shape
    assert codec.accepts(ArraySpec("uint8", (8, 32, 70, 3))) == (
        f"{label} needs frames of at least 64x64, got 32x70"
    )


@pytest.mark.parametrize(
    "frames",
    [
        _frames(4, 20, 18)[..., 0],
        _frames(4, 17, 21)[..., :1],
        (_frames(4, 20, 20)[..., 0].astype(np.uint16) * 257),
        (_frames(4, 19, 16)[..., :1].astype(np.uint16) * 100 + 7),
    ],
    ids=["gray", "gray-hw1-odd", "depth16", "depth16-hw1-odd"],
)
def test_ffv1_planes_exact(frames):
    _, back = _roundtrip((FFV1(),), frames)
    assert back.dtype == frames.dtype and np.array_equal(back, frames)


@pytest.mark.parametrize("codec", [YCOCGX264(), X264RGB(), X264(), X265(), SVTAV1()], ids=str)
@pytest.mark.parametrize(
    "spec",
    [
        ArraySpec("uint8", (4, 16, 16)),
        ArraySpec("uint16", (4, 16, 16, 3)),
        ArraySpec("float32", (4, 16, 16, 3)),
    ],
    ids=["gray", "uint16-rgb", "float"],
)
def test_video_rejects_what_it_cannot_take(codec, spec):
    assert codec.accepts(spec) == f"expected (T, H, W, 3) uint8 frames, got {spec}"
    with pytest.raises(
        CodecError, match=re.escape(f"cannot encode {spec}: expected (T, H, W, 3) uint8")
    ):
        encode_chain((codec,), np.zeros(spec.shape, spec.dtype))


def test_video_corrupt_blob():
    frames = _frames(3, 16, 16)
    data = encode_chain((X264RGB(preset="ultrafast"),), frames)
    spec = ArraySpec.of(frames)
    with pytest.raises(
        CodecError, match=re.escape("codec 'x264rgb': blob of 4 bytes is too short")
    ):
        X264RGB().decode(data[:4], spec)
    with pytest.raises(
        CodecError, match=re.escape("codec 'x264rgb': packet table does not match blob size")
    ):
        X264RGB().decode(data[:-3], spec)
    with pytest.raises(
        CodecError, match=re.escape("codec 'x264rgb': not a video blob (magic b'XX', version 1)")
    ):
        X264RGB().decode(b"XX" + data[2:], spec)


# -- decode memory ------------------------------------------------------------------------
@pytest.mark.parametrize(
    "codec",
    [YCOCGX264(preset="ultrafast"), X264RGB(preset="ultrafast"), FFV1(), X264(preset="ultrafast")],
    ids=str,
)
def test_video_decode_allocates_about_one_output(codec):
    """Frames go straight into one preallocated output (odd sizes cropped on the way).

    tracemalloc sees numpy's buffers, not FFmpeg's; the decoded frames are recycled by
    the decoder's pool one at a time, which a real-episode RSS measurement confirms.
    """
    import tracemalloc

    frames = _frames(120, 33, 35)
    data = encode_chain((codec,), frames)
    spec = ArraySpec.of(frames)
    tracemalloc.start()
    try:
        back = decode_chain((codec,), data, spec)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert back.shape == frames.shape
    assert peak <= 1.5 * frames.nbytes, f"decode peaked at {peak / frames.nbytes:.2f}x the output"


def test_ycocg_r_inverse_into_output():
    rgb = _frames(9, 5, 7)
    planes = ycocg_r_forward(rgb)
    kept = planes.copy()
    out = np.zeros_like(rgb)
    assert ycocg_r_inverse(planes, chunk=4, out=out) is out
    assert np.array_equal(out, rgb) and np.array_equal(planes, kept)


def test_decode_chain_leaves_a_writable_input_alone():
    x = np.cumsum(np.arange(12, dtype=np.int64)).reshape(6, 2)
    chain = (Delta(), Bytes())
    data = bytearray(encode_chain(chain, x))
    kept = bytes(data)
    back = decode_chain(chain, data, ArraySpec.of(x))
    assert np.array_equal(back, x) and bytes(data) == kept


@pytest.mark.skipif(not os.path.exists("/proc/self/clear_refs"), reason="needs Linux /proc")
@pytest.mark.parametrize("codec", [YCOCGX264(), X264(), FFV1()], ids=str)
def test_decode_workspace_bounds_the_measured_peak(codec):
    # Peak RSS of one decode, beyond its blob and its output, stays under the bound the
    # capped caches count for each decode in flight.
    frames = _frames(t=30, h=96, w=96)
    spec = ArraySpec.of(frames)
    chain = (codec,)
    blob = encode_chain(chain, frames)
    decode_chain(chain, blob, spec)  # load the decoder's code and tables once
    gc.collect()
    if not reset_peak_rss():
        pytest.skip("cannot reset the peak RSS (/proc/self/clear_refs)")
    before = process_tree_rss(min_child_age_s=1e9)  # this process alone
    out = decode_chain(chain, blob, spec)
    peak = peak_rss()
    assert peak is not None
    assert peak - before - out.nbytes <= chain_decode_workspace(chain, spec)
    assert chain_decode_workspace(chain, spec) < 8 * frames.nbytes  # and is no wild guess


def test_chain_workspace_counts_decompressed_intermediates():
    spec = ArraySpec("float64", (100, 7))
    assert chain_decode_workspace((Delta(), Shuffle(), Zstd()), spec) == spec.nbytes
    assert chain_decode_workspace((Bytes(),), spec) == 0
    assert chain_decode_workspace((YCOCGX264(),), ArraySpec("uint8", (5, 32, 32, 3))) > 0


# -- hostile blobs: decode at most what the spec declares -----------------------------------
def _zstd_frames():
    import zstandard

    sized = zstandard.ZstdCompressor(level=3)
    unsized = zstandard.ZstdCompressor(level=3, write_content_size=False)
    return sized, unsized


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda s, u: s.compress(bytes(1 << 20)), "frame of {n} bytes declares 1048576 decompressed bytes, more than the 100 expected for ArraySpec(dtype='uint8', shape=(100,))"),  # noqa: E501
        (lambda s, u: u.compress(bytes(1 << 20)), "cannot decompress {n} bytes: decompression error: did not decompress full frame"),  # noqa: E501
        (lambda s, u: s.compress(bytes(100)) + s.compress(bytes(100)), "cannot decompress {n} bytes: compressed input contains 17 bytes of unused data"),  # noqa: E501
    ],
    ids=["declares-1MiB", "no-size-inflates-1MiB", "trailing-frame"],
)  # fmt: skip
def test_zstd_decodes_at_most_the_declared_size(make, message):
    data = make(*_zstd_frames())
    with pytest.raises(CodecError, match=re.escape("codec 'zstd': " + message.format(n=len(data)))):
        Zstd().decode(data, ArraySpec("uint8", (100,)))


def test_zstd_frame_without_a_recorded_size():
    # streaming compressors leave the size out: decoded into an output of the declared size
    _, unsized = _zstd_frames()
    assert Zstd().decode(unsized.compress(b"abc" * 100), ArraySpec("uint8", (300,))) == b"abc" * 100


def test_zstd_after_an_expanding_codec_is_refused_on_encode():
    # zstd decodes at most the raw size, so a blob that could not be read is never written
    noise = np.random.default_rng(1).integers(0, 256, (3, 16, 16, 3), dtype=np.uint8)
    with pytest.raises(
        CodecError,
        match=re.escape(
            "codec zstd(level=3): cannot encode ArraySpec(dtype='uint8', shape=(3, 16, 16, 3)): "
            "its input is 3405 bytes, more than the 2304 raw bytes"
        ),
    ):
        encode_chain((FFV1(), Zstd(3)), noise)
    frames = _frames(3, 16, 16)
    assert np.array_equal(_roundtrip((FFV1(), Zstd(3)), frames)[1], frames)


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ({"level": "high"}, "codec 'zstd': level must be an integer in [-7, 22], got 'high'"),
        ({"level": [3]}, "codec 'zstd': level must be an integer in [-7, 22], got [3]"),
        ({"level": 3.5}, "codec 'zstd': level must be an integer in [-7, 22], got 3.5"),
        ([3], "codec 'zstd': configuration [3] is not a mapping"),
    ],
    ids=["string", "list", "float", "not-a-mapping"],
)
def test_codec_configuration_of_the_wrong_type(config, message):
    with pytest.raises(CodecError, match=re.escape(message)):
        get_codec({"name": "zstd", "configuration": config})


@pytest.mark.parametrize(
    ("chain", "data", "spec", "message"),
    [
        ((Bytes(order="F"),), b"", ArraySpec("float64", (0, 7)), "codec chain ['bytes(order=F)']: cannot decode 0 bytes into ArraySpec(dtype='float64', shape=(0, 7)): ValueError"),  # noqa: E501
        ((Bytes(),), b"\x00\x01\x02", ArraySpec("bool", (3,)), "decoded a bool array holding bytes other than 0 and 1"),  # noqa: E501
        ((Shuffle(),), b"\x00" * 7, ArraySpec("float64", (1,)), "codec 'shuffle': got 7 bytes, expected 8"),  # noqa: E501
    ],
    ids=["bare-numpy-error", "bool-not-0-or-1", "shuffle-wrong-size"],
)  # fmt: skip
def test_decode_chain_errors_are_codec_errors(chain, data, spec, message):
    with pytest.raises(CodecError, match=re.escape(message)):
        decode_chain(chain, data, spec)


def _patch_video_header(blob, **fields):
    """A video blob with header fields (frames, width, height) replaced."""
    from knonik_torchrl.format.codecs.video import _HEADER

    names = ("magic", "version", "flags", "frames", "width", "height", "extradata", "packets")
    values = dict(zip(names, _HEADER.unpack_from(blob), strict=True))
    values.update(fields)
    return _HEADER.pack(*values.values()) + blob[_HEADER.size :]


FAST_LOSSLESS = [YCOCGX264(preset="ultrafast"), X264RGB(preset="ultrafast"), FFV1()]


@pytest.mark.parametrize("codec", FAST_LOSSLESS, ids=str)
def test_video_blob_holding_more_frames_than_it_declares(codec):
    blob = _patch_video_header(codec.encode(_frames(6, 16, 16)), frames=3)
    with pytest.raises(
        CodecError,
        match=re.escape(f"codec {codec.name!r}: blob holds more than the 3 frames it declares"),
    ):
        codec.decode(blob, ArraySpec("uint8", (3, 16, 16, 3)))


@pytest.mark.parametrize("codec", FAST_LOSSLESS, ids=str)
def test_video_blob_of_another_size_than_the_spec(codec):
    blob = codec.encode(_frames(2, 32, 32))
    spec = ArraySpec("uint8", (2, 16, 16, 3))
    with pytest.raises(
        CodecError,
        match=re.escape(
            f"codec {codec.name!r}: blob holds 32x32 frames, expected 16x16 for {spec}"
        ),
    ):
        codec.decode(blob, spec)


def test_video_decode_checks_the_spec_before_allocating():
    blob = X264RGB(preset="ultrafast").encode(_frames(3, 16, 16))
    spec = ArraySpec("uint8", (3, 16, 16))
    with pytest.raises(
        CodecError,
        match=re.escape(
            f"codec 'x264rgb': cannot decode into {spec}: expected (T, H, W, 3) uint8 frames"
        ),
    ):
        X264RGB().decode(blob, spec)


@pytest.mark.parametrize(
    ("blob", "decoder", "spec", "message"),
    [
        (lambda: X264RGB(preset="ultrafast").encode(_frames(2, 16, 16)), YCOCGX264(), ArraySpec("uint8", (2, 16, 16, 3)), "codec 'ycocg_x264' (h264): decoded a gbrp frame, expected yuv444p10le"),  # noqa: E501
        (lambda: FFV1().encode(_frames(2, 16, 16)[..., 0]), FFV1(), ArraySpec("uint16", (2, 16, 16)), "codec 'ffv1' (ffv1): decoded a gray frame, expected gray16le"),  # noqa: E501
    ],
    ids=["x264rgb-read-as-ycocg", "gray8-read-as-gray16"],
)  # fmt: skip
def test_video_frames_of_another_pixel_format(blob, decoder, spec, message):
    # the planes used to be reinterpreted: wrong pixels and no error
    with pytest.raises(CodecError, match=re.escape(message)):
        decoder.decode(blob(), spec)


@pytest.mark.skipif(not os.path.exists("/proc/self/clear_refs"), reason="needs Linux /proc")
def test_video_bitstream_larger_than_its_header_is_refused_before_allocating():
    # The bitstream, not the blob header, sets the decoder's frame size: a 4096x4096
    # stream under a 16x16 header must be refused before a 48 MiB frame is allocated.
    codec = X264RGB(preset="ultrafast")
    big = codec.encode(np.zeros((1, 4096, 4096, 3), np.uint8))
    blob = _patch_video_header(big, width=16, height=16)
    spec = ArraySpec("uint8", (1, 16, 16, 3))
    gc.collect()
    if not reset_peak_rss():
        pytest.skip("cannot reset the peak RSS (/proc/self/clear_refs)")
    before = process_tree_rss(min_child_age_s=1e9)
    with pytest.raises(CodecError, match=re.escape("codec 'x264rgb' (h264): cannot decode: ")):
        codec.decode(blob, spec)
    peak = peak_rss()
    assert peak is not None
    assert peak - before < 8 << 20, f"decode grew the RSS by {(peak - before) / 2**20:.1f} MiB"
