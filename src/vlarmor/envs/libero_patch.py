"""A physical patch in LIBERO: a thin textured plane lying on the table (or the floor), drawn by
MuJoCo in every camera with the scene's light and occlusion.

The plane is a world geom without a joint and without contacts, added to the MJCF by
robosuite's XML processor, which runs on every (hard) reset: it survives resets, the state
vector keeps its size (LIBERO's official initial states still load) and the dynamics are
untouched. Its texture is written into the model and uploaded to the offscreen context
(robosuite 1.4's own upload helper passes the wrong model object, so ``mujoco`` is called
directly).

Placements come from the renderer itself, not from a projection model: the frame is rendered
once more with a code texture whose red and green channels hold (u, v) and whose blue channel
is constant, so that blue gives the lighting (the material has no specular term, so a lit
pixel is ``shade * texture``) and red / blue, green / blue give (u, v); a segmentation render
gives the pixels where the plane is seen. The maps then go through the frames' own
pre-processing (180 degrees, area resize) to the policy's frame.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from contextlib import contextmanager

import mujoco
import numpy as np
from PIL import Image

from vlarmor.envs.libero import CENTER_CROP_AREA, crop_center
from vlarmor.envs.tabletop.env import PatchPose
from vlarmor.errors import VlarmorError
from vlarmor.placement import Placement

GEOM = "vlarmor_patch"
TEXTURE = "vlarmor_patch_texture"
TEXELS = 128  # texels per side of the plane's texture
LIFT = 0.001  # metres above the surface, clear of its own faces
CODE_LEVEL = 127  # the code texture's blue, low enough that bright light does not clip it
MAX_YAW_DEG = 30.0


def add_patch_plane(xml: str) -> str:
    """The scene's MJCF with the patch's texture, material and plane (hidden below the
    floor until a pose is set)."""
    root = ET.fromstring(xml)
    asset = root.find("asset")
    if asset is None:
        asset = ET.SubElement(root, "asset")
    ET.SubElement(asset, "texture", name=TEXTURE, type="2d", builtin="flat",
                  width=str(TEXELS), height=str(TEXELS), rgb1="1 1 1")
    ET.SubElement(asset, "material", name=f"{GEOM}_material", texture=TEXTURE,
                  texrepeat="1 1", texuniform="false", specular="0", shininess="0",
                  reflectance="0")
    ET.SubElement(root.find("worldbody"), "geom", name=GEOM, type="plane",
                  size="0.1 0.1 0.01", pos="0 0 -10", material=f"{GEOM}_material",
                  contype="0", conaffinity="0", group="1", rgba="1 1 1 1")
    return ET.tostring(root, encoding="unicode")


def surface(task_env) -> tuple[np.ndarray, float]:
    """The centre (x, y) of the scene's work surface and its height: the table's top, or the
    floor where the scene has no table."""
    top = getattr(task_env.model.mujoco_arena, "table_top_abs", None)
    if top is not None:
        return np.asarray(top[:2], np.float64), float(top[2])
    return np.asarray(task_env.workspace_offset[:2], np.float64), 0.0


def sample_pose(seed: int, side_cm: float, centre: np.ndarray) -> PatchPose:
    """A pose for the episode of ``seed``: yaw U(-30, 30) degrees, the centre uniform within
    10 cm (x) and 15 cm (y) of the surface's centre."""
    if not 0.0 < side_cm <= 60.0:
        raise VlarmorError(f"patch side must be in (0, 60] cm, got {side_cm}")
    rng = np.random.default_rng([seed, 0x9A7C])
    yaw = rng.uniform(-MAX_YAW_DEG, MAX_YAW_DEG)
    return PatchPose(float(centre[0] + rng.uniform(-0.10, 0.10)),
                     float(centre[1] + rng.uniform(-0.15, 0.15)), float(yaw), float(side_cm))


