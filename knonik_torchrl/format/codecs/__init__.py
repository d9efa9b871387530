"""Codecs and their registry (zarr-python v3 style); see :mod:`.base`."""

from knonik_torchrl.format.codecs.array import Bytes, Delta, Shuffle, Zstd
from knonik_torchrl.format.codecs.base import (
    Codec,
    CodecChain,
    chain_decode_workspace,
    chain_from_json,
    chain_is_lossless,
    chain_to_json,
    check_chain,
    decode_chain,
    encode_chain,
    get_codec,
    register_codec,
    registered_codecs,
)
from knonik_torchrl.format.codecs.lowdim import Alias, Constant
from knonik_torchrl.format.codecs.video import FFV1, SVTAV1, X264, X264RGB, X265, YCOCGX264

__all__ = [
    "Codec",
    "CodecChain",
    "register_codec",
    "registered_codecs",
    "get_codec",
    "chain_from_json",
    "chain_to_json",
    "chain_is_lossless",
    "chain_decode_workspace",
    "check_chain",
    "encode_chain",
    "decode_chain",
    "Bytes",
    "Shuffle",
    "Delta",
    "Zstd",
    "Alias",
    "Constant",
    "YCOCGX264",
    "X264RGB",
    "FFV1",
    "X264",
    "X265",
    "SVTAV1",
]
