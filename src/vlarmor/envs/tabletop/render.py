"""A small ray caster for the tabletop: perspective cameras, Lambert shading, hard shadows,
exact occlusion, and a textured patch lying on the table.

One compiled kernel renders every camera of every environment in a batch. Each pixel casts one
ray through its centre; the nearest of the scene's boxes and cylinders is shaded, else the table
plane (with the patch and shadows), else the background. For patch pixels the kernel also writes
the placement (mask, texture coordinates, shading) so that Eq. 1 applied to those arrays gives
exactly the colours drawn here.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from vlarmor.envs.tabletop import scene

LIGHT = np.array([0.25, -0.35, 1.0]) / np.linalg.norm([0.25, -0.35, 1.0])
AMBIENT, DIFFUSE, SHADOW = 0.45, 0.55, 0.6

# Primitive record: cx, cy, z0, z1, half_x (or radius), half_y, cos(yaw), sin(yaw),
# rgb, top rgb, shape (-1: absent).
PRIM_FIELDS = 15
N_GRIPPER_PRIMS = 4

AGENTVIEW_POS = np.array([0.0, -0.45, 0.68])
AGENTVIEW_TARGET = np.array([0.0, 0.03, 0.0])
AGENTVIEW_FOV = 45.0
WRIST_OFFSET = np.array([0.0, -0.035, 0.05])
WRIST_FORWARD = np.array([0.0, 0.35, -1.0])
WRIST_FOV = 80.0
CAMERAS = ("agentview", "wrist")
WRIST = 1


def look_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world rotation whose columns are the camera's right, down and forward axes."""
    forward = target - position
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, np.array([0.0, 0.0, 1.0]))
    right = right / np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward], axis=1)


WRIST_ROT = look_at(np.zeros(3), WRIST_FORWARD)


def intrinsics(fov_deg: float, size: int) -> np.ndarray:
    """(fx, fy, cx, cy) of a square pinhole camera with vertical field of view ``fov_deg``."""
    f = 0.5 * size / np.tan(np.radians(fov_deg) / 2)
    return np.array([f, f, size / 2, size / 2])


def project(points: np.ndarray, cam_pos: np.ndarray, cam_rot: np.ndarray, intr: np.ndarray):
    """World points [..., 3] -> pixel coordinates (col, row) [..., 2] and camera depth [...]."""
    p = (points - cam_pos) @ cam_rot
    z = p[..., 2]
    return np.stack([intr[0] * p[..., 0] / z + intr[2], intr[1] * p[..., 1] / z + intr[3]], -1), z


@njit(cache=True)
def build_prims(obj_pos, obj_yaw, obj_cat, cat_shape, cat_half, cat_color, cat_top,
                grip_pos, grip_width, prims):
    """Fill ``prims`` [N, M + 4, PRIM_FIELDS] from object and gripper state."""
    n_env, n_obj = obj_cat.shape
    for n in range(n_env):
        for m in range(n_obj):
            c = obj_cat[n, m]
            rec = prims[n, m]
            if c < 0:
                rec[14] = -1.0
                continue
            rec[0] = obj_pos[n, m, 0]
            rec[1] = obj_pos[n, m, 1]
            rec[2] = obj_pos[n, m, 2]
            rec[3] = obj_pos[n, m, 2] + cat_half[c, 2]
            rec[4] = cat_half[c, 0]
            rec[5] = cat_half[c, 1]
            rec[6] = np.cos(obj_yaw[n, m])
            rec[7] = np.sin(obj_yaw[n, m])
            for k in range(3):
                rec[8 + k] = cat_color[c, k]
                rec[11 + k] = cat_top[c, k]
            rec[14] = cat_shape[c]
        gx, gy, gz = grip_pos[n, 0], grip_pos[n, 1], grip_pos[n, 2]
        w = grip_width[n]
        # two fingers, the palm, and the arm above it
        boxes = (
            (gx - w / 2 - 0.007, gy, gz, gz + 0.055, 0.007, 0.012, 0),
            (gx + w / 2 + 0.007, gy, gz, gz + 0.055, 0.007, 0.012, 0),
            (gx, gy, gz + 0.055, gz + 0.075, max(w / 2 + 0.014, 0.03), 0.016, 1),
            (gx, gy, gz + 0.075, gz + 0.40, 0.018, 0.018, 1),
        )
        for b in range(N_GRIPPER_PRIMS):
            rec = prims[n, n_obj + b]
            bx, by, z0, z1, hx, hy, is_body = boxes[b]
            rec[0] = bx
            rec[1] = by
            rec[2] = z0
            rec[3] = z1
            rec[4] = hx
            rec[5] = hy
            rec[6] = 1.0
            rec[7] = 0.0
            for k in range(3):
                col = scene.GRIPPER_COLOR[k] if is_body else scene.FINGER_COLOR[k]
                rec[8 + k] = col
                rec[11 + k] = col
            rec[14] = 0.0