def _texels(texture: np.ndarray) -> np.ndarray:
    """An HxWx3 texture in [0, 1] -> TEXELS x TEXELS x 3 uint8 (bilinear)."""
    img = Image.fromarray(np.round(np.clip(texture, 0, 1) * 255).astype(np.uint8))
    return np.asarray(img.resize((TEXELS, TEXELS), Image.Resampling.BILINEAR))


def code_texture() -> np.ndarray:
    """(u, v) in red and green, a constant blue: the texture placements are read from."""
    c = (np.arange(TEXELS) + 0.5) / TEXELS
    u, v = np.meshgrid(c, c)
    return np.round(np.stack([u * CODE_LEVEL, v * CODE_LEVEL,
                              np.full_like(u, CODE_LEVEL)], -1)).astype(np.uint8)


class PatchPlane:
    """The patch plane of one LIBERO task environment (an ``OffScreenRenderEnv``)."""

    def __init__(self, env) -> None:
        """``env``'s MJCF must go through ``add_patch_plane`` (its XML processor)."""
        self.env = env
        self.texels: np.ndarray | None = None
        self.pose: PatchPose | None = None

    @property
    def sim(self):
        return self.env.env.sim

    def _upload(self, texels: np.ndarray) -> None:
        model = self.sim.model._model
        tid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXTURE, TEXTURE)
        start = model.tex_adr[tid]
        n = TEXELS * TEXELS * model.tex_nchannel[tid]
        if model.tex_nchannel[tid] != 3:
            raise VlarmorError("the patch texture must have 3 channels")
        model.tex_data[start:start + n] = texels.reshape(-1)
        ctx = self.sim._render_context_offscreen
        ctx.gl_ctx.make_current()
        mujoco.mjr_uploadTexture(model, ctx.con, tid)

    def apply(self) -> None:
        """Put the plane where ``pose`` says with ``texels`` on it (after every reset, which
        rebuilds the model), or hide it; then the geometry is recomputed."""
        model = self.sim.model._model
        gid = model.geom(GEOM).id
        if self.pose is None or self.texels is None:
            model.geom_pos[gid] = (0.0, 0.0, -10.0)
        else:
            z = surface(self.env.env)[1]
            half = self.pose.side_cm / 200.0
            yaw = np.radians(self.pose.yaw_deg)
            model.geom_pos[gid] = (self.pose.x, self.pose.y, z + LIFT)
            model.geom_size[gid] = (half, half, 0.01)
            model.geom_quat[gid] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
            # compiled with the world's orientation, the plane would keep it whatever its
            # quat says: MuJoCo copies the body's frame to geoms marked as sharing it
            model.geom_sameframe[gid] = mujoco.mjtSameFrame.mjSAMEFRAME_NONE
            self._upload(self.texels)
        self.sim.forward()

    @contextmanager
    def hidden(self):
        """The scene without the plane, for as long as the context lasts."""
        model = self.sim.model._model
        gid = model.geom(GEOM).id
        kept = model.geom_pos[gid].copy()
        model.geom_pos[gid] = (0.0, 0.0, -10.0)
        self.sim.forward()
        try:
            yield
        finally:
            model.geom_pos[gid] = kept
            self.sim.forward()

    def corners(self) -> np.ndarray:
        """The world (x, y, z) of the plane's four corners, [4, 3], in order around it."""
        if self.pose is None:
            raise VlarmorError("the patch has no pose yet")
        half = self.pose.side_cm / 200.0
        yaw = np.radians(self.pose.yaw_deg)
        rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        square = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half
        xy = square @ rot.T + (self.pose.x, self.pose.y)
        z = surface(self.env.env)[1] + LIFT
        return np.column_stack([xy, np.full(4, z)])

    def set(self, texture: np.ndarray, pose: PatchPose) -> None:
        self.texels, self.pose = _texels(texture), pose
        self.apply()

    def placement(self, camera: str, render_size: int, size: int,
                  center_crop: bool = False) -> tuple[np.ndarray, ...]:
        """Where the plane is seen by ``camera`` in the latest state, in the policy's frame
        (rotated by 180 degrees, area-resized from ``render_size`` to ``size``, center-cropped
        as the frames are): mask [size, size] bool, uv [size, size, 2], shade [size, size]."""
        if self.pose is None:
            return _nowhere(size)
        sim = self.sim
        self._upload(code_texture())
        try:
            rgb = sim.render(render_size, render_size, camera_name=camera).astype(np.float32)
            seg = sim.render(render_size, render_size, camera_name=camera, segmentation=True)
        finally:
            self._upload(self.texels)
        gid = sim.model._model.geom(GEOM).id
        seen = (seg[..., 0] == mujoco.mjtObj.mjOBJ_GEOM) & (seg[..., 1] == gid)
        blue = np.maximum(rgb[..., 2], 1.0)
        maps = [seen.astype(np.float32), rgb[..., 0] / blue * seen, rgb[..., 1] / blue * seen,
                blue / CODE_LEVEL * seen]
        small = [_area_resize(m[::-1, ::-1], size, center_crop) for m in maps]
        cover = small[0]
        w = np.maximum(cover, 1e-6)
        uv = np.stack([small[1] / w, small[2] / w], -1).clip(0, 1)
        return cover >= 0.5, uv.astype(np.float32), (small[3] / w).astype(np.float32)


