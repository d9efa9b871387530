"""Low-dim columns stored once: the ``alias`` / ``constant`` stage, end to end.

:mod:`knonik_torchrl.format.codecs.lowdim` finds repeated and constant columns by content
(:func:`plan_columns`), the encoder keeps a stage where it is smaller, and every reader
(whole file, key subsets, lone files, deep verification) resolves aliases, reading the
source keys' blobs when a subset lacks them. Hostile headers are in
``tests/test_format_episode.py``, the codecs alone in ``tests/test_format_codecs.py``.
"""

from __future__ import annotations

import base64
import re
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from knonik_torchrl.errors import CodecError
from knonik_torchrl.format import (
    SUPPORTED_DTYPES,
    Dataset,
    DatasetWriter,
    Preset,
    StreamPolicy,
    encode_episode,
)
from knonik_torchrl.format.codecs import Bytes, Shuffle, Zstd
from knonik_torchrl.format.codecs.base import encode_chain
from knonik_torchrl.format.codecs.lowdim import (
    ColumnPlan,
    encode_columns,
    encode_episode_columns,
    plan_columns,
)
from knonik_torchrl.format.dataset import read_episode_file, verify_episode_bytes
from knonik_torchrl.format.episode import (
    EncodedArray,
    EncodedEpisode,
    decode_blob,
    decode_keys,
    parse_header,
)
from knonik_torchrl.format.inspect import dataset_info
from knonik_torchrl.format.spec import ArraySpec

FAST = Preset(
    "lowdim-fast",
    rgb=StreamPolicy(((Bytes(), Zstd(1)),)),
    array=StreamPolicy(((Bytes(), Zstd(3)), (Shuffle(order="F"), Zstd(3)))),
)
FILE = "ep.knk"


def libero_like(length: int = 40, seed: int = 0) -> dict[str, np.ndarray]:
    """LIBERO's low-dim layout: derived keys repeat columns of the proprio keys."""
    rng = np.random.default_rng(seed)
    pos = np.cumsum(rng.normal(0, 0.01, (length, 3)), axis=0)
    ori = rng.normal(0, 0.1, (length, 3))
    grip = rng.uniform(-0.04, 0.04, (length, 2))
    joints = rng.normal(0, 0.5, (length, 7))
    quat = rng.normal(size=(length, 4))
    rest = rng.normal(size=(length, 20))
    still = np.tile(np.array([0.0, 1.0, -0.1516, 0.0625]), (length, 1))
    time = (np.arange(length) * 0.05)[:, None]
    return {
        "actions": rng.normal(size=(length, 7)),
        "obs/ee_pos": pos,
        "obs/ee_ori": ori,
        "obs/ee_states": np.concatenate([pos, ori], axis=1),
        "obs/gripper_states": grip,
        "obs/joint_states": joints,
        "robot_states": np.concatenate([grip, pos, quat], axis=1),
        "states": np.concatenate([time, joints, grip, still, rest, rest[:, :2]], axis=1),
    }


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    """Bit-exact: dtype, shape and bytes (NaN payloads and -0.0 included)."""
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def _policy_bytes(arrays, preset=FAST) -> int:
    """Bytes of the arrays' blobs as the preset's policy encodes them, without a stage."""
    return sum(
        len(preset.policy_for(k, ArraySpec.of(a)).encode(k, a)[1]) for k, a in arrays.items()
    )


# -- finding repeated and constant columns ---------------------------------------------
def test_plan_finds_columns_by_content_in_key_then_column_order():
    plan = plan_columns(libero_like())
    assert plan["obs/ee_states"] == ColumnPlan(
        alias=tuple((c, "obs/ee_pos", c) for c in range(3))
        + tuple((3 + c, "obs/ee_ori", c) for c in range(3)),
        constant=(),
    )
    assert plan["robot_states"].alias == (
        (0, "obs/gripper_states", 0), (1, "obs/gripper_states", 1),
        (2, "obs/ee_pos", 0), (3, "obs/ee_pos", 1), (4, "obs/ee_pos", 2),
    )  # fmt: skip
    states = plan["states"]
    assert states.constant == (10, 11, 12, 13)
    assert [a[1:] for a in states.alias[:9]] == [("obs/joint_states", c) for c in range(7)] + [
        ("obs/gripper_states", 0), ("obs/gripper_states", 1)
    ]  # fmt: skip
    assert states.alias[9:] == ((34, "states", 14), (35, "states", 15))  # the same key
    assert set(plan) == {"obs/ee_states", "robot_states", "states"}


