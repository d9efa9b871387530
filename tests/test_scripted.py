"""Geometry of the scripted LIBERO-Object policy (pure numpy, no simulator)."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from knonik_torchrl.envs.scripted import (
    METRES_PER_UNIT,
    PHASE_NAMES,
    PHASE_NAMES_JSON,
    Box,
    delta_action,
    grasp_point,
    merge_boxes,
    world_aabb,
)


def box(lo, hi) -> Box:
    return Box(np.asarray(lo, float), np.asarray(hi, float))


def test_phase_names_are_the_dataset_contract():
    assert PHASE_NAMES == ("approach", "grasp", "transport", "release", "retreat")
    assert json.loads(PHASE_NAMES_JSON) == list(PHASE_NAMES)


def test_world_aabb_identity_and_rotation():
    b = world_aabb(np.zeros(3), np.array([0.1, 0.2, 0.3]), np.array([1.0, 0.0, 0.0]), np.eye(3))
    np.testing.assert_allclose(b.lo, [0.9, -0.2, -0.3])
    np.testing.assert_allclose(b.hi, [1.1, 0.2, 0.3])
    # 90 degrees about z swaps the x and y extents; an offset centre is rotated too
    rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    b = world_aabb(np.array([0.1, 0.0, 0.0]), np.array([0.1, 0.2, 0.3]), np.zeros(3), rz.ravel())
    np.testing.assert_allclose(b.lo, [-0.2, 0.0, -0.3], atol=1e-12)
    np.testing.assert_allclose(b.hi, [0.2, 0.2, 0.3], atol=1e-12)


def test_world_aabb_45_degrees_grows():
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    b = world_aabb(np.zeros(3), np.array([1.0, 1.0, 1.0]), np.zeros(3), rz)
    np.testing.assert_allclose(b.hi[:2], [np.sqrt(2)] * 2)


def test_merge_boxes():
    m = merge_boxes([box([0, 0, 0], [1, 1, 1]), box([-1, 0.5, 0], [0.5, 2, 0.5])])
    np.testing.assert_allclose(m.lo, [-1, 0, 0])
    np.testing.assert_allclose(m.hi, [1, 2, 1])
    with pytest.raises(ValueError, match=re.escape("needs at least one box")):
        merge_boxes([])


def test_grasp_no_deeper_than_limit_below_top():
    tall = box([0, 0, 0], [0.05, 0.05, 0.20])
    np.testing.assert_allclose(grasp_point(tall, []), [0.025, 0.025, 0.165])
    flat = box([0, 0, 0], [0.08, 0.04, 0.02])  # shorter than the limit: grasp at centre
    np.testing.assert_allclose(grasp_point(flat, []), [0.04, 0.02, 0.01])


@pytest.mark.parametrize("side", [+1, -1], ids=["neighbour_at_plus_x", "neighbour_at_minus_x"])
def test_grasp_shifts_along_x_away_from_taller_neighbour(side):
    target = box([0.0, 0.0, 0.0], [0.08, 0.04, 0.02])  # long along x (cream cheese)
    # a taller can beside it in y (within the open hand's span) overlapping in x
    if side > 0:
        nb = box([0.06, -0.11, 0.0], [0.12, -0.05, 0.08])
    else:
        nb = box([-0.04, -0.11, 0.0], [0.02, -0.05, 0.08])
    g = grasp_point(target, [nb])
    assert (g[0] - 0.04) * side < 0  # moved away from the neighbour
    assert 0.0 < g[0] < 0.08  # still on the object
    assert g[1] == pytest.approx(0.02) and g[2] == pytest.approx(0.01)


def test_grasp_ignores_short_or_far_neighbours():
    target = box([0.0, 0.0, 0.0], [0.08, 0.04, 0.10])
    short = box([0.06, -0.11, 0.0], [0.12, -0.05, 0.02])  # below the grasp height
    far = box([0.06, 0.30, 0.0], [0.12, 0.36, 0.2])  # outside the hand's y span
    np.testing.assert_allclose(grasp_point(target, [short, far]), grasp_point(target, []))


def test_delta_action_scale_clip_and_gripper():
    a = delta_action(np.zeros(3), np.array([METRES_PER_UNIT / 2, -1.0, 0.0]), 1.0)
    np.testing.assert_allclose(a, [0.5, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    assert a.shape == (7,) and a.dtype == np.float64
