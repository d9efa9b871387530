"""Describers: the built-in template, the interface, and the optional transformers backend."""

from __future__ import annotations

import importlib.util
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