@pytest.mark.parametrize(
    ("arrays", "expected"),
    [
        ({"a": np.array([0.0, 1.0]), "b": np.array([-0.0, 1.0])}, {}),
        ({"a": np.array([1.0, 2.0], np.float32), "b": np.array([1.0, 2.0], np.float32).view(np.int32)}, {}),  # noqa: E501
        ({"a": np.frombuffer(np.array([0x7FF8000000000001, 0], np.uint64).tobytes()),
          "b": np.frombuffer(np.array([0x7FF8000000000002, 0], np.uint64).tobytes())}, {}),
        ({"a": np.array([[np.nan, 3.0]]), "b": np.array([[np.nan, 3.0]])},
         {"b": ColumnPlan(alias=((0, "a", 0), (1, "a", 1)), constant=())}),
        ({"a": np.array([[1, 1], [2, 1]], np.int8)}, {"a": ColumnPlan((), (1,))}),
        ({"a": np.array([[True, False], [True, True]]), "b": np.array([True, True])},
         {"a": ColumnPlan((), (0,)), "b": ColumnPlan((), (0,))}),
        ({"a": np.zeros((2, 0)), "b": np.zeros((2, 0))}, {}),
    ],
    ids=["minus-zero-is-not-zero", "other-dtype-same-bits", "nan-payloads-differ",
         "nan-bits-equal", "int-constant", "bool-constant-not-aliased", "no-columns"],
)  # fmt: skip
def test_plan_compares_bits_within_a_dtype(arrays, expected):
    assert plan_columns(arrays) == expected


def test_plan_of_one_step_has_no_constants_and_skips_wide_arrays():
    one = {"a": np.array([[1.0, 1.0]]), "b": np.array([[1.0, 2.0]])}
    assert plan_columns(one) == {
        "a": ColumnPlan(((1, "a", 0),), ()),
        "b": ColumnPlan(((0, "a", 0),), ()),
    }  # noqa: E501
    wide = {"a": np.arange(12.0).reshape(2, 6), "b": np.arange(12.0).reshape(2, 6)}
    assert plan_columns(wide, max_columns=5) == {}
    assert set(plan_columns(wide, max_columns=6)) == {"b"}


# -- the encoder keeps what is smaller -----------------------------------------------
def test_libero_like_episode_stores_repeated_columns_once(tmp_path):
    arrays = libero_like()
    enc = encode_episode(arrays, preset=FAST)
    chains = {k: [c.name for c in a.chain] for k, a in enc.arrays.items()}
    assert (
        chains["obs/ee_states"] == ["alias", "bytes"] and len(enc.arrays["obs/ee_states"].data) == 0
    )  # noqa: E501
    assert chains["robot_states"][0] == chains["states"][0] == "alias"
    assert chains["obs/ee_pos"][0] != "alias" and chains["actions"][0] != "alias"
    assert enc.format_version == 2  # version 3 once the header is compressed
    assert enc.nbytes < 0.75 * _policy_bytes(arrays)  # 22 of 73 columns repeat others (0.70)
    data, _ = enc.to_bytes()
    header, back = read_episode_file(_write(tmp_path / "ep.knk", data))
    assert header.version == 3 and set(header.stages) == {"obs/ee_states", "robot_states", "states"}
    assert all(_same(back[k], a) for k, a in arrays.items())


def _write(path, data: bytes) -> str:
    path.write_bytes(data)
    return str(path)