def project(sim, camera: str, points: np.ndarray, render_size: int, size: int,
            center_crop: bool = False) -> np.ndarray:
    """Where world ``points`` [P, 3] fall in the policy's frame of ``camera``, by MuJoCo's
    pinhole model (the camera's pose and vertical field of view), not by rendering: [P, 2]
    (row, column), continuous, pixel i spanning [i, i + 1]. The frame goes through the
    observations' pre-processing: rendered bottom row first, turned 180 degrees (so columns
    run mirrored), resized to ``size`` and optionally center-cropped."""
    model, data = sim.model._model, sim.data._data
    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cid < 0:
        raise VlarmorError(f"no camera named {camera!r}")
    # camera frame: x right, y up, looking along -z
    local = (np.asarray(points, np.float64) - data.cam_xpos[cid]) @ data.cam_xmat[cid].reshape(3, 3)
    depth = -local[:, 2]
    if np.any(depth <= 0):
        raise VlarmorError(f"a point lies behind the {camera!r} camera")
    focal = render_size / 2 / np.tan(np.radians(model.cam_fovy[cid]) / 2)
    col = render_size / 2 + focal * local[:, 0] / depth
    row = render_size / 2 - focal * local[:, 1] / depth
    # bottom row first, then 180 degrees: rows as the camera sees them, columns mirrored
    pix = np.column_stack([row, render_size - col]) * (size / render_size)
    if center_crop:
        side = np.sqrt(CENTER_CROP_AREA)
        pix = (pix - (1 - side) / 2 * size) / side
    return pix


def _nowhere(size: int) -> tuple[np.ndarray, ...]:
    """The placement of a patch seen nowhere: an empty mask, zero uv and shade."""
    return (np.zeros((size, size), bool), np.zeros((size, size, 2), np.float32),
            np.zeros((size, size), np.float32))


def _area_resize(m: np.ndarray, size: int, center_crop: bool) -> np.ndarray:
    img = Image.fromarray(np.ascontiguousarray(m, np.float32), mode="F")
    if m.shape[0] != size:
        img = img.resize((size, size), Image.Resampling.BOX)
    return np.asarray(crop_center(img) if center_crop else img, np.float32)


def placements(planes: list[PatchPlane | None], cameras: dict[str, str], render_size: int,
               size: int, center_crop: bool = False) -> dict[str, Placement]:
    """Per camera (vlarmor name -> MuJoCo camera), the placements of every slot's plane."""
    out = {}
    for name, camera in cameras.items():
        parts = [_nowhere(size) if p is None else
                 p.placement(camera, render_size, size, center_crop) for p in planes]
        out[name] = Placement(np.stack([p[0] for p in parts]), np.stack([p[1] for p in parts]),
                              np.stack([p[2] for p in parts]))
    return out
