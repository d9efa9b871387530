"""Free-text episode descriptions behind one small interface.

A :class:`Describer` turns a few key frames plus the structured annotation into a
sentence. :class:`TemplateDescriber` (built in, no model) writes it from the
annotation; :class:`TransformersDescriber` asks a vision-language model loaded from a
local directory the user passes, through ``transformers`` (an optional dependency).
Nothing is ever downloaded: models load with ``local_files_only=True``.
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

from knonik_torchrl.errors import VisionLanguageUnavailableError

__all__ = [
    "Describer",
    "TemplateDescriber",
    "TransformersDescriber",
    "VisionLanguageUnavailableError",
    "transformers_available",
    "load_describer",
]


@runtime_checkable
class Describer(Protocol):
    """Writes one free-text description of an episode."""

    name: str

    def describe(self, frames: Sequence[np.ndarray], annotation: Mapping[str, Any]) -> str:
        """``frames``: a few (H, W, 3) uint8 key frames in time order;
        ``annotation``: the built-in annotator's result for the episode."""
        ...


class TemplateDescriber:
    """The built-in describer: a sentence from the phases, objects and outcome.

    Examples:
        >>> TemplateDescriber().describe([], {"target_object": "ketchup",
        ...     "destination": "basket", "success": True,
        ...     "phases": [{"phase": "approach", "start": 0, "end": 30},
        ...                {"phase": "grasp", "start": 30, "end": 42}]})
        ... # doctest: +NORMALIZE_WHITESPACE
        'The robot approaches the ketchup (steps 0-30), grasps the ketchup (steps 30-42);
        the basket is the goal. The episode succeeds.'
    """

    name = "template"

    _VERBS = {
        "approach": "approaches {obj}",
        "grasp": "grasps {obj}",
        "transport": "carries {obj} to {dst}",
        "release": "releases {obj}",
        "retreat": "moves away",
    }

    def describe(self, frames: Sequence[np.ndarray], annotation: Mapping[str, Any]) -> str:
        obj = f"the {annotation['target_object']}" if annotation.get("target_object") else (
            "the object")
        dst = f"the {annotation['destination']}" if annotation.get("destination") else (
            "the goal")
        parts = [
            self._VERBS.get(p["phase"], p["phase"]).format(obj=obj, dst=dst)
            + f" (steps {p['start']}-{p['end']})"
            for p in annotation.get("phases", [])
        ]
        text = "The robot " + (", ".join(parts) if parts else "does not move")
        if annotation.get("destination") and not any(
            p["phase"] == "transport" for p in annotation.get("phases", [])
        ):
            text += f"; {dst} is the goal"
        outcome = annotation.get("success")
        if outcome is True:
            text += ". The episode succeeds."
        elif outcome is False:
            text += ". The episode fails."
        else:
            text += "."
        return text


def transformers_available() -> bool:
    """Whether the optional ``transformers`` package is importable."""
    return importlib.util.find_spec("transformers") is not None


class TransformersDescriber:
    """A local vision-language model through ``transformers``' ``image-text-to-text`` or
    ``image-to-text`` pipeline.

    Args:
        model_dir: a directory with the model's config, weights and processor files.

    Keyword Args:
        max_new_tokens: length of the generated description.
        task: the pipeline task (default: tried in the order above).

    Raises:
        VisionLanguageUnavailableError: ``transformers`` is not installed, the directory
            does not exist, or the model cannot be loaded from it.
    """

    name = "transformers"

    def __init__(self, model_dir: str | os.PathLike[str], *, max_new_tokens: int = 60,
                 task: str | None = None) -> None:
        path = os.fspath(model_dir)
        if not transformers_available():
            raise VisionLanguageUnavailableError(
                f"a vision-language model was requested ({path}) but the 'transformers' "
                "package is not installed; install it (pip install transformers) or omit "
                "--vlm to use the built-in annotator"
            )
        if not os.path.isdir(path):
            raise VisionLanguageUnavailableError(
                f"vision-language model directory {path!r} does not exist; pass a local "
                "directory holding the model (nothing is downloaded)"
            )
        # never reach a model hub, whatever the environment says
        os.environ["HF_HUB_OFFLINE"] = "1"
        os.environ["TRANSFORMERS_OFFLINE"] = "1"
        from transformers import pipeline  # optional dependency, loaded only here

        errors = []
        for t in [task] if task else ["image-text-to-text", "image-to-text"]:
            try:
                self._pipe = pipeline(t, model=path, model_kwargs={"local_files_only": True})
                self._task = t
                break
            except Exception as exc:  # noqa: BLE001 - report every attempt
                errors.append(f"{t}: {exc}")
        else:
            raise VisionLanguageUnavailableError(
                f"could not load a vision-language model from {path!r}: " + "; ".join(errors)
            )
        self.max_new_tokens = max_new_tokens
        self.model_dir = path

    def describe(self, frames: Sequence[np.ndarray], annotation: Mapping[str, Any]) -> str:
        from PIL import Image

        if not frames:
            return ""
        image = Image.fromarray(np.concatenate(list(frames), axis=1))
        hint = annotation.get("language_instruction") or "a robot manipulation task"
        prompt = (f"These frames show a robot doing: {hint}. Describe what the robot does "
                  "and whether it succeeds, in one sentence.")
        if self._task == "image-text-to-text":
            out = self._pipe(images=image, text=prompt, max_new_tokens=self.max_new_tokens)
        else:
            out = self._pipe(image, max_new_tokens=self.max_new_tokens)
        first = out[0] if isinstance(out, list) and out else out
        if isinstance(first, Mapping):
            text = first.get("generated_text", "")
            if isinstance(text, list):  # chat format: the last message is the answer
                text = text[-1].get("content", "") if text else ""
            return str(text).strip()
        return str(first).strip()


def load_describer(model_dir: str | os.PathLike[str] | None = None) -> Describer:
    """The describer for ``model_dir``; :class:`TemplateDescriber` when it is ``None``."""
    if model_dir is None:
        return TemplateDescriber()
    return TransformersDescriber(model_dir)