@pytest.mark.parametrize(
    "keys",
    [["obs/ee_states"], ["robot_states"], ["states"], ["states", "obs/ee_states"],
     ["obs/ee_pos", "obs/ee_states"], ["obs/ee_states", "obs/ee_pos"], ["actions"]],
    ids=lambda k: "+".join(k),
)  # fmt: skip
def test_key_subsets_read_the_source_blobs_transparently(tmp_path, keys):
    arrays = libero_like(length=30, seed=1)
    path = tmp_path / "ds"
    with DatasetWriter(path, preset=FAST) as w:
        w.add_episode(arrays)
    ds = Dataset(path)
    got = ds.read_episode(0, keys)
    assert list(got) == keys and all(_same(got[k], arrays[k]) for k in keys)
    for value in got.values():  # writable and independent of each other
        assert value.flags.writeable
        value[...] = 0
    assert all(_same(ds.read_episode(0, [k])[k], arrays[k]) for k in keys)
    header = ds.read_header(0)
    assert set(header.blob_keys(keys)) >= set(keys)
    assert ds.decode_workspace(0, keys) > 0


def test_whole_reads_verification_and_info(tmp_path):
    arrays = libero_like(length=12, seed=2)
    path = tmp_path / "ds"
    with DatasetWriter(path, preset=FAST) as w:
        w.add_episode(arrays)
        w.add_episode({k: a[:5] for k, a in arrays.items()})
    ds = Dataset(path)
    for i, n in enumerate((12, 5)):
        back = ds.read_episode(i)
        assert all(_same(back[k], a[:n]) for k, a in arrays.items())
        ds.verify_episode(i, deep=True)
    info = dataset_info(path)
    assert any(c.startswith("alias+") for c in info["keys"]["obs/ee_states"]["codecs"])
    assert info["keys"]["obs/ee_states"]["nbytes"] == 0


def test_header_cost_decides_small_cases():
    # one step: an alias's header entry is larger than the value it saves
    short = {"dones": np.array([1], np.uint8), "rewards": np.array([1], np.uint8)}
    assert [c.name for c in encode_episode(short, preset=FAST).arrays["rewards"].chain] == [
        "bytes",
        "zstd",
    ]
    assert encode_episode(short, preset=FAST).format_version == 1
    # constant columns cost a few bytes in a zstd blob, less than their header entry ...
    x = np.random.default_rng(0).normal(size=(64, 4))
    x[:, 1] = 0.25
    arrays = {"x": x}
    plan = plan_columns(arrays)["x"]
    assert plan == ColumnPlan((), (1,))

    def enc(key, a):
        return (Bytes(),), encode_chain((Bytes(),), a)

    assert [c.name for c in encode_columns("x", x, plan, arrays, enc)[0]] == ["bytes"]
    # ... but not in a blob that is not compressed
    chain, data = encode_columns("x", x, plan, arrays, enc, estimate=lambda a: a.nbytes)
    assert [c.name for c in chain] == ["constant", "bytes"] and len(data) == 64 * 3 * 8
    assert chain[0].values == np.float64(0.25).tobytes().hex()
    # and a stage never takes more header than it may
    many = {"a": x, "b": x.copy()}
    assert encode_episode_columns(many, enc, blob_cost=lambda n: n)["b"][0][0].name == "alias"
    plan_b = plan_columns(many)["b"]
    assert encode_columns("b", x, plan_b, many, enc, header_budget=10)[0] == (Bytes(),)


def test_stage_falls_back_when_no_candidate_takes_the_stored_columns():
    x = np.random.default_rng(1).normal(size=(50, 3))
    arrays = {"pos": x, "pose": np.concatenate([x, x[:, :1] * 2], axis=1)}
    plan = plan_columns(arrays)["pose"]

    def picky(key, a):  # a policy whose only candidate wants four columns
        if a.shape[1] != 4:
            raise CodecError(f"key {key!r}: no candidate takes {a.shape}")
        return _enc(key, a)

    chain, data = encode_columns("pose", arrays["pose"], plan, arrays, picky)
    assert [c.name for c in chain] == ["shuffle", "zstd"]
    assert data == _enc("pose", arrays["pose"])[1]


