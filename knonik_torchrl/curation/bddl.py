"""Read the parts of a LIBERO BDDL problem the annotator needs: the language
instruction, the objects and their categories, the objects of interest, the goal.

BDDL is an s-expression file (``(define (problem ...) (:objects name - type ...)
(:language ...) ...)``); this is a small reader for those sections, not a planner.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = ["BddlProblem", "parse_bddl", "bddl_text_from_metadata"]


@dataclass(frozen=True)
class BddlProblem:
    """The annotator's view of a BDDL problem.

    Attributes:
        language: the ``(:language ...)`` instruction ("" when absent).
        objects: instance name -> category, from ``(:objects ...)``.
        fixtures: instance name -> category, from ``(:fixtures ...)``.
        of_interest: ``(:obj_of_interest ...)`` in order (LIBERO-Object: object, basket).
        goal: the ``(:goal ...)`` expression as text.
        problem: the problem name.
    """

    language: str = ""
    objects: dict[str, str] = field(default_factory=dict)
    fixtures: dict[str, str] = field(default_factory=dict)
    of_interest: tuple[str, ...] = ()
    goal: str = ""
    problem: str = ""

    @property
    def labels(self) -> list[str]:
        """Readable object categories (``alphabet_soup`` -> ``alphabet soup``), sorted."""
        return sorted({label(c) for c in self.objects.values()})

    @property
    def target(self) -> str | None:
        """Category of the first object of interest (the one to move), if any."""
        if not self.of_interest:
            return None
        name = self.of_interest[0]
        return label(self.objects.get(name, self.fixtures.get(name, name)))

    @property
    def destination(self) -> str | None:
        """Category of the second object of interest (where it goes), if any."""
        if len(self.of_interest) < 2:
            return None
        name = self.of_interest[1]
        return label(self.objects.get(name, self.fixtures.get(name, name)))


def label(category: str) -> str:
    """``"alphabet_soup"`` -> ``"alphabet soup"``; a trailing ``_1`` index is dropped."""
    return re.sub(r"_\d+$", "", category).replace("_", " ").strip()


def _section(text: str, name: str) -> str | None:
    """The body of ``(:name ...)``, with balanced parentheses, or ``None``."""
    m = re.search(r"\(\s*:" + re.escape(name) + r"\b", text, flags=re.IGNORECASE)
    if m is None:
        return None
    depth, i = 1, m.end()
    while i < len(text) and depth:
        depth += {"(": 1, ")": -1}.get(text[i], 0)
        i += 1
    return text[m.end() : i - 1].strip()


def _typed_names(body: str | None) -> dict[str, str]:
    out: dict[str, str] = {}
    if not body:
        return out
    pending: list[str] = []
    tokens = body.split()
    k = 0
    while k < len(tokens):
        if tokens[k] == "-" and k + 1 < len(tokens):
            for name in pending:
                out[name] = tokens[k + 1]
            pending = []
            k += 2
            continue
        pending.append(tokens[k])
        k += 1
    return out


def parse_bddl(text: str) -> BddlProblem:
    """Parse the sections of a BDDL problem the annotator uses.

    Examples:
        >>> p = parse_bddl('''(define (problem LIBERO_Floor_Manipulation)
        ...   (:language Pick the alphabet soup and place it in the basket)
        ...   (:objects alphabet_soup_1 - alphabet_soup basket_1 - basket)
        ...   (:obj_of_interest alphabet_soup_1 basket_1)
        ...   (:goal (And (In alphabet_soup_1 basket_1_contain_region))))''')
        >>> p.language
        'Pick the alphabet soup and place it in the basket'
        >>> p.labels, p.target, p.destination
        (['alphabet soup', 'basket'], 'alphabet soup', 'basket')
    """
    text = re.sub(r";[^\n]*", "", text)  # comments
    problem = re.search(r"\(\s*problem\s+([^\s()]+)", text)
    language = _section(text, "language") or ""
    interest = (_section(text, "obj_of_interest") or "").split()
    return BddlProblem(
        language=" ".join(language.split()),
        objects=_typed_names(_section(text, "objects")),
        fixtures=_typed_names(_section(text, "fixtures")),
        of_interest=tuple(interest),
        goal=" ".join((_section(text, "goal") or "").split()),
        problem=problem.group(1) if problem else "",
    )


def bddl_text_from_metadata(metadata: Mapping[str, Any]) -> str | None:
    """The BDDL text an episode's metadata carries or points to, if any.

    Looks at ``bddl_file_content`` / ``bddl`` (the text, as LIBERO's HDF5 attributes hold
    it), then ``bddl_file_name`` / ``bddl_file`` (a path, read when it exists), then the
    same inside ``hdf5_file_attrs`` (the source file's attributes, which ``knonik
    convert`` keeps on the first episode of each file) and ``problem_info``.
    """
    nested = metadata.get("hdf5_file_attrs")
    if isinstance(nested, Mapping):
        found = bddl_text_from_metadata(nested)
        if found is not None:
            return found
    for key in ("bddl_file_content", "bddl_content", "bddl"):
        v = metadata.get(key)
        if isinstance(v, str) and "(:" in v:
            return v
    for key in ("bddl_file_name", "bddl_file"):
        v = metadata.get(key)
        if isinstance(v, str) and v and os.path.isfile(v):
            with open(v, encoding="utf-8") as f:
                return f.read()
    info = metadata.get("problem_info")
    if isinstance(info, str):
        try:
            info = json.loads(info)
        except ValueError:
            info = None
    if isinstance(info, Mapping) and isinstance(info.get("bddl_file_content"), str):
        return str(info["bddl_file_content"])
    return None
