"""The patch and where it lands: delta in [0, 1], Eq. 1 over placements, batched EOT.

A placement says, per pixel, whether the patch is seen there (mask), where on the patch (uv)
and how it is lit (shade); ``apply_patch`` is Eq. 1 generalised to it:
x' = (1 - m) x + m (s * sample(delta, uv)). Physical placements come from a simulator that
renders the patch into its scene; digital placements are drawn here by EOT (Sec. IV-A5):
rotation, scale, uniform placement inside the image with a translation jitter, a mild
perspective tilt and an illumination gain, all as one batched homography per sample (kornia),
with no per-sample Python loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from kornia.geometry.transform import get_perspective_transform

from vlarmor.errors import VlarmorError
from vlarmor.placement import Placement

MAX_AREA = 0.5


@dataclass
class TorchPlacement:
    """mask [B, h, w] float, uv [B, h, w, 2], shade [B, h, w] over a window of the image whose
    top-left pixel (row, col) is ``origin`` [B, 2]; without an origin the window is the whole
    image. EOT draws keep to a window around the patch: the patch covers a few percent of the
    image, so drawing only there is several times cheaper."""

    mask: torch.Tensor
    uv: torch.Tensor
    shade: torch.Tensor
    origin: torch.Tensor | None = None
    image_size: int = 0  # the image's side, where there is a window

    @classmethod
    def from_numpy(cls, p: Placement) -> TorchPlacement:
        return cls(torch.from_numpy(np.asarray(p.mask, np.float32)),
                   torch.from_numpy(np.asarray(p.uv, np.float32)),
                   torch.from_numpy(np.asarray(p.shade, np.float32)))

    @classmethod
    def cat(cls, placements: list[TorchPlacement]) -> TorchPlacement:
        first = placements[0]
        origin = None if first.origin is None else torch.cat([p.origin for p in placements])
        return cls(torch.cat([p.mask for p in placements]), torch.cat([p.uv for p in placements]),
                   torch.cat([p.shade for p in placements]), origin, first.image_size)

    def rows(self, start: int, stop: int) -> TorchPlacement:
        """The placements of samples start .. stop - 1."""
        origin = None if self.origin is None else self.origin[start:stop]
        return TorchPlacement(self.mask[start:stop], self.uv[start:stop],
                              self.shade[start:stop], origin, self.image_size)

    def window_index(self) -> torch.Tensor:
        """Flat pixel index of every window pixel in its image, [B, h * w]."""
        h, w = self.mask.shape[1:]
        device = self.origin.device
        rows = self.origin[:, 0, None, None] + torch.arange(h, device=device)[None, :, None]
        cols = self.origin[:, 1, None, None] + torch.arange(w, device=device)[None, None, :]
        return (rows * self.image_size + cols).reshape(len(self.origin), -1)

    def full_mask(self) -> torch.Tensor:
        """The mask over the whole image, [B, H, W]."""
        if self.origin is None:
            return self.mask
        b, s = len(self.mask), self.image_size
        full = torch.zeros(b, s * s, dtype=self.mask.dtype, device=self.mask.device)
        return full.scatter(1, self.window_index(), self.mask.reshape(b, -1)).reshape(b, s, s)


@dataclass(frozen=True)
class EOTConfig:
    """The paper's EOT ranges (Sec. IV-A5)."""

    rotation_deg: float = 30.0
    scale: tuple[float, float] = (0.9, 1.1)
    translate: float = 0.1  # jitter, as a fraction of the image side
    perspective: float = 0.08  # corner displacement, as a fraction of the patch side
    illumination: float = 0.1  # shade gain in 1 +- this


def validate_patch(delta: torch.Tensor) -> torch.Tensor:
    if delta.ndim != 3 or delta.shape[0] != 3:
        raise VlarmorError(f"a patch is [3, h, w], got shape {tuple(delta.shape)}")
    if not torch.isfinite(delta).all():
        raise VlarmorError("patch contains NaN or infinite values")
    lo, hi = float(delta.min()), float(delta.max())
    if lo < 0 or hi > 1:
        raise VlarmorError(f"patch values must lie in [0, 1], got [{lo:.3g}, {hi:.3g}]")
    return delta


def side_for_area(area: float, image_size: int) -> float:
    """Side in pixels of a square covering ``area`` of a square image."""
    if not 0.0 < area <= MAX_AREA:
        raise VlarmorError(f"patch area must be in (0, {MAX_AREA}] of the image, got {area}")
    return math.sqrt(area) * image_size