# -- any keys, dtypes and shapes, bit-exact ----------------------------------------------
@st.composite
def _episodes(draw):
    """Random episodes whose keys repeat each other's columns and hold constant ones."""
    length = draw(st.integers(1, 5))
    dtypes = [
        np.dtype(d)
        for d in draw(st.lists(st.sampled_from(SUPPORTED_DTYPES), min_size=1, max_size=2))
    ]  # noqa: E501
    arrays: dict[str, np.ndarray] = {}
    for i in range(draw(st.integers(1, 4))):
        dtype = draw(st.sampled_from(dtypes))
        step = tuple(draw(st.lists(st.integers(1, 3), max_size=2)))
        raw = draw(st.binary(min_size=0, max_size=64))
        n = length * int(np.prod(step, dtype=np.int64)) * dtype.itemsize
        buf = (raw * (n // max(len(raw), 1) + 1))[:n] if raw else bytes(n)
        a = np.frombuffer(buf, dtype=np.uint8).copy()
        if dtype == np.bool_:
            a &= 1
        a = a.view(dtype).reshape((length, *step)).copy()
        flat = a.reshape(length, -1)
        if draw(st.booleans()):
            flat[:, draw(st.integers(0, flat.shape[1] - 1))] = flat[0, 0]  # a constant column
        same = [b for b in arrays.values() if b.dtype == dtype]
        if same and draw(st.booleans()):  # repeat a column of an earlier key
            src = draw(st.sampled_from(same)).reshape(length, -1)
            flat[:, draw(st.integers(0, flat.shape[1] - 1))] = src[
                :, draw(st.integers(0, src.shape[1] - 1))
            ]  # noqa: E501
        arrays[f"k{i}" if i % 2 else f"obs/k{i}"] = a
    return arrays


def _enc(key, a):
    chain = (Shuffle(order="F"), Zstd(3))
    return chain, encode_chain(chain, a)


def _forced_stages(arrays: dict[str, np.ndarray]) -> bytes:
    """A file whose keys keep every alias and constant column that saves a byte."""
    out = encode_episode_columns(arrays, _enc, estimate=lambda a: 1000 * a.nbytes)
    encoded = {
        k: EncodedArray(ArraySpec.of(a), *(out[k] if k in out else _enc(k, a)))
        for k, a in arrays.items()
    }
    return EncodedEpisode(len(next(iter(arrays.values()))), encoded, "forced").to_bytes()[0]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(arrays=_episodes())
def test_any_episode_round_trips_bit_exactly(arrays):
    for data in (encode_episode(arrays, preset=FAST).to_bytes()[0], _forced_stages(arrays)):
        header = verify_episode_bytes(FILE, data, deep=True)
        views = {k: header.blob(data, k) for k in header.blobs}
        back = decode_keys(header, list(arrays), views)
        assert all(_same(back[k], a) for k, a in arrays.items())
        for key in arrays:  # each key alone reads its sources too
            alone = decode_keys(header, [key], {k: views[k] for k in header.blob_keys([key])})
            assert _same(alone[key], arrays[key])


def test_special_float_bits_survive_constants_and_aliases(tmp_path):
    bits = np.array([0x7FF8000000000001, 0xFFF0000000000000, 0x8000000000000000, 1], np.uint64)
    col = np.frombuffer(bits.tobytes(), dtype=np.float64)
    x = np.stack([col, np.full(4, col[0]), col[::-1].copy()], axis=1)
    arrays = {"a": x, "b": x[:, ::-1].copy(), "c": np.full((4, 2, 3), -0.0)}
    data = _forced_stages(arrays)
    header = parse_header(FILE, data, len(data))
    assert [c["name"] for c in header.blobs["b"].codecs] == ["alias", "constant", "bytes"]
    assert [c["name"] for c in header.blobs["c"].codecs] == ["constant", "bytes"]
    _, back = read_episode_file(_write(tmp_path / "ep.knk", data))
    assert all(_same(back[k], a) for k, a in arrays.items())
    assert all(np.signbit(back["c"]).ravel())


# -- the reader's API and format versions ---------------------------------------------------
def test_decode_blob_refuses_an_alias_and_decode_keys_names_missing_blobs():
    data, _ = encode_episode(libero_like(length=10), preset=FAST).to_bytes()
    header = parse_header(FILE, data, len(data))
    with pytest.raises(
        CodecError,
        match=re.escape(
            f"{FILE}: key 'obs/ee_states' repeats columns of ['obs/ee_pos', 'obs/ee_ori']; "
            "decode it with decode_keys(header, keys, blobs)"
        ),
    ):
        decode_blob(header, "obs/ee_states", header.blob(data, "obs/ee_states"))
    with pytest.raises(KeyError, match=re.escape("missing ['obs/ee_pos', 'obs/ee_ori']")):
        decode_keys(
            header, ["obs/ee_states"], {"obs/ee_states": header.blob(data, "obs/ee_states")}
        )  # noqa: E501
    with pytest.raises(KeyError, match=re.escape(f"{FILE}: no key 'nope'")):
        header.blob_keys(["nope"])
    assert header.blob_keys(["obs/ee_states"]) == ["obs/ee_pos", "obs/ee_ori", "obs/ee_states"]


#: a version-1 file as the previous release wrote it (NaN, inf, -0.0, subnormal, int16)
_V1_FILE = (
    "eNqdUMtqGzEUVepFQiCQZcjKaNVFS0bzdrpIIKUEAvkBE8wdz5XHWDNjJNmJY4Zk20/oh3SfZT6j0B/IMpvgSDL"
    "kYepSqpXOvefce8/5fnZ+trO9v71BCJl/IMT/8fuL+ZLjFnFvTnktS9C9KUo1rCt62Gaf2lRgNdCFAYEBY4kKtQ"
    "FU1EoJVIqaar/A/khNyh6IQS2HuigtIxMwQj/7zPzUkkrUkIMG05pTDWpkOVNGG9MDKWGmXKfO1MGV++V6NkZL4"
    "qIGHYd2iCrA1brmmODCrq5z7Ftld04rKB0/R2HWuGbFh4OJBL20Y6aPLUFNMtqYva8SVUw4F7hGJHOUlvVtRXWt"
    "dP5nicApCptZ09gra86XsXkGVNlMoz05tEjCZe+lkvhv0nTW48DzGA86ecCDtBN4kZf6KSSszxJED1x6s/dxDSv"
    "N4vdhrUtquffvpk/oioc4fGsiXvUQr1jIUmMi9EPOkrCTJizzfBZ1eBT5EWQYcjO+If/yPv48eGqfPhFy7+AG+b"
    "X3SB52Hwg5Or65Xdwe2drXu611+hZZLDbJ/79n3TrTXw=="
)


def test_version_one_files_still_decode():
    data = zlib.decompress(base64.b64decode(_V1_FILE))
    assert int.from_bytes(data[8:12], "little") == 1
    header = verify_episode_bytes(FILE, data, deep=True)
    assert header.version == 1 and header.stages == {} and header.metadata == {"task": "v1"}
    back = decode_keys(header, header.blobs, {k: header.blob(data, k) for k in header.blobs})
    x = np.array([[0.5, -0.0, 1.0], [np.nan, np.inf, 1.0], [-np.inf, 5e-324, 1.0]])
    assert _same(back["obs/x"], x) and _same(back["y"], np.array([3, -1, 7], np.int16))


_V2_FILE = (
    "eNq9UglQE2cUXgKDw1WljI5HB3FBqq1AdhNyWEpQCR4o1tGKFZD+m+wSNMniZhNEDMM4Il5VFLRFLSJIAUW0QItS"
    "meABxbYUUFSsGBAqdqwcglxapP+GHtSx13Smb2Z39vu/97/v7ffezuCQYCf7qfY8BEF2WSNIs/OCW/ATCRiHWCIe"
    "pWhGA9hIA8noomktOtcNn+OGqkltFKuCQABBDEPqSBYCLldBKlF4plCRig06vSYSqKNoJppVaTieUIMNJE54YbiE"
    "S9KQLFACFkAqHmWBbgOXY8BRI+QAw4A4nYWhCZ0PSUbG0KNQycbFkBY1NQ1YkZCrpFMBy1kY7EcQwenTSlLB5YfF"
    "o1qgseTrVHqKUpOW9mgtFR2lZwA7+k9QhFGSDJcVhBqh/u+3NutY5cuvqEkDqeY8MBo5SZqiRm3gQ6Al4liS05dg"
    "EDEgNvK3EzE+xh9OAZP4AoEvLqZEIgIHQtxXIib4GE4Cgu/LBxRh8UPHgtHr/8AA0Z85ANTRQPfyn1HQar1Ga8kX"
    "CGENX66GjtbDgVoOw37tYI4bJoTcWOwbEfFHz2B5yGrZv5XCoFcYdAiDnmCWwRmAWm9RRPl/ERRfQBFARPCllBTw"
    "RWKFgKDG8gTkX5jj/zV9uNtj5y/mi19cAIlI+MIGiHGRAAckLhAKlQQAOF8g5SukGAEIIOBjEilsyoi8NGZ95jPs"
    "tmgeD6nc5u184P7+wcyifZ3j5/c1JU05b2P7TV5XesPEhHje1mCP9OI2L4WpU/KQlyjfaO//vfJy/0dZiWuiFHtS"
    "Ug6mm0wyGCaTCfl3wem/X2dVMxEpmY0cPry0pnOm39YerWRWx9I4v4x8TVO/Zxk4+lahKFkVappp7g25Mak/JejC"
    "3up15rrALzUjMveEi4aKFe+gJ28meu4bOX/bKNhfF41MzLVevS5ckrTsfo6TV1kbkp6e5oe+IXd/pkp0IALsI849"
    "O2PeERNSdslVstix78K1VdXXR+4F9a5dvFdpts9SeHRNrigdyD8QWjr7i6FA/5W1z6uzqVtP4wt9jEsyc185N37V"
    "6b3tE7ypuVth5YGZspSkLWXbPj16ygtzxF933TLdGl335uSIrIv+E+zJcMfxVzfJb108dL1fvjmrr4pe072rJYxp"
    "bOAtX1haFH3Q6fS37ahqR4FNz7Dj40L+7tgOl9XHShLuwco5pdLY5NALLdZzk75C99SmOVxrLveIem1KqvrktVaV"
    "4PPhZaqjLh/b+RefChn5OijiSppSMmR26nJt/u544RI/OhPvNV0pNrvUYIMJ1WKl16arMx50heaHw8ou5ceKj2ca"
    "PLpdsedvsw3Uk7MZBL3Z7t2m8LTMSanzzti4D32QuoJXcMI2x1AbbNX6SODF7L68X95bZ3RfRI3bGXVo+kIfm/KV"
    "4TPykjOKmsq9vYcD7yALYOVXSyJzlDk9SM129c2UkphyPsEss9M5PD3n+TBYnwgSTmSIblQtkq9vLNho/cnkvLzA"
    "9vlLVcYj7a5HKtYumebv4PrE9sf0oXHUJbcnLsK+qbaxztN/Wp6di+Sfz2vJre6oun19T9ODlsb60tbtjfV1zSkH"
    "slM/zO4asCqt7Gx7YNXQUXH7cc1Aa6X1jc7qOy0tI8OPHt+rq6/KvNvaVlsfW7ne3P98aKDjh47B7u7BygLe3Z5B"
    "hFtbbnNl3Fv2C5LJAkwB8IG4AhIOyMJZ8+zOrsrYhR3zlD5jpm1b+6hoDZksfy94KvJf4mdhoqnJ"
)


def test_version_two_files_still_decode():
    data = zlib.decompress(base64.b64decode(_V2_FILE))
    assert int.from_bytes(data[8:12], "little") == 2
    header = verify_episode_bytes(FILE, data, deep=True)
    assert header.version == 2 and header.metadata == {"task": "v2"}
    assert [c["name"] for c in header.blobs["states"].codecs] == [
        "alias", "constant", "shuffle", "zstd"
    ]  # fmt: skip
    arrays = libero_like(length=3, seed=9)
    back = decode_keys(header, ["states"], {k: header.blob(data, k) for k in header.blobs})
    assert _same(back["states"], arrays["states"])


def test_writer_writes_the_lowest_version_that_expresses_the_file():
    plain, _ = encode_episode({"a": np.arange(6.0)}, preset=FAST).to_bytes(compress_header=False)
    columns = encode_episode(libero_like(length=8), preset=FAST)
    for data, version in ((plain, 1), (columns.to_bytes(compress_header=False)[0], 2)):
        assert int.from_bytes(data[8:12], "little") == version
        assert parse_header(FILE, data, len(data)).version == version
    packed = columns.to_bytes()[0]  # a compressed header: version 3
    assert parse_header(FILE, packed, len(packed)).version == 3
