"""Describers: the built-in template, the interface, and the optional transformers backend."""

from __future__ import annotations

import importlib.util
import os
import re

import pytest

from knonik_torchrl.curation import vlm
from knonik_torchrl.curation.vlm import (
    Describer,
    TemplateDescriber,
    TransformersDescriber,
    VisionLanguageUnavailableError,
    load_describer,
)


def test_template_is_the_default_and_a_describer():
    d = load_describer(None)
    assert isinstance(d, TemplateDescriber) and isinstance(d, Describer)
    text = d.describe([], {"phases": [], "success": False})
    assert text == "The robot does not move. The episode fails."


def test_missing_transformers_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setattr(vlm, "transformers_available", lambda: False)
    with pytest.raises(VisionLanguageUnavailableError,
                       match=re.escape("the 'transformers' package is not installed")):
        load_describer(tmp_path)
    with pytest.raises(ImportError):  # also a built-in ImportError
        TransformersDescriber(tmp_path)


@pytest.mark.skipif(importlib.util.find_spec("transformers") is None,
                    reason="transformers is not installed (optional)")
def test_missing_model_directory(tmp_path):
    with pytest.raises(VisionLanguageUnavailableError, match="does not exist"):
        TransformersDescriber(tmp_path / "nope")


def test_curation_never_imports_torch_or_transformers():
    import subprocess
    import sys

    code = ("import sys, knonik_torchrl.curation as c; c.annotate_episode; "
            "print('torch' in sys.modules, 'transformers' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


class _FakePipeline:
    def __init__(self, task, model, model_kwargs):
        if task != "image-to-text":
            raise ValueError(f"no {task} head in this model")
        self.model, self.kwargs = model, model_kwargs
        self.seen = []

    def __call__(self, image, max_new_tokens):
        self.seen.append(image.size)
        return [{"generated_text": " a robot puts a can in a basket "}]


def test_transformers_backend_glue_with_a_stand_in_pipeline(monkeypatch, tmp_path):
    import sys
    import types

    import numpy as np

    fake = types.ModuleType("transformers")
    fake.pipeline = _FakePipeline  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "transformers", fake)
    monkeypatch.setattr(vlm, "transformers_available", lambda: True)
    for var in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE"):
        monkeypatch.setenv(var, "0")  # restored after the test
    d = load_describer(tmp_path)
    assert os.environ["HF_HUB_OFFLINE"] == "1"
    assert isinstance(d, TransformersDescriber) and d._task == "image-to-text"
    assert d._pipe.kwargs == {"local_files_only": True}
    frames = [np.zeros((8, 8, 3), np.uint8)] * 3
    assert d.describe(frames, {"language_instruction": "x"}) == "a robot puts a can in a basket"
    assert d._pipe.seen == [(24, 8)]  # the key frames side by side
    assert d.describe([], {}) == ""
