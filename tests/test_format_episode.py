"""The ``.knk`` episode file against hostile input: header sanity, bombs, fuzzing, NaN.

Hostile files are built from real episodes (``episode_factory``) by rewriting the JSON
header and fixing its CRC-32 and the preamble's sizes, so that the check under test is
the one that fires rather than the header CRC.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import textwrap
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from knonik_torchrl.errors import CorruptEpisodeError, InvalidEpisodeError, KnonikError
from knonik_torchrl.format import (
    SUPPORTED_DTYPES,
    ArraySpec,
    BlobEntry,
    Dataset,
    DatasetWriter,
    Preset,
    StreamPolicy,
    encode_episode,
)
from knonik_torchrl.format.codecs import Bytes, Zstd, registered_codecs
from knonik_torchrl.format.dataset import verify_episode_bytes
from knonik_torchrl.format.episode import (
    _PREAMBLE,
    MAGIC,
    MAX_HEADER_NBYTES,
    PREAMBLE_SIZE,
    _align,
    blob_checksum,
    dumps_json,
    parse_header,
)

FAST = Preset(
    "episode-fast",
    rgb=StreamPolicy(((Bytes(), Zstd(3)),)),
    array=StreamPolicy(((Bytes(), Zstd(3)),)),
)
KEYS = ("actions", "obs/agentview_rgb", "obs/ee_pos", "dones")
FILE = "ep.knk"


# -- building hostile files ---------------------------------------------------------------
def split_file(data: bytes) -> tuple[dict, bytes]:
    """``(header JSON object, bytes from data_start on)`` of a ``.knk`` file."""
    header_len = int.from_bytes(data[12:16], "little")
    obj = json.loads(data[PREAMBLE_SIZE : PREAMBLE_SIZE + header_len])
    return obj, data[_align(PREAMBLE_SIZE + header_len) :]


def build_file(header: dict | bytes, body: bytes) -> bytes:
    """A ``.knk`` file of ``header`` (an object or raw JSON bytes) and ``body``, with a
    valid CRC-32 and file size, so only the header's contents can be wrong."""
    raw = header if isinstance(header, bytes) else json.dumps(header).encode()
    start = _align(PREAMBLE_SIZE + len(raw))
    size = start + len(body)
    pre = _PREAMBLE.pack(MAGIC, 1, len(raw), zlib.crc32(raw), 0, size)
    return pre + raw + b"\0" * (start - PREAMBLE_SIZE - len(raw)) + body


def replace_blob(data: bytes, key: str, blob: bytes) -> bytes:
    """``data`` with ``key``'s blob replaced (header sizes and checksum updated to match),
    for an episode whose only array is ``key``."""
    obj, _ = split_file(data)
    assert list(obj["arrays"]) == [key]
    obj["arrays"][key].update(nbytes=len(blob), checksum=blob_checksum(blob))
    return build_file(obj, blob + b"\0" * (_align(len(blob)) - len(blob)))


def zstd_rle_frame(total: int, declared: int | None) -> bytes:
    """A zstd frame of RLE blocks (4 bytes per 128 KiB of zeros) inflating to ``total``.

    ``declared`` is the content size written in the frame header (``None``: none).
    """
    block = 1 << 17
    fcs = b"" if declared is None else declared.to_bytes(8, "little")
    descriptor = 0x00 if declared is None else 0xC0  # content-size field: none / 8 bytes
    window = (17 - 10) << 3  # 128 KiB window
    full, rest = divmod(total, block)
    sizes = [block] * full + ([rest] if rest else [])

    def rle(size: int, last: bool) -> bytes:
        return (int(last) | 1 << 1 | size << 3).to_bytes(3, "little") + b"\0"

    blocks = rle(block, False) * (len(sizes) - 1) + rle(sizes[-1], True)
    return b"\x28\xb5\x2f\xfd" + bytes([descriptor, window]) + fcs + blocks


@pytest.fixture(scope="module")
def episode_bytes(episode_factory) -> bytes:
    arrays = episode_factory(length=6, size=16, seed=3)
    return encode_episode({k: arrays[k] for k in KEYS}, preset=FAST).to_bytes({"task": "t"})[0]


