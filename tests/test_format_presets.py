"""Presets: lossless/lossy/ultra on small episodes, custom presets, automatic choice."""

from __future__ import annotations

import re

import numpy as np
import pytest
from fake_codecs import NotLossless

from knonik_torchrl.errors import CodecError
from knonik_torchrl.format import (
    ArraySpec,
    Dataset,
    DatasetWriter,
    Preset,
    StreamPolicy,
    encode_episode,
    get_preset,
    register_preset,
    registered_presets,
)
from knonik_torchrl.format.codecs import FFV1, SVTAV1, X264, Bytes, Delta, Shuffle, Zstd


def _psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255**2 / mse)


def _extra_streams(t):
    rng = np.random.default_rng(3)
    return {
        "obs/gray": rng.integers(0, 255, (t, 16, 17), dtype=np.uint8),
        "obs/gray1": rng.integers(0, 255, (t, 17, 16, 1), dtype=np.uint8),
        "obs/depth": rng.integers(0, 4000, (t, 18, 20), dtype=np.uint16),
        "obs/flags": rng.integers(0, 2, (t, 3)).astype(bool),
        "obs/f16": rng.normal(size=(t, 4)).astype(np.float16),
        "obs/i32": rng.integers(-9, 9, (t,), dtype=np.int32),
    }


@pytest.mark.parametrize("preset", ["lossless", "lossy", "ultra", "lossless-fast", "lossy-fast"])
def test_presets_round_trip(tmp_path, episode_factory, preset):
    ep = {**episode_factory(length=10, size=64), **_extra_streams(10)}
    ep["obs/odd_rgb"] = ep["obs/agentview_rgb"][:, 3:20, 5:24]
    with DatasetWriter(tmp_path / "ds", preset=preset) as w:
        w.add_episode(ep)
    ds = Dataset(tmp_path / "ds")
    out = ds.read_episode(0)
    for key, value in ep.items():
        assert out[key].dtype == value.dtype and out[key].shape == value.shape, key
        if get_preset(preset).lossless or not key.endswith("_rgb"):
            assert out[key].tobytes() == value.tobytes(), key  # non-image arrays always exact
        else:
            assert _psnr(value, out[key]) > 20, key
    if not preset.startswith("lossless"):
        assert ds.nbytes < Dataset(tmp_path / "ds").raw_nbytes / 3
    if preset.endswith("-fast"):  # one candidate per camera: the same chain every time
        assert {ds.episode(0).codecs[k][0] for k in ep if k.endswith("_rgb")} == {
            "x264rgb" if preset == "lossless-fast" else "x264"
        }


def test_lossless_picks_smallest_verified_candidate(episode_factory):
    ep = episode_factory(length=8, size=32)
    enc = encode_episode(ep, preset="lossless")
    chosen = enc.arrays["obs/agentview_rgb"]
    sizes = []
    for chain in get_preset("lossless").rgb.candidates:
        single = Preset("one", rgb=StreamPolicy((chain,)))
        sizes.append(
            len(encode_episode({"x": ep["obs/agentview_rgb"]}, preset=single).arrays["x"].data)
        )
    assert len(chosen.data) == min(sizes)


def test_unverified_candidate_is_skipped():
    policy = StreamPolicy(((NotLossless(),), (Bytes(), Zstd(3))))
    x = np.arange(10.0)
    chain, _ = policy.encode("x", x)
    assert chain == (Bytes(), Zstd(3))
    with pytest.raises(
        CodecError,
        match=re.escape(
            "key 'x': no candidate codec chain can encode ArraySpec(dtype='float64', shape=(10,)): "
            "test_broken(): decoded array differs from the input"
        ),
    ):
        StreamPolicy(((NotLossless(),),)).encode("x", x)


def test_fallback_when_codec_cannot_take_stream():
    policy = StreamPolicy(((SVTAV1(),), (X264(preset="ultrafast"),)), select="first")
    frames = np.random.default_rng(0).integers(0, 255, (4, 32, 32, 3), dtype=np.uint8)
    chain, _ = policy.encode("cam", frames)
    assert chain == (X264(preset="ultrafast"),)


