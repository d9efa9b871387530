"""Scripted pick-and-place on privileged simulator state (LIBERO-Object demonstrations).

The geometry helpers (:func:`world_aabb`, :func:`grasp_point`, :func:`delta_action`)
are pure numpy and unit-tested without the simulator; :class:`PickPlacePolicy`
reads MuJoCo's collision geoms of the object and basket subtrees each step.

Phases (stored per step as dataset ``phase``, int8):
0 approach (move above the object, descend), 1 grasp (close the gripper),
2 transport (lift, move above the basket, lower), 3 release (open the gripper),
4 retreat (move up with the gripper open).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "PHASE_NAMES",
    "PHASE_NAMES_JSON",
    "Box",
    "world_aabb",
    "merge_boxes",
    "grasp_point",
    "delta_action",
    "PickPlacePolicy",
]

PHASE_NAMES: tuple[str, ...] = ("approach", "grasp", "transport", "release", "retreat")
#: The ``phase_names`` attribute of every collected demo: ``phase[t]`` indexes this list.
PHASE_NAMES_JSON = json.dumps(list(PHASE_NAMES))
APPROACH, GRASP, TRANSPORT, RELEASE, RETREAT = range(5)

#: OSC_POSE maps an action of 1.0 to this many metres of end-effector motion per step.
METRES_PER_UNIT = 0.05


@dataclass(frozen=True)
class Box:
    """Axis-aligned box in world coordinates."""

    lo: np.ndarray
    hi: np.ndarray

    @property
    def center(self) -> np.ndarray:
        return (self.lo + self.hi) / 2.0

    @property
    def top(self) -> float:
        return float(self.hi[2])

    @property
    def size(self) -> np.ndarray:
        return self.hi - self.lo


def world_aabb(center: np.ndarray, half: np.ndarray, pos: np.ndarray, mat: np.ndarray) -> Box:
    """World AABB of a local box (``center``, ``half`` sizes) placed at ``pos``/``mat``.

    Args:
        center: ``(3,)`` box centre in the geom frame (MuJoCo ``geom_aabb[:3]``).
        half: ``(3,)`` half sizes (``geom_aabb[3:]``).
        pos: ``(3,)`` geom position in the world (``geom_xpos``).
        mat: ``(3, 3)`` or ``(9,)`` rotation (``geom_xmat``).

    Returns:
        The enclosing world-aligned :class:`Box`.

    Examples:
        >>> b = world_aabb(np.zeros(3), np.array([1.0, 2.0, 3.0]), np.ones(3), np.eye(3))
        >>> b.lo, b.hi
        (array([ 0., -1., -2.]), array([2., 3., 4.]))
    """
    rot = np.asarray(mat, dtype=np.float64).reshape(3, 3)
    c = np.asarray(pos, dtype=np.float64) + rot @ np.asarray(center, dtype=np.float64)
    extent = np.abs(rot) @ np.asarray(half, dtype=np.float64)
    return Box(c - extent, c + extent)


def merge_boxes(boxes: list[Box]) -> Box:
    """Smallest box containing every box of ``boxes`` (non-empty)."""
    if not boxes:
        raise ValueError("merge_boxes() needs at least one box; got an empty list")
    lo = np.min([b.lo for b in boxes], axis=0)
    hi = np.max([b.hi for b in boxes], axis=0)
    return Box(lo, hi)


def grasp_point(
    target: Box,
    neighbours: list[Box],
    *,
    max_depth: float = 0.035,
    hand_half_x: float = 0.04,
    hand_half_y: float = 0.105,
    margin: float = 0.006,
    edge: float = 0.012,
) -> np.ndarray:
    """Where to close the gripper on ``target``.

    The grasp is at the object's x/y centre, no lower than ``max_depth`` below its
    top (and not below its centre for short objects). The Panda hand with open
    fingers spans about ``+-hand_half_y`` along y (the fingers open along y) and
    ``+-hand_half_x`` along x. A neighbour taller than the grasp height whose box
    meets that footprint would be hit on the way down, so the grasp shifts along x
    (the object's extent permitting, keeping ``edge`` of the object between the
    fingers) until the footprint clears it.

    Args:
        target: the object's box.
        neighbours: boxes of the other movable objects.

    Keyword Args:
        max_depth: deepest grasp below the top, in metres.
        hand_half_x: half extent of the hand along x.
        hand_half_y: half extent of the open hand along y.
        margin: extra clearance to a neighbour.
        edge: the grasp stays this far inside the object's x extent.

    Returns:
        ``(3,)`` world position for the end effector.

    Examples:
        >>> obj = Box(np.array([0.0, 0.0, 0.0]), np.array([0.08, 0.04, 0.02]))
        >>> grasp_point(obj, [])
        array([0.04, 0.02, 0.01])
        >>> tall = Box(np.array([0.06, -0.12, 0.0]), np.array([0.12, -0.06, 0.08]))
        >>> bool(grasp_point(obj, [tall])[0] < 0.04)
        True
    """
    c = target.center
    z = max(target.top - max_depth, float(c[2]))
    gx, gy = float(c[0]), float(c[1])
    lo_x = float(target.lo[0]) + edge
    hi_x = float(target.hi[0]) - edge
    if lo_x > hi_x:
        lo_x = hi_x = gx
    for _ in range(3):  # a few passes: one shift may bring another neighbour in
        moved = False
        for nb in neighbours:
            if nb.top <= z:
                continue
            if nb.hi[1] < gy - hand_half_y or nb.lo[1] > gy + hand_half_y:
                continue
            if nb.hi[0] < gx - hand_half_x - margin or nb.lo[0] > gx + hand_half_x + margin:
                continue
            if float(nb.center[0]) > gx:
                want = float(nb.lo[0]) - hand_half_x - margin
            else:
                want = float(nb.hi[0]) + hand_half_x + margin
            new = float(np.clip(want, lo_x, hi_x))
            if abs(new - gx) > 1e-9:
                gx, moved = new, True
        if not moved:
            break
    return np.array([gx, gy, z])


def delta_action(
    ee_pos: np.ndarray, goal: np.ndarray, gripper: float, *, gain: float = 1.0
) -> np.ndarray:
    """7-D OSC_POSE action moving the end effector toward ``goal``.

    Position entries are ``gain * (goal - ee_pos) / 5 cm`` clipped to ``[-1, 1]``,
    rotation entries are zero, the last entry is ``gripper`` (-1 open, +1 close).

    Examples:
        >>> delta_action(np.zeros(3), np.array([0.01, -0.2, 0.0]), -1.0)
        array([ 0.2, -1. ,  0. ,  0. ,  0. ,  0. , -1. ])
    """
    d = gain * (np.asarray(goal, dtype=np.float64) - np.asarray(ee_pos)) / METRES_PER_UNIT
    action = np.zeros(7)
    action[:3] = np.clip(d, -1.0, 1.0)
    action[6] = gripper
    return action


def _subtree_bodies(model: Any, root: int) -> list[int]:
    parents = np.asarray(model.body_parentid)
    out = [root]
    for b in range(root + 1, model.nbody):
        p = b
        while p not in (0, root) and p != parents[p]:
            p = int(parents[p])
        if p == root:
            out.append(b)
    return out


def body_box(sim: Any, body_name: str) -> Box:
    """World AABB of the collision geoms in the subtree rooted at ``body_name``."""
    model, data = sim.model, sim.data
    root = model.body_name2id(body_name)
    bodies = set(_subtree_bodies(model, root))
    boxes = []
    for g in range(model.ngeom):
        if int(model.geom_bodyid[g]) not in bodies:
            continue
        if model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0:
            continue
        aabb = model.geom_aabb[g]
        boxes.append(world_aabb(aabb[:3], aabb[3:], data.geom_xpos[g], data.geom_xmat[g]))
    if not boxes:
        raise ValueError(f"body {body_name!r} has no collision geoms in its subtree")
    return merge_boxes(boxes)


@dataclass
class PickPlacePolicy:
    """Scripted pick-and-place of ``target`` into ``basket`` (LIBERO-Object).

    Call :meth:`__call__` each step with the current end-effector position; it
    returns ``(action, phase)``. :meth:`done` is True once the retreat finished.

    Args:
        sim: robosuite ``MjSim`` (``env.sim``).
        target: root body name of the object to pick.
        basket: root body name of the basket.
        others: root body names of the other movable objects.
        max_depth: deepest grasp below the object's top (metres).
        release_push: downward end-effector motion per release step (metres).
        release_depth: how far below "object bottom 1 cm above the rim" the object is
            lowered before the gripper opens, the fingertips staying 2 cm above the
            rim. Tall gable-top cartons otherwise stay hooked on a fingertip.
    """

    sim: Any
    target: str
    basket: str
    others: list[str] = field(default_factory=list)
    hover: float = 0.10
    carry_clearance: float = 0.10
    close_steps: int = 12
    open_steps: int = 10
    retreat_steps: int = 10
    tol: float = 0.012
    stall_steps: int = 8
    max_depth: float = 0.035
    release_push: float = 0.0
    release_depth: float = 0.06

    def __post_init__(self) -> None:
        self.phase = APPROACH
        self._sub = 0  # sub-stage inside a phase
        self._count = 0
        self._grasp: np.ndarray | None = None
        self.finished = False
        self._best_z = np.inf
        self._stall = 0

    def _boxes(self) -> tuple[Box, Box, list[Box]]:
        t = body_box(self.sim, self.target)
        b = body_box(self.sim, self.basket)
        o = [body_box(self.sim, n) for n in self.others]
        return t, b, o

    def __call__(self, ee_pos: np.ndarray) -> tuple[np.ndarray, int]:
        ee = np.asarray(ee_pos, dtype=np.float64)
        target, basket, others = self._boxes()
        phase = self.phase
        if phase == APPROACH:
            grasp = grasp_point(target, others, max_depth=self.max_depth)
            self._grasp = grasp
            if self._sub == 0:  # above the grasp, clear of every object
                tallest = max(o.top for o in [target, *others])
                above = np.array(
                    [grasp[0], grasp[1], max(target.top + self.hover, tallest + 0.02)]
                )
                if np.linalg.norm((above - ee)[:2]) < self.tol:
                    self._sub = 1
                return delta_action(ee, above, -1.0), APPROACH
            # descend; close once there, or once the descent stalls (contact)
            if float(ee[2]) < self._best_z - 1e-3:
                self._best_z, self._stall = float(ee[2]), 0
            else:
                self._stall += 1
            if np.linalg.norm(grasp - ee) < 0.008 or self._stall >= self.stall_steps:
                self.phase, self._count = GRASP, 0
            return delta_action(ee, grasp, -1.0), APPROACH
        if phase == GRASP:
            self._count += 1
            if self._count >= self.close_steps:
                self.phase, self._sub = TRANSPORT, 0
            return delta_action(ee, self._grasp if self._grasp is not None else ee, 1.0), GRASP
        if phase == TRANSPORT:
            # lift, move above the basket, lower to just above its rim
            bc = basket.center
            obj_below = ee[2] - target.lo[2]  # hanging length of the object
            carry_z = max(o.top for o in [basket, *others]) + obj_below + 0.03
            if self._sub == 0:
                goal = np.array([ee[0], ee[1], carry_z])
                if ee[2] > carry_z - 0.02:
                    self._sub = 1
                return delta_action(ee, goal, 1.0), TRANSPORT
            drop_z = basket.top + obj_below + 0.01
            if self.release_depth > 0:  # lower the object into the basket, fingertips
                # (1.3 cm below the end effector) staying above the rim
                drop_z = max(drop_z - self.release_depth, basket.top + 0.02)
            goal = np.array([bc[0], bc[1], max(drop_z, ee[2]) if self._sub == 1 else drop_z])
            if self._sub == 1 and np.linalg.norm((goal - ee)[:2]) < self.tol:
                self._sub = 2
            if self._sub == 2 and abs(ee[2] - drop_z) < 0.015:
                self.phase, self._count = RELEASE, 0
            return delta_action(ee, goal, 1.0), TRANSPORT
        if phase == RELEASE:
            self._count += 1
            if self._count >= self.open_steps:
                self.phase, self._count = RETREAT, 0
            push = np.array([0.0, 0.0, -self.release_push])
            return delta_action(ee, ee + push, -1.0), RELEASE
        # RETREAT
        self._count += 1
        if self._count >= self.retreat_steps:
            self.finished = True
        return delta_action(ee, ee + np.array([0.0, 0.0, 0.05]), -1.0), RETREAT