@pytest.fixture(scope="module")
def actions_only(episode_factory) -> bytes:
    arrays = episode_factory(length=6, size=16, seed=4)
    return encode_episode({"actions": arrays["actions"]}, preset=FAST).to_bytes()[0]


def header_text(data: bytes) -> str:
    return data[PREAMBLE_SIZE : PREAMBLE_SIZE + int.from_bytes(data[12:16], "little")].decode()


def test_helpers_rebuild_a_valid_file(episode_bytes):
    # the rebuilt (re-serialised) file passes every check: only what a test changes is wrong
    obj, body = split_file(episode_bytes)
    header = verify_episode_bytes(FILE, build_file(obj, body), deep=True)
    assert list(header.blobs) == list(KEYS) and header.length == 6


def test_header_entries_are_typed_once_parsed(episode_bytes):
    obj, _ = split_file(episode_bytes)
    header = parse_header(FILE, episode_bytes, len(episode_bytes))
    for key, entry in header.blobs.items():
        written = obj["arrays"][key]
        assert isinstance(entry, BlobEntry) and entry.key == key
        assert entry.to_json() == written  # the writer's JSON, field for field and in order
        assert list(entry.to_json()) == list(written)
        assert entry.spec == ArraySpec(written["dtype"], tuple(written["shape"]))
        assert entry.start(header.data_start) == header.data_start + written["offset"]
        assert entry.end(header.data_start) - entry.start(header.data_start) == entry.nbytes
        blob = header.blob(episode_bytes, key)
        assert len(blob) == entry.nbytes and blob_checksum(blob) == entry.checksum
        assert [c.name for c in entry.chain()] == [c["name"] for c in written["codecs"]]


# -- header sanity: every rule, with the file, key, field and value named -------------------
def _set(path, value):
    def mutate(obj):
        *head, last = path
        target = obj
        for part in head:
            target = target[part]
        if value is _DELETE:
            del target[last]
        else:
            target[last] = value(target[last]) if callable(value) else value
        return obj

    return mutate


_DELETE = object()
A = ("arrays", "actions")
K = f"{FILE}: key 'actions': corrupt header"
H = f"{FILE}: corrupt header"


def _overlap(obj):
    obj["arrays"]["obs/ee_pos"]["offset"] = obj["arrays"]["obs/agentview_rgb"]["offset"]
    return obj


def _bad_key(obj):
    obj["arrays"]["obs//x"] = obj["arrays"].pop("dones")
    return obj


