"""The ``.knk`` episode file against hostile input: header sanity, bombs, fuzzing, NaN.

Hostile files are built from real episodes (``episode_factory``) by rewriting the JSON
header and fixing its CRC-32 and the preamble's sizes, so that the check under test is
the one that fires rather than the header CRC. Writers store the header zstd-compressed
(format version 3); the helpers read it through ``header_json`` and write it back as
plain JSON (which version 3 also reads) unless a test asks for a compressed one.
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
import zstandard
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
    header_json,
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
    obj = json.loads(header_text(data))
    return obj, data[_align(PREAMBLE_SIZE + header_len) :]


def build_file(
    header: dict | bytes, body: bytes, version: int | None = None, *, compress: bool = False
) -> bytes:
    """A ``.knk`` file of ``header`` (an object or raw JSON bytes) and ``body``, with a
    valid CRC-32 and file size, so only the header's contents can be wrong. The
    preamble's version is ``version``, else the header's (else 1); ``compress`` stores
    the header as a zstd frame (version 3 unless the header says otherwise)."""
    raw = header if isinstance(header, bytes) else json.dumps(header).encode()
    if version is None:
        default = 3 if compress else 1
        version = header.get("format_version", default) if isinstance(header, dict) else default
    if compress:
        raw = zstandard.compress(raw)
    start = _align(PREAMBLE_SIZE + len(raw))
    size = start + len(body)
    pre = _PREAMBLE.pack(MAGIC, version, len(raw), zlib.crc32(raw), 0, size)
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
    """The header JSON of a file, decompressed where it is stored compressed."""
    stored = data[PREAMBLE_SIZE : PREAMBLE_SIZE + int.from_bytes(data[12:16], "little")]
    return header_json(FILE, stored, int.from_bytes(data[8:12], "little")).decode()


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


@pytest.mark.parametrize("compress", [False, True], ids=["json", "zstd"])
@pytest.mark.parametrize(
    ("mutate", "message"), [c[1:] for c in HEADER_CASES], ids=[c[0] for c in HEADER_CASES]
)
def test_header_sanity(episode_bytes, mutate, message, compress):
    obj, body = split_file(episode_bytes)
    data = build_file(mutate(obj), body, compress=compress)
    with pytest.raises(CorruptEpisodeError, match=re.escape(message)):
        parse_header(FILE, data, len(data))


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        (lambda h: h.replace(b'"length": 6', b'"length": 6' + b"0" * 5000), "corrupt header JSON"),
        (lambda h: h.replace(b'"metadata": {', b'"metadata": {"x": ' + b"[" * 100_000), "corrupt header JSON"),  # noqa: E501
        (lambda h: b"\xff" + h, "corrupt header JSON"),
        (lambda h: h.replace(b'"metadata": {', b'"metadata": {"x": NaN, '), "corrupt header JSON: NaN is not JSON"),  # noqa: E501
    ],
    ids=["int-of-5000-digits", "nested-100000-deep", "not-utf8", "nan"],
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
            f"{FILE}: key 'actions': cannot decode: codec 'zstd': level must be an integer in "
            "[-7, 22], got 'high'"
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


# -- the compressed header of format version 3 ---------------------------------------------
def test_header_is_stored_compressed_and_reads_like_plain_json(episode_factory, tmp_path):
    arrays = episode_factory(length=6, size=16, seed=3)
    enc = encode_episode(arrays, preset=FAST)
    meta = {"task": "pick up the alphabet soup", "demo_id": 7}
    packed, checksum = enc.to_bytes(meta)
    plain, plain_checksum = enc.to_bytes(meta, compress_header=False)
    stored = packed[PREAMBLE_SIZE : PREAMBLE_SIZE + int.from_bytes(packed[12:16], "little")]
    assert stored.startswith(b"\x28\xb5\x2f\xfd") and int.from_bytes(packed[8:12], "little") == 3
    assert len(packed) < len(plain) and checksum == blob_checksum(stored) != plain_checksum
    a, b = (verify_episode_bytes(FILE, d, deep=True) for d in (packed, plain))
    assert (a.version, b.version) == (3, enc.format_version)
    assert a.metadata == b.metadata == meta and a.blobs == b.blobs
    assert a.header_nbytes == len(stored) and a.checksum == checksum
    plain_obj = json.loads(header_text(plain))
    assert json.loads(header_text(packed)) == {**plain_obj, "format_version": 3}
    # a dataset reads the header by its stored length (ranged reads), then key subsets
    path = tmp_path / "ds"
    with DatasetWriter(path, preset=FAST) as w:
        w.add_episode(arrays, metadata=meta)
    ds = Dataset(path)
    assert ds.read_header(0).version == 3 and ds.episode(0).checksum == ds.read_header(0).checksum
    got = ds.read_episode(0, ["actions"])["actions"]
    assert got.tobytes() == arrays["actions"].tobytes()


def _stored_header(data: bytes) -> bytes:
    return data[PREAMBLE_SIZE : PREAMBLE_SIZE + int.from_bytes(data[12:16], "little")]


C = f"{FILE}: corrupt compressed header"
COMPRESSED_CASES = [
    ("declares-over-the-limit", lambda h: zstd_rle_frame(MAX_HEADER_NBYTES + 1, MAX_HEADER_NBYTES + 1), 3, f"{C}: its 530-byte zstd frame declares 16777217 decompressed bytes, more than the limit of 16777216 bytes"),  # noqa: E501
    ("declares-no-size", lambda h: zstandard.ZstdCompressor(write_content_size=False).compress(h), 3, f"{C}: its "),  # noqa: E501
    ("inflates-past-its-size", lambda h: zstd_rle_frame(3 << 30, len(h)), 3, f"{C}: cannot decompress its 98318-byte zstd frame (declaring "),  # noqa: E501
    ("truncated", lambda h: zstandard.compress(h)[:-3], 3, f"{C}: cannot decompress its "),
    ("trailing-bytes", lambda h: zstandard.compress(h) + b"\0", 3, f"{C}: cannot decompress its "),
    ("bad-frame-header", lambda h: b"\x28\xb5\x2f\xfd\xff", 3, f"{C}: 5-byte zstd frame: "),
    ("frame-in-a-version-2-file", lambda h: zstandard.compress(h), 2, f"{FILE}: corrupt header JSON: "),  # noqa: E501
    ("frame-of-not-json", lambda h: zstandard.compress(b"\xff" + h), 3, f"{FILE}: corrupt header JSON: "),  # noqa: E501
]  # fmt: skip


@pytest.mark.parametrize(
    ("make", "version", "message"),
    [c[1:] for c in COMPRESSED_CASES],
    ids=[c[0] for c in COMPRESSED_CASES],
)
def test_hostile_compressed_headers(episode_bytes, make, version, message):
    """Bombs, truncation and trailing bytes in a header frame with a valid CRC-32: each a
    CorruptEpisodeError naming the file and the sizes, before anything large is allocated."""
    obj, body = split_file(episode_bytes)
    obj["format_version"] = version
    frame = make(json.dumps(obj).encode())
    data = build_file(frame, body, version=version)
    with pytest.raises(CorruptEpisodeError, match=re.escape(message)):
        parse_header(FILE, data, len(data))


def test_compressed_header_with_a_wrong_crc(episode_bytes):
    stored = _stored_header(episode_bytes)
    assert stored.startswith(b"\x28\xb5\x2f\xfd")
    flipped = bytearray(episode_bytes)
    flipped[PREAMBLE_SIZE + len(stored) // 2] ^= 0x10
    with pytest.raises(
        CorruptEpisodeError,
        match=re.escape(f"{FILE}: corrupt header: CRC-32 {zlib.crc32(bytes(flipped)[PREAMBLE_SIZE : PREAMBLE_SIZE + len(stored)]):08x}, expected {zlib.crc32(stored):08x}"),  # noqa: E501
    ):
        parse_header(FILE, bytes(flipped), len(flipped))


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


# -- column codecs (alias / constant) in hostile headers -----------------------------------
def _column_episode():
    """A version-2 file built by hand: an all-alias key, an alias + constant key and an
    all-constant bool key (``encode_episode`` would judge these tiny stages too costly)."""
    from knonik_torchrl.format.codecs import Alias, Constant, encode_chain
    from knonik_torchrl.format.episode import EncodedArray, EncodedEpisode

    rng = np.random.default_rng(5)
    pos = rng.normal(size=(6, 3))
    mixed = np.stack([pos[:, 0], rng.normal(size=6), np.full(6, 7.5), rng.normal(size=6)], 1)
    arrays = {
        "obs/ee_pos": pos,
        "obs/ee_states": np.concatenate([pos, rng.normal(size=(6, 3))], axis=1),
        "mixed": mixed,
        "flags": np.tile(np.array([True, False]), (6, 1)),
    }
    three = tuple(("obs/ee_pos", c) for c in range(3))
    stages = {
        "obs/ee_pos": (),
        "obs/ee_states": (Alias((0, 1, 2), three),),
        "mixed": (
            Alias((0,), (("obs/ee_pos", 0),)),
            Constant((1,), np.float64(7.5).tobytes().hex()),
        ),
        "flags": (Constant((0, 1), "0100"),),
    }
    encoded = {}
    for key, a in arrays.items():
        stored = a
        for codec in stages[key]:
            stored = codec.encode(stored)
        encoded[key] = EncodedArray(
            ArraySpec.of(a), (*stages[key], Bytes()), encode_chain((Bytes(),), stored)
        )
    return arrays, EncodedEpisode(6, encoded, FAST.name)  # as a FAST writer takes it


@pytest.fixture(scope="module")
def column_bytes() -> bytes:
    return _column_episode()[1].to_bytes()[0]


def test_hand_built_column_file_decodes(column_bytes):
    from knonik_torchrl.format.episode import decode_keys

    arrays = _column_episode()[0]
    header = verify_episode_bytes(FILE, column_bytes, deep=True)
    assert header.version == 3 and set(header.stages) == {"obs/ee_states", "mixed", "flags"}
    plain = _column_episode()[1].to_bytes(compress_header=False)[0]
    assert parse_header(FILE, plain, len(plain)).version == 2
    assert header.blobs["flags"].nbytes == 0 and header.blobs["obs/ee_states"].nbytes == 6 * 3 * 8
    back = decode_keys(
        header,
        ["mixed", "flags"],
        {k: header.blob(column_bytes, k) for k in header.blob_keys(["mixed", "flags"])},
    )
    assert back["mixed"].tobytes() == arrays["mixed"].tobytes()
    assert back["flags"].dtype == np.bool_ and back["flags"].tobytes() == arrays["flags"].tobytes()


def _codec(key, i, field, value):
    return _set(("arrays", key, "codecs", i, "configuration", field), value)


def _chain(key, names):
    def mutate(obj):
        by_name = {c["name"]: c for c in obj["arrays"][key]["codecs"]}
        obj["arrays"][key]["codecs"] = [by_name[n] for n in names]
        return obj

    return mutate


def _version(v):
    def mutate(obj):
        obj["format_version"] = v
        return obj

    return mutate


S = f"{FILE}: key 'obs/ee_states': corrupt header"
M = f"{FILE}: key 'mixed': corrupt header"
F = f"{FILE}: key 'flags': corrupt header"
COLUMN_CASES = [
    ("alias-source-missing", _codec("obs/ee_states", 0, "sources", [["obs/nope", 0], ["obs/ee_pos", 1], ["obs/ee_pos", 2]]), f"{S}: alias column 0 repeats key 'obs/nope', which is not in the episode"),  # noqa: E501
    ("alias-source-column-out-of-range", _codec("obs/ee_states", 0, "sources", [["obs/ee_pos", 0], ["obs/ee_pos", 3], ["obs/ee_pos", 2]]), f"{S}: alias column 1 repeats column 3 of key 'obs/ee_pos', which has 3 column(s) per step"),  # noqa: E501
    ("alias-column-out-of-range", _codec("obs/ee_states", 0, "columns", [0, 1, 9]), f"{S}: codec 'alias': column 9 is out of range: shape [6, 6] has 6 column(s) per step"),  # noqa: E501
    ("alias-of-itself", _codec("obs/ee_states", 0, "sources", [["obs/ee_states", 0], ["obs/ee_pos", 1], ["obs/ee_pos", 2]]), f"{S}: alias column 0 repeats column 0 of key 'obs/ee_states', itself an alias; an alias must point at a stored or constant column (no chains, no cycles)"),  # noqa: E501
    ("alias-of-an-alias", _codec("mixed", 0, "sources", [["obs/ee_states", 2]]), f"{M}: alias column 0 repeats column 2 of key 'obs/ee_states', itself an alias"),  # noqa: E501
    ("alias-other-dtype", _codec("mixed", 0, "sources", [["flags", 0]]), f"{M}: alias column 0 repeats key 'flags', of dtype bool; an alias needs the same dtype (float64)"),  # noqa: E501
    ("alias-columns-unsorted", _codec("obs/ee_states", 0, "columns", [2, 1, 0]), f"{S}: codec 'alias': columns must be strictly increasing, got [2, 1, 0]"),  # noqa: E501
    ("alias-columns-not-ints", _codec("obs/ee_states", 0, "columns", [0, 1, "2"]), f"{S}: codec 'alias': columns must be a list of non-negative integers, got [0, 1, '2']"),  # noqa: E501
    ("alias-sources-not-pairs", _codec("obs/ee_states", 0, "sources", ["obs/ee_pos"] * 3), f"{S}: codec 'alias': sources must be a list of [key, column] pairs"),  # noqa: E501
    ("alias-sources-too-few", _codec("obs/ee_states", 0, "sources", [["obs/ee_pos", 0]]), f"{S}: codec 'alias': 3 column(s) but 1 source(s)"),  # noqa: E501
    ("alias-unknown-field", _codec("obs/ee_states", 0, "depth", 2), f"{S}: codec 'alias': invalid configuration"),  # noqa: E501
    ("constant-values-wrong-size", _codec("mixed", 1, "values", "00"), f"{M}: codec 'constant': values hold 1 byte(s), expected 8 for 1 column(s) of float64"),  # noqa: E501
    ("constant-values-not-hex", _codec("mixed", 1, "values", "zz" * 8), f"{M}: codec 'constant': values must be lowercase hex digits, got 'zzzzzzzzzzzzzzzz'"),  # noqa: E501
    ("constant-column-out-of-range", _codec("flags", 0, "columns", [0, 5]), f"{F}: codec 'constant': column 5 is out of range: shape [6, 2] has 2 column(s) per step"),  # noqa: E501
    ("constant-column-past-the-alias", _codec("mixed", 1, "columns", [3]), f"{M}: codec 'constant': column 3 is out of range: shape [6, 3] has 3 column(s) per step"),  # noqa: E501
    ("constant-bool-not-0-or-1", _codec("flags", 0, "values", "0102"), f"{F}: codec 'constant': a bool value is a byte other than 0 and 1"),  # noqa: E501
    ("alias-after-constant", _chain("mixed", ["constant", "alias", "bytes"]), f"{M}: codec 'alias' at position 1 of the chain ['constant', 'alias', 'bytes']; 'alias' and 'constant' may only lead a chain, 'alias' first"),  # noqa: E501
    ("alias-after-bytes", _chain("obs/ee_states", ["bytes", "alias"]), f"{S}: codec 'alias' at position 1 of the chain ['bytes', 'alias']"),  # noqa: E501
    ("alias-only", _chain("obs/ee_states", ["alias"]), f"{S}: the chain ['alias'] has no codec for the stored columns after ['alias']"),  # noqa: E501
    ("version-1-file", _version(1), f"{S}: the chain ['alias', 'bytes'] uses ['alias'], which need episode format version 2; the file says version 1"),  # noqa: E501
]  # fmt: skip


@pytest.mark.parametrize(
    ("mutate", "message"), [c[1:] for c in COLUMN_CASES], ids=[c[0] for c in COLUMN_CASES]
)
def test_column_codec_header_sanity(column_bytes, mutate, message):
    obj, body = split_file(column_bytes)
    data = build_file(mutate(obj), body)
    with pytest.raises(CorruptEpisodeError, match=re.escape(message)):
        verify_episode_bytes(FILE, data, deep=True)


def test_column_stage_that_does_not_fit_the_blob(column_bytes):
    # consistent on its own, but the stored columns are not what the blob holds
    obj, body = split_file(column_bytes)
    obj["arrays"]["obs/ee_states"]["codecs"][0]["configuration"].update(
        columns=[0, 1], sources=[["obs/ee_pos", 0], ["obs/ee_pos", 1]]
    )
    with pytest.raises(
        CorruptEpisodeError,
        match=re.escape(
            f"{FILE}: key 'obs/ee_states': cannot decode: codec 'bytes': got 144 bytes, "
            "expected 192 for ArraySpec(dtype='float64', shape=(6, 4))"
        ),
    ):
        verify_episode_bytes(FILE, build_file(obj, body), deep=True)


def test_column_fields_are_covered_by_the_header_crc_and_checksum(column_bytes, tmp_path):
    # one digit of an alias source changed in place: the CRC-32 catches it (plain JSON,
    # version 2), as it catches one flipped bit of a compressed header (version 3) ...
    plain = _column_episode()[1].to_bytes(compress_header=False)[0]
    text = header_text(plain)
    assert text.count('["obs/ee_pos", 1]') >= 1
    raw = text.replace('["obs/ee_pos", 1]', '["obs/ee_pos", 0]', 1).encode()
    flipped = bytearray(column_bytes)
    flipped[PREAMBLE_SIZE + 20] ^= 1
    for data in (plain[:PREAMBLE_SIZE] + raw + plain[PREAMBLE_SIZE + len(raw) :], bytes(flipped)):
        with pytest.raises(
            CorruptEpisodeError, match=re.escape(f"{FILE}: corrupt header: CRC-32")
        ):
            parse_header(FILE, data, len(data))
    # ... and one rewritten with a valid CRC no longer matches the manifest's checksum
    path = tmp_path / "ds"
    with DatasetWriter(path, preset=FAST) as w:
        w.add_encoded(_column_episode()[1])
    ds = Dataset(path)
    assert ds.read_episode(0, ["obs/ee_states"])["obs/ee_states"].shape == (6, 6)
    file = ds.file(0)
    obj, body = split_file(open(file, "rb").read())
    obj["arrays"]["obs/ee_states"]["codecs"][0]["configuration"]["sources"][1][1] = 0
    with open(file, "wb") as f:
        f.write(build_file(obj, body, compress=True))
    with pytest.raises(CorruptEpisodeError, match="does not match the manifest's"):
        Dataset(path).read_episode(0, ["obs/ee_states"])


@settings(
    max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.data())
def test_fuzz_column_codec_values(column_bytes, data):
    obj, body = split_file(column_bytes)
    paths = [p for p in _paths(obj) if "codecs" in p]
    for _ in range(data.draw(st.integers(1, 3))):
        *head, last = data.draw(st.sampled_from(paths))
        target = obj
        try:
            for part in head:
                target = target[part]
            target[last] = data.draw(_near(target[last]))
        except (KeyError, IndexError, TypeError):
            continue
    _check_only_knonik_errors(build_file(json.dumps(obj).encode(), body, version=2))
