"""BDDL problems: language, objects, objects of interest, goal; where metadata keeps them."""

from __future__ import annotations

import importlib.util
import json
import os

import pytest

from knonik_torchrl.curation.bddl import bddl_text_from_metadata, label, parse_bddl

TEXT = """(define (problem LIBERO_Floor_Manipulation)
  (:domain robosuite)
  (:language Pick the alphabet soup and place it in the basket)
  ; a comment (with parentheses)
  (:regions (bin_region (:target floor) (:ranges ((-0.01 0.25 0.01 0.27)))))
  (:fixtures floor - floor)
  (:objects
    alphabet_soup_1 - alphabet_soup
    basket_1 - basket
    milk_1 milk_2 - milk
  )
  (:obj_of_interest alphabet_soup_1 basket_1)
  (:goal (And (In alphabet_soup_1 basket_1_contain_region)))
)"""


def test_parse_sections():
    p = parse_bddl(TEXT)
    assert p.problem == "LIBERO_Floor_Manipulation"
    assert p.language == "Pick the alphabet soup and place it in the basket"
    assert p.objects == {"alphabet_soup_1": "alphabet_soup", "basket_1": "basket",
                         "milk_1": "milk", "milk_2": "milk"}
    assert p.fixtures == {"floor": "floor"}
    assert p.labels == ["alphabet soup", "basket", "milk"]
    assert (p.target, p.destination) == ("alphabet soup", "basket")
    assert p.goal == "(And (In alphabet_soup_1 basket_1_contain_region))"


def test_missing_sections_are_empty():
    p = parse_bddl("(define (problem x))")
    assert (p.language, p.objects, p.target, p.destination) == ("", {}, None, None)
    assert label("bbq_sauce_1") == "bbq sauce"


def test_text_from_metadata(tmp_path):
    assert bddl_text_from_metadata({"bddl_file_content": TEXT}) == TEXT
    f = tmp_path / "p.bddl"
    f.write_text(TEXT)
    assert bddl_text_from_metadata({"bddl_file_name": str(f)}) == TEXT
    assert bddl_text_from_metadata({"bddl_file_name": str(tmp_path / "missing.bddl")}) is None
    info = json.dumps({"bddl_file_content": TEXT})
    assert bddl_text_from_metadata({"problem_info": info}) == TEXT
    assert bddl_text_from_metadata({"task": "x"}) is None


def _libero_object_bddl_dir():
    spec = importlib.util.find_spec("libero")
    if spec is None or not spec.submodule_search_locations:
        return None
    d = os.path.join(list(spec.submodule_search_locations)[0], "libero", "bddl_files",
                     "libero_object")
    return d if os.path.isdir(d) else None


@pytest.mark.skipif(_libero_object_bddl_dir() is None,
                    reason="LIBERO's BDDL files are not installed (pip install -e '.[libero]')")
def test_every_libero_object_problem():
    d = _libero_object_bddl_dir()
    files = sorted(f for f in os.listdir(d) if f.endswith(".bddl"))
    assert len(files) == 10
    for f in files:
        with open(os.path.join(d, f)) as fh:
            p = parse_bddl(fh.read())
        assert p.language.lower().startswith("pick")
        assert p.destination == "basket"
        assert p.target is not None and p.target.replace(" ", "_") in f
        assert len(p.objects) >= 3