HEADER_CASES = [
    ("offset-string", _set((*A, "offset"), "zero"), f"{K}: field 'offset' is 'zero', expected an integer >= 0"),  # noqa: E501
    ("offset-float", _set((*A, "offset"), 0.5), f"{K}: field 'offset' is 0.5, expected an integer >= 0"),  # noqa: E501
    ("offset-negative", _set((*A, "offset"), -64), f"{K}: field 'offset' is -64, expected an integer >= 0"),  # noqa: E501
    ("offset-unaligned", _set((*A, "offset"), 8), f"{K}: field 'offset' is 8, expected a multiple of 64"),  # noqa: E501
    ("offset-missing", _set((*A, "offset"), _DELETE), f"{K}: missing field 'offset'"),
    ("nbytes-bool", _set((*A, "nbytes"), True), f"{K}: field 'nbytes' is True, expected an integer >= 0"),  # noqa: E501
    ("nbytes-null", _set((*A, "nbytes"), None), f"{K}: field 'nbytes' is None, expected an integer >= 0"),  # noqa: E501
    ("blob-past-end", _set((*A, "nbytes"), 1 << 40), f"{FILE}: key 'actions': blob ends at byte"),
    ("blobs-overlap", _overlap, f"{FILE}: key 'obs/agentview_rgb': corrupt header: blob at offset 384 overlaps the blob of key 'obs/ee_pos', which ends at offset 537"),  # noqa: E501
    ("shape-string", _set((*A, "shape"), "[6, 7]"), f"{K}: shape '[6, 7]' is not a list of non-negative integers"),  # noqa: E501
    ("shape-negative", _set((*A, "shape"), [6, -7]), f"{K}: shape [6, -7] is not a list of non-negative integers"),  # noqa: E501
    ("shape-float", _set((*A, "shape"), [6, 7.0]), f"{K}: shape [6, 7.0] is not a list of non-negative integers"),  # noqa: E501
    ("shape-too-many-dims", _set((*A, "shape"), [6] + [1] * 40), f"{K}: shape has 41 dimensions, at most 32"),  # noqa: E501
    ("shape-too-large", _set((*A, "shape"), [6, 1 << 40]), f"{K}: shape [6, 1099511627776] of float64 is 52776558133248 bytes, more than the 68719476736 bytes (64 GiB)"),  # noqa: E501
    ("shape-missing", _set((*A, "shape"), _DELETE), f"{K}: missing field 'shape'"),
    ("shape-scalar", _set((*A, "shape"), []), f"{K}: shape [] does not start with the episode length 6"),  # noqa: E501
    ("shape-other-length", _set((*A, "shape"), [5, 7]), f"{K}: shape [5, 7] does not start with the episode length 6"),  # noqa: E501
    ("raw-nbytes-other", _set((*A, "raw_nbytes"), 8), f"{K}: field 'raw_nbytes' is 8, expected 336 for shape [6, 7] of float64"),  # noqa: E501
    ("dtype-object", _set((*A, "dtype"), "object"), f"{K}: unsupported dtype 'object'; expected one of bool, int8"),  # noqa: E501
    ("dtype-unicode", _set((*A, "dtype"), "<U8"), f"{K}: unsupported dtype '<U8'"),
    ("dtype-bytes", _set((*A, "dtype"), "S8"), f"{K}: unsupported dtype 'S8'"),
    ("dtype-void", _set((*A, "dtype"), "V8"), f"{K}: unsupported dtype 'V8'"),
    ("dtype-datetime", _set((*A, "dtype"), "M8[ns]"), f"{K}: unsupported dtype 'M8[ns]'"),
    ("dtype-timedelta", _set((*A, "dtype"), "m8[s]"), f"{K}: unsupported dtype 'm8[s]'"),
    ("dtype-complex", _set((*A, "dtype"), "complex128"), f"{K}: unsupported dtype 'complex128'"),
    ("dtype-big-endian", _set((*A, "dtype"), ">f8"), f"{K}: unsupported dtype '>f8'"),
    ("dtype-list", _set((*A, "dtype"), ["float64"]), f"{K}: unsupported dtype ['float64']"),
    ("checksum-short", _set((*A, "checksum"), "abc"), f"{K}: field 'checksum' is 'abc', expected 32 lowercase hex digits"),  # noqa: E501
    ("checksum-int", _set((*A, "checksum"), 7), f"{K}: field 'checksum' is 7, expected 32 lowercase"),  # noqa: E501
    ("codecs-string", _set((*A, "codecs"), "zstd"), f"{K}: field 'codecs' is 'zstd', expected a non-empty list"),  # noqa: E501
    ("codecs-empty", _set((*A, "codecs"), []), f"{K}: field 'codecs' is [], expected a non-empty list"),  # noqa: E501
    ("codec-string", _set((*A, "codecs"), ["bytes"]), f"{K}: codec 'bytes' is not a {{\"name\": str"),  # noqa: E501
    ("codec-config-list", _set((*A, "codecs", 0, "configuration"), []), f"{K}: codec {{'configuration': [], 'name': 'bytes'}} is not"),  # noqa: E501
    ("entry-number", _set(A, 5), f"{K}: expected an object, got 5"),
    ("key-not-a-path", _bad_key, f"{H}: key 'obs//x' is not a '/'-separated path"),
    ("length-string", _set(("length",), "6"), f"{H}: field 'length' is '6', expected an integer >= 1"),  # noqa: E501
    ("length-zero", _set(("length",), 0), f"{H}: field 'length' is 0, expected an integer >= 1"),
    ("length-missing", _set(("length",), _DELETE), f"{H}: missing field 'length'"),
    ("arrays-list", _set(("arrays",), []), f"{H}: field 'arrays' is [], expected a non-empty object"),  # noqa: E501
    ("arrays-empty", _set(("arrays",), {}), f"{H}: field 'arrays' is {{}}, expected a non-empty object"),  # noqa: E501
    ("metadata-list", _set(("metadata",), [1]), f"{H}: field 'metadata' is [1], expected an object"),  # noqa: E501
    ("preset-number", _set(("preset",), 3), f"{H}: field 'preset' is 3, expected a string"),
    ("header-a-list", lambda obj: [obj], f"{H}: expected a JSON object, got [{{"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("mutate", "message"), [c[1:] for c in HEADER_CASES], ids=[c[0] for c in HEADER_CASES]
)
def test_header_sanity(episode_bytes, mutate, message):
    obj, body = split_file(episode_bytes)
    data = build_file(mutate(obj), body)
    with pytest.raises(CorruptEpisodeError, match=re.escape(message)):
        parse_header(FILE, data, len(data))


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        (lambda h: h.replace(b'"length": 6', b'"length": 6' + b"0" * 5000), "corrupt header JSON"),
        (lambda h: h.replace(b'"metadata": {', b'"metadata": {"x": ' + b"[" * 100_000), "corrupt header JSON"),  # noqa: E501
        (lambda h: b"\xff" + h, "corrupt header JSON"),
    ],
    ids=["int-of-5000-digits", "nested-100000-deep", "not-utf8"],
)  # fmt: skip
def test_header_json_that_python_chokes_on(episode_bytes, raw, message):
    header = header_text(episode_bytes).encode()
    data = build_file(raw(header), split_file(episode_bytes)[1])
    with pytest.raises(CorruptEpisodeError, match=re.escape(f"{FILE}: {message}")):
        parse_header(FILE, data, len(data))