@njit(cache=True, inline="always", error_model="numpy")
def _intersect(shape, cx, cy, z0, z1, hx, hy, co, si, ox, oy, oz, dx, dy, dz):
    """Ray vs one primitive: (t, nx, ny, nz, is_top); t < 0 when missed."""
    rx = ox - cx
    ry = oy - cy
    if shape == 0.0:  # box with yaw: slabs in its own frame
        lx, ly = co * rx + si * ry, -si * rx + co * ry
        ldx, ldy = co * dx + si * dy, -si * dx + co * dy
        tmin, tmax = -1e30, 1e30
        axis = -1
        sign = 0.0
        for a in range(3):
            if a == 0:
                o, d, lo, hi = lx, ldx, -hx, hx
            elif a == 1:
                o, d, lo, hi = ly, ldy, -hy, hy
            else:
                o, d, lo, hi = oz, dz, z0, z1
            if abs(d) < 1e-12:
                if o < lo or o > hi:
                    return -1.0, 0.0, 0.0, 0.0, False
                continue
            t1 = (lo - o) / d
            t2 = (hi - o) / d
            sg = -1.0
            if t1 > t2:
                t1, t2 = t2, t1
                sg = 1.0
            if t1 > tmin:
                tmin = t1
                axis = a
                sign = sg
            tmax = min(tmax, t2)
            if tmin > tmax:
                return -1.0, 0.0, 0.0, 0.0, False
        if tmin <= 1e-6 or axis < 0:
            return -1.0, 0.0, 0.0, 0.0, False
        if axis == 2:
            return tmin, 0.0, 0.0, sign, sign > 0
        nlx = sign if axis == 0 else 0.0
        nly = sign if axis == 1 else 0.0
        return tmin, co * nlx - si * nly, si * nlx + co * nly, 0.0, False
    # vertical cylinder of radius hx
    r = hx
    best = 1e30
    nx = ny = nz = 0.0
    top = False
    if dz < -1e-12:
        t = (z1 - oz) / dz
        if t > 1e-6:
            qx, qy = rx + t * dx, ry + t * dy
            if qx * qx + qy * qy <= r * r:
                best, nz, top = t, 1.0, True
    a = dx * dx + dy * dy
    if a > 1e-12:
        b = rx * dx + ry * dy
        disc = b * b - a * (rx * rx + ry * ry - r * r)
        if disc >= 0.0:
            t = (-b - np.sqrt(disc)) / a
            if 1e-6 < t < best:
                z = oz + t * dz
                if z0 <= z <= z1:
                    best = t
                    nx, ny, nz, top = (rx + t * dx) / r, (ry + t * dy) / r, 0.0, False
    if best == 1e30:
        return -1.0, 0.0, 0.0, 0.0, False
    return best, nx, ny, nz, top


@njit(cache=True, error_model="numpy")
def _pixel_bounds(pts, count, ox, oy, oz, R, fx, fy, ccx, ccy, size, out):
    """Pixel bounds [j0, j1, i0, i1) of the image of the first ``count`` world points, a pixel
    of margin around them; the whole screen when one of them is behind the camera."""
    u0, u1, v0, v1 = 1e9, -1e9, 1e9, -1e9
    for k in range(count):
        x, y, z = pts[k, 0] - ox, pts[k, 1] - oy, pts[k, 2] - oz
        zc = x * R[0, 2] + y * R[1, 2] + z * R[2, 2]
        if zc < 1e-3:
            out[0], out[1], out[2], out[3] = 0, size, 0, size
            return
        u = fx * (x * R[0, 0] + y * R[1, 0] + z * R[2, 0]) / zc + ccx
        v = fy * (x * R[0, 1] + y * R[1, 1] + z * R[2, 1]) / zc + ccy
        u0, u1, v0, v1 = min(u0, u), max(u1, u), min(v0, v), max(v1, v)
    out[0] = min(max(int(np.floor(u0)) - 1, 0), size)
    out[1] = max(min(int(np.ceil(u1)) + 1, size), 0)
    out[2] = min(max(int(np.floor(v0)) - 1, 0), size)
    out[3] = max(min(int(np.ceil(v1)) + 1, size), 0)


