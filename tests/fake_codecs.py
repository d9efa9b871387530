"""Codecs that lie, for tests of the verification that guards lossless encoding.

Import into a test module: ``from fake_codecs import NotLossless``.
"""

from __future__ import annotations

import numpy as np

from knonik_torchrl.format.codecs import Codec
from knonik_torchrl.format.codecs.base import register_codec


@register_codec
class NotLossless(Codec):
    """Claims to be lossless and is not: it stores zeros, so verification must catch it."""

    name = "test_broken"
    kind = "array_to_bytes"

    def __eq__(self, other):
        return isinstance(other, NotLossless)

    def __hash__(self):
        return 0

    def to_json(self):
        return {"name": self.name, "configuration": {}}

    def encode(self, data):
        return np.zeros_like(data).tobytes()

    def decode(self, data, spec):
        return np.frombuffer(data, dtype=spec.np_dtype).reshape(spec.shape)