def test_header_length_limit_before_reading_it(episode_bytes):
    # A preamble announcing a 1 GiB header in a 1 GiB file is refused from its 32 bytes:
    # Dataset.read_header would otherwise read the whole header into memory.
    size = (1 << 30) + PREAMBLE_SIZE
    pre = _PREAMBLE.pack(MAGIC, 1, 1 << 30, 0, 0, size)
    with pytest.raises(
        CorruptEpisodeError,
        match=re.escape(
            f"{FILE}: corrupt preamble: header length {1 << 30} exceeds the limit of "
            f"{MAX_HEADER_NBYTES} bytes"
        ),
    ):
        parse_header(FILE, pre, size)


def test_writer_refuses_a_header_readers_would_refuse():
    enc = encode_episode({"a": np.zeros(3)}, preset=FAST)
    with pytest.raises(
        InvalidEpisodeError, match=re.escape(f"more than the {MAX_HEADER_NBYTES} a reader accepts")
    ):
        enc.to_bytes({"notes": "x" * MAX_HEADER_NBYTES})


def test_header_codec_configuration_of_the_wrong_type(actions_only):
    obj, body = split_file(actions_only)
    obj["arrays"]["actions"]["codecs"][1]["configuration"] = {"level": "high"}
    with pytest.raises(
        CorruptEpisodeError,
        match=re.escape(
            f"{FILE}: key 'actions': cannot decode: codec 'zstd': invalid configuration "
            "{'level': 'high'}"
        ),
    ):
        verify_episode_bytes(FILE, build_file(obj, body), deep=True)


def test_header_dtype_that_does_not_fit_the_blob(actions_only):
    # valid on its own (float32 is allowed, sizes consistent) but not what the blob holds
    obj, body = split_file(actions_only)
    obj["arrays"]["actions"].update(dtype="float32", shape=[6, 7], raw_nbytes=168)
    with pytest.raises(
        CorruptEpisodeError,
        match=re.escape(f"{FILE}: key 'actions': cannot decode: codec 'zstd': frame of "),
    ):
        verify_episode_bytes(FILE, build_file(obj, body), deep=True)