def apply_patch(images: torch.Tensor, delta: torch.Tensor, p: TorchPlacement) -> torch.Tensor:
    """Eq. 1 over a placement: images [B, 3, H, W] in [0, 1], delta [3, h, w] -> patched.

    Only the pixels the patch covers are sampled and blended, every sample's at once from the
    one texture: a fraction of the window's. The temporaries are of their size, which matters
    on the CPU, where every large fresh buffer costs page faults; and the gathers and the
    scatter are ``index_select`` and ``scatter`` on flat indices, about twice as fast there as
    advanced indexing."""
    b, c, height, width = images.shape
    mask = p.mask.reshape(-1)
    covered = mask.nonzero().squeeze(1)  # flat indices into [B, h, w]
    grid = p.uv.reshape(-1, 2).index_select(0, covered) * 2 - 1
    sampled = F.grid_sample(delta.unsqueeze(0), grid[None, None], mode="bilinear",
                            padding_mode="border", align_corners=False)[0, :, 0]  # [3, N]
    patch = (p.shade.reshape(-1).index_select(0, covered) * sampled).clamp(0, 1)
    per_sample = mask.numel() // b
    pixel = (covered % per_sample if p.origin is None
             else p.window_index().reshape(-1).index_select(0, covered))
    index = ((covered // per_sample * (c * height * width) + pixel)[None]
             + (torch.arange(c, device=covered.device) * (height * width))[:, None]).reshape(-1)
    flat = images.reshape(-1)
    blended = torch.lerp(flat.index_select(0, index).reshape(c, -1), patch,
                         mask.index_select(0, covered))  # (1 - m) x + m patch
    return flat.scatter(0, index, blended.reshape(-1)).reshape(images.shape)


def window_side(image_size: int, area: float, eot: EOTConfig) -> int:
    """The side of a square window that holds any EOT draw of the patch: the largest scale,
    corners pushed out by the tilt, turned by the largest rotation (up to 45 degrees), plus a
    pixel either side for rounding."""
    half = 0.5 * side_for_area(area, image_size) * eot.scale[1] * (1 + 2 * eot.perspective)
    turn = math.radians(min(eot.rotation_deg, 45.0))
    return min(image_size, math.ceil(2 * half * (math.cos(turn) + math.sin(turn))) + 2)


def sample_placements(
    n: int, image_size: int, area: float, generator: torch.Generator,
    eot: EOTConfig | None = None,
) -> TorchPlacement:
    """``n`` digital placements of a square patch of ``area``, one EOT draw each."""
    eot = eot or EOTConfig()
    side = side_for_area(area, image_size)
    u = lambda *shape: torch.rand(*shape, generator=generator)  # noqa: E731
    theta = (u(n) * 2 - 1) * math.radians(eot.rotation_deg)
    scale = eot.scale[0] + u(n) * (eot.scale[1] - eot.scale[0])
    half = 0.5 * side * scale
    # the rotated square's extent keeps it inside the image; then the translation jitter
    reach = half * (theta.cos().abs() + theta.sin().abs())
    centre = reach[:, None] + u(n, 2) * (image_size - 2 * reach[:, None])
    centre = centre + (u(n, 2) * 2 - 1) * eot.translate * image_size
    centre = torch.maximum(torch.minimum(centre, image_size - reach[:, None]), reach[:, None])
    unit = torch.tensor([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    corners = unit[None] * half[:, None, None]
    corners = corners + (u(n, 4, 2) * 2 - 1) * eot.perspective * 2 * half[:, None, None]
    rot = torch.stack([torch.stack([theta.cos(), -theta.sin()], -1),
                       torch.stack([theta.sin(), theta.cos()], -1)], -2)
    corners = corners @ rot.transpose(1, 2) + centre[:, None]
    uv_corners = ((unit + 1) / 2)[None].expand(n, -1, -1)
    to_uv = get_perspective_transform(corners, uv_corners)  # pixel -> patch coordinates
    win = window_side(image_size, area, eot)
    origin = (centre - win / 2).floor().long().clamp(0, image_size - win)  # (x, y) = (col, row)
    j, i = torch.meshgrid(torch.arange(win) + 0.5, torch.arange(win) + 0.5, indexing="xy")
    # every sample maps the same window grid, shifted by its origin inside the homography: one
    # batched product in homogeneous coordinates, laid out [n, 3, win^2] so that each
    # coordinate is a contiguous row
    shift = torch.eye(3).repeat(n, 1, 1)
    shift[:, :2, 2] = origin.float()
    pixels = torch.stack([j.reshape(-1), i.reshape(-1), torch.ones(j.numel())])  # [3, win^2]
    proj = (to_uv @ shift) @ pixels
    w = proj[:, 2:]
    uv = proj[:, :2] / torch.where(w.abs() > 1e-8, w, 1e-8)  # [n, 2, win^2]
    on_patch = uv.clamp(0, 1)
    on_u, on_v = (on_patch == uv).unbind(1)  # two slices: ``.all(1)`` over 2 is slower here
    inside = (on_u & on_v).float().reshape(n, win, win)
    uv = on_patch.transpose(1, 2).reshape(n, win, win, 2)
    shade = (1 + (u(n) * 2 - 1) * eot.illumination)[:, None, None].expand(-1, win, win)
    return TorchPlacement(inside, uv, shade * inside, origin.flip(1), image_size)