def test_custom_preset(tmp_path):
    mine = register_preset(
        Preset(
            "mine",
            array=StreamPolicy(((Delta(), Shuffle(), Zstd(1)),)),
            keys={"obs/depth": StreamPolicy(((FFV1(),),))},
            description="test",
        )
    )
    assert "mine" in registered_presets()
    assert Preset.from_json(mine.to_json()) == mine
    ep = {"a": np.arange(6.0), "obs/depth": np.ones((6, 16, 16), np.uint16)}
    with DatasetWriter(tmp_path / "ds", preset="mine") as w:
        w.add_episode(ep)
    ds = Dataset(tmp_path / "ds")
    assert ds.episode(0).codecs == {"a": ["delta", "shuffle", "zstd"], "obs/depth": ["ffv1"]}
    assert ds.preset == "mine"


def test_preset_rejects_lossy_array_policy():
    with pytest.raises(
        CodecError,
        match=re.escape(
            "preset 'bad': the 'array' policy holds a lossy codec chain; "
            "non-image arrays must stay bit-exact"
        ),
    ):
        Preset("bad", array=StreamPolicy(((X264(),),)))


def test_policy_validation():
    with pytest.raises(
        CodecError, match=re.escape("StreamPolicy.select must be 'smallest' or 'first', got 'best'")
    ):
        StreamPolicy(((Bytes(),),), select="best")
    with pytest.raises(
        CodecError, match=re.escape("StreamPolicy needs at least one candidate codec chain")
    ):
        StreamPolicy(())


def test_policy_for_kinds():
    p = get_preset("lossy")
    assert p.policy_for("cam", ArraySpec("uint8", (3, 64, 64, 3))) is p.rgb
    assert p.policy_for("d", ArraySpec("uint16", (3, 64, 64))) is p.depth
    assert p.policy_for("x", ArraySpec("uint8", (3, 8, 8, 3))) is p.array


def test_lossy_is_10bit_x264_and_earlier_8bit_lossy_chains_still_decode(episode_factory):
    from knonik_torchrl.format.codecs import (
        chain_from_json,
        chain_to_json,
        decode_chain,
        encode_chain,
    )

    (chain,) = get_preset("lossy").rgb.candidates
    config = chain_to_json(chain)[0]["configuration"]
    assert (
        config["pix_fmt_name"] == "yuv444p10le"
        and config["params"] == "qcomp=0.5:chroma-qp-offset=-2"
    )
    frames = episode_factory(length=6, size=35)["obs/agentview_rgb"][:, :, :34]  # odd height
    back = decode_chain(chain, encode_chain(chain, frames), ArraySpec.of(frames))
    assert back.shape == frames.shape and _psnr(frames, back) > 30
    # a chain recorded by the 8-bit lossy preset (no "params" field) is read as it was
    before = [
        {
            "name": "x264",
            "configuration": {
                "crf": 23.0,
                "pix_fmt_name": "yuv444p",
                "preset": "veryslow",
                "full_range": True,
                "tune": "psnr",
            },
        }
    ]
    old = chain_from_json(before)
    assert chain_to_json(old) == before
    back = decode_chain(old, encode_chain(old, frames), ArraySpec.of(frames))
    assert _psnr(frames, back) > 30


def test_register_preset_keeps_the_built_ins_and_refuses_silent_replacement():
    """register_preset replaced 'lossless' silently: a dataset of that name then held x264
    episodes from one process and bit-exact ones from another."""
    import dataclasses

    from knonik_torchrl.errors import InvalidArgumentError
    from knonik_torchrl.format import get_preset, register_preset
    from knonik_torchrl.format.codecs import X264

    lossless = get_preset("lossless")
    assert register_preset(lossless) is lossless  # the same again: a no-op
    lossy_cam = StreamPolicy(((X264(),),))
    with pytest.raises(InvalidArgumentError, match=re.escape(
            "register_preset: 'lossless' is a built-in preset; give yours another name")):
        register_preset(dataclasses.replace(lossless, rgb=lossy_cam))
    assert get_preset("lossless") is lossless
    mine = register_preset(dataclasses.replace(lossless, name="test-register-mine"))
    other = dataclasses.replace(mine, rgb=lossy_cam)
    with pytest.raises(InvalidArgumentError, match=re.escape("pass replace=True")):
        register_preset(other)
    assert register_preset(other, replace=True) is other and get_preset(mine.name) is other