# -- decompression bombs, under a 1 GiB address-space limit ---------------------------------
_BOMB_CHILD = textwrap.dedent(
    """
    import resource, sys, time
    resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))
    from knonik_torchrl.errors import CorruptEpisodeError
    from knonik_torchrl.format.dataset import read_episode_file
    for path in sys.argv[1:]:
        start = time.perf_counter()
        try:
            read_episode_file(path)
            outcome = "decoded"
        except CorruptEpisodeError as exc:
            outcome = "CorruptEpisodeError: " + str(exc)
        except BaseException as exc:
            outcome = type(exc).__name__ + ": " + str(exc)
        print(f"{time.perf_counter() - start:.3f} {outcome}", flush=True)
    """
)


def test_zstd_bombs_fail_fast_under_a_memory_limit(tmp_path, actions_only):
    """100 kB blobs inflating to 3 GiB, in a 6x7 float64 key (336 bytes declared)."""
    big = 3 << 30
    bombs = {
        "declares-3GiB": zstd_rle_frame(big, big),  # used to be allocated whole: MemoryError
        "declares-nothing": zstd_rle_frame(big, None),
        "declares-336": zstd_rle_frame(big, 336),
    }
    paths = []
    for name, frame in bombs.items():
        assert len(frame) < 100_000
        path = tmp_path / f"{name}.knk"
        path.write_bytes(replace_blob(actions_only, "actions", frame))
        paths.append(str(path))
    child = subprocess.run(
        [sys.executable, "-c", _BOMB_CHILD, *paths],
        capture_output=True, text=True, timeout=120,
        env={**os.environ, "OPENBLAS_NUM_THREADS": "1"},
    )  # fmt: skip
    assert child.returncode == 0, child.stderr
    lines = child.stdout.splitlines()
    assert len(lines) == 3, child.stdout + child.stderr
    for path, line in zip(paths, lines, strict=True):
        seconds, outcome = line.split(" ", 1)
        expected = f"CorruptEpisodeError: {path}: key 'actions': cannot decode: "
        assert outcome.startswith(expected), line
        assert float(seconds) < 5.0, line
    assert "declares 3221225472 decompressed bytes, more than the 336 expected" in lines[0]


def test_zstd_rle_frame_is_a_real_zstd_frame():
    import zstandard

    frame = zstd_rle_frame(300_000, 300_000)
    assert zstandard.ZstdDecompressor().decompress(frame) == bytes(300_000)


# -- fuzzing: a hostile header gives a KnonikError and nothing else ------------------------
_JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(1 << 70), 1 << 70) | st.floats() | st.text(max_size=8),  # noqa: E501
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),  # noqa: E501
    max_leaves=6,
)  # fmt: skip


def _near(value):
    """Values a hostile or buggy writer might put where ``value`` is: plausible ones reach
    the decoders, arbitrary JSON the parser."""
    if isinstance(value, int) and not isinstance(value, bool):
        edges = [0, 1, 64, value - 1, value + 1, value * 2, value // 2, -value, 1 << 33]
        return st.sampled_from(edges) | st.integers(0, 2 * abs(value) + 64) | _JSON
    if isinstance(value, str):
        names = [*SUPPORTED_DTYPES, *registered_codecs(), "", value.upper(), value + "0"]
        return st.sampled_from(names) | _JSON
    if isinstance(value, list):
        return st.lists(st.integers(0, 64), max_size=4) | _JSON
    return _JSON


def _paths(obj, prefix=()):
    """Every (container, key) pair in a JSON object, for mutation."""
    items = obj.items() if isinstance(obj, dict) else enumerate(obj)
    for key, value in items:
        yield (*prefix, key)
        if isinstance(value, (dict, list)) and value:
            yield from _paths(value, (*prefix, key))


def _check_only_knonik_errors(data: bytes) -> None:
    try:
        verify_episode_bytes(FILE, data, deep=True)  # parse, padding, checksums, decode
    except KnonikError:
        pass


@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.data())
def test_fuzz_header_values(episode_bytes, data):
    obj, body = split_file(episode_bytes)
    paths = list(_paths(obj))
    for _ in range(data.draw(st.integers(1, 3))):
        *head, last = data.draw(st.sampled_from(paths))
        target = obj
        try:
            for part in head:
                target = target[part]
            if data.draw(st.booleans()) and isinstance(target, dict):
                del target[last]
            else:
                target[last] = data.draw(_near(target[last]))
        except (KeyError, IndexError, TypeError):  # an earlier mutation removed the path
            continue
    _check_only_knonik_errors(build_file(json.dumps(obj).encode(), body))


