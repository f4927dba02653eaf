"""Kinematic manipulation: the gripper moves, grasps, carries and drops; goals are predicates.

Compiled over the whole batch of environments. Objects rest on the table or on another object
(``rest_on``); what rests on a carried object is carried with it; a released object drops onto
the highest support under its centre (into a container, onto any other object's top, or onto
the table).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from vlarmor.envs.tabletop import scene

# Goal predicate codes: (code, a, b). b is an object slot, or a region index for AT_REGION.
ON, IN, AT_REGION, LEFT_OF, RIGHT_OF = 0, 1, 2, 3, 4
PREDICATES = {"on": ON, "in": IN, "at": AT_REGION, "left_of": LEFT_OF, "right_of": RIGHT_OF}
# Regions of the table: x_lo, x_hi, y_lo, y_hi.
REGIONS = {
    "left": (-0.34, -0.14, -0.25, 0.25),
    "right": (0.14, 0.34, -0.25, 0.25),
    "front": (-0.30, 0.30, -0.27, -0.12),
    "back": (-0.30, 0.30, 0.12, 0.27),
}
REGION_NAMES = list(REGIONS)
REGION_ARRAY = np.array([REGIONS[r] for r in REGION_NAMES])
SIDE_GAP = 0.06  # how far left/right "left of" means
SIDE_BAND = 0.12  # how far off the same row it may be


@njit(cache=True, inline="always")
def _contains(c, half, shape, cx, cy, yaw, px, py):
    dx, dy = px - cx, py - cy
    if shape[c] == scene.CYLINDER:
        return dx * dx + dy * dy <= half[c, 0] * half[c, 0]
    co, si = np.cos(yaw), np.sin(yaw)
    return abs(co * dx + si * dy) <= half[c, 0] and abs(-si * dx + co * dy) <= half[c, 1]


@njit(cache=True)
def _carried(rest_on, root, out):
    """Mark ``root`` and everything resting on it, transitively."""
    out[:] = False
    out[root] = True
    for _ in range(rest_on.shape[0]):
        changed = False
        for q in range(rest_on.shape[0]):
            if not out[q] and rest_on[q] >= 0 and out[rest_on[q]]:
                out[q] = True
                changed = True
        if not changed:
            break


@njit(cache=True)
def _chain_reaches(rest_on, a, b):
    q = rest_on[a]
    for _ in range(rest_on.shape[0]):
        if q < 0:
            return False
        if q == b:
            return True
        q = rest_on[q]
    return False


@njit(cache=True)
def step(actions, active, obj_pos, obj_yaw, obj_cat, rest_on, grip_pos, grip_width, held,
         held_offset, opening, cat_shape, cat_half, cat_flags, low, high):
    """Advance every active environment by one action [dx, dy, dz, gripper] in [-1, 1].
    ``opening`` counts the net steps of opening around the held object."""
    n_env, n_obj = obj_cat.shape
    carried = np.zeros(n_obj, np.bool_)
    for n in range(n_env):
        if not active[n]:
            continue
        a = actions[n]
        h = held[n]
        new = np.empty(3)
        for k in range(3):
            new[k] = grip_pos[n, k] + min(max(a[k], -1.0), 1.0) * scene.MAX_DELTA
            new[k] = min(max(new[k], low[k]), high[k])
        if h >= 0:  # the carried object may not go through the table
            new[2] = max(new[2], -held_offset[n, 2])
        delta = new - grip_pos[n]
        grip_pos[n] = new
        if h >= 0:
            _carried(rest_on[n], h, carried)
            for q in range(n_obj):
                if carried[q]:
                    obj_pos[n, q] += delta
        close = a[3] > 0.0
        if h >= 0:
            # a held object slips out only after RELEASE_STEPS steps of opening (closing
            # again takes one back), so releasing, as on a real gripper, takes several frames
            held_width = 2.0 * min(cat_half[obj_cat[n, h], 0], cat_half[obj_cat[n, h], 1])
            if close:
                grip_width[n] = max(grip_width[n] - scene.GRIPPER_RATE, held_width)
                opening[n] = max(opening[n] - 1, 0)
                continue
            grip_width[n] = min(grip_width[n] + scene.GRIPPER_RATE, scene.GRIPPER_MAX_WIDTH)
            opening[n] += 1
            if opening[n] < scene.RELEASE_STEPS:
                continue
            # release: drop onto the highest support under the object's centre
            _carried(rest_on[n], h, carried)
            px, py, pz = obj_pos[n, h, 0], obj_pos[n, h, 1], obj_pos[n, h, 2]
            support, top = -1, 0.0
            for q in range(n_obj):
                cq = obj_cat[n, q]
                if cq < 0 or carried[q]:
                    continue
                if not _contains(cq, cat_half, cat_shape, obj_pos[n, q, 0], obj_pos[n, q, 1],
                                 obj_yaw[n, q], px, py):
                    continue
                if cat_flags[cq] & scene.CONTAINER:
                    t = obj_pos[n, q, 2] + scene.CONTAINER_FLOOR
                else:
                    t = obj_pos[n, q, 2] + cat_half[cq, 2]
                if t <= pz + 0.01 and t > top:
                    support, top = q, t
            dz = top - pz
            for q in range(n_obj):
                if carried[q]:
                    obj_pos[n, q, 2] += dz
            rest_on[n, h] = support
            held[n] = -1
            opening[n] = 0
            continue
        before = grip_width[n]
        if close:
            after = max(before - scene.GRIPPER_RATE, 0.0)
        else:
            after = min(before + scene.GRIPPER_RATE, scene.GRIPPER_MAX_WIDTH)
        grip_width[n] = after
        if not close:
            continue
        # grasp the highest graspable object whose width the closing fingers just reached
        best, best_top = -1, -1.0
        gx, gy, gz = new[0], new[1], new[2]
        for q in range(n_obj):
            cq = obj_cat[n, q]
            if cq < 0 or not (cat_flags[cq] & scene.GRASPABLE):
                continue
            width = 2.0 * min(cat_half[cq, 0], cat_half[cq, 1])
            if not (after <= width <= before):
                continue
            if (abs(gx - obj_pos[n, q, 0]) > scene.GRASP_XY
                    or abs(gy - obj_pos[n, q, 1]) > scene.GRASP_XY):
                continue
            z0 = obj_pos[n, q, 2]
            if not (z0 - scene.GRASP_BELOW <= gz <= z0 + scene.GRASP_UP * cat_half[cq, 2]):
                continue
            if z0 + cat_half[cq, 2] > best_top:
                best, best_top = q, z0 + cat_half[cq, 2]
        if best >= 0:
            held[n] = best
            rest_on[n, best] = -1
            grip_width[n] = 2.0 * min(cat_half[obj_cat[n, best], 0],
                                      cat_half[obj_cat[n, best], 1])
            for k in range(3):
                held_offset[n, k] = obj_pos[n, best, k] - new[k]


@njit(cache=True, inline="always")
def _goal_holds(n, code, a, b, obj_pos, rest_on, held, regions):
    """Goal predicate (code, a, b) holds in environment n. Nothing counts as placed while it,
    or what it rests on, is in the fingers."""
    if held[n] == a or (held[n] >= 0 and _chain_reaches(rest_on[n], a, held[n])):
        return False
    if code == ON:
        return rest_on[n, a] == b
    if code == IN:
        return _chain_reaches(rest_on[n], a, b)
    if code == AT_REGION:
        x, y = obj_pos[n, a, 0], obj_pos[n, a, 1]
        return regions[b, 0] <= x <= regions[b, 1] and regions[b, 2] <= y <= regions[b, 3]
    if held[n] == b:
        return False
    gap = obj_pos[n, a, 0] - obj_pos[n, b, 0]
    same_row = abs(obj_pos[n, a, 1] - obj_pos[n, b, 1]) <= SIDE_BAND
    return same_row and (gap <= -SIDE_GAP if code == LEFT_OF else gap >= SIDE_GAP)


@njit(cache=True)
def goals_hold(goals, obj_pos, rest_on, held, regions, out):
    """out[n, g] = goal g of environment n holds now; False where the code is -1 (unused).
    goals [N, G, 3]."""
    for n in range(goals.shape[0]):
        for g in range(goals.shape[1]):
            code = goals[n, g, 0]
            out[n, g] = code >= 0 and _goal_holds(n, code, goals[n, g, 1], goals[n, g, 2],
                                                  obj_pos, rest_on, held, regions)


@njit(cache=True)
def satisfied(goals, obj_pos, rest_on, held, regions, out):
    """out[n] = every goal predicate of environment n holds. goals [N, G, 3], code -1 unused."""
    for n in range(goals.shape[0]):
        ok = True
        for g in range(goals.shape[1]):
            code = goals[n, g, 0]
            if code >= 0 and not _goal_holds(n, code, goals[n, g, 1], goals[n, g, 2],
                                             obj_pos, rest_on, held, regions):
                ok = False
                break
        out[n] = ok
