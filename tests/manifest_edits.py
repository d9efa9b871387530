"""Helpers for tests that edit a dataset's manifest by hand (hostile-input tests).

``edit_manifest`` loads the whole manifest (index + segments) as one document, lets
the test change it, and writes it back as a format-version-1 single document, the
layout older datasets have: so the same edits exercise the validation shared by both
layouts, with messages naming ``manifest.json``.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

from knonik_torchrl.format.io import LocalFileSystem
from knonik_torchrl.format.manifest import LEGACY_FORMAT_VERSION, MANIFEST
from knonik_torchrl.format.manifest_log import load_document

_INDEX_ONLY = ("generation", "num_episodes", "segments")


def manifest_document(path) -> dict[str, Any]:
    """The dataset's whole manifest as one dict (``episodes``, ``quarantine``, ...)."""
    return load_document(LocalFileSystem(), str(path))


def legacy_document(path) -> dict[str, Any]:
    """The dataset's manifest as the version-1 single document it would have been."""
    doc = {k: v for k, v in manifest_document(path).items() if k not in _INDEX_ONLY}
    for entry in doc["episodes"]:
        entry.pop("episode", None)
    return {**doc, "format_version": LEGACY_FORMAT_VERSION}


def write_legacy(path, doc: dict[str, Any]) -> None:
    (path / MANIFEST).write_text(json.dumps(doc))


def edit_manifest(path, change: Callable[[dict[str, Any]], None]) -> None:
    """Apply ``change`` to the whole manifest, written back in the version-1 layout."""
    doc = legacy_document(path)
    change(doc)
    write_legacy(path, doc)