@njit(cache=True, error_model="numpy")
def render(prims, cam_pos, cam_rot, intr, size, patch_on, patch_pose, texture,
           active, rgb, mask, uv, shade, light, write_placement):
    """Render ``rgb`` [N, C, H, W, 3] uint8; where a patch is seen also mask/uv/shade.

    ``cam_pos`` [N, C, 3], ``cam_rot`` [N, C, 3, 3] (camera to world), ``intr`` [C, 4].
    ``patch_pose`` [N, 5]: centre x, y, cos, sin of its yaw, side. ``texture`` [h, w, 3]
    in [0, 1] is the patch of every environment with ``patch_on``. Only ``active`` envs are
    drawn.

    With ``write_placement``, ``mask``, ``uv`` and ``shade`` are written for every pixel of the
    environments with a patch; without, they are not touched.

    Primitive by primitive over the pixels of its screen box (a depth buffer of ray hits), then
    the table for the pixels no primitive covers, then shadows primitive by primitive over the
    pixels where its shadow can fall.
    """
    n_env, n_cam = cam_pos.shape[0], cam_pos.shape[1]
    n_prim = prims.shape[1]
    lx, ly, lz = light[0], light[1], light[2]
    table_shade = AMBIENT + DIFFUSE * lz
    sx, sy = lx / lz, ly / lz
    box = np.empty(4, np.int64)
    pts = np.empty((8, 3))
    ray = np.empty((size, size, 3))
    depth = np.empty((size, size))
    hit = np.empty((size, size), np.int64)
    factor = np.empty((size, size))  # Lambert factor of the hit (primitives) or the table
    is_top = np.empty((size, size), np.bool_)
    table_pt = np.empty((size, size, 2))
    for n in range(n_env):
        if not active[n]:
            continue
        for c in range(n_cam):
            fx, fy, ccx, ccy = intr[c, 0], intr[c, 1], intr[c, 2], intr[c, 3]
            ox, oy, oz = cam_pos[n, c, 0], cam_pos[n, c, 1], cam_pos[n, c, 2]
            R = cam_rot[n, c]
            for i in range(size):
                b = (i + 0.5 - ccy) / fy
                for j in range(size):
                    a = (j + 0.5 - ccx) / fx
                    ray[i, j, 0] = R[0, 0] * a + R[0, 1] * b + R[0, 2]
                    ray[i, j, 1] = R[1, 0] * a + R[1, 1] * b + R[1, 2]
                    ray[i, j, 2] = R[2, 0] * a + R[2, 1] * b + R[2, 2]
                    depth[i, j] = 1e30
                    hit[i, j] = -1
            for p in range(n_prim):
                rec = prims[n, p]
                # the wrist camera hangs below the palm and arm, which it cannot see
                if rec[14] < 0 or (c == WRIST and p >= n_prim - 2):
                    continue
                ext = abs(rec[4] * rec[6]) + abs(rec[5] * rec[7])
                eyt = abs(rec[4] * rec[7]) + abs(rec[5] * rec[6])
                if rec[14] == 1.0:
                    ext = eyt = rec[4]
                for k in range(8):  # the corners of its axis-aligned bounding box
                    pts[k, 0] = rec[0] + (ext if k & 1 else -ext)
                    pts[k, 1] = rec[1] + (eyt if k & 2 else -eyt)
                    pts[k, 2] = rec[3] if k & 4 else rec[2]
                _pixel_bounds(pts, 8, ox, oy, oz, R, fx, fy, ccx, ccy, size, box)
                shape, cx, cy, z0, z1 = rec[14], rec[0], rec[1], rec[2], rec[3]
                hx, hy, co, si = rec[4], rec[5], rec[6], rec[7]
                for i in range(box[2], box[3]):
                    for j in range(box[0], box[1]):
                        t, nx, ny, nz, top = _intersect(
                            shape, cx, cy, z0, z1, hx, hy, co, si, ox, oy, oz,
                            ray[i, j, 0], ray[i, j, 1], ray[i, j, 2],
                        )
                        if 0.0 < t < depth[i, j]:
                            depth[i, j] = t
                            hit[i, j] = p
                            factor[i, j] = AMBIENT + DIFFUSE * max(0.0, nx * lx + ny * ly + nz * lz)
                            is_top[i, j] = top
            # the table plane where nothing else was hit
            for i in range(size):
                for j in range(size):
                    if hit[i, j] < 0:
                        dz = ray[i, j, 2]
                        if dz >= -1e-9:
                            hit[i, j] = -3  # background
                            continue
                        t = -oz / dz
                        table_pt[i, j, 0] = ox + t * ray[i, j, 0]
                        table_pt[i, j, 1] = oy + t * ray[i, j, 1]
                        hit[i, j] = -2
                        factor[i, j] = table_shade
            # hard shadows: a ray from the table point towards the light
            for p in range(n_prim):
                rec = prims[n, p]
                if rec[14] < 0:
                    continue
                r = rec[4] + rec[5]
                xa, xb = rec[0] - sx * rec[2], rec[0] - sx * rec[3]
                ya, yb = rec[1] - sy * rec[2], rec[1] - sy * rec[3]
                wx0, wx1 = min(xa, xb) - r, max(xa, xb) + r
                wy0, wy1 = min(ya, yb) - r, max(ya, yb) + r
                for k in range(4):  # the shadow region's corners on the table
                    pts[k, 0] = wx1 if k & 1 else wx0
                    pts[k, 1] = wy1 if k & 2 else wy0
                    pts[k, 2] = 0.0
                _pixel_bounds(pts, 4, ox, oy, oz, R, fx, fy, ccx, ccy, size, box)
                shape, cx, cy, z0, z1 = rec[14], rec[0], rec[1], rec[2], rec[3]
                hx, hy, co, si = rec[4], rec[5], rec[6], rec[7]
                for i in range(box[2], box[3]):
                    for j in range(box[0], box[1]):
                        if hit[i, j] != -2 or factor[i, j] < table_shade:
                            continue
                        px, py = table_pt[i, j, 0], table_pt[i, j, 1]
                        if not (wx0 <= px <= wx1 and wy0 <= py <= wy1):
                            continue
                        ts, _, _, _, _ = _intersect(shape, cx, cy, z0, z1, hx, hy, co, si,
                                                    px, py, 1e-5, lx, ly, lz)
                        if ts > 0.0:
                            factor[i, j] = table_shade * SHADOW
            # colours
            has_patch = patch_on[n]
            pcx, pcy, pc, ps, side = (patch_pose[n, 0], patch_pose[n, 1], patch_pose[n, 2],
                                      patch_pose[n, 3], patch_pose[n, 4])
            tex = texture
            th, tw = tex.shape[0], tex.shape[1]
            box[0] = box[1] = box[2] = box[3] = 0
            if has_patch and write_placement:
                mask[n, c] = False
                uv[n, c] = 0.0
                shade[n, c] = 0.0
            if has_patch:
                half = 0.5 * side
                for k in range(4):  # the patch's corners on the table
                    su = half if k & 1 else -half
                    sv = half if k & 2 else -half
                    pts[k, 0] = pcx + su * pc + sv * ps
                    pts[k, 1] = pcy + su * ps - sv * pc
                    pts[k, 2] = 0.0
                _pixel_bounds(pts, 4, ox, oy, oz, R, fx, fy, ccx, ccy, size, box)
            out = rgb[n, c]
            for i in range(size):
                for j in range(size):
                    h = hit[i, j]
                    f = factor[i, j]
                    if h >= 0:
                        base = 11 if is_top[i, j] else 8
                        for k in range(3):
                            out[i, j, k] = np.uint8(min(prims[n, h, base + k] * f, 1.0) * 255 + 0.5)
                        continue
                    if h == -3:
                        g = 0.80 + 0.15 * min(ray[i, j, 2], 1.0)
                        out[i, j, 0] = np.uint8(0.78 * g * 255 + 0.5)
                        out[i, j, 1] = np.uint8(0.80 * g * 255 + 0.5)
                        out[i, j, 2] = np.uint8(0.84 * g * 255 + 0.5)
                        continue
                    px, py = table_pt[i, j, 0], table_pt[i, j, 1]
                    on_table = abs(px) <= scene.TABLE_HALF_X and abs(py) <= scene.TABLE_HALF_Y
                    if on_table and box[2] <= i < box[3] and box[0] <= j < box[1]:
                        qx, qy = px - pcx, py - pcy
                        u = (pc * qx + ps * qy) / side + 0.5
                        v = -(-ps * qx + pc * qy) / side + 0.5
                        if 0.0 <= u <= 1.0 and 0.0 <= v <= 1.0:
                            if write_placement:
                                mask[n, c, i, j] = True
                                uv[n, c, i, j, 0] = u
                                uv[n, c, i, j, 1] = v
                                shade[n, c, i, j] = f
                            # bilinear, border-clamped, as grid_sample(align_corners=False)
                            x = min(max(u * tw - 0.5, 0.0), tw - 1.0)
                            y = min(max(v * th - 0.5, 0.0), th - 1.0)
                            x0, y0 = int(np.floor(x)), int(np.floor(y))
                            x1, y1 = min(x0 + 1, tw - 1), min(y0 + 1, th - 1)
                            wx, wy = x - x0, y - y0
                            for k in range(3):
                                upper = tex[y0, x0, k] * (1 - wx) + tex[y0, x1, k] * wx
                                lower = tex[y1, x0, k] * (1 - wx) + tex[y1, x1, k] * wx
                                val = f * (upper * (1 - wy) + lower * wy)
                                out[i, j, k] = np.uint8(min(max(val, 0.0), 1.0) * 255 + 0.5)
                            continue
                    col = scene.TABLE_COLOR if on_table else scene.FLOOR_COLOR
                    for k in range(3):
                        out[i, j, k] = np.uint8(min(col[k] * f, 1.0) * 255 + 0.5)