@settings(
    max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.data())
def test_fuzz_header_bytes(episode_bytes, data):
    header = bytearray(header_text(episode_bytes).encode())
    for _ in range(data.draw(st.integers(1, 4))):
        pos = data.draw(st.integers(0, len(header) - 1))
        op = data.draw(st.sampled_from(["flip", "insert", "delete", "digit"]))
        if op == "flip":
            header[pos] ^= 1 << data.draw(st.integers(0, 7))
        elif op == "insert":
            header[pos:pos] = data.draw(st.binary(min_size=1, max_size=4))
        elif op == "delete":
            del header[pos : pos + data.draw(st.integers(1, 4))]
        else:  # a digit changed: numbers stay numbers, but wrong ones
            header[pos : pos + 1] = str(data.draw(st.integers(0, 9))).encode()
    body = split_file(episode_bytes)[1]
    _check_only_knonik_errors(build_file(bytes(header), body))


# -- NaN and infinity in metadata ---------------------------------------------------------------
@pytest.mark.parametrize(
    ("obj", "where", "value"),
    [
        ({"score": float("nan")}, "['score']", "nan"),
        ({"a": [1, {"b": float("-inf")}]}, "['a'][1]['b']", "-inf"),
        ({"x": np.float32("inf")}, "['x']", "inf"),
        ({"v": np.array([[0.0, 1.0], [np.nan, 2.0]])}, "['v'][1][0]", "nan"),
        (float("nan"), "the top level", "nan"),
    ],
    ids=["float", "nested", "numpy-scalar", "numpy-array", "top-level"],
)
def test_dumps_json_refuses_nan(obj, where, value):
    with pytest.raises(
        InvalidEpisodeError,
        match=re.escape(f"cannot write {value} at {where} as JSON: JSON has no NaN or infinity"),
    ):
        dumps_json(obj)


def _strict_json(text: str):
    def refuse(token):
        raise ValueError(f"non-JSON token {token}")

    return json.loads(text, parse_constant=refuse)


def test_nan_metadata_never_reaches_a_file(tmp_path):
    path = tmp_path / "ds"
    with DatasetWriter(path, preset=FAST) as w:
        with pytest.raises(
            InvalidEpisodeError,
            match=re.escape("metadata key 'score': value of type float is not JSON serialisable"),
        ):
            w.add_episode({"a": np.zeros(3)}, metadata={"score": math.nan})
        w.add_episode({"a": np.zeros(3)}, metadata={"score": 0.5})
    ds = Dataset(path)
    with pytest.raises(InvalidEpisodeError, match=re.escape("cannot write inf at the top level")):
        ds.update_metadata(0, {"score": np.float64("inf")})
    # an encoded episode carrying NaN metadata of its own (no check_metadata on the way)
    enc = encode_episode({"a": np.zeros(3)}, preset=FAST)
    bad = type(enc)(enc.length, enc.arrays, enc.preset, {"stats": {"mean": math.nan}})
    with pytest.raises(
        InvalidEpisodeError, match=re.escape("cannot write nan at ['metadata']['stats']['mean']")
    ):
        bad.to_bytes()
    _strict_json((path / "manifest.json").read_text())  # the index: still strict JSON
    (segment,) = (path / "segments").iterdir()  # the one commit's manifest segment
    records = [_strict_json(line) for line in segment.read_text().splitlines()]
    assert [e["metadata"] for e in records] == [{"score": 0.5}]
    (file,) = (path / "episodes").iterdir()
    assert _strict_json(header_text(file.read_bytes()))["metadata"] == {"score": 0.5}
