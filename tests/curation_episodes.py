"""Synthetic pick-and-place episodes for the curation tests (no simulator).

A kinematic stand-in for the LIBERO scripted collector: the same phases (approach,
grasp, transport, release, retreat), the same OSC-style delta actions (clipped to
[-1, 1], 1.0 = 5 cm, zero rotation, gripper -1 open / +1 close), a lagged end
effector, fingers that stop on the object, success while the gripper opens above the
basket, and two rendered cameras. Each seed gives different object and basket placements.
"""

from __future__ import annotations

import numpy as np

METRES = 0.05
TABLE_Z = 0.90


def _action(ee, goal, grip):
    a = np.zeros(7)
    a[:3] = np.clip((goal - ee) / METRES, -1, 1)
    a[6] = grip
    return a


def _render(world_xy, ee, q, obj, basket, size, *, eye):
    """A simple top-down scene: textured table, basket outline, object, gripper."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    if eye:  # camera on the hand: a window centred on the end effector, zoom by height
        span = 0.10 + 1.2 * max(ee[2] - TABLE_Z, 0.02)
        cx, cy = ee[0], ee[1]
    else:
        span, cx, cy = 0.9, 0.0, 0.0
    wx = cx + (xx / size - 0.5) * span
    wy = cy + (yy / size - 0.5) * span
    img = np.empty((size, size, 3), np.float32)
    tex = 45 * np.sign(np.sin(wx * 90) * np.sin(wy * 90)) + 10 * np.sin(wx * 17 + wy * 11)
    img[..., 0] = 150 + tex
    img[..., 1] = 120 + 0.5 * tex
    img[..., 2] = 90 + 0.3 * tex
    bx, by, bh = basket
    ring = (np.abs(wx - bx) < bh) & (np.abs(wy - by) < bh)
    inner = (np.abs(wx - bx) < bh - 0.015) & (np.abs(wy - by) < bh - 0.015)
    img[ring & ~inner] = (60, 40, 20)
    ox, oy, oz = obj
    o = (np.abs(wx - ox) < 0.025) & (np.abs(wy - oy) < 0.025)
    shade = 1.0 + 2.0 * (oz - TABLE_Z)
    img[o] = np.array([40, 90, 210]) * shade
    if not eye:  # front view: height shows as a vertical offset; the arm is a thick bar
        hx, hy = ee[0], ee[1] - 1.5 * (ee[2] - TABLE_Z)
        base = np.array([0.0, -0.45])
        d = np.array([hx, hy]) - base
        u = np.clip(((wx - base[0]) * d[0] + (wy - base[1]) * d[1]) / (d @ d + 1e-9), 0, 1)
        dist = np.hypot(wx - base[0] - u * d[0], wy - base[1] - u * d[1])
        bar = dist < 0.035
        img[bar] = (200, 200, 205)
        img[bar & (np.sin(u * 40) > 0)] = (120, 120, 130)  # the links' joints
        g = (np.abs(wx - hx) < 0.012 + 0.3 * q) & (np.abs(wy - hy) < 0.02)
        img[g] = (30, 30, 30)
    else:
        fingers = (np.abs(np.abs(xx - size / 2) - (2 + 250 * q)) < 2) & (yy > size * 0.7)
        img[fingers] = (20, 20, 20)
    return np.clip(img, 0, 255).astype(np.uint8)


def pick_place_episode(seed: int = 0, *, size: int = 64, close_steps: int = 12,
                       open_steps: int = 10, retreat_steps: int = 10) -> dict[str, np.ndarray]:
    """One successful scripted pick-and-place episode with its ``phase`` log."""
    rng = np.random.default_rng(seed)
    obj = np.array([rng.uniform(-0.15, 0.05), rng.uniform(-0.2, 0.0), TABLE_Z + 0.04])
    basket = (rng.uniform(0.05, 0.2), rng.uniform(0.1, 0.25), 0.06)
    ee = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 1.15])
    vel = np.zeros(3)
    q = 0.04
    grasp = obj + np.array([0, 0, 0.005])
    phase, sub, count = 0, 0, 0
    held = False
    rows: dict[str, list] = {k: [] for k in (
        "actions", "ee_pos", "ee_ori", "gripper", "joints", "obj", "phase", "agent", "eye",
        "reward")}
    success = False
    for t in range(400):
        # policy (mirrors knonik_torchrl.envs.scripted.PickPlacePolicy)
        if phase == 0:
            if sub == 0:
                goal = np.array([grasp[0], grasp[1], 1.10])
                if np.linalg.norm((goal - ee)[:2]) < 0.012:
                    sub = 1
                a = _action(ee, goal, -1.0)
            else:
                a = _action(ee, grasp, -1.0)
                if np.linalg.norm(grasp - ee) < 0.008:
                    phase, count = 1, 0
            p = 0
        elif phase == 1:
            count += 1
            p = 1
            if count >= close_steps:
                phase, sub = 2, 0
            a = _action(ee, grasp, 1.0)
        elif phase == 2:
            p = 2
            carry = 1.10
            if sub == 0:
                goal = np.array([ee[0], ee[1], carry])
                if ee[2] > carry - 0.02:
                    sub = 1
            else:
                drop = TABLE_Z + 0.13
                goal = np.array([basket[0], basket[1], max(drop, ee[2]) if sub == 1 else drop])
                if sub == 1 and np.linalg.norm((goal - ee)[:2]) < 0.012:
                    sub = 2
                if sub == 2 and abs(ee[2] - drop) < 0.015:
                    phase, count = 3, 0
            a = _action(ee, goal, 1.0)
        elif phase == 3:
            p = 3
            count += 1
            if count >= open_steps:
                phase, count = 4, 0
            a = _action(ee, ee, -1.0)
        else:
            p = 4
            count += 1
            a = _action(ee, ee + np.array([0, 0, 0.05]), -1.0)
        # record the observation that the action was chosen from
        rows["actions"].append(a)
        rows["phase"].append(p)
        rows["ee_pos"].append(ee.copy())
        rows["ee_ori"].append(np.array([np.pi, 0.0, 0.0]) + 1e-3 * np.sin(0.1 * t + seed))
        rows["gripper"].append(np.array([q, -q]))
        rows["joints"].append(np.concatenate([ee, np.sin(ee * 3), [q * 10]]))
        rows["obj"].append(obj.copy())
        rows["agent"].append(_render(None, ee, q, obj, basket, size, eye=False))
        rows["eye"].append(_render(None, ee, q, obj, basket, size, eye=True))
        in_basket = abs(obj[0] - basket[0]) < 0.05 and abs(obj[1] - basket[1]) < 0.05
        success = success or (in_basket and phase >= 3 and q > 0.03)
        rows["reward"].append(1 if success else 0)
        # dynamics: lagged end effector, fingers close until they meet the object
        vel = 0.4 * vel + 0.15 * a[:3] * METRES
        ee = ee + vel
        near = np.linalg.norm(obj - ee) < 0.03
        target_q = 0.04 if a[6] < 0 else (0.021 if (near or held) else 0.0)
        q = q + np.clip(target_q - q, -0.006, 0.006)
        held = a[6] > 0 and q < 0.03 and (near or held)
        if held:
            obj = ee - np.array([0, 0, 0.005])
        elif obj[2] > TABLE_Z + 0.04:
            obj = obj + np.array([0, 0, max(-0.03, TABLE_Z + 0.04 - obj[2])])
        if phase == 4 and count >= retreat_steps:
            break
    T = len(rows["actions"])
    rewards = np.array(rows["reward"], np.uint8)
    return {
        "actions": np.array(rows["actions"]),
        "obs/agentview_rgb": np.stack(rows["agent"]),
        "obs/eye_in_hand_rgb": np.stack(rows["eye"]),
        "obs/ee_pos": np.array(rows["ee_pos"]),
        "obs/ee_ori": np.array(rows["ee_ori"]),
        "obs/gripper_states": np.array(rows["gripper"]),
        "obs/joint_states": np.array(rows["joints"]),
        "rewards": rewards,
        "dones": rewards.copy(),
        "states": np.concatenate([np.array(rows["ee_pos"]), np.array(rows["obj"]),
                                  np.arange(T)[:, None] * 0.0 + seed], axis=1),
        "phase": np.array(rows["phase"], np.int8),
    }


_CACHE: dict[tuple[int, int], dict[str, np.ndarray]] = {}


def cached_episode(seed: int, size: int = 64) -> dict[str, np.ndarray]:
    """:func:`pick_place_episode`, generated once per session; returns a fresh copy."""
    key = (seed, size)
    if key not in _CACHE:
        _CACHE[key] = pick_place_episode(seed, size=size)
    return {k: v.copy() for k, v in _CACHE[key].items()}


def write_dataset(path, episodes, *, preset: str = "lossless", metadata=None) -> str:
    """Write episodes to a Knonik dataset at ``path``; returns the path as str."""
    from knonik_torchrl.format import DatasetWriter

    with DatasetWriter(str(path), preset=preset) as w:
        for i, ep in enumerate(episodes):
            meta = {"task": "synthetic pick and place", "demo_id": i}
            if metadata is not None:
                meta.update(metadata[i] if isinstance(metadata, list) else metadata)
            w.add_episode(ep, metadata=meta)
    return str(path)
